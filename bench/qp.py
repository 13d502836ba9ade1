"""Benchmark: the QP of Eq. 50 per solve, DAQP (agent/qp.py) against the hand-written exact
active-set solver (tests/agent/reference_qp.py, the baseline), on the same instances in one run.

Instances, drawn with ``--seed``:

* ``random R``: ``--samples`` random feasible QPs of Eq. 50's form with R = 8, 16 and 32 collision
  rows: unit normals A at uniform angles, b uniform in [-cap, cap] (cap = u_max ||A||_1, the
  filter's clip), the slack weight 1 or ``static_slack_weight`` (0.01) at even odds, and the
  hard velocity row (``velocity_row``) of a velocity uniform in the disc of radius v_max; the
  nominal uniform in [-2, 2]^2 m/s^2. Every such QP is feasible (the slack takes any collision
  row, the velocity row's demand is capped inside the box).
* ``paper``: the constrained QPs of ``bench.safety``'s states (the paper's start, 5 AUVs, three
  obstacles), the rows of ``SafetyFilter.filter``'s result.

For each solver: the median, p99 and max wall time of a solve (``time.perf_counter`` around the
call, the rows in each solver's own format built before), its failures (no optimum), and the
largest difference between the two optima, max |x_daqp - x_ref| over (u_x, u_y, δ). The ratio is
daqp / reference.

Run: ``python -m bench.qp [--samples 400] [--seed 1] [--paper-samples 2000] [--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from tests.agent.reference_cbf import velocity_row
from agent.params import SafetyParams, VehicleParams
from agent.qp import SlackQP
from agent.safety import SafetyFilter
from bench.safety import OBSTACLES, states
from tests.agent.reference_qp import eq50_rows, solve_qp as reference_solve

SIZES = (8, 16, 32)


def random_instances(rng, n_rows: int, samples: int, vp: VehicleParams, sp: SafetyParams):
    u_max = vp.u_max_mps2
    for _ in range(samples):
        ang = rng.uniform(0.0, 2.0 * np.pi, n_rows)
        A = np.column_stack([np.cos(ang), np.sin(ang)])
        cap = u_max * np.abs(A).sum(axis=1)
        b = rng.uniform(-cap, cap)
        w = np.where(rng.random(n_rows) < 0.5, 1.0, sp.static_slack_weight)
        r, th = vp.v_max_mps * math.sqrt(rng.random()), rng.uniform(0.0, 2.0 * np.pi)
        vel = velocity_row((r * math.cos(th), r * math.sin(th)), v_max=vp.v_max_mps, u_max=u_max,
                           lambda3=sp.lambda3, dt=sp.dt_s)
        rows = [(float(a[0]), float(a[1]), float(wk), float(bk)) for a, wk, bk in zip(A, w, b)]
        rows.append((float(vel.A[0, 0]), float(vel.A[0, 1]), 0.0, float(vel.b[0])))
        yield tuple(rng.uniform(-2.0, 2.0, 2).tolist()), rows


def paper_instances(rng, samples: int, vp: VehicleParams, sp: SafetyParams):
    f = SafetyFilter(vp, sp)
    for u_nom, p, v, nb in states(rng, samples):
        res = f.filter(u_nom, p, v, nb, OBSTACLES)
        if res.solver_status == "nominal feasible":
            continue
        vel = res.velocity_row
        yield tuple(u_nom.tolist()), [r[:4] for r in res.qp_rows] + [(vel[0], vel[1], 0.0, vel[2])]


def compare(instances, qp: SlackQP) -> dict:
    t_new, t_ref, diff = [], [], 0.0
    fail_new = fail_ref = 0
    for (ux, uy), rows in instances:
        ref_rows = eq50_rows(rows, qp.u_max)
        t0 = time.perf_counter()
        x_ref = reference_solve(ux, uy, qp.penalty, ref_rows)[0]
        t1 = time.perf_counter()
        x_new = qp.solve(ux, uy, rows).x
        t2 = time.perf_counter()
        t_ref.append(t1 - t0)
        t_new.append(t2 - t1)
        fail_ref += x_ref is None
        fail_new += x_new is None
        if x_ref is not None and x_new is not None:
            diff = max(diff, max(abs(a - b) for a, b in zip(x_new, x_ref)))
    out = {"n": len(t_new), "max_abs_diff": diff}
    for name, t, fails in (("daqp", t_new, fail_new), ("reference", t_ref, fail_ref)):
        us = np.asarray(t) * 1e6
        out[name] = {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
                     "max_us": float(us.max()), "failures": int(fails)}
    out["ratio_median"] = out["daqp"]["median_us"] / out["reference"]["median_us"]
    out["ratio_p99"] = out["daqp"]["p99_us"] / out["reference"]["p99_us"]
    return out


def run(samples: int, seed: int, paper_samples: int) -> dict:
    vp, sp = VehicleParams(), SafetyParams(dt_s=0.1)
    qp = SlackQP(sp.slack_penalty, vp.u_max_mps2)
    figures = {}
    for k, n_rows in enumerate(SIZES):
        rng = np.random.default_rng([seed, k])
        figures[f"random_{n_rows}"] = compare(random_instances(rng, n_rows, samples, vp, sp), qp)
    figures["paper"] = compare(paper_instances(np.random.default_rng(seed), paper_samples, vp, sp), qp)
    return figures


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=400, help="random instances per size (default 400)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--paper-samples", type=int, default=2000, help="paper states drawn (default 2000)")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures as JSON")
    a = ap.parse_args(argv)
    figures = run(a.samples, a.seed, a.paper_samples)
    print("| instances | n | solver | median (us) | p99 (us) | max (us) | failures | ratio median, p99 | "
          "max |x_daqp - x_ref| |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for key, r in figures.items():
        label = key.replace("random_", "random, ") + (" rows" if key.startswith("random") else " start states")
        for name in ("reference", "daqp"):
            s = r[name]
            ratio = f"{r['ratio_median']:.3f}x, {r['ratio_p99']:.3f}x" if name == "daqp" else "1"
            print(f"| {label} | {r['n']} | {name} | {s['median_us']:.1f} | {s['p99_us']:.1f} | {s['max_us']:.1f} | "
                  f"{s['failures']} | {ratio} | {r['max_abs_diff']:.1e} |")
    if a.json is not None:
        a.json.write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
