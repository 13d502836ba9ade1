"""The one entry of each layer takes what the controller holds (floats, tuples, lists of pairs)
and arrays alike: ``coverage.local_cell``, ``consensus.consensus_gradient`` and
``SafetyFilter.filter`` give the same results bit for bit for every form (the trajectories
depend on every bit), and name invalid input in the controller's forms too. ``SafetyResult``
builds its arrays when read: they must hold the floats the filter computed with.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from agent import coverage
from agent.consensus import consensus_gradient
from agent.errors import CoverageError
from agent.params import BISECTOR_FORCES, SafetyParams, VehicleParams
from agent.safety import SafetyError, SafetyFilter

DOM = (0.0, 0.0, 5000.0, 5000.0)
PHI = coverage.GaussianMixture([(2500.0, 4000.0), (1200.0, 1200.0), (3800.0, 1200.0)])
VP, SP = VehicleParams(), SafetyParams(dt_s=0.1)


def same_cell(a, b):
    assert a.workload == b.workload and a.area == b.area and a.radius_m == b.radius_m and a.mode == b.mode
    assert a.neighbours == b.neighbours and a.ignored == b.ignored
    for name in ("position", "centroid", "boundary_force"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert a.pieces == b.pieces


def random_cells(seed, n=40):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        m = int(rng.integers(0, 7))
        c = rng.uniform(500.0, 4500.0, 2)
        p = c + rng.uniform(-400.0, 400.0, 2)
        q = [tuple(c + rng.uniform(-900.0, 900.0, 2)) for _ in range(m)]
        r = [float(rng.choice([600.0, 450.0, 800.0])) if rng.random() < 0.3 else 600.0 for _ in range(m)]
        yield float(p[0]), float(p[1]), q, r


@pytest.mark.parametrize("mode", coverage.MODES)
@pytest.mark.parametrize("seed", [1, 2])
def test_local_cell_takes_floats_and_lists_as_arrays_bit_for_bit(mode, seed):
    """The controller passes (px, py), lists of pairs and of floats: the same cell as arrays."""
    for px, py, q, r in random_cells(seed):
        want = coverage.local_cell(np.array([px, py]), 600.0, np.array(q).reshape(-1, 2), np.array(r), PHI, DOM,
                                   mode=mode)
        same_cell(coverage.local_cell((px, py), 600.0, q, r, PHI, DOM, mode=mode), want)
    # a domain given as a list, an int radius, a coincident neighbour, obstacles
    q, r = [(2400.0, 2500.0), (2600.0, 2520.0)], [600.0, 600.0]
    obstacles = (((2500.0, 2800.0), 100.0),)
    for args in (((2500, 2500.0), 600, q, r, PHI, list(DOM)), ((2500.0, 2500.0), 600.0, q + [(2500.0, 2500.0)],
                                                                 r + [600.0], PHI, DOM)):
        same_cell(coverage.local_cell(*args, mode="sensing", obstacles=obstacles),
                  coverage.local_cell(np.array(args[0], dtype=float), args[1], np.array(args[2]), np.array(args[3]),
                                      *args[4:], mode="sensing", obstacles=obstacles))


BAD = [
    (dict(p_i=(math.nan, 1000.0)), "p_i: expected finite values, found [nan, 1000.0]"),
    (dict(p_i=(-1.0, 1000.0)), "p_i: expected points inside the domain (0.0, 0.0, 5000.0, 5000.0), found [-1.0, 1000.0] at index 0"),
    (dict(p_i=(1.0, 2.0, 3.0)), "p_i: expected shape (2,), found shape (3,)"),
    (dict(r_i=0.0), "r_i: expected a finite number > 0 (m), found 0.0"),
    (dict(r_i=math.inf), "r_i: expected a finite number > 0 (m), found inf"),
    (dict(neighbour_positions=[(1.0, 2.0, 3.0), (4.0, 5.0, 6.0)]), "neighbour_positions: expected shape (N, 2), found shape (2, 3)"),
    (dict(neighbour_positions=[(1.0, math.nan), (4.0, 5.0)]), "neighbour_positions: expected finite values"),
    (dict(neighbour_radii=[500.0]), "neighbour_radii: expected shape (2,), found shape (1,)"),
    (dict(neighbour_radii=[500.0, -1.0]), "neighbour_radii: expected radii > 0 m, found [500.0, -1.0]"),
    (dict(neighbour_radii=[500.0, math.inf]), "neighbour_radii: expected finite values, found [500.0, inf]"),
    (dict(neighbour_radii=[500.0, math.nan]), "neighbour_radii: expected finite values, found [500.0, nan]"),
    (dict(mode="sense"), "mode: expected one of 'sensing', 'full', found 'sense'"),
    (dict(density=None), "density: expected a GaussianMixture, found NoneType"),
    (dict(obstacles=[((1.0, 2.0), math.nan)]), "obstacles: expected finite values, found ((1.0, 2.0), nan) at index 0"),
]


@pytest.mark.parametrize("bad, message", BAD, ids=[m.split(":")[0] + str(k) for k, (_, m) in enumerate(BAD)])
def test_local_cell_bad_plain_input_is_named(bad, message):
    args = dict(p_i=(1000.0, 1000.0), r_i=500.0, neighbour_positions=[(2000.0, 2000.0), (3000.0, 1000.0)],
                neighbour_radii=[500.0, 500.0], density=PHI, domain=DOM, mode="sensing")
    args.update(bad)
    with pytest.raises(CoverageError, match="^" + re.escape(message)):
        coverage.local_cell(**args)


@pytest.mark.parametrize("bisector", BISECTOR_FORCES)
def test_consensus_gradient_takes_lists_and_arrays_alike(bisector):
    rng = np.random.default_rng(3)
    for px, py, q, r in random_cells(4, n=30):
        cell = coverage.local_cell((px, py), 600.0, q, r, PHI, DOM, mode="full")
        ratios = rng.uniform(0.0, 1000.0, len(q)).tolist()
        own, c = float(rng.uniform(0.0, 1000.0)), 900.0
        want = consensus_gradient(cell, np.float64(own), np.array(ratios), np.float64(c), bisector=bisector)
        got = consensus_gradient(cell, own, ratios, c, bisector=bisector)
        assert type(got) is tuple and got == want and all(type(v) is float for v in got)
    with pytest.raises(CoverageError, match=re.escape(f"neighbour_ratios: expected shape ({len(q)},), found shape")):
        consensus_gradient(cell, 1.0, [1.0] * (len(q) + 1), bisector=bisector)
    with pytest.raises(CoverageError, match="ratios: expected finite values, found"):
        consensus_gradient(cell, math.inf, [1.0] * len(q), bisector=bisector)


# ------------------------------------------------------------------ safety


def filter_instances(seed, n=300):
    """A random walk near three obstacles and the domain's edges, with neighbours in and out of
    range (so the active sets evolve)."""
    rng = np.random.default_rng(seed)
    obstacles = [("A", (2500.0, 3300.0), 300.0), ("B", (1800.0, 1900.0), 250.0), (7, (3200.0, 1900.0), 250.0)]
    p = np.array([2500.0, 2700.0])
    for _ in range(n):
        p = np.clip(p + rng.normal(0.0, 150.0, 2), 100.0, 4900.0)
        v = rng.normal(0.0, 2.5, 2)
        u = rng.uniform(-2.5, 2.5, 2)
        nbrs = [(j, p + rng.uniform(-500.0, 500.0, 2), rng.normal(0.0, 3.0, 2), float(rng.choice([0.0, 0.0, 12.5])))
                for j in range(int(rng.integers(0, 6)))]
        yield u, p.copy(), v, nbrs, obstacles


def as_tuples(u, p, v, nbrs, obstacles):
    """The controller's format: plain floats in tuples."""
    pair = lambda x: (float(x[0]), float(x[1]))
    return (pair(u), pair(p), pair(v), [(j, pair(q), pair(w), m) for j, q, w, m in nbrs],
            [(k, pair(c), float(r)) for k, c, r in obstacles])


def as_lists(u, p, v, nbrs, obstacles):
    return (list(u), list(p), list(v), [[j, list(q), list(w), m] for j, q, w, m in nbrs],
            [[k, list(c), r] for k, c, r in obstacles])


@pytest.mark.parametrize("domain", [None, (0.0, 0.0, 5000.0, 5000.0)])
def test_filter_takes_tuples_lists_and_arrays_bit_for_bit(domain):
    """``filter`` is the one entry: the controller's tuples of floats, lists and numpy arrays give
    the same result, every field (but the wall time) equal, over a sequence that keeps each
    filter's active sets evolving."""
    filters = [SafetyFilter(VP, SP, domain=domain) for _ in range(3)]
    seen = set()
    for args in filter_instances(5):
        arrays, tuples, lists = (f.filter(*conv(*args)) for f, conv in
                                 zip(filters, (lambda *a: a, as_tuples, as_lists)))
        seen.add(arrays.solver_status)
        for name in arrays._fields:
            if name != "solve_time_s":
                assert getattr(tuples, name) == getattr(arrays, name) == getattr(lists, name), name
    assert {"nominal feasible", "solved"} <= seen
    assert len({(f.truncations, f.fallbacks) for f in filters}) == 1


def test_filter_bad_controller_input_is_named():
    f = SafetyFilter(VP, SP)
    good = ((0.1, 0.2), (2500.0, 2500.0), (1.0, 0.0))
    nbr = (1, (2600.0, 2500.0), (0.0, 0.0), 0.0)
    for nbrs, obstacles, message in (
        ([(1, (2600.0, math.nan), (0.0, 0.0), 0.0)], [], "neighbours[0].p_j: expected a finite (x, y) pair, found (2600.0, nan)"),
        ([nbr, (2, (2600.0, 2500.0), (math.inf, 0.0), 0.0)], [], "neighbours[1].v_j: expected a finite (x, y) pair, found (inf, 0.0)"),
        ([(1, (2600.0, 2500.0), (0.0, 0.0), math.nan)], [], "neighbours[0].margin_m: expected a finite number >= 0, found nan"),
        ([nbr, nbr], [], "neighbours[1]: expected a unique id, found 1 twice"),
        ([(1, (2600.0, 2500.0), (0.0, 0.0), 0.0, 0.0)], [], "neighbours[0].r_j: expected a number > 0, found 0.0"),
        ([(1, (2600.0, 2500.0), (0.0, 0.0), 0.0, 600.0, "x")], [],
         "neighbours[0].u_max_j: expected a number > 0, found 'x'"),
        ([(1, 2600.0, 2500.0, 0.0, 0.0, 0.0, 0.0)], [], "neighbours[0]: expected (id, p_j, v_j[, margin_m[, r_j[, "
                                                        "u_max_j]]]), found (1, 2600.0, 2500.0, 0.0, 0.0, 0.0, 0.0)"),
        ([], [(0, (2500.0, 2800.0), -5.0)], "obstacles[0].radius: expected a finite number >= 0, found -5.0"),
        ([], [None], "obstacles[0]: expected (id, center, radius), found None"),
    ):
        with pytest.raises(SafetyError) as info:
            f.filter(*good, nbrs, obstacles)
        assert str(info.value) == message
    with pytest.raises(SafetyError, match=re.escape("v: expected a finite (x, y) pair, found (nan, 0.0)")):
        f.filter((0.1, 0.2), (2500.0, 2500.0), (math.nan, 0.0))


def test_result_arrays_hold_the_filters_floats():
    f = SafetyFilter(VP, SP, domain=DOM)
    u_nom, p, v = (1.4, 1.4), (2500.0, 3650.0), (0.0, -3.0)
    res = f.filter(u_nom, p, v, [(1, (2560.0, 3600.0), (0.0, 0.0))], [("A", (2500.0, 3300.0), 300.0)])
    assert res.solver_status != "nominal feasible" and len(res.active) == 2
    assert res.u.tolist() == list(res.command) and not res.u.flags.writeable
    assert res.rows.A.shape == (2, 2) and res.rows.b.shape == res.rows.h.shape == res.rows.w.shape == (2,)
    assert res.rows.A.tolist() == [list(r[:2]) for r in res.qp_rows]
    assert res.rows.b.tolist() == [r[3] for r in res.qp_rows] and res.rows.w.tolist() == [1.0, SP.static_slack_weight]
    assert res.rows.h.tolist() == list(res.h) and res.h_min == min(res.h)
    assert res.velocity.A.tolist() == [[-2.0 * v[0], -2.0 * v[1]]] and res.velocity.h.tolist() == [res.h_velocity]
    assert np.all(res.rows.A @ res.u + res.rows.w * res.slack >= res.rows.b - 1e-9)
    empty = f.filter((0.0, 0.0), (2500.0, 2500.0), (0.0, 0.0))
    assert empty.active == () and empty.rows.A.shape == (0, 2) and empty.rows.w.shape == (0,)
    with pytest.raises(AttributeError):
        res.slack = 0.0
