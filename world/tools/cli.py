"""``auvswarm``: the command line (docs/cli.md). Parsing builds a config and calls a
function; the same functions are what the tests call."""

from __future__ import annotations

import atexit
import gc
import os

# An entry point: one OpenBLAS thread (every matrix is tiny, the cores are shared), and no
# garbage collection at exit (registered first, so it runs last; docs/architecture.md "Processes").
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
atexit.register(gc.freeze)

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

from agent.cliargs import EXIT_USAGE, ArgParser, checked, integer, number
from agent.api import ControllerError
from agent.params import CONTROLLER_KINDS
from world.errors import EngineError, RecordingError, ScenarioError
from world.truth.scenario import ENGINES

DEFAULT_SCENARIO = "scenarios/paper_obstacles.toml"

# Table 2 of the paper (Exp. 3).
PAPER_TABLE2 = {
    "proposed": dict(ccost=0.15, ctime_s=702, mod_m=50.02, mad_m=170.45, violations=0, runtime_ms=0.71),
    "lloyd": dict(ccost=396.41, ctime_s=None, mod_m=0.00, mad_m=170.45, violations=4252, runtime_ms=0.20),
    "apf": dict(ccost=5.85, ctime_s=730, mod_m=0.00, mad_m=72.67, violations=6978, runtime_ms=0.21),
    "cbf_only": dict(ccost=396.41, ctime_s=None, mod_m=50.01, mad_m=170.45, violations=0, runtime_ms=0.73),
}


def _default_scenario() -> str:
    """The default scenario, relative to the working directory, else to the checkout."""
    here = Path(DEFAULT_SCENARIO)
    return str(here if here.exists() else Path(__file__).resolve().parents[2] / DEFAULT_SCENARIO)


def load(scenario_path: str, *, overrides: list[str], controller: str | None = None,
         seed: int | None = None, duration: float | None = None):
    """Load a scenario with the CLI's overrides applied (``--controller`` etc. are
    shorthands for ``--set agent.controller=...``)."""
    from world.truth.scenario import load_scenario, shorthand_overrides

    return load_scenario(scenario_path, shorthand_overrides(overrides, controller=controller, seed=seed,
                                                            duration_s=duration))


def run(scenario, *, engine: str, out_dir: str | Path, figures: bool = True,
        progress: bool | None = None, listen: str | None = None, overwrite: bool = False,
        speed: float | None = None, run_id: str | None = None, tls: bool = False,
        credentials_dir: str | None = None, foxglove: tuple[str, int] | None = None, spawn_agents: bool = True,
        startup_timeout_s: float | None = None) -> dict:
    """Run one scenario on ``engine``; write the run directory; return the summary.
    ``listen``, ``speed`` (realtime: simulated s per wall s), ``run_id``, ``tls``,
    ``credentials_dir`` (join files for remote agents and observers), ``spawn_agents`` (false: wait
    for agents started elsewhere) and ``startup_timeout_s`` are for the Zenoh engines;
    ``foxglove`` (host, port) serves the live view (world/tools/viewer/live.py)."""
    if engine not in ENGINES:
        raise ValueError(f"--engine: expected one of {', '.join(ENGINES)}, found {engine!r}")
    view = None
    if foxglove is not None:
        from world.tools.viewer.live import LiveView, ViewSpec

        view = LiveView(ViewSpec.from_scenario(scenario), *foxglove)
    try:
        if engine == "inproc":
            from world.truth.loop import run_inproc

            summary = run_inproc(scenario, out_dir, progress=progress, overwrite=overwrite, view=view)
        else:
            from world.engines import zenoh_engine

            summary = zenoh_engine.run(scenario, out_dir, engine=engine, progress=progress, listen=listen,
                                       overwrite=overwrite, speed=speed, run_id=run_id, tls=tls,
                                       credentials_dir=credentials_dir, view=view, spawn_agents=spawn_agents,
                                       startup_timeout_s=startup_timeout_s)
    finally:
        if view is not None:
            view.close()
    if figures:
        plot_dirs([out_dir])
    return summary


def plot_dirs(run_dirs: list[str | Path], inputs: str | Path | None = None) -> list[Path]:
    """Figures of each run into RUN_DIR/figures/; with ``inputs``, only the applied commands
    of the runs side by side into that file (``comparison_plots.fig_inputs_comparison``)."""
    from world.tools import comparison_plots, plots
    from world.truth.recording import load_run

    if inputs is not None:
        path = Path(inputs)
        path.parent.mkdir(parents=True, exist_ok=True)
        comparison_plots.fig_inputs_comparison([load_run(d) for d in run_dirs]).savefig(path, dpi=plots.DPI)
        return [path]
    return [p for d in run_dirs for p in plots.plot_run(load_run(d), Path(d) / "figures")]


def _fmt(x, nd=2) -> str:
    if x is None:
        return "N/A"
    if isinstance(x, int):
        return str(x)
    if abs(x) != 0 and (abs(x) < 1e-2 or abs(x) >= 1e5):
        return f"{x:.3g}"
    return f"{x:.{nd}f}"


def format_summary(s: dict) -> str:
    return (
        f"{s['controller']} on {s['engine']}: ccost {_fmt(s['ccost'])} (cv {_fmt(s['ccost_cv'])}), "
        f"ctime {_fmt(s['ctime_s'], 1)} s, MOD {_fmt(s['mod_m'])} m, MAD {_fmt(s['mad_m'])} m, "
        f"violations {s['violations']}, runtime {_fmt(s['runtime_ms'], 3)} ms/step, "
        f"wall {s['wall_s']:.1f} s (x{_fmt(s['realtime_factor'], 0)} real time)"
    )


DEFAULTS_KEY = "proposed-defaults"  # table2's run of the proposed method at the defaults


def format_table2(summaries: dict[str, dict]) -> str:
    """Our Table 2 beside the paper's: each method under the paper preset, then the proposed
    method at the defaults (``DEFAULTS_KEY``), if run."""
    from world.tools.comparison_plots import METHOD_LABELS

    cols = [("CCost", "ccost", 2), ("CCost/mean", "ccost_cv", 2), ("CTime (s)", "ctime_s", 1),
            ("MOD (m)", "mod_m", 2), ("MAD (m)", "mad_m", 2), ("Vio.", "violations", 0),
            ("Runtime (ms)", "runtime_ms", 3), ("TV(u) m/s^3", "input_tv_mps3", 2)]
    head = f"{'Method':<16}{'':<7}" + "".join(f"{c[0]:>13}" for c in cols)
    lines = [head, "-" * len(head)]
    for key, s in summaries.items():
        ours = "".join(f"{_fmt(s.get(c[1]), c[2]):>13}" for c in cols)
        if key == DEFAULTS_KEY:
            lines += ["", f"{'Proposed':<16}{'dflt':<7}{ours}", "(dflt: the proposed method at the defaults, "
                      "no preset; the rows above: preset = 'paper')"]
            continue
        paper = PAPER_TABLE2.get(key, {})
        pcv = {"proposed": 0.15 / 908}.get(key)  # the paper's CCost over its R* = 908 (Fig. 3a)
        theirs = "".join(f"{_fmt(pcv if c[1] == 'ccost_cv' else paper.get(c[1]), c[2]):>13}" for c in cols)
        lines.append(f"{METHOD_LABELS.get(key, key):<16}{'ours':<7}{ours}")
        lines.append(f"{'':<16}{'paper':<7}{theirs}")
    return "\n".join(lines)


def table2(*, engine: str, out_dir: str | Path, duration: float | None = None,
           scenario_path: str | None = None, figures: bool = True, progress: bool | None = None,
           overrides: list[str] = ()) -> dict[str, dict]:
    """``auvswarm table2`` (docs/cli.md): the four methods under the paper preset, then the proposed
    method at the defaults; returns {method or DEFAULTS_KEY: summary}."""
    out = Path(out_dir)
    summaries: dict[str, dict] = {}
    for key, method, preset in [(m, m, ["preset=\"paper\""]) for m in CONTROLLER_KINDS] + [(DEFAULTS_KEY, "proposed", [])]:
        sc = load(scenario_path or _default_scenario(), overrides=preset + list(overrides), controller=method,
                  duration=duration)
        summaries[key] = run(sc, engine=engine, out_dir=out / key, figures=False, progress=progress,
                             overwrite=True)
    text = format_table2(summaries)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table2.txt").write_text(text + "\n", encoding="utf-8")
    (out / "table2.json").write_text(json.dumps(summaries, indent=2) + "\n", encoding="utf-8")
    if figures:
        from world.tools import comparison_plots, plots
        from world.truth.recording import load_run

        runs = {m: load_run(out / m) for m in CONTROLLER_KINDS}
        comparison_plots.plot_comparison(runs, out / "figures")
        for m in CONTROLLER_KINDS:
            plots.plot_run(runs[m], out / m / "figures")
    return summaries


def _lazy(module: str, name: str):
    """The argument check ``module.name``, imported when an argument needs it (``bus.zconfig``
    imports zenoh)."""
    def check(text: str):
        return getattr(importlib.import_module(module), name)(text)

    check.__name__ = name
    return check


_endpoint = _lazy("bus.zconfig", "check_endpoint")
_run_id = _lazy("bus.keys", "check_run_id")
_hostport = _lazy("world.tools.viewer.live", "parse_hostport")
_credentials = _lazy("world.tools.viewer.observer", "check_credentials")


def _scenario_arguments(p: argparse.ArgumentParser, set_help: str, *, seed: bool = False) -> None:
    """``--controller``, ``--seed`` (with ``seed``), ``--duration``, ``--set`` and ``--preset``."""
    from world.truth.scenario.presets import PRESETS

    p.add_argument("--controller", default=None, metavar="LAW",
                   help=f"agent.controller: {', '.join(CONTROLLER_KINDS)} or a factory package.module:factory "
                        "(docs/controllers.md)")
    if seed:
        p.add_argument("--seed", type=integer(0), default=None)
    p.add_argument("--duration", type=number(0), default=None, metavar="SECONDS")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=set_help)
    p.add_argument("--preset", choices=tuple(PRESETS), default=None,
                   help="the scenario's top-level preset: 'paper' gives the paper's laws exactly (radial Eq. 33, "
                        "Eq. 38 as printed, the corner push limit, the paper's agent, no relay, no link rows); "
                        "keys the file or --set gives win (docs/scenarios.md)")


def _overrides(args) -> list[str]:
    """``--set`` with ``--preset`` (a scenario key like any other) in front."""
    preset = getattr(args, "preset", None)
    return ([f"preset={json.dumps(preset)}"] if preset else []) + list(args.overrides)


def build_parser() -> argparse.ArgumentParser:
    from world.engines.zenoh_engine import DEFAULT_STARTUP_TIMEOUT_S, STARTUP_TIMEOUT_PER_AGENT_S

    p = ArgParser(prog="auvswarm", description="Heterogeneous AUV swarm coverage with CBF safety "
                                "(Mao et al. 2026), one process per vehicle over Eclipse Zenoh.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("run", help="run one scenario")
    r.add_argument("scenario", nargs="?", default=None, help=f"scenario TOML (default {DEFAULT_SCENARIO})")
    r.add_argument("--engine", choices=ENGINES, default="lockstep",
                   help="lockstep (default: one process per AUV over Zenoh, deterministic), realtime "
                        "(wall clock), inproc (one process, function calls)")
    _scenario_arguments(r, "override a scenario key, e.g. --set faults.channel.dropout=0.3 (repeatable)", seed=True)
    r.add_argument("--out", default=None, metavar="DIR", help="run directory (default runs/<scenario>-<time>)")
    r.add_argument("--no-figures", action="store_true", help="skip the figures")
    r.add_argument("--listen", type=checked(_endpoint), default=None, metavar="ENDPOINT",
                   help="Zenoh engines: the world's listen endpoint, e.g. tcp/0.0.0.0:7447")
    r.add_argument("--speed", type=number(0), default=None, metavar="X",
                   help="realtime engine: simulated seconds per wall second (default run.realtime_speed)")
    r.add_argument("--run-id", "--run", dest="run_id", type=checked(_run_id), default=None, metavar="RUN",
                   help="Zenoh engines: the run id in the key expressions (default <scenario>-<random>)")
    r.add_argument("--agents", choices=("spawn", "external"), default="spawn",
                   help="Zenoh engines: spawn the agent processes (default) or wait for agents started elsewhere "
                        "(auvswarm agent --id K --run RUN --connect ...)")
    r.add_argument("--startup-timeout", dest="startup_timeout_s", type=number(0), default=None, metavar="SECONDS",
                   help=f"Zenoh engines: how long to wait for all agents (default {DEFAULT_STARTUP_TIMEOUT_S:g} s + "
                        f"{STARTUP_TIMEOUT_PER_AGENT_S:g} s per agent)")
    r.add_argument("--overwrite", action="store_true", help="replace an existing recording in --out")
    r.add_argument("--tls", action="store_true",
                   help="Zenoh engines: mutual TLS with certificates of a run CA (--listen tls/HOST:PORT)")
    r.add_argument("--credentials", dest="credentials_dir", default=None, metavar="DIR",
                   help="Zenoh engines: write join files for remote agents and observers to DIR "
                        "(agent-K.json, observer.json; mode 0700)")
    r.add_argument("--foxglove", type=checked(_hostport), default=None, metavar="[HOST:]PORT",
                   help="serve the live view to Foxglove / Lichtblick on ws://HOST:PORT (host default 127.0.0.1; "
                        "the server has no authentication)")

    ex = sub.add_parser("export", help="a recording as an MCAP file for Foxglove / Lichtblick")
    ex.add_argument("run_dir", metavar="RUN_DIR")
    ex.add_argument("--mcap", required=True, metavar="FILE", help="the MCAP file to write")
    ex.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")

    w = sub.add_parser("watch", help="a Zenoh observer of a run (on this or another host) serving its live view")
    w.add_argument("--connect", type=checked(_endpoint), required=True, metavar="ENDPOINT",
                   help="the world's Zenoh endpoint, e.g. tcp/HOST:7447 (its --listen)")
    w.add_argument("--foxglove", type=checked(_hostport), required=True, metavar="[HOST:]PORT",
                   help="serve the live view on ws://HOST:PORT (host default 127.0.0.1; no authentication)")
    w.add_argument("--run", type=checked(_run_id), default=None, metavar="RUN",
                   help="the run id (default: the first run whose world is alive on ENDPOINT)")
    w.add_argument("--credentials", type=checked(_credentials), default=None, metavar="FILE",
                   help="the run's observer identity (join/observer.json of auvswarm run --credentials join/)")
    w.add_argument("--timeout", type=number(0), default=30.0, metavar="SECONDS",
                   help="how long to wait for a run to appear (default 30)")

    a = sub.add_parser("agent", help="one AUV process; --join RUN rejoins a running run")
    from agent.node import add_arguments as _agent_arguments

    _agent_arguments(a)

    t = sub.add_parser("table2", help="the four methods on Experiment 3 under the paper preset and the proposed one "
                                      "at the defaults, beside the paper's Table 2")
    t.add_argument("--engine", choices=ENGINES, default="inproc")
    t.add_argument("--duration", type=number(0), default=None, metavar="SECONDS")
    t.add_argument("--scenario", default=None)
    t.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    t.add_argument("--out", default="runs/table2", metavar="DIR")
    t.add_argument("--no-figures", action="store_true")

    pl = sub.add_parser("plot", help="figures from recordings")
    pl.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    pl.add_argument("--inputs", default=None, metavar="FILE",
                    help="instead: the applied commands of the runs side by side, into FILE (PNG)")

    sw = sub.add_parser("sweep", help="a grid of runs (varied keys x seeds) in parallel; CSV and plots")
    sw.add_argument("scenario", help="scenario TOML")
    sw.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...",
                    help="a scenario key and its values (TOML values), e.g. faults.channel.dropout=0,0.4,0.8 "
                         "or agent.robust=false,true (repeatable: the grid is the cartesian product; none: "
                         "one grid point, the seeds alone, a Monte Carlo)")
    sw.add_argument("--seeds", type=integer(1), required=True, metavar="N", help="seeds per grid point")
    sw.add_argument("--seed-base", type=integer(0), default=1, metavar="B", help="first seed (default 1: seeds 1..N)")
    _scenario_arguments(sw, "override a scenario key at every grid point (repeatable)")
    sw.add_argument("--jobs", type=integer(1), default=None, metavar="J",
                    help="worker processes (default: the usable cores)")
    from world.tools.sweep import check_dask_address

    sw.add_argument("--dask", type=checked(check_dask_address), default=None, metavar="ADDRESS",
                    help="run the grid on a Dask cluster: its scheduler (tls://HOST:8786, TLS from Dask's "
                         "configuration) or 'local' (a LocalCluster of --jobs workers on 127.0.0.1, temporary TLS)")
    sw.add_argument("--out", required=True, metavar="DIR",
                    help="sweep directory (sweep.csv, sweep.json, runs/, figures/); rerun to resume")
    sw.add_argument("--no-figures", action="store_true", help="skip the figures")

    from world.tools import chaos as _chaos

    ch = sub.add_parser("chaos", help="deterministic simulation testing: each seed draws a scenario with faults, "
                                      "runs it and checks the invariants; failures shrunk to regression files")
    ch.add_argument("--seeds", type=integer(1), required=True, metavar="N", help="how many seeds")
    ch.add_argument("--seed-base", type=integer(0), default=1, metavar="B", help="first seed (default 1: seeds 1..N)")
    ch.add_argument("--jobs", type=integer(1), default=None, metavar="J",
                    help="worker processes (default: the usable cores)")
    ch.add_argument("--dask", type=checked(check_dask_address), default=None, metavar="ADDRESS",
                    help="run the seeds on a Dask cluster, as auvswarm sweep --dask (docs/sweeps.md)")
    ch.add_argument("--out", required=True, metavar="DIR",
                    help="chaos directory (chaos.csv, results/, scenarios/, runs/ of failing seeds); rerun to resume")
    ch.add_argument("--lockstep-rate", type=_rate, default=_chaos.LOCKSTEP_RATE, metavar="P",
                    help="share of the seeds also run on lockstep (its trajectory_sha256 equal to inproc's)")
    ch.add_argument("--realtime-rate", type=_rate, default=_chaos.REALTIME_RATE, metavar="P",
                    help=f"share of the seeds with N <= {_chaos.REALTIME_MAX_N} also run on realtime (the safety "
                         "invariants only)")
    ch.add_argument("--shrink-max", type=integer(0), default=2, metavar="K",
                    help="failing seeds shrunk per invariant, the cheapest first (0: none)")
    ch.add_argument("--shrink-budget", type=integer(1), default=60, metavar="RUNS",
                    help="most runs one shrink makes")
    ch.add_argument("--regressions", default=None, metavar="DIR",
                    help="where the shrunk failures go as regression files (default OUT/regressions; the "
                         "repository's: tests/regressions)")
    ch.add_argument("--keep-runs", action="store_true", help="keep the run directories of passing seeds too")
    ch.add_argument("--report", default=None, metavar="FILE",
                    help="write the tallies as markdown into FILE between its chaos-results markers "
                         "(docs/chaos.md)")
    return p


def _rate(text: str) -> float:
    """An argparse type: a probability in [0, 1]."""
    v = number(0, exclusive=False)(text)
    if v > 1.0:
        raise argparse.ArgumentTypeError(f"expected a number in [0, 1], found {text}")
    return v


def _oneline(exc: BaseException) -> str:
    """An unexpected exception as one line (``AUVSWARM_TRACEBACK=1`` shows the traceback)."""
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return f"{type(exc).__name__}: {exc}"


def main(argv: list[str] | None = None) -> int:
    """The ``auvswarm`` command; returns the exit code (docs/cli.md "Errors and exit codes"; 1 also
    for a failed sweep point and a chaos seed that broke an invariant)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            path = args.scenario or _default_scenario()
            sc = load(path, overrides=_overrides(args), controller=args.controller, seed=args.seed,
                      duration=args.duration)
            out = args.out or f"runs/{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
            zenoh_only = [f"--{k.replace('_', '-')}" for k in ("listen", "speed", "run_id") if getattr(args, k)]
            zenoh_only += ["--agents"] * (args.agents != "spawn") + ["--startup-timeout"] * bool(args.startup_timeout_s)
            if args.engine == "inproc" and zenoh_only:
                parser.error(f"{', '.join(zenoh_only)}: expected only with --engine lockstep or realtime, "
                             "found --engine inproc")
            from world.truth.recording import check_new_run_dir

            check_new_run_dir(out, overwrite=args.overwrite, name="--out")
            summary = run(sc, engine=args.engine, out_dir=out, figures=not args.no_figures, listen=args.listen,
                          speed=args.speed, run_id=args.run_id, tls=args.tls, overwrite=args.overwrite,
                          credentials_dir=args.credentials_dir, foxglove=args.foxglove,
                          spawn_agents=args.agents == "spawn", startup_timeout_s=args.startup_timeout_s)
            print(format_summary(summary))
            print(f"run directory: {out}")
            return 0
        if args.command == "table2":
            sums = table2(engine=args.engine, out_dir=args.out, duration=args.duration,
                          scenario_path=args.scenario, figures=not args.no_figures, overrides=args.overrides)
            print(format_table2(sums))
            print(f"written: {args.out}/table2.txt, {args.out}/figures/")
            return 0
        if args.command == "agent":
            from agent.node import main as agent_main, options_from_args

            try:
                opts, join = options_from_args(args)
            except ValueError as exc:
                parser.error(str(exc))
            return agent_main(opts, join=join)
        if args.command == "export":
            from world.tools.viewer.mcap import export_mcap

            res = export_mcap(args.run_dir, args.mcap, overwrite=args.overwrite)
            print(f"written: {res['path']} ({res['ticks']} ticks, {res['bytes'] / 1e6:.1f} MB)")
            return 0
        if args.command == "watch":
            from world.tools.viewer.observer import watch

            if args.credentials is not None and args.run not in (None, args.credentials.run):
                parser.error(f"--run: expected the run of --credentials, {args.credentials.run!r}, found {args.run!r}")
            res = watch(args.connect, args.foxglove, run=args.run, credentials=args.credentials,
                        timeout_s=args.timeout)
            print(f"watched run {res['run']}: {res['frames']} ticks")
            return 0
        if args.command == "plot":
            for f in plot_dirs(args.run_dirs, inputs=args.inputs):
                print(f)
            return 0
        if args.command == "sweep":
            from world.tools.sweep import sweep

            res = sweep(args.scenario, vary=args.vary, seeds=args.seeds, seed_base=args.seed_base,
                        controller=args.controller, duration_s=args.duration, overrides=_overrides(args),
                        jobs=args.jobs, out_dir=args.out, figures=not args.no_figures, dask=args.dask)
            print(f"sweep: {len(res.points)} runs ({res.ran} ran, {res.reused} reused, {res.failed} failed) "
                  f"in {res.wall_s:.1f} s")
            print(f"written: {res.csv_path}, {res.json_path}" + (f", {args.out}/figures/" if res.figures else ""))
            return 1 if res.failed else 0
        if args.command == "chaos":
            from world.tools.chaos import chaos, format_tallies

            if args.report and not Path(args.report).resolve().parent.is_dir():  # before hours of seeds
                parser.error(f"--report: expected a file in an existing directory, found {args.report}")

            res = chaos(seeds=args.seeds, seed_base=args.seed_base, jobs=args.jobs, dask=args.dask, out_dir=args.out,
                        lockstep_rate=args.lockstep_rate, realtime_rate=args.realtime_rate,
                        shrink_max=args.shrink_max, shrink_budget=args.shrink_budget,
                        regressions_dir=args.regressions, keep_runs=args.keep_runs)
            engines = {e: sum(1 for r in res.rows if e in r["engines"].split("+")) for e in ("inproc", "lockstep",
                                                                                              "realtime")}
            print(f"chaos: {len(res.rows)} seeds ({res.ran} ran, {res.reused} reused, {res.errors} failed to run) in "
                  f"{res.wall_s:.1f} s; engines: " + ", ".join(f"{e} {c}" for e, c in engines.items()))
            print(format_tallies(res.tallies))
            for s in res.shrinks:
                print(f"regression: {s['path']} ({s['invariant']}, seed {s['seed']}, {s['runs']} runs)")
            print(f"written: {res.csv_path}")
            if args.report:
                from world.tools.chaos import report_markdown, write_report

                flags = [f"--seeds {args.seeds}"] + ([f"--seed-base {args.seed_base}"] if args.seed_base != 1 else [])
                flags += [f"--lockstep-rate {args.lockstep_rate:g}", f"--realtime-rate {args.realtime_rate:g}"]
                write_report(args.report, report_markdown(res, "auvswarm chaos " + " ".join(flags)))
                print(f"written: {args.report}")
            return 1 if res.failures else 0
        parser.print_help()
        return 0
    except (Exception, KeyboardInterrupt) as exc:
        return fail(exc)


def fail(exc: BaseException, prog: str = "auvswarm", *, files: bool = True) -> int:
    """The exit code of ``exc`` out of ``prog``'s main, told on one line (docs/cli.md "Errors and exit
    codes"): 2 bad input, 1 a run that failed or a bug, 130 interrupted; ``files``: an ``OSError``
    naming a file is bad input."""
    if isinstance(exc, KeyboardInterrupt):
        msg, code = "interrupted", 130
    elif isinstance(exc, ScenarioError):
        msg, code = f"scenario error: {exc}", EXIT_USAGE
    elif isinstance(exc, ControllerError):  # a user's factory that raised (agent.api)
        msg, code = str(exc), EXIT_USAGE
    elif isinstance(exc, (RecordingError, EngineError)):  # --out, RUN_DIR; a run that started
        msg, code = str(exc), EXIT_USAGE if isinstance(exc, RecordingError) else 1
    elif files and isinstance(exc, OSError) and exc.filename is not None:
        msg, code = _oneline(exc), EXIT_USAGE
    else:
        if os.environ.get("AUVSWARM_TRACEBACK"):
            raise exc
        msg, code = f"unexpected error (AUVSWARM_TRACEBACK=1 shows where): {_oneline(exc)}", 1
    print(f"{prog}: {msg}", file=sys.stderr)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
