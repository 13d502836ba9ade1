"""The run in Foxglove (or Lichtblick): one scene builder for a recording, a running world and
a Zenoh observer (README *Viewing a run*).

A run is shown as *frames* (:class:`Frame`: one tick's truth, the controllers' diagnostics,
the channel's and the processes' events), turned into messages by one :class:`View`:

* ``/scene`` (``foxglove.SceneUpdate``, one per published tick): each AUV as a sphere of
  diameter d_safe (two spheres touch at exactly d_safe), its label, a velocity arrow, its
  sensing disk (radius r_i, Eq. 12), its partition cell Omega_i (Eq. 14, from
  :func:`agent.coverage.partition` on the true positions: the controller's own code, never a
  second implementation) and its trail;
* ``/scene/static`` (``foxglove.SceneUpdate``, once and again for every new subscriber): the
  domain Q, the density phi as a coloured grid, the obstacles and their safety rings at
  r_o + d_safe (Eq. 44);
* ``/agent/<i>`` (JSON with a JSON schema, ``auvswarm.AgentState``): R_i, T_i (Eq. 15-16),
  the cell area, u, the QP slack (Eq. 50), h_min, the packet age, distances;
* ``/swarm`` (JSON, ``auvswarm.SwarmState``): ccost_cv and its log10, MAD, MOD and the
  current distances against d_safe (Table 2 metrics, ``world.truth.metrics``);
* ``/channel`` and ``/events`` (``foxglove.Log``): packet deliveries and drops with their
  reason (docs/channel.md), process events (kills, freezes, restarts, deaths, joins).

Timestamps are simulated time (t = 0 at the epoch). The sinks: an MCAP file
(:func:`export_mcap`, from ``world.truth.recording.load_run``), the Foxglove WebSocket server of a
running world (:class:`LiveView`, fed by ``world.truth.loop.run_loop`` every tick) and the one of
a Zenoh observer (:func:`watch`, frames rebuilt from the run's ``obs`` and ``cmd`` traffic).
The live server binds to loopback unless told otherwise: the Foxglove WebSocket protocol has
no authentication.
"""

from __future__ import annotations

import collections
import json
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from agent import coverage
from agent.errors import CoverageError
from world.truth import metrics
from world.truth.dynamics import clip_box

__all__ = [
    "AGENT_FIELDS", "SWARM_FIELDS", "STATIC_TOPIC", "SCENE_TOPIC", "SWARM_TOPIC", "CHANNEL_TOPIC", "EVENTS_TOPIC",
    "ViewSpec", "Frame", "View", "LiveView", "export_mcap", "frames_from_run", "frame_from_tick", "agent_topic",
    "layout", "parse_hostport", "watch", "DEFAULT_PORT",
]

SCENE_TOPIC = "/scene"
STATIC_TOPIC = "/scene/static"
SWARM_TOPIC = "/swarm"
CHANNEL_TOPIC = "/channel"
EVENTS_TOPIC = "/events"
FRAME_ID = "map"
DEFAULT_PORT = 8765


def agent_topic(i: int) -> str:
    return f"/agent/{i}"


# (name, JSON type, description): the per-agent series; the names are the recording's
# (``agents`` table, bus.messages.Diagnostics) where the recording has them.
AGENT_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("t", "number", "simulated time, s"),
    ("k", "integer", "tick"),
    ("alive", "boolean", "the agent's process is alive"),
    ("x", "number", "true position x, m"), ("y", "number", "true position y, m"),
    ("vx", "number", "velocity x, m/s"), ("vy", "number", "velocity y, m/s"),
    ("speed_mps", "number", "speed, m/s"),
    ("ux", "number", "applied command x, m/s^2"), ("uy", "number", "applied command y, m/s^2"),
    ("u_norm", "number", "norm of the applied command, m/s^2"),
    ("workload", "number", "T_i (Eq. 15), workload units"),
    ("ratio", "number", "R_i = T_i / E_i (Eq. 16), workload units"),
    ("capability", "number", "E_i (Sec. 2.3.1)"),
    ("area_m2", "number", "area of the cell the controller used, m^2"),
    ("true_cell_area_m2", "number", "area of the true partition cell drawn in /scene, m^2"),
    ("slack", "number", "QP slack delta (Eq. 50)"),
    ("h_min", "number", "smallest active barrier value (null: no active row)"),
    ("n_active", "integer", "active safety rows"),
    ("qp_status", "string", "QP status"),
    ("info_age_s", "number", "packet age: the stalest neighbour packet the controller used, s"),
    ("n_neighbours", "integer", "neighbours in the controller's partition"),
    ("nearest_auv_m", "number", "distance to the nearest other AUV (centres), m"),
    ("nearest_obstacle_m", "number", "distance to the nearest obstacle surface, m (null: none)"),
)
SWARM_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("t", "number", "simulated time, s"),
    ("k", "integer", "tick"),
    ("n_alive", "integer", "live agents"),
    ("ratio_mean", "number", "mean R_i over the live agents"),
    ("ccost", "number", "population std of R_i over the live agents (CCost)"),
    ("ccost_cv", "number", "ccost / ratio_mean"),
    ("log10_ccost_cv", "number", "log10 of ccost_cv (the Plot panel has no log axis)"),
    ("min_auv_distance_m", "number", "smallest AUV-AUV centre distance now, m"),
    ("min_obstacle_clearance_m", "number", "smallest AUV-obstacle surface distance now, m (signed)"),
    ("mad_m", "number", "MAD: minimum AUV-AUV distance so far, m"),
    ("mod_m", "number", "MOD: minimum obstacle clearance so far, clipped at 0, m"),
    ("d_safe_m", "number", "the safety distance d_safe, m"),
)
_DIAG_NAMES = ("workload", "ratio", "area_m2", "slack", "h_min", "n_active", "qp_status", "info_age_s",
               "n_neighbours")
_PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))


def _json_schema(title: str, fields: Sequence[tuple[str, str, str]]) -> dict:
    props = {}
    for name, kind, doc in fields:
        props[name] = {"type": [kind, "null"] if kind in ("number", "integer") else kind, "description": doc}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": props}


# ----------------------------------------------------------------------------- what is shown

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


def frame_from_tick(res, events: Sequence = ()) -> Frame:
    """A frame from ``world.truth.sim.TickResult`` (the run loop's tick) and the process events
    that happened since the last frame."""
    n = len(res.decisions)
    diag: dict[str, list] = {name: [None] * n for name in _DIAG_NAMES}
    for i, d in enumerate(res.decisions):
        if d is not None:
            g = d.diagnostics
            for name in _DIAG_NAMES:
                diag[name][i] = getattr(g, name)
    pk = [(e.kind, e.t, e.sender, e.receiver, e.seq, e.reason, e.age) for e in res.events if e.kind != "send"]
    return Frame(res.k, res.t, res.p, res.v, res.u, res.alive, diag, pk, list(events))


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
    diag_arrays = {name: run.diag[name] for name in _DIAG_NAMES if name in run.diag}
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


def _num(x) -> float | None:
    """JSON has no NaN or inf: null."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


# ----------------------------------------------------------------------------- the view

class View:
    """The channels of one sink's ``foxglove.Context`` and the frames -> messages code
    (module docstring). ``trail_s`` seconds of trail sampled every ``trail_every_s``."""

    def __init__(self, spec: ViewSpec, context, *, trail_s: float = 120.0, trail_every_s: float = 2.0):
        import foxglove
        from foxglove.channels import LogChannel, SceneUpdateChannel

        self.spec = spec
        self._fg = foxglove
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=context)
        self.static = SceneUpdateChannel(STATIC_TOPIC, context=context)
        self.channel_log = LogChannel(CHANNEL_TOPIC, context=context)
        self.events_log = LogChannel(EVENTS_TOPIC, context=context)
        agent_schema = foxglove.Schema(name="auvswarm.AgentState", encoding="jsonschema",
                                       data=json.dumps(_json_schema("auvswarm.AgentState", AGENT_FIELDS)).encode())
        swarm_schema = foxglove.Schema(name="auvswarm.SwarmState", encoding="jsonschema",
                                       data=json.dumps(_json_schema("auvswarm.SwarmState", SWARM_FIELDS)).encode())
        self.agents = [foxglove.Channel(agent_topic(i), schema=agent_schema, message_encoding="json", context=context)
                       for i in range(spec.n)]
        self.swarm = foxglove.Channel(SWARM_TOPIC, schema=swarm_schema, message_encoding="json", context=context)
        self.channels = [self.scene, self.static, self.channel_log, self.events_log, self.swarm, *self.agents]
        self._trail_every = float(trail_every_s)
        self._trails = [collections.deque(maxlen=max(1, int(trail_s / trail_every_s))) for _ in range(spec.n)]
        self._trail_slot = -1
        self._mad = math.inf
        self._mod = math.inf
        self._unfolded: list = []
        self._last_stamp: tuple = (None, None)
        self._oc = np.array([c for c, _ in spec.obstacles], dtype=float).reshape(-1, 2)
        self._or = np.array([r for _, r in spec.obstacles], dtype=float)
        self.cell_failures = 0

    def set_obstacles(self, obstacles: Sequence) -> None:
        """The obstacles to draw ((x, y), r): an observer learns them from the observations."""
        self.spec = replace(self.spec, obstacles=tuple((tuple(map(float, c)), float(r)) for c, r in obstacles))
        self._oc = np.array([c for c, _ in self.spec.obstacles], dtype=float).reshape(-1, 2)
        self._or = np.array([r for _, r in self.spec.obstacles], dtype=float)

    # -- always, every tick (cheap) ---------------------------------------------------

    def track(self, t: float, p: np.ndarray) -> None:
        """Trails and the running MAD / MOD: every tick, whether or not it is published. The
        positions are kept (``p`` is not copied: pass a fresh array) and folded into MAD / MOD
        in batches with ``world.truth.metrics`` (about 1 us per tick when nobody watches)."""
        self._unfolded.append(p)
        if len(self._unfolded) >= 4096:
            self._fold()
        slot = int(math.floor(t / self._trail_every + 1e-9))
        if slot != self._trail_slot:
            self._trail_slot = slot
            for i, tr in enumerate(self._trails):
                tr.append((float(p[i, 0]), float(p[i, 1])))

    def _fold(self) -> None:
        if not self._unfolded:
            return
        P = np.asarray(self._unfolded, dtype=float)
        self._unfolded = []
        if self.spec.n > 1:
            self._mad = min(self._mad, float(metrics.pair_distance_min(P).min()))
        if len(self._or):
            self._mod = min(self._mod, float(metrics.obstacle_distance(P, self._oc, self._or).min()))

    # -- messages ---------------------------------------------------------------------

    def _stamp(self, t: float):
        """(log time in ns, foxglove Timestamp) of simulated time ``t``; the last one is kept
        (a tick's events mostly share its time)."""
        if t == self._last_stamp[0]:
            return self._last_stamp[1]
        ns = int(round(t * 1e9))
        out = ns, self._fg.messages.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        self._last_stamp = (t, out)
        return out

    def publish_static(self, t: float = 0.0) -> None:
        ns, ts = self._stamp(t)
        self.static.log(self._fg.messages.SceneUpdate(entities=static_entities(self.spec, ts)), log_time=ns)

    def publish(self, f: Frame, *, scene: bool = True, series: bool = True) -> None:
        """Log frame ``f``: its scene (``scene``), the JSON series (``series``) and its logs."""
        ns, ts = self._stamp(f.t)
        p = np.asarray(f.p, dtype=float)
        alive = np.asarray(f.alive, dtype=bool)
        n = self.spec.n
        d = p[:, None, :] - p[None, :, :]
        dist = np.sqrt((d ** 2).sum(-1))
        dist[np.diag_indices(n)] = np.inf
        nearest = dist.min(axis=1) if n > 1 else np.full(n, np.inf)
        clear = metrics.obstacle_distance(p[None], self._oc, self._or)[0]
        pair_min = float(nearest.min()) if n > 1 else math.inf
        obs_min = float(clear.min()) if n else math.inf
        areas = None
        if scene:
            cells, areas = self._cells(p, alive)
            self.scene.log(self._fg.messages.SceneUpdate(
                deletions=[self._fg.messages.SceneEntityDeletion(
                    timestamp=ts, type=self._fg.messages.SceneEntityDeletionType.All)],
                entities=agent_entities(self.spec, ts, f, cells, self._trails)), log_time=ns)
        if series:
            self._fold()
            ratios = np.array([np.nan if r is None else r for r in f.diag.get("ratio", [None] * n)], dtype=float)
            std, cv = metrics.ratio_spread(ratios, alive)
            live = ratios[alive & np.isfinite(ratios)]
            for i in range(n):
                msg = {"t": f.t, "k": f.k, "alive": bool(alive[i]), "x": p[i, 0], "y": p[i, 1],
                       "vx": f.v[i, 0], "vy": f.v[i, 1], "speed_mps": math.hypot(f.v[i, 0], f.v[i, 1]),
                       "ux": f.u[i, 0], "uy": f.u[i, 1], "u_norm": math.hypot(f.u[i, 0], f.u[i, 1]),
                       "capability": self.spec.capability[i],
                       "true_cell_area_m2": None if areas is None else areas[i],
                       "nearest_auv_m": nearest[i], "nearest_obstacle_m": clear[i]}
                for name in _DIAG_NAMES:
                    msg[name] = f.diag.get(name, [None] * n)[i]
                self.agents[i].log(_jsonable(msg), log_time=ns)
            self.swarm.log(_jsonable({
                "t": f.t, "k": f.k, "n_alive": int(alive.sum()), "ratio_mean": float(live.mean()) if live.size else None,
                "ccost": float(std), "ccost_cv": float(cv),
                "log10_ccost_cv": math.log10(cv) if cv > 0 else None,
                "min_auv_distance_m": pair_min, "min_obstacle_clearance_m": obs_min, "mad_m": self._mad,
                "mod_m": max(0.0, self._mod) if math.isfinite(self._mod) else None, "d_safe_m": self.spec.d_safe_m,
            }), log_time=ns)
        M = self._fg.messages
        for kind, t, s, r, seq, reason, age in f.packets:
            pns, pts = self._stamp(t)
            if kind == "drop":
                self.channel_log.log(M.Log(timestamp=pts, level=M.LogLevel.Warning, name="channel",
                                           message=f"drop {s} -> {r} seq {seq}: {reason}"), log_time=pns)
            else:
                self.channel_log.log(M.Log(timestamp=pts, level=M.LogLevel.Debug, name="channel",
                                           message=f"{kind} {s} -> {r} seq {seq}, age {age:.3f} s"), log_time=pns)
        for t, agent, what in f.events:
            ens, ets = self._stamp(max(t, 0.0))
            self.events_log.log(M.Log(timestamp=ets, level=M.LogLevel.Warning, name="process",
                                      message=f"AUV {agent}: {what}"), log_time=ens)

    def _cells(self, p: np.ndarray, alive: np.ndarray):
        """The true partition of the live agents (agent.coverage.partition, Eq. 14): per agent
        its boundary polylines and area (None for dead agents, or when the exact geometry
        rejects the positions, e.g. coincident agents: counted in ``cell_failures``)."""
        n = self.spec.n
        cells: list = [None] * n
        areas: list = [None] * n
        idx = np.flatnonzero(alive & np.isfinite(p).all(axis=1))
        if idx.size == 0:
            return cells, areas
        x0, y0, x1, y1 = self.spec.domain
        eps = 1e-6 * max(x1 - x0, y1 - y0)
        q = np.column_stack([np.clip(p[idx, 0], x0 + eps, x1 - eps), np.clip(p[idx, 1], y0 + eps, y1 - eps)])
        try:
            part = coverage.partition(q, np.asarray(self.spec.radii)[idx], self.spec.density, self.spec.domain,
                                      self.spec.mode, obstacles=self.spec.workload_obstacles)
        except (CoverageError, ValueError, ArithmeticError):
            self.cell_failures += 1
            return cells, areas
        for j, i in enumerate(idx):
            cells[i] = part.cells[j].polylines()
            areas[i] = float(part.areas[j])
        return cells, areas


def _jsonable(msg: dict) -> dict:
    out = {}
    for k, v in msg.items():
        if isinstance(v, (bool, str)) or v is None:
            out[k] = v
        elif isinstance(v, (int, np.integer)):
            out[k] = int(v)
        else:
            out[k] = _num(v)
    return out


# ----------------------------------------------------------------------------- scene entities

def _vec(x, y, z=0.0):
    from foxglove.messages import Vector3

    return Vector3(x=float(x), y=float(y), z=float(z))


def _pose(x, y, z=0.0, yaw=0.0):
    from foxglove.messages import Pose, Quaternion

    return Pose(position=_vec(x, y, z), orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def _color(rgb, a=1.0):
    from foxglove.messages import Color

    return Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def _points(xy, z=0.0):
    from foxglove.messages import Point3

    return [Point3(x=float(x), y=float(y), z=z) for x, y in xy]


def _density_rgb(v: np.ndarray) -> np.ndarray:
    """A light-to-dark blue ramp for phi normalised to [0, 1] (the figures' YlGnBu, coarsely)."""
    lo, hi = np.array([0.97, 0.99, 0.85]), np.array([0.15, 0.3, 0.6])
    return lo + (hi - lo) * v[..., None]


def static_entities(spec: ViewSpec, ts, *, grid: int = 50) -> list:
    """The domain outline, the density phi as a coloured grid (``grid`` x ``grid`` cells), the
    obstacles (discs) and their safety rings at r_o + d_safe."""
    from foxglove.messages import (CylinderPrimitive, LinePrimitive, LinePrimitiveLineType, SceneEntity,
                                   TriangleListPrimitive)

    x0, y0, x1, y1 = spec.domain
    out = [SceneEntity(timestamp=ts, frame_id=FRAME_ID, id="domain", lines=[LinePrimitive(
        type=LinePrimitiveLineType.LineLoop, pose=_pose(0, 0), thickness=2.0, scale_invariant=True,
        points=_points([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]), color=_color((0.1, 0.1, 0.1)))])]
    xs, ys = np.linspace(x0, x1, grid + 1), np.linspace(y0, y1, grid + 1)
    cx, cy = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2
    X, Y = np.meshgrid(cx, cy)
    phi = spec.density(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
    v = (phi - phi.min()) / max(phi.max() - phi.min(), 1e-12)
    rgb = _density_rgb(v)
    pts, cols = [], []
    for a in range(grid):
        for b in range(grid):
            xa, xb, ya, yb = xs[b], xs[b + 1], ys[a], ys[a + 1]
            quad = [(xa, ya), (xb, ya), (xb, yb), (xa, ya), (xb, yb), (xa, yb)]
            pts.extend(quad)
            c = _color(rgb[a, b])
            cols.extend([c] * 6)
    out.append(SceneEntity(timestamp=ts, frame_id=FRAME_ID, id="density", triangles=[TriangleListPrimitive(
        pose=_pose(0, 0, -1.0), points=_points(pts), colors=cols)]))
    th = np.linspace(0, 2 * math.pi, 97)
    for j, ((ox, oy), r) in enumerate(spec.obstacles):
        ring = r + spec.d_safe_m
        out.append(SceneEntity(
            timestamp=ts, frame_id=FRAME_ID, id=f"obstacle{j}",
            cylinders=[CylinderPrimitive(pose=_pose(ox, oy, 1.0), size=_vec(2 * r, 2 * r, 2.0), bottom_scale=1.0,
                                         top_scale=1.0, color=_color((0.45, 0.45, 0.45), 0.9))],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_pose(0, 0, 2.0), thickness=1.5,
                                 scale_invariant=True, points=_points(np.column_stack(
                                     [ox + ring * np.cos(th[:-1]), oy + ring * np.sin(th[:-1])])),
                                 color=_color((0.8, 0.1, 0.1)))]))
    return out


def agent_entities(spec: ViewSpec, ts, f: Frame, cells: list, trails: list) -> list:
    """Per AUV one entity ``auv<i>``: sphere (diameter d_safe), label, velocity arrow (its
    length: the distance covered in 30 s), sensing disk, partition cell, trail."""
    from foxglove.messages import (ArrowPrimitive, CylinderPrimitive, KeyValuePair, LinePrimitive,
                                   LinePrimitiveLineType, SceneEntity, SpherePrimitive, TextPrimitive)

    out = []
    ratio = f.diag.get("ratio", [None] * spec.n)
    for i in range(spec.n):
        x, y = float(f.p[i, 0]), float(f.p[i, 1])
        alive = bool(f.alive[i])
        rgb = _PALETTE[i % len(_PALETTE)] if alive else (0.4, 0.4, 0.4)
        r_i = ratio[i]
        label = f"AUV {i}" + (f"  R={r_i:.1f}" if r_i is not None and alive else "") + ("" if alive else " (dead)")
        ent: dict[str, Any] = dict(
            timestamp=ts, frame_id=FRAME_ID, id=f"auv{i}",
            metadata=[KeyValuePair(key="agent", value=str(i)), KeyValuePair(key="alive", value=str(alive).lower())],
            spheres=[SpherePrimitive(pose=_pose(x, y, 5.0), size=_vec(spec.d_safe_m, spec.d_safe_m, spec.d_safe_m),
                                     color=_color(rgb))],
            texts=[TextPrimitive(pose=_pose(x + spec.d_safe_m, y + spec.d_safe_m, 10.0), billboard=True, font_size=14.0,
                                 scale_invariant=True, color=_color((0.0, 0.0, 0.0)), text=label)],
        )
        lines = []
        trail = list(trails[i]) + [(x, y)]
        if len(trail) > 1:
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0, 0, 3.0), thickness=2.0,
                                       scale_invariant=True, points=_points(trail), color=_color(rgb, 0.6)))
        if alive:
            vx, vy = float(f.v[i, 0]), float(f.v[i, 1])
            speed = math.hypot(vx, vy)
            if speed > 1e-9:
                length = 30.0 * speed
                ent["arrows"] = [ArrowPrimitive(pose=_pose(x, y, 6.0, math.atan2(vy, vx)), shaft_length=0.75 * length,
                                                shaft_diameter=8.0, head_length=0.25 * length, head_diameter=20.0,
                                                color=_color(rgb))]
            r = spec.radii[i]
            ent["cylinders"] = [CylinderPrimitive(pose=_pose(x, y, 0.0), size=_vec(2 * r, 2 * r, 0.5), bottom_scale=1.0,
                                                  top_scale=1.0, color=_color(rgb, 0.12))]
            if cells[i] is not None:
                seg = []
                for line in cells[i]:
                    for a, b in zip(line[:-1], line[1:]):
                        seg.extend([a, b])
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose(0, 0, 4.0), thickness=2.5,
                                           scale_invariant=True, points=_points(seg), color=_color(rgb)))
        ent["lines"] = lines
        out.append(SceneEntity(**ent))
    return out


# ----------------------------------------------------------------------------- export

def export_mcap(run_dir: str | Path, path: str | Path, *, overwrite: bool = False,
                progress: bool | None = None) -> dict:
    """Convert the recording in ``run_dir`` into an MCAP file at ``path``: the static scene
    at t = 0, then every tick's scene, series and logs in simulated time. Returns counts."""
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    from world.truth.recording import load_run
    from world.truth.scenario import parse_scenario

    run = load_run(run_dir)
    spec = ViewSpec.from_scenario(parse_scenario(run.scenario, source=str(run_dir)))
    path = Path(path)
    if path.exists() and not overwrite:
        from world.errors import RecordingError

        raise RecordingError(f"--mcap: expected a file that does not exist yet, found {path}")
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx,
                                writer_options=MCAPWriteOptions(compression_threads=0))
    bar = None
    if progress or (progress is None and sys.stderr.isatty()):
        from tqdm import tqdm

        bar = tqdm(total=run.n_ticks, unit="tick", file=sys.stderr, leave=False)
    try:
        view = View(spec, ctx)
        view.publish_static(float(run.t[0]) if run.n_ticks else 0.0)
        n = 0
        for f in frames_from_run(run):
            view.track(f.t, f.p)
            view.publish(f)
            n += 1
            if bar is not None and n % 100 == 0:
                bar.update(100)
    finally:
        if bar is not None:
            bar.close()
        writer.close()
    return {"ticks": n, "path": str(path), "bytes": path.stat().st_size, "cell_failures": view.cell_failures}


# ----------------------------------------------------------------------------- live

def parse_hostport(text: str, *, name: str = "--foxglove") -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` (host default 127.0.0.1: the server has no authentication);
    ``ValueError`` worded ``<name>: expected ..., found ...``."""
    host, sep, port = str(text).rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not 0 <= p <= 65535 or (sep and not host):
        raise ValueError(f"{name}: expected PORT or HOST:PORT with a port in 0 .. 65535, found {text!r}")
    return host, p


class _Subscribers:
    """The server listener: counts subscriptions, asks for the static scene again when a
    client subscribes to it (a Foxglove server keeps no history)."""

    def __init__(self):
        self.count = 0
        self.static_due = True

    def on_subscribe(self, client, channel) -> None:  # a server thread
        self.count += 1
        if channel.topic == STATIC_TOPIC:
            self.static_due = True

    def on_unsubscribe(self, client, channel) -> None:
        self.count = max(0, self.count - 1)


class LiveView:
    """A Foxglove WebSocket server showing a running world (``world.truth.loop.run_loop`` calls
    :meth:`tick` after each recorded tick). With no client subscribed a tick costs the
    trail and MAD/MOD bookkeeping only (``View.track``); process events wait for the first
    client; with one, every tick's series and logs, and a scene (with the true
    partition) at most every ``scene_period_s`` of wall time."""

    def __init__(self, spec: ViewSpec, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 scene_period_s: float = 0.05, name: str = "auvswarm", announce: bool = True):
        import foxglove

        self.ctx = foxglove.Context()
        self.listener = _Subscribers()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx,
                                                server_listener=self.listener)
        except Exception as exc:  # the SDK raises its own error type for a taken port
            from world.errors import EngineError

            raise EngineError(f"--foxglove: cannot serve on {host}:{port} ({exc})") from None
        self.view = View(spec, self.ctx)
        self.scene_period_s = float(scene_period_s)
        self._next_scene = 0.0
        self._events_seen = 0
        self.published = 0
        self.host, self.port = host, int(self.server.port)
        if announce:
            print(f"viewer: Foxglove WebSocket server on ws://{host}:{self.port} (no authentication"
                  + ("; loopback only" if host in ("127.0.0.1", "::1", "localhost") else "") + ")",
                  file=sys.stderr, flush=True)

    def tick(self, world, res) -> None:
        self.view.track(res.t, res.p)
        if self.listener.count == 0:
            return
        new = world.process_events[self._events_seen:]
        self._events_seen += len(new)
        self.show(frame_from_tick(res, new))

    # a sink of the run loop (world.truth.loop.Sink): it shows the packet events; whoever opened
    # the view closes it
    events = True
    on_tick = tick

    def on_close(self, world, summary) -> None:
        pass

    def show(self, f: Frame) -> None:
        """Publish frame ``f`` (scene when due) to the subscribed clients."""
        if self.listener.static_due:
            self.listener.static_due = False
            self.view.publish_static(f.t)
        now = time.monotonic()
        scene = now >= self._next_scene and self.view.scene.has_sinks()
        if scene:
            self._next_scene = now + self.scene_period_s
        self.view.publish(f, scene=scene)
        self.published += 1

    def close(self) -> None:
        self.server.stop()


def live_view(scenario, hostport: tuple[str, int] | None) -> LiveView | None:
    return None if hostport is None else LiveView(ViewSpec.from_scenario(scenario), *hostport)


# ----------------------------------------------------------------------------- layout

def layout(n: int = 5) -> str:
    """The Foxglove layout of docs/foxglove_layout.json (``foxglove.layouts`` of the SDK):
    the 3D panel from above, R_i against time, log10 ccost_cv, the distances against d_safe,
    the packet ages and the logs."""
    import foxglove.layouts as fl

    def plot(title, series, ylabel):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=lab, enabled=True, timestamp_method="receiveTime") for v, lab in series],
            show_legend=True, y_axis_label=ylabel, x_axis_val="timestamp"))

    three = fl.ThreeDeePanel(title="swarm (top-down)", config=fl.ThreeDeeConfig(
        follow_tf=FRAME_ID, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=9000.0, phi=0.0, theta_offset=0.0,
                                            target_offset=(2500.0, 2500.0, 0.0), near=1.0, far=100000.0)))
    ratios = plot("R_i", [(f"{agent_topic(i)}.ratio", f"R_{i}") for i in range(n)], "R_i (workload units)")
    cv = plot("ccost_cv (log10)", [(f"{SWARM_TOPIC}.log10_ccost_cv", "log10 ccost_cv")], "log10(std/mean of R_i)")
    dist = plot("distances vs d_safe", [(f"{SWARM_TOPIC}.min_auv_distance_m", "min AUV-AUV"),
                                        (f"{SWARM_TOPIC}.min_obstacle_clearance_m", "min obstacle clearance"),
                                        (f"{SWARM_TOPIC}.d_safe_m", "d_safe")], "m")
    age = plot("packet age", [(f"{agent_topic(i)}.info_age_s", f"AUV {i}") for i in range(n)], "s")
    logs = fl.LogPanel(title="channel and process events")
    lay = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=ratios), fl.SplitItem(content=cv), fl.SplitItem(content=dist),
            fl.SplitItem(content=age), fl.SplitItem(content=logs)])),
    ]))
    return json.dumps(json.loads(lay.to_json()), indent=2) + "\n"


# ----------------------------------------------------------------------------- a Zenoh observer

def check_credentials(path: str):
    """``--credentials FILE``: the run's observer identity (``bus.credentials``: the
    ``join/observer.json`` of ``auvswarm run --credentials join/``); ``ValueError`` naming
    what is wrong. Returns the identity."""
    from bus.credentials import load_identity

    ident = load_identity(path)
    if ident.role != "observer":
        raise ValueError(f"--credentials: expected the observer's identity, found {ident.describe()}")
    return ident


def _observer_config(connect: str, identity):
    """The observer's Zenoh client configuration, logged in as ``identity`` (``None``: no
    credentials, which an auvswarm world refuses)."""
    from bus.session import client_config

    return client_config(connect=[connect], identity=identity)


class _Assembler:
    """Frames from a run's traffic (docs/design.md §3): tick k's ``obs/<i>`` (true state,
    inbox: the deliveries) and ``cmd/<i>`` (command, diagnostics). The two reach the
    observer by different routes through the router (the world's observations at priority
    REAL_TIME, the agents' commands from their low-latency links, QoS off, at the default
    priority), so a command of tick k may come before its observations or several ticks
    after them. Frame k is complete once every agent observed at tick k has answered and
    tick k + 1 has been observed, or at the latest ``hold_s`` of wall time after its first
    observation (the real-time engine's agents do not answer every tick; each command
    counts for the tick it names). Until the first complete tick, incomplete ones are
    dropped: they were under way while the observer's subscriptions reached the agents."""

    def __init__(self, n: int, u_max: np.ndarray, obstacles: Sequence = (), hold_s: float = 1.0):
        self.n = n
        self.hold_s = float(hold_s)
        self.u_max = u_max
        self.ticks: dict[int, dict] = {}
        self.p = np.full((n, 2), np.nan)  # last known states, for agents without an observation
        self.v = np.zeros((n, 2))
        self.gone: set[int] = set()
        self.events: list = []
        self.t = 0.0
        self.done = -1  # the last tick shown
        self.observed = -1  # the newest tick observed
        self.shown = False
        self.obstacles: dict = {(tuple(c), float(r)): True for c, r in obstacles}

    def _tick(self, k: int) -> dict:
        tk = self.ticks.get(k)
        if tk is None:
            tk = self.ticks[k] = {"t": None, "p": {}, "v": {}, "u": {}, "diag": {}, "packets": [],
                                  "wall": time.monotonic()}
        return tk

    def on_obs(self, o) -> None:
        if o.k <= self.done:
            return
        tk = self._tick(o.k)
        tk["t"] = o.t
        self.observed = max(self.observed, o.k)
        i = o.agent
        tk["p"][i], tk["v"][i] = o.p, o.v
        self.gone.discard(i)
        for pk in o.inbox:
            tk["packets"].append(("deliver", o.t, pk.sender, i, pk.seq, "", o.t - pk.t_sent))
        for ob in o.obstacles:
            self.obstacles[(tuple(ob.center), float(ob.radius_m))] = True

    def on_cmd(self, d) -> None:
        if d.k > self.done and 0 <= d.agent < self.n:
            tk = self._tick(d.k)
            tk["u"][d.agent] = clip_box(np.array([d.u]), self.u_max[d.agent])[0]  # the world's actuator box
            tk["diag"][d.agent] = d.diagnostics

    def ready(self, flush: bool = False) -> list[Frame]:
        """The frames now complete (call it after handling everything that has arrived)."""
        out = []
        while self.ticks:
            k = min(self.ticks)
            tk = self.ticks[k]
            answered = bool(tk["p"]) and tk["p"].keys() <= tk["u"].keys()
            late = time.monotonic() - tk["wall"] > self.hold_s
            if not (flush or (self.observed >= k + 1 and (answered or late))):
                break
            self.done = k
            tk = self.ticks.pop(k)
            if tk["t"] is not None and (answered or self.shown):  # (commands only: its observations came first)
                self.shown = True
                out.append(self._frame(k, tk))
        return out

    def _frame(self, k: int, tk: dict) -> Frame:
        n = self.n
        alive = np.zeros(n, dtype=bool)
        u = np.zeros((n, 2))
        diag: dict[str, list] = {name: [None] * n for name in _DIAG_NAMES}
        for i in range(n):
            if i in tk["p"]:
                self.p[i], self.v[i] = tk["p"][i], tk["v"][i]
                alive[i] = i not in self.gone
            if i in tk["u"]:
                u[i] = tk["u"][i]
                g = tk["diag"][i]
                for name in _DIAG_NAMES:
                    diag[name][i] = getattr(g, name)
        self.t = tk["t"]
        f = Frame(k, tk["t"], self.p.copy(), self.v.copy(), u, alive, diag, tk["packets"], self.events)
        self.events = []
        return f


def watch(connect: str, hostport: tuple[str, int], *, run: str | None = None, credentials=None,
          timeout_s: float = 30.0, on_ready=None) -> dict:
    """Observe a run over Zenoh (a client of the world's router at ``connect``: it subscribes
    to the run's ``obs``, ``cmd``, ``ctl/stop`` and liveliness keys and publishes nothing)
    and serve its live view on ``hostport``, until the run stops or its world disappears.
    ``run``: the run id (default: the identity's run, else the first run whose world token
    is alive); ``credentials``: the observer's identity file (or a loaded
    ``bus.credentials.Identity``). Returns the run id and the number of ticks shown."""
    import asyncio

    from agent.setup import from_served
    from bus import schema
    from bus.keys import ROOT, LAYOUT_VERSION, RunKeys
    from bus.messages import Config, Decision, Observation, Stop
    from bus.session import (LivelinessEvent, Mailbox, SessionError, open_session, query_bytes,
                             subscribe_into, watch_liveliness_into)
    from world.errors import EngineError

    identity = check_credentials(credentials) if isinstance(credentials, (str, Path)) else credentials
    if identity is not None:
        if run is not None and run != identity.run:
            raise ValueError(f"--run: expected the run of the credentials, {identity.run!r}, found {run!r}")
        run = identity.run
    cfg = _observer_config(connect, identity)
    mail = Mailbox()
    try:
        session_cm = open_session(cfg, retry_s=timeout_s)
        session = session_cm.__enter__()
    except SessionError as exc:
        hint = "" if identity is not None else "; an auvswarm run admits the observer with --credentials FILE"
        raise EngineError(f"--connect: cannot open a Zenoh session to {connect} ({exc}{hint})") from None
    subs = []
    view = None
    try:
        tokens = RunKeys(run).alive_all if run else f"{ROOT}/{LAYOUT_VERSION}/*/alive/*"
        subs.append(watch_liveliness_into(session, tokens, mail))
        deadline = time.monotonic() + timeout_s
        pending: list = []
        while run is None or not pending:
            items = mail.get(0.1)
            for it in items:
                if isinstance(it, LivelinessEvent) and it.alive and it.key.endswith("/alive/world"):
                    run = run or it.key.split("/")[2]
                pending.append(it)
            if run is not None and any(isinstance(it, LivelinessEvent) and it.key == RunKeys(run).alive_world
                                       and it.alive for it in pending):
                break
            if time.monotonic() > deadline:
                raise EngineError(f"--connect: expected a running world{f' of run {run!r}' if run else ''} at "
                                  f"{connect} within {timeout_s:g} s, found none")
        keys = RunKeys(run)
        for k in (keys.obs_all, keys.cmd_all, keys.stop):
            subs.append(subscribe_into(session, k, mail))
        payload = asyncio.run(query_bytes(session, keys.config, timeout_s=min(10.0, timeout_s)))
        if payload is None:
            raise EngineError(f"--connect: expected the config of run {run!r} from its world, found no reply")
        conf = schema.decode(payload)
        if not isinstance(conf, Config):
            raise EngineError(f"{keys.config}: expected a config message, found {type(conf).__name__}")
        n = len(conf.setup["agents"])
        setups = [from_served(conf.setup, i) for i in range(n)]
        spec = ViewSpec.from_configs([a.controller for a in setups], setups[0].dt_s)
        view = LiveView(spec, *hostport, name=f"auvswarm watch {run}")
        asm = _Assembler(n, np.array([a.controller.vehicle.u_max_mps2 for a in setups], dtype=float),
                         spec.obstacles)
        if on_ready is not None:
            on_ready(view)
        frames = 0
        last = time.monotonic()
        done = False
        # liveliness items seen before the run was chosen are handled like any other
        items = [it for it in pending if it.key.startswith(keys.prefix + "/")]
        while not done:
            for it in items:
                if isinstance(it, LivelinessEvent):
                    who = it.key.rsplit("/", 1)[-1]
                    if who == "world":
                        done = done or not it.alive
                    elif who.isdigit() and int(who) < n:
                        asm.events.append((asm.t, int(who), "joined" if it.alive else "left"))
                        if not it.alive:
                            asm.gone.add(int(who))
                    continue
                try:
                    msg = schema.decode(it.payload)
                except schema.SchemaError:
                    continue
                if isinstance(msg, Observation):
                    asm.on_obs(msg)
                elif isinstance(msg, Decision):
                    asm.on_cmd(msg)
                elif isinstance(msg, Stop):
                    done = True
            frames += _show(view, asm, asm.ready())  # after all that has arrived (_Assembler)
            if done:
                break
            items = mail.get(0.2)
            if items:
                last = time.monotonic()
            elif time.monotonic() - last > timeout_s:
                raise EngineError(f"--connect: expected the traffic of run {run!r}, found none for {timeout_s:g} s")
        frames += _show(view, asm, asm.ready(flush=True))
        return {"run": run, "frames": frames}
    finally:
        if view is not None:
            view.close()
        for s in subs:
            s.close()
        session_cm.__exit__(None, None, None)


def _show(view: LiveView, asm: _Assembler, frames: list[Frame]) -> int:
    if len(asm.obstacles) != len(view.view.spec.obstacles):
        view.view.set_obstacles([(tuple(c), r) for c, r in asm.obstacles])
        view.listener.static_due = True
    for f in frames:
        view.view.track(f.t, f.p)
        if view.listener.count:
            view.show(f)
    return len(frames)
