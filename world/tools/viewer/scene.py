"""A frame as Foxglove messages (the topics of ``world.tools.viewer``): one :class:`View` per
sink's ``foxglove.Context``, the per-agent and swarm JSON series, and the scene entities."""

from __future__ import annotations

import collections
import json
import math
from dataclasses import replace
from typing import Any, Sequence

import foxglove
import numpy as np
from foxglove.channels import LogChannel, SceneUpdateChannel
from foxglove.messages import (ArrowPrimitive, Color, CylinderPrimitive, KeyValuePair, LinePrimitive,
                               LinePrimitiveLineType, Log, LogLevel, Point3, Pose, Quaternion, SceneEntity,
                               SceneEntityDeletion, SceneEntityDeletionType, SceneUpdate, SpherePrimitive,
                               TextPrimitive, Timestamp, TriangleListPrimitive, Vector3)

from agent.errors import CoverageError
from world.tools.cells import true_partition
from world.tools.viewer.frames import DIAG_NAMES, Frame, ViewSpec
from world.truth import metrics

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
_PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
            (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))


def _json_schema(title: str, fields: Sequence[tuple[str, str, str]]) -> dict:
    props = {name: {"type": [kind, "null"] if kind in ("number", "integer") else kind, "description": doc}
             for name, kind, doc in fields}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": props}


class View:
    """The channels of one sink's ``foxglove.Context`` and the frames -> messages code
    (module docstring). ``trail_s`` seconds of trail sampled every ``trail_every_s``."""

    def __init__(self, spec: ViewSpec, context, *, trail_s: float = 120.0, trail_every_s: float = 2.0):
        self.spec = spec
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=context)
        self.static = SceneUpdateChannel(STATIC_TOPIC, context=context)
        self.channel_log = LogChannel(CHANNEL_TOPIC, context=context)
        self.events_log = LogChannel(EVENTS_TOPIC, context=context)
        agent_schema, swarm_schema = (foxglove.Schema(name=name, encoding="jsonschema",
                                                      data=json.dumps(_json_schema(name, fields)).encode())
                                      for name, fields in (("auvswarm.AgentState", AGENT_FIELDS),
                                                           ("auvswarm.SwarmState", SWARM_FIELDS)))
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
        self.set_obstacles(spec.obstacles)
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
        out = ns, Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)
        self._last_stamp = (t, out)
        return out

    def publish_static(self, t: float = 0.0) -> None:
        ns, ts = self._stamp(t)
        self.static.log(SceneUpdate(entities=static_entities(self.spec, ts)), log_time=ns)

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
            self.scene.log(SceneUpdate(
                deletions=[SceneEntityDeletion(
                    timestamp=ts, type=SceneEntityDeletionType.All)],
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
                for name in DIAG_NAMES:
                    msg[name] = f.diag.get(name, [None] * n)[i]
                self.agents[i].log(_jsonable(msg), log_time=ns)
            self.swarm.log(_jsonable({
                "t": f.t, "k": f.k, "n_alive": int(alive.sum()), "ratio_mean": float(live.mean()) if live.size else None,
                "ccost": float(std), "ccost_cv": float(cv),
                "log10_ccost_cv": math.log10(cv) if cv > 0 else None,
                "min_auv_distance_m": pair_min, "min_obstacle_clearance_m": obs_min, "mad_m": self._mad,
                "mod_m": max(0.0, self._mod) if math.isfinite(self._mod) else None, "d_safe_m": self.spec.d_safe_m,
            }), log_time=ns)
        for kind, t, s, r, seq, reason, age in f.packets:
            pns, pts = self._stamp(t)
            drop = kind == "drop"
            self.channel_log.log(Log(timestamp=pts, level=LogLevel.Warning if drop else LogLevel.Debug,
                                       name="channel", message=f"drop {s} -> {r} seq {seq}: {reason}" if drop else
                                       f"{kind} {s} -> {r} seq {seq}, age {age:.3f} s"), log_time=pns)
        for t, agent, what in f.events:
            ens, ets = self._stamp(max(t, 0.0))
            self.events_log.log(Log(timestamp=ets, level=LogLevel.Warning, name="process",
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
        try:
            part = true_partition(p[idx], np.asarray(self.spec.radii)[idx], self.spec.density, self.spec.domain,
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
        else:  # JSON has no NaN or inf: null
            out[k] = metrics._none_if_nan(v)
    return out


def _vec(x, y, z=0.0):
    return Vector3(x=float(x), y=float(y), z=float(z))


def _pose(x, y, z=0.0, yaw=0.0):
    return Pose(position=_vec(x, y, z), orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))


def _color(rgb, a=1.0):
    return Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def _points(xy, z=0.0):
    return [Point3(x=float(x), y=float(y), z=z) for x, y in xy]


def static_entities(spec: ViewSpec, ts, *, grid: int = 50) -> list:
    """The domain outline, the density phi as a coloured grid (``grid`` x ``grid`` cells), the
    obstacles (discs) and their safety rings at r_o + d_safe."""
    import matplotlib

    x0, y0, x1, y1 = spec.domain
    out = [SceneEntity(timestamp=ts, frame_id=FRAME_ID, id="domain", lines=[LinePrimitive(
        type=LinePrimitiveLineType.LineLoop, pose=_pose(0, 0), thickness=2.0, scale_invariant=True,
        points=_points([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]), color=_color((0.1, 0.1, 0.1)))])]
    xs, ys = np.linspace(x0, x1, grid + 1), np.linspace(y0, y1, grid + 1)
    cx, cy = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2
    X, Y = np.meshgrid(cx, cy)
    phi = spec.density(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
    v = (phi - phi.min()) / max(phi.max() - phi.min(), 1e-12)
    rgb = matplotlib.colormaps["YlGnBu"](v)  # the figures' colour map of phi (world.tools.plots)
    pts, cols = [], []
    for a in range(grid):
        for b in range(grid):
            (xa, xb), (ya, yb) = xs[b:b + 2], ys[a:a + 2]
            pts.extend([(xa, ya), (xb, ya), (xb, yb), (xa, ya), (xb, yb), (xa, yb)])  # two triangles
            cols.extend([_color(rgb[a, b])] * 6)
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
            if cells[i] is not None:  # each polyline as the segments of a line list
                seg = [q for line in cells[i] for a, b in zip(line[:-1], line[1:]) for q in (a, b)]
                lines.append(LinePrimitive(type=LinePrimitiveLineType.LineList, pose=_pose(0, 0, 4.0), thickness=2.5,
                                           scale_invariant=True, points=_points(seg), color=_color(rgb)))
        ent["lines"] = lines
        out.append(SceneEntity(**ent))
    return out
