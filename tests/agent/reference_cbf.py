"""The CBF rows of agent/cbf.py in array form, as the tests hold them to the paper's formulas
(Eq. 39-49) and to finite differences: each function calls the package's scalar core row by row
and returns ``agent.cbf.Rows``."""

from __future__ import annotations

import numpy as np

from agent.cbf import (EDGES, Rows, _direction, _edge_row, _inter_auv_b, _inter_auv_h, _link_row, _obstacle_row,
                       _velocity_row, braking_split)
from agent.errors import SafetyError


def _inter_auv_row(dpx, dpy, dvx, dvy, u_max, d_safe, lambda1, u_bar, share):
    """One inter-AUV row (A_x, A_y, b, h, L_f h) for Δp, Δv (Eq. 39-43, ``braking_split``'s ū and
    share; ``u_max`` the own box, which clips b)."""
    d, nx, ny = _direction(dpx, dpy)
    h, s, root = _inter_auv_h(d, nx, ny, dvx, dvy, d_safe, u_bar)
    b, lfh = _inter_auv_b(u_max, lambda1, d, nx, ny, dvx, dvy, s, root, h, u_bar, share)
    return nx, ny, b, h, lfh


def _as_rows(out) -> Rows:
    if not out:
        return Rows(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    arr = np.array([o[:4] for o in out])
    return Rows(arr[:, :2], arr[:, 2].copy(), arr[:, 3].copy())


def _points(x) -> list:
    return np.asarray(x, dtype=float).reshape(-1, 2).tolist()


def _per_neighbour(x, n: int, name: str) -> list:
    X = np.asarray(x, dtype=float).reshape(-1).tolist()
    X = X * n if np.ndim(x) == 0 else X
    if len(X) != n:
        raise SafetyError(f"{name}: expected a number or {n} values (one per neighbour), found {len(X)}")
    return X


def inter_auv_barrier(dp, dv, *, u_max: float, d_safe: float) -> tuple[np.ndarray, np.ndarray]:
    """h_ij (Eq. 39, m/s) and L_f h_ij (after Eq. 43, m/s^2, along Eq. 10 with u = 0) for
    ``dp = p_i - p_j`` (m) and ``dv = v_i - v_j`` (m/s) of shape (n, 2)."""
    out = [_inter_auv_row(a[0], a[1], w[0], w[1], u_max, d_safe, 0.0, u_max, 0.5)
           for a, w in zip(_points(dp), _points(dv))]
    return np.array([o[3] for o in out]), np.array([o[4] for o in out])


def inter_auv_rows(p_i, v_i, p_j, v_j, *, u_max: float, d_safe, lambda1: float, u_max_j=None, seen=True) -> Rows:
    """Inter-AUV ZCBF rows (Eq. 39-43) for own ``p_i``, ``v_i`` and neighbours ``p_j``, ``v_j`` (n, 2);
    ``d_safe``, ``u_max_j`` (None: ``u_max``) and ``seen``: one value or one per neighbour."""
    (px, py), (vx, vy) = _points(p_i)[0], _points(v_i)[0]
    P, V = _points(p_j), _points(v_j)
    D = _per_neighbour(d_safe, len(P), "d_safe")
    Uj = _per_neighbour(u_max if u_max_j is None else u_max_j, len(P), "u_max_j")
    S = _per_neighbour(seen, len(P), "seen")
    return _as_rows([_inter_auv_row(px - q[0], py - q[1], vx - w[0], vy - w[1], u_max, d, lambda1,
                                    *braking_split(u_max, uj, bool(sn)))
                     for q, w, d, uj, sn in zip(P, V, D, Uj, S)])


def link_rows(p_i, v_i, p_j, v_j, *, u_max: float, link_range: float, lambda1: float) -> Rows:
    """Link rows (Eq. 39 reversed) for own ``p_i``, ``v_i`` and the tree neighbours ``p_j``, ``v_j``
    (n, 2), each end keeping the link alone (``braking_split`` with ``seen = False``)."""
    (px, py), (vx, vy) = _points(p_i)[0], _points(v_i)[0]
    u_bar, share = braking_split(u_max, u_max, False)
    return _as_rows([_link_row(px - q[0], py - q[1], vx - w[0], vy - w[1], u_max, link_range, lambda1, u_bar, share)
                     for q, w in zip(_points(p_j), _points(v_j))])


def _obstacle_all(p_i, v_i, centers, radii, u_max, d_safe, k1, k2):
    (px, py), (vx, vy) = _points(p_i)[0], _points(v_i)[0]
    R = np.asarray(radii, dtype=float).reshape(-1).tolist()
    return [_obstacle_row(px - c[0], py - c[1], vx, vy, r, u_max, d_safe, k1, k2) for c, r in zip(_points(centers), R)]


def obstacle_barrier(p_i, v_i, centers, radii, *, d_safe: float):
    """(h, L_f h, L_f^2 h, A) of static circular obstacles (Eq. 44-46), ``centers`` (n, 2), ``radii`` (n,)."""
    out = _obstacle_all(p_i, v_i, centers, radii, 1.0, d_safe, 0.0, 0.0)
    if not out:
        z = np.zeros(0)
        return z, z, z, np.zeros((0, 2))
    arr = np.array(out)
    return arr[:, 3], arr[:, 4], arr[:, 5], arr[:, :2]


def obstacle_rows(p_i, v_i, centers, radii, *, u_max: float, d_safe: float, k1: float, k2: float) -> Rows:
    """Obstacle HOCBF rows (Eq. 46), b clipped to ``±u_max ||A||_1``."""
    return _as_rows(_obstacle_all(p_i, v_i, centers, radii, u_max, d_safe, k1, k2))


def boundary_rows(p_i, v_i, domain, *, u_max: float, margin: float, k1: float, k2: float) -> Rows:
    """Domain-edge HOCBF rows, one per edge of ``domain`` = (xmin, ymin, xmax, ymax), in the order
    x_min, x_max, y_min, y_max (Eq. 46 with L_f^2 h_e = 0)."""
    (px, py), (vx, vy) = _points(p_i)[0], _points(v_i)[0]
    xmin, ymin, xmax, ymax = domain
    return _as_rows([_edge_row(nx, ny, d, vx, vy, u_max, margin, k1, k2)
                     for (_, nx, ny), d in zip(EDGES, (px - xmin, xmax - px, py - ymin, ymax - py))])


def velocity_row(v_i, *, v_max: float, u_max: float, lambda3: float, dt: float = 0.0) -> Rows:
    """Speed ZCBF row (Eq. 47-49) stored as ``A = -2 v_iᵀ``, ``b = -b_v``; ``dt = 0``: the paper's row."""
    ax, ay, b, h = _velocity_row(*_points(v_i)[0], v_max, u_max, lambda3, dt)
    return Rows(np.array([[ax, ay]]), np.array([b]), np.array([h]))
