"""CBF safety layer: constraint rows (Eq. 39-49) and the slack QP (Eq. 50) on OSQP.

Every constraint row is written in one convention, ``A @ u >= b`` with ``A`` of shape
(2,) (per row) and ``u`` the AUV's commanded acceleration in m/s^2, and each generator
also returns its barrier value ``h``. The rows are generated here and nowhere else:

``inter_auv_rows``  inter-AUV ZCBF h_ij (Eq. 39-43) with the half-and-half split of Eq. 42.
``obstacle_rows``   static-obstacle HOCBF h_io (Eq. 44-46), surface clearance (DESIGN §4).
``velocity_row``    speed ZCBF h_v (Eq. 47-49); the paper's ``A_v u <= b_v`` is stored as
                    ``(-A_v) u >= -b_v``.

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

#: OSQP settings used by every ``SafetyFilter`` (fixed at construction, never at import).
OSQP_SETTINGS = dict(
    verbose=False,
    eps_abs=1.0e-4,
    eps_rel=1.0e-4,
    polishing=True,
    polish_refine_iter=3,
    warm_starting=True,
    max_iter=4000,
)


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


# ----------------------------------------------------------------------------- rows


def _direction(dx: float, dy: float) -> tuple[float, float, float]:
    """Distance and unit direction of (dx, dy); (1, 0) if (nearly) coincident."""
    d = math.hypot(dx, dy)
    if d < _DIR_EPS_M:
        return d, 1.0, 0.0
    return d, dx / d, dy / d


def _inter_auv_one(dpx, dpy, dvx, dvy, u_max, d_safe, lambda1):
    """One inter-AUV row: (A_x, A_y, b, h, L_f h). Scalar core of Eq. 39-43 (see below)."""
    d, nx, ny = _direction(dpx, dpy)
    d_pos = max(d, _DIR_EPS_M)
    s = nx * dvx + ny * dvy  # range rate Δpᵀ Δv / d (m/s)
    gap = d - d_safe
    root = math.sqrt(u_max * abs(gap))
    h = (2.0 * root if gap >= 0.0 else -2.0 * root) + s
    lfh = u_max * s / max(root, _ROOT_FLOOR * math.sqrt(u_max)) + (dvx * dvx + dvy * dvy - s * s) / d_pos
    cap = u_max * (abs(nx) + abs(ny))
    b = min(max(-0.5 * (lfh + lambda1 * h), -cap), cap)
    return nx, ny, b, h, lfh


def _obstacle_one(dpx, dpy, vx, vy, radius, u_max, d_safe, k1, k2):
    """One obstacle row: (A_x, A_y, b, h, L_f h, L_f^2 h). Scalar core of Eq. 44-46."""
    d, nx, ny = _direction(dpx, dpy)
    d_pos = max(d, _DIR_EPS_M)
    h = d - (radius + d_safe)
    lfh = nx * vx + ny * vy
    lf2h = (vx * vx + vy * vy - lfh * lfh) / d_pos
    cap = u_max * (abs(nx) + abs(ny))
    b = min(max(-(lf2h + (k1 + k2) * lfh + k1 * k2 * h), -cap), cap)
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
    v = np.asarray(v_i, dtype=float).reshape(2)
    h = v_max * v_max - float(v @ v)
    b_v = lambda3 * h
    if dt > 0.0:
        b_v = min(b_v, h / dt - 2.0 * dt * u_max * u_max)
    cap = 2.0 * u_max * (abs(v[0]) + abs(v[1]))
    b = min(-b_v, _VEL_CAP_FRACTION * cap)
    return Rows((-2.0 * v).reshape(1, 2), np.array([b]), np.array([h]))


def braking_command(v_i, *, u_max: float, dt: float = 0.0) -> np.ndarray:
    """Maximum-braking command inside the box (m/s^2): ``clip(-v / dt, -u_max, u_max)`` per
    axis, or ``-u_max sgn(v)`` when ``dt = 0``. Never increases any velocity component's size."""
    v = np.asarray(v_i, dtype=float).reshape(2)
    if dt > 0.0:
        return np.clip(-v / dt, -u_max, u_max)
    return -u_max * np.sign(v)


# ----------------------------------------------------------------------------- result


@dataclass(frozen=True, slots=True)
class SafetyResult:
    """Outcome of one ``SafetyFilter.filter`` call.

    ``u``: applied command (2,), m/s^2, inside the box. ``slack``: δ* >= 0 (m/s^2).
    ``active``: ((kind, id), ...) of the collision rows in the QP, kind "neighbour" or
    "obstacle"; ``h``: their barrier values (m/s for neighbours, m for obstacles), aligned.
    ``h_min``: smallest of ``h`` (inf if none; mixed units, each row in its own).
    ``h_velocity``: v_max^2 - ||v||^2 (m^2/s^2). ``status``: "solved", "solved inaccurate"
    or "fallback"; ``solver_status``: OSQP's own status string (or the failed check).
    ``solve_time_s``: wall time of update + solve. ``iterations``: OSQP iterations.
    ``fallback``: True if ``u`` is the braking fallback. ``truncated``: rows dropped because
    more were active than the fixed QP size (the least critical, largest h, are dropped).
    ``rows``: the collision rows given to the QP (``A u + δ >= b``, aligned with ``active``);
    ``velocity``: the hard velocity row (``A u >= b``).
    """

    u: np.ndarray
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
    rows: Rows
    velocity: Rows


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


class SafetyFilter:
    """One agent's CBF-QP safety filter (Eq. 50) on a persistent OSQP problem.

    Decision variables ``(u_x, u_y, δ)``; objective ``||u - û||^2 + p δ^2``. OSQP sees
    ``(u_x, u_y, σ)`` with ``σ = sqrt(p) δ``, ``P = 2 I``, ``q = (-2û, 0)``. Rows, fixed pattern:

    * ``m_c = max_neighbour_rows + max_obstacle_rows`` collision rows ``A u + δ >= b``
      (neighbours in the first ``max_neighbour_rows`` slots, obstacles after them)
      (unused rows: zero coefficients and ``l = -inf``),
    * the velocity row ``-2vᵀu >= -b_v`` (hard),
    * the box ``-u_max <= u_x, u_y <= u_max`` (Table 1, per axis),
    * ``δ >= 0``.

    Per call only ``q``, the row coefficients and ``l`` are updated, then OSQP is solved with
    warm start. If the nominal command already satisfies every row (the usual case far from
    obstacles) it is the optimum and OSQP is not called. An OSQP result that is not polished
    is made exact by ``_refine`` (KKT on the active set the iterate identifies), so ``u`` and
    ``δ`` agree with an exact QP solver to ~1e-9; ``SafetyResult.exact`` says so. Active sets persist between calls (hysteresis, Sec. 3.2); call ``reset`` to
    forget them. Counters: ``fallbacks``, ``truncations`` (rows dropped), ``solves``.
    """

    def __init__(self, vehicle: VehicleParams, safety: SafetyParams):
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
        self._nn = int(safety.max_neighbour_rows)
        self._no = int(safety.max_obstacle_rows)
        m = self._nn + self._no
        self._m = m
        self._active_nbr: set = set()
        self._active_obs: set = set()
        self.fallbacks = 0
        self.truncations = 0
        self.solves = 0
        self.refinements = 0
        self.reuses = 0  # steps answered by the previous step's active set (no OSQP call)
        self._last_active: frozenset | None = None

        # Constraint matrix in CSC with an explicit, fixed pattern (zeros kept).
        # column 0: collision rows 0..m-1, velocity row m, box-x row m+1
        # column 1: collision rows 0..m-1, velocity row m, box-y row m+2
        # column 2: collision rows 0..m-1, slack row m+3
        pen = float(safety.slack_penalty)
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
        # OSQP computes its Ruiz scaling once, at setup, and reuses it for every update; so the
        # pattern is set up with representative values (unit collision rows, a unit velocity
        # row), not zeros, or the scaling would blow the later coefficients up.
        Ax0 = self._Ax.copy()
        Ax0[self._ix0] = Ax0[self._ix1] = math.sqrt(0.5)
        Ax0[self._ivx] = Ax0[self._ivy] = math.sqrt(0.5)
        Ax0[self._isl] = self._dscale
        A = sp.csc_matrix((Ax0, indices, indptr), shape=(m + 4, 3))
        # The solver's third variable is σ = sqrt(p) δ, so P = 2 I (the objective is
        # ||u - û||^2 + σ^2); with p = 1e4 this conditions ADMM far better than P = diag(2, 2, 2p).
        P = sp.csc_matrix(np.diag([2.0, 2.0, 2.0 if _SIGMA else 2.0 * pen]))
        self._H = np.diag([2.0, 2.0, 2.0 * pen])  # Hessian of Eq. 50 in (u, δ)
        self._l = np.full(m + 4, -np.inf)
        self._uvec = np.full(m + 4, np.inf)
        self._l[m + 1 : m + 3] = -self._u_max
        self._uvec[m + 1 : m + 3] = self._u_max
        self._l[m + 3] = 0.0
        self._l[m] = -self._v_max**2  # placeholder, updated per call
        self._q = np.zeros(3)
        self._solver = osqp.OSQP()
        self._solver.setup(P, self._q, A, self._l, self._uvec, **OSQP_SETTINGS)

    # -- active sets ------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the active sets (counters are kept)."""
        self._active_nbr.clear()
        self._active_obs.clear()

    @property
    def active_ids(self) -> tuple[frozenset, frozenset]:
        """(neighbour ids, obstacle ids) currently in the active sets."""
        return frozenset(self._active_nbr), frozenset(self._active_obs)

    def _select(self, ids: list, dist: np.ndarray, active: set) -> np.ndarray:
        """Hysteresis (Sec. 3.2): active if dist <= R_s, kept while dist <= R_s + ε_hys."""
        keep = np.zeros(len(ids), dtype=bool)
        new = set()
        for k, ident in enumerate(ids):
            dk = dist[k]
            if dk <= self._r_on or (ident in active and dk <= self._r_off):
                keep[k] = True
                new.add(ident)
        active.clear()
        active.update(new)
        return keep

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
        u_nom = _vec2(u_nom, "u_nom")
        p = _vec2(p, "p")
        v = _vec2(v, "v")
        n_ids, n_p, n_v = self._parse_neighbours(neighbours)
        o_ids, o_c, o_r = self._parse_obstacles(obstacles)
        sp_ = self.safety
        u_max = self._u_max

        kinds: list = []
        A_parts: list = []
        b_parts: list = []
        h_parts: list = []
        truncated = 0
        for kind, ids, gen, dist, active, cap in (
            ("neighbour", n_ids, None, None, self._active_nbr, self._nn),
            ("obstacle", o_ids, None, None, self._active_obs, self._no),
        ):
            if not ids:
                active.clear()
                continue
            if kind == "neighbour":
                dist = np.hypot(n_p[:, 0] - p[0], n_p[:, 1] - p[1])
            else:
                dist = np.hypot(o_c[:, 0] - p[0], o_c[:, 1] - p[1]) - o_r
            keep = self._select(ids, dist, active)
            if not keep.any():
                continue
            idx = np.flatnonzero(keep)
            if kind == "neighbour":
                rows = inter_auv_rows(p, v, n_p[idx], n_v[idx], u_max=u_max,
                                      d_safe=self._d_safe + self._margins[idx], lambda1=sp_.lambda1)
            else:
                rows = obstacle_rows(p, v, o_c[idx], o_r[idx], u_max=u_max, d_safe=self._d_safe, k1=sp_.k1, k2=sp_.k2)
            order = np.arange(len(idx))
            if len(idx) > cap:
                order = np.argsort(rows.h, kind="stable")[:cap]
                truncated += len(idx) - cap
            kinds.extend((kind, ids[idx[k]]) for k in order)
            A_parts.append(rows.A[order])
            b_parts.append(rows.b[order])
            h_parts.append(rows.h[order])
        if truncated:
            self.truncations += truncated

        vel = velocity_row(v, v_max=self._v_max, u_max=u_max, lambda3=sp_.lambda3, dt=self._dt)
        n_rows = len(kinds)
        if n_rows:
            A_c = np.concatenate(A_parts) if len(A_parts) > 1 else A_parts[0]
            b_c = np.concatenate(b_parts) if len(b_parts) > 1 else b_parts[0]
            h_c = np.concatenate(h_parts) if len(h_parts) > 1 else h_parts[0]
        else:
            A_c = np.zeros((0, 2))
            b_c = h_c = np.zeros(0)
        return self._solve(u_nom, v, kinds, A_c, b_c, h_c, vel, truncated)

    def _parse_neighbours(self, neighbours):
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
        self._margins = np.array(ms, dtype=float)
        if not ids:
            return ids, None, None
        _check_unique(ids, "neighbours")
        return ids, _stack2(ps, "neighbours", "p_j"), _stack2(vs, "neighbours", "v_j")

    def _parse_obstacles(self, obstacles):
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

    def _solve(self, u_nom, v, kinds, A_c, b_c, h_c, vel: Rows, truncated: int) -> SafetyResult:
        t0 = time.perf_counter()
        if self._nominal_feasible(u_nom, A_c, b_c, vel):
            # The unconstrained optimum (u = û, δ = 0) is feasible, hence optimal: no OSQP call
            # (this also keeps OSQP's polish from meeting an empty active set, which makes its C
            # code print to stdout).
            return self._result(u_nom.copy(), 0.0, kinds, h_c, A_c, b_c, vel, "solved",
                                "nominal feasible", time.perf_counter() - t0, 0, True, False, truncated)
        # Active-set reuse: between control steps the set of binding rows rarely changes.
        # Solve the KKT system of Eq. 50 with last step's binding rows (what OSQP's polish
        # does after its iterations) and accept it only if it satisfies every KKT condition
        # exactly; the optimum of this strictly convex QP is unique, so it is the solution.
        G, g = self._all_rows(A_c, b_c, vel)
        keys = list(kinds) + _FIXED_ROW_KEYS
        if self._last_active is not None:
            S = [i for i, key in enumerate(keys) if key in self._last_active]
            if len(S) == len(self._last_active):
                xs = self._kkt_solve(u_nom, G, g, S)
                if xs is not None:
                    self.reuses += 1
                    u = np.clip(xs[:2], -self._u_max, self._u_max)
                    return self._result(u, max(float(xs[2]), 0.0), kinds, h_c, A_c, b_c, vel, "solved",
                                        "active set reused", time.perf_counter() - t0, 0, True, False,
                                        truncated)
        m = self._m
        n = len(kinds)
        Ax = self._Ax
        l = self._l
        Ax[self._ix0] = 0.0
        Ax[self._ix1] = 0.0
        Ax[self._isl] = 0.0
        l[:m] = -np.inf
        if n:
            nn_slots = sum(1 for kd in kinds if kd[0] == "neighbour")
            # neighbours fill slots 0.., obstacles slots max_neighbour_rows..
            slots = np.concatenate([np.arange(nn_slots), self._nn + np.arange(n - nn_slots)])
            s0 = self._ix0.start
            s1 = self._ix1.start
            ss = self._isl.start
            Ax[s0 + slots] = A_c[:, 0]
            Ax[s1 + slots] = A_c[:, 1]
            Ax[ss + slots] = self._dscale
            l[slots] = b_c
        Av = vel.A[0]
        Ax[self._ivx] = Av[0]
        Ax[self._ivy] = Av[1]
        l[m] = vel.b[0]
        q = self._q
        q[0] = -2.0 * u_nom[0]
        q[1] = -2.0 * u_nom[1]

        self._solver.update(q=q, l=l, Ax=Ax)
        res = self._solver.solve(raise_error=False)
        info = res.info
        status = str(info.status)
        x = res.x
        if x is not None and len(x) == 3:
            x = np.array([x[0], x[1], x[2] * self._dscale])  # back to (u, δ)
        polished = status == "solved" and int(info.status_polish) == 1
        refined = False
        if not polished and x is not None and len(x) == 3 and np.all(np.isfinite(x)):
            xr = self._refine(u_nom, x, A_c, b_c, vel)
            if xr is not None:
                x, refined = xr, True
        dt_solve = time.perf_counter() - t0
        self.solves += 1
        if refined:
            self.refinements += 1
        reason = self._check("solved" if refined else status, x, A_c, b_c, vel)
        if reason is not None and not refined and x is not None and len(x) == 3 and np.all(np.isfinite(x)):
            xr = self._refine(u_nom, x, A_c, b_c, vel)  # e.g. a polished point slightly off the box
            if xr is not None and self._check("solved", xr, A_c, b_c, vel) is None:
                x, refined, reason = xr, True, None
                self.refinements += 1
        dt_solve = time.perf_counter() - t0
        if refined:
            status = f"{status} + kkt refinement"
        if reason is None:
            resid = G @ x - g
            on = np.flatnonzero(resid <= _ACTIVE_TOL * np.maximum(1.0, np.abs(g)))
            if len(on) > 3:  # degenerate vertex: keep the rows with positive multipliers
                grad = self._H @ x + np.array([-2.0 * u_nom[0], -2.0 * u_nom[1], 0.0])
                lam = np.linalg.lstsq(G[on].T, grad, rcond=None)[0]
                on = on[lam > 1e-9 * max(1.0, float(np.abs(lam).max()))]
            self._last_active = frozenset(keys[i] for i in on) if len(on) <= 3 else None
            u = np.clip(x[:2], -self._u_max, self._u_max)
            slack = max(float(x[2]), 0.0)
            return self._result(u, slack, kinds, h_c, A_c, b_c, vel, "solved" if (polished or refined) else status,
                                status, dt_solve, int(info.iter), polished or refined, False, truncated)
        self.fallbacks += 1
        u = braking_command(v, u_max=self._u_max, dt=self._dt)
        slack = max(float(np.max(b_c - A_c @ u, initial=0.0)), 0.0)
        return self._result(u, slack, kinds, h_c, A_c, b_c, vel, "fallback", reason, dt_solve,
                            int(info.iter), False, True, truncated)

    def _nominal_feasible(self, u_nom, A_c, b_c, vel: Rows) -> bool:
        um = self._u_max
        if abs(u_nom[0]) > um or abs(u_nom[1]) > um:
            return False
        Av = vel.A[0]
        if Av[0] * u_nom[0] + Av[1] * u_nom[1] < vel.b[0]:
            return False
        return not (len(b_c) and bool(np.any(A_c @ u_nom < b_c)))

    def _result(self, u, slack, kinds, h_c, A_c, b_c, vel, status, solver_status, dt_solve, iters, exact,
                fallback, truncated) -> SafetyResult:
        u.setflags(write=False)
        return SafetyResult(
            u=u,
            slack=slack,
            active=tuple(kinds),
            h=tuple(h_c.tolist()),
            h_min=float(h_c.min()) if len(h_c) else math.inf,
            h_velocity=float(vel.h[0]),
            status=status,
            solver_status=solver_status,
            solve_time_s=dt_solve,
            iterations=iters,
            exact=exact,
            fallback=fallback,
            truncated=truncated,
            rows=Rows(A_c, b_c, h_c),
            velocity=vel,
        )

    def _refine(self, u_nom, x, A_c, b_c, vel: Rows):
        """Exact KKT solution of Eq. 50 near an inexact OSQP iterate, or None.

        ADMM converges slowly on degenerate instances (hard rows against a large slack price
        p δ), so OSQP may stop at ``max_iter`` or fail to polish although its iterate already
        identifies the active set. The rows within ``_REFINE_TOL`` of active at ``x`` are taken
        as candidates (a tight, then a wide tolerance, at most ``_REFINE_MAX_CAND`` rows); every subset of at most three of them is tried (smallest first) and the
        first that satisfies all KKT conditions exactly is returned (the optimum of a strictly
        convex QP is unique, so any such point is it).
        """
        G, g = self._all_rows(A_c, b_c, vel)
        r = G @ x - g
        scale = np.maximum(1.0, np.abs(g))
        tried = 0
        for tol in _REFINE_TOL:
            cand = np.flatnonzero(r <= tol * scale)
            if len(cand) > _REFINE_MAX_CAND:
                cand = cand[np.argsort(r[cand] / scale[cand])[:_REFINE_MAX_CAND]]
            if len(cand) == tried:
                continue
            tried = len(cand)
            xs = self._kkt_subsets(u_nom, G, g, scale, cand)
            if xs is not None:
                return xs
        return None

    def _kkt_solve(self, u_nom, G, g, S):
        """The KKT point of Eq. 50 with exactly the rows ``S`` binding, if it satisfies every
        KKT condition (multipliers >= 0, all rows feasible); else None."""
        k = len(S)
        f0, f1 = -2.0 * u_nom[0], -2.0 * u_nom[1]
        if k == 0:
            xs = np.array([-f0 / self._H[0, 0], -f1 / self._H[1, 1], 0.0])
            lam = np.zeros(0)
        else:
            GS = G[S]
            K = np.zeros((3 + k, 3 + k))
            K[:3, :3] = self._H
            K[:3, 3:] = -GS.T
            K[3:, :3] = GS
            try:
                sol = np.linalg.solve(K, np.concatenate([(-f0, -f1, 0.0), g[S]]))
            except np.linalg.LinAlgError:
                return None
            if not np.all(np.isfinite(sol)):
                return None
            xs, lam = sol[:3], sol[3:]
        scale = np.maximum(1.0, np.abs(g))
        if np.all(lam >= -1e-10 * max(1.0, float(np.abs(lam).max(initial=0.0)))) and np.all(
            G @ xs - g >= -1e-10 * scale
        ):
            return xs
        return None

    def _kkt_subsets(self, u_nom, G, g, scale, cand):
        H = self._H
        f = np.array([-2.0 * u_nom[0], -2.0 * u_nom[1], 0.0])
        for k in range(0, 4):
            for S in itertools.combinations(cand.tolist(), k):
                GS = G[list(S)]
                K = np.zeros((3 + k, 3 + k))
                K[:3, :3] = H
                K[:3, 3:] = -GS.T
                K[3:, :3] = GS
                try:
                    sol = np.linalg.solve(K, np.concatenate([-f, g[list(S)]]))
                except np.linalg.LinAlgError:
                    continue
                xs, lam = sol[:3], sol[3:]
                if not np.all(np.isfinite(sol)):
                    continue
                if np.all(lam >= -1e-10 * max(1.0, float(np.abs(lam).max(initial=0.0)))) and np.all(
                    G @ xs - g >= -1e-10 * scale
                ):
                    return xs
        return None

    def _all_rows(self, A_c, b_c, vel: Rows):
        """Every row of Eq. 50 as ``G x >= g`` with ``x = (u_x, u_y, δ)``."""
        n = len(b_c)
        u_max = self._u_max
        G = np.zeros((n + 6, 3))
        G[:n, :2] = A_c
        G[:n, 2] = 1.0
        G[n, :2] = vel.A[0]
        G[n + 1 :, :] = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1))
        g = np.concatenate([b_c, vel.b, (-u_max, -u_max, -u_max, -u_max, 0.0)])
        return G, g

    def _check(self, status: str, x, A_c, b_c, vel: Rows) -> str | None:
        """None if the solution is acceptable, else the reason (for ``solver_status``)."""
        if status not in _ACCEPT:
            return status
        if x is None or len(x) != 3 or not np.all(np.isfinite(x)):
            return f"{status}: non-finite solution"
        tol = _CHECK_TOL
        if abs(x[0]) > self._u_max + tol or abs(x[1]) > self._u_max + tol:
            return f"{status}: box violated"
        if x[2] < -tol:
            return f"{status}: negative slack"
        scale = max(1.0, abs(vel.b[0]))
        if float(vel.A[0] @ x[:2]) < vel.b[0] - tol * scale:
            return f"{status}: velocity row violated"
        if len(b_c) and np.any(A_c @ x[:2] + x[2] < b_c - tol):
            return f"{status}: collision row violated"
        return None
