"""An independent solver for the safety QP (Eq. 50): exact active-set enumeration.

With three decision variables (u_x, u_y, δ) and a strictly convex objective, the optimum is the
solution of the equality-constrained QP on its active set, which has at most three linearly
independent rows; enumerating every such set and keeping the best primal-feasible candidate
therefore finds the optimum exactly (up to linear-algebra rounding). Used by the other
``test_safety*`` modules; validated here against scipy's SLSQP.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import minimize


def qp_constraints(A_c, b_c, A_v, b_v, u_max, w_c=None):
    """All rows of Eq. 50 as ``G x >= g`` for ``x = (u_x, u_y, δ)``; ``w_c``: the slack
    weight of each collision row (``A u + w δ >= b``; default 1)."""
    A_c = np.asarray(A_c, dtype=float).reshape(-1, 2)
    n = len(A_c)
    w = np.ones(n) if w_c is None else np.asarray(w_c, dtype=float).reshape(-1)
    G = [np.column_stack([A_c, w])] if n else []
    G.append(np.array([[A_v[0], A_v[1], 0.0]]))
    G.append(np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0]]))
    g = np.concatenate([np.asarray(b_c, dtype=float).reshape(-1), [b_v], [-u_max] * 4, [0.0]])
    return np.vstack(G), g


def solve_enumeration(u_nom, A_c, b_c, A_v, b_v, u_max, penalty, *, feas_tol=1e-9, w_c=None):
    """Exact minimiser of ``||u - u_nom||^2 + p δ^2`` s.t. ``G x >= g`` (enumeration of
    active sets of size <= 3). Returns x = (u_x, u_y, δ)."""
    G, g = qp_constraints(A_c, b_c, A_v, b_v, u_max, w_c)
    H = np.diag([2.0, 2.0, 2.0 * penalty])
    f = np.array([-2.0 * u_nom[0], -2.0 * u_nom[1], 0.0])
    best, best_val, best_viol = None, np.inf, np.inf
    m = len(g)
    for k in range(0, 4):
        for S in itertools.combinations(range(m), k):
            GS = G[list(S)]
            if k and np.linalg.matrix_rank(GS, tol=1e-12) < k:
                continue
            K = np.zeros((3 + k, 3 + k))
            K[:3, :3] = H
            K[:3, 3:] = GS.T
            K[3:, :3] = GS
            rhs = np.concatenate([-f, g[list(S)]])
            try:
                sol = np.linalg.solve(K, rhs)
                sol += np.linalg.solve(K, rhs - K @ sol)  # one step of iterative refinement
            except np.linalg.LinAlgError:
                continue
            x = sol[:3]
            viol = float(np.max(g - G @ x, initial=0.0))
            if np.all(G @ x >= g - feas_tol * np.maximum(1.0, np.abs(g))):
                val = 0.5 * x @ H @ x + f @ x
                # objectives equal to rounding: keep the more feasible point (a point off a box
                # face by ~1e-10 can look 1e-11 better when a static row's slack weight is small)
                tie = best is not None and abs(val - best_val) <= 1e-9 * max(1.0, abs(best_val))
                if (tie and viol < best_viol) or (not tie and val < best_val - 1e-15):
                    best, best_val, best_viol = x, val, viol
    if best is None:
        raise RuntimeError("reference QP infeasible")
    return best


def solve_slsqp(u_nom, A_c, b_c, A_v, b_v, u_max, penalty):
    G, g = qp_constraints(A_c, b_c, A_v, b_v, u_max)
    fun = lambda x: (x[0] - u_nom[0]) ** 2 + (x[1] - u_nom[1]) ** 2 + penalty * x[2] ** 2
    jac = lambda x: np.array([2 * (x[0] - u_nom[0]), 2 * (x[1] - u_nom[1]), 2 * penalty * x[2]])
    x0 = np.array([0.0, 0.0, max(0.0, float(np.max(g[:-6], initial=0.0))) + 10.0])
    res = minimize(
        fun, x0, jac=jac, method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda x: G @ x - g, "jac": lambda x: G}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    return res.x


@pytest.mark.parametrize("seed", range(20))
def test_enumeration_matches_slsqp(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 5))
    ang = rng.uniform(0, 2 * np.pi, n)
    A_c = np.column_stack([np.cos(ang), np.sin(ang)])
    b_c = rng.uniform(-2.0, 2.5, n)
    v = rng.normal(0, 2, 2)
    A_v, b_v = -2 * v, -0.5 * (25 - v @ v)
    u_nom = rng.uniform(-3, 3, 2)
    x_e = solve_enumeration(u_nom, A_c, b_c, A_v, b_v, 1.5, 1e4)
    x_s = solve_slsqp(u_nom, A_c, b_c, A_v, b_v, 1.5, 1e4)
    np.testing.assert_allclose(x_e, x_s, atol=1e-6)
