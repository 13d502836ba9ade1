"""The safety QP (Eq. 50) through DAQP (agent/qp.py) against independent solvers.

``SafetyFilter`` answers from the nominal command (when it meets every row and the box) or from
DAQP. Both must give the QP's unique optimum: checked here against exact active-set enumeration
(tests/agent/test_safety_reference.py), OSQP (accurate settings, polished) and the hand-written
exact active-set solver (tests/agent/reference_qp.py), to 1e-9, on random instances including
slack-active and degenerate ones.
"""

from __future__ import annotations

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from agent.params import SafetyParams, VehicleParams
from agent.qp import NOMINAL, SOLVED, SlackQP
from agent.safety import SafetyFilter
from tests.agent import reference_qp
from tests.agent.test_safety_reference import qp_constraints, solve_enumeration

VP, SP = VehicleParams(), SafetyParams()
U_MAX = VP.u_max_mps2
OBS = [("A", (2500.0, 3300.0), 300.0), ("B", (1800.0, 1900.0), 250.0), ("C", (3200.0, 1900.0), 250.0)]
TOL = 1e-9
OSQP_SETTINGS = dict(verbose=False, eps_abs=1.0e-4, eps_rel=1.0e-4, polishing=True, polish_refine_iter=3,
                     warm_starting=True, max_iter=4000)


def reference(u_nom, res):
    return solve_enumeration(u_nom, res.rows.A, res.rows.b, res.velocity.A[0], res.velocity.b[0], U_MAX,
                             SP.slack_penalty, w_c=res.rows.w)


def osqp_accurate(u_nom, res):
    """Eq. 50 as one fresh OSQP problem (accurate settings, polished), returned as (u, δ), or
    None if OSQP does not reach a polished solution. OSQP sees σ = sqrt(p) δ (P = 2 I), far
    better conditioned for ADMM."""
    G, g = qp_constraints(res.rows.A, res.rows.b, res.velocity.A[0], res.velocity.b[0], U_MAX, res.rows.w)
    r_p = np.sqrt(SP.slack_penalty)
    Gs = G.copy()
    Gs[:, 2] /= r_p
    s = osqp.OSQP()
    s.setup(sp.csc_matrix(2.0 * np.eye(3)), np.r_[-2.0 * np.asarray(u_nom), 0.0], sp.csc_matrix(Gs), g,
            np.full(len(g), np.inf), **OSQP_SETTINGS)
    r = s.solve(raise_error=False)
    if r.info.status != "solved" or r.info.status_polish != 1:
        return None  # ADMM alone stalls on some slack-active instances
    return np.r_[r.x[:2], r.x[2] / r_p]


def instance(rng, n_nbr=4, spread=200.0):
    p = rng.uniform(2200, 2800, 2)
    v = rng.normal(0, 3, 2)
    v *= min(1.0, 4.99 / np.linalg.norm(v))
    nb = [(j, p + rng.uniform(-spread, spread, 2), rng.normal(0, 3, 2)) for j in range(n_nbr)]
    return rng.uniform(-2, 2, 2), p, v, nb


COMPARED = {"osqp": 0}


def assert_optimal(u_nom, res, args=None):
    """``res`` is the optimum: equal to exact enumeration, to plain OSQP (when it polishes) and,
    given the filter's inputs ``args``, to a fresh filter's answer (its search when the nominal
    is infeasible), all to 1e-9."""
    ref = reference(u_nom, res)
    got = np.r_[res.u, res.slack]
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL, err_msg=res.solver_status)
    x = osqp_accurate(u_nom, res) if res.solver_status != NOMINAL else None
    if x is not None:
        COMPARED["osqp"] += 1
        np.testing.assert_allclose(got, x, rtol=0, atol=TOL, err_msg=res.solver_status)
    if args is not None:
        fresh = SafetyFilter(VP, SP).filter(*args)
        np.testing.assert_allclose(got, np.r_[fresh.u, fresh.slack], rtol=0, atol=TOL, err_msg=res.solver_status)
    assert res.status == "solved" and not res.fallback
    return ref


def test_filter_is_exact_on_random_instances():
    """Fresh filters: constrained and slack-active instances included."""
    rng = np.random.default_rng(11)
    n_solved = n_slack = n_plain = 0
    for _ in range(150):
        u_nom, p, v, nb = instance(rng, spread=120.0)
        f = SafetyFilter(VP, SP)
        res = f.filter(u_nom, p, v, nb, OBS)
        before = COMPARED["osqp"]
        ref = assert_optimal(u_nom, res)
        n_solved += res.solver_status == SOLVED
        n_plain += COMPARED["osqp"] > before
        n_slack += ref[2] > 1e-6
    assert n_solved >= 60 and n_slack >= 10
    assert n_plain >= 0.6 * n_solved  # compared with plain OSQP wherever it polishes (ADMM stalls on the rest)


def test_one_filter_over_a_sequence_is_exact():
    """One filter, a sequence that alternates between a few configurations, every answer equal to
    the independent solvers and to a fresh filter's."""
    rng = np.random.default_rng(5)
    configs = [instance(rng, spread=120.0) for _ in range(10)]
    f = SafetyFilter(VP, SP)
    n_slack = 0
    for k in range(240):
        u_nom, p, v, nb = configs[(k * 7 // 3) % len(configs) if k % 5 else rng.integers(len(configs))]
        u_nom = u_nom + 1e-3 * rng.standard_normal(2)
        res = f.filter(u_nom, p, v, nb, OBS)
        ref = assert_optimal(u_nom, res, (u_nom, p, v, nb, OBS))
        n_slack += ref[2] > 1e-6
    assert n_slack > 0 and f.fallbacks == 0


def test_alternating_box_faces_are_exact():
    """A command bouncing between two faces of the box (a PD limit cycle)."""
    f = SafetyFilter(VP, SP)
    v = np.array([4.7, 0.3])
    for k in range(40):
        u_nom = np.array([0.5, 3.0 if k % 2 else -3.0]) + 1e-3 * k
        res = f.filter(u_nom, [0.0, 0.0], v, (), ())
        assert_optimal(u_nom, res, (u_nom, [0.0, 0.0], v, (), ()))


def rows_of(A, b, w, A_v, b_v):
    """``SlackQP.solve``'s rows: the collision rows, then the velocity row (w = 0)."""
    return [(float(a[0]), float(a[1]), float(wk), float(bk)) for a, wk, bk in zip(A, w, b)] + \
        [(float(A_v[0]), float(A_v[1]), 0.0, float(b_v))]


def random_rows(rng, n):
    """Collision rows of random directions with b up to the box's reach, some of them
    degenerate: repeated, saturated (b = u_max ||A||_1, through a corner of the box)."""
    ang = rng.uniform(0, 2 * np.pi, n)
    A = np.column_stack([np.cos(ang), np.sin(ang)])
    cap = U_MAX * np.abs(A).sum(axis=1)
    b = rng.uniform(-1.0, 1.0, n) * cap
    sat = rng.random(n) < 0.3
    b[sat] = cap[sat]
    if n > 1 and rng.random() < 0.3:
        A[1], b[1] = A[0], b[0]
    w = np.where(rng.random(n) < 0.5, 1.0, SP.static_slack_weight)
    v = rng.normal(0, 3, 2)
    return A, b, w, -2.0 * v, min(-0.5 * (25.0 - v @ v), 0.999 * 2 * U_MAX * np.abs(v).sum())


@pytest.mark.parametrize("seed", range(4))
def test_slack_qp_matches_enumeration_on_degenerate_rows(seed):
    """DAQP and the hand-written reference (the baseline of bench/qp.py) both give the optimum."""
    rng = np.random.default_rng(50 + seed)
    qp = SlackQP(SP.slack_penalty, U_MAX)
    for _ in range(60):
        A, b, w, A_v, b_v = random_rows(rng, int(rng.integers(0, 7)))
        u_nom = rng.uniform(-3, 3, 2)
        rows = rows_of(A, b, w, A_v, b_v)
        ref = solve_enumeration(u_nom, A, b, A_v, b_v, U_MAX, SP.slack_penalty, w_c=w)
        x, how, _ = qp.solve(u_nom[0], u_nom[1], rows)
        assert x is not None, how
        np.testing.assert_allclose(x, ref, rtol=TOL, atol=TOL)  # relative: δ reaches ~100 here
        x_ref, _, how, _ = reference_qp.solve_qp(u_nom[0], u_nom[1], SP.slack_penalty,
                                                 reference_qp.eq50_rows(rows, U_MAX))
        assert x_ref is not None, how
        np.testing.assert_allclose(x_ref, ref, rtol=TOL, atol=TOL)


def test_a_row_that_cannot_bind_changes_no_bit_of_the_answer():
    """The answer depends on the binding rows only: adding a row every box command satisfies
    strictly (a distant obstacle: b below -u_max ||A||_1) leaves it bit for bit."""
    rng = np.random.default_rng(9)
    qp = SlackQP(SP.slack_penalty, U_MAX)
    for _ in range(200):
        A, b, w, A_v, b_v = random_rows(rng, int(rng.integers(0, 6)))
        u_nom = rng.uniform(-3, 3, 2)
        rows = rows_of(A, b, w, A_v, b_v)
        far = (0.6, 0.8, SP.static_slack_weight, -1.5 * U_MAX * 1.4 - 1.0)
        for k in range(len(A) + 1):
            assert qp.solve(u_nom[0], u_nom[1], rows[:k] + [far] + rows[k:]).x == qp.solve(u_nom[0], u_nom[1], rows).x
