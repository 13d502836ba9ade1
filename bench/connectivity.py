"""Connectivity maintenance under a hard acoustic range: does the relay graph stay connected, and
do the ratios balance?

Runs Experiment 3 (``scenarios/paper_obstacles.toml``, inproc, the robust agent, relay on, a
``hard`` range ``--range`` m) with and without the link rows (``safety.link_range_m = --link``;
agent/safety.py, docs/design.md §4) for each ``--seed``, and prints per run: ccost_cv at the end,
CTime, violation ticks (AUV, obstacle), MAD, MOD, the mean frame, and from the recorded true
positions (every ``--every`` s) the share of samples at which the disk graph of radius
``--range`` is connected, the smallest algebraic connectivity lambda_2 of its 0/1 Laplacian
(0: split) and the longest edge of the final minimum spanning tree.

``--balanced`` instead asks whether a balanced configuration (ccost_cv <= 1e-2) exists with every
pair within ``--link`` m (so every spanning-tree link is, too), every pair >= d_safe + margin
apart, clear of the obstacles by as much and margin_m inside Q: SLSQP on the spread of the full-information ratios
(``agent.coverage.partition``), from ``--starts`` random compact starts around the region's
centre, numerical gradients; and at each configuration found, the spectrum of the linearised
nominal field (``bench.stiffness``) for both bisector forces. With ``--tree-of RUN_DIR`` the search starts from that run's last
positions instead and constrains only the edges of their minimum spanning tree (is there a
balanced configuration with the same tree near where the run stopped?).

Run: ``python -m bench.connectivity [--range M] [--link M] [--seed S ...] [--duration S]
[--set KEY=VALUE ...] [--out DIR]`` or ``python -m bench.connectivity --balanced [--link M]
[--starts K] [--tree-of RUN_DIR]``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from agent.cbf import spanning_tree

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper_obstacles.toml"


def graph_stats(p: np.ndarray, t: np.ndarray, range_m: float, every_s: float = 1.0) -> dict:
    """From true positions ``p`` (K, N, 2) at times ``t`` (K,): the share of samples (every
    ``every_s``) whose disk graph of radius ``range_m`` is connected, its least lambda_2 (the
    second-smallest eigenvalue of the 0/1 Laplacian) and the final minimum spanning tree's
    longest edge (m)."""
    n = p.shape[1]
    picks = np.unique(np.searchsorted(t, np.arange(t[0], t[-1] + 1e-9, every_s)).clip(0, len(t) - 1))
    lam = []
    for k in picks:
        P = p[k]
        D = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1)
        A = ((D <= range_m) & ~np.eye(n, dtype=bool)).astype(float)
        lam.append(np.linalg.eigvalsh(np.diag(A.sum(1)) - A)[1])
    lam = np.array(lam)
    P = p[-1]
    longest = max(float(np.linalg.norm(P[a] - P[b])) for a, b in map(tuple, spanning_tree(range(n), P)))
    return {"connected": float(np.mean(lam > 1e-9)), "lambda2_min": float(lam.min()), "tree_longest_m": longest}


def run_one(sets: list[str], out: Path, range_m: float) -> dict:
    from world.truth.loop import run_inproc
    from world.truth.recording import load_run
    from world.truth.scenario import load_scenario

    s = load_scenario(SCENARIO, ["agent.robust=true", "agent.relay=true", "faults.channel.range_model=hard",
                                 f"faults.channel.range_m={range_m:g}", "run.record_packets=false", *sets])
    r = run_inproc(s, out, progress=False)
    run = load_run(out)
    return {**{k: r[k] for k in ("ccost_cv", "ctime_s", "violations_auv", "violations_obstacle", "mad_m", "mod_m",
                                  "packet_bytes_mean", "info_age_max_s", "wall_s")},
            **graph_stats(run.p, run.t, range_m)}


def balanced(link_m: float, starts: int, seed: int, tree_of: Path | None = None) -> None:
    from scipy.optimize import minimize

    from agent import coverage
    from bench.stiffness import critical_gain, jacobian, spectral_radius
    from world.truth.scenario import load_scenario, vehicle_params
    from world.truth.sim import density_of

    s = load_scenario(SCENARIO)
    n = s.swarm.n
    radii = [vehicle_params(s, i).r_sense_m for i in range(n)]
    cap = np.array([vehicle_params(s, i).capability for i in range(n)])
    dens, dom = density_of(s), tuple(s.domain.bounds_m)
    obst = [(np.array(o.center_m), o.radius_m) for o in s.obstacles]
    near = s.safety.d_safe_m + s.safety.margin_m
    edge = s.safety.margin_m  # the boundary rows keep an AUV this far inside Q
    iu = np.triu_indices(n, 1)
    if tree_of is not None:
        from world.truth.recording import load_run
        last = load_run(tree_of).p[-1]
        iu = tuple(np.array(e) for e in zip(*sorted(tuple(sorted(e)) for e in spanning_tree(range(n), last))))

    def cv(x):
        w = coverage.partition(x.reshape(n, 2), radii, dens, dom, s.partition.mode).workloads / cap
        return float(np.std(w) / np.mean(w))

    def pairs(x):
        P = x.reshape(n, 2)
        return np.linalg.norm(P[:, None] - P[None, :], axis=-1)[iu]

    cons = [{"type": "ineq", "fun": lambda x: link_m - pairs(x)},
            {"type": "ineq", "fun": lambda x: (lambda P: np.linalg.norm(P[:, None] - P[None, :], axis=-1)[
                np.triu_indices(n, 1)])(x.reshape(n, 2)) - near},
            {"type": "ineq", "fun": lambda x: np.array([np.linalg.norm(x.reshape(n, 2) - c, axis=1) - r - near
                                                        for c, r in obst]).ravel()}]
    rng = np.random.default_rng(seed)
    centre = np.array([0.5 * (dom[0] + dom[2]), 0.5 * (dom[1] + dom[3])])
    best = None
    for k in range(starts if tree_of is None else 1):
        x0 = (centre + rng.uniform(-0.3 * link_m, 0.3 * link_m, (n, 2))).ravel() if tree_of is None else last.ravel()
        res = minimize(lambda x: cv(x) ** 2, x0, method="SLSQP", constraints=cons,
                       bounds=[(dom[0] + edge, dom[2] - edge), (dom[1] + edge, dom[3] - edge)] * n,
                       options={"maxiter": 300, "ftol": 1e-12, "eps": 1e-3})
        feas = all(np.all(c["fun"](res.x) >= -1e-6) for c in cons)
        P = res.x.reshape(n, 2)
        print(f"start {k}: ccost_cv {cv(x0):.2e} -> {cv(res.x):.2e}, feasible {feas}, longest constrained pair "
              f"{pairs(res.x).max():.1f} m, positions {np.round(P).astype(int).tolist()}")
        for bis in ("radial", "exact"):  # can the sampled PD loop hold it? (bench.stiffness)
            lam = s.agent.kp * np.linalg.eigvals(jacobian(s, P, bis, 0.05))
            print(f"    {bis}: k_p lambda real parts in [{lam.real.min():.3g}, {lam.real.max():.3g}] s^-2, "
                  f"spectral radius {max(spectral_radius(x, s.agent.kd, s.dt_s) for x in lam):.3f} "
                  f"(stable for real k_p lambda in [0, {critical_gain(s.agent.kd, s.dt_s):.1f}])")
        if feas and (best is None or cv(res.x) < best[0]):
            best = (cv(res.x), P)
    if best is not None:
        print(f"best feasible: ccost_cv {best[0]:.2e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--range", type=float, default=1000.0, help="hard acoustic range (m)")
    ap.add_argument("--link", type=float, default=950.0, help="safety.link_range_m of the runs with link rows (m)")
    ap.add_argument("--seed", type=int, nargs="+", default=[1])
    ap.add_argument("--duration", type=float, default=1500.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None, help="keep the run directories here")
    ap.add_argument("--no-off", action="store_true", help="only the runs with link rows")
    ap.add_argument("--balanced", action="store_true", help="search a balanced configuration within --link")
    ap.add_argument("--starts", type=int, default=6)
    ap.add_argument("--tree-of", type=Path, default=None, help="--balanced: from this run's last positions, its tree")
    a = ap.parse_args()
    if a.balanced:
        balanced(a.link, a.starts, a.seed[0], a.tree_of)
        return
    base = a.out or Path(tempfile.mkdtemp(prefix="connectivity-"))
    print("| seed | link_range_m | ccost_cv | CTime (s) | violations (AUV, obstacle) | MAD (m) | MOD (m) | bytes/packet "
          "| stalest info (s) | connected | min lambda_2 | final tree's longest edge (m) | wall (s) |")
    for seed in a.seed:
        for link in ([0.0] if not a.no_off else []) + [a.link]:
            name = f"s{seed}-link{link:g}"
            r = run_one([f"seed={seed}", f"duration_s={a.duration:g}", f"safety.link_range_m={link:g}", *a.set],
                        base / name, a.range)
            ct = "-" if r["ctime_s"] is None else f"{r['ctime_s']:.0f}"
            print(f"| {seed} | {link:g} | {r['ccost_cv']:.2e} | {ct} | {r['violations_auv']}, {r['violations_obstacle']} "
                  f"| {r['mad_m']:.1f} | {r['mod_m']:.1f} | {r['packet_bytes_mean']:.0f} | {r['info_age_max_s']:.1f} "
                  f"| {r['connected']:.3f} | {r['lambda2_min']:.3f} | {r['tree_longest_m']:.0f} | {r['wall_s']:.0f} |",
                  flush=True)


if __name__ == "__main__":
    main()
