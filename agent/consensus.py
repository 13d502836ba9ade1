"""The consensus gradient of Eq. 37-38 (grad_{p_i} J, docs/design.md §4) from one agent's cell,
under three readings of the bisector's velocity in Eq. 33 (``agent.bisector_force``;
docs/mathematics.md, "Which boundary velocity" and "Large swarms"):

``exact``   the true velocity of the Voronoi boundary (Cortés et al.): F_ij = ∫ phi (q - p_i) / d_ij ds
            = 1/2 (∫ phi ds) n_ij + (1/d_ij) (∫ phi s ds) t_ij (s: arc length from the pair's
            axis), the exact gradient of J = sum T^2/E - 2c sum T.
``radial``  the bisector moves with the pair's midpoint, dq/dp_i = I/2:
            F_ij^rad = (F_ij . n_ij) n_ij (no rotation term; not a gradient).
``capped``  the exact force with its rotation term F_ij^t cut to at most |F_ij . n_ij|.

Arcs of the own sensing circle translate rigidly with p_i: the same force in every reading. The
input is an ``agent.coverage.LocalCell``: ``boundary_force`` rows F_j (bisector with neighbour j)
and F_M (own arcs bordering uncovered space), its position and its neighbours' positions.
"""

from __future__ import annotations

import math

from agent.errors import CoverageError
from agent.params import BISECTOR_FORCES


def consensus_gradient(cell, own_ratio: float, neighbour_ratios, target_ratio: float = 0.0, *,
                       bisector: str = "exact") -> tuple[float, float]:
    """grad_{p_i} J = sum_Gamma 2 (R_i - R_o(Gamma)) F_Gamma (Eq. 37; docs/design.md §4) as
    (gx, gy), in the ratio unit x m, with the bisector forces of the chosen reading (module
    docstring). ``cell`` an ``agent.coverage.LocalCell``, ``own_ratio`` R_i,
    ``neighbour_ratios`` (M,) R_j aligned with the cell's neighbours, ``target_ratio`` c (the
    ratio of uncovered space)."""
    if bisector not in BISECTOR_FORCES:
        raise CoverageError(f"bisector: expected one of {BISECTOR_FORCES}, found {bisector!r}")
    rows = cell.boundary_force.tolist()
    m = len(rows) - 1
    try:
        own, c = float(own_ratio), float(target_ratio)
        rn = [float(v) for v in neighbour_ratios]
    except (TypeError, ValueError):
        rn = None
    if rn is None or len(rn) != m:
        import numpy as np

        raise CoverageError(f"neighbour_ratios: expected shape ({m},), found shape {np.shape(neighbour_ratios)}")
    if not (math.isfinite(own) and math.isfinite(c) and all(map(math.isfinite, rn))):
        raise CoverageError(f"ratios: expected finite values, found {(own, rn, c)}")
    gx = gy = 0.0
    if bisector == "exact":
        for rj, (fx, fy) in zip(rn, rows):
            w = own - rj
            gx += w * fx
            gy += w * fy
    else:  # radial: F_ij^rad = (F_ij . n_ij) n_ij; capped: + the rotation term, |t| <= |F . n|
        capped = bisector == "capped"
        px, py = cell.position.tolist()
        for rj, (fx, fy), (qx, qy) in zip(rn, rows, cell.neighbour_positions.tolist()):
            if fx == 0.0 and fy == 0.0:
                continue  # no shared boundary (or a coincident neighbour)
            dx, dy = qx - px, qy - py
            d = math.hypot(dx, dy)
            nx, ny = dx / d, dy / d
            fn = fx * nx + fy * ny
            w = own - rj
            a = fn * w
            gx += a * nx
            gy += a * ny
            if capped:
                tx, ty = fx - fn * nx, fy - fn * ny  # the rotation term (1/d_ij)(∫ phi s ds) t_ij
                tn = math.hypot(tx, ty)
                s = w if tn <= abs(fn) else w * (abs(fn) / tn)
                gx += s * tx
                gy += s * ty
    fx, fy = rows[m]
    return 2.0 * (gx + (own - c) * fx), 2.0 * (gy + (own - c) * fy)


def stiffness(cell, own_capability: float, neighbour_capabilities, *, bisector: str = "exact") -> float:
    """S_i (m^2) bounding agent i's own block of the linearised nominal field about a balanced
    state, || d(k_p grad_{p_i} J) / d p_i || <= 2 k_p S_i / unit^2 (s^-2):
    S_i = sum_Gamma |f_Gamma| (|sum F| / E_i + |F_Gamma| / E_o), f the rows of the reading
    (exact |F|, radial |F . n|, capped sqrt((F . n)^2 + min(|F^t|, |F . n|)^2)), E_o the
    neighbour's capability (no second term for an own arc). For ``agent.stiffness_cap``."""
    if bisector not in BISECTOR_FORCES:
        raise CoverageError(f"bisector: expected one of {BISECTOR_FORCES}, found {bisector!r}")
    rows = cell.boundary_force.tolist()
    caps = [float(c) for c in neighbour_capabilities]
    if len(caps) != len(rows) - 1:
        raise CoverageError(f"neighbour_capabilities: expected {len(rows) - 1} values, found {len(caps)}")
    e_i = float(own_capability)
    if not (e_i > 0.0 and all(c > 0.0 for c in caps)):
        raise CoverageError(f"capabilities: expected positive values, found {(e_i, caps)}")
    tx = sum(r[0] for r in rows)
    ty = sum(r[1] for r in rows)
    total = math.hypot(tx, ty) / e_i
    px, py = cell.position.tolist()
    out = 0.0
    for e_j, (fx, fy), (qx, qy) in zip(caps, rows, cell.neighbour_positions.tolist()):
        full = math.hypot(fx, fy)
        if full == 0.0:
            continue
        if bisector == "exact":
            f = full
        else:
            dx, dy = qx - px, qy - py
            d = math.hypot(dx, dy)
            fn = abs(fx * dx + fy * dy) / d
            tn = math.sqrt(max(full * full - fn * fn, 0.0))
            f = fn if bisector == "radial" else math.hypot(fn, min(tn, fn))
        out += f * (total + full / e_j)
    fx, fy = rows[-1]
    return out + math.hypot(fx, fy) * total
