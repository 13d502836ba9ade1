"""Benchmark: start-up of an agent process and of the world launcher, against a bare interpreter.

    python bench/startup.py [--repeats 7] [--tick 10] [--parallel 5]

Every figure comes from fresh subprocesses of this interpreter (``sys.executable``, this
checkout first on ``sys.path``, ``OPENBLAS_NUM_THREADS=1`` as the entry points set it, the
numba kernel's cache warm: this process loads it first), started one after the other and
interleaved in every repeat so that all of them see the same machine load:

* ``python -c pass``: the interpreter's own start and exit, the baseline of the ratios;
* ``agent imports``: ``import agent.node, agent.controllers`` (the modules an agent
  process imports), then exit; osqp and the numba
  coverage kernel come with the first controller (``Controller.__init__``), so they count in
  the next figure;
* ``agent first step``: one agent from exec to its first control step, the way ``python -m
  agent`` gets there without the network: import ``agent.node``; decode the run's ``config``
  message (the agents' setups as the world serves them), check its digest and take agent
  0's setup; ``make_controller``; decode agent 0's observation of tick ``--tick`` of the paper's Experiment 3 (neighbour packets,
  an obstacle in range) and ``step`` it. The child writes a line when the step is done
  ("ready"), then exits as the entry point does (no garbage collection at exit);
* ``world imports``: what ``auvswarm run --engine lockstep`` imports before it spawns its
  agents (``world.tools.cli``, ``world.engines.zenoh_engine``), then exit;
* ``N agents at once``: ``--parallel`` first-step children started together as separate
  interpreters (wall until the last is ready / has exited, CPU of all);
* ``N agents forked``: the same N first steps forked from one launcher, the way the Zenoh
  engines start a swarm (``agent.launcher``: ``preload``, ``gc.freeze``, then one ``fork``
  per agent; wall and CPU include the launcher's own imports).

Prints, per case, the medians over ``--repeats`` of the wall time from exec to "ready" (where
there is one) and to exit, and of the CPU time (user + system, from the child's rusage),
with the ratio of each to the same-run ``python -c pass``; then the agent's first step split
into its phases by the child's own clock (medians). ``--json FILE`` also writes the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

SCENARIO = REPO / "scenarios" / "paper_obstacles.toml"

AGENT_IMPORTS = "import agent.node, agent.controllers"
WORLD_IMPORTS = "import world.tools.cli, world.engines.zenoh_engine"

# The agent's path to its first step (agent.node: _fetch_config, _Node),
# timed by the child's own clock; argv: config message file, observation message file.
FIRST_STEP = """\
import time
t0 = time.perf_counter()
import atexit, gc, json, sys
atexit.register(gc.freeze)  # as agent/__main__.py: no garbage collection at exit
import agent.node
from bus import schema
t1 = time.perf_counter()
from agent.setup import from_served, tree_digest
msg = schema.decode(open(sys.argv[1], "rb").read())
assert tree_digest(msg.setup) == msg.digest
setup = from_served(msg.setup, 0)
t2 = time.perf_counter()
controller = setup.make_controller(0)
t3 = time.perf_counter()
obs = schema.decode(open(sys.argv[2], "rb").read())
decision = controller.step(obs)
t4 = time.perf_counter()
phases = {"import agent.node": t1 - t0, "config + setup": t2 - t1, "make_controller": t3 - t2,
          "first step": t4 - t3}
sys.stdout.write("ready " + json.dumps(phases) + chr(10))
sys.stdout.flush()
"""


# The launcher's way (agent.launcher.serve): import once, then fork one first step per agent;
# argv: config message file, observation message file, N.
FORKED = """\
import gc, os, sys
from agent.launcher import preload
preload()
gc.collect()
gc.freeze()
code = compile(sys.argv[4], "first-step", "exec")
pids = []
for _ in range(int(sys.argv[3])):
    pid = os.fork()
    if pid == 0:
        exec(code, {"__name__": "first_step"})
        os._exit(0)
    pids.append(pid)
for pid in pids:
    _, status = os.waitpid(pid, 0)
    if status:
        sys.exit(1)
"""


def messages(tick: int, directory: Path) -> tuple[Path, Path]:
    """The ``config`` message of a run of the paper's Experiment 3 and agent 0's observation
    of tick ``tick`` (the world and the controllers of ``inproc`` up to there), as files."""
    from agent.setup import served_tree, tree_digest
    from bus import schema
    from bus.messages import Config
    from world.truth.loop import InprocAgents
    from world.truth.scenario import load_scenario
    from world.truth.sim import World, agent_setups

    sc = load_scenario(SCENARIO)
    world = World(sc)
    agents = InprocAgents(sc)  # loads the coverage kernel: its cache is warm for the children
    for _ in range(tick):
        world.apply(agents.exchange(world, world.observe()))
    obs = world.observe()[0]
    cfg_path, obs_path = directory / "config.msgpack", directory / "obs.msgpack"
    setup = served_tree(agent_setups(sc, "lockstep"))
    cfg_path.write_bytes(schema.encode(Config(run="bench-startup", digest=tree_digest(setup), setup=setup)))
    obs_path.write_bytes(schema.encode(obs))
    return cfg_path, obs_path


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    return env


def _cpu_children() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def launch(argv: list[str], n: int = 1) -> dict:
    """Start ``n`` children of ``argv`` together; wall (s) until all wrote their "ready" line
    (children that write one) and until all exited, CPU (s) of all, and the phases the
    children reported."""
    env = _env()
    cpu0 = _cpu_children()
    t0 = time.perf_counter()
    forked = argv[:2] == ["-c", FORKED]
    procs = [subprocess.Popen([sys.executable, *argv], cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                              stdout=subprocess.PIPE, text=True) for _ in range(1 if forked else n)]
    phases, ready = [], None
    for p in procs:
        for _ in range(n if forked else 1):
            line = p.stdout.readline()
            if line.startswith("ready "):
                phases.append(json.loads(line[6:]))
                ready = time.perf_counter() - t0
    for p in procs:
        p.stdout.read()
        if p.wait() != 0:
            raise RuntimeError(f"{' '.join(argv)[:60]}...: exit code {p.returncode}")
    return {"ready": ready, "exit": time.perf_counter() - t0, "cpu": _cpu_children() - cpu0, "phases": phases}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--tick", type=int, default=10, help="the observation's tick (default 10)")
    p.add_argument("--parallel", type=int, default=5, metavar="N", help="agents started together (default 5; 0: none)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        cfg, obs = messages(args.tick, Path(tmp))
        first = ["-c", FIRST_STEP, str(cfg), str(obs)]
        cases = {
            "python -c pass": (["-c", "pass"], 1),
            "agent imports": (["-c", AGENT_IMPORTS], 1),
            "agent first step": (first, 1),
            "world imports": (["-c", WORLD_IMPORTS], 1),
        }
        if args.parallel:
            cases[f"{args.parallel} agents at once"] = (first, args.parallel)
            cases[f"{args.parallel} agents forked"] = (["-c", FORKED, str(cfg), str(obs), str(args.parallel),
                                                        FIRST_STEP], args.parallel)
        launch(*cases["agent first step"])  # warm up (file cache, numba index)
        samples: dict[str, list[dict]] = {k: [] for k in cases}
        for _ in range(args.repeats):
            for name, (child, n) in cases.items():
                samples[name].append(launch(child, n))

    def med(name, key):
        vals = [s[key] for s in samples[name]]
        return None if None in vals else statistics.median(vals)

    base = {key: med("python -c pass", key) for key in ("exit", "cpu")}
    fig: dict = {"repeats": args.repeats, "tick": args.tick, "python": sys.version.split()[0],
                 "dont_write_bytecode": bool(sys.flags.dont_write_bytecode), "cases": {}}
    print(f"start-up: medians over {args.repeats} interleaved repeats, fresh processes; x = / python -c pass")
    print(f"{'':22s} {'to ready':>9s} {'':>7s} {'to exit':>9s} {'':>7s} {'CPU':>9s} {'':>7s}")
    for name in cases:
        r, e, c = med(name, "ready"), med(name, "exit"), med(name, "cpu")
        fig["cases"][name] = {"ready_s": r, "exit_s": e, "cpu_s": c}
        ready = f"{r:8.3f}s {r / base['exit']:6.1f}x" if r is not None else f"{'':9s} {'':7s}"
        print(f"{name:22s} {ready} {e:8.3f}s {e / base['exit']:6.1f}x {c:8.3f}s {c / base['cpu']:6.1f}x")
    rows = [("agent first step", "first_step_phases_s")]
    if args.parallel:
        rows.append((f"{args.parallel} agents forked", "forked_first_step_phases_s"))
    for name, key in rows:
        ph = [d for s in samples[name] for d in s["phases"]]
        split = {k: statistics.median(d[k] for d in ph) for k in ph[0]}
        fig[key] = split
        print(f"{name}, by the child's clock (median per agent): "
              + ", ".join(f"{k} {v * 1e3:.0f} ms" if v >= 0.01 else f"{k} {v * 1e3:.1f} ms" for k, v in split.items()))
    if sys.flags.dont_write_bytecode:
        print("note: PYTHONDONTWRITEBYTECODE is set: every child compiles this checkout's modules from source")
    if args.json:
        Path(args.json).write_text(json.dumps(fig, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
