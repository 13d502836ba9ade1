"""Benchmark: the safety QP (Eq. 50) per call, the filter's solver (DAQP) against OSQP and SLSQP.

States: the paper's start configuration (5 AUVs uniformly within ±300 m of (2500, 2500),
random headings at up to v_max, obstacles at (2500, 3300) r 300, (1800, 1900) r 250,
(3200, 1900) r 250), nominal commands uniform in [-2, 2]^2 m/s^2 so that most calls are
constrained. Measured in one run, on the same rows (those of ``SafetyFilter.filter``'s result):

* ``filter``: ``SafetyFilter.filter`` (parsing, active sets, rows, QP), the whole call;
* ``solve_qp``: the filter's solver alone (``agent.qp.SlackQP.solve``, DAQP);
* ``OSQP persistent``: one OSQP problem set up once with a fixed sparsity pattern
  (``MAX_ROWS`` collision slots, unused ones with zero coefficients and ``l = -inf``), updated
  per call through its public API (``update(q=, l=, Ax=)``, ``solve``), warm-started,
  ``OSQP_SETTINGS`` (eps 1e-4, polished), the solver's third variable σ = sqrt(p) δ;
* ``OSQP fresh``: a new OSQP problem set up and solved per call (same settings);
* ``SLSQP``: ``scipy.optimize.minimize(method="SLSQP")`` per call.

Accuracy: the largest distance of each solver's (u, δ) from the filter's (exact: checked against
active-set enumeration in tests/agent/test_qp.py), and OSQP's status counts (answers other
than "solved" would need the braking fallback).

Run: ``python -m bench.safety [--samples N] [--seed S]``.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.optimize import minimize

from agent.params import SafetyParams, VehicleParams
from agent.qp import SlackQP
from agent.safety import SafetyFilter

OBSTACLES = [("A", (2500.0, 3300.0), 300.0), ("B", (1800.0, 1900.0), 250.0), ("C", (3200.0, 1900.0), 250.0)]
OSQP_SETTINGS = dict(verbose=False, eps_abs=1.0e-4, eps_rel=1.0e-4, polishing=True, polish_refine_iter=3,
                     warm_starting=True, max_iter=4000)
MAX_ROWS = 24  # collision slots of the persistent OSQP problem (max_neighbour_rows + max_obstacle_rows)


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
    """All rows of Eq. 50 for ``res`` as ``l <= G x <= u``, x = (u_x, u_y, δ)."""
    r = res.rows
    n = len(r.b)
    G = np.zeros((n + 4, 3))
    G[:n, :2], G[:n, 2] = r.A, r.w
    G[n, :2] = res.velocity.A[0]
    G[n + 1, 0] = G[n + 2, 1] = G[n + 3, 2] = 1.0
    lo = np.concatenate([r.b, res.velocity.b, [-u_max, -u_max, 0.0]])
    hi = np.concatenate([np.full(n + 1, np.inf), [u_max, u_max, np.inf]])
    return G, lo, hi


def qp_rows(G, lo):
    """The rows in ``SlackQP.solve``'s format (the box and δ >= 0 are its bounds)."""
    return [(*map(float, G[i]), float(lo[i])) for i in range(len(G) - 3)]


class PersistentOSQP:
    """Eq. 50 on one OSQP problem with a fixed pattern, updated through the public API."""

    def __init__(self, penalty: float, u_max: float):
        m = MAX_ROWS
        self.r_p = np.sqrt(penalty)
        self.m = m
        # rows: m collision slots, velocity, box x, box y, σ >= 0; A dense (fixed pattern, zeros kept)
        self.A = np.zeros((m + 4, 3))
        self.A[:m] = (np.sqrt(0.5), np.sqrt(0.5), 1.0 / self.r_p)
        self.A[m, :2] = np.sqrt(0.5)
        self.A[m + 1, 0] = self.A[m + 2, 1] = self.A[m + 3, 2] = 1.0
        inf = osqp.constant("OSQP_INFTY")
        self.inf = inf
        self.lo = np.r_[np.full(m + 1, -inf), -u_max, -u_max, 0.0]
        hi = np.r_[np.full(m + 1, inf), u_max, u_max, inf]
        self.solver = osqp.OSQP()
        k = m + 4  # every entry stored (CSC, column-major), so Ax = A.T.ravel() keeps the pattern
        pattern = (np.tile(np.arange(k), 3), np.arange(0, 3 * k + 1, k))
        self.solver.setup(sp.csc_matrix(2.0 * np.eye(3)), np.zeros(3),
                          sp.csc_matrix((self.A.T.ravel(), *pattern), shape=(k, 3)), self.lo, hi, **OSQP_SETTINGS)
        self.A[:] = 0.0
        self.A[m + 1, 0] = self.A[m + 2, 1] = self.A[m + 3, 2] = 1.0

    def solve(self, u_nom, G, lo):
        n, m = len(G) - 4, self.m
        A, l = self.A, self.lo
        A[:m] = 0.0
        l[:m] = -self.inf
        A[:n, :2], A[:n, 2], l[:n] = G[:n, :2], G[:n, 2] / self.r_p, lo[:n]
        nv = np.linalg.norm(G[n, :2])  # the velocity row as a unit normal
        A[m, :2], l[m] = (G[n, :2] / nv, lo[n] / nv) if nv > 0 else (0.0, lo[n])
        self.solver.update(q=np.r_[-2.0 * np.asarray(u_nom), 0.0], l=l, Ax=A.T.ravel())
        res = self.solver.solve(raise_error=False)
        x = None if res.x is None else np.r_[res.x[:2], res.x[2] / self.r_p]
        return x, str(res.info.status)


def fresh_osqp(u_nom, G, lo, hi, penalty):
    s = osqp.OSQP()
    r_p = np.sqrt(penalty)
    Gs = G.copy()
    Gs[:, 2] /= r_p
    s.setup(sp.csc_matrix(2.0 * np.eye(3)), np.r_[-2.0 * np.asarray(u_nom), 0.0], sp.csc_matrix(Gs), lo, hi,
            **OSQP_SETTINGS)
    x = s.solve(raise_error=False).x
    return None if x is None else np.r_[x[:2], x[2] / r_p]


def slsqp(u_nom, G, lo, hi, penalty):
    fin = np.isfinite(hi)
    Gi = np.vstack([G, -G[fin]])
    gi = np.concatenate([lo, -hi[fin]])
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
    u_max, pen = vp.u_max_mps2, spar.slack_penalty
    rng = np.random.default_rng(seed)
    f = SafetyFilter(vp, spar)
    qp = SlackQP(pen, u_max)
    persistent = PersistentOSQP(pen, u_max)
    t = collections.defaultdict(list)
    err = collections.defaultdict(list)
    status = collections.Counter()
    for u_nom, p, v, nb in states(rng, samples):
        t0 = time.perf_counter()
        res = f.filter(u_nom, p, v, nb, OBSTACLES)
        t["filter"].append(time.perf_counter() - t0)
        if res.solver_status == "nominal feasible":
            continue  # the generic paths would be unfair to compare
        exact = np.r_[res.u, res.slack]
        G, lo, hi = rows_of(res, u_max)
        rows = qp_rows(G, lo)
        t0 = time.perf_counter()
        x = qp.solve(u_nom[0], u_nom[1], rows).x
        t["solve_qp"].append(time.perf_counter() - t0)
        err["solve_qp"].append(float(np.abs(np.asarray(x) - exact).max()))
        t0 = time.perf_counter()
        x, st = persistent.solve(u_nom, G, lo)
        t["osqp_persistent"].append(time.perf_counter() - t0)
        status[st] += 1
        if x is not None and st == "solved":
            err["osqp_persistent"].append(float(np.abs(x - exact).max()))
        t0 = time.perf_counter()
        x = fresh_osqp(u_nom, G, lo, hi, pen)
        t["osqp_fresh"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        x = slsqp(u_nom, G, lo, hi, pen)
        t["slsqp"].append(time.perf_counter() - t0)
        err["slsqp"].append(float(np.abs(x - exact).max()))
    return {"samples": samples, "constrained": len(t["solve_qp"]), "fallbacks": f.fallbacks,
            "us": {k: statistics.median(v) * 1e6 for k, v in t.items()},
            "err_max": {k: max(v) for k, v in err.items() if v},
            "err_median": {k: statistics.median(v) for k, v in err.items() if v},
            "osqp_status": dict(status)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    r = run(a.samples, a.seed)
    print(f"samples {r['samples']}, constrained {r['constrained']}, filter fallbacks {r['fallbacks']}; "
          f"OSQP persistent statuses {r['osqp_status']}")
    print("| path | median (us) | ratio to solve_qp | max |x - exact| | median |x - exact| |")
    print("|---|---:|---:|---:|---:|")
    for k, label in (("filter", "SafetyFilter.filter, whole call (all samples)"), ("solve_qp", "SlackQP.solve (DAQP)"),
                     ("osqp_persistent", "OSQP persistent, public update + solve"),
                     ("osqp_fresh", "OSQP fresh setup + solve"), ("slsqp", "scipy SLSQP")):
        e, em = r["err_max"].get(k), r["err_median"].get(k)
        print(f"| {label} | {r['us'][k]:.1f} | {r['us'][k] / r['us']['solve_qp']:.1f}x | "
              f"{'-' if e is None else f'{e:.1e}'} | {'-' if em is None else f'{em:.1e}'} |")


if __name__ == "__main__":
    main()
