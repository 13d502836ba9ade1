"""The consensus gradient of Eq. 37-38 under the two readings of the boundary velocity.

Eq. 33 writes dT_k/dp_i = ∮ phi n_k^T (dq/dp_i) ds and never says what dq/dp_i is on a
bisector. Two readings, both selectable (``agent.bisector_force``):

``exact``
    The true velocity of the Voronoi boundary (Cortés et al.): on the bisector with j,
    n_ij^T dq/dp_i = (q - p_i)^T / d_ij, so
    F_ij = ∫ phi (q - p_i) / d_ij ds = 1/2 (∫ phi ds) n_ij + (1/d_ij) (∫ phi s ds) t_ij,
    where s is arc length along the bisector from the foot of the pair's axis. This is the
    exact gradient of J = sum T^2/E - 2c sum T (DESIGN §4), J is a Lyapunov function of the
    continuous-time PD law (Eq. 25-29).

``radial``
    The bisector moves with the midpoint of the pair, dq/dp_i = I/2: the exact normal
    displacement for motion along the pair's axis n_ij = (p_j - p_i)/d_ij, without the
    rotation of the bisector. F_ij^rad = (F_ij . n_ij) n_ij = 1/2 (∫ phi ds) n_ij.
    An overloaded agent backs away from its less loaded neighbours along their axes and an
    underloaded one closes in, which disperses a cluster.

Why both: the rotation term (1/d) ∫ phi s ds grows like L^2 / d for a bisector of length L
between agents d apart. From the paper's start (five AUVs within +-300 m in a 5000 m square,
every bisector a ray to the border) it makes the consensus mode so stiff (k_p lambda_max of the
Hessian ~1e3 s^-2, ``python -m bench.stiffness``) that the paper's sampled PD law
(Delta t = 0.1 s, k_p = 0.5, k_d = 1; stable only below ~20 s^-2) relay-oscillates at the
actuator box around a balanced *cluster* and never converges; the radial field keeps k_p lambda
below 1 s^-2 there and reproduces the paper's experiments (README "Results"). Arcs of the own
sensing circle translate rigidly with p_i, so their forces are the same in both readings.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from agent.coverage import LocalCell
from agent.errors import CoverageError
from agent.params import BISECTOR_FORCES


def radial_forces(boundary_force, position, neighbour_positions) -> np.ndarray:
    """The bisector rows of ``LocalCell.boundary_force`` (M + 1, 2) projected on each pair's
    axis n_ij (F_ij^rad = (F_ij . n_ij) n_ij = 1/2 (∫_{dOmega_ij} phi ds) n_ij, m; Eq. 33 with
    dq/dp_i = I/2). Row M (own arcs bordering uncovered space) is returned unchanged, as are the
    rows of coincident neighbours (they are zero)."""
    f = np.array(boundary_force, dtype=float)
    nbr = np.asarray(neighbour_positions, dtype=float).reshape(-1, 2)
    m = len(f) - 1
    if len(nbr) != m:
        raise CoverageError(
            f"neighbour_positions: expected {m} rows (one per boundary_force row) but found {len(nbr)}"
        )
    px, py = float(position[0]), float(position[1])
    for j in range(m):
        fx, fy = f[j]
        if fx == 0.0 and fy == 0.0:
            continue
        dx, dy = nbr[j, 0] - px, nbr[j, 1] - py
        d = math.hypot(dx, dy)
        if d == 0.0:
            continue
        nx, ny = dx / d, dy / d
        a = fx * nx + fy * ny
        f[j, 0], f[j, 1] = a * nx, a * ny
    return f


def consensus_gradient(cell: LocalCell, own_ratio: float, neighbour_ratios, neighbour_positions,
                       target_ratio: float = 0.0, *, bisector: str = "exact") -> np.ndarray:
    """grad_{p_i} J (2,) = sum_Gamma 2 (R_i - R_o(Gamma)) F_Gamma (Eq. 37; DESIGN §4) with the
    bisector forces of the chosen reading (module docstring). ``neighbour_positions`` (M, 2) m
    are the positions the cell was computed from, aligned with ``neighbour_ratios``."""
    if bisector == "exact":
        return cell.gradient(own_ratio, neighbour_ratios, target_ratio)
    if bisector != "radial":
        raise CoverageError(f"bisector: expected one of {BISECTOR_FORCES} but found {bisector!r}")
    g = _radial_gradient_fast(cell, own_ratio, neighbour_ratios, neighbour_positions, target_ratio)
    if g is not None:
        return np.array(g)
    return _radial_gradient_checked(cell, own_ratio, neighbour_ratios, neighbour_positions, target_ratio)


def consensus_gradient_xy(cell: LocalCell, own_ratio: float, neighbour_ratios, neighbour_positions,
                          target_ratio: float = 0.0, *, bisector: str = "exact") -> tuple[float, float]:
    """:func:`consensus_gradient` as a pair of floats (the controller's per-step call)."""
    if bisector == "radial":
        g = _radial_gradient_fast(cell, own_ratio, neighbour_ratios, neighbour_positions, target_ratio)
        if g is not None:
            return g
    gx, gy = consensus_gradient(cell, own_ratio, neighbour_ratios, neighbour_positions, target_ratio,
                                bisector=bisector).tolist()
    return gx, gy


def _radial_gradient_checked(cell, own_ratio, neighbour_ratios, neighbour_positions, target_ratio):
    """Anything unusual (shapes, NaN): ``radial_forces`` + ``LocalCell.gradient``, which name
    the offending argument."""
    f = radial_forces(cell.boundary_force, cell.position, neighbour_positions)
    return replace(cell, boundary_force=f).gradient(own_ratio, neighbour_ratios, target_ratio)


def _radial_gradient_fast(cell, own_ratio, neighbour_ratios, neighbour_positions, target_ratio):
    """The radial gradient (gx, gy) in plain floats (the per-step path), or None when an input
    needs the checked path. Same formula as ``radial_forces`` + ``LocalCell.gradient``."""
    f = cell.boundary_force
    m = len(f) - 1
    try:
        own = float(own_ratio)
        c = float(target_ratio)
        rn = list(map(float, neighbour_ratios))
        nbr = neighbour_positions.tolist() if isinstance(neighbour_positions, np.ndarray) else list(neighbour_positions)
    except (TypeError, ValueError):
        return None
    if len(rn) != m or len(nbr) != m or not (math.isfinite(own) and math.isfinite(c)):
        return None
    rows = f.tolist()
    px, py = cell.position.tolist()
    gx = gy = 0.0
    try:
        for j in range(m):
            fx, fy = rows[j]
            if fx == 0.0 and fy == 0.0:
                if not math.isfinite(rn[j]):
                    return None
                continue
            qx, qy = nbr[j]
            dx, dy = float(qx) - px, float(qy) - py
            d = math.hypot(dx, dy)
            w = own - rn[j]
            if not math.isfinite(w) or d == 0.0:
                return None
            nx, ny = dx / d, dy / d
            a = (fx * nx + fy * ny) * w
            gx += a * nx
            gy += a * ny
    except (TypeError, ValueError):
        return None
    fx, fy = rows[m]
    return 2.0 * (gx + (own - c) * fx), 2.0 * (gy + (own - c) * fy)
