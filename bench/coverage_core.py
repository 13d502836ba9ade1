"""Benchmark of agent.coverage.

Per-agent cost of cell + workload + gradient (``local_cell(...)`` then
``consensus_gradient(...)``, the calls a controller makes every tick) at the paper's N = 5
start, at N = 50 spread over the domain and at N = 200 spread over four times the area (the
same density: the per-agent cost must not grow with N), both partition modes, against the
paper's method (a 1 m grid) on the same workloads, all measured in this run. At N = 5 also:
unequal sensing radii (sensing mode, radii 300-900 m, the same positions; the ratio to the
equal-radii case is printed), obstacles excluded from the cells (both modes), and the numpy
reference of tests/agent/reference_coverage.py (the implementation before the numba kernel).
Run: ``python bench/coverage_core.py [--no-reference]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_HERE = Path(__file__).resolve().parent
if sys.path and Path(sys.path[0] or ".").resolve() == _HERE:
    # `python bench/coverage_core.py`: this file would shadow the `coverage` package (numba imports it)
    sys.path[0] = str(_HERE.parent)
else:
    sys.path.insert(0, str(_HERE.parent))  # from anywhere

from agent.consensus import consensus_gradient  # noqa: E402
from agent.coverage import GaussianMixture, local_cell, partition  # noqa: E402

DOMAIN = (0.0, 0.0, 5000.0, 5000.0)
E_TABLE1 = np.array([1.0, 1.5, 2.0, 2.5, 3.0])
UNEQUAL_RADII = np.array([300.0, 450.0, 600.0, 750.0, 900.0])
OBSTACLES = (((2500.0, 2800.0), 100.0), ((2250.0, 2300.0), 80.0), ((2750.0, 2350.0), 120.0))


@dataclass(frozen=True)
class BenchConfig:
    seed: int = 2026
    repeats: int = 300  # timed rounds over all agents (N = 5); N = 50 uses repeats // 10
    grid_m: float = 1.0
    grid_runs: int = 1
    reference: bool = True  # also time the numpy reference (tests/agent/reference_coverage.py)


def paper_start(rng):
    """N = 5 uniformly within +-300 m of (2500, 2500), r = 600 m (Sec. 5)."""
    return 2500.0 + rng.uniform(-300.0, 300.0, (5, 2)), np.full(5, 600.0)


def spread(rng, n=50):
    return rng.uniform(0.0, 5000.0, (n, 2)), np.full(n, 600.0)


def time_per_agent(pos, rad, phi, mode, repeats, c, domain=DOMAIN, obstacles=(), reference=False):
    """(median, 10th percentile) wall time (us) of one agent's local_cell + consensus_gradient
    over repeats x agents; the percentile is less sensitive to other load on the machine.
    ``reference``: the numpy reference cell (tests/agent/reference_coverage.py) instead."""
    n = len(pos)
    E = np.resize(E_TABLE1, n)
    R = partition(pos, rad, phi, domain, mode, obstacles=obstacles).workloads / E
    others = [np.delete(np.arange(n), i) for i in range(n)]
    args = [(pos[i], rad[i], pos[o], rad[o], R[i], R[o]) for i, o in enumerate(others)]
    cell_fn = local_cell
    if reference:
        from tests.agent.reference_coverage import reference_cell as cell_fn
    samples = []
    clock = time.perf_counter
    for _ in range(repeats):
        for p, r, pn, rn, ri, ro in args:
            t0 = clock()
            cell = cell_fn(p, r, pn, rn, phi, domain, mode, obstacles=obstacles)
            consensus_gradient(cell, ri, ro, c, bisector="exact")
            samples.append(clock() - t0)
    return float(np.median(samples) * 1e6), float(np.percentile(samples, 10) * 1e6)


def mean_neighbours(pos, rad, phi, mode, domain=DOMAIN):
    """Mean number of neighbours sharing a moving boundary piece with an agent's cell."""
    return float(np.mean([len(c) for c in partition(pos, rad, phi, domain, mode).neighbours]))


def grid_workloads(pos, rad, phi, mode, h=1.0):
    """The paper's method: phi summed over h x h cells owned by their centre's agent (m^2)."""
    n = len(pos)
    T = np.zeros(n)
    if mode == "sensing":
        lo = np.floor(np.maximum((pos - rad[:, None]).min(0), 0.0) / h) * h
        hi = np.minimum((pos + rad[:, None]).max(0), 5000.0)
    else:
        lo, hi = np.array([0.0, 0.0]), np.array([5000.0, 5000.0])
    xs = np.arange(lo[0] + h / 2, hi[0], h)
    ys = np.arange(lo[1] + h / 2, hi[1], h)
    rows = max(1, int(2_000_000 // len(xs)))
    for k in range(0, len(ys), rows):
        X, Y = np.meshgrid(xs, ys[k : k + rows])
        q = np.stack([X.ravel(), Y.ravel()], 1)
        d2 = (q[:, 0, None] - pos[:, 0]) ** 2 + (q[:, 1, None] - pos[:, 1]) ** 2
        if mode == "sensing":
            d2 = np.where(d2 <= rad**2, d2, np.inf)
        own = np.argmin(d2, 1)
        ok = np.isfinite(d2[np.arange(len(q)), own])
        T += np.bincount(own[ok], phi(q[ok]), minlength=n) * h * h
    return T


def main(config: BenchConfig) -> dict:
    phi = GaussianMixture.paper()
    rng = np.random.default_rng(config.seed)
    pos5, rad5 = paper_start(rng)
    pos50, rad50 = spread(rng)
    rng_big = np.random.default_rng(config.seed + 1)
    c = phi.total_mass(DOMAIN) / E_TABLE1.sum()
    out = {}
    print(f"agent.coverage benchmark (seed {config.seed}); per-agent median of local_cell + consensus_gradient")
    for mode in ("full", "sensing"):
        t5, t5_p10 = time_per_agent(pos5, rad5, phi, mode, config.repeats, c)
        if config.reference:
            r5, r5_p10 = time_per_agent(pos5, rad5, phi, mode, config.repeats, c, reference=True)
        t50, t50_p10 = time_per_agent(pos50, rad50, phi, mode, max(3, config.repeats // 10), c)
        # flat in N: 4x the agents on 4x the area (same density) costs the same per agent
        big = (0.0, 0.0, 10000.0, 10000.0)
        pos200 = rng_big.uniform(0.0, 10000.0, (200, 2))
        rad200 = np.full(200, 600.0)
        t200, t200_p10 = time_per_agent(pos200, rad200, phi, mode, max(2, config.repeats // 40), c, big)
        nb = (mean_neighbours(pos5, rad5, phi, mode), mean_neighbours(pos50, rad50, phi, mode),
              mean_neighbours(pos200, rad200, phi, mode, big))
        exact = partition(pos5, rad5, phi, DOMAIN, mode).workloads
        tg = []
        for _ in range(config.grid_runs):
            t0 = time.perf_counter()
            grid = grid_workloads(pos5, rad5, phi, mode, config.grid_m)
            tg.append(time.perf_counter() - t0)
        tgrid = min(tg) / len(pos5) * 1e6
        err = float(np.max(np.abs(grid / exact - 1.0)))
        out[mode] = dict(
            n5_us=t5, n5_p10_us=t5_p10, n50_us=t50, n50_p10_us=t50_p10, n200_us=t200, n200_p10_us=t200_p10,
            neighbours=nb, grid_us=tgrid, grid_err=err, speedup=tgrid / t5
        )
        ref = ""
        if config.reference:
            out[mode].update(n5_numpy_us=r5, n5_numpy_p10_us=r5_p10)
            ref = f"(numpy reference {r5:6.1f}, p10 {r5_p10:5.1f}: x{r5 / t5:.1f})   "
        print(
            f"  {mode:8s} N=5: {t5:6.1f} us/agent (p10 {t5_p10:5.1f}) {ref}N=50: {t50:6.1f} us/agent (p10 {t50_p10:5.1f})   "
            f"N=200 on 4x the area: {t200:6.1f} us/agent (p10 {t200_p10:5.1f})   "
            f"mean cell neighbours {nb[0]:.1f} / {nb[1]:.1f} / {nb[2]:.1f}   "
            f"{config.grid_m:g} m grid: {tgrid / 1e3:8.1f} ms/agent (max rel. error {err:.1e})   "
            f"speed-up x{tgrid / t5:,.0f}"
        )
    # N = 5, the same positions: unequal radii (sensing mode) and obstacles excluded from the cells
    eq, _ = time_per_agent(pos5, rad5, phi, "sensing", config.repeats, c)
    un, un_p10 = time_per_agent(pos5, UNEQUAL_RADII, phi, "sensing", config.repeats, c)
    out["unequal_radii"] = dict(n5_us=un, n5_p10_us=un_p10, equal_n5_us=eq, ratio=un / eq)
    print(f"  sensing  N=5, radii {UNEQUAL_RADII.tolist()} m: {un:6.1f} us/agent (p10 {un_p10:5.1f}); "
          f"equal radii (600 m) in the same run {eq:6.1f} us/agent: ratio x{un / eq:.2f}")
    for mode in ("full", "sensing"):
        t0, _ = time_per_agent(pos5, rad5, phi, mode, config.repeats, c)
        to, to_p10 = time_per_agent(pos5, rad5, phi, mode, config.repeats, c, obstacles=OBSTACLES)
        out[f"obstacles_{mode}"] = dict(n5_us=to, n5_p10_us=to_p10, no_obstacles_n5_us=t0, ratio=to / t0)
        print(f"  {mode:8s} N=5, {len(OBSTACLES)} obstacles excluded from the cells: {to:6.1f} us/agent "
              f"(p10 {to_p10:5.1f}); without, in the same run {t0:6.1f} us/agent: ratio x{to / t0:.2f}")
    return out


def _parse(argv=None) -> BenchConfig:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=BenchConfig.seed)
    ap.add_argument("--repeats", type=int, default=BenchConfig.repeats)
    ap.add_argument("--grid-m", type=float, default=BenchConfig.grid_m)
    ap.add_argument("--grid-runs", type=int, default=BenchConfig.grid_runs)
    ap.add_argument("--no-reference", dest="reference", action="store_false",
                    help="do not time the numpy reference")
    a = ap.parse_args(argv)
    return BenchConfig(seed=a.seed, repeats=a.repeats, grid_m=a.grid_m, grid_runs=a.grid_runs,
                       reference=a.reference)


if __name__ == "__main__":
    main(_parse())
