"""How stiff is the consensus mode, and is the paper's sampled PD law stable on it?

For a configuration P (N, 2) the full-information nominal field is
g_i(P) = grad_{p_i} J (Eq. 37, in the controller's workload unit, ``agent.consensus``), and the
nominal law is u = -k_p g(P) - k_d v (Eq. 38). Linearised about P, each eigenvalue lambda of
k_p dg/dP is one mode x'' = -lambda x - k_d x'. With the zero-order hold of Delta t, one mode
evolves by [[1, dt], [0, 1]] - [dt^2/2, dt]^T [lambda, k_d]; the loop is stable iff that
matrix's spectral radius is below 1 (1 exactly for the zero modes along a balanced set). Away
from an equilibrium the linearisation only says how stiff the field is there. This script prints, for the ``exact`` and ``radial``
bisector forces (agent/consensus.py), the largest |k_p lambda| (s^-2) and the worst spectral
radius, at the scenario's start and at the last recorded positions of any run directories
given, next to the largest real k_p lambda the sampled loop tolerates (same run, same dt, k_d).

The Jacobian is taken by central differences (``--step`` m) of the exact partition of
``agent.coverage``; the ratios R_k follow the positions (they are functions of P).

``--modes`` prints instead the modes about a balanced state (README "Larger swarms"): there g
vanishes for every geometry, so dg/dP = (dg/dR)(dR/dP), dR/dP by central differences of the
exact workloads and dg/dR read through ``consensus_gradient`` (linear in the ratios), for each
reading of ``agent.bisector_force`` and for the capped one with ``agent.stiffness_cap``
(``--cap``). A real k_p mu < 0 is a mode that diverges whatever the gains; near, not at, a
balanced state (a recording's ccost_cv of 1e-2) it is the linearisation about the nearest one.
``--at T`` takes the runs' positions at T s instead of their last.

Run: ``python -m bench.stiffness [SCENARIO] [--run RUN_DIR ...] [--at T] [--modes [--cap S]]
[--set KEY=VALUE ...]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from agent import coverage
from agent.consensus import consensus_gradient, stiffness
from agent.params import BISECTOR_FORCES
from world.truth.scenario import initial_state, load_scenario, target_ratio, vehicle_params
from world.truth.sim import _obstacles, density_of

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper_obstacles.toml"


def nominal_field(s, pos: np.ndarray, bisector: str) -> np.ndarray:
    """g(P) (N, 2): every agent's grad_{p_i} J with full information (Eq. 37)."""
    n = s.swarm.n
    radii = np.array([vehicle_params(s, i).r_sense_m for i in range(n)])
    cap = np.array([vehicle_params(s, i).capability for i in range(n)])
    unit = s.agent.workload_unit_m2
    excl = () if s.partition.obstacles_in_workload else tuple((o.center, o.radius_m) for o in _obstacles(s))
    part = coverage.partition(pos, radii, density_of(s), tuple(s.domain.bounds_m), s.partition.mode,
                              obstacles=excl)
    ratio = part.workloads / unit / cap
    c = target_ratio(s)
    g = np.empty((n, 2))
    for i in range(n):
        o = list(part.others[i])
        g[i] = np.array(consensus_gradient(part.cells[i], ratio[i], ratio[o], c, bisector=bisector)) / unit
    return g


def jacobian(s, pos: np.ndarray, bisector: str, step: float) -> np.ndarray:
    """d g / d P (2N, 2N) by central differences."""
    n = len(pos)
    J = np.empty((2 * n, 2 * n))
    for a in range(2 * n):
        dp = np.zeros(2 * n)
        dp[a] = step
        plus = nominal_field(s, pos + dp.reshape(n, 2), bisector).ravel()
        minus = nominal_field(s, pos - dp.reshape(n, 2), bisector).ravel()
        J[:, a] = (plus - minus) / (2.0 * step)
    return J


def spectral_radius(lam: complex, kd: float, dt: float) -> float:
    """Spectral radius of one sampled PD mode x'' = -lam x - kd x' under a ZOH of dt."""
    m = np.array([[1.0 - 0.5 * dt * dt * lam, dt - 0.5 * dt * dt * kd],
                  [-dt * lam, 1.0 - dt * kd]], dtype=complex)
    return float(np.max(np.abs(np.linalg.eigvals(m))))


def critical_gain(kd: float, dt: float) -> float:
    """Largest real k_p lambda (s^-2) for which the sampled mode is stable (bisection)."""
    lo, hi = 0.0, 1.0
    while spectral_radius(hi, kd, dt) < 1.0:
        hi *= 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if spectral_radius(mid, kd, dt) < 1.0 else (lo, mid)
    return lo


def analyse(s, pos: np.ndarray, step: float) -> dict:
    kp, kd, dt = s.agent.kp, s.agent.kd, s.dt_s
    out = {}
    for bis in ("exact", "radial"):
        lam = kp * np.linalg.eigvals(jacobian(s, pos, bis, step))
        out[bis] = (float(np.max(np.abs(lam))), max(spectral_radius(x, kd, dt) for x in lam))
    return out


def equilibrium_modes(s, pos: np.ndarray, bisector: str, cap: float = 0.0, h: float = 0.05) -> np.ndarray:
    """k_p mu (s^-2): the eigenvalues of k_p dg/dP about a balanced state (module docstring),
    each agent's rows scaled by min(1, cap / its stiffness) when ``cap`` > 0
    (``agent.stiffness_cap``, ``agent.consensus.stiffness``)."""
    n = len(pos)
    radii = np.array([vehicle_params(s, i).r_sense_m for i in range(n)])
    cap_e = np.array([vehicle_params(s, i).capability for i in range(n)])
    unit, kp = s.agent.workload_unit_m2, s.agent.kp
    excl = () if s.partition.obstacles_in_workload else tuple((o.center, o.radius_m) for o in _obstacles(s))
    args = (radii, density_of(s), tuple(s.domain.bounds_m), s.partition.mode)

    def ratios(p):
        return coverage.partition(p, *args, obstacles=excl).workloads / unit / cap_e

    G = np.empty((n, 2 * n))
    for a in range(2 * n):
        d = np.zeros(2 * n)
        d[a] = h
        G[:, a] = (ratios(pos + d.reshape(n, 2)) - ratios(pos - d.reshape(n, 2))) / (2.0 * h)
    part = coverage.partition(pos, *args, obstacles=excl)
    D = np.zeros((2 * n, n))
    for i in range(n):
        o = list(part.others[i])
        for k in range(n):
            e = np.zeros(n)
            e[k] = 1.0
            D[2 * i:2 * i + 2, k] = consensus_gradient(part.cells[i], e[i], e[o], 0.0, bisector=bisector)
        if cap > 0.0:
            sig = 2.0 * kp * stiffness(part.cells[i], cap_e[i], cap_e[o], bisector=bisector) / unit**2
            D[2 * i:2 * i + 2] *= min(1.0, cap / sig)
    return kp / unit * np.linalg.eigvals(D @ G)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="?", default=str(SCENARIO))
    ap.add_argument("--run", action="append", default=[], help="run directory: analyse its last positions")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    ap.add_argument("--step", type=float, default=0.05, help="finite-difference step (m)")
    ap.add_argument("--at", type=float, default=None, metavar="T", help="runs: their positions at T s (default: the last)")
    ap.add_argument("--modes", action="store_true", help="the modes about a balanced state (module docstring)")
    ap.add_argument("--cap", type=float, default=5.0, help="--modes: the stiffness cap of the capped row (s^-2)")
    args = ap.parse_args(argv)
    s = load_scenario(args.scenario, args.overrides)
    configs = [("start of " + s.name, initial_state(s)[0])]
    if args.run:
        from world.truth.recording import load_run
        for d in args.run:
            r = load_run(d)
            reading = r.scenario.get("agent", {}).get("bisector_force", "?")
            if args.at is None:
                configs.append((f"end of run {Path(d).name} ({reading})", r.p[-1]))
            else:
                k = int(np.argmin(np.abs(r.t - args.at)))
                configs.append((f"run {Path(d).name} ({reading}) at {r.t[k]:.1f} s", r.p[k]))
    crit = critical_gain(s.agent.kd, s.dt_s)
    if args.modes:
        return print_modes(s, configs[1:] if args.run else configs, crit, args.cap)
    print(f"sampled PD loop (dt = {s.dt_s} s, k_d = {s.agent.kd}, k_p = {s.agent.kp}): stable for real "
          f"k_p lambda < {crit:.1f} s^-2\n")
    print("| configuration | min AUV distance (m) | exact: max abs(k_p lambda) (s^-2) | exact: spectral radius | "
          "radial: max abs(k_p lambda) (s^-2) | radial: spectral radius |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, pos in configs:
        pos = np.asarray(pos, dtype=float)
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        dmin = float(np.min(d[np.triu_indices(len(pos), 1)]))
        a = analyse(s, pos, args.step)
        print(f"| {name} | {dmin:.1f} | {a['exact'][0]:.3g} | {a['exact'][1]:.3f} | "
              f"{a['radial'][0]:.3g} | {a['radial'][1]:.3f} |")
    return 0


def print_modes(s, configs, crit: float, cap: float) -> int:
    kd, dt = s.agent.kd, s.dt_s
    print(f"modes k_p mu (s^-2) about a balanced state; the sampled loop holds real k_p mu in [0, {crit:.1f})\n")
    head = [f"{b}: min Re, max abs, radius" for b in BISECTOR_FORCES] + [f"capped + cap {cap:g}: min Re, max abs, radius"]
    print("| configuration | ccost_cv | " + " | ".join(head) + " |")
    print("|---|---:|" + "---:|" * len(head))
    n = s.swarm.n
    cap_e = np.array([vehicle_params(s, i).capability for i in range(n)])
    radii = np.array([vehicle_params(s, i).r_sense_m for i in range(n)])
    for name, pos in configs:
        pos = np.asarray(pos, dtype=float)
        T = coverage.partition(pos, radii, density_of(s), tuple(s.domain.bounds_m), s.partition.mode).workloads
        R = T / cap_e
        cells = []
        for b, c in [(b, 0.0) for b in BISECTOR_FORCES] + [("capped", cap)]:
            mu = equilibrium_modes(s, pos, b, c)
            rho = max(spectral_radius(x, kd, dt) for x in mu)
            cells.append(f"{mu.real.min():.3g}, {np.abs(mu).max():.3g}, {rho:.4f}")
        print(f"| {name} | {np.std(R) / np.mean(R):.3g} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
