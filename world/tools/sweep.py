"""``auvswarm sweep``: a grid of runs (docs/sweeps.md "The sweep directory": the grid, the
layout of ``OUT``, resuming, failed runs). The runs go to ``world.tools.sweep_pools`` (a spawn
process pool or a Dask cluster), one in-process run per task. Light at import time (no
numpy): spawn workers import it first and pin the numeric libraries to one thread."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from world.errors import ScenarioError
from world.truth.scenario import parse_value
from world.tools.sweep_plots import MAIN_METRICS
from world.tools import sweep_pools as pools
from world.tools.sweep_pools import check_dask_address

__all__ = ["GridPoint", "SweepResult", "build_grid", "check_dask_address", "format_value", "parse_vary",
           "parse_value", "split_values", "sweep", "MAIN_METRICS"]

CSV_FILE = "sweep.csv"
JSON_FILE = "sweep.json"
RUNS_DIR = "runs"
FIGURES_DIR = "figures"


# Summary keys that are not per-run scalars (lists) and stay out of the CSV.
_NON_SCALAR = ("ratios_final", "areas_final", "agents_lost", "process_events")
# Summary keys written right after the grid columns, in this order.
_LEAD_METRICS = ("violations", "violations_auv", "violations_obstacle", "ccost", "ccost_cv", "ctime_s",
                 "mod_m", "mad_m", "runtime_ms", "input_tv_mps3", "input_reversals", "input_energy", "delivery_ratio", "packet_age_mean_s",
                 "packet_age_max_s", "info_age_mean_s", "info_age_max_s", "coverage_sensed", "packet_bytes_mean", "wall_s")


# ----------------------------------------------------------------------------- the grid

def split_values(text: str) -> list[str]:
    """Split ``V1,V2,...`` on the commas outside brackets, braces and quotes, so a value
    may be a TOML array or inline table (``[1, 2],[3, 4]``)."""
    out: list[str] = []
    depth, quote, cur = 0, "", []
    for ch in text:
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


def format_value(v: Any, *, toml: bool = False) -> str:
    """A value as written in the CSV and the run directory names: TOML spelling for booleans and
    arrays, the bare text for strings, ``repr`` for floats, empty for ``None``, JSON for tables.
    ``toml``: as a ``--set`` value (strings quoted, tables inline, e.g. ``{pattern = [1, 2]}``)."""
    if isinstance(v, str):
        return json.dumps(v) if toml else v
    if isinstance(v, dict):
        if not toml:
            return json.dumps(v, sort_keys=True)
        return "{" + ", ".join(f"{k if re.fullmatch(r'[A-Za-z0-9_-]+', k) else json.dumps(k)} = "
                               f"{format_value(x, toml=True)}" for k, x in v.items()) + "}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(json.dumps(x) if isinstance(x, str) else format_value(x, toml=toml) for x in v) + "]"
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def parse_vary(specs: Sequence[str]) -> list[tuple[str, list[Any]]]:
    """``["KEY=V1,V2", ...]`` -> ``[(KEY, [v1, v2]), ...]``; raises :class:`ScenarioError`
    for a malformed spec, an empty value, a repeated key or a value repeated in one key.
    Keys are checked against the schema later, by :func:`build_grid`."""
    out: list[tuple[str, list[Any]]] = []
    seen: set[str] = set()
    for spec in specs:
        if "=" not in spec:
            raise ScenarioError(f"--vary: expected KEY=V1,V2,..., found {spec!r}")
        key, raw = spec.split("=", 1)
        key = key.strip()
        if not key or any(not p for p in key.split(".")):
            raise ScenarioError(f"--vary: expected KEY=V1,V2,... with a dotted KEY, found {spec!r}")
        if key == "seed":
            raise ScenarioError("--vary seed: expected the seeds from --seeds / --seed-base, found seed in --vary",
                                key="seed")
        if key in seen:
            raise ScenarioError(f"--vary {key}: expected each key once, found it twice", key=key)
        seen.add(key)
        texts = split_values(raw)
        if any(not t for t in texts):
            raise ScenarioError(f"--vary {key}: expected a comma-separated list of values, found {raw!r}", key=key)
        values = [parse_value(t) for t in texts]
        spelled = [format_value(v) for v in values]
        for i, s in enumerate(spelled):
            if s in spelled[:i]:
                raise ScenarioError(f"--vary {key}: expected distinct values, found {s} twice", key=key)
        out.append((key, values))
    return out


@dataclasses.dataclass(frozen=True, slots=True)
class GridPoint:
    """One run of the sweep: ``params`` maps each varied key to its value."""

    index: int
    params: tuple[tuple[str, Any], ...]
    seed: int
    overrides: tuple[str, ...]
    digest: str
    run_dir: str  # relative to the sweep directory

    @property
    def params_dict(self) -> dict[str, Any]:
        return dict(self.params)


def _slug(params: Sequence[tuple[str, Any]], seed: int) -> str:
    """``dropout=0.3_robust=true_seed=2``: the last part of each key, unless two varied
    keys share it; characters outside ``[A-Za-z0-9._=+-]`` become ``-``."""
    lasts = [k.rsplit(".", 1)[-1] for k, _ in params]
    parts = [f"{last if lasts.count(last) == 1 else k}={format_value(v)}" for (k, v), last in zip(params, lasts)]
    return re.sub(r"[^A-Za-z0-9._=+-]+", "-", "_".join([*parts, f"seed={seed}"]))[:120]


def build_grid(scenario_path: str | Path, vary: Sequence[tuple[str, Sequence[Any]]], seeds: Sequence[int], *,
               controller: str | None = None, duration_s: float | None = None,
               overrides: Sequence[str] = ()) -> list[GridPoint]:
    """Every grid point, loaded and validated (the scenario's :class:`ScenarioError`
    propagates unchanged, naming the key). Order: the product of the varied values,
    first key slowest, then the seeds."""
    import itertools

    from world.truth.scenario import digest, load_scenario, shorthand_overrides

    base = shorthand_overrides(overrides, controller=controller, duration_s=duration_s)
    keys = [k for k, _ in vary]
    combos = list(itertools.product(*[list(vs) for _, vs in vary])) if vary else [()]
    total = len(combos) * len(seeds)
    width = max(4, len(str(total - 1)))
    points: list[GridPoint] = []
    for combo in combos:
        params = tuple(zip(keys, combo))
        for seed in seeds:
            ov = tuple(base + [f"{k}={format_value(v, toml=True)}" for k, v in params] + [f"seed={int(seed)}"])
            sc = load_scenario(scenario_path, ov)
            idx = len(points)
            points.append(GridPoint(index=idx, params=params, seed=int(seed), overrides=ov, digest=digest(sc),
                                    run_dir=f"{RUNS_DIR}/{idx:0{width}d}-{_slug(params, int(seed))}"))
    return points


# ----------------------------------------------------------------------------- rows

def _scalar_keys(summary: dict) -> list[str]:
    return [k for k, v in summary.items()
            if k not in _NON_SCALAR and k != "seed" and (v is None or isinstance(v, (bool, int, float, str)))]


def _columns(keys: Sequence[str], summary_keys: Sequence[str]) -> list[str]:
    lead = [k for k in _LEAD_METRICS if k in summary_keys]
    rest = [k for k in summary_keys if k not in lead]
    return ["index", *keys, "seed", "status", "error", *lead, *rest, "run_dir"]


def _row(point: GridPoint, *, status: str, summary: dict | None = None, error: str = "") -> dict[str, Any]:
    row: dict[str, Any] = {"index": point.index, **point.params_dict, "seed": point.seed, "status": status,
                           "error": error, "run_dir": point.run_dir}
    if summary is not None:
        row.update({k: summary[k] for k in _scalar_keys(summary)})
    return row


class _CsvSink:
    """``sweep.csv`` written as rows arrive (append + flush + fsync-free), the header
    from ``columns`` or else from the first row that has a summary; rows that come before
    it wait in memory."""

    def __init__(self, path: Path, keys: Sequence[str], columns: list[str] | None = None):
        self.path = path
        self.keys = list(keys)
        self.columns: list[str] | None = None
        self._pending: list[dict] = []
        self._fh = None
        self._writer = None
        if columns is not None:
            self._open(columns)

    def _open(self, columns: list[str]) -> None:
        self.columns = columns
        self._fh = self.path.open("w", newline="", encoding="utf-8")
        self._writer = csv.DictWriter(self._fh, columns, extrasaction="ignore")
        self._writer.writeheader()
        for r in self._pending:
            self._write(r)
        self._pending.clear()

    def add(self, row: dict, summary: dict | None) -> None:
        if self.columns is None:
            if summary is None:
                self._pending.append(row)
                return
            self._open(_columns(self.keys, _scalar_keys(summary)))
        self._write(row)

    def _write(self, row: dict) -> None:
        self._writer.writerow({k: "" if isinstance(v, float) and not math.isfinite(v) else format_value(v)
                               for k, v in row.items()})
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def write_csv(path: Path, rows: Sequence[dict], keys: Sequence[str]) -> None:
    """The final ``sweep.csv``: sorted by grid index, columns from every row's summary
    (atomic: temp file + rename)."""
    fixed = {"index", *keys, "seed", "status", "error", "run_dir"}
    summary_keys = list(dict.fromkeys(k for r in rows for k in r if k not in fixed))  # in order of appearance
    tmp = path.with_suffix(".csv.tmp")
    sink = _CsvSink(tmp, keys, _columns(keys, summary_keys))
    for r in sorted(rows, key=lambda r: r["index"]):
        sink.add(r, None)
    sink.close()
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- the sweep

@dataclasses.dataclass(frozen=True, slots=True)
class SweepResult:
    """What :func:`sweep` did. ``rows`` sorted by grid index."""

    out_dir: Path
    rows: list[dict]
    points: list[GridPoint]
    ran: int
    reused: int
    failed: int
    csv_path: Path
    json_path: Path
    figures: list[Path]
    wall_s: float


def _say(msg: str, bar) -> None:
    (print if bar is None else bar.write)(msg, file=sys.stderr)  # tqdm's write keeps the bar below


def _reusable(out: Path, point: GridPoint) -> dict | None:
    from world.truth.recording import read_summary

    try:
        summary = read_summary(out / point.run_dir)
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) and summary.get("scenario_digest") == point.digest else None


def sweep(scenario_path: str | Path, *, vary: Sequence[str] | Sequence[tuple[str, Sequence[Any]]], seeds: int,
          out_dir: str | Path, seed_base: int = 1, controller: str | None = None,
          duration_s: float | None = None, overrides: Sequence[str] = (), jobs: int | None = None,
          progress: bool | None = None, figures: bool = True, dask: str | None = None,
          log: Callable[[str], None] | None = None) -> SweepResult:
    """Run the grid ``vary`` x seeds of ``scenario_path`` (docs/sweeps.md, the flags: docs/cli.md).
    ``vary``: ``"KEY=V1,V2"`` strings or ``(KEY, values)`` pairs; ``seeds``: how many, from
    ``seed_base``; ``overrides``, ``controller`` and ``duration_s`` go first, then the varied keys, then the seed."""
    t0 = time.perf_counter()
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds: expected an integer >= 1, found {seeds!r}")
    if isinstance(seed_base, bool) or not isinstance(seed_base, int) or seed_base < 0:
        raise ValueError(f"seed_base: expected an integer >= 0, found {seed_base!r}")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"jobs: expected an integer >= 1 or None, found {jobs!r}")
    if dask is not None:
        check_dask_address(dask)
    if vary and all(isinstance(v, str) for v in vary):
        grid_vary = parse_vary(list(vary))  # type: ignore[arg-type]
    else:
        grid_vary = [(str(k), list(vs)) for k, vs in vary]  # type: ignore[misc]
        parse_vary([f"{k}={','.join(format_value(v, toml=True) for v in vs)}" for k, vs in grid_vary])
    keys = [k for k, _ in grid_vary]
    seed_list = list(range(seed_base, seed_base + seeds))
    scenario_path = str(scenario_path)
    points = build_grid(scenario_path, grid_vary, seed_list, controller=controller, duration_s=duration_s,
                        overrides=overrides)

    out = Path(out_dir)
    (out / RUNS_DIR).mkdir(parents=True, exist_ok=True)
    json_path = out / JSON_FILE
    definition = {
        "scenario": scenario_path,
        "vary": [{"key": k, "values": vs} for k, vs in grid_vary],
        "seeds": seed_list,
        "controller": controller,
        "duration_s": duration_s,
        "overrides": list(overrides),
        "points": [{"index": p.index, "params": p.params_dict, "seed": p.seed, "digest": p.digest,
                    "run_dir": p.run_dir} for p in points],
    }
    json_path.write_text(json.dumps(definition, indent=2) + "\n", encoding="utf-8")

    csv_path = out / CSV_FILE
    sink = _CsvSink(csv_path, keys)
    rows: dict[int, dict] = {}
    todo: list[GridPoint] = []
    for p in points:
        summary = _reusable(out, p)
        if summary is None:
            todo.append(p)
        else:
            rows[p.index] = _row(p, status="reused", summary=summary)
            sink.add(rows[p.index], summary)

    from world.truth.loop import progress_bar

    bar = progress_bar(progress, total=len(points), initial=len(points) - len(todo), unit="run", dynamic_ncols=True)
    say = log or (lambda m: _say(m, bar))
    if rows:
        say(f"sweep: {len(rows)} of {len(points)} runs already done (summary.json with the same scenario "
            f"digest), not rerun")
    if jobs is None:
        jobs = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    n_jobs = max(1, min(jobs, len(todo) or 1))
    failed = 0
    try:
        if todo:
            failed = _execute(todo, out, scenario_path, n_jobs, rows, sink, bar, say, dask)
    finally:
        if bar is not None:
            bar.close()
        sink.close()
    ordered = [rows[p.index] for p in points]
    write_csv(csv_path, ordered, keys)
    figs: list[Path] = []
    if figures:
        from world.tools.sweep_plots import plot_sweep

        figs = plot_sweep(ordered, keys, out / FIGURES_DIR,
                          title=_title(scenario_path, controller, duration_s, len(seed_list)))
    if failed:
        say(f"sweep: {failed} of {len(points)} runs failed (status 'error' in {CSV_FILE})")
    return SweepResult(out_dir=out, rows=ordered, points=points, ran=len(todo) - failed,
                       reused=len(points) - len(todo), failed=failed, csv_path=csv_path, json_path=json_path,
                       figures=figs, wall_s=time.perf_counter() - t0)


def _title(scenario_path: str, controller: str | None, duration_s: float | None, n_seeds: int) -> str:
    parts = [Path(scenario_path).stem]
    if controller:
        parts.append(controller)
    if duration_s is not None:
        parts.append(f"{duration_s:g} s")
    parts.append(f"{n_seeds} seed{'s' if n_seeds != 1 else ''}")
    return ", ".join(parts)


def _execute(todo: list[GridPoint], out: Path, scenario_path: str, n_jobs: int,
             rows: dict[int, dict], sink: _CsvSink, bar, say, dask: str | None = None) -> int:
    """Run ``todo`` in a spawn pool or on a Dask cluster; fill ``rows`` as runs complete;
    return the number of failed runs."""
    from concurrent.futures import FIRST_COMPLETED, wait

    failed = 0
    base = out.resolve()
    with (pools.local_pool(n_jobs) if dask is None else pools.dask_pool(dask, n_jobs, say)) as (pool, stalled, stop):
        futures = {pool.submit(pools.run_point, scenario_path, p.overrides, str(base / p.run_dir)): p for p in todo}
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, timeout=pools.WATCH_S if dask is not None else None,
                                     return_when=FIRST_COMPLETED)
                reason = stalled() if not done else None
                if reason is not None:  # nothing can run them: each waiting run is a failed row
                    done, pending = pending, set()
                for fut in sorted(done, key=lambda f: futures[f].index):
                    p = futures[fut]
                    if reason is not None:
                        fut.cancel()
                    summary, error = (None, reason) if reason is not None else pools.outcome(fut)
                    if error is None:
                        _keep_summary(base / p.run_dir, summary)
                        rows[p.index] = _row(p, status="ran", summary=summary)
                    else:
                        failed += 1
                        rows[p.index] = _row(p, status="error", error=error)
                        say(f"sweep: run {p.run_dir} failed: {error}")
                    sink.add(rows[p.index], summary)
                    if bar is not None:
                        bar.update(1)
        except BaseException:
            # interrupted: stop the workers now rather than wait for their runs; the rows
            # so far are in sweep.csv and a rerun resumes
            stop()
            raise
    return failed


def _keep_summary(run_dir: Path, summary: dict) -> None:
    """``run_dir/summary.json`` as the worker returned it, if the worker's copy is not visible
    here (a Dask worker on another filesystem), so that a rerun resumes."""
    from world.truth.recording import SUMMARY_FILE, write_summary

    if not (run_dir / SUMMARY_FILE).exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        write_summary(run_dir, summary)
