"""grad_{p_i} J of one agent from everybody's positions and ratios, through the package's one cell
function and agent/consensus.py: the exact reading of Eq. 33 (docs/design.md §4) that the tests
hold the controllers' gradient and finite differences of J to."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from agent.consensus import consensus_gradient
from agent.coverage import GaussianMixture, _cell, _check_all, _fail


def cost_gradient(
    i: int,
    positions,
    radii,
    ratios,
    density: GaussianMixture,
    domain,
    mode: str = "sensing",
    target_ratio: float = 0.0,
    *,
    obstacles: Sequence = (),
) -> np.ndarray:
    """grad_{p_i} J (2,) of J = sum_k T_k^2/E_k - 2c sum_k T_k (docs/design.md §4; Eq. 37 when
    c = 0), the exact reading of Eq. 33 (agent/consensus.py).

    ``ratios`` (N,) R_k = T_k / E_k as agent i knows them (any unit; the result is in that
    unit x m), ``target_ratio`` c: the ratio assigned to uncovered space.
    """
    pos, rad, dom, obs = _check_all(positions, radii, density, domain, mode, obstacles)
    n = len(pos)
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not (0 <= i < n):
        raise _fail("i", f"an agent index in [0, {n})", repr(i))
    rat = np.asarray(ratios, dtype=float)
    if rat.shape != (n,):
        raise _fail("ratios", f"shape ({n},)", f"shape {rat.shape}")
    if not np.isfinite(rat).all():
        raise _fail("ratios", "finite values", rat.tolist())
    try:
        c = float(target_ratio)
    except (TypeError, ValueError):
        raise _fail("target_ratio", "a finite number", repr(target_ratio)) from None
    if not math.isfinite(c):
        raise _fail("target_ratio", "a finite number", target_ratio)
    others = np.delete(np.arange(n), i)
    cell = _cell(float(pos[i, 0]), float(pos[i, 1]), float(rad[i]), pos[others], rad[others], density, dom, mode, obs)
    return np.array(consensus_gradient(cell, rat[i], rat[others], c, bisector="exact"))
