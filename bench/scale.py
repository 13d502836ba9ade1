"""Benchmark: how a run scales with the number of vehicles N (README "Scaling").

    python bench/scale.py [--ns 5,10,20,50,100] [--duration 20] [--engines lockstep,inproc]
                          [--scenario scenarios/paper_free.toml] [--json FILE] [--plot docs/figures/scale.png]

For each N, one ``auvswarm run`` of the scenario per engine, each a fresh process as a user
starts it (``python -m world.tools.cli run ... --no-figures``), with ``--set swarm.n=N``, an
N-entry ``swarm.capability`` list (the scenario's list repeated; a per-agent form such as
``{pattern = [...]}`` as it is) and the start square widened
with N (``swarm.start_half_width_m`` = the scenario's x sqrt(N / N0), N0 its own N, so the
area per vehicle stays that of the scenario: N AUVs at least ``safety.d_safe_m`` apart
fit). Read from each run's summary.json (``world.engines.zenoh_engine.run`` measures them):

* real-time factor: simulated seconds per wall second of the run loop;
* world CPU per tick (the world process: run loop, channel, Zenoh threads) and agents' CPU
  per tick (the sum over the agent processes), in ms;
* tick round trip p50 / p99 (lockstep: observations out to the last command in), ms;
* start-up: ``run()`` entered to all N agents joined (the launcher's imports, the forks,
  the sessions, the configs, every controller built), s; and the whole command's wall time;
* total PSS of the run at the end of the run loop (world + launcher + agents, from
  /proc/PID/smaps_rollup: a page shared by k processes counts 1/k in each), MB.

``inproc`` (one process, no bus) is the reference: its real-time factor and loop wall time
per tick (world and controllers together).

Then the growth exponent b of each figure y ~ a N^b (least squares on log y vs log N), a
Markdown table for the README, and a log-log plot (``--plot``). The machine's load is printed
with the figures: read the ratios on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

DEFAULT_NS = (5, 10, 20, 50, 100)
FIGURES = {  # key: (label, unit)
    "rtf": ("real-time factor", "x"),
    "world_cpu_ms": ("world CPU per tick", "ms"),
    "agents_cpu_ms": ("agents' CPU per tick", "ms"),
    "rtt_p50_ms": ("tick round trip p50", "ms"),
    "rtt_p99_ms": ("tick round trip p99", "ms"),
    "startup_s": ("start-up to the first tick", "s"),
    "total_pss_mb": ("total PSS", "MB"),
}


def overrides(scenario: Path, n: int, duration_s: float) -> list[str]:
    """The ``--set`` entries that make the scenario an N-vehicle one (module docstring)."""
    with scenario.open("rb") as f:
        sc = tomllib.load(f)
    swarm = sc.get("swarm", {})
    n0 = int(swarm.get("n", 5))
    caps = swarm.get("capability", [1.0])
    caps = caps if isinstance(caps, (list, dict)) else [caps]
    h0 = float(swarm.get("start_half_width_m", 300.0))
    if isinstance(caps, dict):  # a per-agent form (pattern, uniform, ...) covers every N as it is
        cap = "{" + ", ".join(f"{k} = {json.dumps(v)}" for k, v in caps.items()) + "}"
    else:
        cap = "[" + ",".join(repr(float(caps[i % len(caps)])) for i in range(n)) + "]"
    return [f"duration_s={float(duration_s)!r}", f"swarm.n={n}", f"swarm.capability={cap}",
            f"swarm.start_half_width_m={h0 * math.sqrt(max(n, n0) / n0):.1f}"]


def run_once(scenario: Path, n: int, engine: str, duration_s: float, out: Path, timeout_s: float) -> dict:
    cmd = [sys.executable, "-m", "world.tools.cli", "run", str(scenario), "--engine", engine, "--out", str(out),
           "--no-figures"]
    for o in overrides(scenario, n, duration_s):
        cmd += ["--set", o]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       timeout=timeout_s)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"N = {n}, {engine}: exit code {p.returncode}:\n{p.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    cpu = s.get("cpu_ms_per_tick") or {}
    rtt = s.get("tick_rtt_ms") or {}
    mem = s.get("memory_mb") or {}
    return {
        "n": n, "engine": engine, "ticks": s["ticks"], "violations": s["violations"],
        "trajectory_sha256": s["trajectory_sha256"], "rtf": s["realtime_factor"],
        "loop_ms_per_tick": s["wall_s"] / s["ticks"] * 1e3,
        "world_cpu_ms": cpu.get("world"), "agents_cpu_ms": cpu.get("agents"),
        "rtt_p50_ms": rtt.get("p50"), "rtt_p99_ms": rtt.get("p99"),
        "startup_s": s.get("startup_s"), "launcher_ready_s": s.get("launcher_ready_s"),
        "command_wall_s": wall, "total_pss_mb": mem.get("total_pss"), "memory_mb": mem or None,
        "unresponsive_ticks": sum((s.get("unresponsive_ticks") or {}).values()),
        "rejected_messages": s.get("rejected_messages", 0), "agents_lost": s.get("agents_lost", []),
        # what the world and the agents said on the way (lost or unresponsive agents, late joins)
        "stderr": [line for line in p.stderr.splitlines() if line.startswith(("world: agent", "agent "))][:20],
    }


def exponent(ns: list[int], ys: list[float | None]) -> float | None:
    """b of y ~ a N^b by least squares on (log N, log y); None with fewer than two values."""
    pts = [(math.log(n), math.log(y)) for n, y in zip(ns, ys) if y is not None and y > 0]
    if len(pts) < 2:
        return None
    mx = sum(x for x, _ in pts) / len(pts)
    my = sum(y for _, y in pts) / len(pts)
    sxx = sum((x - mx) ** 2 for x, _ in pts)
    return sum((x - mx) * (y - my) for x, y in pts) / sxx if sxx > 0 else None


def table(rows: list[dict], ns: list[int]) -> str:
    """The README's Markdown table: one row per N (lockstep, inproc's real-time factor
    beside it), then the fitted exponents."""
    ls = {r["n"]: r for r in rows if r["engine"] == "lockstep"}
    ip = {r["n"]: r for r in rows if r["engine"] == "inproc"}

    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    head = ("| N | real-time factor (inproc) | world CPU / tick | agents' CPU / tick | tick round trip p50 / p99 "
            "| start-up to the first tick | total PSS |")
    lines = [head, "|---|---|---|---|---|---|---|"]
    for n in ns:
        r, q = ls.get(n, {}), ip.get(n, {})
        lines.append(f"| {n} | {f(r.get('rtf'), '.2f')}x ({f(q.get('rtf'), '.1f')}x) | {f(r.get('world_cpu_ms'), '.1f')} ms "
                     f"| {f(r.get('agents_cpu_ms'), '.1f')} ms | {f(r.get('rtt_p50_ms'), '.1f')} / "
                     f"{f(r.get('rtt_p99_ms'), '.1f')} ms | {f(r.get('startup_s'), '.1f')} s "
                     f"| {f(r.get('total_pss_mb'), '.0f')} MB |")
    ex = {k: exponent([n for n in ns if n in ls], [ls[n].get(k) for n in ns if n in ls]) for k in FIGURES}
    exi = exponent([n for n in ns if n in ip], [ip[n].get("rtf") for n in ns if n in ip])
    lines.append(f"| exponent b (y ~ N^b) | {f(ex['rtf'], '.2f')} ({f(exi, '.2f')}) | {f(ex['world_cpu_ms'], '.2f')} "
                 f"| {f(ex['agents_cpu_ms'], '.2f')} | {f(ex['rtt_p50_ms'], '.2f')} / {f(ex['rtt_p99_ms'], '.2f')} "
                 f"| {f(ex['startup_s'], '.2f')} | {f(ex['total_pss_mb'], '.2f')} |")
    return "\n".join(lines)


def plot(rows: list[dict], ns: list[int], path: Path, note: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    ls = sorted((r for r in rows if r["engine"] == "lockstep"), key=lambda r: r["n"])
    ip = sorted((r for r in rows if r["engine"] == "inproc"), key=lambda r: r["n"])
    fig = Figure(figsize=(11, 7.5), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    panels = [
        ("CPU per tick (ms)", [("world", ls, "world_cpu_ms"), ("agents (sum)", ls, "agents_cpu_ms")]),
        ("tick round trip (ms)", [("p50", ls, "rtt_p50_ms"), ("p99", ls, "rtt_p99_ms")]),
        ("start-up to the first tick (s)", [("lockstep", ls, "startup_s")]),
        ("total PSS (MB)", [("world + launcher + agents", ls, "total_pss_mb")]),
        ("real-time factor", [("lockstep", ls, "rtf"), ("inproc", ip, "rtf")]),
        ("loop wall per tick (ms)", [("lockstep", ls, "loop_ms_per_tick"), ("inproc", ip, "loop_ms_per_tick")]),
    ]
    for ax, (title, series) in zip(axes, panels):
        for label, rs, key in series:
            pts = [(r["n"], r[key]) for r in rs if r.get(key)]
            if not pts:
                continue
            b = exponent([n for n, _ in pts], [y for _, y in pts])
            ax.plot(*zip(*pts), "o-", label=f"{label} (b = {b:.2f})" if b is not None else label)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.minorticks_off()
        ax.set_xlabel("N (vehicles)")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"bench/scale.py: lockstep over N agent processes (inproc for reference); y ~ N^b. {note}",
                 fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ns", default=",".join(map(str, DEFAULT_NS)), help="the N values (default 5,10,20,50,100)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds per run (default 20)")
    p.add_argument("--engines", default="lockstep,inproc", help="default lockstep,inproc")
    p.add_argument("--scenario", default=str(REPO / "scenarios" / "paper_free.toml"))
    p.add_argument("--timeout", type=float, default=1800.0, help="bound of one run (s)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--plot", default=None, metavar="PNG", help="write the log-log figure (docs/figures/scale.png)")
    args = p.parse_args(argv)
    ns = sorted({int(x) for x in args.ns.split(",")})
    engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    scenario = Path(args.scenario)
    rows: list[dict] = []
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as tmp:
        for n in ns:
            for engine in engines:
                r = run_once(scenario, n, engine, args.duration, Path(tmp) / f"{engine}-{n}", args.timeout)
                rows.append(r)
                if engine == "inproc":
                    print(f"N = {n:3d} {engine:8s}: rtf {r['rtf']:6.2f}x  loop {r['loop_ms_per_tick']:7.1f} ms/tick  "
                          f"violations {r['violations']}  (command {r['command_wall_s']:.1f} s)", flush=True)
                    continue
                print(f"N = {n:3d} {engine:8s}: rtf {r['rtf']:6.2f}x  world CPU {r['world_cpu_ms'] or 0:7.1f} ms/tick  "
                      f"agents CPU {r['agents_cpu_ms'] or 0:7.1f} ms/tick  rtt p50/p99 {r['rtt_p50_ms'] or 0:6.1f} / "
                      f"{r['rtt_p99_ms'] or 0:6.1f} ms  start-up {r['startup_s'] or 0:5.1f} s  "
                      f"PSS {r['total_pss_mb'] or 0:6.0f} MB  violations {r['violations']}  "
                      f"unresponsive {r['unresponsive_ticks']}  (command {r['command_wall_s']:.1f} s)", flush=True)
    load1 = os.getloadavg()
    same = {}
    for n in ns:
        shas = {r["engine"]: r["trajectory_sha256"] for r in rows if r["n"] == n}
        if len(shas) > 1:
            same[n] = len(set(shas.values())) == 1
    note = f"load average {load0[0]:.1f} -> {load1[0]:.1f}, {os.cpu_count()} CPUs, {args.duration:g} s simulated"
    print(f"\n{note}; bench {time.perf_counter() - t0:.0f} s; lockstep trajectory = inproc: "
          + ", ".join(f"N = {n}: {'yes' if v else 'NO'}" for n, v in same.items()))
    print()
    print(table(rows, ns))
    ls = {r["n"]: r for r in rows if r["engine"] == "lockstep"}
    if ns[0] in ls and ls[ns[0]].get("startup_s") and ls[ns[0]].get("world_cpu_ms"):
        for n in ns[1:]:
            if n in ls:
                print(f"N = {n} / N = {ns[0]}: start-up {ls[n]['startup_s'] / ls[ns[0]]['startup_s']:.2f}x, "
                      f"world CPU per tick {ls[n]['world_cpu_ms'] / ls[ns[0]]['world_cpu_ms']:.2f}x")
    if args.plot:
        plot(rows, ns, Path(args.plot), note)
    if args.json:
        # "figures": engine -> N -> figure, the numbers bench/against.py compares
        figures = {e: {str(r["n"]): {k: r[k] for k in (*FIGURES, "loop_ms_per_tick", "unresponsive_ticks")}
                       for r in rows if r["engine"] == e} for e in engines}
        Path(args.json).write_text(json.dumps({"note": note, "figures": figures, "rows": rows,
                                               "same_trajectory": same}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
