"""The README's process-fault table and figure ("Process faults" under "Results") from the sweeps
of one scheduled fault (``faults.process.0.*``: kill, freeze for 5 / 20 / 60 s, restart; each
AUV; several fault times; both agents). Reads each sweep's ``sweep.csv`` (world/tools/sweep.py),
prints a Markdown table per fault and agent and writes a heat map of the AUV-AUV violation
ticks (fault kind x fault time, summed over the AUVs) for each agent.

Run: ``python -m bench.process_faults SWEEP_DIR [SWEEP_DIR ...] [--figure PNG]``.
"""

from __future__ import annotations

import argparse
import statistics
import tomllib
from pathlib import Path

import numpy as np

from world.tools.sweep import read_csv

KINDS = ("kill", "freeze 5 s", "freeze 20 s", "freeze 60 s", "restart")
AGENTS = ((False, "paper"), (True, "robust"))


def _fault(run_dir: Path) -> dict:
    """The run's one process fault, from its resolved scenario (varied or ``--set`` alike)."""
    with (run_dir / "scenario.toml").open("rb") as fh:
        [fault] = tomllib.load(fh)["faults"]["process"]
    return fault


def load(dirs: list[str]) -> list[dict]:
    rows = []
    for d in dirs:
        for r in read_csv(Path(d) / "sweep.csv"):
            if r["status"] in ("ran", "reused"):
                f = _fault(Path(d) / r["run_dir"])
                r.update({f"faults.process.0.{k}": v for k, v in f.items()})
                r["kind"] = f"freeze {float(f['for_s']):g} s" if f["action"] == "freeze" else f["action"]
                rows.append(r)
    return rows


def _fmt(x, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def table(rows: list[dict]) -> str:
    times = sorted({float(r["faults.process.0.t_s"]) for r in rows})
    out = ["| fault | agent | runs | runs with 0 AUV-AUV violations | AUV-AUV violation ticks (sum, max) | "
           "obstacle violation ticks (sum) | MAD min (m) | MOD min (m) | CTime reached (median s) | "
           "CTime after the fault (median s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for kind in KINDS:
        for robust, name in AGENTS:
            sel = [r for r in rows if r["kind"] == kind and r["agent.robust"] is robust]
            if not sel:
                continue
            v = [int(r["violations_auv"]) for r in sel]
            ct = [r["ctime_s"] for r in sel if r["ctime_s"] is not None]
            after = [r["ctime_s"] - float(r["faults.process.0.t_s"]) for r in sel
                     if r["ctime_s"] is not None and r["ctime_s"] > float(r["faults.process.0.t_s"])]
            out.append(f"| {kind} | {name} | {len(sel)} | {sum(x == 0 for x in v)} | {sum(v)}, {max(v)} | "
                       f"{sum(int(r['violations_obstacle']) for r in sel)} | {min(r['mad_m'] for r in sel):.1f} | "
                       f"{min(r['mod_m'] for r in sel):.1f} | {len(ct)}/{len(sel)} "
                       f"({_fmt(statistics.median(ct) if ct else None)}) | "
                       f"{_fmt(statistics.median(after) if after else None)} |")
    out.append("")
    out.append(f"fault times (s): {', '.join(f'{t:g}' for t in times)}; AUVs: "
               f"{', '.join(str(a) for a in sorted({int(r['faults.process.0.agent']) for r in rows}))}")
    return "\n".join(out)


def figure(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times = sorted({float(r["faults.process.0.t_s"]) for r in rows})
    kinds = [k for k in KINDS if any(r["kind"] == k for r in rows)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    vmax = max(1, max(int(r["violations_auv"]) for r in rows))
    for ax, (robust, name) in zip(axes, AGENTS):
        grid = np.full((len(kinds), len(times)), np.nan)
        hit = np.zeros_like(grid)
        n = np.zeros_like(grid)
        for r in rows:
            if r["agent.robust"] is not robust:
                continue
            i, j = kinds.index(r["kind"]), times.index(float(r["faults.process.0.t_s"]))
            grid[i, j] = np.nan_to_num(grid[i, j]) + int(r["violations_auv"])
            hit[i, j] += int(r["violations_auv"]) > 0
            n[i, j] += 1
        im = ax.imshow(np.log10(1 + grid), cmap="Reds", vmin=0, vmax=np.log10(1 + vmax * 5), aspect="auto")
        for i in range(len(kinds)):
            for j in range(len(times)):
                if n[i, j]:
                    ax.text(j, i, f"{int(grid[i, j])}\n({int(hit[i, j])}/{int(n[i, j])})", ha="center",
                            va="center", fontsize=8)
        ax.set_xticks(range(len(times)), [f"{t:g}" for t in times])
        ax.set_yticks(range(len(kinds)), kinds)
        ax.set_xlabel("fault time t (s)")
        ax.set_title(f"{name} agent: AUV-AUV violation ticks\n(sum over the 5 AUVs faulted in turn; runs with any)")
    fig.colorbar(im, ax=axes, label="log10(1 + ticks)")
    fig.suptitle("Experiment 3, one process fault per run (inproc)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweeps", nargs="+")
    ap.add_argument("--figure", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = load(args.sweeps)
    print(table(rows))
    if args.figure is not None:
        figure(rows, args.figure)
        print(f"written: {args.figure}")


if __name__ == "__main__":
    main()
