"""Typed, frozen message types exchanged between the world and the agents.

These are the domain values every layer shares. They are plain Python (floats, ints,
tuples): no numpy, no msgpack, no zenoh. ``bus.schema`` maps them to and from bytes
with strict validation; the controllers, the world and the channel use them directly.

Vectors are ``(x, y)`` tuples of floats in metres (positions), m/s (velocities) and
m/s^2 (accelerations). Times are simulated seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

Vec2 = tuple[float, float]


@dataclass(frozen=True, slots=True)
class Packet:
    """One acoustic state packet, the exchanged set of Sec. 3.1.2.

    The paper exchanges {p_i, v_i, E_i, T_i}; we add the sender's sensing radius r_i
    (needed by the modified partition, Eq. 12-14), its ratio R_i = T_i / E_i (Eq. 16),
    a sequence number and the send time (for age-of-information bookkeeping).
    """

    sender: int
    seq: int
    t_sent: float
    p: Vec2
    v: Vec2
    capability: float  # E_i, dimensionless (> 0)
    r_sense_m: float  # r_i, m (> 0)
    workload: float  # T_i, in the controller's workload unit
    ratio: float  # R_i = T_i / E_i
    ratio_rate: float = 0.0  # dR_i/dt over the sender's last control step, 1/s (for prediction)


@dataclass(frozen=True, slots=True)
class Obstacle:
    """A static circular obstacle (Sec. 5.2): centre in m, radius in m."""

    center: Vec2
    radius_m: float


@dataclass(frozen=True, slots=True)
class Observation:
    """What agent ``agent`` knows at tick ``k`` (time ``t``): docs/design.md §3, step 1.

    ``inbox`` holds the packets the acoustic channel delivered to this agent since its
    previous observation, sorted by (t_deliver, sender, seq).
    """

    k: int
    t: float
    agent: int
    p: Vec2
    v: Vec2
    obstacles: tuple[Obstacle, ...] = ()
    inbox: tuple[Packet, ...] = ()


@dataclass(frozen=True, slots=True)
class Diagnostics:
    """Per-step controller diagnostics, recorded by the world.

    ``qp_status`` is one of "solved", "solved_inaccurate", "fallback", "none" (no QP:
    Lloyd and APF). ``fallbacks`` counts the solver failures of this agent so far.
    """

    workload: float = 0.0
    ratio: float = 0.0
    area_m2: float = 0.0
    grad_norm: float = 0.0
    slack: float = 0.0
    h_min: float = float("inf")
    n_active: int = 0
    qp_status: str = "none"
    fallbacks: int = 0
    perturbed: bool = False
    compute_ms: float = 0.0
    n_neighbours: int = 0
    info_age_s: float = 0.0  # age of the stalest neighbour packet used this step (s)


@dataclass(frozen=True, slots=True)
class Decision:
    """Agent ``agent``'s reply for tick ``k``: the command u_i (m/s^2), the packet it
    transmits this step (``None`` when its transmit schedule does not allow one) and
    its diagnostics."""

    k: int
    agent: int
    u: Vec2
    packet: Packet | None = None
    diagnostics: Diagnostics = field(default_factory=Diagnostics)


# --- lifecycle (docs/design.md §6; bus/SCHEMA.md "Lifecycle") ----------------------------


@dataclass(frozen=True, slots=True)
class Hello:
    """Agent -> world: agent ``agent`` (OS process ``pid``, control law ``controller``)
    is up. Sent after the agent declared its subscribers and its liveliness token."""

    agent: int
    pid: int
    controller: str


@dataclass(frozen=True, slots=True)
class Start:
    """World -> agents: run ``run`` starts; ``digest`` is the ``config`` message's
    (the digest of the served setup); ``t0`` is the simulated time of
    the first observation, s."""

    run: str
    digest: str
    t0: float = 0.0


@dataclass(frozen=True, slots=True)
class Stop:
    """World -> agents: the run is over (``reason``: e.g. "done", "aborted"); exit."""

    reason: str


@dataclass(frozen=True, slots=True)
class Config:
    """World -> agents: what every agent of run ``run`` needs (``agent.setup.served_tree``:
    controller parameters, seed stream, engine and clock) as a nested map of msgpack-safe
    values (str keys; str, int, float, bool, arrays and maps as values), so that a
    restarted agent can join a running run. ``digest`` is ``agent.setup.tree_digest(setup)``.

    The decoder returns fresh ``dict`` / ``list`` objects; treat them as read-only."""

    run: str
    digest: str
    setup: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Bye:
    """Agent -> world: agent ``agent`` leaves cleanly (``reason``: e.g. "stop", "signal")."""

    agent: int
    reason: str = ""
