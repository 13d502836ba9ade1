"""``python -m world ARGS``: ``auvswarm run ARGS`` (docs/cli.md), the world process of a run; with
``--agents external`` it waits for agents started elsewhere (``auvswarm agent --id K --run RUN
--connect ...``)."""

from __future__ import annotations

import sys

from world.tools.cli import main as cli_main


def main(argv: list[str] | None = None) -> int:
    return cli_main(["run", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
