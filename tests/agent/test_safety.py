"""Safety layer (Eq. 39-50): rows against the paper, QP against an independent solver, closed loop."""

from __future__ import annotations

import json
import math
from collections import namedtuple
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent import qp
from agent.cbf import braking_split
from tests.agent.reference_cbf import inter_auv_barrier, inter_auv_rows, obstacle_barrier, obstacle_rows, velocity_row
from agent.params import SafetyParams, VehicleParams
from agent.qp import braking_command
from agent.safety import Neighbours, SafetyError, SafetyFilter
from tests.agent.test_safety_reference import solve_enumeration

VP = VehicleParams()
SP = SafetyParams()
U_MAX, V_MAX, D_S = VP.u_max_mps2, VP.v_max_mps, SP.d_safe_m
GOLDEN = Path(__file__).parent / "golden" / "safety_qp.json"


def random_pair(rng):
    p_i = rng.uniform(-500, 500, 2)
    ang = rng.uniform(0, 2 * np.pi)
    d = rng.uniform(D_S + 5.0, 600.0)
    p_j = p_i + d * np.array([math.cos(ang), math.sin(ang)])
    return p_i, rng.normal(0, 3, 2), p_j, rng.normal(0, 3, 2)


# ----------------------------------------------------------------------------- rows vs paper


@pytest.mark.parametrize("seed", range(10))
def test_inter_auv_row_matches_paper(seed):
    rng = np.random.default_rng(seed)
    p_i, v_i, p_j, v_j = random_pair(rng)
    dp, dv = p_i - p_j, v_i - v_j
    nd = np.linalg.norm(dp)
    h = 2 * math.sqrt(U_MAX * (nd - D_S)) + dp @ dv / nd  # Eq. 39
    lfh = U_MAX * (dp @ dv) / (math.sqrt(U_MAX * (nd - D_S)) * nd) + (dv @ dv) / nd - (dp @ dv) ** 2 / nd**3
    b = -0.5 * (lfh + SP.lambda1 * h)  # Eq. 43
    rows = inter_auv_rows(p_i, v_i, p_j, v_j, u_max=U_MAX, d_safe=D_S, lambda1=SP.lambda1)
    cap = U_MAX * np.abs(dp / nd).sum()
    np.testing.assert_allclose(rows.A[0], dp / nd, rtol=1e-12)
    np.testing.assert_allclose(rows.h[0], h, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows.b[0], np.clip(b, -cap, cap), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(10))
def test_obstacle_row_matches_paper(seed):
    rng = np.random.default_rng(100 + seed)
    c, r = rng.uniform(-300, 300, 2), rng.uniform(100, 300)
    ang = rng.uniform(0, 2 * np.pi)
    p = c + rng.uniform(r + D_S + 1, r + 600) * np.array([math.cos(ang), math.sin(ang)])
    v = rng.normal(0, 3, 2)
    d = p - c
    nd = np.linalg.norm(d)
    h = nd - (r + D_S)
    lfh = d @ v / nd
    lf2h = v @ v / nd - (d @ v) ** 2 / nd**3
    b = -(lf2h + (SP.k1 + SP.k2) * lfh + SP.k1 * SP.k2 * h)  # Eq. 46
    rows = obstacle_rows(p, v, [c], [r], u_max=U_MAX, d_safe=D_S, k1=SP.k1, k2=SP.k2)
    cap = U_MAX * np.abs(d / nd).sum()
    np.testing.assert_allclose(rows.A[0], d / nd, rtol=1e-12)
    np.testing.assert_allclose(rows.h[0], h, rtol=1e-12)
    np.testing.assert_allclose(rows.b[0], np.clip(b, -cap, cap), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(10))
def test_velocity_row_matches_paper(seed):
    rng = np.random.default_rng(200 + seed)
    v = rng.normal(0, 2.5, 2)
    rows = velocity_row(v, v_max=V_MAX, u_max=U_MAX, lambda3=SP.lambda3, dt=0.0)
    A_v, b_v = 2 * v, SP.lambda3 * (V_MAX**2 - v @ v)  # Eq. 49: A_v u <= b_v
    np.testing.assert_allclose(rows.A[0], -A_v)  # stored as (-A_v) u >= -b_v
    np.testing.assert_allclose(rows.b[0], min(-b_v, 0.999 * 2 * U_MAX * np.abs(v).sum()))
    np.testing.assert_allclose(rows.h[0], V_MAX**2 - v @ v)
    u = rng.uniform(-U_MAX, U_MAX, 2)
    lhs_paper = -2 * v @ u + SP.lambda3 * (V_MAX**2 - v @ v)  # Eq. 48
    assert (lhs_paper >= 0) == (rows.A[0] @ u >= rows.b[0]) or abs(lhs_paper) < 1e-9


def test_velocity_row_sampled_data_is_exact_one_step_bound():
    rng = np.random.default_rng(5)
    dt = 0.1
    for _ in range(2000):
        speed = V_MAX * rng.uniform(0.98, 1.02)
        ang = rng.uniform(0, 2 * np.pi)
        v = speed * np.array([math.cos(ang), math.sin(ang)])
        row = velocity_row(v, v_max=V_MAX, u_max=U_MAX, lambda3=SP.lambda3, dt=dt)
        u = rng.uniform(-U_MAX, U_MAX, 2)
        if row.A[0] @ u >= row.b[0]:
            assert np.linalg.norm(v + u * dt) <= V_MAX + 1e-12
        # the hard row stays feasible inside the box: maximum braking satisfies it
        ub = -U_MAX * np.sign(v)
        assert row.A[0] @ ub >= row.b[0]


# ----------------------------------------------------------------------------- Lie derivatives


@pytest.mark.parametrize("seed", range(10))
def test_inter_auv_lie_derivative_finite_difference(seed):
    rng = np.random.default_rng(300 + seed)
    p_i, v_i, p_j, v_j = random_pair(rng)
    dp, dv = p_i - p_j, v_i - v_j
    eps = 1e-4
    h = lambda t: inter_auv_barrier(dp + t * dv, dv, u_max=U_MAX, d_safe=D_S)[0][0]  # flow of Eq. 10, u = 0
    fd = (h(eps) - h(-eps)) / (2 * eps)
    lfh = inter_auv_barrier(dp, dv, u_max=U_MAX, d_safe=D_S)[1][0]
    np.testing.assert_allclose(lfh, fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("seed", range(10))
def test_obstacle_lie_derivatives_finite_difference(seed):
    rng = np.random.default_rng(400 + seed)
    c, r = np.zeros(2), 250.0
    ang = rng.uniform(0, 2 * np.pi)
    p = rng.uniform(320, 900) * np.array([math.cos(ang), math.sin(ang)])
    v = rng.normal(0, 3, 2)
    h = lambda t: obstacle_barrier(p + t * v, v, [c], [r], d_safe=D_S)[0][0]
    eps = 1e-2
    _, lfh, lf2h, _ = obstacle_barrier(p, v, [c], [r], d_safe=D_S)
    np.testing.assert_allclose(lfh[0], (h(eps) - h(-eps)) / (2 * eps), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(lf2h[0], (h(eps) - 2 * h(0.0) + h(-eps)) / eps**2, rtol=1e-4, atol=1e-7)


# ----------------------------------------------------------------------------- edge conventions


def test_inter_auv_row_inside_and_at_boundary_is_finite_and_pushes_apart():
    for d in [D_S - 20.0, D_S - 1e-9, D_S, D_S + 1e-12, 1e-12, 0.0]:
        for dv in ([0.0, 0.0], [-3.0, 0.0], [3.0, 0.0]):
            rows = inter_auv_rows([d, 0.0], dv, [[0.0, 0.0]], [[0.0, 0.0]], u_max=U_MAX, d_safe=D_S, lambda1=0.5)
            assert np.all(np.isfinite(rows.A)) and np.all(np.isfinite(rows.b)) and np.all(np.isfinite(rows.h))
            assert abs(rows.b[0]) <= U_MAX * np.abs(rows.A[0]).sum() + 1e-12
    # inside, at rest: h < 0 and the row demands a push away (b > 0 along +x)
    rows = inter_auv_rows([40.0, 0.0], [0, 0], [[0.0, 0.0]], [[0.0, 0.0]], u_max=U_MAX, d_safe=D_S, lambda1=0.5)
    assert rows.h[0] < 0 and rows.b[0] > 0 and rows.A[0][0] == 1.0
    # closing at the boundary: the demand saturates at full power away
    rows = inter_auv_rows([D_S + 1e-6, 0.0], [-1.0, 0], [[0.0, 0.0]], [[0.0, 0.0]], u_max=U_MAX, d_safe=D_S, lambda1=0.5)
    assert rows.b[0] == pytest.approx(U_MAX)
    # h is continuous and increasing through d = d_safe
    ds = np.linspace(D_S - 1, D_S + 1, 201)
    hs = [inter_auv_barrier([[d, 0.0]], [[0.0, 0.0]], u_max=U_MAX, d_safe=D_S)[0][0] for d in ds]
    assert np.all(np.diff(hs) > 0)


def test_braking_command_inside_box_and_never_speeds_up():
    rng = np.random.default_rng(1)
    for _ in range(200):
        v = rng.normal(0, 4, 2)
        u = braking_command(v, u_max=U_MAX, dt=0.1)
        assert np.all(np.abs(u) <= U_MAX)
        assert np.all(np.abs(v + u * 0.1) <= np.abs(v) + 1e-15)


# ----------------------------------------------------------------------------- QP vs reference


def random_instance(rng, n_nbr=4, spread=200.0):
    p = rng.uniform(2200, 2800, 2)
    v = rng.normal(0, 3, 2)
    v *= min(1.0, 4.99 / np.linalg.norm(v))
    nb = [(j, p + rng.uniform(-spread, spread, 2), rng.normal(0, 3, 2)) for j in range(n_nbr)]
    obs = [("A", (2500, 3300), 300.0), ("B", (1800, 1900), 250.0), ("C", (3200, 1900), 250.0)]
    return rng.uniform(-2, 2, 2), p, v, nb, obs


def reference(u_nom, res):
    return solve_enumeration(u_nom, res.rows.A, res.rows.b, res.velocity.A[0], res.velocity.b[0], U_MAX, SP.slack_penalty,
                             w_c=res.rows.w)


def test_qp_matches_enumeration_on_random_instances():
    rng = np.random.default_rng(2024)
    f = SafetyFilter(VP, SP)
    n_slack = n_active = 0
    for _ in range(120):
        u_nom, p, v, nb, obs = random_instance(rng)
        res = f.filter(u_nom, p, v, nb, obs)
        ref = reference(u_nom, res)
        np.testing.assert_allclose(np.r_[res.u, res.slack], ref, atol=1e-9)
        assert not res.fallback and res.status == "solved"
        n_slack += ref[2] > 1e-6
        n_active += res.solver_status != "nominal feasible"
    assert n_slack >= 10  # instances infeasible without slack are covered
    assert n_active >= 40
    assert f.fallbacks == 0


# ----------------------------------------------------------------------------- golden file


def golden_cases():
    rng = np.random.default_rng(7)
    return [random_instance(rng, n_nbr=3, spread=150.0) for _ in range(12)]


def test_golden_qp_solutions():
    data = json.loads(GOLDEN.read_text())
    tol = data["tolerances"]
    f = SafetyFilter(VP, SP)
    cases = golden_cases()
    assert len(cases) == len(data["cases"])
    for (u_nom, p, v, nb, obs), want in zip(cases, data["cases"]):
        f.reset()
        res = f.filter(u_nom, p, v, nb, obs)
        np.testing.assert_allclose(res.u, want["u"], atol=tol["u_mps2"])
        assert res.slack == pytest.approx(want["slack"], abs=tol["slack_mps2"])
        assert [list(map(str, a)) for a in res.active] == want["active"]
        np.testing.assert_allclose(res.h, want["h"], atol=tol["h"])


def write_golden():  # pragma: no cover - run by hand to regenerate
    f = SafetyFilter(VP, SP)
    out = []
    for u_nom, p, v, nb, obs in golden_cases():
        f.reset()
        res = f.filter(u_nom, p, v, nb, obs)
        ref = reference(u_nom, res)
        out.append({"u": ref[:2].tolist(), "slack": float(ref[2]), "active": [list(map(str, a)) for a in res.active],
                    "h": list(res.h)})
    GOLDEN.write_text(json.dumps({
        "description": "Eq. 50 solutions (exact active-set enumeration) for tests/agent/test_safety.py::golden_cases",
        "tolerances": {"u_mps2": 1e-6, "slack_mps2": 1e-6, "h": 1e-9},
        "cases": out}, indent=1) + "\n")


# ----------------------------------------------------------------------------- filter behaviour


def test_push_limit_ray_keeps_an_unattainable_row_from_flipping_the_command():
    """A neighbour 40 m behind (inside d_safe: the row demands what only the box corner gives), both at 4.5 m/s
    away from it, so the velocity row cuts off the box corner the push asks for. With the corner
    as demand the slack takes the row and the command sits on the box corner on the side of the
    angle between v and A: a turn of v by 0.004 rad flips it across the box. With
    ``push_limit = "ray"`` the demand is the largest push along A that the box and the velocity
    row allow; the row is met (the slack only of order 1/p) and the command moves by less than
    0.05 m/s^2."""
    phi = math.radians(30.0)
    A = np.array([math.cos(phi), math.sin(phi)])
    out = {}
    for limit in ("corner", "ray"):
        for th in (-0.002, 0.002):
            f = SafetyFilter(VP, replace(SP, push_limit=limit))
            v = 4.5 * np.array([math.cos(phi + th), math.sin(phi + th)])
            res = f.filter(-0.5 * v / 4.5, (0.0, 0.0), v, [(1, -40.0 * A, v)])
            out[limit, th] = res
    corner = [out["corner", th] for th in (-0.002, 0.002)]
    assert all(2.0 < r.qp_rows[0][3] <= U_MAX * (abs(A[0]) + abs(A[1])) for r in corner)  # only the corner gives it
    assert all(r.slack > 1.0 for r in corner)
    assert abs(corner[0].command[1] - corner[1].command[1]) == pytest.approx(2 * U_MAX)  # corner to corner
    ray = [out["ray", th] for th in (-0.002, 0.002)]
    for r in ray:
        alpha = r.qp_rows[0][3]  # the ray's push: alpha A in the box and on the velocity row
        cx, cy, bv, _ = r.velocity_row
        assert 0.0 < alpha < U_MAX and alpha * (cx * r.qp_rows[0][0] + cy * r.qp_rows[0][1]) == pytest.approx(bv)
        assert r.slack < 1e-3 and np.dot(r.command, r.qp_rows[0][:2]) + r.slack >= alpha - 1e-9  # met, up to 1/p
    assert np.abs(np.subtract(ray[0].command, ray[1].command)).max() < 0.05
    # where the velocity row leaves the corner alone, "ray" changes nothing
    v = np.array([0.5, 0.0])
    a, b = (SafetyFilter(VP, replace(SP, push_limit=lim)).filter((0.0, 0.0), (0.0, 0.0), v, [(1, (-40.0, 0.0), v)])
            for lim in ("corner", "ray"))
    assert a.command == b.command and a.qp_rows == b.qp_rows


def test_hysteresis_on_neighbours_and_obstacles():
    f = SafetyFilter(VP, SP)
    R = VP.r_sense_m
    def step(dn, do):
        return f.filter([0, 0], [0, 0], [0, 0], [(7, [dn, 0.0], [0, 0])], [("o", [0.0, do + 100.0], 100.0)])
    assert step(R + 0.3, R + 0.3).active == ()  # not yet within R_s
    assert {a[0] for a in step(R, R).active} == {"neighbour", "obstacle"}  # activation at R_s
    assert len(step(R + 0.4, R + 0.4).active) == 2  # kept inside the hysteresis band
    assert step(R + 0.6, R + 0.6).active == ()  # released beyond R_s + eps_hys
    assert step(R + 0.4, R + 0.4).active == ()  # and not re-activated in the band


def test_truncation_keeps_most_critical_rows():
    sp_ = replace(SP, max_neighbour_rows=2)
    f = SafetyFilter(VP, sp_)
    nb = [(j, [100.0 + 50 * j, 0.0], [0.0, 0.0]) for j in range(5)]
    res = f.filter([0, 0], [0, 0], [0, 0], nb, [])
    assert res.truncated == 3 and f.truncations == 3
    assert [a[1] for a in res.active] == [0, 1]  # the two closest (smallest h)


def test_solver_failure_falls_back_to_braking_and_counts(monkeypatch):
    """If the solver reports no optimum, the command is maximum braking in the box, with status
    "fallback", the reason, and the counter; nothing is raised."""
    f = SafetyFilter(VP, SP)
    v = np.array([3.0, -4.0])
    monkeypatch.setattr(qp.daqp, "solve", lambda *a, **k: (None, None, -4, {"iterations": 10000}))
    res = f.filter([1.5, 1.5], [0, 0], v, [(1, [80.0, 0.0], [-3.0, 0.0])], [])
    assert res.fallback and res.status == "fallback" and f.fallbacks == 1
    assert res.solver_status == "DAQP exit flag -4 (iteration limit)" and res.iterations == 10000
    np.testing.assert_allclose(res.u, braking_command(v, u_max=U_MAX, dt=SP.dt_s))
    # the slack reported is the one the braking command needs on the collision rows
    assert np.all(res.rows.A @ res.u + res.rows.w * res.slack >= res.rows.b - 1e-12)
    monkeypatch.undo()
    res = f.filter([1.5, 1.5], [0, 0], v, [(1, [80.0, 0.0], [-3.0, 0.0])], [])
    assert not res.fallback and f.fallbacks == 1


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"u_nom": [np.nan, 0]}, "u_nom: expected a finite (x, y) pair, found [nan, 0]"),
        ({"u_nom": None}, "u_nom: expected a finite (x, y) pair, found None"),
        ({"p": [0, 0, 0]}, "p: expected a finite (x, y) pair, found [0, 0, 0]"),
        ({"p": np.zeros((2, 2))}, "p: expected a finite (x, y) pair, found [[0.0, 0.0], [0.0, 0.0]]"),
        ({"p": "12"}, "p: expected a finite (x, y) pair, found '12'"),
        ({"v": np.array([np.inf, 0])}, "v: expected a finite (x, y) pair, found [inf, 0.0]"),
        ({"neighbours": [(1, [0, np.nan], [0, 0])]}, "neighbours[0].p_j: expected a finite (x, y) pair, found [0, nan]"),
        ({"neighbours": [(1, [0, 1], [0, 0]), (2, [0, 1], ["a", 0])]},
         "neighbours[1].v_j: expected a finite (x, y) pair, found ['a', 0]"),
        ({"neighbours": [(1, [0, 1], [0, 0], -1.0)]}, "neighbours[0].margin_m: expected a finite number >= 0, found -1.0"),
        ({"neighbours": [(1, [0, 1])]}, "neighbours[0]: expected (id, p_j, v_j[, margin_m[, r_j[, u_max_j]]]), found (1, [0, 1])"),
        ({"neighbours": [None]}, "neighbours[0]: expected (id, p_j, v_j[, margin_m[, r_j[, u_max_j]]]), found None"),
        ({"neighbours": [(1, [0, 1], [0, 0]), (1, [0, 2], [0, 0])]}, "neighbours[1]: expected a unique id, found 1 twice"),
        ({"neighbours": [([1], [0, 1], [0, 0])]}, "neighbours[0]: expected a hashable id, found [1]"),
        ({"obstacles": [("o", [0, 0], -1.0)]}, "obstacles[0].radius: expected a finite number >= 0, found -1.0"),
        ({"obstacles": [("o", [0, 0], "r")]}, "obstacles[0].radius: expected a finite number >= 0, found 'r'"),
        ({"obstacles": [("o", [0, 0, 1], 1.0)]}, "obstacles[0].center: expected a finite (x, y) pair, found [0, 0, 1]"),
        ({"obstacles": [("o", [0, 0], 1.0), ("o", [5, 0], 1.0)]}, "obstacles[1]: expected a unique id, found 'o' twice"),
        ({"obstacles": [("o", [0, 0])]}, "obstacles[0]: expected (id, center, radius), found ('o', [0, 0])"),
    ],
)
def test_invalid_input_raises_safety_error_naming_the_argument(kwargs, message):
    args = {"u_nom": [0, 0], "p": [0, 0], "v": [0, 0], "neighbours": (), "obstacles": ()} | kwargs
    with pytest.raises(SafetyError) as info:
        SafetyFilter(VP, SP).filter(**args)
    assert str(info.value) == message
    assert isinstance(info.value, ValueError)


Six = namedtuple("Six", "i p v m r u")  # not a tuple or list: no item of the filter's input


_SIX_FIELD_CASES = [
    ((1, (0.0, np.nan), (0.0, 0.0), 0.0, 600.0, None), "neighbours[1].p_j: expected a finite (x, y) pair, found (0.0, nan)"),
    ((1, "12", (0.0, 0.0), 0.0, 600.0, None), "neighbours[1].p_j: expected a finite (x, y) pair, found '12'"),
    ((1, (0.0, 1.0), "00", 0.0, 600.0, None), "neighbours[1].v_j: expected a finite (x, y) pair, found '00'"),
    ((1, (0.0, 1.0), (0.0, -np.inf), 0.0, 600.0, None), "neighbours[1].v_j: expected a finite (x, y) pair, found (0.0, -inf)"),
    ((1, (0.0, 1.0), (0.0, 0.0), -1.0, 600.0, None), "neighbours[1].margin_m: expected a finite number >= 0, found -1.0"),
    ((1, (0.0, 1.0), (0.0, 0.0), np.inf, 600.0, None), "neighbours[1].margin_m: expected a finite number >= 0, found inf"),
    ((1, (0.0, 1.0), (0.0, 0.0), 0.0, np.nan, None), "neighbours[1].r_j: expected a number > 0, found nan"),
    ((1, (0.0, 1.0), (0.0, 0.0), 0.0, 0, None), "neighbours[1].r_j: expected a number > 0, found 0"),
    ((1, (0.0, 1.0), (0.0, 0.0), 0.0, 600.0, 0.0), "neighbours[1].u_max_j: expected a number > 0, found 0.0"),
    ((1, (0.0, 1.0), (0.0, 0.0), 0.0, 600.0, "x"), "neighbours[1].u_max_j: expected a number > 0, found 'x'"),
    ((0, (0.0, 1.0), (0.0, 0.0), 0.0, 600.0, None), "neighbours[1]: expected a unique id, found 0 twice"),
    (([1], (0.0, 1.0), (0.0, 0.0), 0.0, 600.0, None), "neighbours[1]: expected a hashable id, found [1]"),
    ("abcdef", "neighbours[1]: expected (id, p_j, v_j[, margin_m[, r_j[, u_max_j]]]), found 'abcdef'"),
    (Six(1, (0.0, 1.0), (0.0, 0.0), 0.0, 600.0, None),
     "neighbours[1]: expected (id, p_j, v_j[, margin_m[, r_j[, u_max_j]]]), found Six(i=1, p=(0.0, 1.0), v=(0.0, 0.0), "
     "m=0.0, r=600.0, u=None)"),
]


@pytest.mark.parametrize(("bad", "message"), _SIX_FIELD_CASES)
def test_six_field_neighbours_name_the_bad_field(bad, message):
    """A bad item of the controller's six-field form is named with its field."""
    good = (0, (100.0, 0.0), (0.0, 0.0), 0.0, 600.0, 1.5)
    with pytest.raises(SafetyError) as info:
        SafetyFilter(VP, SP).filter([0, 0], [0, 0], [0, 0], [good, bad])
    assert str(info.value) == message


def test_neighbours_columns_equal_the_checked_items():
    """``Neighbours`` (the controller's columns, taken as they are) and the same neighbours as items
    of every form (checked) give the same result, every field but the wall time, over a sequence
    that keeps the active sets evolving; numbers that are not floats, arrays, lists, inf radii,
    given and absent u_max_j."""
    rng = np.random.default_rng(7)
    forms = [lambda x, y: (x, y), lambda x, y: [x, y], lambda x, y: np.array([x, y])]
    cols_f, items_f = SafetyFilter(VP, SP), SafetyFilter(VP, SP)
    for trial in range(200):
        n = int(rng.integers(0, 12))
        ids = rng.permutation(100)[:n].tolist()
        P, V = rng.normal(0.0, 300.0, (n, 2)).tolist(), rng.normal(0.0, 3.0, (n, 2)).tolist()
        M = [[0.0, 12.5, 3][int(rng.integers(3))] for _ in range(n)]
        R = [[600.0, math.inf, 450, 1e-3][int(rng.integers(4))] for _ in range(n)]
        U = [[None, 1.5, 2][int(rng.integers(3))] if trial % 2 else None for _ in range(n)]
        items = []
        for k, p, v, m, r, u in zip(ids, P, V, M, R, U):
            form = forms[int(rng.integers(len(forms)))]
            item = (k, form(*p), form(*v), m, r, u)
            items.append(item if rng.random() < 0.5 else list(item))
        cols = Neighbours(ids, [p[0] for p in P], [p[1] for p in P], [v[0] for v in V], [v[1] for v in V],
                          [float(m) for m in M], [float(r) for r in R], [None if u is None else float(u) for u in U])
        u_nom, p0, v0 = rng.uniform(-2, 2, 2).tolist(), [0.0, 0.0], rng.normal(0.0, 2.0, 2).tolist()
        a, b = cols_f.filter(u_nom, p0, v0, cols), items_f.filter(u_nom, p0, v0, items)
        for name in a._fields:
            if name != "solve_time_s":
                assert getattr(a, name) == getattr(b, name), name


def test_unknown_keyword_raises():
    with pytest.raises(TypeError):
        SafetyFilter(VP, SP).filter([0, 0], [0, 0], [0, 0], neighbors=())


# ----------------------------------------------------------------------------- closed loop

DT = 0.1


def pd_nominal(p, v, goal):
    """Saturated PD toward a goal (stands in for the coverage controller)."""
    return np.clip(0.5 * (goal - p) - 1.0 * v, -U_MAX, U_MAX)


def closed_loop(P, V, goals, obstacles, steps, *, use_filter=True, vehicles=None, tell=False):
    """Exact ZOH double integrator at dt = 0.1 s; returns the worst true distances. ``vehicles``:
    one VehicleParams per agent (default VP); ``tell``: each neighbour row carries the neighbour's
    r_sense_m and u_max_mps2 (what the filter's neighbour input can take)."""
    P, V, goals = np.array(P, float), np.array(V, float), np.array(goals, float)
    n = len(P)
    vehicles = vehicles or [VP] * n
    filters = [SafetyFilter(vp, SP) for vp in vehicles]
    extra = [(vp.r_sense_m, vp.u_max_mps2) if tell else () for vp in vehicles]
    obs = [(k, c, r) for k, (c, r) in enumerate(obstacles)]
    worst = {"auv": math.inf, "obstacle": math.inf, "speed": 0.0, "u": 0.0, "fallbacks": 0}
    for _ in range(steps):
        U = np.empty((n, 2))
        for i in range(n):
            u_nom = pd_nominal(P[i], V[i], goals[i])
            u_nom = np.clip(u_nom, -vehicles[i].u_max_mps2, vehicles[i].u_max_mps2)
            if use_filter:
                nb = [(j, P[j], V[j], *((0.0, *extra[j]) if tell else ())) for j in range(n) if j != i]
                res = filters[i].filter(u_nom, P[i], V[i], nb, obs)
                U[i] = res.u
                worst["fallbacks"] += res.fallback
            else:
                U[i] = u_nom  # box only
        worst["u"] = max(worst["u"], max(float(np.abs(U[i]).max()) / vehicles[i].u_max_mps2 * U_MAX for i in range(n)))
        P = P + V * DT + 0.5 * U * DT**2
        V = V + U * DT
        for i in range(n):
            for j in range(i + 1, n):
                worst["auv"] = min(worst["auv"], float(np.linalg.norm(P[i] - P[j])))
            for c, r in obstacles:
                worst["obstacle"] = min(worst["obstacle"], float(np.linalg.norm(P[i] - np.asarray(c))) - r)
        worst["speed"] = max(worst["speed"], float(np.linalg.norm(V, axis=1).max()))
    return worst


def assert_safe(w):
    assert w["auv"] >= D_S
    assert w["obstacle"] >= D_S
    assert w["speed"] <= V_MAX + 1e-6
    assert w["u"] <= U_MAX
    assert w["fallbacks"] == 0


def test_closed_loop_head_on():
    assert_safe(closed_loop([[0, 0], [800, 0]], [[V_MAX, 0], [-V_MAX, 0]], [[2000, 0], [-1200, 0]], [], 1200))


def test_closed_loop_straight_at_obstacle_and_box_only_collides():
    args = ([[0, 0]], [[V_MAX, 0]], [[2000, 0]], [((1000.0, 0.0), 300.0)], 1200)
    assert_safe(closed_loop(*args))
    unfiltered = closed_loop(*args, use_filter=False)
    assert unfiltered["obstacle"] < 0  # without the filter it runs into the obstacle


def test_closed_loop_four_crossing():
    P = [[-600, 0], [600, 0], [0, -600], [0, 600]]
    V = [[V_MAX, 0], [-V_MAX, 0], [0, V_MAX], [0, -V_MAX]]
    goals = [[1200, 0], [-1200, 0], [0, 1200], [0, -1200]]
    assert_safe(closed_loop(P, V, goals, [], 1200))


def test_closed_loop_corner_between_obstacle_and_neighbour():
    # the goal (0, 345) lies in a gap too narrow for both margins; the neighbour holds (0, 390)
    w = closed_loop([[-800, 345], [0, 390]], [[V_MAX, 0], [0, 0]], [[0, 345], [0, 390]], [((0.0, 0.0), 300.0)], 1500)
    assert_safe(w)


def test_a_filter_with_history_matches_a_fresh_solve_on_a_slowly_varying_sequence():
    """A filter's answer depends on its input only (activation hysteresis aside, which this
    sequence does not reach): every answer of a filter that has seen the earlier steps equals a
    fresh filter's answer."""
    from agent.params import SafetyParams, VehicleParams

    veh, saf = VehicleParams(), SafetyParams()
    warm = SafetyFilter(veh, saf)
    rng = np.random.default_rng(3)
    p = np.array([2400.0, 2500.0])
    v = np.array([4.9, 0.3])
    nbr = np.array([2520.0, 2530.0])
    obs_c = np.array([2500.0, 2900.0])
    for k in range(200):
        theta = 0.01 * k
        u_nom = 3.0 * np.array([np.cos(theta), np.sin(theta)]) + 0.01 * rng.standard_normal(2)
        args = (u_nom, p, v, [(1, nbr, (0.0, 0.0))], [(0, obs_c, 300.0)])
        got = warm.filter(*args)
        ref = SafetyFilter(veh, saf).filter(*args)
        assert np.allclose(got.u, ref.u, atol=1e-7), (k, got.solver_status, got.u, ref.u)
        assert got.slack == pytest.approx(ref.slack, abs=1e-7)
        p = p + v * 0.1 + 0.5 * np.asarray(got.u) * 0.01
        v = v + np.asarray(got.u) * 0.1


# ----------------------------------------------------------------------------- braking authority


def test_braking_split_shares_the_pair_constraint_by_authority():
    assert braking_split(1.5, 1.5) == (1.5, 0.5)  # Eq. 39, 42 as printed
    u_bar, share = braking_split(1.0, 2.0)
    assert u_bar == 1.5 and share == pytest.approx(1.0 / 3.0, abs=1e-15)
    u_bar_j, share_j = braking_split(2.0, 1.0)
    assert u_bar_j == u_bar and share + share_j == pytest.approx(1.0, abs=1e-15)  # the same h_ij, Eq. 41 whole
    assert braking_split(1.0, 2.0, seen=False) == (0.5, 1.0)  # alone: all of it, own braking only
    # both rows together are Eq. 41 for the pair's barrier: A u_i - A u_j >= -(L_f h + λ1 h)
    rng = np.random.default_rng(7)
    for _ in range(20):
        p_i, v_i, p_j, v_j = random_pair(rng)
        ri = inter_auv_rows(p_i, v_i, p_j[None], v_j[None], u_max=1.0, u_max_j=2.0, d_safe=D_S, lambda1=SP.lambda1)
        rj = inter_auv_rows(p_j, v_j, p_i[None], v_i[None], u_max=2.0, u_max_j=1.0, d_safe=D_S, lambda1=SP.lambda1)
        h, lfh = inter_auv_barrier((p_i - p_j)[None], (v_i - v_j)[None], u_max=1.5, d_safe=D_S)
        whole = -(lfh[0] + SP.lambda1 * h[0])
        assert ri.h[0] == pytest.approx(h[0], rel=1e-12) and rj.h[0] == pytest.approx(h[0], rel=1e-12)
        if abs(whole) < 1.0:  # away from the b clip of either row
            assert ri.b[0] + rj.b[0] == pytest.approx(whole, rel=1e-12, abs=1e-12)
            assert ri.b[0] == pytest.approx(whole / 3.0, rel=1e-12, abs=1e-12)


def test_equal_authority_rows_are_the_papers_bit_for_bit():
    rng = np.random.default_rng(3)
    p_i, v_i, p_j, v_j = random_pair(rng)
    a = inter_auv_rows(p_i, v_i, p_j[None], v_j[None], u_max=U_MAX, d_safe=D_S, lambda1=SP.lambda1)
    b = inter_auv_rows(p_i, v_i, p_j[None], v_j[None], u_max=U_MAX, u_max_j=U_MAX, d_safe=D_S, lambda1=SP.lambda1)
    assert a.b.tolist() == b.b.tolist() and a.h.tolist() == b.h.tolist()
    h, lfh = inter_auv_barrier((p_i - p_j)[None], (v_i - v_j)[None], u_max=U_MAX, d_safe=D_S)
    assert a.b[0] == min(max(-0.5 * (lfh[0] + SP.lambda1 * h[0]), -U_MAX * np.abs(a.A[0]).sum()),
                         U_MAX * np.abs(a.A[0]).sum())


def test_unseen_neighbour_leaves_the_whole_row_with_hysteresis():
    f = SafetyFilter(VP, SP)  # r_i = 600 m: every distance below is in i's active set
    p, v, v_j = (0.0, 0.0), (5.0, 0.0), (-5.0, 0.0)

    def b_at(d, r_j):
        return f.filter((0.0, 0.0), p, v, [(1, (d, 0.0), v_j, 0.0, r_j)]).rows.b[0]

    def expected(d, seen):
        return inter_auv_rows(p, v, [[d, 0.0]], [v_j], u_max=U_MAX, d_safe=SP.d_safe_m + SP.margin_m,
                              lambda1=SP.lambda1, seen=seen).b[0]

    assert expected(100.3, False) != expected(100.3, True)  # the case tells the two apart
    assert b_at(100.3, 99.0) == expected(100.3, False)  # j cannot see i: i takes the whole row
    assert b_at(100.0, 100.0) == expected(100.0, True)  # j sees i: shared
    assert b_at(100.3, 100.0) == expected(100.3, True)  # ... and keeps it up to r_j + ε_hys
    assert b_at(100.6, 100.0) == expected(100.6, False)  # released beyond
    assert b_at(100.3, 100.0) == expected(100.3, False)  # not seen again until within r_j
    b_at(100.0, 100.0)
    f.reset()
    assert b_at(100.3, 100.0) == expected(100.3, False)


def test_closed_loop_unequal_radii_head_on_stays_safe():
    # i sees j from 600 m, j sees i only from 55 m, closer than both can stop from 10 m/s closing
    # with i braking for half the pair: i must take the whole row until j sees it
    vehicles = [replace(VP, r_sense_m=600.0), replace(VP, r_sense_m=55.0)]
    args = ([[0, 0], [800, 0]], [[V_MAX, 0], [-V_MAX, 0]], [[2000, 0], [-1200, 0]], [], 1200)
    assert_safe(closed_loop(*args, vehicles=vehicles, tell=True))
    assert closed_loop(*args, vehicles=vehicles)["auv"] < D_S  # the half-and-half split of Eq. 42


def test_closed_loop_one_and_two_mps2_head_on_stays_safe():
    vehicles = [replace(VP, u_max_mps2=1.0), replace(VP, u_max_mps2=2.0)]
    for tell in (True, False):  # neighbour bounds known; or each assumes its own (the controllers today)
        w = closed_loop([[0, 0], [800, 0]], [[V_MAX, 0], [-V_MAX, 0]], [[2000, 0], [-1200, 0]], [], 1200,
                        vehicles=vehicles, tell=tell)
        assert_safe(w)
