"""Benchmark: the lockstep Zenoh engine against the in-process engine.

    python bench/engines.py [--duration SECONDS] [--scenario scenarios/paper_obstacles.toml]
                            [--local-link unix|tcp] [--rounds R]

Runs the same scenario (default: the paper's Experiment 3 over its whole 1500 s, about 40 s
of wall time; ``--duration 150`` for its first 150 s, where the AUVs disperse and a control
step costs the most) on ``inproc`` and on ``lockstep`` (this process is the
world, N agent processes over Zenoh on loopback), checks that both give the same
trajectory, and prints: wall time of the run loop (startup excluded, and the lockstep
startup on its own), simulated seconds per wall second, the lockstep/inproc wall ratio,
the tick round trip of the lockstep engine (observations out -> every command back, p50 /
p99 / max), the same without the controller (the round trip minus the slowest agent's
reported compute time of that tick: transport, encode/decode, wake-ups, waiting for a
core), the mean controller compute per agent step on both, and the CPU per tick: of the
world process (run loop and Zenoh threads) and of the N agent processes together, and
the part of all that which is not the controller (world + agents - N x the inproc
controller step). Target: lockstep >= 50x real time for N = 5.

On a machine with fewer cores than agents the agents' compute times include waiting for a
core (``controller ms/step`` is larger in lockstep than in inproc); the CPU figures do not.

The cost of security: every round also runs the same lockstep run on a world without
authentication and access control (``zenoh_engine.run(insecure_for_benchmark=True)``, the
only way to get one; agents connect without credentials), the two interleaved over
``--rounds`` rounds, and prints the real-time factor and tick round trip of each (medians)
and the world's CPU per tick (where the router checks the rules), and their ratios
(secured / open; 1 = free).
"""

from __future__ import annotations

import argparse
import inspect
import json
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from world.errors import ScenarioError  # noqa: E402

try:
    from world.engines import zenoh_engine
    from world.truth.loop import run_inproc
    from world.truth.scenario import load_scenario
except ImportError:  # a tree from before world/ had its rooms (bench/against.py)
    from world import zenoh_engine
    from world.engine import run_inproc
    from world.scenario import load_scenario

# bench/against.py runs this script on older trees too, whose worlds cannot be opened
CAN_OPEN = "insecure_for_benchmark" in inspect.signature(zenoh_engine.run).parameters


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default=str(REPO / "scenarios" / "paper_obstacles.toml"))
    p.add_argument("--duration", type=float, default=None, metavar="SECONDS",
                   help="simulated (default: the scenario's own duration)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--local-link", choices=zenoh_engine.LOCAL_LINKS, default="unix",
                   help="how the spawned agents connect to the world (default unix)")
    p.add_argument("--rounds", type=int, default=1, metavar="R",
                   help="rounds of (secured, open) lockstep runs, interleaved (default 1)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    args = p.parse_args(argv)
    if args.rounds < 1:
        print(f"bench/engines.py: --rounds: expected an integer >= 1, found {args.rounds}", file=sys.stderr)
        return 2

    try:
        sc = load_scenario(args.scenario, [*args.overrides] +
                           ([f"duration_s={args.duration!r}"] if args.duration is not None else []))
    except (ScenarioError, OSError) as exc:
        print(f"bench/engines.py: --scenario/--duration/--set: {exc}", file=sys.stderr)
        return 2
    secured: list[dict] = []
    open_: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="bench-engines-") as tmp:
        ref = run_inproc(sc, Path(tmp) / "inproc", progress=False)
        for r in range(args.rounds):
            order = ([False, True] if r % 2 == 0 else [True, False]) if CAN_OPEN else [False]
            for insecure in order:
                t0 = time.perf_counter()
                kw = {"insecure_for_benchmark": insecure} if CAN_OPEN else {}
                out = zenoh_engine.run(sc, Path(tmp) / f"lockstep-{r}-{int(insecure)}", engine="lockstep",
                                       progress=False, local_link=args.local_link, **kw)
                out["_total_s"] = time.perf_counter() - t0
                (open_ if insecure else secured).append(out)
        ls = sorted(secured, key=lambda x: x["wall_s"])[len(secured) // 2]  # the median secured run
        lockstep_total = ls["_total_s"]
    sim = ref["duration_s"]
    rtt = ls["tick_rtt_ms"]
    ovh = ls.get("tick_overhead_ms") or {}
    cpu = ls.get("cpu_ms_per_tick") or {}
    n = sc.swarm.n
    non_ctrl = None
    if cpu.get("world") is not None and cpu.get("agents") is not None and cpu.get("n_agents") == n:
        non_ctrl = cpu["world"] + cpu["agents"] - n * ref["runtime_ms"]
    fig = {
        "scenario": sc.name, "n_agents": sc.swarm.n, "local_link": args.local_link, "duration_s": sim, "ticks": ref["ticks"],
        "inproc_wall_s": ref["wall_s"], "inproc_x_realtime": sim / ref["wall_s"],
        "lockstep_wall_s": ls["wall_s"], "lockstep_x_realtime": sim / ls["wall_s"],
        "lockstep_startup_and_teardown_s": lockstep_total - ls["wall_s"],
        "lockstep_over_inproc_wall": ls["wall_s"] / ref["wall_s"],
        "tick_rtt_ms": rtt,
        "tick_overhead_ms": ovh,
        "cpu_ms_per_tick": cpu,
        "non_controller_cpu_ms_per_tick": non_ctrl,
        "controller_ms_inproc": ref["runtime_ms"], "controller_ms_lockstep": ls["runtime_ms"],
        "same_trajectory": all(x["trajectory_sha256"] == ref["trajectory_sha256"] for x in secured + open_),
        "unresponsive_ticks": ls["unresponsive_ticks"],
        "security": _security_cost(sim, secured, open_) if open_ else None,
    }
    print(f"{sc.name}: N = {sc.swarm.n}, {sim:g} s simulated ({ref['ticks']} ticks), agents on the "
          f"{args.local_link} link")
    print(f"  inproc    wall {ref['wall_s']:7.2f} s   x{fig['inproc_x_realtime']:6.1f} real time   "
          f"controller {ref['runtime_ms']:.3f} ms/step")
    print(f"  lockstep  wall {ls['wall_s']:7.2f} s   x{fig['lockstep_x_realtime']:6.1f} real time   "
          f"controller {ls['runtime_ms']:.3f} ms/step   (+{fig['lockstep_startup_and_teardown_s']:.1f} s "
          f"startup/teardown of {sc.swarm.n} agent processes)")
    print(f"  lockstep / inproc wall ratio: {fig['lockstep_over_inproc_wall']:.2f}")
    print(f"  lockstep tick round trip: p50 {rtt['p50']:.2f} ms, p99 {rtt['p99']:.2f} ms, max {rtt['max']:.2f} ms")
    if ovh.get("p50") is not None:
        print(f"  round trip minus the slowest agent's step: p50 {ovh['p50']:.2f} ms, p99 {ovh['p99']:.2f} ms")
    if cpu.get("world") is not None:
        agents = "n/a" if cpu.get("agents") is None else f"{cpu['agents']:.2f}"
        extra = "" if non_ctrl is None else f", not controller: {non_ctrl:.2f} ms"
        print(f"  lockstep CPU per tick: world {cpu['world']:.2f} ms, {n} agents {agents} ms{extra}")
    print(f"  same trajectory_sha256: {fig['same_trajectory']}; target lockstep >= 50x real time: "
          f"{'met' if fig['lockstep_x_realtime'] >= 50 else 'NOT met'}")
    sec = fig["security"]
    if sec is None:
        print("  cost of security: not measured (this tree's world cannot be opened)")
    else:
        print(f"  cost of security ({args.rounds} round(s), medians; lockstep with passwords + access control "
              f"against the same world open):")
        for name in ("secured", "open"):
            print(f"    {name:<8}x{sec[name + '_x_realtime']:6.1f} real time, tick round trip p50 "
                  f"{sec[name + '_rtt_p50_ms']:.2f} ms, world CPU {sec[name + '_world_cpu_ms_per_tick']:.2f} ms/tick")
        print(f"    secured / open: real-time factor {sec['x_realtime_ratio']:.3f}, round trip "
              f"{sec['rtt_p50_ratio']:.3f}, world CPU {sec['world_cpu_ratio']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=2) + "\n", encoding="utf-8")
    return 0 if fig["same_trajectory"] else 1


def _median(xs: list[float]) -> float:
    xs = sorted(xs)
    m = len(xs) // 2
    return xs[m] if len(xs) % 2 else 0.5 * (xs[m - 1] + xs[m])


def _security_cost(sim: float, secured: list[dict], open_: list[dict]) -> dict:
    """Medians of the secured and the open lockstep runs and their ratios."""
    sx = _median([sim / x["wall_s"] for x in secured])
    ox = _median([sim / x["wall_s"] for x in open_])
    sr = _median([x["tick_rtt_ms"]["p50"] for x in secured])
    orr = _median([x["tick_rtt_ms"]["p50"] for x in open_])
    sc = _median([x["cpu_ms_per_tick"]["world"] for x in secured])
    oc = _median([x["cpu_ms_per_tick"]["world"] for x in open_])
    return {"rounds": len(secured), "secured_x_realtime": sx, "open_x_realtime": ox, "x_realtime_ratio": sx / ox,
            "secured_rtt_p50_ms": sr, "open_rtt_p50_ms": orr, "rtt_p50_ratio": sr / orr,
            "secured_world_cpu_ms_per_tick": sc, "open_world_cpu_ms_per_tick": oc, "world_cpu_ratio": sc / oc,
            "secured_x_realtime_all": [sim / x["wall_s"] for x in secured],
            "open_x_realtime_all": [sim / x["wall_s"] for x in open_],
            "modes": sorted({x.get("security") for x in secured}) + sorted({x.get("security") for x in open_})}


if __name__ == "__main__":
    raise SystemExit(main())
