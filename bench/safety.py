"""Benchmark: safety QP (Eq. 50) per call, persistent OSQP filter vs generic paths.

States: the paper's start configuration (5 AUVs uniformly within ±300 m of (2500, 2500),
random headings at up to v_max, obstacles at (2500, 3300) r 300, (1800, 1900) r 250,
(3200, 1900) r 250), nominal commands uniform in [-2, 2]^2 m/s^2 so that some calls are
constrained. Measured in one run, on the same rows:

* ``filter``: ``SafetyFilter.filter`` (active sets, rows, update + solve), the whole call;
* ``filter QP``: its ``solve_time_s`` (update + solve only);
* ``fresh OSQP``: a new OSQP problem set up and solved per call (same rows, same settings);
* ``SLSQP``: ``scipy.optimize.minimize(method="SLSQP")`` per call.

Run: ``python -m bench.safety [--samples N] [--seed S]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.optimize import minimize

from agent.params import SafetyParams, VehicleParams
from agent.safety import OSQP_SETTINGS, SafetyFilter

OBSTACLES = [("A", (2500.0, 3300.0), 300.0), ("B", (1800.0, 1900.0), 250.0), ("C", (3200.0, 1900.0), 250.0)]


def states(rng, samples, n_auv=5):
    vp = VehicleParams()
    out = []
    for _ in range(samples):
        P = 2500.0 + rng.uniform(-300, 300, (n_auv, 2))
        ang = rng.uniform(0, 2 * np.pi, n_auv)
        V = rng.uniform(0, vp.v_max_mps, n_auv)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
        i = int(rng.integers(n_auv))
        nb = [(j, P[j], V[j]) for j in range(n_auv) if j != i]
        out.append((rng.uniform(-2, 2, 2), P[i], V[i], nb))
    return out


def rows_of(res, u_max):
    n = len(res.rows.b)
    G = np.zeros((n + 4, 3))
    G[:n, :2], G[:n, 2] = res.rows.A, 1.0
    G[n, :2] = res.velocity.A[0]
    G[n + 1, 0] = G[n + 2, 1] = G[n + 3, 2] = 1.0
    l = np.concatenate([res.rows.b, res.velocity.b, [-u_max, -u_max, 0.0]])
    u = np.concatenate([np.full(n + 1, np.inf), [u_max, u_max, np.inf]])
    return G, l, u


def fresh_osqp(u_nom, G, l, u, penalty):
    s = osqp.OSQP()
    s.setup(sp.csc_matrix(np.diag([2.0, 2.0, 2.0 * penalty])), np.r_[-2 * u_nom, 0.0], sp.csc_matrix(G), l, u, **OSQP_SETTINGS)
    return s.solve(raise_error=False).x


def slsqp(u_nom, G, l, u, penalty):
    fin = np.isfinite(u)
    Gi = np.vstack([G, -G[fin]])
    gi = np.concatenate([l, -u[fin]])
    return minimize(
        lambda x: (x[0] - u_nom[0]) ** 2 + (x[1] - u_nom[1]) ** 2 + penalty * x[2] ** 2,
        np.zeros(3) + [0, 0, 1.0],
        jac=lambda x: np.array([2 * (x[0] - u_nom[0]), 2 * (x[1] - u_nom[1]), 2 * penalty * x[2]]),
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda x: Gi @ x - gi, "jac": lambda x: Gi}],
        options={"ftol": 1e-12, "maxiter": 200},
    ).x


def run(samples: int, seed: int) -> dict:
    vp, spar = VehicleParams(), SafetyParams()
    rng = np.random.default_rng(seed)
    f = SafetyFilter(vp, spar)
    data = states(rng, samples)
    t_call, t_qp, t_qp_constrained, t_fresh, t_slsqp, err = [], [], [], [], [], []
    for u_nom, p, v, nb in data:
        t0 = time.perf_counter()
        res = f.filter(u_nom, p, v, nb, OBSTACLES)
        t_call.append(time.perf_counter() - t0)
        t_qp.append(res.solve_time_s)
        if res.iterations == 0:
            continue  # nominal feasible: the generic paths would be unfair to compare
        t_qp_constrained.append(res.solve_time_s)
        G, l, u = rows_of(res, vp.u_max_mps2)
        t0 = time.perf_counter()
        xf = fresh_osqp(u_nom, G, l, u, spar.slack_penalty)
        t_fresh.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        xs = slsqp(u_nom, G, l, u, spar.slack_penalty)
        t_slsqp.append(time.perf_counter() - t0)
        err.append(float(np.abs(xs[:2] - res.u).max()))
    med = lambda xs: statistics.median(xs) * 1e6 if xs else float("nan")
    return {
        "samples": samples,
        "constrained": len(t_qp_constrained),
        "filter_call_us": med(t_call),
        "filter_qp_us": med(t_qp),
        "filter_qp_constrained_us": med(t_qp_constrained),
        "fresh_osqp_us": med(t_fresh),
        "slsqp_us": med(t_slsqp),
        "max_abs_diff_vs_slsqp": max(err) if err else float("nan"),
        "fallbacks": f.fallbacks,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    r = run(ap.parse_args(argv).samples, ap.parse_args(argv).seed)
    print(f"samples {r['samples']}, constrained (OSQP called) {r['constrained']}, fallbacks {r['fallbacks']}")
    print(f"filter whole call (median)            {r['filter_call_us']:8.1f} us")
    print(f"filter update+solve (median, all)     {r['filter_qp_us']:8.1f} us")
    print(f"filter update+solve (median, constr.) {r['filter_qp_constrained_us']:8.1f} us")
    print(f"fresh OSQP setup+solve (median)       {r['fresh_osqp_us']:8.1f} us  ratio {r['fresh_osqp_us'] / r['filter_qp_constrained_us']:.1f}x")
    print(f"scipy SLSQP (median)                  {r['slsqp_us']:8.1f} us  ratio {r['slsqp_us'] / r['filter_qp_constrained_us']:.1f}x")
    print(f"max |u_filter - u_SLSQP|              {r['max_abs_diff_vs_slsqp']:.1e} m/s^2")


if __name__ == "__main__":
    main()
