"""Property tests (hypothesis) of agent.coverage: areas and masses add up (Eq. 14-15)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.coverage import GaussianMixture, partition

DOMAIN = (0.0, 0.0, 5000.0, 5000.0)
PHI = GaussianMixture.paper()
_X, _W = np.polynomial.legendre.leggauss(24)


def union_area_in_domain(pos, rad, dom=DOMAIN):
    """Area of (union of disks) ∩ domain, independent of agent.coverage: integrate the length
    of the union of vertical chords over x, between every x where that length is not smooth,
    with the substitution x = a + (b - a)(1 - cos t)/2 that absorbs the sqrt end points."""
    xmin, ymin, xmax, ymax = dom
    br = [xmin, xmax]
    for (cx, cy), r in zip(pos, rad):
        br += [cx - r, cx + r]
        for yy in (ymin, ymax):
            if abs(yy - cy) < r:
                h = math.sqrt(r * r - (yy - cy) ** 2)
                br += [cx - h, cx + h]
    n = len(pos)
    for a in range(n):
        for b in range(a + 1, n):
            d = math.dist(pos[a], pos[b])
            ra, rb = rad[a], rad[b]
            if abs(ra - rb) < d < ra + rb:
                ell = (d * d + ra * ra - rb * rb) / (2 * d)
                h = math.sqrt(max(ra * ra - ell * ell, 0.0))
                ux, uy = (pos[b][0] - pos[a][0]) / d, (pos[b][1] - pos[a][1]) / d
                mx = pos[a][0] + ell * ux
                br += [mx - h * uy, mx + h * uy]
    br = np.unique(np.clip(br, xmin, xmax))
    total = 0.0
    t = (_X + 1) * math.pi / 2
    for a, b in zip(br[:-1], br[1:]):
        xs = a + (b - a) * (1 - np.cos(t)) / 2
        jac = (b - a) / 2 * np.sin(t) * math.pi / 2
        for x, w in zip(xs, _W * jac):
            iv = []
            for (cx, cy), r in zip(pos, rad):
                if abs(x - cx) < r:
                    h = math.sqrt(r * r - (x - cx) ** 2)
                    lo, hi = max(cy - h, ymin), min(cy + h, ymax)
                    if hi > lo:
                        iv.append((lo, hi))
            iv.sort()
            length, end = 0.0, -math.inf
            for lo, hi in iv:
                if hi > end:
                    length += hi - max(lo, end)
                    end = hi
            total += w * length
    return total


coord = st.floats(0.0, 5000.0, allow_nan=False, allow_infinity=False)
agents = st.integers(1, 7).flatmap(
    lambda n: st.tuples(
        st.lists(st.tuples(coord, coord), min_size=n, max_size=n, unique=True),
        st.lists(st.floats(50.0, 1500.0), min_size=n, max_size=n),
    )
)
PROPS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _distinct(pos):
    d = np.sqrt(((pos[:, None] - pos[None]) ** 2).sum(-1)) + np.eye(len(pos)) * 1e9
    return d.min() > 1e-3


@PROPS
@given(agents)
def test_sensing_areas_add_up_to_covered_area(cfg):
    pos, rad = np.array(cfg[0], float), np.array(cfg[1], float)
    if not _distinct(pos):
        return
    part = partition(pos, rad, PHI, DOMAIN, "sensing")
    ref = union_area_in_domain(pos, rad)
    assert abs(part.areas.sum() - ref) <= 1e-7 * ref + 1e-3
    assert (part.areas > 0).all()
    # the Gaussian part is >= 0 (up to quadrature error, relative to the workload)
    assert (part.workloads - 0.3 * part.areas >= -1e-8 * part.workloads).all()


@PROPS
@given(agents)
def test_full_mode_areas_and_workloads_add_up(cfg):
    pos, rad = np.array(cfg[0], float), np.array(cfg[1], float)
    if not _distinct(pos):
        return
    part = partition(pos, rad, PHI, DOMAIN, "full")
    assert part.areas.sum() == np.float64(part.areas.sum())
    assert abs(part.areas.sum() - 25e6) <= 1e-9 * 25e6
    assert abs(part.workloads.sum() - 8_442_476.53) <= 1e-6 * 8_442_476.53
    assert abs(part.workloads.sum() - PHI.total_mass(DOMAIN)) <= 1e-9 * PHI.total_mass(DOMAIN)


@PROPS
@given(agents, st.floats(-2000.0, 2000.0), st.floats(-2000.0, 2000.0))
def test_partition_is_translation_covariant(cfg, dx, dy):
    pos, rad = np.array(cfg[0], float), np.array(cfg[1], float)
    if not _distinct(pos):
        return
    dom2 = (dx, dy, 5000.0 + dx, 5000.0 + dy)
    phi2 = GaussianMixture(PHI.centers + (dx, dy), alpha=PHI.alpha, floor=PHI.floor)
    for mode in ("sensing", "full"):
        a = partition(pos, rad, PHI, DOMAIN, mode)
        b = partition(pos + (dx, dy), rad, phi2, dom2, mode)
        np.testing.assert_allclose(b.workloads, a.workloads, rtol=1e-8, atol=1e-6)
        np.testing.assert_allclose(b.centroids - (dx, dy), a.centroids, atol=1e-5)
