"""Benchmark: the real-time engine at N agent processes (README "Scaling", the real-time row).

    python bench/realtime.py [--scenario scenarios/swarm_100.toml] [--speed 1] [--duration 60]
                             [--sample 10] [--set KEY=VALUE ...] [--json FILE]

One ``auvswarm run SCENARIO --engine realtime --speed S --duration D`` as a user starts it (a
fresh ``python -m world.tools.cli`` process), and while it runs, a sample of ``--sample`` wall
seconds from the middle of the run loop of every thread of the agent processes (named
``agent-K``) and of the world process, from /proc/PID/task/TID/{stat,status}:

* CPU per wall tick (``dt_s / speed`` wall seconds), summed over the agents, by thread: the
  agents' Python threads ranked by CPU (in each agent the busiest is the control thread, the
  next the event loop), Zenoh's runtime threads by runtime (``rx``, ``tx``, ``app``, ``net``,
  ``acc``; other Rust threads by name), and the world's main thread and Zenoh threads;
* voluntary and involuntary context switches per wall tick (agents summed, world);
* threads per agent process.

From summary.json: violations, the real-time factor, late ticks (the world behind the wall
clock by more than a tick) and the largest lag, the command lag in ticks (mean, p99, max: a
command first applied at tick k answering the observation of tick k - 1 is 1 tick late, the
least the engine allows), held and stale ticks (a command held past ``run.failsafe_hold_s``:
the failsafe), CPU per simulated tick of the world and of the agents, and the agents' CPU per
command received. The machine's load average is printed with the figures: read them on a
shared machine as such. ``python bench/against.py REV -- bench/realtime.py`` compares with an
earlier commit (same scenario, interleaved rounds).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
HZ = os.sysconf("SC_CLK_TCK")
SUMMARY_KEYS = ("violations", "realtime_factor", "late_ticks", "max_world_lag_ms", "command_lag_ticks_mean",
                "command_lag_ticks_p99", "command_lag_ticks_max", "held_ticks", "stale_ticks", "ticks",
                "commands_received", "startup_s")


def _threads(pid: int) -> dict[int, tuple[str, float, int, int]]:
    """tid -> (name, CPU s, voluntary, involuntary context switches) of process ``pid``."""
    out = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            base = f"/proc/{pid}/task/{tid}"
            name = Path(f"{base}/comm").read_text().strip()
            st = Path(f"{base}/stat").read_text().rsplit(")", 1)[1].split()
            status = Path(f"{base}/status").read_text()
            vol = int(status.split("\nvoluntary_ctxt_switches:")[1].split()[0])
            nonvol = int(status.split("nonvoluntary_ctxt_switches:")[1].split()[0])
            out[int(tid)] = (name, (int(st[11]) + int(st[12])) / HZ, vol, nonvol)
        except (OSError, IndexError, ValueError):
            continue
    return out


def _descendants(root: int) -> list[int]:
    """Every live process below ``root`` (from /proc/PID/stat's parent field)."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                parent[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out, frontier = [], [root]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        frontier += kids
    return out


def _agents(world_pid: int) -> list[int]:
    out = []
    for pid in _descendants(world_pid):
        try:
            if Path(f"/proc/{pid}/comm").read_text().startswith("agent-"):
                out.append(pid)
        except OSError:
            continue
    return out


def _kind(name: str) -> str:
    """A Zenoh runtime thread (``rx-1``) -> its runtime (``rx``); others as named, digits out."""
    return re.sub(r"-?\d+$", "", name) or name


def sample(world_pid: int, seconds: float, wall_tick_s: float) -> dict:
    """Per-thread CPU and context switches of the world and its agents over ``seconds``,
    per wall tick."""
    agents = _agents(world_pid)
    a = {p: _threads(p) for p in [world_pid, *agents]}
    t0 = time.monotonic()
    time.sleep(seconds)
    b = {p: _threads(p) for p in [world_pid, *agents]}
    ticks = (time.monotonic() - t0) / wall_tick_s
    out: dict = {"agents_sampled": len(agents)}
    cpu = collections.Counter()
    ranked = collections.Counter()
    vol = nonvol = 0
    threads = []
    for p in agents:
        threads.append(len(b[p]))
        python = []
        for tid, (name, c, v, n) in b[p].items():
            _, c0, v0, n0 = a[p].get(tid, (name, 0.0, 0, 0))
            vol, nonvol = vol + v - v0, nonvol + n - n0
            if name.startswith("agent-"):  # the process's name: a Python thread (the interpreter's)
                python.append(c - c0)
            else:
                cpu[_kind(name)] += c - c0
        for i, c in enumerate(sorted(python, reverse=True)[:2]):
            ranked["control" if i == 0 else "event_loop"] += c
    ms = 1e3 / ticks
    out["agents_cpu_ms"] = {"python_" + k: v * ms for k, v in ranked.items()} | {"zenoh_" + k: v * ms
                                                                                   for k, v in cpu.items()}
    out["agents_cpu_ms"]["total"] = sum(out["agents_cpu_ms"].values())
    out["agents_ctx_per_tick"] = {"voluntary": vol / ticks, "involuntary": nonvol / ticks}
    out["threads_per_agent"] = {"min": min(threads, default=0), "max": max(threads, default=0)}
    w = collections.Counter()
    wv = wn = 0
    for tid, (name, c, v, n) in b[world_pid].items():
        _, c0, v0, n0 = a[world_pid].get(tid, (name, 0.0, 0, 0))
        w["main" if tid == world_pid else _kind(name)] += c - c0
        wv, wn = wv + v - v0, wn + n - n0
    out["world_cpu_ms"] = {k: v * ms for k, v in w.items()} | {"total": sum(w.values()) * ms}
    out["world_ctx_per_tick"] = {"voluntary": wv / ticks, "involuntary": wn / ticks}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default=str(REPO / "scenarios" / "swarm_100.toml"))
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    p.add_argument("--sample", type=float, default=10.0, help="wall seconds of the thread sample (default 10)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--timeout", type=float, default=1800.0, help="bound of the run (s)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    args = p.parse_args(argv)
    if not (args.speed > 0 and args.duration > 0 and 0 < args.sample):
        print("bench/realtime.py: --speed/--duration/--sample: expected > 0, found "
              f"{args.speed}/{args.duration}/{args.sample}", file=sys.stderr)
        return 2
    with open(args.scenario, "rb") as f:
        dt = float(tomllib.load(f).get("dt_s", 0.1))
    wall_tick = dt / args.speed
    load0 = os.getloadavg()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "world.tools.cli", "run", args.scenario, "--engine", "realtime", "--speed",
               repr(args.speed), "--duration", repr(args.duration), "--out", str(out), "--no-figures"]
        for s in args.sets:
            cmd += ["--set", s]
        log = open(Path(tmp) / "stderr.txt", "w+")
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=log)
        threads = None
        try:
            # the run loop starts once the recording exists; sample the middle of the run
            while not (out / "recording.sqlite").exists() and proc.poll() is None:
                if time.monotonic() - t0 > args.timeout:
                    raise TimeoutError("no recording")
                time.sleep(0.2)
            wait = max(0.0, (args.duration / args.speed - args.sample) / 2)
            deadline = time.monotonic() + wait
            while proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
            if proc.poll() is None:
                threads = sample(proc.pid, min(args.sample, args.duration / args.speed), wall_tick)
            proc.wait(timeout=max(1.0, args.timeout - (time.monotonic() - t0)))
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        if proc.returncode != 0:
            log.seek(0)
            print(f"bench/realtime.py: the run failed (exit code {proc.returncode}):\n{log.read()[-2000:]}",
                  file=sys.stderr)
            return 1
        s = json.loads((out / "summary.json").read_text())
        log.seek(0)
        said = [line.rstrip() for line in log if line.startswith(("world: agent", "agent "))]
    load1 = os.getloadavg()
    fig = {k: s.get(k) for k in SUMMARY_KEYS}
    cpu = s.get("cpu_ms_per_tick") or {}
    fig["world_cpu_ms_per_tick"] = cpu.get("world")
    fig["agents_cpu_ms_per_tick"] = cpu.get("agents")
    if cpu.get("agents") and s.get("commands_received"):
        fig["agent_cpu_ms_per_command"] = cpu["agents"] * s["ticks"] / s["commands_received"]
    fig["agents_lost"] = s.get("agents_lost", [])
    fig["rejected_messages"] = s.get("rejected_messages", 0)
    fig["sample"] = threads
    fig["load_average"] = {"start": load0[0], "end": load1[0]}
    print(f"realtime, {Path(args.scenario).name}, speed {args.speed:g}, {args.duration:g} s "
          f"(load average {load0[0]:.1f} -> {load1[0]:.1f}, {os.cpu_count()} CPUs):")
    for k, v in fig.items():
        if k not in ("sample", "load_average"):
            print(f"  {k:28s} {v:.4g}" if isinstance(v, float) else f"  {k:28s} {v}")
    if threads:
        wt = wall_tick * 1e3
        print(f"  sampled over {args.sample:g} s, per wall tick ({wt:g} ms), {threads['agents_sampled']} agents "
              f"of {threads['threads_per_agent']['min']}-{threads['threads_per_agent']['max']} threads:")
        for k, v in sorted(threads["agents_cpu_ms"].items(), key=lambda kv: -kv[1]):
            print(f"    agents {k:22s} {v:7.1f} ms")
        for k, v in sorted(threads["world_cpu_ms"].items(), key=lambda kv: -kv[1]):
            print(f"    world  {k:22s} {v:7.1f} ms")
        print(f"    context switches per wall tick: agents {threads['agents_ctx_per_tick']['voluntary']:.0f} voluntary, "
              f"{threads['agents_ctx_per_tick']['involuntary']:.0f} involuntary; world "
              f"{threads['world_ctx_per_tick']['voluntary']:.0f} / {threads['world_ctx_per_tick']['involuntary']:.0f}")
    if said:  # what the world and the agents reported on the way (lost agents, errors)
        print(f"  the run said ({len(said)} lines):", *said[:10], sep="\n    ")
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
