"""Benchmark: the whole control step per agent (``Controller.step``: partition, gradient, QP) and
its safety-filter call, at a scenario's start configuration.

Scenario ``--scenario`` (default ``scenarios/paper_obstacles.toml``: N = 5 within +-300 m of
(2500, 2500), three obstacles, Table 1 parameters; ``scenarios/swarm_100.toml``: N = 100 within
+-400 m of (5000, 5000), about 80 neighbours within R_s each; a relative path is taken in the
measured tree, so ``bench/against.py`` runs each tree's own file), run by the in-process engine (``world.truth.loop.run_inproc``, the
paper's perfect channel) for ``--warmup`` + ``--ticks`` ticks; every ``Controller.step`` of the
last ``--ticks`` ticks is timed (``time.perf_counter`` around the call, as the engine does), and
the safety filter's call inside it. ``--cold``: 16 MB (``COLD_BYTES``) are written before each
step, which evicts the per-core caches as the other processes do in the multi-process engines
(five agents on two cores). The runs are deterministic, so every variant times the same steps.

Each run times both variants; ``--json FILE`` writes the figures, so that
``python bench/against.py REV -- bench/control.py`` compares this checkout with an earlier
commit in the same session (interleaved rounds, medians, ratios). The script uses only entry
points both trees have (``load_scenario``, ``run_inproc``, ``Controller.step``, the filter's
``filter_floats`` or ``filter``).

``--wire``: each observation is encoded (untimed) and decoded (timed: ``decode_cpu_us``, and
``decode_step_cpu_us`` the median of decode + step per agent-step) before its step, as an agent
process gets it (the in-process engine otherwise hands the world's rows straight to the step).

Run: ``python -m bench.control [--scenario FILE] [--warmup 50] [--ticks 200] [--wire] [--set KEY=VALUE]
[--json FILE]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

COLD_BYTES = 16 * 2**20  # written before each cold step (more than the per-core L2)


def measure(tree: Path, scenario: Path, warmup: int, ticks: int, cold: bool, wire: bool = False,
            overrides: tuple[str, ...] = ()) -> dict:
    """Median control step and filter call (us) of the tree on ``sys.path``; ``wire``: each
    observation is encoded (untimed, the world's part) and decoded before its step, as an agent
    process receives it, and the decode is timed too (``decode_us``, ``decode_cpu_us``; the step
    then steps the decoded observation). ``overrides``: ``KEY=VALUE`` as ``--set`` takes them."""
    import numpy as np

    from agent import controllers, safety
    from bus import schema
    try:
        from world.truth.loop import run_inproc
        from world.truth.scenario import load_scenario
    except ImportError:  # a tree from before world/ had its rooms (bench/against.py)
        from world.engine import run_inproc
        from world.scenario import load_scenario

    entry = "filter_floats" if hasattr(safety.SafetyFilter, "filter_floats") else "filter"
    orig_step, orig_filter = controllers.Controller.step, getattr(safety.SafetyFilter, entry)
    steps, cpu, calls, state = [], [], [], {"n": 0, "timed": False}
    dec, dec_cpu = [], []
    junk = np.zeros(COLD_BYTES // 8)
    s = load_scenario(tree / scenario, [f"duration_s={(warmup + ticks) / 10.0}", "run.record_packets=false", *overrides])
    n_agents = s.swarm.n

    def step(self, obs):
        state["timed"] = state["n"] >= warmup * n_agents
        state["n"] += 1
        if cold:
            np.add(junk, 1.0, out=junk)
        if wire:
            data = schema.encode(obs)
            c0, t0 = time.thread_time(), time.perf_counter()
            obs = schema.decode(data)
            t1, c1 = time.perf_counter(), time.thread_time()
            if state["timed"]:
                dec.append(t1 - t0)
                dec_cpu.append(c1 - c0)
        c0, t0 = time.thread_time(), time.perf_counter()
        out = orig_step(self, obs)
        t1, c1 = time.perf_counter(), time.thread_time()
        if state["timed"]:
            steps.append(t1 - t0)
            cpu.append(c1 - c0)
        return out

    def filt(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = orig_filter(self, *args, **kwargs)
        if state["timed"]:
            calls.append(time.perf_counter() - t0)
        return out

    controllers.Controller.step, orig = step, controllers.Controller.step
    setattr(safety.SafetyFilter, entry, filt)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run_inproc(s, Path(tmp) / "run", progress=False)
    finally:
        controllers.Controller.step = orig
        setattr(safety.SafetyFilter, entry, orig_filter)
    wired = {"decode_us": statistics.median(dec) * 1e6, "decode_cpu_us": statistics.median(dec_cpu) * 1e6,
             "decode_step_cpu_us": statistics.median(map(sum, zip(dec_cpu, cpu))) * 1e6} if wire else {}
    return {"step_us": statistics.median(steps) * 1e6, "step_cpu_us": statistics.median(cpu) * 1e6,
            "filter_us": statistics.median(calls) * 1e6, **wired,
            "steps": len(steps), "entry": entry}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=Path("scenarios/paper_obstacles.toml"),
                    help="the scenario (default scenarios/paper_obstacles.toml; relative: in the measured tree)")
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--wire", action="store_true",
                    help="each observation encoded and decoded before its step (the agent process's path), "
                         "the decode timed too")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="a scenario override, as auvswarm run --set takes it (repeatable)")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures as JSON")
    a = ap.parse_args(argv)
    tree = Path(__file__).resolve().parents[1]
    figures = {}
    for variant in ("warm", "cold"):
        r = figures[variant] = measure(tree, a.scenario, a.warmup, a.ticks, variant == "cold", a.wire, tuple(a.overrides))
        print(f"{r.pop('steps')} agent-steps at the start of {a.scenario.stem} ({variant} caches): median control step "
              f"{r['step_us']:.1f} us ({r['step_cpu_us']:.1f} us CPU time), median safety filter call "
              f"({r.pop('entry')}) {r['filter_us']:.1f} us"
              + (f"; decode {r['decode_cpu_us']:.1f} us CPU, decode + step {r['decode_step_cpu_us']:.1f} us CPU"
                 if a.wire else ""))
    if a.json is not None:
        a.json.write_text(json.dumps(figures, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
