"""CBF safety layer: constraint rows (Eq. 39-49) and the slack QP (Eq. 50) on OSQP.

Every constraint row is written in one convention, ``A @ u >= b`` with ``A`` of shape
(2,) (per row) and ``u`` the AUV's commanded acceleration in m/s^2, and each generator
also returns its barrier value ``h``. The rows are generated here and nowhere else:

``inter_auv_rows``  inter-AUV ZCBF h_ij (Eq. 39-43) with the half-and-half split of Eq. 42.
``obstacle_rows``   static-obstacle HOCBF h_io (Eq. 44-46), surface clearance (DESIGN §4).
``velocity_row``    speed ZCBF h_v (Eq. 47-49); the paper's ``A_v u <= b_v`` is stored as
                    ``(-A_v) u >= -b_v``.
``boundary_rows``   the mission space Q kept as a safe set: the obstacle HOCBF of Eq. 44-46
                    applied to each edge's half-plane (the paper's Q is bounded, Sec. 2.3.1,
                    but it states no row for it).

``SafetyFilter`` owns one OSQP problem per agent with a fixed sparsity pattern and solves
Eq. 50 (with the actuator box of Table 1) once per control step.

Conventions chosen where the paper leaves a gap (all conservative):

* **d <= d_safe** (Eq. 39 undefined): the square root is extended sign-preservingly,
  ``h_ij = 2 sgn(d - d_s) sqrt(u_max |d - d_s|) + Δpᵀ Δv / d``, which is continuous, increasing
  in d and negative inside, so the row keeps pushing the pair apart. Its L_f h uses the same
  extension with ``|d - d_s|`` floored at ``_GAP_FLOOR_M`` so it stays finite at d = d_s.
* **b clipping.** Each collision row's ``b`` is clipped to ``[-cap, cap]`` with
  ``cap = u_max * ||A||_1``, the largest ``A @ u`` the box can deliver. The lower clip changes
  nothing (the row is then satisfied by every command in the box); the upper clip replaces an
  unattainable demand (e.g. L_f h -> -inf as d -> d_safe+ while closing) by "push at full power
  along A", which keeps the shared slack δ from growing without bound and relaxing all other rows.
* **Sampled data.** The paper's rows are continuous-time; the world applies them with a
  zero-order hold over ``dt_s``. The velocity row is tightened to the exact one-step condition
  (see ``velocity_row``) and the collision thresholds are inflated by ``margin_m``
  (``SafetyParams``), so the true sampled-data trajectory keeps its thresholds.
* **One slack, weighted** (Eq. 50 has one δ for all collision rows): static rows (obstacles,
  the edges of Q) carry it with weight ``w = safety.static_slack_weight`` (0.01),
  ``A u + w δ >= b``, inter-AUV rows with weight 1. When an inter-AUV row cannot be met (a stale
  neighbour whose inflated barrier is already violated), δ grows to relax it, and an unweighted
  δ would relax every obstacle row just as much; weighted, a static row gives way by w δ only,
  at 1/w^2 times the cost, i.e. only when the static rows conflict among themselves.
* **Coincident points** (d < ``_DIR_EPS_M``): the unit direction is undefined; ``A = (1, 0)``.
* **Activation** (Sec. 3.2): a neighbour is active while its centre distance is <= R_s; an
  obstacle while its *surface* distance ``||p - p_o|| - r_o`` is <= R_s (a superset of the
  paper's centre-distance rule, so never less safe, and it still works for r_o > R_s). Either
  is released only beyond R_s + ε_hys.
* **Fallback.** If OSQP does not return ``solved`` / ``solved inaccurate`` with a finite
  solution that passes the box and velocity checks, the command is the maximum-braking command
  inside the box, ``u = clip(-v / dt, -u_max, u_max)`` per axis (``-u_max sgn(v)`` if
  ``dt_s = 0``), which never increases the speed; the result says ``status="fallback"`` and the
  filter's ``fallbacks`` counter is incremented. Nothing is raised out of ``filter`` except
  ``SafetyError`` for invalid input.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Hashable, Iterable
from dataclasses import dataclass
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp

from agent.params import SafetyParams, VehicleParams

__all__ = [
    "SafetyError",
    "Rows",
    "SafetyResult",
    "SafetyFilter",
    "inter_auv_barrier",
    "inter_auv_rows",
    "obstacle_barrier",
    "obstacle_rows",
    "velocity_row",
    "boundary_rows",
    "braking_command",
    "OSQP_SETTINGS",
]

_GAP_FLOOR_M = 1.0e-9  # floor on |d - d_safe| inside L_f h_ij (m)
_ROOT_FLOOR = math.sqrt(_GAP_FLOOR_M)
_DIR_EPS_M = 1.0e-9  # below this distance the unit direction is undefined (m)
_VEL_CAP_FRACTION = 0.999  # hard velocity row demands at most this share of full braking
_ACCEPT = ("solved", "solved inaccurate")
_CHECK_TOL = 1.0e-6  # acceptance check of a returned solution (m/s^2 and m^2/s^3)
_ACTIVE_TOL = 1.0e-7  # a row is binding at an accepted solution if its residual is this small (relative)
#: keys of the rows after the collision rows in ``_all_rows`` (velocity, box, slack)
_FIXED_ROW_KEYS = [("velocity", 0), ("box", "x_lo"), ("box", "x_hi"), ("box", "y_lo"), ("box", "y_hi"), ("slack", 0)]
_SIGMA = True  # OSQP's third variable is σ = sqrt(p) δ (better conditioned than δ itself)
_REFINE_TOL = (1.0e-3, 1.0e-1, math.inf)  # KKT refinement: candidate rows have residual below these (relative)
_REFINE_MAX_CAND = 12
_KKT_TOL = 1.0e-10  # KKT check of an exact candidate: multipliers and row residuals (relative)
_DEP_TOL = 1.0e-10  # a candidate active set is (nearly) dependent below this det / prod(diag)
_DUAL_TOL = 1.0e-6  # an OSQP multiplier below this share of the largest marks an inactive row
_RECENT_SETS = 4  # active-set reuse tries this many recent binding sets

#: Accurate OSQP settings: a stand-alone solve of Eq. 50 (``bench.safety``'s fresh-setup
#: comparison) and the filter's second pass when its loose first pass cannot be refined.
OSQP_SETTINGS = dict(
    verbose=False,
    eps_abs=1.0e-4,
    eps_rel=1.0e-4,
    polishing=True,
    polish_refine_iter=3,
    warm_starting=True,
    max_iter=4000,
)
#: ``SafetyFilter``'s first pass (on top of ``OSQP_SETTINGS``, fixed at construction): the
#: iterate only has to identify the active set, the KKT refinement makes it exact. No Ruiz
#: scaling (the rows are unit normals, P = 2 I); termination checked every 5 iterations on the
#: residuals only (not the duality gap, which is slow to close on these degenerate problems).
OSQP_FAST = dict(
    eps_abs=1.0e-2,
    eps_rel=1.0e-2,
    polishing=False,
    check_termination=5,
    check_dualgap=False,
    max_iter=500,
    scaling=0,
)
OSQP_FAST_UPDATE = {k: v for k, v in OSQP_FAST.items() if k != "scaling"}  # updatable part
OSQP_ACCURATE = {k: OSQP_SETTINGS.get(k, v) for k, v in
                 (("eps_abs", 0), ("eps_rel", 0), ("polishing", 0), ("check_termination", 25), ("check_dualgap", True),
                  ("max_iter", 0))}


class SafetyError(ValueError):
    """Invalid input to the safety layer; the message names the argument."""


@dataclass(frozen=True, slots=True)
class Rows:
    """Constraint rows ``A @ u >= b`` with their barrier values.

    ``A``: (n, 2) row coefficients (unit vectors for collision rows), ``b``: (n,) in m/s^2
    (collision rows) or m^2/s^3 (velocity row), ``h``: (n,) barrier values (m/s for h_ij,
    m for h_io, m^2/s^2 for h_v).
    """

    A: np.ndarray
    b: np.ndarray
    h: np.ndarray
    w: np.ndarray | None = None  # slack weight of each collision row (A u + w δ >= b); None: 1


# ----------------------------------------------------------------------------- rows


# The scalar cores below run once per row and control step. They spell min / max out as
# conditionals that compare in the builtins' order (max(a, b) is ``b if b > a else a``,
# min(a, b) is ``b if b < a else a``): the same values, NaN included, without a call each.


def _inter_auv_one(dpx, dpy, dvx, dvy, u_max, d_safe, lambda1):
    """One inter-AUV row: (A_x, A_y, b, h, L_f h). Scalar core of Eq. 39-43 (see below)."""
    d = math.hypot(dpx, dpy)
    if d < _DIR_EPS_M:  # unit direction (1, 0) if (nearly) coincident; d_pos = max(d, _DIR_EPS_M)
        nx, ny, d_pos = 1.0, 0.0, _DIR_EPS_M
    else:
        nx, ny, d_pos = dpx / d, dpy / d, d
    s = nx * dvx + ny * dvy  # range rate Δpᵀ Δv / d (m/s)
    gap = d - d_safe
    root = math.sqrt(u_max * abs(gap))
    h = (2.0 * root if gap >= 0.0 else -2.0 * root) + s
    floor = _ROOT_FLOOR * math.sqrt(u_max)
    lfh = u_max * s / (floor if floor > root else root) + (dvx * dvx + dvy * dvy - s * s) / d_pos
    cap = u_max * (abs(nx) + abs(ny))
    b = -0.5 * (lfh + lambda1 * h)
    b = -cap if -cap > b else b  # b = min(max(b, -cap), cap)
    b = cap if cap < b else b
    return nx, ny, b, h, lfh


def _obstacle_one(dpx, dpy, vx, vy, radius, u_max, d_safe, k1, k2):
    """One obstacle row: (A_x, A_y, b, h, L_f h, L_f^2 h). Scalar core of Eq. 44-46."""
    d = math.hypot(dpx, dpy)
    if d < _DIR_EPS_M:  # unit direction (1, 0) if (nearly) coincident; d_pos = max(d, _DIR_EPS_M)
        nx, ny, d_pos = 1.0, 0.0, _DIR_EPS_M
    else:
        nx, ny, d_pos = dpx / d, dpy / d, d
    h = d - (radius + d_safe)
    lfh = nx * vx + ny * vy
    lf2h = (vx * vx + vy * vy - lfh * lfh) / d_pos
    cap = u_max * (abs(nx) + abs(ny))
    b = -(lf2h + (k1 + k2) * lfh + k1 * k2 * h)
    b = -cap if -cap > b else b  # b = min(max(b, -cap), cap)
    b = cap if cap < b else b
    return nx, ny, b, h, lfh, lf2h


def inter_auv_barrier(dp, dv, *, u_max: float, d_safe: float) -> tuple[np.ndarray, np.ndarray]:
    """h_ij (Eq. 39) and L_f h_ij (printed after Eq. 43) for relative states.

    ``dp = p_i - p_j`` (m) and ``dv = v_i - v_j`` (m/s), shape (n, 2). Returns ``h`` (m/s)
    and ``L_f h`` (m/s^2), the derivative of h along Eq. 10 with u = 0:

        L_f h = u_max Δpᵀ Δv / (sqrt(u_max (d - d_s)) d) + ||Δv||^2 / d - (Δpᵀ Δv)^2 / d^3.

    For d <= d_s the square root is extended sign-preservingly and |d - d_s| is floored at
    ``_GAP_FLOOR_M`` in the denominator (module docstring); values are always finite.
    """
    dp = np.asarray(dp, dtype=float).reshape(-1, 2)
    dv = np.asarray(dv, dtype=float).reshape(-1, 2)
    out = [_inter_auv_one(a[0], a[1], w[0], w[1], u_max, d_safe, 0.0) for a, w in zip(dp.tolist(), dv.tolist())]
    return np.array([o[3] for o in out]), np.array([o[4] for o in out])


def inter_auv_rows(
    p_i, v_i, p_j, v_j, *, u_max: float, d_safe, lambda1: float
) -> Rows:
    """Inter-AUV ZCBF rows (Eq. 39-43) with the symmetric responsibility split (Eq. 42).

    ``p_i``, ``v_i``: own position (m) and velocity (m/s), shape (2,); ``p_j``, ``v_j``:
    neighbours, shape (n, 2). Row: ``A_ij = Δpᵀ / ||Δp||``, ``b_ij = -(L_f h + λ1 h) / 2``
    (Eq. 43), b clipped to ``±u_max ||A||_1`` (module docstring). ``h`` is h_ij (m/s).
    ``d_safe`` (m) is one number or one per neighbour (the robust agent inflates each by its
    neighbour's staleness margin).
    """
    px, py = float(p_i[0]), float(p_i[1])
    vx, vy = float(v_i[0]), float(v_i[1])
    P = np.asarray(p_j, dtype=float).reshape(-1, 2).tolist()
    V = np.asarray(v_j, dtype=float).reshape(-1, 2).tolist()
    if np.ndim(d_safe) == 0:
        D = [float(d_safe)] * len(P)
    else:
        D = [float(x) for x in np.asarray(d_safe, dtype=float).reshape(-1)]
        if len(D) != len(P):
            raise SafetyError(f"d_safe: expected a number or {len(P)} values (one per neighbour) but found {len(D)}")
    out = [_inter_auv_one(px - q[0], py - q[1], vx - w[0], vy - w[1], u_max, d, lambda1)
           for q, w, d in zip(P, V, D)]
    return _rows(out)


def _rows(out) -> Rows:
    if not out:
        return Rows(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    arr = np.array([o[:4] for o in out])
    return Rows(arr[:, :2], arr[:, 2].copy(), arr[:, 3].copy())


def obstacle_barrier(p_i, v_i, centers, radii, *, d_safe: float):
    """h_io, L_f h_io, L_f^2 h_io (Eq. 44-46) for static circular obstacles.

    ``h_io = ||p_i - p_o|| - (r_o + d_safe)`` (m, surface clearance, DESIGN §4),
    ``L_f h = (p_i - p_o)ᵀ v_i / ||p_i - p_o||`` (m/s),
    ``L_f^2 h = ||v_i||^2 / ||p_i - p_o|| - ((p_i - p_o)ᵀ v_i)^2 / ||p_i - p_o||^3`` (m/s^2).
    ``centers`` (n, 2) in m, ``radii`` (n,) in m. Returns (h, L_f h, L_f^2 h, A).
    """
    out = _obstacle_all(p_i, v_i, centers, radii, 1.0, d_safe, 0.0, 0.0)
    if not out:
        z = np.zeros(0)
        return z, z, z, np.zeros((0, 2))
    arr = np.array(out)
    return arr[:, 3], arr[:, 4], arr[:, 5], arr[:, :2]


def _obstacle_all(p_i, v_i, centers, radii, u_max, d_safe, k1, k2):
    px, py = float(p_i[0]), float(p_i[1])
    vx, vy = float(v_i[0]), float(v_i[1])
    C = np.asarray(centers, dtype=float).reshape(-1, 2).tolist()
    R = np.asarray(radii, dtype=float).reshape(-1).tolist()
    return [_obstacle_one(px - c[0], py - c[1], vx, vy, r, u_max, d_safe, k1, k2) for c, r in zip(C, R)]


def obstacle_rows(p_i, v_i, centers, radii, *, u_max: float, d_safe: float, k1: float, k2: float) -> Rows:
    """Obstacle HOCBF rows (Eq. 46): ``A_io = (p_i - p_o)ᵀ / ||p_i - p_o||``,
    ``b_io = -(L_f^2 h + (k1 + k2) L_f h + k1 k2 h)`` (m/s^2), b clipped to ``±u_max ||A||_1``.
    ``h`` is h_io (m)."""
    return _rows(_obstacle_all(p_i, v_i, centers, radii, u_max, d_safe, k1, k2))


def _edge_one(nx, ny, dist, vx, vy, u_max, margin, k1, k2):
    """One domain-edge row (A_x, A_y, b, h, L_f h): Eq. 44-46 for h_e = n_eᵀ p - c_e - margin
    (``dist`` = n_eᵀ p - c_e, the distance inside the edge; L_f^2 h_e = 0 for a straight edge)."""
    h = dist - margin
    lfh = nx * vx + ny * vy
    cap = u_max * (abs(nx) + abs(ny))
    b = -((k1 + k2) * lfh + k1 * k2 * h)
    b = -cap if -cap > b else b  # b = min(max(b, -cap), cap), spelled out as above
    b = cap if cap < b else b
    return nx, ny, b, h, lfh


_EDGES = (("x_min", 1.0, 0.0), ("x_max", -1.0, 0.0), ("y_min", 0.0, 1.0), ("y_max", 0.0, -1.0))


def _edge_distances(px: float, py: float, domain) -> tuple:
    xmin, ymin, xmax, ymax = domain
    return px - xmin, xmax - px, py - ymin, ymax - py


def boundary_rows(p_i, v_i, domain, *, u_max: float, margin: float, k1: float, k2: float) -> Rows:
    """Domain-edge HOCBF rows, one per edge of ``domain`` = (xmin, ymin, xmax, ymax) (m), in the
    order x_min, x_max, y_min, y_max: ``A_e = n_eᵀ`` (the inward normal),
    ``b_e = -((k1 + k2) L_f h_e + k1 k2 h_e)`` (m/s^2; Eq. 46 with L_f^2 h_e = 0), b clipped to
    ``±u_max ||A||_1``; ``h_e`` = distance inside the edge minus ``margin`` (m)."""
    px, py = float(p_i[0]), float(p_i[1])
    vx, vy = float(v_i[0]), float(v_i[1])
    dist = _edge_distances(px, py, domain)
    return _rows([_edge_one(nx, ny, d, vx, vy, u_max, margin, k1, k2)[:4]
                  for (_, nx, ny), d in zip(_EDGES, dist)])


def velocity_row(v_i, *, v_max: float, u_max: float, lambda3: float, dt: float = 0.0) -> Rows:
    """Speed ZCBF row (Eq. 47-49) in the ``A @ u >= b`` convention.

    Paper: ``A_v u <= b_v`` with ``A_v = 2 v_iᵀ``, ``b_v = λ3 (v_max^2 - ||v_i||^2)`` (Eq. 49),
    i.e. Eq. 48. Stored as ``A = -2 v_iᵀ``, ``b = -b_v`` (m^2/s^3); ``h = v_max^2 - ||v||^2``.

    Sampled data (``dt > 0``, s): under a zero-order hold ``||v + u dt||^2 = ||v||^2 +
    2 dt vᵀu + dt^2 ||u||^2`` and ``||u||^2 <= 2 u_max^2`` in the box, so
    ``b_v = min(λ3 h, h / dt - 2 dt u_max^2)`` guarantees ``||v_{k+1}|| <= v_max`` for every
    box command satisfying the row; the second term binds only within ~1e-3 v_max of the limit.
    ``dt = 0`` gives the paper's row unchanged.

    Feasibility: the row is hard, so ``-b_v`` is capped at ``_VEL_CAP_FRACTION`` of the
    largest braking the box can deliver, ``2 u_max ||v||_1``; the cap binds only when
    ``||v||`` is already well above ``v_max`` (then the row demands near-full braking).
    """
    vx, vy = np.asarray(v_i, dtype=float).reshape(2).tolist()
    ax, ay, b, h = _velocity_one(vx, vy, v_max, u_max, lambda3, dt)
    return Rows(np.array([[ax, ay]]), np.array([b]), np.array([h]))


def _velocity_one(vx, vy, v_max, u_max, lambda3, dt):
    """The velocity row (A_x, A_y, b, h). Scalar core of Eq. 47-49 (see ``velocity_row``)."""
    h = v_max * v_max - (vx * vx + vy * vy)
    b_v = lambda3 * h
    if dt > 0.0:
        b_dt = h / dt - 2.0 * dt * u_max * u_max
        b_v = b_dt if b_dt < b_v else b_v  # min(b_v, b_dt), spelled out as above
    cap = 2.0 * u_max * (abs(vx) + abs(vy))
    b = _VEL_CAP_FRACTION * cap
    b = b if b < -b_v else -b_v  # b = min(-b_v, _VEL_CAP_FRACTION * cap)
    return -2.0 * vx, -2.0 * vy, b, h


def braking_command(v_i, *, u_max: float, dt: float = 0.0) -> np.ndarray:
    """Maximum-braking command inside the box (m/s^2): ``clip(-v / dt, -u_max, u_max)`` per
    axis, or ``-u_max sgn(v)`` when ``dt = 0``. Never increases any velocity component's size."""
    v = np.asarray(v_i, dtype=float).reshape(2)
    if dt > 0.0:
        return np.clip(-v / dt, -u_max, u_max)
    return -u_max * np.sign(v)


# ----------------------------------------------------------------------------- result


class SafetyResult(NamedTuple):
    """Outcome of one ``SafetyFilter.filter`` call (an immutable record).

    ``u``: applied command (2,), m/s^2, inside the box (``command``: the same as a float
    pair). ``slack``: δ* >= 0 (m/s^2).
    ``active``: ((kind, id), ...) of the collision rows in the QP, kind "neighbour",
    "obstacle" or "boundary" (id "x_min", "x_max", "y_min", "y_max"); ``h``: their barrier
    values (m/s for neighbours, m for obstacles and edges), aligned.
    ``h_min``: smallest of ``h`` (inf if none; mixed units, each row in its own).
    ``h_velocity``: v_max^2 - ||v||^2 (m^2/s^2). ``status``: "solved", "solved inaccurate"
    or "fallback"; ``solver_status``: OSQP's own status string (or the failed check).
    ``solve_time_s``: wall time of update + solve. ``iterations``: OSQP iterations.
    ``fallback``: True if ``u`` is the braking fallback. ``truncated``: rows dropped because
    more were active than the fixed QP size (the least critical, largest h, are dropped).
    ``rows``: the collision rows given to the QP (``A u + w δ >= b``, aligned with ``active``);
    ``velocity``: the hard velocity row (``A u >= b``). ``u``, ``rows`` and ``velocity`` are
    arrays built when read (from ``command``, ``qp_rows`` and ``velocity_row``, the floats the
    filter computed with): a control step reads none of them.
    """

    command: tuple  # (u_x, u_y), m/s^2
    slack: float
    active: tuple
    h: tuple
    h_min: float
    h_velocity: float
    status: str
    solver_status: str
    solve_time_s: float
    iterations: int
    exact: bool
    fallback: bool
    truncated: int
    qp_rows: tuple  # ((A_x, A_y, w, b, scale), ...) of the collision rows, aligned with ``active``
    velocity_row: tuple  # (A_x, A_y, b, h)

    @property
    def u(self) -> np.ndarray:
        u = np.array(self.command)
        u.setflags(write=False)
        return u

    @property
    def rows(self) -> Rows:
        rows_c = self.qp_rows
        if not rows_c:
            return Rows(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0))
        return Rows(np.array([r[:2] for r in rows_c]), np.array([r[3] for r in rows_c]), np.array(self.h),
                    np.array([r[2] for r in rows_c]))

    @property
    def velocity(self) -> Rows:
        avx, avy, bv, hv = self.velocity_row
        return Rows(np.array(((avx, avy),)), np.array((bv,)), np.array((hv,)))


# ----------------------------------------------------------------------------- validation


def _vec2(x, name: str) -> np.ndarray:
    if type(x) is np.ndarray and x.shape == (2,) and x.dtype == np.float64:
        a = x
    else:
        try:
            a = np.asarray(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise SafetyError(f"{name}: expected a finite array of shape (2,) but found {x!r}") from exc
        if a.shape != (2,):
            raise SafetyError(f"{name}: expected a finite array of shape (2,) but found shape {a.shape}")
    if not (math.isfinite(a[0]) and math.isfinite(a[1])):
        raise SafetyError(f"{name}: expected a finite array of shape (2,) but found {a.tolist()}")
    return a


def _check_unique(ids: list, name: str) -> None:
    """SafetyError naming the first repeated id of ``name``."""
    if len(set(ids)) == len(ids):
        return
    seen: set = set()
    for k, ident in enumerate(ids):
        if ident in seen:
            raise SafetyError(f"{name}[{k}]: expected unique ids but found {ident!r} twice")
        seen.add(ident)


def _stack2(items: list, name: str, field: str) -> np.ndarray:
    """Stack (2,) vectors into (n, 2); on any problem, name the first offending item."""
    try:
        arr = np.array(items, dtype=float)
        if arr.shape == (len(items), 2) and np.isfinite(arr).all():
            return arr
    except (TypeError, ValueError):
        pass
    for k, it in enumerate(items):
        _vec2(it, f"{name}[{k}].{field}")
    raise AssertionError("unreachable")  # pragma: no cover


# ----------------------------------------------------------------------------- filter


class _Invalid(Exception):
    """Internal: the fast input path met something it does not handle (the validating path
    then decides, and raises ``SafetyError`` if the input is invalid)."""


def _xy(x) -> tuple[float, float]:
    """(x0, x1) as floats for the common finite inputs (float64 (2,) arrays, 2-tuples/lists of
    floats or ints); anything else raises ``_Invalid``."""
    t = type(x)
    if t is np.ndarray:
        if x.shape != (2,) or x.dtype != np.float64:
            raise _Invalid
        a, b = x.tolist()
    elif t is tuple or t is list:
        if len(x) != 2:
            raise _Invalid
        a, b = x
        ta, tb = type(a), type(b)
        if not ((ta is float or ta is int) and (tb is float or tb is int)):
            raise _Invalid
        a, b = float(a), float(b)
    else:
        raise _Invalid
    if not (math.isfinite(a) and math.isfinite(b)):
        raise _Invalid
    return a, b


def _nested(items, name: str, n: int) -> list:
    """``filter_floats``'s neighbours (n = 6) or obstacles (n = 4) in ``filter``'s format."""
    out = []
    for k, o in enumerate(items):
        if not (type(o) in (tuple, list) and len(o) == n):
            fields = "(id, p_jx, p_jy, v_jx, v_jy, margin_m)" if n == 6 else "(id, c_x, c_y, radius)"
            raise SafetyError(f"{name}[{k}]: expected {fields} but found {o!r}")
        out.append((o[0], o[1:3], o[3:5], o[5]) if n == 6 else (o[0], o[1:3], o[3]))
    return out


def _kkt_point(ux: float, uy: float, ip: float, rows: list, S) -> tuple | None:
    """Equality-constrained minimiser of Eq. 50 with the rows ``S`` binding, and their
    multipliers: ``(x0, x1, x2, lam)`` or None if those rows are (nearly) dependent.

    ``rows[i] = (g0, g1, g2, g, s)`` means ``g0 u_x + g1 u_y + g2 δ >= g`` (``s = max(1, |g|)``
    scales its tolerances); the objective is ``||u - û||^2 + p δ^2`` (Hessian H = diag(2, 2, 2p),
    ``ip = 1 / p``). Stationarity ``H x + f = G_Sᵀ λ`` gives
    ``x = (û + G_S[:, :2]ᵀ λ / 2, ip G_S[:, 2]ᵀ λ / 2)`` and ``M λ = g_S - G_S (û, 0)`` with
    ``M = G_S H⁻¹ G_Sᵀ`` (k x k, k <= 3, inverted by cofactors): the full (3 + k) KKT system,
    eliminated by hand. One step of iterative refinement on ``G_S x = g_S`` restores the
    binding rows to rounding when ``û`` is large."""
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
            return None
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
    if lam:
        neg = -_KKT_TOL * max(1.0, max(map(abs, lam)))
        for lk in lam:
            if lk < neg:
                return None
    for g0, g1, g2, g, s in rows:
        # a row with slack weight w < 1 (static rows) is checked to w times the tolerance, so
        # the slack it implies (residual / w) is as accurate as an inter-AUV row's
        if g0 * x0 + g1 * x1 + g2 * x2 - g < -_KKT_TOL * (s * g2 if 0.0 < g2 < 1.0 else s):
            return None
    return x0, x1, x2


class _StepOSQP(osqp.OSQP):
    """``osqp.OSQP`` with a lean per-step path for the filter's hot loop.

    ``step_update(q, l, Ax)`` hands the new vectors and A's values straight to the C solver,
    and ``solve`` returns ``x``, ``y`` and the C solver's own info object instead of copying
    every info field into a namespace. Both skip the Python wrapper's bookkeeping for
    derivatives (``adjoint_derivative``), which the filter does not use. If the wrapper's
    internals are not the expected ones (another osqp version), the public API is used.
    """

    def _lean(self):
        ext = getattr(self, "_solver", None)
        if all(hasattr(ext, a) for a in ("update_data_vec", "update_data_mat", "solve", "info", "solution")):
            return ext
        return None

    def step_update(self, q: np.ndarray, l: np.ndarray, Ax: np.ndarray) -> None:
        """Update ``q``, ``l`` (already within ±OSQP_INFTY) and the values of A."""
        ext = self._lean()
        if ext is None:
            self.update(q=q, l=l, Ax=Ax)
            return
        ext.update_data_vec(q=q, l=l, u=None)
        ext.update_data_mat(P_x=None, P_i=None, A_x=Ax, A_i=None)

    def solve(self, raise_error=False):
        ext = self._lean()
        if ext is None or raise_error:
            return super().solve(raise_error=raise_error)
        ext.solve()
        sol = ext.solution
        return SimpleNamespace(x=sol.x, y=sol.y, info=ext.info)


class SafetyFilter:
    """One agent's CBF-QP safety filter (Eq. 50) on a persistent OSQP problem.

    Decision variables ``(u_x, u_y, δ)``; objective ``||u - û||^2 + p δ^2``. OSQP sees
    ``(u_x, u_y, σ)`` with ``σ = sqrt(p) δ``, ``P = 2 I``, ``q = (-2û, 0)``. Rows, fixed pattern:

    * ``m_c = max_neighbour_rows + max_obstacle_rows`` collision rows ``A u + δ >= b``
      (neighbours in the first ``max_neighbour_rows`` slots, obstacles after them, then the
      edges of ``domain`` when given: ``boundary_rows``, active within R_s like obstacles)
      (unused rows: zero coefficients and ``l = -inf``),
    * the velocity row ``-2vᵀu >= -b_v`` (hard; given to OSQP divided by ``||2v||``),
    * the box ``-u_max <= u_x, u_y <= u_max`` (Table 1, per axis),
    * ``δ >= 0``.

    Per call only ``q``, the row coefficients and ``l`` are updated, then OSQP is solved with
    warm start. Exact answers without an OSQP call, each accepted only after checking every
    KKT condition: the nominal command when it satisfies every row (the usual case far from
    obstacles), and the KKT point of the previous step's active set (it rarely changes between
    steps). OSQP runs with loose tolerances (``OSQP_SETTINGS`` | ``OSQP_FAST``): its iterate
    only has to identify the active set; ``_refine`` then solves the KKT system on it and
    checks every KKT condition, so ``u`` and ``δ`` agree with an exact QP solver to ~1e-9
    (``SafetyResult.exact``). If that fails, OSQP is run again, warm, with the accurate
    ``OSQP_SETTINGS`` (polish on), as every call was before. Active sets persist between calls
    (hysteresis, Sec. 3.2); call ``reset`` to forget them. Counters: ``fallbacks``,
    ``truncations`` (rows dropped), ``solves`` (OSQP calls), ``reuses``, ``refinements``,
    ``accurate_solves`` (second, accurate OSQP passes).
    """

    def __init__(self, vehicle: VehicleParams, safety: SafetyParams, *, domain=None):
        if not isinstance(vehicle, VehicleParams):
            raise SafetyError(f"vehicle: expected VehicleParams but found {type(vehicle).__name__}")
        if not isinstance(safety, SafetyParams):
            raise SafetyError(f"safety: expected SafetyParams but found {type(safety).__name__}")
        self.vehicle = vehicle
        self.safety = safety
        self._u_max = float(vehicle.u_max_mps2)
        self._v_max = float(vehicle.v_max_mps)
        self._r_on = float(vehicle.r_sense_m)
        self._r_off = self._r_on + float(safety.eps_hys_m)
        self._d_safe = float(safety.d_safe_m) + float(safety.margin_m)
        self._dt = float(safety.dt_s)
        self._lambda1 = float(safety.lambda1)
        self._lambda3 = float(safety.lambda3)
        self._k1 = float(safety.k1)
        self._k2 = float(safety.k2)
        self._nn = int(safety.max_neighbour_rows)
        self._no = int(safety.max_obstacle_rows)
        m = self._nn + self._no
        self._m = m
        self._active_nbr: set = set()
        self._active_obs: set = set()
        self._active_edge: set = set()
        self._domain = None
        if domain is not None:
            try:
                dom = tuple(float(x) for x in domain)
            except (TypeError, ValueError):
                dom = ()
            if len(dom) != 4 or not all(math.isfinite(x) for x in dom) or not (dom[0] < dom[2] and dom[1] < dom[3]):
                raise SafetyError(f"domain: expected (xmin, ymin, xmax, ymax) with xmin < xmax, ymin < ymax, "
                                  f"finite, but found {domain!r}")
            self._domain = dom
        self._margin = float(safety.margin_m)
        self._w_static = float(safety.static_slack_weight)
        self.fallbacks = 0
        self.truncations = 0
        self.solves = 0
        self.refinements = 0
        self.accurate_solves = 0
        self.reuses = 0  # steps answered by a recent active set (no OSQP call)
        self._recent: list[frozenset] = []  # the last distinct binding sets, most recently used first

        # Constraint matrix in CSC with an explicit, fixed pattern (zeros kept).
        # column 0: collision rows 0..m-1, velocity row m, box-x row m+1
        # column 1: collision rows 0..m-1, velocity row m, box-y row m+2
        # column 2: collision rows 0..m-1, slack row m+3
        pen = float(safety.slack_penalty)
        self._ip = 1.0 / pen
        self._dscale = 1.0 / math.sqrt(pen) if _SIGMA else 1.0
        rows_c = np.arange(m)
        indices = np.concatenate([rows_c, [m, m + 1], rows_c, [m, m + 2], rows_c, [m + 3]])
        indptr = np.array([0, m + 2, 2 * m + 4, 3 * m + 5])
        self._Ax = np.zeros(3 * m + 5)
        self._ix0 = slice(0, m)  # collision A[:, 0]
        self._ivx = m  # velocity row, x
        self._ix1 = slice(m + 2, 2 * m + 2)  # collision A[:, 1]
        self._ivy = 2 * m + 2
        self._isl = slice(2 * m + 4, 3 * m + 4)  # slack coefficients of collision rows
        self._Ax[m + 1] = 1.0
        self._Ax[2 * m + 3] = 1.0
        self._Ax[3 * m + 4] = 1.0
        # Representative values (unit collision rows, a unit velocity row), not zeros, at
        # setup, in case the settings ask OSQP for a (setup-time) Ruiz scaling.
        Ax0 = self._Ax.copy()
        Ax0[self._ix0] = Ax0[self._ix1] = math.sqrt(0.5)
        Ax0[self._ivx] = Ax0[self._ivy] = math.sqrt(0.5)
        Ax0[self._isl] = self._dscale
        A = sp.csc_matrix((Ax0, indices, indptr), shape=(m + 4, 3))
        # The solver's third variable is σ = sqrt(p) δ, so P = 2 I (the objective is
        # ||u - û||^2 + σ^2); with p = 1e4 this conditions ADMM far better than P = diag(2, 2, 2p).
        P = sp.csc_matrix(np.diag([2.0, 2.0, 2.0 if _SIGMA else 2.0 * pen]))
        inf = float(osqp.constant("OSQP_INFTY"))  # OSQP's infinity (what its wrapper clips to)
        self._inf = inf
        self._l = np.full(m + 4, -inf)
        self._uvec = np.full(m + 4, inf)
        self._l[m + 1 : m + 3] = -self._u_max
        self._uvec[m + 1 : m + 3] = self._u_max
        self._l[m + 3] = 0.0
        self._l[m] = -1.0  # placeholder, updated per call
        self._q = np.zeros(3)
        self._used: list = []  # collision slots filled by the previous OSQP update
        um = self._u_max
        s_um = max(1.0, um)
        self._box_rows = ((1.0, 0.0, 0.0, -um, s_um), (-1.0, 0.0, 0.0, -um, s_um), (0.0, 1.0, 0.0, -um, s_um),
                          (0.0, -1.0, 0.0, -um, s_um), (0.0, 0.0, 1.0, 0.0, 1.0))  # G x >= g rows after velocity
        self._solver = _StepOSQP()
        self._solver.setup(P, self._q, A, self._l, self._uvec, **(OSQP_SETTINGS | OSQP_FAST))

    # -- active sets ------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the active sets (counters are kept)."""
        self._active_nbr.clear()
        self._active_obs.clear()
        self._active_edge.clear()

    @property
    def active_ids(self) -> tuple[frozenset, frozenset]:
        """(neighbour ids, obstacle ids) currently in the active sets."""
        return frozenset(self._active_nbr), frozenset(self._active_obs)

    # -- main ---------------------------------------------------------------------------

    def filter(
        self,
        u_nom,
        p,
        v,
        neighbours: Iterable[tuple[Hashable, object, object]] = (),
        obstacles: Iterable[tuple[Hashable, object, float]] = (),
    ) -> SafetyResult:
        """Solve Eq. 50 for the nominal command ``u_nom`` (m/s^2) at own state ``p`` (m),
        ``v`` (m/s), with ``neighbours`` = [(id, p_j, v_j), ...] (or (id, p_j, v_j, margin_m): d_safe inflated by margin_m
        for that row) and ``obstacles`` =
        [(id, center (m), radius (m)), ...]. Raises ``SafetyError`` for invalid input only;
        solver failures give the braking fallback (module docstring)."""
        try:
            ux, uy = _xy(u_nom)
            px, py = _xy(p)
            vx, vy = _xy(v)
        except _Invalid:
            ux, uy = _vec2(u_nom, "u_nom").tolist()
            px, py = _vec2(p, "p").tolist()
            vx, vy = _vec2(v, "v").tolist()
        return self._filter(ux, uy, px, py, vx, vy, self._parse_neighbours(neighbours),
                            self._parse_obstacles(obstacles))

    def filter_floats(self, ux: float, uy: float, px: float, py: float, vx: float, vy: float,
                      neighbours: list = (), obstacles: list = ()) -> SafetyResult:
        """``filter`` for a caller that holds its input as plain floats (the controller): the
        nominal command, own position and velocity as scalars, ``neighbours`` =
        [(id, p_jx, p_jy, v_jx, v_jy, margin_m), ...] and ``obstacles`` =
        [(id, c_x, c_y, radius), ...]. The same result as ``filter`` on the same values; input
        that is not finite (margins and radii >= 0) with unique ids goes through ``filter``,
        which raises ``SafetyError`` naming it."""
        try:
            # inf/nan propagate into the sums (an overflow of finite values only costs the checks)
            ok = math.isfinite(ux + uy + px + py + vx + vy)
            for _, qx, qy, wx, wy, mj in neighbours:
                ok = ok and mj >= 0.0 and math.isfinite(qx + qy + wx + wy + mj)
            for _, cx, cy, r in obstacles:
                ok = ok and r >= 0.0 and math.isfinite(cx + cy + r)
            ok = (ok and len({o[0] for o in neighbours}) == len(neighbours)
                  and len({o[0] for o in obstacles}) == len(obstacles))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            return self.filter((ux, uy), (px, py), (vx, vy), _nested(neighbours, "neighbours", 6),
                               _nested(obstacles, "obstacles", 4))
        return self._filter(ux, uy, px, py, vx, vy, neighbours, obstacles)

    def _filter(self, ux, uy, px, py, vx, vy, nbrs, obss) -> SafetyResult:
        """The body of ``filter``, on validated plain floats (the format of ``_parse_neighbours``
        and ``_parse_obstacles``)."""
        u_max = self._u_max

        # Active sets with hysteresis (Sec. 3.2): a neighbour while its centre distance is
        # <= R_s, an obstacle while its surface distance is; kept until beyond R_s + ε_hys.
        r_on, r_off = self._r_on, self._r_off
        kinds: list = []
        rows: list = []  # (A_x, A_y, 1, b) of the collision rows, then the fixed rows
        hs: list = []
        truncated = 0
        active = self._active_nbr
        if nbrs:
            lam1 = self._lambda1
            d_safe = self._d_safe
            new, sel = set(), []
            for ident, qx, qy, wx, wy, mj in nbrs:
                dk = math.hypot(qx - px, qy - py)
                if dk <= r_on or (dk <= r_off and ident in active):
                    new.add(ident)
                    ax, ay, b, h, _ = _inter_auv_one(px - qx, py - qy, vx - wx, vy - wy, u_max, d_safe + mj, lam1)
                    sel.append((ident, ax, ay, b, h))
            active.clear()
            active.update(new)
            truncated += self._append(sel, "neighbour", self._nn, kinds, rows, hs)
        else:
            active.clear()
        nn_rows = len(kinds)
        active = self._active_obs
        if obss:
            d_safe, k1, k2 = self._d_safe, self._k1, self._k2
            new, sel = set(), []
            for ident, cx, cy, r in obss:
                dk = math.hypot(cx - px, cy - py) - r
                if dk <= r_on or (dk <= r_off and ident in active):
                    new.add(ident)
                    ax, ay, b, h, _, _ = _obstacle_one(px - cx, py - cy, vx, vy, r, u_max, d_safe, k1, k2)
                    sel.append((ident, ax, ay, b, h))
            active.clear()
            active.update(new)
            truncated += self._append(sel, "obstacle", self._no, kinds, rows, hs, self._w_static)
        else:
            active.clear()
        if self._domain is not None:
            # The edges of Q (``domain``), as obstacles: active within R_s, same hysteresis,
            # in the obstacle slots left free.
            active = self._active_edge
            k1, k2, margin = self._k1, self._k2, self._margin
            new, sel = set(), []
            for (ident, nx, ny), dk in zip(_EDGES, _edge_distances(px, py, self._domain)):
                if dk <= r_on or (dk <= r_off and ident in active):
                    new.add(ident)
                    ax, ay, b, h, _ = _edge_one(nx, ny, dk, vx, vy, u_max, margin, k1, k2)
                    sel.append((ident, ax, ay, b, h))
            active.clear()
            active.update(new)
            if sel:
                truncated += self._append(sel, "boundary", self._no - (len(kinds) - nn_rows), kinds, rows, hs,
                                          self._w_static)
        if truncated:
            self.truncations += truncated
        vel = _velocity_one(vx, vy, self._v_max, u_max, self._lambda3, self._dt)
        return self._solve(ux, uy, vx, vy, kinds, nn_rows, rows, hs, vel, truncated)

    @staticmethod
    def _append(sel: list, kind: str, cap: int, kinds: list, rows: list, hs: list, w: float = 1.0) -> int:
        """Append the selected rows (at most ``cap``, the most critical = smallest h, in
        their given order otherwise sorted by h), with slack weight ``w``, and return how
        many were dropped."""
        dropped = 0
        if len(sel) > cap:
            dropped = len(sel) - cap
            sel = sorted(sel, key=lambda s: s[4])[:cap]  # stable, like the array argsort
        for ident, ax, ay, b, h in sel:
            kinds.append((kind, ident))
            rows.append((ax, ay, w, b, b if b > 1.0 else (-b if b < -1.0 else 1.0)))
            hs.append(h)
        return dropped

    # -- input ------------------------------------------------------------------------------

    def _parse_neighbours(self, neighbours) -> list:
        """[(id, p_jx, p_jy, v_jx, v_jy, margin_m), ...] from the validated input."""
        items = neighbours if type(neighbours) is list else list(neighbours)
        out = []
        try:
            for item in items:
                if len(item) == 4:
                    ident, pj, vj, mj = item
                    mj = float(mj)
                    if not (math.isfinite(mj) and mj >= 0.0):
                        raise _Invalid
                elif len(item) == 3:
                    ident, pj, vj = item
                    mj = 0.0
                else:
                    raise _Invalid
                qx, qy = _xy(pj)
                wx, wy = _xy(vj)
                out.append((ident, qx, qy, wx, wy, mj))
            if len({o[0] for o in out}) != len(out):
                raise _Invalid
        except (_Invalid, TypeError, ValueError):
            ids, P, V, M = self._parse_neighbours_checked(items)  # raises SafetyError if invalid
            if not ids:
                return []
            out = [(ident, q[0], q[1], w[0], w[1], mj)
                   for ident, q, w, mj in zip(ids, P.tolist(), V.tolist(), M)]
        return out

    def _parse_neighbours_checked(self, neighbours):
        ids, ps, vs, ms = [], [], [], []
        for k, item in enumerate(neighbours):
            try:
                if len(item) == 4:
                    ident, pj, vj, mj = item
                    mj = float(mj)
                else:
                    ident, pj, vj = item
                    mj = 0.0
            except (TypeError, ValueError) as exc:
                raise SafetyError(f"neighbours[{k}]: expected (id, p_j, v_j) or (id, p_j, v_j, margin_m) "
                                  f"but found {item!r}") from exc
            if not (math.isfinite(mj) and mj >= 0.0):
                raise SafetyError(f"neighbours[{k}].margin_m: expected a finite number >= 0 but found {mj!r}")
            ids.append(ident)
            ps.append(pj)
            vs.append(vj)
            ms.append(mj)
        if not ids:
            return ids, None, None, ms
        _check_unique(ids, "neighbours")
        return ids, _stack2(ps, "neighbours", "p_j"), _stack2(vs, "neighbours", "v_j"), ms

    def _parse_obstacles(self, obstacles) -> list:
        """[(id, c_x, c_y, radius), ...] from the validated input."""
        items = obstacles if type(obstacles) is list else list(obstacles)
        out = []
        try:
            for item in items:
                ident, c, r = item
                r = float(r)
                if not (math.isfinite(r) and r >= 0.0):
                    raise _Invalid
                cx, cy = _xy(c)
                out.append((ident, cx, cy, r))
            if len({o[0] for o in out}) != len(out):
                raise _Invalid
        except (_Invalid, TypeError, ValueError):
            ids, C, R = self._parse_obstacles_checked(items)  # raises SafetyError if invalid
            if not ids:
                return []
            out = [(ident, c[0], c[1], r) for ident, c, r in zip(ids, C.tolist(), R.tolist())]
        return out

    def _parse_obstacles_checked(self, obstacles):
        ids, cs, rs = [], [], []
        for k, item in enumerate(obstacles):
            try:
                ident, c, r = item
            except (TypeError, ValueError) as exc:
                raise SafetyError(f"obstacles[{k}]: expected (id, center, radius) but found {item!r}") from exc
            try:
                r = float(r)
            except (TypeError, ValueError) as exc:
                raise SafetyError(f"obstacles[{k}].radius: expected a finite number >= 0 but found {r!r}") from exc
            if not (math.isfinite(r) and r >= 0.0):
                raise SafetyError(f"obstacles[{k}].radius: expected a finite number >= 0 but found {r!r}")
            ids.append(ident)
            cs.append(c)
            rs.append(r)
        if not ids:
            return ids, None, None
        _check_unique(ids, "obstacles")
        return ids, _stack2(cs, "obstacles", "center"), np.array(rs)

    # -- the QP -----------------------------------------------------------------------------

    def _solve(self, ux, uy, vx, vy, kinds, nn_rows, rows, hs, vel, truncated) -> SafetyResult:
        t0 = time.perf_counter()
        u_max = self._u_max
        avx, avy, bv, hv = vel
        n = len(kinds)
        # Nominal feasible: the unconstrained optimum (u = û, δ = 0) satisfies every row, hence
        # is optimal: no OSQP call (this also keeps OSQP's polish from meeting an empty active
        # set, which makes its C code print to stdout).
        if -u_max <= ux <= u_max and -u_max <= uy <= u_max and avx * ux + avy * uy >= bv and all(
            a0 * ux + a1 * uy >= b for a0, a1, _, b, _ in rows
        ):
            return self._result(ux, uy, 0.0, kinds, rows, hs, vel, "solved", "nominal feasible",
                                time.perf_counter() - t0, 0, True, False, truncated)
        # every row of Eq. 50 as G x >= g, x = (u_x, u_y, δ); keys as in _FIXED_ROW_KEYS
        rows.append((avx, avy, 0.0, bv, max(1.0, abs(bv))))
        rows.extend(self._box_rows)
        keys = kinds + _FIXED_ROW_KEYS
        ip = self._ip
        # Active-set reuse: between control steps the set of binding rows rarely changes, or
        # alternates between a few (e.g. a command bouncing between two faces of the box).
        # Solve the KKT system of Eq. 50 with each of the last ``_RECENT_SETS`` distinct
        # binding sets (most recently used first) and accept one only if it satisfies every
        # KKT condition exactly; the optimum of this strictly convex QP is unique, so it is the
        # solution.
        recent = self._recent
        if recent:
            index = dict(zip(keys, range(len(keys))))
            for j, last in enumerate(recent):
                try:
                    S = sorted([index[key] for key in last])
                except KeyError:  # a row of that set is not in this step's QP
                    continue
                xs = _kkt_exact(ux, uy, ip, rows, S)
                if xs is not None:
                    self.reuses += 1
                    if j:
                        recent.insert(0, recent.pop(j))
                    return self._result(min(max(xs[0], -u_max), u_max), min(max(xs[1], -u_max), u_max),
                                        max(xs[2], 0.0), kinds, rows[:n], hs, vel, "solved",
                                        "active set reused", time.perf_counter() - t0, 0, True, False,
                                        truncated)

        # OSQP: update q, the collision rows (neighbours in slots 0.., obstacles in slots
        # max_neighbour_rows..) and the velocity row, then solve with warm start.
        m = self._m
        Ax, l = self._Ax, self._l
        slots = list(range(nn_rows)) + list(range(self._nn, self._nn + n - nn_rows))
        s1, ss = m + 2, 2 * m + 4
        now = set(slots)
        for j in self._used:
            if j not in now:
                Ax[j] = Ax[s1 + j] = Ax[ss + j] = 0.0
                l[j] = -self._inf
        dscale = self._dscale
        for j, (a0, a1, a2, b, _) in zip(slots, rows):
            Ax[j] = a0
            Ax[s1 + j] = a1
            Ax[ss + j] = dscale * a2
            l[j] = b
        self._used = slots
        nv = math.hypot(avx, avy)
        if nv > 0.0:  # the velocity row, scaled to a unit normal (the same half-plane)
            Ax[m], Ax[2 * m + 2], l[m] = avx / nv, avy / nv, bv / nv
        else:
            Ax[m], Ax[2 * m + 2], l[m] = 0.0, 0.0, bv
        q = self._q
        q[0] = -2.0 * ux
        q[1] = -2.0 * uy
        self._solver.step_update(q, l, Ax)

        accurate = False
        res = self._solver.solve(raise_error=False)
        self.solves += 1
        iters = int(res.info.iter)
        x, y = self._iterate(res)
        xr = self._refine(ux, uy, x, rows, self._dual_rows(y, slots, n)) if x else None
        if xr is None:
            # the loose iterate did not identify the active set: OSQP once more, warm, accurate
            accurate = True
            self.accurate_solves += 1
            self._solver.update_settings(**OSQP_ACCURATE)
            try:
                res = self._solver.solve(raise_error=False)
            finally:
                self._solver.update_settings(**OSQP_FAST_UPDATE)
            iters += int(res.info.iter)
            x, y = self._iterate(res)
        status = str(res.info.status)
        polished = accurate and status == "solved" and int(res.info.status_polish) == 1
        refined = xr is not None
        if not refined and accurate and not polished and x:
            xr = self._refine(ux, uy, x, rows, self._dual_rows(y, slots, n))
            refined = xr is not None
        if refined:
            x = xr
            self.refinements += 1
        reason = self._check("solved" if refined else status, x, rows, n)
        if reason is not None and not refined and x:
            xr = self._refine(ux, uy, x, rows, None)  # e.g. a polished point slightly off the box
            if xr is not None and self._check("solved", xr, rows, n) is None:
                x, refined, reason = xr, True, None
                self.refinements += 1
        dt_solve = time.perf_counter() - t0
        if refined:
            status = f"{status} + kkt refinement"
        if reason is None:
            on = self._binding(ux, uy, x, rows, keys)
            if on is not None:
                if on in recent:
                    recent.remove(on)
                recent.insert(0, on)
                del recent[_RECENT_SETS:]
            return self._result(min(max(x[0], -u_max), u_max), min(max(x[1], -u_max), u_max), max(x[2], 0.0),
                                kinds, rows[:n], hs, vel, "solved" if (polished or refined) else status,
                                status, dt_solve, iters, polished or refined, False, truncated)
        self.fallbacks += 1
        ub = braking_command((vx, vy), u_max=u_max, dt=self._dt).tolist()
        slack = max([(b - a0 * ub[0] - a1 * ub[1]) / a2 for a0, a1, a2, b, _ in rows[:n]], default=0.0)
        return self._result(ub[0], ub[1], max(slack, 0.0), kinds, rows[:n], hs, vel, "fallback", reason,
                            dt_solve, iters, False, True, truncated)

    def _iterate(self, res):
        """OSQP's solution as (u_x, u_y, δ) floats and its dual, or (None, None)."""
        x = res.x
        if x is None or len(x) != 3:
            return None, None
        x0, x1, x2 = (float(c) for c in x)
        x = (x0, x1, x2 * self._dscale)  # back to (u, δ)
        if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
            return None, None
        return x, getattr(res, "y", None)

    def _dual_rows(self, y, slots, n):
        """Rows (indices into the ``G x >= g`` list) that carry a nonzero OSQP multiplier,
        largest first: the active set of OSQP's current iterate."""
        if y is None or len(y) != self._m + 4:
            return None
        m = self._m
        yl = y.tolist()
        out = [(-yl[j], k) for k, j in enumerate(slots) if yl[j] < 0.0]
        yv, ybx, yby, ysl = yl[m], yl[m + 1], yl[m + 2], yl[m + 3]
        if yv < 0.0:
            out.append((-yv, n))
        if ybx:
            out.append((abs(ybx), n + 1 if ybx < 0.0 else n + 2))
        if yby:
            out.append((abs(yby), n + 3 if yby < 0.0 else n + 4))
        if ysl < 0.0:
            out.append((-ysl, n + 5))
        if not out:
            return []
        out.sort(reverse=True)
        floor = _DUAL_TOL * max(1.0, out[0][0])
        return [k for w, k in out if w > floor]

    def _refine(self, ux, uy, x, rows, dual=None):
        """Exact KKT solution of Eq. 50 near an (inexact) OSQP iterate ``x``, or None.

        OSQP runs with loose tolerances (and, on its accurate pass, may stop at ``max_iter``
        or fail to polish on degenerate instances: hard rows against a large slack price
        p δ), but its iterate already identifies the active set. Tried in turn, each accepted
        only if it satisfies all KKT conditions exactly (the optimum of a strictly convex QP is
        unique, so any such point is it): the rows OSQP's dual marks as active (``dual``, the
        largest multipliers first, up to three, then fewer); the one to three rows with the
        smallest residuals at ``x``; then every subset of at most three of the rows within
        ``_REFINE_TOL`` of active at ``x`` (a tight, then a wide tolerance, at most
        ``_REFINE_MAX_CAND`` rows), smallest first.
        """
        ip = self._ip
        x0, x1, x2 = x
        r = [(g0 * x0 + g1 * x1 + g2 * x2 - g) / s for g0, g1, g2, g, s in rows]
        order = sorted(range(len(rows)), key=r.__getitem__)
        def candidates():
            if dual:
                yield from (tuple(dual[:k]) for k in range(min(3, len(dual)), 0, -1))
            yield from (tuple(order[:k]) for k in range(1, 4))
            n_cand = -1
            for tol in _REFINE_TOL:
                cand = [i for i in order if r[i] <= tol][:_REFINE_MAX_CAND]
                if len(cand) == n_cand:
                    continue
                n_cand = len(cand)
                for k in range(0, 4):
                    yield from itertools.combinations(cand, k)

        tried = set()
        for S in candidates():
            key = tuple(sorted(S))
            if key in tried:
                continue
            tried.add(key)
            xs = _kkt_exact(ux, uy, ip, rows, S)
            if xs is not None:
                return xs
        return None

    def _binding(self, ux, uy, x, rows, keys):
        """Keys of the rows binding at the accepted solution ``x`` (remembered for the next
        step's active-set reuse), or None at a degenerate vertex (more than three)."""
        x0, x1, x2 = x
        on = [i for i, (g0, g1, g2, g, s) in enumerate(rows) if g0 * x0 + g1 * x1 + g2 * x2 - g <= _ACTIVE_TOL * s]
        if len(on) > 3:  # degenerate vertex: keep the rows with positive multipliers
            G = np.array([rows[i][:3] for i in on])
            grad = np.array([2.0 * (x0 - ux), 2.0 * (x1 - uy), 2.0 * x2 / self._ip])
            lam = np.linalg.lstsq(G.T, grad, rcond=None)[0]
            on = [i for i, lk in zip(on, lam) if lk > 1e-9 * max(1.0, float(np.abs(lam).max()))]
        return frozenset(keys[i] for i in on) if len(on) <= 3 else None

    @staticmethod
    def _result(ux, uy, slack, kinds, rows_c, hs, vel, status, solver_status, dt_solve, iters, exact, fallback,
                truncated) -> SafetyResult:
        return SafetyResult((ux, uy), slack, tuple(kinds), tuple(hs), min(hs) if hs else math.inf, vel[3], status,
                            solver_status, dt_solve, iters, exact, fallback, truncated, tuple(rows_c), vel)

    def _check(self, status: str, x, rows, n) -> str | None:
        """None if the solution is acceptable, else the reason (for ``solver_status``)."""
        if status not in _ACCEPT:
            return status
        if not x:
            return f"{status}: non-finite solution"
        tol = _CHECK_TOL
        x0, x1, x2 = x
        if abs(x0) > self._u_max + tol or abs(x1) > self._u_max + tol:
            return f"{status}: box violated"
        if x2 < -tol:
            return f"{status}: negative slack"
        avx, avy, _, bv, _ = rows[n]
        if avx * x0 + avy * x1 < bv - tol * max(1.0, abs(bv)):
            return f"{status}: velocity row violated"
        if any(a0 * x0 + a1 * x1 + a2 * x2 < b - tol for a0, a1, a2, b, _ in rows[:n]):
            return f"{status}: collision row violated"
        return None
