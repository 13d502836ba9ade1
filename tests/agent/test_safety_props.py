"""Property tests (hypothesis) for the safety rows and the slack QP (Eq. 39-50)."""

from __future__ import annotations

import math
from typing import NamedTuple
from unittest.mock import patch

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent import safety
from agent.params import SafetyParams, VehicleParams
from agent.safety import SafetyFilter, inter_auv_rows, obstacle_rows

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
    with patch.object(safety, "_kkt_exact", lambda *a: None):  # no candidate set passes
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


_odd = st.sampled_from([math.nan, math.inf, -math.inf, -1.0, -0.0, 0, 0.0, 1, True, "1", "x", "12", None, 1e308,
                        np.float64(2.5), np.nan, [1.0], [1.0, 2.0], (1.0, 2.0, 3.0), np.array([1.0, 2.0]), [0]])
_fine = st.floats(-1e4, 1e4, allow_nan=False)


class _Six(NamedTuple):  # an item type the filter does not take (a tuple or list only)
    i: object
    p: object
    v: object
    m: object
    r: object
    u: object


@st.composite
def _neighbour_items(draw):
    """Six-field neighbour items, all valid but for at most one field, or one coordinate of a
    pair, of one item, or that item's type."""
    items = [(k, (draw(_fine), draw(_fine)), (draw(_fine), draw(_fine)), draw(st.floats(0.0, 100.0)),
              draw(st.sampled_from([600.0, math.inf, 1.0])), draw(st.sampled_from([None, 1.5, 3.0])))
             for k in range(draw(st.integers(1, 3)))]
    k, field = draw(st.integers(0, len(items) - 1)), draw(st.integers(0, 12))
    item = list(items[k])
    if field < 6:  # a field
        item[field] = draw(_odd)
    elif field < 10:  # a coordinate of p_j or v_j
        pair = list(item[1 + (field - 6) // 2])
        pair[field % 2] = draw(_odd)
        item[1 + (field - 6) // 2] = tuple(pair)
    items[k] = {10: list, 11: lambda x: _Six(*x), 12: lambda x: "abcdef"}.get(field, tuple)(item)
    return items


@settings(max_examples=300, deadline=None)
@given(_neighbour_items())
def test_neighbours_checked_at_once_never_accept_more_than_item_by_item(items):
    """The one-pass check of six-field neighbours (``_neighbours_at_once``) returns the item-by-item
    result exactly, or None; never a result where the item-by-item path raises."""
    fast = safety._neighbours_at_once(items)
    try:
        slow = safety._neighbours_by_item(items)
    except safety.SafetyError:
        assert fast is None
        return
    assert fast is None or repr(fast) == repr(slow)
