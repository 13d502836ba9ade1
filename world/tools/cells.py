"""The true partition for the figures and the viewer: ``agent.coverage.partition`` (Eq. 14),
the controller's own code, at the true positions of the live agents."""

from __future__ import annotations

import numpy as np

from agent import coverage


def true_partition(positions, radii, density, domain, mode: str, obstacles=()) -> coverage.Partition:
    """The partition of ``domain`` among agents at ``positions`` (M, 2) with sensing radii
    ``radii`` (M,); the positions are moved just inside the domain first (a true position may
    lie on or past its edge, which the partition rejects or finds degenerate). Raises what ``coverage.partition`` raises
    (``CoverageError`` for coincident agents)."""
    x0, y0, x1, y1 = domain
    eps = 1e-6 * max(x1 - x0, y1 - y0)
    p = np.asarray(positions, dtype=float)
    q = np.column_stack([np.clip(p[:, 0], x0 + eps, x1 - eps), np.clip(p[:, 1], y0 + eps, y1 - eps)])
    return coverage.partition(q, np.asarray(radii, dtype=float), density, domain, mode, obstacles=obstacles)
