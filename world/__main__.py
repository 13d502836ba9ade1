"""``python -m world SCENARIO --engine lockstep|realtime ...``: the world process of a Zenoh
run. ``--agents spawn`` (default) launches its N agents, as ``auvswarm run``; ``--agents
external`` waits for agents started elsewhere (``auvswarm agent --id K --run RUN --connect ...``)."""

from __future__ import annotations

import sys
import time

from agent.cliargs import ArgParser, checked, integer, number
from world.engines import zenoh_engine
from world.tools.cli import _default_scenario, _endpoint, _run_id, fail, format_summary, load
from world.truth.recording import check_new_run_dir


def build_parser() -> ArgParser:
    p = ArgParser(prog="python -m world", description="The world process of a Zenoh run.")
    p.add_argument("scenario", nargs="?", default=None, help="scenario TOML (default the paper's Exp. 3)")
    p.add_argument("--engine", choices=zenoh_engine.ENGINES, default="lockstep")
    p.add_argument("--speed", type=number(0), default=None, metavar="X",
                   help="realtime: simulated seconds per wall second (default run.realtime_speed)")
    p.add_argument("--controller", default=None)
    p.add_argument("--seed", type=integer(0), default=None)
    p.add_argument("--duration", type=number(0), default=None, metavar="SECONDS")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--run", dest="run_id", type=checked(_run_id), default=None, metavar="RUN", help="run id (default <scenario>-<random>)")
    p.add_argument("--listen", type=checked(_endpoint), default=None, metavar="ENDPOINT", help="default tcp/127.0.0.1:<free port>")
    p.add_argument("--tls", action="store_true", help="mutual TLS with certificates of a run CA (--listen tls/...)")
    p.add_argument("--credentials", dest="credentials_dir", default=None, metavar="DIR",
                   help="write the join files of the run's agents and observer to DIR (mode 0700)")
    p.add_argument("--agents", choices=("spawn", "external"), default="spawn",
                   help="spawn the agent processes (default) or wait for agents started elsewhere")
    p.add_argument("--startup-timeout", dest="startup_timeout_s", type=number(0), default=None, metavar="SECONDS",
                   help=f"how long to wait for all agents (default {zenoh_engine.DEFAULT_STARTUP_TIMEOUT_S:g} s + "
                        f"{zenoh_engine.STARTUP_TIMEOUT_PER_AGENT_S:g} s per agent)")
    p.add_argument("--out", default=None, metavar="DIR")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording in --out")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    try:
        sc = load(args.scenario or _default_scenario(), overrides=args.overrides, controller=args.controller,
                  seed=args.seed, duration=args.duration)
        out = args.out or f"runs/{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
        check_new_run_dir(out, overwrite=args.overwrite, name="--out")
        summary = zenoh_engine.run(sc, out, engine=args.engine, listen=args.listen, speed=args.speed,
                                   run_id=args.run_id, spawn_agents=args.agents == "spawn",
                                   startup_timeout_s=args.startup_timeout_s, overwrite=args.overwrite,
                                   tls=args.tls, credentials_dir=args.credentials_dir)
    except (Exception, KeyboardInterrupt) as exc:  # one line, see world.tools.cli.main
        return fail(exc, "world", files=False)
    print(format_summary(summary))
    print(f"run directory: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
