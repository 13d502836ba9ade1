"""The plain-float entries the controller calls per step, against the checked public ones.

``coverage.local_cell``, ``consensus.consensus_gradient`` and
``SafetyFilter.filter_floats`` take what the controller holds (floats, lists of pairs) as well
as arrays. They must give the checked entries' results bit for bit (the trajectories depend on
every bit), and hand anything they do not accept to the checked entry, so invalid input raises
the same named error. ``SafetyResult`` builds its arrays when read: they must hold the floats
the filter computed with.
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
from agent import safety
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
    range (so the active sets, recent binding sets and OSQP warm start evolve)."""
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


def plain(u, p, v, nbrs, obstacles):
    return (*map(float, u), *map(float, p), *map(float, v),
            [(j, *map(float, q), *map(float, w), m) for j, q, w, m in nbrs],
            [(k, *map(float, c), float(r)) for k, c, r in obstacles])


@pytest.mark.parametrize("domain", [None, (0.0, 0.0, 5000.0, 5000.0)])
def test_filter_floats_is_filter_bit_for_bit(domain):
    checked, floats = SafetyFilter(VP, SP, domain=domain), SafetyFilter(VP, SP, domain=domain)
    seen = set()
    for u, p, v, nbrs, obstacles in filter_instances(5):
        want = checked.filter(u, p, v, nbrs, obstacles)
        got = floats.filter_floats(*plain(u, p, v, nbrs, obstacles))
        seen.add(want.solver_status.split(" +")[0])
        for name in want._fields:
            if name != "solve_time_s":
                assert getattr(got, name) == getattr(want, name), name
        assert got.u.tobytes() == want.u.tobytes()
    assert {"nominal feasible", "active set reused", "solved"} <= seen
    if domain is not None:
        assert floats.active_ids == checked.active_ids and floats._active_edge == checked._active_edge
    assert (checked.solves, checked.reuses, checked.refinements) == (floats.solves, floats.reuses, floats.refinements)


def test_filter_floats_bad_input_is_named_as_by_filter():
    f = SafetyFilter(VP, SP)
    good = (0.1, 0.2, 2500.0, 2500.0, 1.0, 0.0)
    nbr = (1, 2600.0, 2500.0, 0.0, 0.0, 0.0)
    for nbrs, obstacles, message in (
        ([(1, 2600.0, math.nan, 0.0, 0.0, 0.0)], [], "neighbours[0].p_j: expected a finite array"),
        ([(1, 2600.0, 2500.0, math.inf, 0.0, 0.0)], [], "neighbours[0].v_j: expected a finite array"),
        ([(1, 2600.0, 2500.0, 0.0, 0.0, -1.0)], [], "neighbours[0].margin_m: expected a finite number >= 0"),
        ([nbr, nbr], [], "neighbours[1]: expected unique ids but found 1 twice"),
        ([], [(0, 2500.0, 2800.0, -5.0)], "obstacles[0].radius: expected a finite number >= 0"),
        ([], [(0, 2500.0, 2800.0, 5.0), (0, 2000.0, 2800.0, 5.0)], "obstacles[1]: expected unique ids but found 0 twice"),
    ):
        with pytest.raises(SafetyError, match=re.escape(message)):
            f.filter_floats(*good, nbrs, obstacles)
    with pytest.raises(SafetyError, match=re.escape("v: expected a finite array of shape (2,)")):
        f.filter_floats(0.1, 0.2, 2500.0, 2500.0, math.nan, 0.0)
    with pytest.raises(SafetyError, match=re.escape("u_nom: expected a finite array of shape (2,)")):
        f.filter_floats(None, 0.2, 2500.0, 2500.0, 0.0, 0.0)
    with pytest.raises(SafetyError, match=re.escape("neighbours[1]: expected (id, p_jx, p_jy, v_jx, v_jy, margin_m) "
                                                    "but found (2, (2600.0, 2500.0), (0.0, 0.0))")):
        f.filter_floats(*good, [nbr, (2, (2600.0, 2500.0), (0.0, 0.0))])
    with pytest.raises(SafetyError, match=re.escape("obstacles[0]: expected (id, c_x, c_y, radius) but found None")):
        f.filter_floats(*good, [], [None])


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


# the scalar cores as first written, with the min / max builtins (agent.safety spells them out)


def _ref_direction(dx, dy):
    d = math.hypot(dx, dy)
    if d < safety._DIR_EPS_M:
        return d, 1.0, 0.0
    return d, dx / d, dy / d


def _ref_inter_auv_one(dpx, dpy, dvx, dvy, u_max, d_safe, lambda1):
    d, nx, ny = _ref_direction(dpx, dpy)
    d_pos = max(d, safety._DIR_EPS_M)
    s = nx * dvx + ny * dvy
    gap = d - d_safe
    root = math.sqrt(u_max * abs(gap))
    h = (2.0 * root if gap >= 0.0 else -2.0 * root) + s
    lfh = u_max * s / max(root, safety._ROOT_FLOOR * math.sqrt(u_max)) + (dvx * dvx + dvy * dvy - s * s) / d_pos
    cap = u_max * (abs(nx) + abs(ny))
    return nx, ny, min(max(-0.5 * (lfh + lambda1 * h), -cap), cap), h, lfh


def _ref_obstacle_one(dpx, dpy, vx, vy, radius, u_max, d_safe, k1, k2):
    d, nx, ny = _ref_direction(dpx, dpy)
    d_pos = max(d, safety._DIR_EPS_M)
    h = d - (radius + d_safe)
    lfh = nx * vx + ny * vy
    lf2h = (vx * vx + vy * vy - lfh * lfh) / d_pos
    cap = u_max * (abs(nx) + abs(ny))
    return nx, ny, min(max(-(lf2h + (k1 + k2) * lfh + k1 * k2 * h), -cap), cap), h, lfh, lf2h


def _ref_edge_one(nx, ny, dist, vx, vy, u_max, margin, k1, k2):
    h = dist - margin
    lfh = nx * vx + ny * vy
    cap = u_max * (abs(nx) + abs(ny))
    return nx, ny, min(max(-((k1 + k2) * lfh + k1 * k2 * h), -cap), cap), h, lfh


def _ref_velocity_one(vx, vy, v_max, u_max, lambda3, dt):
    h = v_max * v_max - (vx * vx + vy * vy)
    b_v = lambda3 * h
    if dt > 0.0:
        b_v = min(b_v, h / dt - 2.0 * dt * u_max * u_max)
    cap = 2.0 * u_max * (abs(vx) + abs(vy))
    return -2.0 * vx, -2.0 * vy, min(-b_v, safety._VEL_CAP_FRACTION * cap), h


def _bits(t):
    return np.array(t, dtype=float).tobytes()


def test_scalar_row_cores_equal_their_min_max_formulation():
    rng = np.random.default_rng(11)
    special = [0.0, -0.0, 1e-12, -1e-12, 50.0, math.nan, math.inf, -math.inf]
    for _ in range(3000):
        x = rng.normal(0.0, 200.0, 4)
        x[rng.random(4) < 0.15] = rng.choice(special)
        w = rng.normal(0.0, 3.0, 4)
        w[rng.random(4) < 0.1] = rng.choice(special)
        d_safe = float(rng.choice([0.0, 50.0, 60.0, 500.0]))
        args = (float(x[0]), float(x[1]), float(w[0]), float(w[1]))
        assert _bits(safety._inter_auv_one(*args, 1.5, d_safe, 0.5)) == _bits(_ref_inter_auv_one(*args, 1.5, d_safe, 0.5))
        ob = (*args, float(abs(x[2])), 1.5, d_safe, 0.5, 0.5)
        assert _bits(safety._obstacle_one(*ob)) == _bits(_ref_obstacle_one(*ob))
        ed = (1.0, 0.0, float(x[3]), float(w[2]), float(w[3]), 1.5, 10.0, 0.5, 0.5)
        assert _bits(safety._edge_one(*ed)) == _bits(_ref_edge_one(*ed))
        for dt in (0.0, 0.1):
            ve = (float(w[0]), float(w[1]), 5.0, 1.5, 0.5, dt)
            assert _bits(safety._velocity_one(*ve)) == _bits(_ref_velocity_one(*ve))
