"""Benchmark: the whole control step per agent (partition + gradient + QP, i.e.
``Controller.step``) and its QP, at the paper's start configuration (issue 3 item 4).

Scenario ``scenarios/paper_obstacles.toml`` (N = 5 within +-300 m of (2500, 2500), three
obstacles, Table 1 parameters), driven by the real ``world.sim.World`` (exact ZOH integrator,
the paper's perfect channel). The controllers first run ``--warmup`` ticks so that neighbour
packets exist and velocities are non-zero; then, for ``--ticks`` ticks, every agent's
observation is fed, in the same run and interleaved, to

* ``step``: the agent's controller (persistent OSQP problem, warm start), timed around
  ``Controller.step`` as the engine does;
* ``generic step``: a twin controller whose safety QP is a fresh ``SafetyFilter`` (a new OSQP
  setup) on every call, the same step otherwise;
* ``cold step``: a third twin, the same as ``step``, timed right after a 16 MB numpy array was
  written (``COLD_BYTES``), which evicts the per-core caches as the other processes do in the
  multi-process engines (five agents on two cores). Its commands must equal ``step``'s bit
  for bit.

The QP is timed from the same calls (``SafetyFilter.filter_floats``, the controller's entry):
``qp`` is ``SafetyResult.solve_time_s`` (the QP after the rows are built; ~0 when the nominal
command is feasible), ``qp constrained`` the calls where it is not (answered by a recent active
set or by OSQP), ``qp OSQP`` the calls where OSQP ran, and on exactly the constrained rows
``fresh OSQP`` (setup + solve, accurate settings) and ``scipy SLSQP`` (``bench.safety``'s
generic paths). The header counts the paths (nominal feasible / active set reused / OSQP) and
the constrained calls whose solution is just the box projection of the nominal. ``--profile``
adds a cProfile of the timed steps and a breakdown into coverage (``local_cell`` +
``consensus_gradient``), safety (``SafetyFilter.filter_floats``) and controller glue (the
rest of ``step``).

Run: ``python -m bench.control [--controller proposed] [--warmup 50] [--ticks 200] [--profile]``.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import gc
import io
import pstats
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from agent import controllers, coverage
from agent.controllers import make_controller
from agent.params import CONTROLLER_KINDS
from agent.safety import SafetyFilter
from bench.safety import fresh_osqp, rows_of, slsqp
from world.scenario import load_scenario, seed_streams
from world.sim import World, controller_config

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper_obstacles.toml"
PAPER_MS = 0.71  # the paper's runtime per control step (MATLAB, Table 2)
TARGET_MS = 0.3
COLD_BYTES = 16 * 2**20  # written between the cold twin's steps (more than the per-core L2)


@dataclass(frozen=True)
class BenchConfig:
    controller: str = "proposed"
    warmup: int = 50
    ticks: int = 200
    profile: bool = False


@contextlib.contextmanager
def _recording_filter(log: list):
    """Record (filter instance, nominal command, result, wall time) of every
    ``SafetyFilter.filter_floats`` call (the controller's entry, patched on the class for the
    duration)."""
    orig = SafetyFilter.filter_floats

    def filt(self, ux, uy, px, py, vx, vy, neighbours=(), obstacles=()):
        t0 = time.perf_counter()
        res = orig(self, ux, uy, px, py, vx, vy, neighbours, obstacles)
        log.append((self, np.array((ux, uy)), res, time.perf_counter() - t0))
        return res

    SafetyFilter.filter_floats = filt
    try:
        yield
    finally:
        SafetyFilter.filter_floats = orig


class _FreshFilter:
    """Generic path: a new ``SafetyFilter`` (fresh OSQP setup) for every call."""

    def __init__(self, vehicle, safety):
        self.vehicle, self.safety = vehicle, safety
        self.fallbacks = 0

    def filter_floats(self, *args, **kwargs):
        f = SafetyFilter(self.vehicle, self.safety)
        res = f.filter_floats(*args, **kwargs)
        self.fallbacks += f.fallbacks
        return res


def _make(s, kind, generic: bool):
    streams = seed_streams(s)
    out = []
    for i in range(s.swarm.n):
        cfg = controller_config(s, i)
        cfg = replace(cfg, agent=replace(cfg.agent, controller=kind))
        c = make_controller(cfg, np.random.default_rng(streams.agents[i]))
        if generic:
            c._filter = _FreshFilter(cfg.vehicle, cfg.safety)  # bench-only instrumentation
        out.append(c)
    return out


def _stats(xs) -> tuple[float, float, int]:
    """(median, p90) in microseconds, and the count."""
    if not xs:
        return float("nan"), float("nan"), 0
    a = np.asarray(xs) * 1e6
    return float(np.median(a)), float(np.percentile(a, 90)), len(a)


def run(cfg: BenchConfig) -> dict:
    if cfg.controller not in CONTROLLER_KINDS:
        raise ValueError(f"controller: expected one of {', '.join(CONTROLLER_KINDS)}, found {cfg.controller!r}")
    s = load_scenario(SCENARIO)
    world = World(s)
    fast = _make(s, cfg.controller, generic=False)
    slow = _make(s, cfg.controller, generic=True)
    cold = _make(s, cfg.controller, generic=False)
    junk = np.zeros(COLD_BYTES // 8)

    def tick(timed: bool, acc: dict):
        obs = world.observe()
        decisions = {}
        for i, o in enumerate(obs):
            if o is None:
                continue
            if not timed:
                decisions[i] = fast[i].step(o)
                slow[i].step(o)
                cold[i].step(o)
                continue
            t0 = time.perf_counter()
            d = fast[i].step(o)
            t1 = time.perf_counter()
            dg = slow[i].step(o)
            t2 = time.perf_counter()
            np.add(junk, 1.0, out=junk)  # evict the caches the steps above warmed
            t3 = time.perf_counter()
            dc = cold[i].step(o)
            t4 = time.perf_counter()
            acc["step"].append(t1 - t0)
            acc["generic"].append(t2 - t1)
            acc["cold"].append(t4 - t3)
            acc["du"] = max(acc["du"], float(np.abs(np.subtract(d.u, dg.u)).max()))
            acc["cold_same"] = acc["cold_same"] and dc.u == d.u
            acc["active"].append(d.diagnostics.n_active)
            acc["nbrs"].append(d.diagnostics.n_neighbours)
            acc["fallbacks"] = max(acc["fallbacks"], d.diagnostics.fallbacks)
            decisions[i] = d
        world.apply(decisions)

    acc = {"step": [], "generic": [], "cold": [], "du": 0.0, "cold_same": True, "active": [], "nbrs": [],
           "fallbacks": 0}
    for _ in range(cfg.warmup):
        tick(False, acc)
    speeds = np.linalg.norm(world.v, axis=1)

    log: list = []
    gc_was = gc.isenabled()
    gc.disable()
    try:
        with _recording_filter(log):
            for _ in range(cfg.ticks):
                tick(True, acc)
    finally:
        if gc_was:
            gc.enable()

    fast_filters = {id(c._filter) for c in fast}
    own = [(f, u, r, w) for f, u, r, w in log if id(f) in fast_filters]
    qp_all = [r.solve_time_s for _, _, r, _ in own]
    filt_all = [w for _, _, _, w in own]
    constrained = [(f, u, r) for f, u, r, _ in own if r.solver_status != "nominal feasible"]
    qp_con = [r.solve_time_s for _, _, r in constrained]
    osqp_called = [r for _, _, r, _ in own if r.iterations > 0]
    n_reused = sum(r.solver_status == "active set reused" for _, _, r, _ in own)
    t_fresh, t_slsqp = [], []
    for f, u_nom, r in constrained:
        G, lo, hi = rows_of(r, f.vehicle.u_max_mps2)
        t0 = time.perf_counter()
        fresh_osqp(u_nom, G, lo, hi, f.safety.slack_penalty)
        t_fresh.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        slsqp(u_nom, G, lo, hi, f.safety.slack_penalty)
        t_slsqp.append(time.perf_counter() - t0)

    # constrained calls whose answer is the box projection of the nominal (no other row binds)
    def box_projection_feasible(f, u_nom, r):
        u = np.clip(u_nom, -f.vehicle.u_max_mps2, f.vehicle.u_max_mps2)
        ok_rows = len(r.rows.b) == 0 or bool((r.rows.A @ u >= r.rows.b - 1e-9).all())
        return ok_rows and bool((r.velocity.A @ u >= r.velocity.b - 1e-9).all())

    n_box = sum(box_projection_feasible(f, u, r) for f, u, r in constrained)
    out = {
        "box_projection_feasible": n_box,
        "controller": cfg.controller,
        "agent_steps": len(acc["step"]),
        "warmup_speeds_mps": speeds.round(2).tolist(),
        "mean_neighbours": float(np.mean(acc["nbrs"])),
        "mean_active_rows": float(np.mean(acc["active"])),
        "step": _stats(acc["step"]),
        "generic_step": _stats(acc["generic"]),
        "cold_step": _stats(acc["cold"]),
        "cold_same": acc["cold_same"],
        "filter_call": _stats(filt_all),
        "qp": _stats(qp_all),
        "qp_constrained": _stats(qp_con),
        "qp_osqp": _stats([r.solve_time_s for r in osqp_called]),
        "paths": (len(own) - len(constrained), n_reused, len(osqp_called)),
        "accurate_solves": sum(c._filter.accurate_solves for c in fast),
        "fresh_osqp": _stats(t_fresh),
        "slsqp": _stats(t_slsqp),
        "osqp_iterations_median": float(np.median([r.iterations for r in osqp_called])) if osqp_called else 0.0,
        "refinements": sum(c._filter.refinements for c in fast),
        "max_du_generic": acc["du"],
        "fallbacks": acc["fallbacks"],
    }
    if cfg.profile:
        out["breakdown"], out["profile"] = _profile(s, cfg)
    return out


def _profile(s, cfg: BenchConfig):
    """Breakdown of ``Controller.step`` (coverage / safety / glue, medians and totals in us
    per step) from a second, instrumented run of the same ticks, and a cProfile listing."""
    world = World(s)
    ctls = _make(s, cfg.controller, generic=False)
    for _ in range(cfg.warmup):
        obs = world.observe()
        world.apply({i: ctls[i].step(o) for i, o in enumerate(obs) if o is not None})
    # record the observations of the timed ticks (same trajectory as the timed run)
    snapshots = []
    for _ in range(cfg.ticks):
        obs = world.observe()
        snapshots.append(obs)
        world.apply({i: ctls[i].step(o) for i, o in enumerate(obs) if o is not None})

    def replay(ctl_list, timer=None):
        for obs in snapshots:
            for i, o in enumerate(obs):
                if o is not None:
                    if timer is None:
                        ctl_list[i].step(o)
                    else:
                        t0 = time.perf_counter()
                        ctl_list[i].step(o)
                        timer.append(time.perf_counter() - t0)

    # instrumented replay: coverage and safety wall times inside each step. Coverage is the
    # partition (``local_cell``) and the consensus gradient (``consensus_gradient``); nested
    # calls are counted once, by the outermost.
    parts = {"coverage": [], "safety": []}
    cur = {"coverage": 0.0, "safety": 0.0, "depth": 0}
    orig_cell = coverage.local_cell
    orig_filter = SafetyFilter.filter_floats
    orig_cons = controllers.consensus_gradient

    def timed_coverage(fn):
        def wrapper(*a, **k):
            if cur["depth"]:
                return fn(*a, **k)
            cur["depth"] = 1
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                cur["coverage"] += time.perf_counter() - t0
                cur["depth"] = 0
        return wrapper

    cell, cons = timed_coverage(orig_cell), timed_coverage(orig_cons)

    def filt(self, *a, **k):
        t0 = time.perf_counter()
        try:
            return orig_filter(self, *a, **k)
        finally:
            cur["safety"] += time.perf_counter() - t0

    steps = []
    gc.disable()
    coverage.local_cell, SafetyFilter.filter_floats = cell, filt
    controllers.consensus_gradient = cons
    try:
        ctls2 = _make(s, cfg.controller, generic=False)
        for obs in snapshots:
            for i, o in enumerate(obs):
                if o is None:
                    continue
                cur["coverage"] = cur["safety"] = 0.0
                t0 = time.perf_counter()
                ctls2[i].step(o)
                steps.append(time.perf_counter() - t0)
                parts["coverage"].append(cur["coverage"])
                parts["safety"].append(cur["safety"])
    finally:
        coverage.local_cell, SafetyFilter.filter_floats = orig_cell, orig_filter
        controllers.consensus_gradient = orig_cons
        gc.enable()
    st = np.asarray(steps)
    cov, saf = np.asarray(parts["coverage"]), np.asarray(parts["safety"])
    glue = st - cov - saf
    breakdown = {
        name: (float(np.median(x) * 1e6), float(np.mean(x) * 1e6), float(x.sum() / st.sum()))
        for name, x in (("step (instrumented)", st), ("coverage", cov), ("safety", saf), ("glue", glue))
    }

    prof = cProfile.Profile()
    ctls3 = _make(s, cfg.controller, generic=False)
    gc.disable()
    prof.enable()
    replay(ctls3)
    prof.disable()
    gc.enable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).strip_dirs().sort_stats("tottime").print_stats(18)
    return breakdown, buf.getvalue()


def report(r: dict) -> str:
    lines = []
    med_step = r["step"][0]
    n_nom, n_reused, n_osqp = r["paths"]
    n_calls = n_nom + n_reused + n_osqp
    lines.append(f"controller {r['controller']}: {r['agent_steps']} agent-steps at the paper's start "
                 f"(speeds after warm-up {r['warmup_speeds_mps']} m/s; mean {r['mean_neighbours']:.1f} neighbours, "
                 f"{r['mean_active_rows']:.2f} active collision rows)")
    lines.append(f"QP paths: nominal feasible {n_nom}, active set reused {n_reused}, OSQP {n_osqp} "
                 f"({100.0 * n_osqp / max(n_calls, 1):.0f}% of calls; iterations median {r['osqp_iterations_median']:.0f}); "
                 f"KKT refinements {r['refinements']}; accurate second passes {r['accurate_solves']}; "
                 f"fallbacks {r['fallbacks']}; constrained calls whose solution is the box projection of the "
                 f"nominal: {r['box_projection_feasible']} of {r['qp_constrained'][2]}")
    lines.append("")
    lines.append("| path | median (us) | p90 (us) | n | ratio to ours (median) |")
    lines.append("|---|---:|---:|---:|---:|")

    def row(name, key, ref):
        med, p90, n = r[key]
        ratio = med / r[ref][0] if r[ref][0] else float("nan")
        lines.append(f"| {name} | {med:.1f} | {p90:.1f} | {n} | {ratio:.1f}x |")

    row("control step (`Controller.step`)", "step", "step")
    row("control step, fresh OSQP setup per step", "generic_step", "step")
    row(f"control step, cold caches ({COLD_BYTES >> 20} MB written before it)", "cold_step", "step")
    row("`SafetyFilter.filter_floats` call", "filter_call", "filter_call")
    row("QP (all calls)", "qp", "qp")
    row("QP (constrained: reused active set or OSQP)", "qp_constrained", "qp_constrained")
    row("QP (OSQP called: update + solve + KKT refinement)", "qp_osqp", "qp_constrained")
    row("fresh OSQP setup+solve, same rows", "fresh_osqp", "qp_constrained")
    row("scipy SLSQP, same rows", "slsqp", "qp_constrained")
    lines.append("")
    verdict = "meets" if med_step <= TARGET_MS * 1e3 else "misses"
    lines.append(f"median control step {med_step / 1e3:.3f} ms per agent: {verdict} the {TARGET_MS} ms target "
                 f"(paper: {PAPER_MS} ms in MATLAB); max |u - u_generic| = {r['max_du_generic']:.1e} m/s^2; "
                 f"cold twin's commands {'identical' if r['cold_same'] else 'DIFFERENT'}")
    if "breakdown" in r:
        lines.append("")
        lines.append("| part of the step | median (us) | mean (us) | share of total |")
        lines.append("|---|---:|---:|---:|")
        for name, (med, mean, share) in r["breakdown"].items():
            lines.append(f"| {name} | {med:.1f} | {mean:.1f} | {share * 100:.0f}% |")
        lines.append("")
        lines.append(r["profile"])
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default=BenchConfig.controller, choices=CONTROLLER_KINDS)
    ap.add_argument("--warmup", type=int, default=BenchConfig.warmup)
    ap.add_argument("--ticks", type=int, default=BenchConfig.ticks)
    ap.add_argument("--profile", action="store_true")
    a = ap.parse_args(argv)
    print(report(run(BenchConfig(controller=a.controller, warmup=a.warmup, ticks=a.ticks, profile=a.profile))))


if __name__ == "__main__":
    main()
