"""CBF safety filter: the slack QP of Eq. 50 over the rows of agent/cbf.py, once per control step.

``SafetyFilter.filter`` builds the collision rows of the step (inter-AUV Eq. 39-43, obstacles and
the edges of Q Eq. 44-46), the hard velocity row (Eq. 47-49) and, with ``safety.link_range_m`` > 0,
the link rows of connectivity maintenance (agent/cbf.py), and solves Eq. 50 with the actuator box
of Table 1 (agent/qp.py: DAQP, exact; the braking fallback, ``status="fallback"`` and the
``fallbacks`` counter, if it reports no optimum). ``filter`` raises ``SafetyError`` for invalid
input only.

**Input.** The neighbours come as ``Neighbours``, the columns the controller holds (its table's
records, checked by the decoder: valid by construction, taken as they are), or in any other form
as a list of items ``(id, p_j, v_j[, margin_m[, r_j[, u_max_j]]])``, checked item by item
(``_neighbour_items``: the one checker, whose ``SafetyError`` names the field, the expected and
the found value).

**Row sources.** The collision rows come from one table, ``_SOURCES``: each source names its
kind (the first element of the keys in ``SafetyResult.active``), the pool of rows it draws from
(``max_neighbour_rows``; or ``max_obstacle_rows`` for the static rows, obstacles first, the edges
of Q in what they leave), a function giving the candidates that the activation rule keeps, each
with its h, and, where the rest of a row costs more than its h, a function giving the row of a
candidate the cap keeps (the inter-AUV rows: at N = 100 some 80 neighbours within R_s, 16 rows
kept). One loop applies to all the activation with hysteresis (Sec. 3.2: active within R_s,
released beyond R_s + ε_hys), the cap (the smallest h are kept) and the slack weight. Adding a
CBF row kind: its scalar core and rows function in agent/cbf.py, one line in ``_SOURCES`` (and a
parameter of ``filter`` if it needs new input).

**Link rows, a lower priority** (pool ``"link"``): the rows of connectivity maintenance are not
in Eq. 50. Eq. 50 is solved first as without them; where its command breaks a link row, the
link rows are solved in a QP of the same form (their own slack δ_l, weight 1, the hard velocity
row and the box) and Eq. 50 is solved again with that optimum as its nominal. Link rows that
Eq. 50's command meets change no bit. The collision rows act on the link stage's optimum exactly
as on any other nominal, so a link row gives way entirely before a collision row gives way at
all (a strict, lexicographic priority; the collision rows' guarantee holds for every nominal, so
it is unchanged), and a link row never shares the collision rows' slack.

Conventions of the filter where the paper leaves a gap (the rows' own: agent/cbf.py):

* **One slack, weighted** (Eq. 50 has one δ for all collision rows): static rows (obstacles,
  edges of Q) carry it with weight ``w = safety.static_slack_weight``, ``A u + w δ >= b``,
  inter-AUV rows with weight 1. An inter-AUV row that cannot be met (a stale neighbour whose
  inflated barrier is already violated) makes δ grow; weighted, a static row gives way by w δ
  only, at 1/w^2 times the cost, i.e. only when the static rows conflict among themselves.
* **Activation** (Sec. 3.2): a neighbour by its centre distance, an obstacle by its *surface*
  distance ``||p - p_o|| - r_o`` (a superset of the paper's centre rule, and it works for
  r_o > R_s), an edge by the distance to it.
"""

from __future__ import annotations

import math
import operator
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from agent.cbf import (EDGES, Rows, _direction, _edge_row, _inter_auv_b, _inter_auv_h, _link_row, _obstacle_row,
                       _velocity_row, braking_split, edge_distances, ray_limit, spanning_tree)
from agent.errors import SafetyError
from agent.params import SafetyParams, VehicleParams
from agent.qp import SlackQP, braking_command

__all__ = ["SafetyError", "SafetyResult", "SafetyFilter", "Neighbours", "SELF"]

SELF = "self"  # the own node's id in the filter's spanning tree (the filter knows the neighbours' ids only)


class Neighbours:
    """The neighbours of one ``SafetyFilter.filter`` call as the filter takes them without a check:
    ``items`` = [(id, p_x, p_y, v_x, v_y, margin_m, r_j, u_max_j), ...] (m, m/s; margin_m >= 0
    inflates d_safe for that row; r_j > 0, the neighbour's sensing radius, inf allowed; u_max_j > 0
    its braking bound, or None for the own; ``braking_split``), unique ids, every value finite.
    Built from columns, as the controller holds them (its neighbour table, decoded and checked on
    receipt); a list of items in any other form goes through ``_neighbour_items`` instead."""

    __slots__ = ("items",)

    def __init__(self, ids, xs, ys, vxs, vys, margins, radii, u_maxs):
        self.items = list(zip(ids, xs, ys, vxs, vys, margins, radii, u_maxs))

    @classmethod
    def _checked(cls, items: list) -> Neighbours:
        out = cls.__new__(cls)
        out.items = items
        return out


# ----------------------------------------------------------------------------- result


class SafetyResult(NamedTuple):
    """Outcome of one ``SafetyFilter.filter`` call (immutable). ``u``, ``rows`` and ``velocity``
    give ``command``, ``qp_rows`` and ``velocity_row`` as arrays, built when read."""

    command: tuple  # applied (u_x, u_y), m/s^2, inside the box
    slack: float  # δ* >= 0, m/s^2
    active: tuple  # ((kind, id), ...) of the collision rows in the QP; kinds as in _SOURCES, edge ids "x_min"...
    h: tuple  # their barrier values, aligned (m/s for neighbours, m for obstacles and edges)
    h_min: float  # smallest of h (inf if none; each row in its own unit)
    h_velocity: float  # v_max^2 - ||v||^2, m^2/s^2
    status: str  # "solved" or "fallback"
    solver_status: str  # "nominal feasible", "solved" (agent/qp.py); or why the solver found no optimum
    solve_time_s: float  # wall time of the QP (after the rows are built)
    iterations: int  # DAQP's iterations, summed over the QPs of the call (0: the nominal was feasible)
    fallback: bool  # u is the braking fallback
    truncated: int  # rows dropped by the caps (the least critical, largest h)
    qp_rows: tuple  # ((A_x, A_y, w, b), ...): A u + w δ >= b, aligned with active
    velocity_row: tuple  # (A_x, A_y, b, h): the hard row A u >= b
    links: tuple = ()  # ids of the neighbours with a link row this step (safety.link_range_m)
    link_h: tuple = ()  # their h_l (m/s), aligned
    link_slack: float = 0.0  # δ_l >= 0 of the link stage (m/s^2)

    @property
    def u(self) -> np.ndarray:
        u = np.array(self.command)
        u.setflags(write=False)
        return u

    @property
    def rows(self) -> Rows:
        r = self.qp_rows
        if not r:
            return Rows(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0))
        return Rows(np.array([x[:2] for x in r]), np.array([x[3] for x in r]), np.array(self.h),
                    np.array([x[2] for x in r]))

    @property
    def velocity(self) -> Rows:
        avx, avy, bv, hv = self.velocity_row
        return Rows(np.array(((avx, avy),)), np.array((bv,)), np.array((hv,)))


# ----------------------------------------------------------------------------- input


def _show(x):  # the found value in an error message; the field names below are format strings (item index)
    return x.tolist() if isinstance(x, np.ndarray) else x


def _pair(x, name: str, k: int = 0) -> tuple[float, float]:
    """(x0, x1) as floats from a finite pair (tuple, list, array of shape (2,))."""
    try:
        a, b = x
        a, b = float(a), float(b)
        if math.isfinite(a) and math.isfinite(b) and type(x) is not str:
            return a, b
    except (TypeError, ValueError):
        pass
    raise SafetyError(f"{name.format(k)}: expected a finite (x, y) pair, found {_show(x)!r}")


def _length(x, name: str, k: int = 0) -> float:
    """A finite number >= 0 (m)."""
    try:
        y = float(x)
        if math.isfinite(y) and y >= 0.0:
            return y
    except (TypeError, ValueError):
        pass
    raise SafetyError(f"{name.format(k)}: expected a finite number >= 0, found {_show(x)!r}")


def _items(items, name: str, fields: str, sizes: tuple) -> list:
    """The items as a list, each a tuple or list of one of ``sizes``, with unique ids (item[0])."""
    items, seen = list(items), set()
    for k, item in enumerate(items):
        if type(item) not in (tuple, list) or len(item) not in sizes:
            raise SafetyError(f"{name}[{k}]: expected {fields}, found {item!r}")
        try:
            repeated = item[0] in seen
        except TypeError:
            raise SafetyError(f"{name}[{k}]: expected a hashable id, found {item[0]!r}") from None
        if repeated:
            raise SafetyError(f"{name}[{k}]: expected a unique id, found {item[0]!r} twice")
        seen.add(item[0])
    return items


def _positive(x, name: str, k: int) -> float:
    """A number > 0 (``inf`` allowed)."""
    try:
        y = float(x)
        if y > 0.0 and not math.isnan(y):
            return y
    except (TypeError, ValueError):
        pass
    raise SafetyError(f"{name.format(k)}: expected a number > 0, found {_show(x)!r}")


def _neighbour_items(neighbours) -> Neighbours:
    """``Neighbours`` from [(id, p_j, v_j[, margin_m[, r_j[, u_max_j]]]), ...] (p_j, v_j pairs: tuple,
    list or array), checked item by item: r_j defaults to inf (j sees i), u_max_j to None (the own
    u_max), margin_m to 0; ``SafetyError`` names the first bad field, the expected and the found value."""
    items = _items(neighbours, "neighbours", "(id, p_j, v_j[, margin_m[, r_j[, u_max_j]]])", (3, 4, 5, 6))
    return Neighbours._checked([(item[0], *_pair(item[1], "neighbours[{}].p_j", k), *_pair(item[2], "neighbours[{}].v_j", k),
             _length(item[3], "neighbours[{}].margin_m", k) if len(item) >= 4 else 0.0,
             _positive(item[4], "neighbours[{}].r_j", k) if len(item) >= 5 else math.inf,
             _positive(item[5], "neighbours[{}].u_max_j", k) if len(item) == 6 and item[5] is not None else None)
            for k, item in enumerate(items)])


def _parse_obstacles(obstacles) -> list:
    """[(id, c_x, c_y, radius), ...] from [(id, center, radius), ...]."""
    items = _items(obstacles, "obstacles", "(id, center, radius)", (3,))
    return [(item[0], *_pair(item[1], "obstacles[{}].center", k), _length(item[2], "obstacles[{}].radius", k))
            for k, item in enumerate(items)]


# ----------------------------------------------------------------------------- row sources


def _neighbour_rows(f, keep, px, py, vx, vy, neighbours, obstacles):
    """Eq. 39-43 with ``braking_split``: h for every neighbour the activation keeps, b for those
    the cap keeps (``_neighbour_row``). Whether j sees i is i's copy of j's activation rule on
    its own view of the distance (Sec. 3.2: within r_j, kept up to r_j + ε_hys once seen); with
    equal radii it is i's own activation, so the split stays half and half there."""
    u_max, d_safe, eps = f._u_max, f._d_safe, f._eps_hys
    seen_by, was = set(), f._seen_by
    out = []
    for ident, qx, qy, wx, wy, margin, r_j, u_j in neighbours:
        dx, dy = px - qx, py - qy
        d = math.hypot(dx, dy)
        seen = d <= r_j or (d <= r_j + eps and ident in was)
        if seen:
            seen_by.add(ident)
        if keep(ident, d):
            u_bar, share = braking_split(u_max, u_max if u_j is None else u_j, seen)
            _, nx, ny = _direction(dx, dy, d)
            dvx, dvy = vx - wx, vy - wy
            h, s, root = _inter_auv_h(d, nx, ny, dvx, dvy, d_safe + margin, u_bar)
            out.append((ident, h, (d, nx, ny, dvx, dvy, s, root, h, u_bar, share)))
    f._seen_by = seen_by
    return out


def _neighbour_row(f, part):
    """The row (A_x, A_y, b) of a kept neighbour from ``_neighbour_rows``' part (Eq. 43)."""
    return part[1], part[2], _inter_auv_b(f._u_max, f.safety.lambda1, *part)[0]


def _ready(ident, row) -> tuple:
    """The candidate (id, h, (A_x, A_y, b)) of a scalar core's row (A_x, A_y, b, h, ...)."""
    return ident, row[3], row[:3]


def _obstacle_rows(f, keep, px, py, vx, vy, neighbours, obstacles):
    u_max, d_safe, k1, k2 = f._u_max, f._d_safe, f.safety.k1, f.safety.k2
    return [_ready(ident, _obstacle_row(px - cx, py - cy, vx, vy, r, u_max, d_safe, k1, k2))
            for ident, cx, cy, r in obstacles if keep(ident, math.hypot(cx - px, cy - py) - r)]


def _edge_rows(f, keep, px, py, vx, vy, neighbours, obstacles):
    if f._domain is None:
        return []
    u_max, margin, k1, k2 = f._u_max, f.safety.margin_m, f.safety.k1, f.safety.k2
    return [_ready(ident, _edge_row(nx, ny, dist, vx, vy, u_max, margin, k1, k2))
            for (ident, nx, ny), dist in zip(EDGES, edge_distances(px, py, f._domain)) if keep(ident, dist)]


def _link_rows(f, keep, px, py, vx, vy, neighbours, obstacles):
    """Connectivity maintenance (``safety.link_range_m`` > 0): the link rows (``link_rows``) of the
    own edges of the spanning tree of the own and every neighbour's position (``spanning_tree``,
    with the last tree's edges ``link_hysteresis_m`` shorter). The tree decides, not the distance
    (``keep`` is not used): a tree neighbour far beyond R_s is the one whose row matters."""
    if f._link_range <= 0.0 or not neighbours:
        f._tree = frozenset()
        return []
    if f.safety.link_graph == "range":  # every neighbour within R, kept up to R + hysteresis
        was, off = f._tree, f._link_range + f.safety.link_hysteresis_m
        mine = {nb[0] for nb in neighbours if (d := math.hypot(nb[1] - px, nb[2] - py)) <= f._link_range
                or (d <= off and frozenset((SELF, nb[0])) in was)}
        f._tree = frozenset(frozenset((SELF, j)) for j in mine)
    else:
        ids = [SELF] + [nb[0] for nb in neighbours]
        f._tree = spanning_tree(ids, [(px, py)] + [(nb[1], nb[2]) for nb in neighbours], f._tree,
                                f.safety.link_hysteresis_m)
        mine = {j for e in f._tree if SELF in e for j in e if j != SELF}
    u_max, link_range, lambda1 = f._u_max, f._link_range, f.safety.lambda1
    u_bar, share = braking_split(u_max, u_max, False)  # each end keeps the link alone (link_rows)
    return [_ready(ident, _link_row(px - qx, py - qy, vx - wx, vy - wy, u_max, link_range, lambda1, u_bar, share))
            for ident, qx, qy, wx, wy, *_ in neighbours if ident in mine]


_by_h = operator.itemgetter(1)  # a candidate's h: the caps keep the smallest


class _Source(NamedTuple):
    kind: str  # the kind in SafetyResult.active (link rows: SafetyResult.links)
    pool: str  # "neighbour": max_neighbour_rows slots; "static": max_obstacle_rows, slack weight w;
    # "link": max_link_rows, a QP of their own below Eq. 50 (module docstring, "Link rows")
    rows: Callable  # (filter, keep, px, py, vx, vy, neighbours, obstacles) -> [(id, h, part), ...]
    row: Callable | None = None  # (filter, part) -> (A_x, A_y, b) of a row the cap keeps; None: part is that row


#: The collision rows of Eq. 50, in QP order (module docstring, "Row sources").
_SOURCES = (
    _Source("neighbour", "neighbour", _neighbour_rows, _neighbour_row),  # Eq. 39-43
    _Source("obstacle", "static", _obstacle_rows),  # Eq. 44-46
    _Source("boundary", "static", _edge_rows),  # Eq. 44-46 on the edges of Q
    _Source("link", "link", _link_rows),  # connectivity maintenance, Eq. 39 reversed (beyond the paper)
)


# ----------------------------------------------------------------------------- filter


class SafetyFilter:
    """One agent's CBF-QP safety filter (Eq. 50): its active sets (hysteresis, Sec. 3.2) and counters
    ``fallbacks`` (braking fallbacks) and ``truncations`` (rows dropped by the caps). QP rows: the
    collision rows ``A u + w δ >= b`` (``_SOURCES``), the hard velocity row, the box
    ``-u_max <= u_x, u_y <= u_max`` (Table 1, per axis) and ``δ >= 0`` (agent/qp.py). With
    ``link_range_m`` > 0, where Eq. 50's command breaks a link row, the link rows' own QP gives
    Eq. 50 a new nominal (module docstring, "Link rows"). ``reset`` forgets the active sets and the
    last spanning tree."""

    def __init__(self, vehicle: VehicleParams, safety: SafetyParams, *, domain=None):
        if not isinstance(vehicle, VehicleParams):
            raise SafetyError(f"vehicle: expected VehicleParams, found {type(vehicle).__name__}")
        if not isinstance(safety, SafetyParams):
            raise SafetyError(f"safety: expected SafetyParams, found {type(safety).__name__}")
        self.vehicle, self.safety = vehicle, safety
        self._u_max = float(vehicle.u_max_mps2)
        self._r_on = float(vehicle.r_sense_m)
        self._eps_hys = float(safety.eps_hys_m)
        self._r_off = self._r_on + self._eps_hys
        self._d_safe = float(safety.d_safe_m) + float(safety.margin_m)
        self._slots = {"neighbour": int(safety.max_neighbour_rows), "static": int(safety.max_obstacle_rows),
                       "link": int(safety.max_link_rows)}
        self._weight = {"neighbour": 1.0, "static": float(safety.static_slack_weight), "link": 1.0}
        self._link_range = float(safety.link_range_m)
        self._tree: frozenset = frozenset()  # the last spanning tree (_link_rows), ids and SELF
        self._domain = None
        if domain is not None:
            try:
                dom = tuple(float(x) for x in domain)
            except (TypeError, ValueError):
                dom = ()
            if len(dom) != 4 or not all(math.isfinite(x) for x in dom) or not (dom[0] < dom[2] and dom[1] < dom[3]):
                raise SafetyError(f"domain: expected (xmin, ymin, xmax, ymax) with xmin < xmax, ymin < ymax, "
                                  f"finite, found {domain!r}")
            self._domain = dom
        self._qp = SlackQP(safety.slack_penalty, self._u_max)
        self._active: dict[str, set] = {src.kind: set() for src in _SOURCES}
        self._seen_by: set = set()  # neighbours that see this agent, by its copy of their rule (_neighbour_rows)
        self.fallbacks = self.truncations = 0

    def reset(self) -> None:
        """Forget the active sets and the last spanning tree (counters are kept)."""
        for active in self._active.values():
            active.clear()
        self._seen_by = set()
        self._tree = frozenset()

    def filter(self, u_nom, p, v, neighbours=(), obstacles=()) -> SafetyResult:
        """Eq. 50 for the nominal ``u_nom`` (m/s^2) at own ``p`` (m), ``v`` (m/s), each a pair
        (tuple, list or array), ``neighbours`` a ``Neighbours`` (taken as it is) or
        [(id, p_j, v_j[, margin_m[, r_j[, u_max_j]]]), ...] (checked; ``Neighbours``' fields) and
        ``obstacles`` = [(id, center (m), radius (m)), ...].
        ``SafetyError`` naming the field for invalid input; the fallback if the solver fails."""
        ux, uy = _pair(u_nom, "u_nom")
        px, py = _pair(p, "p")
        vx, vy = _pair(v, "v")
        nbrs = (neighbours if type(neighbours) is Neighbours else _neighbour_items(neighbours)).items
        obss = _parse_obstacles(obstacles)

        r_on, r_off = self._r_on, self._r_off
        keys: list = []
        rows: list = []  # (A_x, A_y, w, b) of the collision rows
        hs: list = []
        links: list = []  # (id, row, h) of the link rows
        truncated = 0
        left = dict(self._slots)
        sp = self.safety
        vel = _velocity_row(vx, vy, self.vehicle.v_max_mps, self._u_max, sp.lambda3, sp.dt_s)
        ray = sp.push_limit == "ray"
        for kind, pool, source, finish in _SOURCES:
            active = self._active[kind]  # activation with hysteresis (Sec. 3.2), the same for every kind
            sel = source(self, lambda ident, dist: dist <= r_on or (dist <= r_off and ident in active),
                         px, py, vx, vy, nbrs, obss)
            self._active[kind] = {s[0] for s in sel}
            if len(sel) > left[pool]:  # keep the most critical (smallest h), stable
                truncated += len(sel) - left[pool]
                sel = sorted(sel, key=_by_h)[:left[pool]]
            left[pool] -= len(sel)
            w = self._weight[pool]
            for ident, h, part in sel:
                ax, ay, b = part if finish is None else finish(self, part)
                if pool == "link":
                    links.append((ident, (ax, ay, w, b), h))
                    continue
                if ray:
                    b = ray_limit(ax, ay, b, vel, self._u_max)
                keys.append((kind, ident))
                rows.append((ax, ay, w, b))
                hs.append(h)
        self.truncations += truncated

        t0 = time.perf_counter()
        vel_row = (vel[0], vel[1], 0.0, vel[2])
        qp = rows + [vel_row]
        x, how, iterations = self._qp.solve(ux, uy, qp)
        link_slack = 0.0
        if links and x is not None and any(r[0] * x[0] + r[1] * x[1] < r[3] for _, r, _ in links):
            # Eq. 50's command breaks a link row: the link rows first, and their optimum is the
            # nominal of Eq. 50 (module docstring, "Link rows")
            xl, _, more = self._qp.solve(ux, uy, [r for _, r, _ in links] + [vel_row])
            iterations += more
            if xl is not None:  # (None never seen; the first answer then stays)
                um = self._u_max
                lx, ly, link_slack = min(max(xl[0], -um), um), min(max(xl[1], -um), um), max(xl[2], 0.0)
                x, how, more = self._qp.solve(lx, ly, qp)
                iterations += more
        fallback = x is None
        if fallback:
            self.fallbacks += 1
            ub = braking_command((vx, vy), u_max=self._u_max, dt=sp.dt_s).tolist()
            slack = max([(b - a0 * ub[0] - a1 * ub[1]) / w for a0, a1, w, b in rows], default=0.0)
            x = (ub[0], ub[1], slack)
        u_max = self._u_max
        return SafetyResult((min(max(x[0], -u_max), u_max), min(max(x[1], -u_max), u_max)), max(x[2], 0.0),
                            tuple(keys), tuple(hs), min(hs, default=math.inf), vel[3],
                            "fallback" if fallback else "solved", how, time.perf_counter() - t0, iterations,
                            fallback, truncated, tuple(rows), vel, tuple(i for i, _, _ in links),
                            tuple(h for _, _, h in links), link_slack)
