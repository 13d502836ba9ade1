"""``python -m agent --id K --run RUN --connect tcp/HOST:PORT``: one AUV process
(``agent.node``). ``--join RUN`` instead of ``--run`` rejoins a running run."""

from __future__ import annotations

import argparse
import sys

from agent.node import add_arguments, main, options_from_args


def cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agent", description="One AUV process of an auvswarm run.")
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        opts, join = options_from_args(args)
    except ValueError as exc:
        p.error(str(exc))
    return main(opts, join=join)


if __name__ == "__main__":
    sys.exit(cli())
