"""``python -m agent --id K --run RUN --connect tcp/HOST:PORT``: one AUV process
(``agent.node``). ``--join RUN`` instead of ``--run`` rejoins a running run."""

from __future__ import annotations

import os
import sys


def _die_with_launcher_from_the_start() -> None:
    """Started by a launcher (``--parent PID`` = our parent): die with it from before the imports
    below, which take seconds on a loaded machine (``agent.node`` asks again after parsing)."""
    argv = sys.argv[1:]
    if "--parent" not in argv:
        return
    try:
        pid = int(argv[argv.index("--parent") + 1])
    except (ValueError, IndexError):
        return  # argparse reports it below
    from agent.cliargs import die_with_parent

    die_with_parent(pid)


if __name__ == "__main__":
    _die_with_launcher_from_the_start()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads; see world/tools/cli.py
    import atexit
    import gc

    atexit.register(gc.freeze)  # no garbage collection at exit (0.15 s of CPU), see world/tools/cli.py

from agent.cliargs import ArgParser  # noqa: E402
from agent.node import add_arguments, main, options_from_args  # noqa: E402


def cli(argv: list[str] | None = None) -> int:
    p = ArgParser(prog="python -m agent", description="One AUV process of an auvswarm run.")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        opts, join = options_from_args(args)
    except ValueError as exc:
        p.error(str(exc))
    return main(opts, join=join)


if __name__ == "__main__":
    sys.exit(cli())
