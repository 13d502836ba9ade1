"""The comparison figures of the paper (Sec. 5, Figures 7-11: one curve or panel per
method) and the applied commands of several runs side by side (docs/recording.md "Figures");
the figures of one run and the map layers are ``world.tools.plots``."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Mapping

import matplotlib
import numpy as np
from matplotlib.figure import Figure

from agent.params import CONTROLLER_KINDS

from world.tools.plots import (_METHOD_COLORS, _Facts, _alive, _as_run, _colors, _cost_series, _diag, _distance_axes,
                               _draw_density, _draw_obstacles, _draw_trajectories, _figure, _log_safe, _plot_agents,
                               _save, _time_axis, _warmup_note, _warmup_ticks)
from world.tools.decimate import decimate_envelope, decimate_min
from world.truth import metrics
from world.truth.recording import Run

__all__ = ["plot_comparison", "fig_cost_comparison", "fig_obstacle_distance_comparison",
           "fig_auv_distance_comparison", "fig_trajectories_comparison", "fig_ratios_comparison",
           "fig_inputs_comparison", "METHOD_LABELS", "METHOD_ORDER"]

METHOD_ORDER = CONTROLLER_KINDS
METHOD_LABELS = {"proposed": "Proposed", "lloyd": "Standard Lloyd", "apf": "APF-Based", "cbf_only": "CBF-Only"}


def _time_axis_all(ax, items) -> None:
    ts = [r.t for _, r in items if r.n_ticks]
    _time_axis(ax, np.array([min(t[0] for t in ts), max(t[-1] for t in ts)]) if ts else np.zeros(0))


def _ordered(runs: Mapping[str, Run]) -> list[tuple[str, Run]]:
    if not isinstance(runs, Mapping) or not runs:
        raise ValueError(f"runs: expected a non-empty mapping method -> Run, found {runs!r}")
    keys = [k for k in METHOD_ORDER if k in runs] + [k for k in runs if k not in METHOD_ORDER]
    return [(k, _as_run(runs[k])) for k in keys]


def _label(key: str) -> str:
    return METHOD_LABELS.get(key, key)


def _color(key: str, j: int):
    return _METHOD_COLORS.get(key, matplotlib.colormaps["tab10"](4 + j % 6))


def _comparison_title(items, what: str) -> str:
    f = _Facts(items[0][1])
    engines = sorted({_Facts(r).engine for _, r in items})
    return f"{what}\n{f.name} · engine {', '.join(engines)}"


def fig_cost_comparison(runs: Mapping[str, Run]) -> Figure:
    """Fig. 7: CCost(t) = std of R_i for each method (log y), CTime marked where defined."""
    items = _ordered(runs)
    with _figure((9.5, 5.4)) as (fig, ax):
        any_pos = False
        for j, (key, run) in enumerate(items):
            std, _, ct = _cost_series(run)
            y = _log_safe(std)
            any_pos |= bool(np.isfinite(y).any())
            tt, yy = decimate_envelope(run.t, y)
            final = std[-1] if std.size else math.nan
            ct_txt = "N/A" if ct is None else f"{ct:.0f} s"
            ax.plot(tt, yy, color=_color(key, j), lw=1.6, gid=f"ccost_{key}",
                    label=f"{_label(key)} (final {final:.3g}, CTime {ct_txt})")
            if ct is not None:
                ax.axvline(ct, color=_color(key, j), ls=":", lw=1.2)
        if any_pos:
            ax.set_yscale("log")
        _time_axis_all(ax, items)
        ax.set_ylabel(r"CCost = std$(R_i)$")
        ax.grid(alpha=0.12, which="minor")
        ax.legend(loc="best")
        ax.set_title(_comparison_title(items, "Fig. 7: comparison of coverage cost evolution"))
    return fig


def _min_distance_comparison(runs: Mapping[str, Run], *, skip, series, gid: str, ylabel: str,
                             title: str) -> Figure | None:
    """One minimum-distance series (m) per method, ``series(run)`` per tick, with the d_safe
    line; ``None`` when ``skip`` holds for every run."""
    items = _ordered(runs)
    if all(skip(r) for _, r in items):
        return None
    with _figure((9.5, 5.4)) as (fig, ax):
        for j, (key, run) in enumerate(items):
            if skip(run):
                continue
            d = series(run)
            tt, yy = decimate_min(run.t, d)
            ax.plot(tt, yy, color=_color(key, j), lw=1.4, gid=f"{gid}_{key}",
                    label=f"{_label(key)} (min {float(np.min(d)):.2f} m)")
        _time_axis_all(ax, items)
        _distance_axes(ax, _Facts(items[0][1]), ylabel)
        ax.legend(loc="best")
        ax.set_title(_comparison_title(items, title))
    return fig


def fig_obstacle_distance_comparison(runs: Mapping[str, Run]) -> Figure | None:
    """Fig. 8: minimum over the AUVs of the distance to the nearest obstacle surface (m),
    per method, with the d_safe line. ``None`` when no run has obstacles."""

    def series(run: Run) -> np.ndarray:
        f = _Facts(run)
        return np.maximum(metrics.obstacle_distance(run.p, f.obs_c, f.obs_r).min(axis=1), 0.0)

    return _min_distance_comparison(runs, skip=lambda r: not _Facts(r).has_obstacles, series=series, gid="mod",
                                    ylabel="min distance to obstacle surface (m)",
                                    title="Fig. 8: minimum distance to static obstacles")


def fig_auv_distance_comparison(runs: Mapping[str, Run]) -> Figure | None:
    """Fig. 9: minimum inter-AUV centre distance (m) per method with the d_safe line.
    ``None`` when every run has a single agent."""
    return _min_distance_comparison(runs, skip=lambda r: r.n_agents < 2, series=lambda r: metrics.pair_distance_min(r.p),
                                    gid="mad", ylabel="minimum inter-AUV distance (m)",
                                    title="Fig. 9: minimum inter-agent distance")


@contextlib.contextmanager
def _method_panels(items, width: float, height: float):
    """``(figure, [(axes, run), ...])``: one panel per method titled (a), (b), ..., two per row (one
    for a single run) of ``width`` x ``height`` inches, the unused one hidden."""
    nc = 1 if len(items) == 1 else 2
    nr = math.ceil(len(items) / nc)
    with _figure((width * nc, height * nr + 0.8), nr, nc) as (fig, axs):
        axs = np.atleast_1d(axs).reshape(-1)
        for ax in axs[len(items):]:
            ax.set_visible(False)
        for j, (ax, (key, _)) in enumerate(zip(axs, items)):
            ax.set_title(f"({chr(97 + j)}) {_label(key)}")
        yield fig, [(ax, run) for ax, (_, run) in zip(axs, items)]


def fig_trajectories_comparison(runs: Mapping[str, Run]) -> Figure:
    """Fig. 10: trajectories of each method in 2 x 2 panels (density, obstacles with the
    d_safe ring, start o / end * markers)."""
    items = _ordered(runs)
    with _method_panels(items, 5.6, 5.3) as (fig, panels):
        handles = None
        for ax, run in panels:
            f = _Facts(run)
            _draw_density(ax, f, n=120)
            _draw_obstacles(ax, f)
            h = _draw_trajectories(ax, run, f, lw=1.3)
            handles = handles or h
        fig.legend(handles=handles, loc="outside lower center", ncol=5, frameon=False)
        fig.suptitle(_comparison_title(items, "Fig. 10: spatial trajectory comparison"))
    return fig


def fig_ratios_comparison(runs: Mapping[str, Run]) -> Figure:
    """Fig. 11: R_i(t) of each method in 2 x 2 panels."""
    items = _ordered(runs)
    with _method_panels(items, 6.0, 4.0) as (fig, panels):
        handles = labels = None
        for ax, run in panels:
            ratio = _diag(run, "ratio")
            k0 = _warmup_ticks(run)
            ratio[:k0] = np.nan
            _warmup_note(ax, run, k0)
            _plot_agents(ax, run, _Facts(run), ratio)
            _time_axis(ax, run.t)
            ax.set_ylabel(r"$R_i = T_i / E_i$")
            if handles is None:
                handles, labels = ax.get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=min(6, len(handles or [])), frameon=False)
        fig.suptitle(_comparison_title(items, "Fig. 11: workload-to-capability ratio $R_i$ evolution"))
    return fig


def fig_inputs_comparison(runs: Mapping[str, Run] | list, zoom_s: tuple[float, float] = (60.0, 75.0)) -> Figure:
    """The applied commands u_x, u_y of each run, one column per run: the whole run (min/max
    envelope) and every tick of u_x over ``zoom_s``, titled with the input metrics. ``runs``:
    label -> run, or a list of runs (labelled by controller and ``agent.nominal``)."""
    if isinstance(runs, Mapping):
        items = [(k, _as_run(r)) for k, r in runs.items()]
    else:
        items = []
        for r in runs:
            r = _as_run(r)
            a = (r.scenario or {}).get("agent", {})  # the resolved scenario names every key
            label = f"{a.get('controller')}, nominal {a.get('nominal')!r}"
            items.append((label if label not in dict(items) else f"{label} ({r.run_dir.name})", r))
    if not items:
        raise ValueError("runs: expected at least one run, found none")
    with _figure((5.6 * len(items), 9.0), 3, len(items), squeeze=False) as (fig, axs):
        handles = labels = None
        for j, (key, run) in enumerate(items):
            f = _Facts(run)
            cols = _colors(f.n)
            alive = _alive(run)
            dt = float(run.t[1] - run.t[0]) if run.n_ticks > 1 else 0.1
            m = metrics.input_metrics(run.u, dt, f.u_max)
            tv = "N/A" if m["input_tv_mps3"] is None else f"{m['input_tv_mps3']:.3g}"
            for row, comp, name in ((0, 0, "x"), (1, 1, "y")):
                ax = axs[row, j]
                _plot_agents(ax, run, f, run.u[:, :, comp], lw=0.7)
                ax.set_ylabel(rf"$u_{name}$ (m/s$^2$)")
                _time_axis(ax, run.t)
            sel = (run.t >= zoom_s[0]) & (run.t <= zoom_s[1])
            ax = axs[2, j]
            for i in range(f.n):
                ax.plot(run.t[sel], np.where(alive[sel, i], run.u[sel, i, 0], np.nan), color=cols[i], lw=0.9,
                        marker=".", ms=2.5)
            ax.set_ylabel(r"$u_x$ (m/s$^2$), every tick")
            if sel.any():
                ax.set_xlim(run.t[sel][0], run.t[sel][-1])
            for row in range(3):
                ax = axs[row, j]
                um = float(np.max(f.u_max))
                for sgn in (1, -1):
                    ax.axhline(sgn * um, color="red", ls="--", lw=1.1, gid="u_max_box", zorder=6)
                ax.set_ylim(-1.25 * um, 1.25 * um)
                ax.set_xlabel("time (s)")
                ax.grid(alpha=0.3)
            axs[0, j].set_title(f"({chr(97 + j)}) {key}\nmean |du|/dt {tv} m/s$^3$, "
                                f"{m['input_reversals']} full-box reversals")
            if handles is None:
                handles, labels = axs[0, j].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=min(6, len(handles or [])), frameon=False)
        fig.suptitle(f"Applied commands u, {_Facts(items[0][1]).name} (red: the actuator box)")
    return fig


def plot_comparison(runs: Mapping[str, Run | str | Path], out_dir: str | Path) -> list[Path]:
    """Write the comparison figures (Fig. 7-11) into ``out_dir``; ``runs`` maps method keys
    (others drawn after them) to runs or run directories. Returns the paths written."""
    items = dict(_ordered(runs))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out: list[Path] = []
    _save(fig_cost_comparison(items), out_dir / "fig07_cost_comparison.png", out)
    _save(fig_obstacle_distance_comparison(items), out_dir / "fig08_obstacle_distance_comparison.png", out)
    _save(fig_auv_distance_comparison(items), out_dir / "fig09_auv_distance_comparison.png", out)
    _save(fig_trajectories_comparison(items), out_dir / "fig10_trajectories_comparison.png", out)
    _save(fig_ratios_comparison(items), out_dir / "fig11_ratios_comparison.png", out)
    return out
