"""Tests of agent.coverage against an independent reference (Eq. 12-16, docs/design.md §4).

The reference (``ref_cell``) shares no code with the product: ownership of a point is the
definition itself (the closest agent among those whose sensing disk contains the point),
and integrals are taken in polar coordinates around p_i: midpoint rule in angle, and along
each ray the exact breakpoints of every constraint with composite Gauss-Legendre in radius.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from agent.consensus import consensus_gradient as _consensus
from agent.coverage import (
    COINCIDENT_M,
    GaussianMixture,
    LocalCell,
    local_cell,
    partition,
)
from agent.errors import CoverageError
from tests.agent.reference_gradient import cost_gradient


def _grad(*args, **kw):
    """The exact gradient (consensus_gradient's (gx, gy)) as an array."""
    return np.array(_consensus(*args, **kw))


DOMAIN = (0.0, 0.0, 5000.0, 5000.0)
PHI = GaussianMixture.paper()
E_TABLE1 = np.array([1.0, 1.5, 2.0, 2.5, 3.0])
GOLDEN = Path(__file__).parent / "golden" / "coverage_paper_start.json"
PAPER_START_SEED = 2026


# ------------------------------------------------------------------ independent reference


def ref_phi(q):
    """The paper's phi written out (Sec. 5)."""
    out = np.full(q.shape[:-1], 0.3)
    for c in ((2500.0, 4000.0), (1200.0, 1200.0), (3800.0, 1200.0)):
        out += np.exp(-1e-5 * ((q[..., 0] - c[0]) ** 2 + (q[..., 1] - c[1]) ** 2))
    return out


def ref_owner(q, pos, rad, mode, dom=DOMAIN, obstacles=()):
    """Owner of each point: closest agent among those whose disk contains it (sensing) or
    closest agent (full); -1 for uncovered, outside the domain or inside an obstacle."""
    d2 = ((q[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    if mode == "sensing":
        d2 = np.where(d2 <= rad**2, d2, np.inf)
    own = np.argmin(d2, axis=1)
    own[~np.isfinite(d2.min(axis=1))] = -1
    out = (q[:, 0] < dom[0]) | (q[:, 0] > dom[2]) | (q[:, 1] < dom[1]) | (q[:, 1] > dom[3])
    for (cx, cy), ro in obstacles:
        out |= (q[:, 0] - cx) ** 2 + (q[:, 1] - cy) ** 2 < ro**2
    own[out] = -1
    return own


def ref_cell(i, pos, rad, mode, dom=DOMAIN, obstacles=(), density=ref_phi, n_rays=4096):
    """(workload, area, centroid) of agent i's cell by ray casting from p_i (see module doc)."""
    p = pos[i]
    th = (np.arange(n_rays) + 0.5) * (2 * math.pi / n_rays)
    u = np.stack([np.cos(th), np.sin(th)], 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        sx = np.where(u[:, 0] > 0, (dom[2] - p[0]) / u[:, 0], np.where(u[:, 0] < 0, (dom[0] - p[0]) / u[:, 0], np.inf))
        sy = np.where(u[:, 1] > 0, (dom[3] - p[1]) / u[:, 1], np.where(u[:, 1] < 0, (dom[1] - p[1]) / u[:, 1], np.inf))
    smax = np.minimum(sx, sy)
    if mode == "sensing":
        smax = np.minimum(smax, rad[i])
    bps = [np.zeros(n_rays), smax]
    discs = [(pos[j], rad[j]) for j in range(len(pos)) if j != i] + [(np.asarray(c, float), ro) for c, ro in obstacles]
    for j in range(len(pos)):
        if j == i:
            continue
        delta = pos[j] - p
        ud = u @ delta
        with np.errstate(divide="ignore", invalid="ignore"):
            bps.append(np.where(ud > 0, (delta @ delta) / (2 * ud), np.nan))
    for c, ro in discs:
        delta = c - p
        ud = u @ delta
        disc = ud**2 - delta @ delta + ro**2
        sq = np.sqrt(np.where(disc > 0, disc, np.nan))
        bps += [ud - sq, ud + sq]
    B = np.stack(bps, 1)
    B = np.where(np.isfinite(B), np.clip(B, 0.0, smax[:, None]), smax[:, None])
    B.sort(axis=1)
    lo, hi = B[:, :-1], B[:, 1:]
    mid = 0.5 * (lo + hi)
    ray = np.repeat(np.arange(n_rays), lo.shape[1])
    qm = p + mid.reshape(-1, 1) * u[ray]
    keep = (ref_owner(qm, pos, rad, mode, dom, obstacles) == i) & ((hi - lo).ravel() > 0)
    lo, hi, ray = lo.ravel()[keep], hi.ravel()[keep], ray[keep]
    chunks = max(1, int(math.ceil((hi - lo).max() / 150.0)))
    x, w = np.polynomial.legendre.leggauss(12)
    t = (np.arange(chunks)[:, None] + (x[None, :] + 1) / 2).ravel() / chunks
    ww = np.tile(w / 2, chunks) / chunks
    s = lo[:, None] + (hi - lo)[:, None] * t
    wt = (hi - lo)[:, None] * ww * s * (2 * math.pi / n_rays)
    q = p + s[..., None] * u[ray][:, None, :]
    f = density(q) * wt
    mass = f.sum()
    area = wt.sum()
    centroid = (q * f[..., None]).sum((0, 1)) / mass
    return float(mass), float(area), centroid


def paper_start(seed=PAPER_START_SEED):
    """The paper's start: N = 5 uniformly within +-300 m of (2500, 2500), r = 600 m."""
    rng = np.random.default_rng(seed)
    return 2500.0 + rng.uniform(-300.0, 300.0, (5, 2)), np.full(5, 600.0)


def cost_J(pos, rad, E, c, mode, obstacles=()):
    T = partition(pos, rad, PHI, DOMAIN, mode, obstacles=obstacles).workloads
    return float((T**2 / E).sum() - 2 * c * T.sum())


# ------------------------------------------------------------------ configurations

CONFIGS = {
    # heterogeneous radii, overlapping disks
    "hetero_overlap": (
        np.array([[2500.0, 2500.0], [2900.0, 2600.0], [2300.0, 2900.0], [2650.0, 2150.0], [2100.0, 2300.0]]),
        np.array([600.0, 350.0, 800.0, 450.0, 700.0]),
    ),
    # cells clipped by the domain (corner and edges), heterogeneous radii
    "domain_clipped": (
        np.array([[150.0, 200.0], [500.0, 100.0], [4900.0, 2500.0], [4700.0, 2800.0], [2500.0, 4950.0]]),
        np.array([500.0, 300.0, 650.0, 400.0, 550.0]),
    ),
    # two isolated agents plus an overlapping pair
    "isolated": (
        np.array([[1000.0, 1000.0], [4000.0, 4000.0], [2500.0, 2500.0], [2800.0, 2450.0]]),
        np.array([400.0, 600.0, 500.0, 300.0]),
    ),
}


def _all_cases():
    for name in CONFIGS:
        for mode in ("sensing", "full"):
            yield name, mode


# ------------------------------------------------------------------ density


def test_paper_total_mass_closed_form():
    assert PHI.total_mass(DOMAIN) == pytest.approx(8_442_476.53, abs=0.01)


def test_total_mass_matches_tensor_quadrature():
    x, w = np.polynomial.legendre.leggauss(40)
    edges = np.linspace(0.0, 5000.0, 51)
    nodes = ((edges[:-1, None] + edges[1:, None]) / 2 + (edges[1] - edges[0]) / 2 * x).ravel()
    wts = np.tile(w * (edges[1] - edges[0]) / 2, 50)
    X, Y = np.meshgrid(nodes, nodes, indexing="ij")
    ref = (ref_phi(np.stack([X, Y], -1)) * np.outer(wts, wts)).sum()
    assert PHI.total_mass(DOMAIN) == pytest.approx(ref, rel=1e-12)


def test_density_vectorised_and_matches_formula():
    q = np.random.default_rng(0).uniform(0, 5000, (3, 4, 2))
    assert PHI(q).shape == (3, 4)
    np.testing.assert_allclose(PHI(q), ref_phi(q), rtol=1e-14)
    assert PHI((2500.0, 4000.0)) == pytest.approx(1.3 + 2 * math.exp(-1e-5 * (1300**2 + 2800**2)))


def test_density_weights_and_immutability():
    g = GaussianMixture([(0.0, 0.0)], alpha=2e-5, floor=0.0, weights=[2.0])
    assert g((0.0, 0.0)) == pytest.approx(2.0)
    assert g.total_mass((-1e4, -1e4, 1e4, 1e4)) == pytest.approx(2 * math.pi / 2e-5, rel=1e-9)
    with pytest.raises(AttributeError):
        g.alpha = 1.0
    assert GaussianMixture.paper() == PHI


# ------------------------------------------------------------------ workloads vs reference


@pytest.mark.parametrize("name, mode", list(_all_cases()))
def test_workloads_match_independent_reference(name, mode):
    pos, rad = CONFIGS[name]
    part = partition(pos, rad, PHI, DOMAIN, mode)
    for i in range(len(pos)):
        T, A, cen = ref_cell(i, pos, rad, mode)
        assert part.workloads[i] == pytest.approx(T, rel=1e-4), f"workload of agent {i}"
        assert part.areas[i] == pytest.approx(A, rel=1e-4), f"area of agent {i}"
        np.testing.assert_allclose(part.centroids[i], cen, atol=0.05, err_msg=f"centroid of agent {i}")


@pytest.mark.parametrize("mode", ["sensing", "full"])
def test_obstacle_exclusion_matches_reference(mode):
    pos, rad = CONFIGS["hetero_overlap"]
    obstacles = [((2500.0, 2950.0), 200.0), ((2750.0, 2350.0), 120.0), ((200.0, 4800.0), 300.0)]
    part = partition(pos, rad, PHI, DOMAIN, mode, obstacles=obstacles)
    for i in range(len(pos)):
        T, A, _ = ref_cell(i, pos, rad, mode, obstacles=obstacles)
        assert part.workloads[i] == pytest.approx(T, rel=1e-4), f"workload of agent {i}"
        assert part.areas[i] == pytest.approx(A, rel=1e-4), f"area of agent {i}"
    plain = partition(pos, rad, PHI, DOMAIN, mode)
    assert (part.areas <= plain.areas + 1e-6).all()


def test_isolated_agent_is_its_disk():
    cell = local_cell((2500.0, 2500.0), 600.0, np.zeros((0, 2)), np.zeros(0), PHI, DOMAIN)
    assert cell.area == pytest.approx(math.pi * 600.0**2, rel=1e-12)
    g = GaussianMixture([(2500.0, 2500.0)], alpha=1e-5, floor=0.0)
    cell = local_cell((2500.0, 2500.0), 600.0, np.zeros((0, 2)), np.zeros(0), g, DOMAIN)
    assert cell.workload == pytest.approx(math.pi / 1e-5 * (1 - math.exp(-1e-5 * 600.0**2)), rel=1e-8)
    np.testing.assert_allclose(cell.centroid, (2500.0, 2500.0), atol=1e-8)


def test_cell_whose_vertices_lie_on_its_circle():
    """The clipped polygon touches the own circle only at vertices (an agent in the corner of Q,
    the bisector through the points where its circle meets the edges): the cell is the
    polygon, not the disk (found by hypothesis: the cells' areas summed to 14994 m^2 for a
    union of 8390 m^2)."""
    pos, rad = np.array([[0.0, 0.0], [50.0, 50.0]]), np.array([50.0, 50.0])
    cell = local_cell(pos[0], 50.0, pos[1:], rad[1:], PHI, DOMAIN)
    assert cell.area == pytest.approx(1250.0, rel=1e-12)  # the triangle (0, 0), (50, 0), (0, 50)
    assert [p.kind for p in cell.pieces] == ["segment"] * 3
    part = partition(pos, rad, PHI, DOMAIN, "sensing")
    # the quarter disk in Q, the whole second disk, less their lens (d = r sqrt 2: pi r^2 / 2 - r^2)
    union = 0.25 * math.pi * 50.0**2 + math.pi * 50.0**2 - (0.5 * math.pi * 50.0**2 - 50.0**2)
    assert part.areas.sum() == pytest.approx(union, rel=1e-12)


def test_equal_radii_sensing_cell_is_voronoi_cell_in_disk():
    pos, rad = paper_start()
    sens = partition(pos, rad, PHI, DOMAIN, "sensing")
    full = partition(pos, rad, PHI, DOMAIN, "full")
    q = np.random.default_rng(3).uniform(1500, 3500, (200_000, 2))
    own_full = ref_owner(q, pos, rad, "full")
    own_sens = ref_owner(q, pos, rad, "sensing")
    inside = ((q - pos[np.maximum(own_full, 0)]) ** 2).sum(1) <= 600.0**2
    assert np.array_equal(np.where(inside, own_full, -1), own_sens)
    assert (sens.areas < full.areas).all()


# ------------------------------------------------------------------ gradient vs finite differences


def _fd_grad(i, pos, rad, E, c, mode, h=0.5, obstacles=()):
    g = np.zeros(2)
    for a in range(2):
        pp, pm = pos.copy(), pos.copy()
        pp[i, a] += h
        pm[i, a] -= h
        g[a] = (cost_J(pp, rad, E, c, mode, obstacles) - cost_J(pm, rad, E, c, mode, obstacles)) / (2 * h)
    return g


@pytest.mark.parametrize("name, mode", list(_all_cases()))
@pytest.mark.parametrize("target", ["zero", "mean"])
def test_gradient_matches_finite_differences(name, mode, target):
    pos, rad = CONFIGS[name]
    E = E_TABLE1[: len(pos)]
    c = 0.0 if target == "zero" else PHI.total_mass(DOMAIN) / E.sum()
    T = partition(pos, rad, PHI, DOMAIN, mode).workloads
    for i in range(len(pos)):
        g = cost_gradient(i, pos, rad, T / E, PHI, DOMAIN, mode, target_ratio=c)
        fd = _fd_grad(i, pos, rad, E, c, mode)
        assert np.linalg.norm(g - fd) <= 1e-3 * np.linalg.norm(fd), f"agent {i}: {g} vs {fd}"


def test_gradient_with_obstacles_matches_finite_differences():
    pos, rad = CONFIGS["hetero_overlap"]
    obstacles = [((2500.0, 2950.0), 200.0), ((2750.0, 2350.0), 120.0)]
    E = E_TABLE1
    c = PHI.total_mass(DOMAIN) / E.sum()
    T = partition(pos, rad, PHI, DOMAIN, "sensing", obstacles=obstacles).workloads
    for i in range(len(pos)):
        g = cost_gradient(i, pos, rad, T / E, PHI, DOMAIN, "sensing", c, obstacles=obstacles)
        fd = _fd_grad(i, pos, rad, E, c, "sensing", obstacles=obstacles)
        assert np.linalg.norm(g - fd) <= 1e-3 * np.linalg.norm(fd), f"agent {i}"


def test_full_mode_gradient_ignores_target_ratio():
    pos, rad = CONFIGS["hetero_overlap"]
    R = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    g0 = cost_gradient(2, pos, rad, R, PHI, DOMAIN, "full", 0.0)
    g1 = cost_gradient(2, pos, rad, R, PHI, DOMAIN, "full", 123.0)
    np.testing.assert_array_equal(g0, g1)


def test_equal_ratios_equal_radii_pull_towards_uncovered_density():
    # all R equal, c = 0: only the own arcs act (Eq. 37 second term), gradient = 2 R F_s
    pos, rad = paper_start()
    R = np.full(5, 7.0)
    cell = local_cell(pos[0], 600.0, pos[1:], rad[1:], PHI, DOMAIN)
    np.testing.assert_allclose(cost_gradient(0, pos, rad, R, PHI, DOMAIN), 2 * 7.0 * cell.boundary_force[-1])


# ------------------------------------------------------------------ local entry point


@pytest.mark.parametrize("mode", ["sensing", "full"])
def test_local_cell_is_what_partition_and_cost_gradient_use(mode):
    pos, rad = CONFIGS["hetero_overlap"]
    part = partition(pos, rad, PHI, DOMAIN, mode)
    R = part.workloads / E_TABLE1
    for i in range(len(pos)):
        others = [k for k in range(len(pos)) if k != i]
        cell = local_cell(pos[i], rad[i], pos[others], rad[others], PHI, DOMAIN, mode)
        assert isinstance(cell, LocalCell)
        assert cell.workload == part.workloads[i]
        assert cell.area == part.areas[i]
        np.testing.assert_array_equal(cell.centroid, part.centroids[i])
        assert tuple(others[k] for k in cell.neighbours) == part.neighbours[i]
        np.testing.assert_array_equal(
            _grad(cell, R[i], R[others], 5.0), cost_gradient(i, pos, rad, R, PHI, DOMAIN, mode, 5.0)
        )


def test_local_cell_only_needs_relevant_neighbours():
    pos, rad = CONFIGS["isolated"]
    far = local_cell(pos[2], rad[2], pos[[0, 1, 3]], rad[[0, 1, 3]], PHI, DOMAIN)
    near = local_cell(pos[2], rad[2], pos[[3]], rad[[3]], PHI, DOMAIN)
    assert far.workload == pytest.approx(near.workload, rel=1e-13)
    assert far.neighbours == (2,) and near.neighbours == (0,)


def test_full_mode_pruning_is_exact():
    rng = np.random.default_rng(5)
    pos = rng.uniform(0, 5000, (50, 2))
    rad = np.full(50, 600.0)
    part = partition(pos, rad, PHI, DOMAIN, "full")
    assert part.workloads.sum() == pytest.approx(PHI.total_mass(DOMAIN), rel=1e-9)
    assert part.areas.sum() == pytest.approx(25e6, rel=1e-12)
    # neighbour relation of a Voronoi diagram is symmetric
    for i, nb in enumerate(part.neighbours):
        for j in nb:
            assert i in part.neighbours[j]


def test_pieces_are_closed_and_tagged():
    pos, rad = CONFIGS["hetero_overlap"]
    cell = partition(pos, rad, PHI, DOMAIN, "sensing").cells[0]
    pieces = cell.pieces
    starts = np.array([pc.start for pc in pieces])
    ends = np.array([pc.end for pc in pieces])
    # every end point is some piece's start point (closed boundary)
    d = np.sqrt(((ends[:, None, :] - starts[None, :, :]) ** 2).sum(-1)).min(1)
    assert d.max() < 1e-6
    for pc in pieces:
        assert pc.moving == (pc.owner >= 0 or (pc.kind == "arc" and pc.owner == -1 and pc.radius == rad[0]))


# ------------------------------------------------------------------ degenerate input


def test_coincident_agents_partition_raises():
    pos = np.array([[100.0, 100.0], [2000.0, 2000.0], [300.0, 300.0], [2000.0, 2000.0]])
    with pytest.raises(
        CoverageError,
        match=re.escape(
            "positions: expected distinct agents (pairwise distance >= 1e-09 m), "
            "found agents 1 and 3 at distance 0 m"
        ),
    ):
        partition(pos, np.full(4, 500.0), PHI, DOMAIN)


@pytest.mark.parametrize("mode", ["sensing", "full"])
def test_coincident_neighbour_is_ignored_by_local_cell(mode):
    p = np.array([2000.0, 2000.0])
    nb = np.array([[2000.0, 2000.0 + 0.1 * COINCIDENT_M], [2300.0, 2000.0]])
    cell = local_cell(p, 500.0, nb, [500.0, 500.0], PHI, DOMAIN, mode)
    alone = local_cell(p, 500.0, nb[1:], [500.0], PHI, DOMAIN, mode)
    assert cell.ignored == (0,)
    assert cell.workload == alone.workload
    assert np.isfinite(_grad(cell, 1.0, [1.0, 2.0])).all()


def test_empty_cell_centroid_is_own_position():
    p = (2000.0, 2000.0)
    cell = local_cell(p, 300.0, np.zeros((0, 2)), np.zeros(0), PHI, DOMAIN, obstacles=[((2000.0, 2000.0), 400.0)])
    assert cell.workload == 0.0 and cell.area == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_array_equal(cell.centroid, p)
    np.testing.assert_array_equal(_grad(cell, 0.0, []), [0.0, 0.0])


def test_agent_on_domain_corner():
    cell = local_cell((0.0, 0.0), 600.0, np.zeros((0, 2)), np.zeros(0), PHI, DOMAIN)
    assert cell.area == pytest.approx(math.pi * 600.0**2 / 4, rel=1e-12)


# ------------------------------------------------------------------ errors

POS = np.array([[1000.0, 1000.0], [2000.0, 2000.0], [3000.0, 1000.0]])
RAD = np.array([500.0, 500.0, 500.0])

BAD_PARTITION = [
    (dict(positions=np.zeros((3, 3))), "positions: expected shape (N, 2), found shape (3, 3)"),
    (dict(positions=np.zeros(6)), "positions: expected shape (N, 2), found shape (6,)"),
    (dict(positions=np.zeros((0, 2))), "positions: expected at least one agent, found shape (0, 2)"),
    (dict(positions=np.array([[1.0, 2.0], [np.nan, 3.0], [4.0, 5.0]])), "positions: expected finite values, found"),
    (dict(positions=np.array([[1.0, 2.0], [np.inf, 3.0], [4.0, 5.0]])), "positions: expected finite values, found"),
    (
        dict(positions=np.array([[1.0, 2.0], [10.0, 20.0], [6000.0, 10.0]])),
        "positions: expected points inside the domain (0.0, 0.0, 5000.0, 5000.0), found [6000.0, 10.0] at index 2",
    ),
    (dict(radii=np.array([500.0, 0.0, 500.0])), "radii: expected radii > 0 m, found [500.0, 0.0, 500.0]"),
    (dict(radii=np.array([500.0, -1.0, 500.0])), "radii: expected radii > 0 m, found [500.0, -1.0, 500.0]"),
    (dict(radii=np.array([500.0, 500.0])), "radii: expected shape (3,), found shape (2,)"),
    (dict(radii=np.array([500.0, np.nan, 500.0])), "radii: expected finite values, found [500.0, nan, 500.0]"),
    (dict(mode="voronoi"), "mode: expected one of 'sensing', 'full', found 'voronoi'"),
    (dict(domain=(0.0, 0.0, -1.0, 5.0)), "domain: expected xmin < xmax and ymin < ymax, found (0.0, 0.0, -1.0, 5.0)"),
    (dict(domain=(0.0, 0.0, 5.0)), "domain: expected (xmin, ymin, xmax, ymax), found (0.0, 0.0, 5.0)"),
    (dict(domain=(0.0, 0.0, np.inf, 5.0)), "domain: expected finite values, found (0.0, 0.0, inf, 5.0)"),
    (dict(density=lambda q: 1.0), "density: expected a GaussianMixture, found function"),
    (dict(obstacles=[((1.0, 2.0), -3.0)]), "obstacles: expected radius > 0 m, found ((1.0, 2.0), -3.0) at index 0"),
    (dict(obstacles=[(1.0, 2.0)]), "obstacles: expected items ((x, y), radius), found (1.0, 2.0) at index 0"),
]


@pytest.mark.parametrize("bad, message", BAD_PARTITION, ids=[m.split(":")[0] + str(k) for k, (_, m) in enumerate(BAD_PARTITION)])
def test_partition_bad_input(bad, message):
    args = dict(positions=POS, radii=RAD, density=PHI, domain=DOMAIN, mode="sensing")
    args.update({k: v for k, v in bad.items() if k != "obstacles"})
    with pytest.raises(CoverageError, match="^" + re.escape(message)):
        partition(**args, obstacles=bad.get("obstacles", ()))
    assert issubclass(CoverageError, ValueError)


BAD_GRADIENT = [
    (dict(i=3), "i: expected an agent index in [0, 3), found 3"),
    (dict(i=-1), "i: expected an agent index in [0, 3), found -1"),
    (dict(i=1.0), "i: expected an agent index in [0, 3), found 1.0"),
    (dict(ratios=np.ones(2)), "ratios: expected shape (3,), found shape (2,)"),
    (dict(ratios=np.array([1.0, np.nan, 1.0])), "ratios: expected finite values, found [1.0, nan, 1.0]"),
    (dict(target_ratio=math.inf), "target_ratio: expected a finite number, found inf"),
    (dict(mode="Full"), "mode: expected one of 'sensing', 'full', found 'Full'"),
]


@pytest.mark.parametrize("bad, message", BAD_GRADIENT, ids=[m.split(":")[0] + str(k) for k, (_, m) in enumerate(BAD_GRADIENT)])
def test_cost_gradient_bad_input(bad, message):
    args = dict(i=0, positions=POS, radii=RAD, ratios=np.ones(3), density=PHI, domain=DOMAIN, mode="sensing", target_ratio=0.0)
    args.update(bad)
    with pytest.raises(CoverageError, match="^" + re.escape(message)):
        cost_gradient(**args)


BAD_LOCAL = [
    (dict(p_i=(1.0, 2.0, 3.0)), "p_i: expected shape (2,), found shape (3,)"),
    (dict(p_i=(np.nan, 2.0)), "p_i: expected finite values, found [nan, 2.0]"),
    (dict(p_i=(-1.0, 2.0)), "p_i: expected points inside the domain (0.0, 0.0, 5000.0, 5000.0), found [-1.0, 2.0] at index 0"),
    (dict(r_i=0.0), "r_i: expected a finite number > 0 (m), found 0.0"),
    (dict(r_i=math.nan), "r_i: expected a finite number > 0 (m), found nan"),
    (dict(neighbour_positions=np.zeros((2, 3))), "neighbour_positions: expected shape (N, 2), found shape (2, 3)"),
    (dict(neighbour_radii=[1.0]), "neighbour_radii: expected shape (2,), found shape (1,)"),
    (dict(neighbour_radii=[1.0, 0.0]), "neighbour_radii: expected radii > 0 m, found [1.0, 0.0]"),
    (dict(mode="sense"), "mode: expected one of 'sensing', 'full', found 'sense'"),
]


@pytest.mark.parametrize("bad, message", BAD_LOCAL, ids=[m.split(":")[0] + str(k) for k, (_, m) in enumerate(BAD_LOCAL)])
def test_local_cell_bad_input(bad, message):
    args = dict(p_i=(1000.0, 1000.0), r_i=500.0, neighbour_positions=POS[1:], neighbour_radii=RAD[1:], density=PHI, domain=DOMAIN, mode="sensing")
    args.update(bad)
    with pytest.raises(CoverageError, match="^" + re.escape(message)):
        local_cell(**args)


def test_gradient_method_bad_input():
    cell = local_cell((1000.0, 1000.0), 500.0, POS[1:], RAD[1:], PHI, DOMAIN)
    with pytest.raises(CoverageError, match=re.escape("neighbour_ratios: expected shape (2,), found shape (3,)")):
        _grad(cell, 1.0, [1.0, 2.0, 3.0])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(centers=[1.0, 2.0]), "centers: expected shape (K, 2), found shape (2,)"),
        (dict(centers=[(0.0, 0.0)], alpha=0.0), "alpha: expected a finite number > 0, found 0.0"),
        (dict(centers=[(0.0, 0.0)], floor=-1.0), "floor: expected a finite number >= 0, found -1.0"),
        (dict(centers=[(0.0, 0.0)], weights=[1.0, 2.0]), "weights: expected shape (1,), found shape (2,)"),
        (dict(centers=[(0.0, 0.0)], weights=[-1.0]), "weights: expected finite values >= 0, found [-1.0]"),
    ],
)
def test_density_bad_input(kwargs, message):
    with pytest.raises(CoverageError, match="^" + re.escape(message)):
        GaussianMixture(**kwargs)


def test_unknown_keyword_raises():
    with pytest.raises(TypeError):
        partition(POS, RAD, PHI, DOMAIN, modee="full")


# ------------------------------------------------------------------ golden file

GOLDEN_TOLERANCES = {"workload_rel": 1e-8, "area_rel": 1e-9, "centroid_abs_m": 1e-5, "gradient_rel": 1e-7}


def _golden_values():
    pos, rad = paper_start()
    E = E_TABLE1
    out = {
        "description": "agent.coverage on the paper's start (N = 5 within +-300 m of (2500, 2500), r = 600 m, Table 1 E)",
        "seed": PAPER_START_SEED,
        "positions_m": pos.tolist(),
        "radii_m": rad.tolist(),
        "capabilities": E.tolist(),
        "tolerances": GOLDEN_TOLERANCES,
    }
    for mode in ("sensing", "full"):
        part = partition(pos, rad, PHI, DOMAIN, mode)
        R = part.workloads / E
        c = PHI.total_mass(DOMAIN) / E.sum()
        out[mode] = {
            "workloads_m2": part.workloads.tolist(),
            "areas_m2": part.areas.tolist(),
            "centroids_m": part.centroids.tolist(),
            "neighbours": [list(nb) for nb in part.neighbours],
            "gradient_c0": [cost_gradient(i, pos, rad, R, PHI, DOMAIN, mode, 0.0).tolist() for i in range(5)],
            "gradient_cmean": [cost_gradient(i, pos, rad, R, PHI, DOMAIN, mode, c).tolist() for i in range(5)],
        }
    return out


def test_golden_paper_start():
    if os.environ.get("AUVSWARM_REGEN_GOLDEN") == "1":
        GOLDEN.write_text(json.dumps(_golden_values(), indent=1) + "\n")
    gold = json.loads(GOLDEN.read_text())
    tol = gold["tolerances"]
    pos, rad = paper_start()
    np.testing.assert_array_equal(pos, np.array(gold["positions_m"]))
    now = _golden_values()
    for mode in ("sensing", "full"):
        g, n = gold[mode], now[mode]
        np.testing.assert_allclose(n["workloads_m2"], g["workloads_m2"], rtol=tol["workload_rel"])
        np.testing.assert_allclose(n["areas_m2"], g["areas_m2"], rtol=tol["area_rel"])
        np.testing.assert_allclose(n["centroids_m"], g["centroids_m"], rtol=0, atol=tol["centroid_abs_m"])
        assert n["neighbours"] == g["neighbours"]
        for key in ("gradient_c0", "gradient_cmean"):
            a, b = np.array(n[key]), np.array(g[key])
            assert np.linalg.norm(a - b) <= tol["gradient_rel"] * np.linalg.norm(b), key
    # and the golden values themselves agree with the independent reference
    for i in range(5):
        T, _, _ = ref_cell(i, pos, rad, "sensing", n_rays=2048)
        assert gold["sensing"]["workloads_m2"][i] == pytest.approx(T, rel=1e-4)


@pytest.mark.parametrize("mode", ["sensing", "full"])
def test_many_neighbours_take_the_vectorised_path_with_the_same_answer(mode):
    """Above 16 neighbours ``local_cell`` prunes them with numpy first; the cells, workloads
    and gradients equal the independent reference and the few-neighbour path."""
    rng = np.random.default_rng(11)
    pos = rng.uniform(200.0, 4800.0, (30, 2))
    rad = rng.uniform(400.0, 900.0, 30)
    part = partition(pos, rad, PHI, DOMAIN, mode)
    E = np.resize(E_TABLE1, 30)
    R = part.workloads / E
    for i in (0, 7, 19):
        T, A, _ = ref_cell(i, pos, rad, mode)
        assert part.workloads[i] == pytest.approx(T, rel=1e-4)
        assert part.areas[i] == pytest.approx(A, rel=1e-4)
        others = np.delete(np.arange(30), i)
        many = local_cell(pos[i], rad[i], pos[others], rad[others], PHI, DOMAIN, mode)
        near = np.argsort(np.hypot(*(pos[others] - pos[i]).T))[:12]  # all that matter here
        few = local_cell(pos[i], rad[i], pos[others][near], rad[others][near], PHI, DOMAIN, mode)
        assert many.workload == pytest.approx(few.workload, rel=1e-12)
        g_many = _grad(many, R[i], R[others], 300.0)
        g_few = _grad(few, R[i], R[others][near], 300.0)
        np.testing.assert_allclose(g_many, g_few, rtol=1e-10, atol=1e-9)


# ------------------------------------------------------------------ quadrature paths


@pytest.mark.parametrize("mode", ["full", "sensing"])
def test_lone_agent_axis_parallel_and_mixed_pieces(mode):
    """A lone agent's cell: in full mode the domain rectangle (axis-parallel pieces only: the
    erf of their constant coordinate is taken once per piece) against the closed form; near
    a corner (sensing: arcs and axis-parallel segments together) against the reference."""
    none_p, none_r = np.zeros((0, 2)), np.zeros(0)
    if mode == "full":
        cell = local_cell((2500.0, 2500.0), 800.0, none_p, none_r, PHI, DOMAIN, mode)
        assert cell.workload == pytest.approx(PHI.total_mass(DOMAIN), rel=1e-9)  # quadrature: 1.5e-11
        assert cell.area == pytest.approx(5000.0 * 5000.0, rel=1e-12)
    p = np.array([[300.0, 400.0]])
    cell = local_cell(p[0], 800.0, none_p, none_r, PHI, DOMAIN, mode)
    T, A, c = ref_cell(0, p, np.array([800.0]), mode)
    assert cell.workload == pytest.approx(T, rel=1e-4)
    assert cell.area == pytest.approx(A, rel=1e-4)
    assert np.allclose(cell.centroid, c, atol=0.05)
