"""The filter's exact shortcuts and its fast OSQP pass (Eq. 50) against independent solvers.

``SafetyFilter`` answers without OSQP when the nominal command is feasible or when one of its
recent binding sets gives a point satisfying every KKT condition, and runs OSQP with loose
tolerances otherwise, the KKT refinement on the active set it identifies making the answer
exact. Every path must give the QP's unique optimum: checked here against exact active-set
enumeration and against OSQP itself (accurate settings, polished), to 1e-9, on random
instances including slack-active ones.
"""

from __future__ import annotations

import itertools
from fractions import Fraction

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from agent.params import SafetyParams, VehicleParams
from agent.safety import OSQP_SETTINGS, SafetyFilter, _kkt_exact, _kkt_point
from tests.agent.test_safety_reference import qp_constraints, solve_enumeration

VP, SP = VehicleParams(), SafetyParams()
U_MAX = VP.u_max_mps2
OBS = [("A", (2500.0, 3300.0), 300.0), ("B", (1800.0, 1900.0), 250.0), ("C", (3200.0, 1900.0), 250.0)]
TOL = 1e-9


def reference(u_nom, res):
    return solve_enumeration(u_nom, res.rows.A, res.rows.b, res.velocity.A[0], res.velocity.b[0], U_MAX,
                             SP.slack_penalty, w_c=res.rows.w)


def osqp_accurate(u_nom, res):
    """Eq. 50 as one fresh OSQP problem (accurate settings, polished), returned as (u, δ), or
    None if OSQP does not reach a polished solution.

    Like the filter, OSQP sees σ = sqrt(p) δ (P = 2 I), far better conditioned for ADMM."""
    G, g = qp_constraints(res.rows.A, res.rows.b, res.velocity.A[0], res.velocity.b[0], U_MAX, res.rows.w)
    r_p = np.sqrt(SP.slack_penalty)
    Gs = G.copy()
    Gs[:, 2] /= r_p
    s = osqp.OSQP()
    s.setup(sp.csc_matrix(2.0 * np.eye(3)), np.r_[-2.0 * np.asarray(u_nom), 0.0], sp.csc_matrix(Gs), g,
            np.full(len(g), np.inf), **OSQP_SETTINGS)
    r = s.solve(raise_error=False)
    if r.info.status != "solved" or r.info.status_polish != 1:
        return None  # ADMM alone stalls on some slack-active instances (why the filter refines)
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
    given the filter's inputs ``args``, to a fresh filter's answer (its OSQP path when the
    nominal is infeasible), all to 1e-9."""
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
    assert res.exact and not res.fallback
    return ref


def test_fast_osqp_pass_with_refinement_is_exact_on_random_instances():
    """Fresh filters (no recent sets): every constrained instance goes through OSQP's loose pass
    and the KKT refinement; slack-active instances are included."""
    rng = np.random.default_rng(11)
    n_osqp = n_slack = n_plain = 0
    for _ in range(150):
        u_nom, p, v, nb = instance(rng, spread=120.0)
        f = SafetyFilter(VP, SP)
        res = f.filter(u_nom, p, v, nb, OBS)
        before = COMPARED["osqp"]
        ref = assert_optimal(u_nom, res)
        n_osqp += res.iterations > 0
        n_plain += COMPARED["osqp"] > before
        n_slack += ref[2] > 1e-6
        assert f.accurate_solves == 0  # the loose pass sufficed
    assert n_osqp >= 60 and n_slack >= 10
    assert n_plain >= 0.6 * n_osqp  # compared with plain OSQP wherever it polishes (ADMM stalls on the rest)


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
    assert f.reuses > 40 and f.solves > 10
    assert n_slack_reused > 0


def test_alternating_box_faces_are_reused():
    """A command bouncing between two faces of the box (a PD limit cycle) is answered from
    the two recent binding sets after the first two OSQP calls."""
    f = SafetyFilter(VP, SP)
    v = np.array([4.7, 0.3])
    for k in range(40):
        u_nom = np.array([0.5, 3.0 if k % 2 else -3.0]) + 1e-3 * k
        res = f.filter(u_nom, [0.0, 0.0], v, (), ())
        assert_optimal(u_nom, res, (u_nom, [0.0, 0.0], v, (), ()))
    assert f.solves == 2 and f.reuses == 38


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


def test_accurate_second_pass_when_the_loose_iterate_is_not_refinable(monkeypatch):
    """If the loose pass's iterate cannot be refined, OSQP runs again (accurate, polished) and
    the answer is still the optimum."""
    rng = np.random.default_rng(8)
    f = SafetyFilter(VP, SP)
    orig = f._refine
    calls = {"n": 0}

    def first_fails(*a):
        calls["n"] += 1
        return None if calls["n"] == 1 else orig(*a)

    monkeypatch.setattr(f, "_refine", first_fails)
    for _ in range(50):
        u_nom, p, v, nb = instance(rng, spread=120.0)
        f._recent.clear()
        before = f.solves
        res = f.filter(u_nom, p, v, nb, OBS)
        if f.solves > before:
            break
    assert f.accurate_solves == 1
    ref = reference(u_nom, res)
    np.testing.assert_allclose(np.r_[res.u, res.slack], ref, rtol=0, atol=1e-6)
    assert not res.fallback
