"""The numba kernel of agent.coverage (agent/_coverage_kernel.py, the package's only cell path)
against the numpy reference (tests/agent/reference_coverage.py: the Python geometry and the
vectorised quadrature) on many random cells: both modes, obstacles, heterogeneous radii
(r_j < r_i: neighbour circles and chords; r_j > r_i: own arcs split), many neighbours,
coincident neighbours, agents on the domain border."""

from __future__ import annotations

import math

import numpy as np
import pytest

import agent._coverage_kernel as K
from agent.consensus import consensus_gradient
from agent.coverage import GaussianMixture, local_cell, partition
from tests.agent import reference_coverage as ref
from tests.agent.reference_coverage import reference_cell

DOMAIN = (0.0, 0.0, 5000.0, 5000.0)
PHI = GaussianMixture.paper()


def _force_scale(cell, pn):
    """Bound of sum over nodes |phi (q - p_i) w| / d: the size of the terms a boundary force
    sums (they cancel, e.g. around a full own circle, so the force itself can be tiny)."""
    p = np.asarray(cell.position)
    d = np.hypot(*(np.asarray(pn, float).reshape(-1, 2) - p).T)
    d = d[d >= 1e-9]
    den = min([cell.radius_m, *d.tolist()])
    total = 0.0
    for pc in cell.pieces:
        if pc.kind == "segment":
            ln = math.dist(pc.start, pc.end)
            reach = max(math.dist(pc.start, p), math.dist(pc.end, p))
        else:
            ln = pc.radius * abs(pc.theta1 - pc.theta0)
            reach = math.dist(pc.center, p) + pc.radius
        total += ln * reach
    return 3.3 * total / den  # 3.3 = max of the paper's phi


def _assert_same(a, b, tag, pn):
    scale = max(abs(b.workload), 1.0)
    assert abs(a.workload - b.workload) <= 1e-12 * scale, tag
    assert abs(a.area - b.area) <= 1e-12 * max(abs(b.area), 1.0), tag
    np.testing.assert_allclose(a.centroid, b.centroid, rtol=1e-12, atol=1e-9, err_msg=tag)
    np.testing.assert_array_equal(a.position, b.position, err_msg=tag)
    fa, fb = np.asarray(a.boundary_force), np.asarray(b.boundary_force)
    assert fa.shape == fb.shape, tag
    assert np.abs(fa - fb).max(initial=0.0) <= 1e-12 * max(_force_scale(b, pn), 1.0), tag
    assert a.neighbours == b.neighbours, tag
    assert a.ignored == b.ignored, tag
    assert a.mode == b.mode and a.radius_m == b.radius_m, tag
    pa, pb = a.pieces, b.pieces
    assert len(pa) == len(pb), tag
    for x, y in zip(pa, pb):
        assert (x.kind, x.owner, x.moving) == (y.kind, y.owner, y.moving), tag
        assert type(x.owner) is int, tag
        for u, v in ((x.start, y.start), (x.end, y.end)):
            np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-9, err_msg=tag)
        if x.kind == "arc":
            assert x.center == y.center and x.radius == y.radius, tag
            assert abs(x.theta0 - y.theta0) <= 1e-12 and abs(x.theta1 - y.theta1) <= 1e-12, tag


def _random_case(rng, k):
    kind = k % 6
    n = int(rng.integers(1, 8)) if kind < 4 else int(rng.integers(17, 45))  # > 16: numpy pruning path
    if kind in (0, 4):
        pos = 2500.0 + rng.uniform(-400.0, 400.0, (n, 2))  # paper-like start
    elif kind == 1:
        pos = rng.uniform(0.0, 5000.0, (n, 2))
        pos[0] = rng.choice([0.0, 5000.0], 2) + rng.uniform(-1.0, 1.0, 2) * (rng.random() < 0.5) * 50.0
        pos = np.clip(pos, 0.0, 5000.0)  # on or near the border / a corner
    else:
        pos = rng.uniform(0.0, 5000.0, (n, 2))
    if kind in (2, 3, 5) and rng.random() < 0.7:
        rad = rng.uniform(300.0, 1200.0, n)  # heterogeneous
    else:
        rad = np.full(n, 600.0)
    if n > 1 and rng.random() < 0.1:
        pos[1] = np.clip(pos[0] + 1e-12, 0.0, 5000.0)  # coincident neighbour: ignored
    obstacles = ()
    if kind in (3, 5) or rng.random() < 0.2:
        m = int(rng.integers(1, 4))
        obstacles = tuple(
            ((float(x), float(y)), float(ro))
            for (x, y), ro in zip(pos[0] + rng.uniform(-900.0, 900.0, (m, 2)), rng.uniform(50.0, 400.0, m))
        )
    return pos, rad, obstacles


@pytest.mark.parametrize("mode", ["sensing", "full"])
def test_kernel_matches_reference_on_random_cells(mode):
    rng = np.random.default_rng(20261 if mode == "sensing" else 20262)
    kinds = {"convex": 0, "unequal radii": 0, "obstacles": 0}
    for k in range(240):
        pos, rad, obstacles = _random_case(rng, k)
        n = len(pos)
        E = rng.uniform(1.0, 3.0, n)
        for i in range(min(n, 3)):
            o = np.delete(np.arange(n), i)
            args = (pos[i], rad[i], pos[o], rad[o], PHI, DOMAIN, mode)
            a = local_cell(*args, obstacles=obstacles)
            b = reference_cell(*args, obstacles=obstacles)
            tag = f"case {k} agent {i}"
            _assert_same(a, b, tag, pos[o])
            near = np.hypot(*(pos[o] - pos[i]).T) < rad[i] + rad[o]
            if obstacles:
                kinds["obstacles"] += 1
            elif mode == "sensing" and (rad[o][near] != rad[i]).any():
                kinds["unequal radii"] += 1
            else:
                kinds["convex"] += 1
            ratios = rng.uniform(0.5, 2.0, n) * 1e5 / E
            c = float(rng.uniform(0.0, 2e5))
            ga = np.array(consensus_gradient(a, ratios[i], ratios[o], c, bisector="exact"))
            f = b.boundary_force
            gb = 2.0 * ((ratios[i] - ratios[o]) @ f[:-1] + (ratios[i] - c) * f[-1])
            # relative to the size of the terms it sums (see _force_scale)
            dr = np.abs(np.concatenate([ratios[i] - ratios[o], [ratios[i] - c]])).max()
            size = 2.0 * dr * _force_scale(b, pos[o])
            assert np.linalg.norm(ga - gb) <= 1e-12 * max(size, 1.0), tag
    # every kind of cell is exercised
    assert kinds["convex"] > 50 and kinds["obstacles"] > 100, kinds
    assert mode == "full" or kinds["unequal radii"] > 20, kinds


def test_kernel_matches_reference_with_unequal_radii():
    """Sensing mode, N = 5 at a paper-like start with radii 300-900 m: cells bounded by smaller
    neighbours' circles and chords (r_j < r_i) and own arcs split by larger ones (r_j > r_i)."""
    rng = np.random.default_rng(9)
    split = chords = 0
    for k in range(60):
        pos = 2500.0 + rng.uniform(-500.0, 500.0, (5, 2))
        rad = rng.uniform(300.0, 900.0, 5)
        for i in range(5):
            o = np.delete(np.arange(5), i)
            a = local_cell(pos[i], rad[i], pos[o], rad[o], PHI, DOMAIN, "sensing")
            b = reference_cell(pos[i], rad[i], pos[o], rad[o], PHI, DOMAIN, "sensing")
            _assert_same(a, b, f"case {k} agent {i}", pos[o])
            near = np.hypot(*(pos[o] - pos[i]).T) < rad[i] + rad[o]
            chords += bool((rad[o][near] < rad[i]).any())
            split += sum(pc.kind == "arc" and pc.owner >= 0 for pc in a.pieces)
    assert chords > 100 and split > 50, (chords, split)


@pytest.mark.parametrize("mode", ["sensing", "full"])
def test_partition_kernel_matches_reference(mode):
    rng = np.random.default_rng(7)
    pos = rng.uniform(0.0, 5000.0, (25, 2))
    rad = rng.uniform(400.0, 900.0, 25)
    obstacles = [((2500.0, 2500.0), 300.0)]
    a = partition(pos, rad, PHI, DOMAIN, mode, obstacles=obstacles)
    for i in range(25):
        o = list(a.others[i])
        b = reference_cell(pos[i], rad[i], pos[o], rad[o], PHI, DOMAIN, mode, obstacles=obstacles)
        _assert_same(a.cells[i], b, f"agent {i}", pos[o])
        assert a.neighbours[i] == tuple(o[k] for k in b.neighbours)


def test_kernel_takes_any_array_layout():
    """Read-only and non-contiguous inputs give the same cell (the wrapper hands the kernel
    one array type, so no second specialisation is compiled)."""
    rng = np.random.default_rng(3)
    big = rng.uniform(2000.0, 3000.0, (6, 4))
    pn = big[:, ::2]  # non-contiguous
    rn = np.full(12, 600.0)[::2]
    ro = np.ascontiguousarray(pn)
    ro.setflags(write=False)
    p = np.array([2500.0, 2500.0])
    for mode in ("sensing", "full"):
        a = local_cell(p, 600.0, pn, rn, PHI, DOMAIN, mode)
        b = local_cell(p, 600.0, ro, np.ascontiguousarray(rn), PHI, DOMAIN, mode)
        _assert_same(a, b, mode, pn)
        _assert_same(a, reference_cell(p, 600.0, pn, rn, PHI, DOMAIN, mode), mode, pn)
    assert len(K.cell.signatures) == 1, K.cell.signatures


def test_kernel_constants_are_the_reference_constants():
    np.testing.assert_array_equal(K.GL_T, ref._GL_T)
    np.testing.assert_array_equal(K.GL_W2, ref._GL_W2)
    assert K.GL_N == ref._GL_N
    assert K.ARC_SUB_PER_RAD == ref._ARC_SUB_PER_RAD
    assert K.MIN_PIECE_M == ref._MIN_PIECE_M
    assert K.TEST_EPS_M == ref._TEST_EPS_M
    assert K.COINCIDENT_M == ref.COINCIDENT_M
    assert K.TWO_PI == ref._TWO_PI


def test_erf_is_exactly_one_beyond_six():
    """The kernel skips erf for |z| >= 6, where libm's erf is exactly +-1.0."""
    z = np.concatenate([np.linspace(6.0, 30.0, 20001), [6.0, np.nextafter(6.0, 7.0), 1e3]])
    assert all(math.erf(v) == 1.0 and math.erf(-v) == -1.0 for v in z.tolist())
    assert K._erf.py_func(6.0) == 1.0 and K._erf.py_func(-7.5) == -1.0
    assert K._erf.py_func(0.3) == math.erf(0.3)


def test_gaussian_mixture_kernel_parameters():
    phi = GaussianMixture([(1.0, 2.0), (3.0, 4.0)], alpha=2e-5, floor=0.1, weights=[0.5, 2.0])
    d = ref._Density(phi)
    v = phi._kparams
    assert v[0] == 2 and v[1] == d._sqrt_a and v[2] == phi.floor and v[3] == phi.alpha
    assert v[4] == d._piece_m and v[5] == d._half_sqrt_pi_a and v[6] == 0.5 / phi.alpha
    np.testing.assert_array_equal(v[7:9], d._scaled_cx)
    np.testing.assert_array_equal(v[9:11], d._scaled_cy)
    np.testing.assert_array_equal(v[11:13], phi.weights)
    np.testing.assert_array_equal(v[13:15], phi.centers[:, 0])
    np.testing.assert_array_equal(v[15:17], phi.centers[:, 1])
