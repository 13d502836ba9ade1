"""Connectivity maintenance (beyond the paper, ``safety.link_range_m``): the link row (Eq. 39
reversed), the spanning tree the links come from, and the link rows' priority below every
collision row (agent/safety.py, "Link rows, a lower priority")."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from agent.params import SafetyParams, VehicleParams
from agent.cbf import spanning_tree
from tests.agent.reference_cbf import link_rows
from agent.safety import SELF, SafetyFilter

VP = VehicleParams()
SP = SafetyParams()
U_MAX, LAM = VP.u_max_mps2, SP.lambda1
R = 950.0
ON = replace(SP, link_range_m=R)


def _h(dp, dv, u_bar=0.5 * U_MAX):
    d = np.linalg.norm(dp)
    gap = R - d
    return math.copysign(2.0 * math.sqrt(u_bar * abs(gap)), gap) - dp @ dv / d


@pytest.mark.parametrize("seed", range(8))
def test_link_row_matches_its_formula(seed):
    """h_l = 2 sgn(R - d) sqrt(ū |R - d|) - Δpᵀ Δv / d with ū = u_max / 2 (each end alone),
    A = -Δpᵀ / d, b = -(L_f h + λ1 h) clipped to ±u_max ||A||_1; inside and beyond the range."""
    rng = np.random.default_rng(seed)
    p_i, v_i, v_j = rng.uniform(-500, 500, 2), rng.normal(0, 3, 2), rng.normal(0, 3, 2)
    ang = rng.uniform(0, 2 * math.pi)
    d = rng.uniform(100.0, 1200.0)
    p_j = p_i + d * np.array([math.cos(ang), math.sin(ang)])
    dp, dv = p_i - p_j, v_i - v_j
    s = dp @ dv / d
    ub = 0.5 * U_MAX
    lfh = -ub * s / math.sqrt(ub * abs(R - d)) - (dv @ dv - s * s) / d
    h = _h(dp, dv)
    cap = U_MAX * np.abs(dp / d).sum()
    rows = link_rows(p_i, v_i, p_j, v_j, u_max=U_MAX, link_range=R, lambda1=LAM)
    np.testing.assert_allclose(rows.A[0], -dp / d, rtol=1e-12)
    np.testing.assert_allclose(rows.h[0], h, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows.b[0], np.clip(-(lfh + LAM * h), -cap, cap), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_link_row_lie_derivative_finite_difference(seed):
    """dh_l/dt along the double integrator (Eq. 10) with inputs u_i, u_j is L_f h + A (u_i - u_j),
    A the row's normal (the row is A u_i >= b with the partner's share left out: share 1)."""
    rng = np.random.default_rng(100 + seed)
    p_i, p_j = rng.uniform(-300, 300, 2), rng.uniform(-300, 300, 2) + [700.0, 0.0]
    v_i, v_j, u_i, u_j = (rng.normal(0, 2, 2) for _ in range(4))
    rows = link_rows(p_i, v_i, p_j, v_j, u_max=U_MAX, link_range=R, lambda1=0.0)
    A = rows.A[0]
    b = rows.b[0]  # = -L_f h with λ1 = 0 (unclipped here: |L_f h| is small)
    assert abs(b) < U_MAX * np.abs(A).sum()

    def h_at(t):
        pi, pj = p_i + v_i * t + 0.5 * u_i * t * t, p_j + v_j * t + 0.5 * u_j * t * t
        return _h(pi - pj, (v_i + u_i * t) - (v_j + u_j * t))

    eps = 1e-4
    fd = (h_at(eps) - h_at(-eps)) / (2 * eps)
    assert fd == pytest.approx(-b + A @ (u_i - u_j), rel=1e-6, abs=1e-8)


def test_link_row_brakes_a_separating_pair_and_leaves_a_close_one_alone():
    """Separating at 6 m/s, 10 m short of the range: h_l < 0 and the row demands acceleration
    toward the partner; at rest 500 m apart the row is far from binding (b at -cap)."""
    rows = link_rows([0.0, 0.0], [-3.0, 0.0], [R - 10.0, 0.0], [3.0, 0.0], u_max=U_MAX, link_range=R, lambda1=LAM)
    assert rows.h[0] < 0.0 and rows.A[0] @ [1.0, 0.0] == pytest.approx(1.0) and rows.b[0] > 0.0
    calm = link_rows([0.0, 0.0], [0.0, 0.0], [500.0, 0.0], [0.0, 0.0], u_max=U_MAX, link_range=R, lambda1=LAM)
    assert calm.h[0] > 0.0 and calm.b[0] == pytest.approx(-U_MAX)


def _tree_weight(P, edges, ids):
    index = {j: k for k, j in enumerate(ids)}
    return sum(np.linalg.norm(P[index[a]] - P[index[b]]) for a, b in map(tuple, edges))


@pytest.mark.parametrize("seed", range(6))
def test_spanning_tree_is_minimum_and_the_same_for_the_same_points(seed):
    """A spanning tree (n - 1 edges, every node reached) of the least total length: against every
    spanning tree for n = 5 (125 trees, Cayley), and the same tree from every copy of the points."""
    rng = np.random.default_rng(seed)
    P = rng.uniform(0, 3000, (5, 2))
    ids = [SELF, 3, 7, 9, 12]
    tree = spanning_tree(ids, P)
    assert len(tree) == 4 and set().union(*tree) == set(ids)
    best = math.inf
    pairs = list(itertools.combinations(ids, 2))
    for cand in itertools.combinations(pairs, 4):
        reach, grew = {ids[0]}, True
        while grew:
            new = {x for e in cand for x in e if reach & set(e)}
            grew = bool(new - reach)
            reach |= new
        if len(reach) == 5:
            best = min(best, _tree_weight(P, map(frozenset, cand), ids))
    assert _tree_weight(P, tree, ids) == pytest.approx(best, rel=1e-12)
    assert spanning_tree(list(ids), P.copy()) == tree


def test_spanning_tree_hysteresis_keeps_a_tree_until_another_is_shorter_by_more():
    """Three points: the tree {a-b, b-c} is kept while a-c is less than the hysteresis shorter
    than a-b, and replaced once it is shorter by more."""
    ids = ["a", "b", "c"]
    old = frozenset({frozenset("ab"), frozenset("bc")})
    near = np.array([[0.0, 0.0], [1000.0, 0.0], [1000.0, 980.0]])  # a-b 1000, b-c 980, a-c 1400
    assert spanning_tree(ids, near) == old
    moved = np.array([[0.0, 0.0], [1000.0, 0.0], [600.0, 800.0]])  # a-b 1000, a-c 1000, b-c 894
    slightly = moved + [[0.0, 0.0], [0.0, 0.0], [-20.0, 0.0]]  # a-c 980.6: 19.4 m shorter than a-b
    assert spanning_tree(ids, slightly) == frozenset({frozenset("ac"), frozenset("bc")})
    assert spanning_tree(ids, slightly, old, 50.0) == old
    far = moved + [[0.0, 0.0], [0.0, 0.0], [-100.0, -100.0]]  # a-c 860: 140 m shorter
    assert spanning_tree(ids, far, old, 50.0) == frozenset({frozenset("ac"), frozenset("bc")})


def test_filter_keeps_only_its_tree_links_and_is_unchanged_when_off():
    """Four neighbours on a line beyond the own position: only the nearest is the own tree
    neighbour (the rest hang off each other), so only its link row is built; with
    link_range_m = 0 (the default) the result has no links and is the same as before."""
    nbrs = [(k, (400.0 * k, 0.0), (0.0, 0.0)) for k in (1, 2, 3, 4)]
    f = SafetyFilter(VP, ON)
    res = f.filter((0.0, 0.0), (0.0, 0.0), (-4.0, 0.0), nbrs)
    assert res.links == (1,) and len(res.link_h) == 1
    off = SafetyFilter(VP, SP).filter((0.0, 0.0), (0.0, 0.0), (-4.0, 0.0), nbrs)
    assert off.links == () and off.link_slack == 0.0
    on_far = SafetyFilter(VP, replace(ON, link_range_m=5000.0)).filter((0.0, 0.0), (0.0, 0.0), (-4.0, 0.0), nbrs)
    assert on_far.command == off.command  # no link row binds: the same QP, the same command


def test_link_row_holds_a_separating_pair_within_the_range():
    """Closed loop, two vehicles pulled apart by their nominals at full box (head-away): without
    link rows they separate beyond R, with them each stays within R (and the pair's collision
    rows are far from binding), up to the sampled data's overshoot (the rows are continuous-time,
    held for dt: measured 8.4 mm, hence a link range below the channel's by a margin)."""
    dt = SP.dt_s

    def fly(params):
        p = np.array([[0.0, 0.0], [600.0, 0.0]])
        v = np.zeros((2, 2))
        fs = [SafetyFilter(VP, params) for _ in range(2)]
        dmax = 0.0
        for _ in range(3000):  # 300 s
            u = []
            for i in range(2):
                j = 1 - i
                away = (p[i] - p[j]) / np.linalg.norm(p[i] - p[j])
                res = fs[i].filter(tuple(U_MAX * away), tuple(p[i]), tuple(v[i]), [(j, tuple(p[j]), tuple(v[j]))])
                u.append(res.command)
            u = np.array(u)
            p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
            dmax = max(dmax, float(np.linalg.norm(p[0] - p[1])))
        return dmax

    assert fly(SP) > 2000.0
    assert fly(ON) <= R + 0.02


def test_collision_row_keeps_priority_over_a_link_row():
    """A link partner separating 5 m short of the range on the +x side and a neighbour 56 m away
    closing on the same side: the link row wants +x, the collision row -x. Eq. 50 gets the link
    stage's command as its nominal and solves it as without the link rows (the same solution),
    so the collision row holds up to Eq. 50's own slack for a nominal in the box (finite penalty
    p: δ = violation / (1 + p) < 1e-3 m/s^2, as for any such nominal), and the link row gives
    way (its h_l < 0 and its row unmet by more than 0.1 m/s^2).
    (link_graph = "range": in a tree the partner would hang off the close neighbour.)"""
    p, v = (0.0, 0.0), (0.0, 0.0)
    partner = (2, (R - 5.0, 0.0), (4.0, 0.0))
    close = (1, (56.0, 0.0), (-1.0, 0.0))
    on = replace(ON, link_graph="range")
    f = SafetyFilter(VP, on)
    res = f.filter((0.0, 0.0), p, v, [close, partner])
    assert res.links == (1, 2) and res.link_h[1] < 0.0
    assert 0.0 <= res.slack < 1e-3
    (ax, ay, w, b), = [r for k, r in zip(res.active, res.qp_rows) if k == ("neighbour", 1)]
    assert ax * res.command[0] + ay * res.command[1] + w * res.slack >= b - 1e-12  # the collision row holds
    link = link_rows(p, v, [partner[1]], [partner[2]], u_max=U_MAX, link_range=R, lambda1=LAM)
    assert link.A[0] @ res.command < link.b[0] - 0.1  # the link row gave way
    # the design: Eq. 50 acts on the link stage's optimum as on any nominal
    stage = SafetyFilter(VP, replace(on, max_neighbour_rows=0)).filter((0.0, 0.0), p, v, [close, partner])  # the link stage alone (no collision row)
    again = SafetyFilter(VP, SP).filter(stage.command, p, v, [close, partner])
    assert again.command == pytest.approx(res.command, abs=1e-12)


def test_range_graph_keeps_every_neighbour_in_range_released_beyond_the_hysteresis():
    """link_graph = "range": a link for each neighbour within R, kept up to R + link_hysteresis_m
    once kept, released beyond it; a neighbour coming within R gains one."""
    f = SafetyFilter(VP, replace(ON, link_graph="range", link_hysteresis_m=50.0))

    def links(d1, d2):
        return f.filter((0.0, 0.0), (0.0, 0.0), (0.0, 0.0), [(1, (d1, 0.0), (0.0, 0.0)), (2, (0.0, d2), (0.0, 0.0))]).links

    assert links(900.0, 1200.0) == (1,)
    assert links(990.0, 1200.0) == (1,)  # beyond R, within R + 50: kept
    assert links(1010.0, 1200.0) == ()  # released
    assert links(990.0, 940.0) == (2,)  # 1 is not regained beyond R; 2 came within R


def test_link_rows_that_the_command_meets_change_no_bit():
    """Link rows that Eq. 50's command (without them) meets leave it as it is, bit for bit, also
    for a nominal far outside the box that breaks a link row itself (the paper's Eq. 38 in
    transit: a link stage run on it would project it into the box first, and Eq. 50 of a
    projected nominal is another point, as the clipped nominal shows)."""
    p, v = (0.0, 0.0), (3.0, 1.0)
    nbrs = [(1, (60.0, 10.0), (-2.0, 0.0)), (2, (-400.0, 300.0), (0.0, 1.0))]
    rows = link_rows(p, v, [q for _, q, _ in nbrs], [w for _, _, w in nbrs], u_max=U_MAX, link_range=R, lambda1=LAM)
    broken = 0
    for u_nom in [(-900.0, 4000.0), (900.0, 4000.0), (3.0, 2.5), (0.2, 0.1)]:
        on = SafetyFilter(VP, ON).filter(u_nom, p, v, nbrs)
        off = SafetyFilter(VP, SP).filter(u_nom, p, v, nbrs)
        assert np.all(rows.A @ off.command >= rows.b)  # Eq. 50's command meets both link rows
        broken += bool(np.any(rows.A @ u_nom < rows.b))
        assert on.links == (1, 2) and on.command == off.command and on.slack == off.slack
        if max(map(abs, u_nom)) > U_MAX:
            assert on.command != SafetyFilter(VP, SP).filter(tuple(np.clip(u_nom, -U_MAX, U_MAX)), p, v, nbrs).command
    assert broken == 1  # (-900, 4000) breaks the link to 1
