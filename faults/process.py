"""Scheduled process faults: kill, freeze, thaw, restart (issue 6; Jepsen's SIGKILL /
SIGSTOP / SIGCONT, CHANNEL_NOTES).

Layers: ``ProcessFault`` (frozen, scenario entries ``faults.process[i]``) ->
``ProcessSchedule`` (validated, sorted, pure queries) -> ``ProcessState`` (pure
transitions). The engines apply the state: a dead agent is not stepped and neither sends
nor receives (``AcousticChannel.set_alive``); a frozen agent is not stepped and sends
nothing, but is not dead (what happens to packets reaching a frozen agent is the engine's
choice: a real modem buffers them); a restarted agent is a fresh process (new controller
state, ``incarnation`` + 1) that rejoins the swarm. No randomness, no clock.

Per-agent state machine (anything else is a configuration error)::

    alive  --kill--> dead      alive  --freeze--> frozen    frozen --thaw--> alive
    frozen --kill--> dead      any    --restart-> alive (incarnation + 1)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from faults._fields import validate_fields
from faults.errors import FaultConfigError

PROCESS_ACTIONS = ("kill", "freeze", "thaw", "restart")
STATUSES = ("alive", "frozen", "dead")
TIME_EPS_S = 1e-9

# action -> {status before: status after}
_TRANSITIONS = {
    "kill": {"alive": "dead", "frozen": "dead"},
    "freeze": {"alive": "frozen"},
    "thaw": {"frozen": "alive"},
    "restart": {"alive": "alive", "frozen": "alive", "dead": "alive"},
}


@dataclass(frozen=True, slots=True)
class ProcessFault:
    """At simulated time ``t_s`` apply ``action`` to agent ``agent``."""

    t_s: float = field(default=0.0, metadata={"doc": "when", "unit": "s", "min": 0.0})
    agent: int = field(default=0, metadata={"doc": "agent index", "min": 0})
    action: str = field(default="kill", metadata={"doc": "what", "choices": PROCESS_ACTIONS})


@dataclass(frozen=True, slots=True)
class ProcessState:
    """Status of every agent (``"alive"``, ``"frozen"`` or ``"dead"``) and its
    incarnation (0 at start, + 1 per restart: engines can key a restarted agent's fresh
    RNG spawn or sequence numbers on it)."""

    status: tuple[str, ...]
    incarnation: tuple[int, ...]

    @classmethod
    def initial(cls, n_agents: int) -> "ProcessState":
        """Every agent alive, incarnation 0."""
        return cls(("alive",) * n_agents, (0,) * n_agents)

    def is_alive(self, agent: int) -> bool:
        """Running and stepped (not frozen, not dead)."""
        return self.status[agent] == "alive"

    def is_frozen(self, agent: int) -> bool:
        return self.status[agent] == "frozen"

    def is_dead(self, agent: int) -> bool:
        return self.status[agent] == "dead"

    def can_apply(self, fault: ProcessFault) -> bool:
        """Whether ``fault`` is a valid transition from this state."""
        return self.status[fault.agent] in _TRANSITIONS[fault.action]

    def apply(self, fault: ProcessFault) -> "ProcessState":
        """The state after ``fault`` (pure). Raises ``ValueError`` for an invalid
        transition (``ProcessSchedule`` rules those out at construction)."""
        before = self.status[fault.agent]
        after = _TRANSITIONS[fault.action].get(before)
        if after is None:
            raise ValueError(f"agent {fault.agent}: cannot {fault.action} from status {before!r}")
        status = list(self.status)
        status[fault.agent] = after
        inc = list(self.incarnation)
        if fault.action == "restart":
            inc[fault.agent] += 1
        return ProcessState(tuple(status), tuple(inc))


class ProcessSchedule:
    """A validated, time-sorted schedule of process faults for ``n_agents`` agents.

    Validation (``FaultConfigError`` naming ``<path>[i].<field>``, expected and found):
    each entry a ``ProcessFault`` with finite ``t_s >= 0``, ``agent`` in [0, n_agents),
    ``action`` in ``PROCESS_ACTIONS``; times non-decreasing (faults at equal times apply
    in the given order); every action a valid transition from the state the earlier
    faults lead to (e.g. no thaw of an agent that is not frozen).
    """

    def __init__(self, faults: Sequence[ProcessFault], n_agents: int, *, path: str = "faults.process") -> None:
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise FaultConfigError("n_agents", "an integer >= 1", n_agents)
        self.n_agents = n_agents
        state = ProcessState.initial(n_agents)
        prev_t = -math.inf
        checked = []
        for i, fault in enumerate(faults):
            where = f"{path}[{i}]"
            if not isinstance(fault, ProcessFault):
                raise FaultConfigError(where, "a ProcessFault", fault)
            validate_fields(fault, where)
            if fault.agent >= n_agents:
                raise FaultConfigError(f"{where}.agent", f"an agent index in [0, {n_agents - 1}]", fault.agent)
            if fault.t_s < prev_t:
                raise FaultConfigError(f"{where}.t_s", f"faults sorted by time (>= {prev_t:g}, the previous t_s)",
                                       fault.t_s)
            if not state.can_apply(fault):
                valid = [a for a, table in _TRANSITIONS.items() if state.status[fault.agent] in table]
                raise FaultConfigError(
                    f"{where}.action",
                    f"one of {', '.join(repr(a) for a in valid)} for agent {fault.agent}, which is "
                    f"{state.status[fault.agent]!r} at t = {fault.t_s:g} s",
                    fault.action)
            state = state.apply(fault)
            prev_t = fault.t_s
            checked.append(fault)
        self.faults: tuple[ProcessFault, ...] = tuple(checked)

    def due(self, t_prev: float | None, t_now: float) -> list[ProcessFault]:
        """Faults with t_prev < t_s <= t_now (s, 1e-9 s rounding slack), in schedule order.

        Engines call ``due(t_{k-1}, t_k)`` before building tick k's observations, with
        ``t_prev = None`` (minus infinity) at the first tick, so a fault at t_s = 0
        applies before tick 0 and every fault is returned exactly once.
        """
        lo = -math.inf if t_prev is None else t_prev + TIME_EPS_S
        hi = t_now + TIME_EPS_S
        return [f for f in self.faults if lo < f.t_s <= hi]

    def state_at(self, t: float) -> ProcessState:
        """The state after every fault with t_s <= t (s): a pure function of time."""
        state = ProcessState.initial(self.n_agents)
        for f in self.faults:
            if f.t_s > t + TIME_EPS_S:
                break
            state = state.apply(f)
        return state
