"""The exact solver of the safety QP (Eq. 50), ``solve_qp``, against independent solvers.

``SafetyFilter`` answers from the nominal command, from a recent binding set, or from the
active-set search (greedy walk, then every set of at most three rows), each candidate accepted
only if it satisfies every KKT condition. Every path must give the QP's unique optimum: checked
here against exact active-set enumeration (tests/agent/test_safety_reference.py) and OSQP
(accurate settings, polished), to 1e-9, on random instances including slack-active and
degenerate ones.
"""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from agent.params import SafetyParams, VehicleParams
from agent.safety import SafetyFilter, _kkt_exact, _kkt_point, solve_qp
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
    x = osqp_accurate(u_nom, res) if res.solver_status != "nominal feasible" else None
    if x is not None:
        COMPARED["osqp"] += 1
        np.testing.assert_allclose(got, x, rtol=0, atol=TOL, err_msg=res.solver_status)
    if args is not None:
        fresh = SafetyFilter(VP, SP).filter(*args)
        np.testing.assert_allclose(got, np.r_[fresh.u, fresh.slack], rtol=0, atol=TOL, err_msg=res.solver_status)
    assert res.status == "solved" and not res.fallback
    return ref


def test_search_is_exact_on_random_instances():
    """Fresh filters (no recent sets): every constrained instance goes through the search;
    slack-active instances are included."""
    rng = np.random.default_rng(11)
    n_search = n_slack = n_plain = 0
    for _ in range(150):
        u_nom, p, v, nb = instance(rng, spread=120.0)
        f = SafetyFilter(VP, SP)
        res = f.filter(u_nom, p, v, nb, OBS)
        before = COMPARED["osqp"]
        ref = assert_optimal(u_nom, res)
        n_search += res.solver_status == "active-set search"
        n_plain += COMPARED["osqp"] > before
        n_slack += ref[2] > 1e-6
    assert n_search >= 60 and n_slack >= 10
    assert n_plain >= 0.6 * n_search  # compared with plain OSQP wherever it polishes (ADMM stalls on the rest)


def test_recent_active_sets_are_reused_only_when_exact():
    """One filter, a sequence that alternates between a few configurations (so the recent
    binding sets are tried, hit and miss), every answer equal to the independent solvers."""
    rng = np.random.default_rng(5)
    configs = [instance(rng, spread=120.0) for _ in range(10)]  # more than the recent sets kept
    f = SafetyFilter(VP, SP)
    n_slack_reused = 0
    for k in range(240):
        u_nom, p, v, nb = configs[(k * 7 // 3) % len(configs) if k % 5 else rng.integers(len(configs))]
        u_nom = u_nom + 1e-3 * rng.standard_normal(2)  # the set persists, the point moves
        res = f.filter(u_nom, p, v, nb, OBS)
        ref = assert_optimal(u_nom, res, (u_nom, p, v, nb, OBS))
        n_slack_reused += res.solver_status == "active set reused" and ref[2] > 1e-6
    assert f.reuses > 40 and f.searches > 10
    assert n_slack_reused > 0


def test_alternating_box_faces_are_reused():
    """A command bouncing between two faces of the box (a PD limit cycle) is answered from
    the two recent binding sets after the first two searches."""
    f = SafetyFilter(VP, SP)
    v = np.array([4.7, 0.3])
    for k in range(40):
        u_nom = np.array([0.5, 3.0 if k % 2 else -3.0]) + 1e-3 * k
        res = f.filter(u_nom, [0.0, 0.0], v, (), ())
        assert_optimal(u_nom, res, (u_nom, [0.0, 0.0], v, (), ()))
    assert f.searches == 2 and f.reuses == 38


def rows_of(G, g):
    return [(*map(float, G[i]), float(g[i]), max(1.0, abs(float(g[i])))) for i in range(len(g))]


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
def test_solve_qp_matches_enumeration_on_degenerate_rows(seed):
    rng = np.random.default_rng(50 + seed)
    for _ in range(60):
        A, b, w, A_v, b_v = random_rows(rng, int(rng.integers(0, 7)))
        u_nom = rng.uniform(-3, 3, 2)
        G, g = qp_constraints(A, b, A_v, b_v, U_MAX, w)
        x, S, how, tried = solve_qp(u_nom[0], u_nom[1], SP.slack_penalty, rows_of(G, g))
        ref = solve_enumeration(u_nom, A, b, A_v, b_v, U_MAX, SP.slack_penalty, w_c=w)
        assert x is not None, how
        np.testing.assert_allclose(x, ref, rtol=TOL, atol=TOL)  # relative: δ reaches ~100 here


def test_a_row_that_cannot_bind_changes_no_bit_of_the_answer():
    """The answer depends on the binding rows only: adding a row every box command satisfies
    strictly (a distant obstacle: b below -u_max ||A||_1) leaves it bit for bit."""
    rng = np.random.default_rng(9)
    for _ in range(200):
        A, b, w, A_v, b_v = random_rows(rng, int(rng.integers(0, 6)))
        u_nom = rng.uniform(-3, 3, 2)
        G, g = qp_constraints(A, b, A_v, b_v, U_MAX, w)
        rows = rows_of(G, g)
        far = (0.6, 0.8, SP.static_slack_weight, -1.5 * U_MAX * 1.4 - 1.0, 1.5 * U_MAX * 1.4 + 1.0)
        for k in range(len(A) + 1):
            assert solve_qp(u_nom[0], u_nom[1], SP.slack_penalty, rows[:k] + [far] + rows[k:])[0] == \
                solve_qp(u_nom[0], u_nom[1], SP.slack_penalty, rows)[0]


def exact_solve(K, rhs):
    """K x = rhs in exact rational arithmetic (Gauss-Jordan on Fractions), as floats."""
    n = len(rhs)
    M = [[Fraction(float(K[i][j])) for j in range(n)] + [Fraction(float(rhs[i]))] for i in range(n)]
    for c in range(n):
        piv = next(r for r in range(c, n) if M[r][c] != 0)
        M[c], M[piv] = M[piv], M[c]
        for r in range(n):
            if r != c and M[r][c] != 0:
                f = M[r][c] / M[c][c]
                M[r] = [a - f * b for a, b in zip(M[r], M[c])]
    return np.array([float(M[i][n] / M[i][i]) for i in range(n)])


@pytest.mark.parametrize("seed", range(5))
def test_kkt_point_matches_exact_kkt_solve(seed):
    """The hand-eliminated KKT system (cofactors of G_S H⁻¹ G_Sᵀ plus one refinement step) gives
    the (3 + k) KKT system's solution (computed exactly in rationals), also for huge nominal
    commands (cancellation)."""
    rng = np.random.default_rng(seed)
    p = SP.slack_penalty
    H = np.diag([2.0, 2.0, 2.0 * p])
    for scale in (1.0, 1e4):
        u_nom = scale * rng.normal(size=2)
        A = rng.normal(size=(4, 2))
        A /= np.linalg.norm(A, axis=1, keepdims=True)
        G, g = qp_constraints(A, rng.normal(size=4), rng.normal(size=2) * 5.0, rng.normal(), U_MAX)
        rows = [(*G[i], g[i], max(1.0, abs(g[i]))) for i in range(len(g))]
        for k in range(1, 4):
            for S in itertools.combinations(range(len(g)), k):
                GS = G[list(S)]
                if np.linalg.matrix_rank(GS) < k or np.linalg.cond(GS @ np.linalg.inv(H) @ GS.T) > 1e8:
                    continue
                K = np.block([[H, -GS.T], [GS, np.zeros((k, k))]])
                sol = exact_solve(K, np.r_[2.0 * u_nom, 0.0, g[list(S)]])
                out = _kkt_point(u_nom[0], u_nom[1], 1.0 / p, rows, S)
                assert out is not None
                np.testing.assert_allclose(out[:3], sol[:3], rtol=0, atol=1e-11 * max(1.0, scale))
                np.testing.assert_allclose(out[3], sol[3:], rtol=1e-8, atol=1e-8 * max(1.0, scale))


def test_kkt_exact_accepts_only_the_optimum():
    """Among all candidate sets of an instance, ``_kkt_exact`` accepts only ones whose point is
    the enumeration optimum."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        u_nom, p, v, nb = instance(rng, spread=120.0)
        res = SafetyFilter(VP, SP).filter(u_nom, p, v, nb, OBS)
        G, g = qp_constraints(res.rows.A, res.rows.b, res.velocity.A[0], res.velocity.b[0], U_MAX, res.rows.w)
        rows = [(*G[i], g[i], max(1.0, abs(g[i]))) for i in range(len(g))]
        ref = reference(u_nom, res)
        hits = 0
        for k in range(0, 4):
            for S in itertools.combinations(range(len(g)), k):
                xs = _kkt_exact(u_nom[0], u_nom[1], 1.0 / SP.slack_penalty, rows, S)
                if xs is not None:
                    hits += 1
                    np.testing.assert_allclose(xs, ref, rtol=0, atol=TOL)
        assert hits >= 1
