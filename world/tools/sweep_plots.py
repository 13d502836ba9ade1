"""Figures of a sweep (docs/sweeps.md "The sweep directory"): each main metric against each
varied key, from the sweep rows (``sweep.csv``'s dicts). For a varied key K the rows are
grouped by the other varied keys (one line each) and summarised over seeds per value of K:
median, inter-quartile and min-max bands. Numeric K is an axis, booleans and strings are
categories (offset so lines do not hide each other). ``error`` rows and N/A values are left
out; a point that lost seeds is annotated with the count."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["MAIN_METRICS", "METRIC_LABELS", "LOG_METRICS", "MIN_SEEDS_FOR_HISTOGRAMS", "metric_stats",
           "distribution_groups", "plot_metric", "plot_distributions", "plot_sweep"]

METRIC_LABELS = {
    "violations": "violations (ticks)",
    "violations_auv": "inter-AUV violations (ticks)",
    "violations_obstacle": "obstacle violations (ticks)",
    "ccost_cv": "CCost / mean R (final)",
    "ctime_s": "CTime (s)",
    "mod_m": "MOD: min obstacle distance (m)",
    "mad_m": "MAD: min AUV distance (m)",
    "delivery_ratio": "packet delivery ratio",
    "packet_age_mean_s": "mean packet age (s)",
    "packet_age_max_s": "max packet age (s)",
    "info_age_mean_s": "age of the stalest neighbour info (s, mean)",
    "info_age_max_s": "age of the stalest neighbour info (s, max)",
    "ccost": "CCost (std of R)",
    "runtime_ms": "runtime (ms/step)",
    "input_tv_mps3": "input variation mean |du|/dt (m/s^3)",
    "input_reversals": "full-box input reversals (ticks)",
    "input_energy": "input energy mean |u|^2 (m^2/s^4)",
    "coverage_sensed": "sensed coverage: share of phi within r_i (final)",
    "packet_bytes_mean": "bytes per packet (frame, mean)",
}
LOG_METRICS = frozenset({"ccost_cv", "ccost"})
MIN_SEEDS_FOR_HISTOGRAMS = 10  # fewer seeds per grid point: the bands of the overview say it all
# line style and marker per line, so coinciding lines stay distinguishable
_STYLES = (("-", "o"), ("--", "s"), (":", "^"), ("-.", "D"), ("-", "v"), ("--", "P"))

# The metrics plotted against every varied key (all also in the sweep's CSV).
MAIN_METRICS = ("violations", "violations_auv", "violations_obstacle", "ccost_cv", "ctime_s",
                "mod_m", "mad_m", "delivery_ratio", "info_age_mean_s", "info_age_max_s", "coverage_sensed",
                "packet_bytes_mean", "input_tv_mps3")


def _is_numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _label(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _finite(x: Any) -> float | None:
    if x is None or isinstance(x, (bool, str)):
        return None
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _distinct(values: Sequence[Any]) -> list[Any]:
    out: list[Any] = []
    for v in values:
        if not any(type(v) is type(u) and v == u for u in out):
            out.append(v)
    return out


def metric_stats(rows: Sequence[dict], key: str, metric: str, keys: Sequence[str]) -> dict:
    """Per line (combination of the other varied keys) and per value of ``key``:
    ``{line: [(value, stats | None), ...]}`` with stats = dict(median, q1, q3, min, max,
    n, missing) over the successful rows' finite ``metric`` values. ``line`` is a
    tuple of (other key, value) pairs; values in first-seen order."""
    import numpy as np

    ok = ok_rows(rows)
    others = [k for k in keys if k != key]
    xs = _distinct([r[key] for r in rows])
    lines: dict[tuple, list] = {}
    for combo in _distinct([tuple((k, r[k]) for k in others) for r in rows]):
        series = []
        for x in xs:
            sel = [r for r in ok if type(r[key]) is type(x) and r[key] == x
                   and all(type(r[k]) is type(v) and r[k] == v for k, v in combo)]
            vals = sorted(v for v in (_finite(r.get(metric)) for r in sel) if v is not None)
            if not vals:
                series.append((x, None if not sel else {"n": 0, "missing": len(sel)}))
                continue
            q1, median, q3 = (float(q) for q in np.quantile(vals, (0.25, 0.5, 0.75)))
            series.append((x, {"median": median, "q1": q1, "q3": q3, "min": vals[0], "max": vals[-1],
                               "n": len(vals), "missing": len(sel) - len(vals)}))
        lines[combo] = series
    return lines


def distribution_groups(rows: Sequence[dict], keys: Sequence[str], metric: str) -> dict:
    """``{grid point: sorted finite values of metric}`` over the successful rows, a grid point
    being the tuple of (key, value) of every varied key (first-seen order); ``n/a`` values
    (e.g. CTime never reached) are left out."""
    out: dict[tuple, list] = {}
    for r in ok_rows(rows):
        v = _finite(r.get(metric))
        vals = out.setdefault(tuple((k, r[k]) for k in keys), [])
        if v is not None:
            vals.append(v)
    return {point: sorted(vals) for point, vals in out.items()}


def _line_name(combo: tuple) -> str:
    return ", ".join(f"{k.rsplit('.', 1)[-1]}={_label(v)}" for k, v in combo) or "all"


def plot_metric(ax, rows: Sequence[dict], key: str, metric: str, keys: Sequence[str], *,
                legend: bool = True) -> None:
    """Draw ``metric`` against ``key`` on the matplotlib axes ``ax``."""
    lines = metric_stats(rows, key, metric, keys)
    xs = _distinct([r[key] for r in rows])
    numeric = _is_numeric(xs)
    n_lines = max(1, len(lines))
    span = (max(xs) - min(xs)) if numeric and len(xs) > 1 else 1.0
    logy = metric in LOG_METRICS
    positive_seen = False
    any_data = False
    for li, (combo, series) in enumerate(lines.items()):
        c = f"C{li % 10}"
        style, marker = _STYLES[li % len(_STYLES)]
        name = _line_name(combo)
        pts = [(x, s) for x, s in series if s is not None and s.get("n")]
        any_data |= bool(pts)
        off = 0.0 if numeric else (li - (n_lines - 1) / 2) * (0.6 / n_lines)  # categories: side by side
        if numeric and pts:
            pts.sort(key=lambda p: p[0])
            X = [x for x, _ in pts]
            med = [s["median"] for _, s in pts]
            if len(X) > 1:
                ax.fill_between(X, [s["min"] for _, s in pts], [s["max"] for _, s in pts], color=c, alpha=0.12,
                                linewidth=0)
                ax.fill_between(X, [s["q1"] for _, s in pts], [s["q3"] for _, s in pts], color=c, alpha=0.3,
                                linewidth=0)
            else:
                ax.errorbar(X, med, yerr=[[med[0] - pts[0][1]["min"]], [pts[0][1]["max"] - med[0]]], color=c,
                            capsize=3, linewidth=1)
            ax.plot(X, med, linestyle=style, marker=marker, color=c, markersize=5, linewidth=1.6, label=name,
                    markerfacecolor="white" if li % 2 else c)
        elif pts:
            X = [xs.index(x) + off for x, _ in pts]
            for xp, (_, s) in zip(X, pts):
                ax.vlines(xp, s["min"], s["max"], color=c, alpha=0.45, linewidth=1.2)
                ax.vlines(xp, s["q1"], s["q3"], color=c, alpha=0.9, linewidth=5)
            ax.plot(X, [s["median"] for _, s in pts], marker=marker, color=c, markersize=6, markeredgecolor="white",
                    label=name, linestyle=style if len(X) > 1 else "none", linewidth=1.0)
        positive_seen |= any(s["min"] > 0 for _, s in pts)
        for x, s in series if pts else ():
            if s is not None and s.get("missing"):
                xp = (x if numeric else xs.index(x) + off)
                ypos = s["median"] if s.get("n") else None
                txt = f"{s['missing']} N/A"
                if ypos is None:
                    ax.annotate(txt, (xp, 0.02), xycoords=("data", "axes fraction"), color=c, fontsize=7,
                                ha="center")
                else:
                    ax.annotate(txt, (xp, ypos), textcoords="offset points", xytext=(4, 4), color=c, fontsize=7)
    if logy and positive_seen:
        ax.set_yscale("log")
    if not numeric:
        ax.set_xticks(range(len(xs)))
        ax.set_xticklabels([_label(x) for x in xs])
        ax.set_xlim(-0.6, len(xs) - 0.4)
    elif len(xs) == 1:
        ax.set_xlim(xs[0] - 0.5, xs[0] + 0.5)
    else:
        ax.set_xlim(min(xs) - 0.05 * span, max(xs) + 0.05 * span)
    if not any_data:
        na = "N/A in every run" + ("\n(no steady state reached)" if metric == "ctime_s" else "")
        ax.text(0.5, 0.5, na if ok_rows(rows) else "no successful run", transform=ax.transAxes,
                ha="center", va="center", color="0.4")
        ax.set_yticks([])
    elif metric.startswith("violations") or metric in ("delivery_ratio", "packets_sent", "corrupt_rejected"):
        top = max([s["max"] for ser in lines.values() for _, s in ser if s is not None and s.get("n")] + [0.0])
        top = max(top * 1.08, 1.0)
        ax.set_ylim(-0.04 * top, top)
        if metric != "delivery_ratio":
            from matplotlib.ticker import MaxNLocator

            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(key)
    ax.set_ylabel(METRIC_LABELS.get(metric, metric))
    ax.grid(True, alpha=0.3, which="both" if logy else "major")
    if legend and len(lines) > 1 and any_data:
        ax.legend(fontsize=8, framealpha=0.85)


def ok_rows(rows: Sequence[dict]) -> list[dict]:
    """The rows of runs that completed."""
    return [r for r in rows if r.get("status") != "error"]


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "-", name)


def _panels(n: int, height: float):
    """A figure (``matplotlib.figure.Figure``: no pyplot state, nothing to close) with ``n``
    panels in rows of three, the unused ones hidden."""
    from matplotlib.figure import Figure

    nrow = math.ceil(n / 3)
    fig = Figure(figsize=(4.3 * 3, height * nrow), layout="constrained")
    axes = fig.subplots(nrow, 3, squeeze=False)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    return fig, axes


def plot_distributions(rows: Sequence[dict], keys: Sequence[str], path: str | Path, *,
                       metrics: Sequence[str] | None = None, title: str = "", dpi: int = 110) -> Path:
    """One panel per metric: the histogram over the seeds of each grid point (step outlines,
    shared bins; log-spaced bins for ``LOG_METRICS``), with the count of n/a runs in the legend."""
    import numpy as np

    metrics = list(metrics or MAIN_METRICS)
    fig, axes = _panels(len(metrics), 3.1)
    for ax, metric in zip(axes.flat, metrics):
        groups = distribution_groups(rows, keys, metric)
        every = [v for vals in groups.values() for v in vals]
        log = metric in LOG_METRICS and every and min(every) > 0
        if not every:
            bins = 1
        elif log:
            bins = np.geomspace(min(every), max(every) * 1.0001, 25)
        elif max(every) > min(every):
            bins = np.linspace(min(every), max(every), 25)
        else:
            bins = np.array([min(every) - 0.5, min(every) + 0.5])
        for i, (point, vals) in enumerate(groups.items()):
            n_all = len([r for r in ok_rows(rows) if tuple((k, r[k]) for k in keys) == point])
            label = _line_name(point) + (f" ({n_all - len(vals)} n/a)" if n_all > len(vals) else "")
            if vals:
                ax.hist(vals, bins=bins, histtype="step", linewidth=1.4, linestyle=_STYLES[i % len(_STYLES)][0],
                        label=label)
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(METRIC_LABELS.get(metric, metric), fontsize=9)
        ax.set_ylabel("runs", fontsize=9)
        ax.grid(True, alpha=0.3)
        if groups:
            ax.legend(fontsize=7, framealpha=0.85)
    seeds = len({r.get("seed") for r in rows})
    fig.suptitle(f"{title + ' — ' if title else ''}distributions over {seeds} seeds per grid point", fontsize=10)
    fig.savefig(path, dpi=dpi)
    return Path(path)


def plot_sweep(rows: Sequence[dict], keys: Sequence[str], out_dir: str | Path, *,
               metrics: Sequence[str] | None = None, title: str = "", dpi: int = 110) -> list[Path]:
    """Write ``<metric>_vs_<key>.png`` and ``overview_<key>.png`` per varied key, with enough seeds
    ``distributions.png`` (also without keys: the seeds alone); return the paths (none without rows)."""
    from matplotlib.figure import Figure

    metrics = list(metrics or MAIN_METRICS)
    out = Path(out_dir)
    if not rows:
        return []
    out.mkdir(parents=True, exist_ok=True)
    seeds = len({r.get("seed") for r in rows})
    band = f"median over {seeds} seed{'s' if seeds != 1 else ''}; bands: inter-quartile (dark), min-max (light)"
    head = f"{title} — {band}" if title else band
    paths: list[Path] = []
    for key in keys:
        for metric in metrics:
            fig = Figure(figsize=(6.4, 4.2), layout="constrained")
            ax = fig.add_subplot()
            plot_metric(ax, rows, key, metric, keys)
            ax.set_title(f"{METRIC_LABELS.get(metric, metric)} vs {key}", fontsize=10)
            fig.suptitle(head, fontsize=8, color="0.35")
            p = out / f"{_safe(metric)}_vs_{_safe(key)}.png"
            fig.savefig(p, dpi=dpi)
            paths.append(p)
        fig, axes = _panels(len(metrics), 3.3)
        for i, metric in enumerate(metrics):
            plot_metric(axes.flat[i], rows, key, metric, keys, legend=(i == 0))
        fig.suptitle(f"{head}\nmetrics vs {key}", fontsize=10)
        p = out / f"overview_{_safe(key)}.png"
        fig.savefig(p, dpi=dpi)
        paths.append(p)
    if seeds >= MIN_SEEDS_FOR_HISTOGRAMS:
        paths.append(plot_distributions(rows, keys, out / "distributions.png", metrics=metrics, title=title))
    return paths
