"""What the viewer shows of a run, however it is sent: the run's static facts
(:class:`ViewSpec`) and one tick (:class:`Frame`), from a running world's tick, a recording or
an observer's traffic, all through :func:`diag_columns`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

from agent import coverage

#: The ``bus.messages.Diagnostics`` fields a frame carries (the recording's ``agents`` columns).
DIAG_NAMES = ("workload", "ratio", "area_m2", "slack", "h_min", "n_active", "qp_status", "info_age_s",
              "n_neighbours")


@dataclass(frozen=True)
class ViewSpec:
    """The static facts of a run the view needs: ``domain`` (xmin, ymin, xmax, ymax) m, the
    density, the partition ``mode``, per-agent ``radii`` (r_i, m) and ``capability`` (E_i),
    ``d_safe_m``, ``v_max_mps`` (per agent), ``obstacles`` ((x, y), r) drawn with their rings
    and ``workload_obstacles`` (excluded from the cells, ``partition.obstacles_in_workload``)."""

    n: int
    domain: tuple[float, float, float, float]
    density: coverage.GaussianMixture
    mode: str
    radii: tuple[float, ...]
    capability: tuple[float, ...]
    d_safe_m: float
    v_max_mps: tuple[float, ...]
    dt_s: float
    obstacles: tuple[tuple[tuple[float, float], float], ...] = ()
    workload_obstacles: tuple[tuple[tuple[float, float], float], ...] = ()

    @classmethod
    def from_configs(cls, configs: Sequence, dt_s: float, obstacles: Sequence = ()) -> "ViewSpec":
        """From the agents' ``agent.controllers.ControllerConfig`` (what a world builds with
        ``world.truth.sim.controller_config``, and what a served ``config`` message holds)."""
        c0 = configs[0]
        wob = tuple(((float(o.center[0]), float(o.center[1])), float(o.radius_m)) for o in c0.workload_obstacles)
        return cls(
            n=len(configs), domain=tuple(float(x) for x in c0.domain), density=c0.density, mode=c0.mode,
            radii=tuple(float(c.vehicle.r_sense_m) for c in configs),
            capability=tuple(float(c.vehicle.capability) for c in configs),
            d_safe_m=float(c0.safety.d_safe_m), v_max_mps=tuple(float(c.vehicle.v_max_mps) for c in configs),
            dt_s=float(dt_s), obstacles=tuple((tuple(map(float, c)), float(r)) for c, r in obstacles) or wob,
            workload_obstacles=wob)

    @classmethod
    def from_scenario(cls, s) -> "ViewSpec":
        from world.truth.sim import controller_config

        return cls.from_configs([controller_config(s, i) for i in range(s.swarm.n)], s.dt_s,
                                [(tuple(o.center_m), o.radius_m) for o in s.obstacles])


@dataclass
class Frame:
    """One tick to show: time ``t`` (s) of tick ``k``, true ``p``, ``v`` (N, 2), applied
    ``u`` (N, 2), ``alive`` (N,), ``diag`` (Diagnostics field -> (N,) values, NaN / None
    where an agent gave none), ``packets`` (channel events: (kind, t, sender, receiver, seq,
    reason, age)) and ``events`` (process events: (t, agent, what))."""

    k: int
    t: float
    p: np.ndarray
    v: np.ndarray
    u: np.ndarray
    alive: np.ndarray
    diag: dict
    packets: list = field(default_factory=list)
    events: list = field(default_factory=list)


def diag_columns(diagnostics: Sequence) -> dict[str, list]:
    """Per agent ``bus.messages.Diagnostics`` (None: the agent gave none) -> field -> (N,) values."""
    return {name: [None if g is None else getattr(g, name) for g in diagnostics] for name in DIAG_NAMES}


def frame_from_tick(res, events: Sequence = ()) -> Frame:
    """A frame from ``world.truth.sim.TickResult`` (the run loop's tick) and the process events
    that happened since the last frame."""
    pk = [(e.kind, e.t, e.sender, e.receiver, e.seq, e.reason, e.age) for e in res.events if e.kind != "send"]
    return Frame(res.k, res.t, res.p, res.v, res.u, res.alive,
                 diag_columns([None if d is None else d.diagnostics for d in res.decisions]), pk, list(events))


def frames_from_run(run) -> Iterator[Frame]:
    """One frame per recorded tick of a ``world.truth.recording.Run``."""
    K = run.n_ticks
    pk = run.packets
    pk = pk[pk["kind"] != "send"] if len(pk) else pk
    pk_tick = np.searchsorted(run.t, pk["t"], side="right") - 1 if len(pk) else np.zeros(0, dtype=int)
    ev = run.events
    ev_tick = np.searchsorted(run.t, ev["t"], side="right") - 1 if len(ev) else np.zeros(0, dtype=int)
    pk_order = np.argsort(pk_tick, kind="stable")
    pk_bounds = np.searchsorted(pk_tick[pk_order], np.arange(K + 1))
    diag_arrays = {name: run.diag[name] for name in DIAG_NAMES if name in run.diag}
    for k in range(K):
        rows = pk[pk_order[pk_bounds[k]:pk_bounds[k + 1]]]
        packets = [(str(r["kind"]), float(r["t"]), int(r["sender"]), int(r["receiver"]), int(r["seq"]),
                    str(r["reason"]), float(r["age"])) for r in rows]
        events = [(float(e["t"]), int(e["agent"]), str(e["kind"]) + (f" {e['detail']}" if e["detail"] else ""))
                  for e in ev[ev_tick == k]] if len(ev) else []
        diag = {}
        for name, a in diag_arrays.items():
            row = a[k]
            diag[name] = [None if (isinstance(x, float) and math.isnan(x)) or (name in ("n_active", "n_neighbours")
                                                                                 and x == -1) or x == ""
                          else x for x in row.tolist()]
        yield Frame(int(run.k[k]), float(run.t[k]), run.p[k], run.v[k], run.u[k], run.alive[k], diag, packets, events)
