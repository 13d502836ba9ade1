"""The CBF rows of the safety filter (Eq. 39-49) and the link rows of connectivity maintenance.

Every row is written ``A @ u >= b`` (``A`` of shape (2,), ``u`` the commanded acceleration,
m/s^2) and carries its barrier value ``h``. The rows are generated here and nowhere else:
``inter_auv_rows`` (ZCBF h_ij, Eq. 39-43, the pair's constraint split by braking authority,
``braking_split``; half and half, Eq. 42, for equal bounds), ``obstacle_rows`` (HOCBF h_io,
Eq. 44-46, surface clearance, docs/design.md §4), ``boundary_rows`` (the HOCBF of Eq. 44-46 on each
edge of the mission space Q: the paper's Q is bounded, Sec. 2.3.1, but it states no row for it)
and ``velocity_row`` (ZCBF h_v, Eq. 47-49; the paper's ``A_v u <= b_v`` stored as
``(-A_v) u >= -b_v``). ``link_rows`` and ``spanning_tree`` (connectivity maintenance, beyond the
paper, ``safety.link_range_m``; docs/design.md §4) keep the links of the swarm's spanning tree
within a range: the braking barrier of Eq. 39 reversed. Each public function has a scalar core
(``_inter_auv_row``, ``_obstacle_row``, ...) on plain floats, which ``agent.safety.SafetyFilter``
calls row by row; the public functions take arrays and return ``Rows``.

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
  along A itself that the box and the velocity row allow (``ray_limit``; at least 0). With the
  corner as demand, such a row is unattainable, the slack takes it, and the QP then buys A u by
  sliding along the velocity row to a box corner: at an angle θ between A and -v the sideways
  gain is sin θ per m/s^2 against a slack cost of weight p = 10^4, so the optimum sits on the
  corner on the side of sgn θ, and the sideways step turns v past A within one tick: the
  command flips between two corners every tick. Clipped to the ray, the row can be met exactly
  near alpha A, and the command is the projection of u_nom onto a set that moves continuously.
* **Sampled data.** The rows are continuous-time; the world applies them with a zero-order hold
  over ``dt_s``. The velocity row is tightened to the exact one-step condition (``velocity_row``)
  and the collision thresholds are inflated by ``margin_m`` (``SafetyParams``).
* **Coincident points** (d < ``_DIR_EPS_M``): the unit direction is undefined; ``A = (1, 0)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agent.errors import SafetyError

__all__ = ["Rows", "inter_auv_barrier", "inter_auv_rows", "braking_split", "obstacle_barrier", "obstacle_rows",
           "velocity_row", "boundary_rows", "link_rows", "spanning_tree", "ray_limit", "EDGES"]

_GAP_FLOOR_M = 1.0e-9  # floor on |d - d_safe| inside L_f h_ij (m)
_ROOT_FLOOR = math.sqrt(_GAP_FLOOR_M)
_DIR_EPS_M = 1.0e-9  # below this distance the unit direction is undefined (m)
_VEL_CAP_FRACTION = 0.999  # hard velocity row demands at most this share of full braking


@dataclass(frozen=True, slots=True)
class Rows:
    """Rows ``A @ u >= b``: ``A`` (n, 2) (unit normals for collision rows), ``b`` (n,) in m/s^2 (m^2/s^3
    for the velocity row), barrier values ``h`` (n,) (m/s for h_ij, m for h_io, m^2/s^2 for h_v)."""

    A: np.ndarray
    b: np.ndarray
    h: np.ndarray
    w: np.ndarray | None = None  # slack weight of each collision row (A u + w δ >= b); None: 1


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


EDGES = (("x_min", 1.0, 0.0), ("x_max", -1.0, 0.0), ("y_min", 0.0, 1.0), ("y_max", 0.0, -1.0))


def ray_limit(ax: float, ay: float, b: float, vel: tuple, u_max: float) -> float:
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


def edge_distances(px: float, py: float, domain) -> tuple:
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
                     for (_, nx, ny), d in zip(EDGES, edge_distances(px, py, domain))])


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
