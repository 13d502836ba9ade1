"""The mission space Q as a safe set: domain-edge HOCBF rows (Eq. 44-46 on each edge).

Rows against their formula; closed loops with the exact zero-order hold where the nominal
command drives an AUV at full power out of Q across an edge and into a corner, and next to an
obstacle near the edge: the AUV stays inside Q (and away from the obstacle), with the speed
and the box respected; without the domain the same AUV leaves Q (so the test can fail).
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from agent.params import SafetyParams, VehicleParams
from tests.agent.reference_cbf import boundary_rows
from agent.safety import SafetyError, SafetyFilter

VP = VehicleParams()
SP = SafetyParams()
DOM = (0.0, 0.0, 5000.0, 5000.0)
DT = 0.1


@pytest.mark.parametrize("seed", range(20))
def test_boundary_rows_match_the_hocbf_formula(seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-100.0, 5100.0, 2)
    v = rng.uniform(-5.0, 5.0, 2)
    k1, k2, margin = rng.uniform(0.1, 1.0), rng.uniform(0.1, 1.0), rng.uniform(0.0, 2.0)
    rows = boundary_rows(p, v, DOM, u_max=1.5, margin=margin, k1=k1, k2=k2)
    normals = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    h = np.array([p[0] - 0.0, 5000.0 - p[0], p[1] - 0.0, 5000.0 - p[1]]) - margin
    np.testing.assert_array_equal(rows.A, normals)
    np.testing.assert_allclose(rows.h, h, rtol=1e-12, atol=1e-9)
    b = -((k1 + k2) * (normals @ v) + k1 * k2 * h)  # L_f h = n^T v, L_f^2 h = 0 (straight edge)
    np.testing.assert_allclose(rows.b, np.clip(b, -1.5, 1.5), rtol=1e-12, atol=1e-12)
    # L_f h along the flow of Eq. 10 with u = 0: d/dt (n^T p) = n^T v
    eps = 1e-4
    h2 = boundary_rows(p + eps * v, v, DOM, u_max=1.5, margin=margin, k1=k1, k2=k2).h
    np.testing.assert_allclose((h2 - rows.h) / eps, normals @ v, rtol=1e-6, atol=1e-6)


def _run(p0, v0, push, steps, *, domain=DOM, obstacles=()):
    f = SafetyFilter(VP, SP, domain=domain)
    p, v = np.array(p0, float), np.array(v0, float)
    worst = {"inside": math.inf, "obstacle": math.inf, "speed": 0.0, "u": 0.0, "fallbacks": 0}
    obs = [(k, c, r) for k, (c, r) in enumerate(obstacles)]
    for _ in range(steps):
        res = f.filter(np.asarray(push, float), p, v, (), obs)
        u = np.asarray(res.u)
        worst["u"] = max(worst["u"], float(np.abs(u).max()))
        worst["fallbacks"] += res.fallback
        p = p + v * DT + 0.5 * u * DT * DT
        v = v + u * DT
        worst["inside"] = min(worst["inside"], p[0], 5000.0 - p[0], p[1], 5000.0 - p[1])
        for c, r in obstacles:
            worst["obstacle"] = min(worst["obstacle"], float(np.linalg.norm(p - np.asarray(c))) - r)
        worst["speed"] = max(worst["speed"], float(np.linalg.norm(v)))
    return worst, p


@pytest.mark.parametrize("p0, v0, push", [
    ((4700.0, 2500.0), (5.0, 0.0), (1.5, 0.0)),          # straight out across x_max at v_max
    ((300.0, 2500.0), (-4.0, 3.0), (-1.5, 1.5)),         # obliquely out across x_min
    ((4800.0, 4800.0), (3.5, 3.5), (1.5, 1.5)),          # into the corner (x_max, y_max)
    ((2500.0, 200.0), (0.0, -5.0), (0.0, -1.5)),         # out across y_min
])
def test_auv_pushed_out_of_q_stays_inside(p0, v0, push):
    w, _ = _run(p0, v0, push, 1500)
    assert w["inside"] >= 0.0
    assert w["speed"] <= VP.v_max_mps + 1e-6
    assert w["u"] <= VP.u_max_mps2
    assert w["fallbacks"] == 0
    w_free, p_end = _run(p0, v0, push, 1500, domain=None)
    assert w_free["inside"] < 0.0  # without the edges the same AUV leaves Q


def test_obstacle_near_the_edge_and_edge_both_hold():
    """An obstacle 120 m from x_max: squeezed between the edge and the obstacle's 50 m ring."""
    obstacles = [((4880.0, 2500.0), 40.0)]  # surface 80 m inside the edge
    w, _ = _run((4000.0, 2460.0), (5.0, 0.0), (1.5, 0.2), 1500, obstacles=obstacles)
    assert w["inside"] >= 0.0
    assert w["obstacle"] >= SP.d_safe_m
    assert w["fallbacks"] == 0


def test_edges_activate_within_the_sensing_radius_only():
    f = SafetyFilter(VP, SP, domain=DOM)
    assert f.filter([0.0, 0.0], [2500.0, 2500.0], [0.0, 0.0]).active == ()
    near = f.filter([0.0, 0.0], [4500.0, 2500.0], [0.0, 0.0])
    assert near.active == (("boundary", "x_max"),)  # 500 m <= R_s; the others are 2500 m away
    assert near.h == pytest.approx((500.0 - SP.margin_m,))
    assert f.filter([0.0, 0.0], [4399.8, 2500.0], [0.0, 0.0]).active == (("boundary", "x_max"),)  # hysteresis
    assert f.filter([0.0, 0.0], [4399.0, 2500.0], [0.0, 0.0]).active == ()


@pytest.mark.parametrize("domain", [(0.0, 0.0, 5000.0), (0.0, 0.0, -1.0, 5.0), (0.0, 0.0, math.nan, 1.0), "abcd"])
def test_bad_domain_is_named(domain):
    with pytest.raises(SafetyError, match=re.escape("domain: expected (xmin, ymin, xmax, ymax)")):
        SafetyFilter(VP, SP, domain=domain)


def test_static_rows_hold_when_an_inter_auv_row_is_infeasible():
    """Eq. 50 has one slack δ. A neighbour row that cannot be met (a stale neighbour, its barrier
    inflated far beyond the actual distance) must not relax an obstacle row as much: static rows
    carry the slack with weight w = safety.static_slack_weight (A u + w δ >= b)."""
    from dataclasses import replace
    p, v = np.array([2500.0, 2500.0]), np.array([0.0, 4.0])
    obstacle = [("A", (2500.0, 2860.0), 300.0)]  # surface 60 m ahead, closing at 4 m/s: brake
    neighbour = [(1, (2500.0, 2440.0), (0.0, 5.0), 200.0)]  # behind, inflated by 200 m
    out = {}
    for w in (1.0, 0.01):
        res = SafetyFilter(VP, replace(SP, static_slack_weight=w)).filter([0.0, 1.5], p, v, neighbour, obstacle)
        k = res.active.index(("obstacle", "A"))
        out[w] = (float(res.rows.A[k] @ res.u - res.rows.b[k]), res.slack)
        assert res.slack > 0.1  # the neighbour row is infeasible in the box
    assert out[1.0][0] < -0.1  # unweighted: the obstacle row gives way by δ
    assert out[0.01][0] >= -0.01 * out[0.01][1] - 1e-9  # weighted: by w δ only
    assert out[0.01][0] > out[1.0][0] + 0.1
