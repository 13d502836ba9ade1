"""Property tests (hypothesis) for the safety rows and the slack QP (Eq. 39-50)."""

from __future__ import annotations

from unittest.mock import patch

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent import qp
from tests.agent.reference_cbf import inter_auv_rows, obstacle_rows
from agent.params import SafetyParams, VehicleParams
from agent.safety import SafetyFilter

VP, SP = VehicleParams(), SafetyParams()
U_MAX, V_MAX = VP.u_max_mps2, VP.v_max_mps
TOL = 1e-6

coord = st.floats(-700.0, 700.0, allow_nan=False)
vel = st.floats(-5.5, 5.5, allow_nan=False)
acc = st.floats(-4.0, 4.0, allow_nan=False)
vec = lambda s: st.tuples(s, s).map(np.array)
neighbour = st.tuples(vec(coord), vec(vel))
obstacle = st.tuples(vec(coord), st.floats(10.0, 300.0))


def speed_capped(v, cap=1.05 * V_MAX):
    n = float(np.linalg.norm(v))
    return v if n <= cap else v * (cap / n)


@st.composite
def states(draw):
    v = speed_capped(draw(vec(vel)))
    nbs = [(j, p, speed_capped(w)) for j, (p, w) in enumerate(draw(st.lists(neighbour, max_size=5)))]
    obs = [(k, c, r) for k, (c, r) in enumerate(draw(st.lists(obstacle, max_size=3)))]
    return draw(vec(acc)), draw(vec(coord)), v, nbs, obs


def check_result(res):
    u, d = res.u, res.slack
    assert np.all(np.isfinite(u)) and np.isfinite(d)
    assert np.all(np.abs(u) <= U_MAX)
    assert d >= 0.0
    vrow = res.velocity
    assert vrow.A[0] @ u >= vrow.b[0] - TOL * max(1.0, abs(vrow.b[0]))
    if len(res.rows.b):
        assert np.all(res.rows.A @ u + d >= res.rows.b - TOL)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(states())
def test_qp_result_satisfies_every_row(state):
    res = SafetyFilter(VP, SP).filter(*state)  # fresh: no warm start or hysteresis history
    check_result(res)
    assert not res.fallback


@settings(max_examples=60, deadline=None)
@given(states())
def test_fallback_never_raises_and_respects_box(state):
    f = SafetyFilter(VP, SP)
    u_nom = np.array([4.0, 4.0])  # outside the box, so the solver is always consulted
    with patch.object(qp.daqp, "solve", lambda *a, **k: (None, None, -2, {"iterations": 3})):  # the solver fails
        res = f.filter(u_nom, *state[1:])
    assert res.fallback and res.status == "fallback" and f.fallbacks == 1
    assert np.all(np.abs(res.u) <= U_MAX) and res.slack >= 0.0
    v = state[2]
    assert np.linalg.norm(v + res.u * SP.dt_s) <= np.linalg.norm(v) + 1e-12


@settings(max_examples=150, deadline=None)
@given(vec(coord), vec(vel), st.lists(neighbour, min_size=1, max_size=4), st.lists(obstacle, min_size=1, max_size=3))
def test_rows_are_finite_unit_and_clipped(p, v, nbs, obs):
    P = np.array([q for q, _ in nbs])
    W = np.array([w for _, w in nbs])
    rows = [
        inter_auv_rows(p, v, P, W, u_max=U_MAX, d_safe=SP.d_safe_m, lambda1=SP.lambda1),
        obstacle_rows(p, v, [c for c, _ in obs], [r for _, r in obs], u_max=U_MAX, d_safe=SP.d_safe_m, k1=SP.k1, k2=SP.k2),
    ]
    for r in rows:
        assert np.all(np.isfinite(r.A)) and np.all(np.isfinite(r.b)) and np.all(np.isfinite(r.h))
        np.testing.assert_allclose(np.linalg.norm(r.A, axis=1), 1.0, rtol=1e-12)
        assert np.all(np.abs(r.b) <= U_MAX * np.abs(r.A).sum(axis=1) + 1e-12)
