"""CBF safety layer: constraint rows (Eq. 39-49) and the slack QP (Eq. 50), solved exactly.

Every row is written ``A @ u >= b`` (``A`` of shape (2,), ``u`` the commanded acceleration,
m/s^2) and carries its barrier value ``h``. The rows are generated here and nowhere else:
``inter_auv_rows`` (ZCBF h_ij, Eq. 39-43, the pair's constraint split by braking
authority, ``braking_split``; half and half, Eq. 42, for equal bounds), ``obstacle_rows``
(HOCBF h_io, Eq. 44-46, surface clearance, docs/design.md §4), ``boundary_rows`` (the HOCBF of
Eq. 44-46 on each edge of the mission space Q: the paper's Q is bounded, Sec. 2.3.1, but it
states no row for it) and ``velocity_row`` (ZCBF h_v, Eq. 47-49; the paper's ``A_v u <= b_v``
stored as ``(-A_v) u >= -b_v``). ``SafetyFilter.filter`` solves Eq. 50 with the actuator box of
Table 1 once per control step. ``link_rows`` and ``spanning_tree`` (connectivity
maintenance, beyond the paper, ``safety.link_range_m``; docs/design.md §4) keep the links of the
swarm's spanning tree within a range: the braking barrier of Eq. 39 reversed.

**Row sources.** The collision rows come from one table, ``_SOURCES``: each source names its
kind (the first element of the keys in ``SafetyResult.active``), the pool of rows it draws from
(``max_neighbour_rows``; or ``max_obstacle_rows`` for the static rows, obstacles first, the edges
of Q in what they leave), a function giving the candidates that the activation rule keeps, each
with its h, and, where the rest of a row costs more than its h, a function giving the row of a
candidate the cap keeps (the inter-AUV rows: at N = 100 some 80 neighbours within R_s, 16 rows
kept). One loop applies to all the activation with hysteresis (Sec. 3.2: active within R_s,
released beyond R_s + ε_hys), the cap (the smallest h are kept) and the slack weight. Adding a
CBF row kind: its scalar core and rows function, one line in ``_SOURCES`` (and a parameter of
``filter`` if it needs new input).

**Link rows, a lower priority** (pool ``"link"``): the rows of connectivity maintenance are not
in Eq. 50. Eq. 50 is solved first as without them; where its command breaks a link row, the
link rows are solved in a QP of the same form (their own slack δ_l, weight 1, the hard velocity
row and the box) and Eq. 50 is solved again with that optimum as its nominal. Link rows that
Eq. 50's command meets change no bit. The collision rows act on
the link stage's optimum exactly as on any other nominal, so a link row gives way entirely before a collision
row gives way at all (a strict, lexicographic priority; the collision rows' guarantee holds for
every nominal, so it is unchanged), and a link row never shares the collision rows' slack.

**Solver.** Eq. 50 has three variables x = (u_x, u_y, δ) and a strictly convex objective, so its
optimum is the unique KKT point: the equality-constrained minimiser on its active set, at most
three independent rows. ``solve_qp`` tries the nominal command, the filter's recent binding sets
(the set rarely changes between steps), the sets of a greedy walk from the nominal (add the most
violated row, drop negative multipliers), then every set of at most three rows. Each candidate's
(3 + k) KKT system is solved in closed form (``_kkt_point``; ``_vertex`` for three rows nearly
dependent in its elimination) and accepted only if every KKT condition holds to 1e-10 relative
(``_kkt_exact``). If no set of this finite list passes (never seen in the tests), the command is
the **fallback**, maximum braking in the box, ``u = clip(-v / dt, -u_max, u_max)`` per axis
(``-u_max sgn(v)`` if ``dt_s = 0``), which never increases the speed: ``status="fallback"``, the
``fallbacks`` counter incremented. ``filter`` raises ``SafetyError`` for invalid input only.

*Why not OSQP* (before, the calls no recent set answered went to OSQP, and its iterate's active
set was then refined to the KKT point). ``python -m bench.safety``, 1049 constrained calls of
2000 random states at the paper's start, two runs: OSQP alone, set up once with a fixed sparsity
pattern and updated through its public API (``update`` + ``solve``, warm, polished, eps 1e-4),
takes 4.1-4.4x the time of ``solve_qp`` without recent sets (medians 112-128 us against 25-31 us),
stops at ``max_iter`` in 22 calls (2 %; each would need the fallback) and, where it reports
"solved", is off the exact optimum by up to 2.3e-3 m/s^2 (median 5e-15); 92 % of the control
steps of the paper scenarios are constrained. The exact path gives the KKT points the refinement
gave, except at degenerate vertices (a clipped row, ``b = u_max ||A||_1``, through a corner of
the box), where OSQP's dual picked a set with a zero-multiplier row and a point up to 1.5e-13
m/s^2 off the corner, and the search gives the corner: a row that does not bind changes no bit.
One path instead of two, and no reach into OSQP's internals: this module went from 1,228 lines.

Conventions where the paper leaves a gap (all conservative):

* **d <= d_safe** (Eq. 39 undefined): the square root is extended sign-preservingly,
  ``h_ij = 2 sgn(d - d_s) sqrt(u_max |d - d_s|) + Δpᵀ Δv / d``, continuous, increasing in d and
  negative inside, so the row keeps pushing the pair apart; its L_f h floors ``|d - d_s|`` at
  ``_GAP_FLOOR_M`` so it stays finite at d = d_s.
* **b clipping.** Each collision row's ``b`` is clipped to ``±cap``, ``cap = u_max ||A||_1``, the
  largest ``A @ u`` the box can deliver: below, nothing changes (every box command satisfies the
  row); above, an unattainable demand (L_f h -> -inf as d -> d_safe+ while closing) becomes "push
  at full power along A", which keeps the shared slack δ from growing without bound.
  With ``safety.push_limit = "ray"``, where the velocity row excludes that corner (the vehicle
  already moves along A near its speed bound), ``b`` is clipped further, to the largest push
  along A itself that the box and the velocity row allow (``_ray_limit``; at least 0). With the
  corner as demand, such a row is unattainable, the slack takes it, and the QP then buys A u by
  sliding along the velocity row to a box corner: at an angle θ between A and -v the sideways
  gain is sin θ per m/s^2 against a slack cost of weight p = 10^4, so the optimum sits on the
  corner on the side of sgn θ, and the sideways step turns v past A within one tick: the
  command flips between two corners every tick. Clipped to the ray, the row can be met exactly
  near alpha A, and the command is the projection of u_nom onto a set that moves continuously.
* **Sampled data.** The rows are continuous-time; the world applies them with a zero-order hold
  over ``dt_s``. The velocity row is tightened to the exact one-step condition (``velocity_row``)
  and the collision thresholds are inflated by ``margin_m`` (``SafetyParams``).
* **One slack, weighted** (Eq. 50 has one δ for all collision rows): static rows (obstacles,
  edges of Q) carry it with weight ``w = safety.static_slack_weight``, ``A u + w δ >= b``,
  inter-AUV rows with weight 1. An inter-AUV row that cannot be met (a stale neighbour whose
  inflated barrier is already violated) makes δ grow; weighted, a static row gives way by w δ
  only, at 1/w^2 times the cost, i.e. only when the static rows conflict among themselves.
* **Coincident points** (d < ``_DIR_EPS_M``): the unit direction is undefined; ``A = (1, 0)``.
* **Activation** (Sec. 3.2): a neighbour by its centre distance, an obstacle by its *surface*
  distance ``||p - p_o|| - r_o`` (a superset of the paper's centre rule, and it works for
  r_o > R_s), an edge by the distance to it.
"""

from __future__ import annotations

import itertools
import math
import operator
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from agent.params import SafetyParams, VehicleParams

__all__ = ["SafetyError", "Rows", "SafetyResult", "SafetyFilter", "solve_qp", "inter_auv_barrier", "inter_auv_rows",
           "braking_split", "obstacle_barrier", "obstacle_rows", "velocity_row", "boundary_rows", "braking_command",
           "link_rows", "spanning_tree", "SELF"]

_GAP_FLOOR_M = 1.0e-9  # floor on |d - d_safe| inside L_f h_ij (m)
_ROOT_FLOOR = math.sqrt(_GAP_FLOOR_M)
_DIR_EPS_M = 1.0e-9  # below this distance the unit direction is undefined (m)
_VEL_CAP_FRACTION = 0.999  # hard velocity row demands at most this share of full braking
_KKT_TOL = 1.0e-10  # KKT check of a candidate: multipliers and row residuals (relative)
_DEP_TOL = 1.0e-10  # a candidate active set is (nearly) dependent below this det / prod(diag)
_ACTIVE_TOL = 1.0e-7  # a row is binding at the solution if its relative residual is below this
_RECENT_SETS = 4  # the filter tries this many recent binding sets first
#: keys of the rows after the collision rows (velocity, box, slack), as in ``SafetyResult``
SELF = "self"  # the own node's id in spanning_tree's edges (the filter knows the neighbours' ids only)
_FIXED_ROW_KEYS = [("velocity", 0), ("box", "x_lo"), ("box", "x_hi"), ("box", "y_lo"), ("box", "y_hi"), ("slack", 0)]


class SafetyError(ValueError):
    """Invalid input to the safety layer; the message names the argument."""


@dataclass(frozen=True, slots=True)
class Rows:
    """Rows ``A @ u >= b``: ``A`` (n, 2) (unit normals for collision rows), ``b`` (n,) in m/s^2 (m^2/s^3
    for the velocity row), barrier values ``h`` (n,) (m/s for h_ij, m for h_io, m^2/s^2 for h_v)."""

    A: np.ndarray
    b: np.ndarray
    h: np.ndarray
    w: np.ndarray | None = None  # slack weight of each collision row (A u + w δ >= b); None: 1


# ----------------------------------------------------------------------------- rows


def _direction(dx: float, dy: float, d: float | None = None) -> tuple[float, float, float]:
    """(d, n_x, n_y): the length of (dx, dy) (``d`` if the caller has it) and its unit direction,
    (1, 0) when d < ``_DIR_EPS_M`` (coincident points; the callers divide by ``max(d, _DIR_EPS_M)``)."""
    if d is None:
        d = math.hypot(dx, dy)
    if d < _DIR_EPS_M:
        return d, 1.0, 0.0
    return d, dx / d, dy / d


def braking_split(u_i: float, u_j: float, seen: bool = True) -> tuple[float, float]:
    """(ū, share) of the pair (i, j) for agent i: the braking bound ū of its barrier h_ij (Eq. 39
    with ū for u_max, m/s^2) and the share of the pair's constraint (Eq. 41) it takes (Eq. 42-43
    with ``share`` for 1/2), after Wang, Ames and Egerstedt (IEEE T-RO 2017).

    Eq. 39, ``2 sqrt(u_max (d - d_s)) = sqrt(2 (u_max + u_max)(d - d_s))``, is the closing speed
    the pair can still cancel within the gap d - d_s when *both* brake at u_max along Δp: the
    relative deceleration is the sum of the two bounds. With bounds u_i, u_j it is u_i + u_j,
    so ū = (u_i + u_j) / 2, and Eq. 41 is split in proportion to authority,
    ``share = u_i / (u_i + u_j)``: i's row A u_i >= -share (L_f h + λ1 h) and j's
    A_ji u_j >= -(1 - share) (L_f h + λ1 h) (A_ji = -A_ij, the same h_ij) add up to Eq. 41, and
    each vehicle's demand is its own fraction of the relative braking. ``seen = False`` (j cannot
    see i, d > r_j): j does not brake for i, so i takes the whole constraint (share 1) with the
    relative deceleration it alone delivers, u_i: ū = u_i / 2. Equal bounds, both seeing:
    ū = u_i and share = 1/2 exactly (Eq. 39, 42 as printed, bit for bit)."""
    if not seen:
        return 0.5 * u_i, 1.0
    return 0.5 * (u_i + u_j), u_i / (u_i + u_j)


def _inter_auv_row(dpx, dpy, dvx, dvy, u_max, d_safe, lambda1, u_bar, share):
    """One inter-AUV row (A_x, A_y, b, h, L_f h) for Δp = (dpx, dpy), Δv = (dvx, dvy): Eq. 39-43
    with the braking bound ``u_bar`` in h_ij and ``share`` of Eq. 41 (``braking_split``); ``u_max``
    (own box) clips b. See ``inter_auv_barrier`` and ``inter_auv_rows``. In two parts, h
    (``_inter_auv_h``) and b (``_inter_auv_b``): the filter computes b only for the rows its cap keeps."""
    d, nx, ny = _direction(dpx, dpy)
    h, s, root = _inter_auv_h(d, nx, ny, dvx, dvy, d_safe, u_bar)
    b, lfh = _inter_auv_b(u_max, lambda1, d, nx, ny, dvx, dvy, s, root, h, u_bar, share)
    return nx, ny, b, h, lfh


def _inter_auv_h(d, nx, ny, dvx, dvy, d_safe, u_bar):
    """(h_ij, s, sqrt(ū |d - d_s|)) of Eq. 39 at distance ``d`` along the unit normal (nx, ny)
    (``_direction``), s = Δpᵀ Δv / d the range rate (m/s)."""
    s = nx * dvx + ny * dvy
    gap = d - d_safe
    root = math.sqrt(u_bar * abs(gap))
    return (2.0 * root if gap >= 0.0 else -2.0 * root) + s, s, root  # Eq. 39, extended for d < d_safe


def _inter_auv_b(u_max, lambda1, d, nx, ny, dvx, dvy, s, root, h, u_bar, share):
    """(b, L_f h_ij) of Eq. 43 from ``_inter_auv_h``'s parts, b clipped to ±u_max ||A||_1."""
    lfh = u_bar * s / max(root, _ROOT_FLOOR * math.sqrt(u_bar)) + (dvx * dvx + dvy * dvy - s * s) / max(d, _DIR_EPS_M)
    cap = u_max * (abs(nx) + abs(ny))
    return min(max(-share * (lfh + lambda1 * h), -cap), cap), lfh


def _link_row(dpx, dpy, dvx, dvy, u_max, link_range, lambda1, u_bar, share):
    """One link row (A_x, A_y, b, h, L_f h) for Δp = p_i - p_j = (dpx, dpy), Δv = (dvx, dvy): the
    braking barrier of Eq. 39 reversed, the pair able to stop separating before the range R,

        h_l = 2 sgn(R - d) sqrt(ū |R - d|) - Δpᵀ Δv / d,

    (h_l >= 0: separating at s = Δpᵀ Δv / d > 0, the pair stops within R - d when it brakes the
    separation at 2 ū), L_f h_l = -ū s / sqrt(ū |R - d|) - (||Δv||^2 - s^2) / d, and Eq. 41-43 with
    the normal reversed: A = -Δpᵀ / d, b = -share (L_f h_l + λ1 h_l), clipped to ``±u_max ||A||_1``."""
    d, nx, ny = _direction(dpx, dpy)
    s = nx * dvx + ny * dvy  # separation rate (m/s)
    gap = link_range - d
    root = math.sqrt(u_bar * abs(gap))
    h = (2.0 * root if gap >= 0.0 else -2.0 * root) - s
    lfh = -u_bar * s / max(root, _ROOT_FLOOR * math.sqrt(u_bar)) - (dvx * dvx + dvy * dvy - s * s) / max(d, _DIR_EPS_M)
    cap = u_max * (abs(nx) + abs(ny))
    return -nx, -ny, min(max(-share * (lfh + lambda1 * h), -cap), cap), h, lfh


def _obstacle_row(dpx, dpy, vx, vy, radius, u_max, d_safe, k1, k2):
    """One obstacle row (A_x, A_y, b, h, L_f h, L_f^2 h) for p_i - p_o = (dpx, dpy): Eq. 44-46."""
    d, nx, ny = _direction(dpx, dpy)
    h = d - (radius + d_safe)
    lfh = nx * vx + ny * vy
    lf2h = (vx * vx + vy * vy - lfh * lfh) / max(d, _DIR_EPS_M)
    cap = u_max * (abs(nx) + abs(ny))
    return nx, ny, min(max(-(lf2h + (k1 + k2) * lfh + k1 * k2 * h), -cap), cap), h, lfh, lf2h


def _edge_row(nx, ny, dist, vx, vy, u_max, margin, k1, k2):
    """One domain-edge row (A_x, A_y, b, h, L_f h): Eq. 44-46 for h_e = n_eᵀ p - c_e - margin
    (``dist`` = n_eᵀ p - c_e, the distance inside the edge; L_f^2 h_e = 0 for a straight edge)."""
    h = dist - margin
    lfh = nx * vx + ny * vy
    cap = u_max * (abs(nx) + abs(ny))
    return nx, ny, min(max(-((k1 + k2) * lfh + k1 * k2 * h), -cap), cap), h, lfh


def _velocity_row(vx, vy, v_max, u_max, lambda3, dt):
    """The velocity row (A_x, A_y, b, h): Eq. 47-49, see ``velocity_row``."""
    h = v_max * v_max - (vx * vx + vy * vy)
    b_v = lambda3 * h
    if dt > 0.0:
        b_v = min(b_v, h / dt - 2.0 * dt * u_max * u_max)
    return -2.0 * vx, -2.0 * vy, min(-b_v, _VEL_CAP_FRACTION * 2.0 * u_max * (abs(vx) + abs(vy))), h


_EDGES = (("x_min", 1.0, 0.0), ("x_max", -1.0, 0.0), ("y_min", 0.0, 1.0), ("y_max", 0.0, -1.0))


def _ray_limit(ax: float, ay: float, b: float, vel: tuple, u_max: float) -> float:
    """``b`` of a collision row (A = (``ax``, ``ay``), unit) under ``safety.push_limit = "ray"``:
    unchanged unless the velocity row ``vel`` = (c_x, c_y, b_v, h_v), c u >= b_v, excludes the
    box corner u_max (sgn A_x, sgn A_y) that delivers A u = u_max ||A||_1; then at most the
    largest alpha >= 0 with alpha A inside the box (alpha <= u_max / ||A||_inf) and the velocity
    row (alpha c A >= b_v). See the module docstring, "b clipping"."""
    cx, cy, bv = vel[0], vel[1], vel[2]
    if b <= 0.0 or cx * math.copysign(u_max, ax) + cy * math.copysign(u_max, ay) >= bv:
        return b
    alpha = u_max / max(abs(ax), abs(ay))
    ca = cx * ax + cy * ay
    if ca < 0.0:
        alpha = min(alpha, bv / ca)
    return min(b, max(alpha, 0.0))


def _edge_distances(px: float, py: float, domain) -> tuple:
    xmin, ymin, xmax, ymax = domain
    return px - xmin, xmax - px, py - ymin, ymax - py


def _as_rows(out) -> Rows:
    if not out:
        return Rows(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    arr = np.array([o[:4] for o in out])
    return Rows(arr[:, :2], arr[:, 2].copy(), arr[:, 3].copy())


def _points(x) -> list:
    return np.asarray(x, dtype=float).reshape(-1, 2).tolist()


def inter_auv_barrier(dp, dv, *, u_max: float, d_safe: float) -> tuple[np.ndarray, np.ndarray]:
    """h_ij (Eq. 39, m/s) and L_f h_ij (after Eq. 43, m/s^2: the derivative along Eq. 10 with u = 0),
    ``L_f h = u_max Δpᵀ Δv / (sqrt(u_max (d - d_s)) d) + ||Δv||^2 / d - (Δpᵀ Δv)^2 / d^3``, for
    ``dp = p_i - p_j`` (m) and ``dv = v_i - v_j`` (m/s) of shape (n, 2); extended to d <= d_s as
    the module docstring says, always finite."""
    out = [_inter_auv_row(a[0], a[1], w[0], w[1], u_max, d_safe, 0.0, u_max, 0.5)
           for a, w in zip(_points(dp), _points(dv))]
    return np.array([o[3] for o in out]), np.array([o[4] for o in out])


def _per_neighbour(x, n: int, name: str) -> list:
    X = np.asarray(x, dtype=float).reshape(-1).tolist()
    X = X * n if np.ndim(x) == 0 else X
    if len(X) != n:
        raise SafetyError(f"{name}: expected a number or {n} values (one per neighbour), found {len(X)}")
    return X


def inter_auv_rows(p_i, v_i, p_j, v_j, *, u_max: float, d_safe, lambda1: float, u_max_j=None, seen=True) -> Rows:
    """Inter-AUV ZCBF rows (Eq. 39-43) for own ``p_i`` (m), ``v_i`` (m/s) and neighbours ``p_j``,
    ``v_j`` of shape (n, 2): ``A_ij = Δpᵀ / ||Δp||``, ``b_ij = -share (L_f h + λ1 h)`` (Eq. 43;
    ``braking_split``: share = u_max / (u_max + u_max_j), 1 where the neighbour cannot see i,
    h_ij with ū for u_max) clipped to ``±u_max ||A||_1``, ``h`` = h_ij (m/s). ``d_safe`` (m),
    ``u_max_j`` (m/s^2, None: ``u_max``, the half-and-half split of Eq. 42) and ``seen`` (bool): one
    value or one per neighbour (the robust agent inflates each d_safe by its staleness margin)."""
    (px, py), (vx, vy) = _points(p_i)[0], _points(v_i)[0]
    P, V = _points(p_j), _points(v_j)
    D = _per_neighbour(d_safe, len(P), "d_safe")
    Uj = _per_neighbour(u_max if u_max_j is None else u_max_j, len(P), "u_max_j")
    S = _per_neighbour(seen, len(P), "seen")
    return _as_rows([_inter_auv_row(px - q[0], py - q[1], vx - w[0], vy - w[1], u_max, d, lambda1,
                                    *braking_split(u_max, uj, bool(sn)))
                     for q, w, d, uj, sn in zip(P, V, D, Uj, S)])


def link_rows(p_i, v_i, p_j, v_j, *, u_max: float, link_range: float, lambda1: float) -> Rows:
    """Link rows of connectivity maintenance (beyond the paper) for own ``p_i`` (m), ``v_i`` (m/s) and
    the tree neighbours ``p_j``, ``v_j`` of shape (n, 2): ``A = -Δpᵀ / ||Δp||``,
    ``b = -(L_f h_l + λ1 h_l)`` clipped to ``±u_max ||A||_1``, ``h`` = h_l (m/s; ``_link_row``) with
    ū = u_max / 2 and the whole constraint (``braking_split`` with ``seen = False``): each end keeps
    the link alone, since its partner's tree may differ while their tables converge, and the
    relative braking it can count on is its own. ``link_range`` R in m."""
    (px, py), (vx, vy) = _points(p_i)[0], _points(v_i)[0]
    u_bar, share = braking_split(u_max, u_max, False)
    return _as_rows([_link_row(px - q[0], py - q[1], vx - w[0], vy - w[1], u_max, link_range, lambda1, u_bar, share)
                     for q, w in zip(_points(p_j), _points(v_j))])


def spanning_tree(ids, points, previous=frozenset(), hysteresis: float = 0.0) -> frozenset:
    """The edges (frozensets of two ids) of a minimum spanning tree of the complete graph on
    ``points`` (n, 2) (m) with ``ids``, edge weight the distance, less ``hysteresis`` (m) for the
    edges in ``previous`` (so a tree is replaced only by one shorter by more than that). Prim's
    algorithm from the first point, ties to the lowest index: the same points in the same order
    give the same tree, so agents whose tables agree compute the same tree. A minimum spanning
    tree's longest edge is the shortest range at which the disk graph of the points is connected,
    so keeping its edges within a range keeps that graph connected with the fewest constraints."""
    ids = list(ids)
    n = len(ids)
    if n < 2:
        return frozenset()
    P = np.asarray(points, dtype=float).reshape(n, 2)
    W = np.hypot(P[:, None, 0] - P[None, :, 0], P[:, None, 1] - P[None, :, 1])
    if hysteresis > 0.0 and previous:
        index = {ident: k for k, ident in enumerate(ids)}
        for e in previous:
            a, b = tuple(e)
            if a in index and b in index:
                W[index[a], index[b]] -= hysteresis
                W[index[b], index[a]] -= hysteresis
    done = np.zeros(n, dtype=bool)
    done[0] = True
    best, parent = W[0].copy(), np.zeros(n, dtype=np.int64)
    edges = []
    for _ in range(n - 1):
        k = int(np.argmin(np.where(done, np.inf, best)))
        edges.append(frozenset((ids[k], ids[int(parent[k])])))
        done[k] = True
        closer = ~done & (W[k] < best)
        best[closer], parent[closer] = W[k][closer], k
    return frozenset(edges)


def obstacle_barrier(p_i, v_i, centers, radii, *, d_safe: float):
    """(h, L_f h, L_f^2 h, A) of static circular obstacles (Eq. 44-46), ``centers`` (n, 2) and
    ``radii`` (n,) in m: ``h_io = ||p_i - p_o|| - (r_o + d_safe)`` (m, surface clearance),
    ``L_f h = (p_i - p_o)ᵀ v_i / ||p_i - p_o||`` (m/s) and
    ``L_f^2 h = ||v_i||^2 / ||p_i - p_o|| - ((p_i - p_o)ᵀ v_i)^2 / ||p_i - p_o||^3`` (m/s^2)."""
    out = _obstacle_all(p_i, v_i, centers, radii, 1.0, d_safe, 0.0, 0.0)
    if not out:
        z = np.zeros(0)
        return z, z, z, np.zeros((0, 2))
    arr = np.array(out)
    return arr[:, 3], arr[:, 4], arr[:, 5], arr[:, :2]


def _obstacle_all(p_i, v_i, centers, radii, u_max, d_safe, k1, k2):
    (px, py), (vx, vy) = _points(p_i)[0], _points(v_i)[0]
    R = np.asarray(radii, dtype=float).reshape(-1).tolist()
    return [_obstacle_row(px - c[0], py - c[1], vx, vy, r, u_max, d_safe, k1, k2) for c, r in zip(_points(centers), R)]


def obstacle_rows(p_i, v_i, centers, radii, *, u_max: float, d_safe: float, k1: float, k2: float) -> Rows:
    """Obstacle HOCBF rows (Eq. 46): ``A_io = (p_i - p_o)ᵀ / ||p_i - p_o||``,
    ``b_io = -(L_f^2 h + (k1 + k2) L_f h + k1 k2 h)`` (m/s^2), b clipped to ``±u_max ||A||_1``.
    ``h`` is h_io (m)."""
    return _as_rows(_obstacle_all(p_i, v_i, centers, radii, u_max, d_safe, k1, k2))


def boundary_rows(p_i, v_i, domain, *, u_max: float, margin: float, k1: float, k2: float) -> Rows:
    """Domain-edge HOCBF rows, one per edge of ``domain`` = (xmin, ymin, xmax, ymax) (m), in the
    order x_min, x_max, y_min, y_max: ``A_e = n_eᵀ`` (the inward normal),
    ``b_e = -((k1 + k2) L_f h_e + k1 k2 h_e)`` (m/s^2; Eq. 46 with L_f^2 h_e = 0), b clipped to
    ``±u_max ||A||_1``; ``h_e`` = distance inside the edge minus ``margin`` (m)."""
    (px, py), (vx, vy) = _points(p_i)[0], _points(v_i)[0]
    return _as_rows([_edge_row(nx, ny, d, vx, vy, u_max, margin, k1, k2)
                     for (_, nx, ny), d in zip(_EDGES, _edge_distances(px, py, domain))])


def velocity_row(v_i, *, v_max: float, u_max: float, lambda3: float, dt: float = 0.0) -> Rows:
    """Speed ZCBF row (Eq. 47-49): the paper's ``A_v u <= b_v``, ``A_v = 2 v_iᵀ``,
    ``b_v = λ3 (v_max^2 - ||v_i||^2)`` (Eq. 48-49), stored as ``A = -2 v_iᵀ``, ``b = -b_v``
    (m^2/s^3); ``h = v_max^2 - ||v||^2``. Sampled data (``dt > 0``, s): under a zero-order hold
    ``||v + u dt||^2 = ||v||^2 + 2 dt vᵀu + dt^2 ||u||^2`` and ``||u||^2 <= 2 u_max^2`` in the box, so
    ``b_v = min(λ3 h, h / dt - 2 dt u_max^2)`` guarantees ``||v_{k+1}|| <= v_max`` for every box
    command satisfying the row (the second term binds only within ~1e-3 v_max of the limit);
    ``dt = 0`` gives the paper's row. The row is hard, so ``-b_v`` is capped at
    ``_VEL_CAP_FRACTION`` of the largest braking the box can deliver, ``2 u_max ||v||_1`` (binding
    only when ``||v||`` is well above ``v_max``)."""
    ax, ay, b, h = _velocity_row(*_points(v_i)[0], v_max, u_max, lambda3, dt)
    return Rows(np.array([[ax, ay]]), np.array([b]), np.array([h]))


def braking_command(v_i, *, u_max: float, dt: float = 0.0) -> np.ndarray:
    """Maximum-braking command inside the box (m/s^2): ``clip(-v / dt, -u_max, u_max)`` per
    axis, or ``-u_max sgn(v)`` when ``dt = 0``. Never increases any velocity component's size."""
    v = np.asarray(v_i, dtype=float).reshape(2)
    if dt > 0.0:
        return np.clip(-v / dt, -u_max, u_max)
    return -u_max * np.sign(v)


# ----------------------------------------------------------------------------- the QP


def _kkt_point(ux: float, uy: float, ip: float, rows: list, S) -> tuple | None:
    """Equality-constrained minimiser of Eq. 50 with the rows ``S`` binding, and their multipliers:
    ``(x0, x1, x2, lam)``, or None if those rows are (nearly) dependent. ``rows`` as in ``solve_qp``;
    Hessian H = diag(2, 2, 2p), ``ip = 1 / p``. Stationarity ``H x + f = G_Sᵀ λ`` gives
    ``x = (û + G_S[:, :2]ᵀ λ / 2, ip G_S[:, 2]ᵀ λ / 2)`` and ``M λ = g_S - G_S (û, 0)``,
    ``M = G_S H⁻¹ G_Sᵀ`` (k x k, k <= 3, inverted by cofactors): the (3 + k) KKT system eliminated
    by hand, plus one step of iterative refinement on ``G_S x = g_S`` (for large ``û``)."""
    k = len(S)
    if k == 0:
        return ux, uy, 0.0, ()
    if k == 1:
        a0, a1, a2, ga, _ = rows[S[0]]
        m00 = 0.5 * (a0 * a0 + a1 * a1 + ip * a2 * a2)
        if not m00 > 0.0:
            return None
        x0, x1, x2, l0 = ux, uy, 0.0, 0.0
        for _ in (0, 1):  # solve, then one refinement step
            d0 = (ga - a0 * x0 - a1 * x1 - a2 * x2) / m00
            x0 += 0.5 * d0 * a0
            x1 += 0.5 * d0 * a1
            x2 += 0.5 * ip * d0 * a2
            l0 += d0
        return x0, x1, x2, (l0,)
    if k == 2:
        a0, a1, a2, ga, _ = rows[S[0]]
        b0, b1, b2, gb, _ = rows[S[1]]
        m00 = 0.5 * (a0 * a0 + a1 * a1 + ip * a2 * a2)
        m01 = 0.5 * (a0 * b0 + a1 * b1 + ip * a2 * b2)
        m11 = 0.5 * (b0 * b0 + b1 * b1 + ip * b2 * b2)
        det = m00 * m11 - m01 * m01
        if not det > _DEP_TOL * m00 * m11:
            return None
        i00, i01, i11 = m11 / det, -m01 / det, m00 / det
        x0, x1, x2, l0, l1 = ux, uy, 0.0, 0.0, 0.0
        for _ in (0, 1):
            e0 = ga - a0 * x0 - a1 * x1 - a2 * x2
            e1 = gb - b0 * x0 - b1 * x1 - b2 * x2
            d0 = i00 * e0 + i01 * e1
            d1 = i01 * e0 + i11 * e1
            x0 += 0.5 * (d0 * a0 + d1 * b0)
            x1 += 0.5 * (d0 * a1 + d1 * b1)
            x2 += 0.5 * ip * (d0 * a2 + d1 * b2)
            l0 += d0
            l1 += d1
        return x0, x1, x2, (l0, l1)
    if k == 3:
        a0, a1, a2, ga, _ = rows[S[0]]
        b0, b1, b2, gb, _ = rows[S[1]]
        c0, c1, c2, gc, _ = rows[S[2]]
        m00 = 0.5 * (a0 * a0 + a1 * a1 + ip * a2 * a2)
        m01 = 0.5 * (a0 * b0 + a1 * b1 + ip * a2 * b2)
        m02 = 0.5 * (a0 * c0 + a1 * c1 + ip * a2 * c2)
        m11 = 0.5 * (b0 * b0 + b1 * b1 + ip * b2 * b2)
        m12 = 0.5 * (b0 * c0 + b1 * c1 + ip * b2 * c2)
        m22 = 0.5 * (c0 * c0 + c1 * c1 + ip * c2 * c2)
        i00 = m11 * m22 - m12 * m12  # cofactors of the symmetric 3x3 matrix
        i01 = m02 * m12 - m01 * m22
        i02 = m01 * m12 - m02 * m11
        det = m00 * i00 + m01 * i01 + m02 * i02
        if not det > _DEP_TOL * m00 * m11 * m22:
            return _vertex(ux, uy, ip, rows, S)
        i11 = (m00 * m22 - m02 * m02) / det
        i12 = (m01 * m02 - m00 * m12) / det
        i22 = (m00 * m11 - m01 * m01) / det
        i00, i01, i02 = i00 / det, i01 / det, i02 / det
        x0, x1, x2, l0, l1, l2 = ux, uy, 0.0, 0.0, 0.0, 0.0
        for _ in (0, 1):
            e0 = ga - a0 * x0 - a1 * x1 - a2 * x2
            e1 = gb - b0 * x0 - b1 * x1 - b2 * x2
            e2 = gc - c0 * x0 - c1 * x1 - c2 * x2
            d0 = i00 * e0 + i01 * e1 + i02 * e2
            d1 = i01 * e0 + i11 * e1 + i12 * e2
            d2 = i02 * e0 + i12 * e1 + i22 * e2
            x0 += 0.5 * (d0 * a0 + d1 * b0 + d2 * c0)
            x1 += 0.5 * (d0 * a1 + d1 * b1 + d2 * c1)
            x2 += 0.5 * ip * (d0 * a2 + d1 * b2 + d2 * c2)
            l0 += d0
            l1 += d1
            l2 += d2
        return x0, x1, x2, (l0, l1, l2)
    return None


def _vertex(ux: float, uy: float, ip: float, rows: list, S) -> tuple | None:
    """``_kkt_point`` for three rows nearly dependent in M but not in x (a static row's δ coefficient w
    shows in M only as ip w^2): the vertex ``G_S x = g_S``, ``G_Sᵀ λ = H x + f`` by LU, None if singular."""
    G = np.array([rows[i][:3] for i in S])
    g = np.array([rows[i][3] for i in S])
    if not np.linalg.cond(G) < 1.0e12:
        return None
    x = np.linalg.solve(G, g)
    x += np.linalg.solve(G, g - G @ x)
    lam = np.linalg.solve(G.T, [2.0 * (x[0] - ux), 2.0 * (x[1] - uy), 2.0 * x[2] / ip])
    return float(x[0]), float(x[1]), float(x[2]), tuple(lam.tolist())


def _worst_row(rows: list, x0: float, x1: float, x2: float):
    """Index of the row ``x`` violates most (relative residual) beyond the KKT tolerance, or None. A
    static row (slack weight w < 1) is checked to w times it: its slack (residual / w) as accurate."""
    worst, worst_r = None, 0.0
    for i, (g0, g1, g2, g, s) in enumerate(rows):
        r = g0 * x0 + g1 * x1 + g2 * x2 - g
        if r < -_KKT_TOL * (s * g2 if 0.0 < g2 < 1.0 else s) and r / s < worst_r:
            worst, worst_r = i, r / s
    return worst


def _kkt_exact(ux: float, uy: float, ip: float, rows: list, S) -> tuple | None:
    """The KKT point of Eq. 50 with exactly the rows ``S`` binding, ``(x0, x1, x2)``, if it
    satisfies every KKT condition (multipliers >= 0, every row feasible, to ~1e-10 relative);
    else None. The QP is strictly convex, so such a point is its unique optimum."""
    out = _kkt_point(ux, uy, ip, rows, S)
    if out is None:
        return None
    x0, x1, x2, lam = out
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
        return None
    if lam and min(lam) < -_KKT_TOL * max(1.0, max(map(abs, lam))):
        return None
    return None if _worst_row(rows, x0, x1, x2) is not None else (x0, x1, x2)


def _search(ux, uy, ip, rows):
    """Candidate active sets of Eq. 50 when no recent set fits (module docstring, "Solver")."""
    S, x = [], (ux, uy, 0.0)
    for _ in range(len(rows)):  # greedy walk: add the most violated row, drop negative multipliers
        worst = _worst_row(rows, *x)
        if worst is None or worst in S:
            break
        S.append(worst)
        out = _kkt_point(ux, uy, ip, rows, S)
        while out is not None and out[3] and min(out[3]) < 0.0:
            del S[out[3].index(min(out[3]))]
            out = _kkt_point(ux, uy, ip, rows, S)
        if out is None:
            break
        x = out[:3]
        yield tuple(S)
    r = [(g0 * ux + g1 * uy - g) / s for g0, g1, _, g, s in rows]
    order = sorted(range(len(rows)), key=r.__getitem__)  # most violated at the nominal first
    for k in (1, 2, 3):  # every set of at most three rows: the search is finite
        yield from itertools.combinations(order, k)


def solve_qp(ux: float, uy: float, penalty: float, rows: list, first=()) -> tuple:
    """The optimum of Eq. 50, ``min ||u - û||^2 + p δ^2`` s.t. ``g0 u_x + g1 u_y + g2 δ >= g`` for
    every ``(g0, g1, g2, g, s)`` of ``rows`` (``s = max(1, |g|)`` scales the tolerances; the box
    and ``δ >= 0`` are rows too), exact to rounding.

    Returns ``(x, S, how, tried)``: ``x = (u_x, u_y, δ)``, the indices ``S`` of the rows binding
    in its KKT system, ``how`` one of "nominal feasible", "active set reused" (a set of
    ``first``, the recent binding sets, tried before the search) and "active-set search", and
    the number of KKT systems solved; ``x`` and ``S`` are None if no candidate set passes the
    KKT check (``how`` then says so)."""
    if all(g0 * ux + g1 * uy >= g for g0, g1, _, g, _ in rows):  # the nominal is feasible (exactly)
        return (ux, uy, 0.0), (), "nominal feasible", 0
    ip, tried = 1.0 / penalty, set()
    for S in first:  # distinct sets
        S = tuple(sorted(S))
        tried.add(S)
        x = _kkt_exact(ux, uy, ip, rows, S)
        if x is not None:
            return x, S, "active set reused", len(tried)
    for S in _search(ux, uy, ip, rows):
        S = tuple(sorted(S))
        if S not in tried:
            tried.add(S)
            x = _kkt_exact(ux, uy, ip, rows, S)
            if x is not None:
                return x, S, "active-set search", len(tried)
    return None, None, f"no active set passed the KKT check ({len(tried)} tried)", len(tried)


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
    solver_status: str  # how: "nominal feasible", "active set reused", "active-set search"; or why it fell back
    solve_time_s: float  # wall time of the QP (after the rows are built)
    kkt_solves: int  # candidate active sets tried
    fallback: bool  # u is the braking fallback
    truncated: int  # rows dropped by the caps (the least critical, largest h)
    qp_rows: tuple  # ((A_x, A_y, w, b, scale), ...): A u + w δ >= b, aligned with active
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


def _parse_neighbours(neighbours) -> list:
    """[(id, p_jx, p_jy, v_jx, v_jy, margin_m, r_j, u_max_j), ...] from
    [(id, p_j, v_j[, margin_m[, r_j[, u_max_j]]]), ...]; r_j defaults to inf (j sees i),
    u_max_j to None (the own u_max). The controller's form is checked by columns
    (``_neighbour_columns``); anything else, or any value it cannot pass, goes item by item,
    which names the first bad field."""
    fast = _neighbour_columns(neighbours)
    return fast if fast is not None else _neighbour_items(neighbours)


def _neighbour_items(neighbours) -> list:
    """``_parse_neighbours`` item by item: every form, and the error naming the first bad field."""
    items = _items(neighbours, "neighbours", "(id, p_j, v_j[, margin_m[, r_j[, u_max_j]]])", (3, 4, 5, 6))
    return [(item[0], *_pair(item[1], "neighbours[{}].p_j", k), *_pair(item[2], "neighbours[{}].v_j", k),
             _length(item[3], "neighbours[{}].margin_m", k) if len(item) >= 4 else 0.0,
             _positive(item[4], "neighbours[{}].r_j", k) if len(item) >= 5 else math.inf,
             _positive(item[5], "neighbours[{}].u_max_j", k) if len(item) == 6 and item[5] is not None else None)
            for k, item in enumerate(items)]


def _neighbour_columns(neighbours) -> list | None:
    """``_parse_neighbours`` of full items (tuples or lists of six) whose every value passes,
    checked by columns in C: at N = 100 some 99 neighbours a step, where the item-by-item
    checks cost a third of the filter call (``python -m bench.control --scenario
    scenarios/swarm_100.toml``). One sum over the positions, velocities and margins is finite
    only if each of them is a finite number (a sum overflowing to inf just takes the item path);
    then the margins' minimum, the radii (> 0, inf allowed: their sum is NaN if one is NaN) and
    the braking bounds given. None: the item path decides (and raises). The values are kept as
    given (a number that is not a float computes as its float)."""
    n = len(neighbours)
    try:
        if not n or not set(map(type, neighbours)) <= _SEQUENCES or set(map(len, neighbours)) != _SIX:
            return None if n else []
        ids, ps, vs, ms, rs, us = zip(*neighbours)
        if set(map(len, ps)) != _TWO or set(map(len, vs)) != _TWO or len(set(ids)) != n:
            return None
        xs, ys = zip(*ps)
        wxs, wys = zip(*vs)
        if not math.isfinite(sum(xs) + sum(ys) + sum(wxs) + sum(wys) + sum(ms)) or min(ms) < 0.0:
            return None
        total = sum(rs)
        if total != total or not min(rs) > 0.0:
            return None
        if us.count(None) != n:
            given = [u for u in us if u is not None]
            total = sum(given)
            if total != total or not min(given) > 0.0:
                return None
    except (TypeError, ValueError):
        return None
    return list(zip(ids, xs, ys, wxs, wys, ms, rs, us))


_SEQUENCES, _SIX, _TWO = frozenset((tuple, list)), {6}, {2}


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
            for (ident, nx, ny), dist in zip(_EDGES, _edge_distances(px, py, f._domain)) if keep(ident, dist)]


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
    """One agent's CBF-QP safety filter (Eq. 50): its active sets (hysteresis, Sec. 3.2), its recent
    binding sets (tried first by ``solve_qp``), counters ``fallbacks``, ``truncations`` (rows dropped by
    the caps), ``reuses`` (answers from a recent set), ``searches``. ``reset`` forgets the active sets.
    QP rows: the collision rows ``A u + w δ >= b`` (``_SOURCES``), the hard velocity row, the box
    ``-u_max <= u_x, u_y <= u_max`` (Table 1, per axis) and ``δ >= 0``. With ``link_range_m`` > 0, where
    Eq. 50's command breaks a link row, the link rows' own QP gives Eq. 50 a new nominal (module
    docstring, "Link rows"); ``reset`` also forgets the last spanning tree."""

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
        um = self._u_max
        s_um = max(1.0, um)
        # G x >= g rows after the velocity row: the box, then δ >= 0 (keys: _FIXED_ROW_KEYS[1:])
        self._box_rows = ((1.0, 0.0, 0.0, -um, s_um), (-1.0, 0.0, 0.0, -um, s_um), (0.0, 1.0, 0.0, -um, s_um),
                          (0.0, -1.0, 0.0, -um, s_um), (0.0, 0.0, 1.0, 0.0, 1.0))
        self._active: dict[str, set] = {src.kind: set() for src in _SOURCES}
        self._seen_by: set = set()  # neighbours that see this agent, by its copy of their rule (_neighbour_rows)
        self._recent: list[frozenset] = []  # the last distinct binding sets (row keys), most recently used first
        self._used: tuple = (None, None)  # the binding sets of the step before last and of the last (None: none)
        self.fallbacks = self.truncations = self.reuses = self.searches = 0

    def _recent_sets(self, keys: list):
        """The recent sets as row indices: the one of two steps ago first, then the others most
        recently used first; ``_last_recent``: the one yielded last. Two steps ago is also the last
        step's set when the binding set does not change, and the right one when it alternates
        between two from one step to the next (three calls in four at the paper's start, where the
        most recently used one first cost a second KKT solve in each of them)."""
        two_back = self._used[0]
        order = self._recent
        if two_back in order:
            order = [two_back] + [last for last in order if last != two_back]
        for last in order:
            try:
                S = [keys.index(key) for key in last]
            except ValueError:  # a row of that set is not in this step's QP
                continue
            self._last_recent = last
            yield S

    def reset(self) -> None:
        """Forget the active sets (counters are kept)."""
        for active in self._active.values():
            active.clear()
        self._seen_by = set()
        self._tree = frozenset()

    def filter(self, u_nom, p, v, neighbours=(), obstacles=()) -> SafetyResult:
        """Eq. 50 for the nominal ``u_nom`` (m/s^2) at own ``p`` (m), ``v`` (m/s), each a pair
        (tuple, list or array), ``neighbours`` = [(id, p_j, v_j[, margin_m[, r_j[, u_max_j]]]), ...]
        (margin_m inflates d_safe for that row; r_j (m), the neighbour's sensing radius, default
        inf; u_max_j (m/s^2), its braking bound, default None: the own; ``braking_split``) and
        ``obstacles`` = [(id, center (m), radius (m)), ...].
        ``SafetyError`` naming the field for invalid input; the fallback if the solver fails."""
        ux, uy = _pair(u_nom, "u_nom")
        px, py = _pair(p, "p")
        vx, vy = _pair(v, "v")
        nbrs, obss = _parse_neighbours(neighbours), _parse_obstacles(obstacles)

        r_on, r_off = self._r_on, self._r_off
        keys: list = []
        rows: list = []  # (A_x, A_y, w, b, max(1, |b|)) of the collision rows, then the fixed rows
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
                    links.append((ident, (ax, ay, w, b, max(1.0, abs(b))), h))
                    continue
                if ray:
                    b = _ray_limit(ax, ay, b, vel, self._u_max)
                keys.append((kind, ident))
                rows.append((ax, ay, w, b, max(1.0, abs(b))))
                hs.append(h)
        self.truncations += truncated

        t0 = time.perf_counter()
        vel_row = (vel[0], vel[1], 0.0, vel[2], max(1.0, abs(vel[2])))
        qp = rows + [vel_row, *self._box_rows]
        all_keys = keys + _FIXED_ROW_KEYS
        x, S, how, tried = solve_qp(ux, uy, sp.slack_penalty, qp, self._recent_sets(all_keys))
        link_slack = 0.0
        if links and x is not None and any(r[0] * x[0] + r[1] * x[1] < r[3] for _, r, _ in links):
            # Eq. 50's command breaks a link row: the link rows first, and their optimum is the
            # nominal of Eq. 50 (module docstring, "Link rows")
            xl = solve_qp(ux, uy, sp.slack_penalty, [r for _, r, _ in links] + [vel_row, *self._box_rows])[0]
            if xl is not None:  # (None never seen: the search is complete; the first answer then stays)
                um = self._u_max
                lx, ly, link_slack = min(max(xl[0], -um), um), min(max(xl[1], -um), um), max(xl[2], 0.0)
                x, S, how, more = solve_qp(lx, ly, sp.slack_penalty, qp, self._recent_sets(all_keys))
                tried += more
        used = None
        if x is None:
            self.fallbacks += 1
            ub = braking_command((vx, vy), u_max=self._u_max, dt=sp.dt_s).tolist()
            slack = max([(b - a0 * ub[0] - a1 * ub[1]) / w for a0, a1, w, b, _ in rows], default=0.0)
            x = (ub[0], ub[1], slack)
        elif how == "active set reused":  # the recent sets, most recently used first
            self.reuses += 1
            used = self._last_recent
            self._recent.remove(used)
            self._recent.insert(0, used)
        elif S:  # a new recent set: the rows binding at x (zero multipliers included), or S if more than 3
            self.searches += 1
            B = [i for i, (g0, g1, g2, g, sc) in enumerate(qp)
                 if g0 * x[0] + g1 * x[1] + g2 * x[2] - g <= _ACTIVE_TOL * sc]
            used = frozenset(all_keys[i] for i in (B if len(B) <= 3 else S))
            if used in self._recent:
                self._recent.remove(used)
            self._recent.insert(0, used)
            del self._recent[_RECENT_SETS:]
        self._used = (self._used[1], used)
        u_max = self._u_max
        return SafetyResult((min(max(x[0], -u_max), u_max), min(max(x[1], -u_max), u_max)), max(x[2], 0.0),
                            tuple(keys), tuple(hs), min(hs, default=math.inf), vel[3],
                            "fallback" if S is None else "solved", how, time.perf_counter() - t0, tried, S is None,
                            truncated, tuple(rows), vel, tuple(i for i, _, _ in links),
                            tuple(h for _, _, h in links), link_slack)
