"""Run one benchmark on this checkout and on an earlier commit, interleaved: medians and ratios.

    python bench/against.py REV [--rounds 3] [--key NAME ...] -- SCRIPT [ARGS ...]

e.g. ``python bench/against.py 3074691 -- bench/engines.py --duration 150`` or
``python bench/against.py 3074691 --rounds 5 -- bench/control.py``.

REV is checked out into a temporary git worktree (removed afterwards), and this checkout's
``bench/`` is copied over the worktree's, so both sides run the *same* benchmark code on their
own packages (agent, bus, world, faults, scenarios). SCRIPT must accept ``--json FILE`` and write
its figures there as one JSON object (nested objects are flattened to ``a.b`` keys). The rounds
alternate between the two trees (new, old, new, old, ...), so a load that comes and goes on the
machine hits both alike. ``--new-arg ARG`` (repeatable) is added to this checkout's runs only:
``--new-arg=--set --new-arg=preset=paper`` compares the paper's laws here with an older tree
whose defaults were those laws. Printed for every numeric figure (or only the ``--key`` ones): the
median on each side, the ratio new / old, and the spread of the rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _flatten(d: dict, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, name + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[name] = float(v)
    return out


def _run(tree: Path, script: str, args: list[str], out: Path) -> dict[str, float]:
    cmd = [sys.executable, str(tree / script), *args, "--json", str(out)]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    p = subprocess.run(cmd, cwd=tree, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"bench/against.py: {script} in {tree.name}: expected exit code 0, found "
                         f"{p.returncode}; its stderr:\n{p.stderr[-2000:]}")
    return _flatten(json.loads(out.read_text(encoding="utf-8")))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        print("bench/against.py: expected 'REV [options] -- SCRIPT [ARGS]', found no '--'", file=sys.stderr)
        return 2
    cut = argv.index("--")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rev", help="the commit to compare against (anything git rev-parse takes)")
    p.add_argument("--rounds", type=int, default=3, help="runs on each side (default 3)")
    p.add_argument("--key", action="append", default=[], help="print only these figures")
    p.add_argument("--new-arg", action="append", default=[], metavar="ARG",
                   help="an argument for this checkout's runs only (repeatable), e.g. --new-arg=--set "
                        "--new-arg=preset=paper so that it runs the laws an older tree ran by default")
    opts = p.parse_args(argv[:cut])
    if not argv[cut + 1:]:
        print("bench/against.py: expected a SCRIPT after '--', found nothing", file=sys.stderr)
        return 2
    script, args = argv[cut + 1], argv[cut + 2:]
    if opts.rounds < 1:
        print(f"bench/against.py: --rounds: expected >= 1, found {opts.rounds}", file=sys.stderr)
        return 2
    rev = subprocess.run(["git", "rev-parse", "--verify", opts.rev + "^{commit}"], cwd=REPO,
                         capture_output=True, text=True)
    if rev.returncode != 0:
        print(f"bench/against.py: rev: expected a commit, found {opts.rev!r}", file=sys.stderr)
        return 2
    sha = rev.stdout.strip()
    with tempfile.TemporaryDirectory(prefix="bench-against-") as tmp:
        old = Path(tmp) / f"old-{sha[:10]}"
        subprocess.run(["git", "worktree", "add", "--detach", "--quiet", str(old), sha], cwd=REPO, check=True)
        try:
            shutil.rmtree(old / "bench", ignore_errors=True)
            shutil.copytree(REPO / "bench", old / "bench", ignore=shutil.ignore_patterns("__pycache__"))
            runs: dict[str, list[dict[str, float]]] = {"new": [], "old": []}
            for r in range(opts.rounds):
                for side, tree, extra in (("new", REPO, opts.new_arg), ("old", old, [])):
                    runs[side].append(_run(tree, script, [*args, *extra], Path(tmp) / f"{side}-{r}.json"))
                    print(f"round {r + 1}/{opts.rounds} {side} done", file=sys.stderr, flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=REPO, capture_output=True)
    keys = opts.key or [k for k in runs["new"][0] if all(k in d for d in runs["new"] + runs["old"])]
    print(f"{script} {' '.join(args)}: this checkout (new) against {sha[:10]} (old), "
          f"{opts.rounds} interleaved rounds each; medians, ratio new/old, [min, max] of the rounds")
    width = max(len(k) for k in keys) if keys else 0
    for k in keys:
        new = [d[k] for d in runs["new"] if k in d]
        old_v = [d[k] for d in runs["old"] if k in d]
        if not new or not old_v:
            print(f"  {k:<{width}}  missing on one side")
            continue
        mn, mo = statistics.median(new), statistics.median(old_v)
        ratio = f"{mn / mo:7.3f}" if mo else "    n/a"
        print(f"  {k:<{width}}  new {mn:12.5g} [{min(new):.4g}, {max(new):.4g}]  "
              f"old {mo:12.5g} [{min(old_v):.4g}, {max(old_v):.4g}]  ratio {ratio}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
