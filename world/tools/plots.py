"""The paper's figures of one run (Sec. 5, Figures 2-9; file names and drawing rules:
docs/recording.md "Figures") and what all figures share; the comparisons are
``world.tools.comparison_plots``. ``fig_*`` return a :class:`~matplotlib.figure.Figure` (``None``
when it does not apply), built without pyplot state; importing this module selects the Agg
backend unless pyplot is already in use."""

from __future__ import annotations

import contextlib
import math
import sys
import warnings
from pathlib import Path

import matplotlib

if "matplotlib.pyplot" not in sys.modules:  # never switch a user's interactive session
    matplotlib.use("Agg")

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch

from world.tools.decimate import MAX_POINTS, decimate_envelope, decimate_min
from world.truth import metrics
from world.truth.recording import Run, load_run

__all__ = [
    "plot_run", "fig_trajectories", "fig_state", "fig_obstacle_distance", "fig_min_auv_distance", "fig_cost",
    "decimate_min", "decimate_envelope", "MAX_POINTS", "DPI",
]

DPI = 130
TRAJ_POINTS = 4000
_METHOD_COLORS = {"proposed": "#e6a100", "lloyd": "#1f77b4", "apf": "#2ca02c", "cbf_only": "#d62728"}
_RC = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8.5,
       "xtick.labelsize": 9, "ytick.labelsize": 9, "figure.titlesize": 12}
_DEAD = "0.6"


# ----------------------------------------------------------------------------- run facts

def _as_run(run) -> Run:
    if isinstance(run, Run):
        return run
    if isinstance(run, (str, Path)):
        return load_run(run)
    raise TypeError(f"run: expected a world.truth.recording.Run or a run directory, found {type(run).__name__}")


class _Facts:
    """What the figures need from a run: its scenario as the loader reads it (every default
    filled in, ``world.truth.scenario.parse_scenario``), its meta and summary."""

    def __init__(self, run: Run):
        from world.truth.scenario import obstacle_arrays, parse_scenario
        from world.truth.sim import density_of

        s = parse_scenario(run.scenario or {})
        self.n = run.n_agents
        self.name = s.name
        summ = run.summary or {}
        self.controller = str(run.meta.get("controller") or summ.get("controller") or s.agent.controller)
        self.engine = str(run.meta.get("engine") or summ.get("engine") or s.run.engine)
        self.bounds = tuple(s.domain.bounds_m)
        self.density = density_of(s)
        self.obs_c, self.obs_r = obstacle_arrays(s)
        self.mode = s.partition.mode
        self.obstacles_in_workload = s.partition.obstacles_in_workload
        self.capability = s.per_agent("capability")
        self.r_sense = s.per_agent("r_sense_m")
        self.u_max = s.per_agent("u_max_mps2")
        self.d_safe = s.safety.d_safe_m

    @property
    def has_obstacles(self) -> bool:
        return self.obs_c.shape[0] > 0

    def title(self, what: str) -> str:
        return f"{what}\n{self.name} · controller {self.controller} · engine {self.engine}"


def _colors(n: int) -> list:
    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)] if n <= 20 else \
        [matplotlib.colormaps["hsv"](i / n) for i in range(n)]


def _agent_label(f: _Facts, i: int) -> str:
    return f"AUV {i + 1} (E={f.capability[i]:g})"


def _diag(run: Run, name: str) -> np.ndarray:
    """A copy of diagnostic ``name`` as float (K, N), NaN where missing (a copy: the
    figures never change a run)."""
    if name not in run.diag:
        return np.full((run.n_ticks, run.n_agents), np.nan)
    return np.array(run.diag[name], dtype=np.float64, copy=True)


def _warmup_ticks(run: Run) -> int:
    """Leading ticks at which no live agent had heard a neighbour yet (docs/recording.md
    "Figures"): left out of the ratio and area panels; at most 5 % of the run, else 0."""
    if run.n_agents < 2 or "n_neighbours" not in run.diag or run.n_ticks == 0:
        return 0
    nb = np.asarray(run.diag["n_neighbours"])
    heard = ((nb > 0) | ~_alive(run)).all(axis=1) & (nb >= 0).any(axis=1)
    first = int(np.argmax(heard)) if heard.any() else 0
    return first if first <= 0.05 * run.n_ticks else 0


def _warmup_note(ax, run: Run, k0: int) -> None:
    if k0:
        ax.text(0.01, 0.01, f"first {run.t[k0] - run.t[0]:.3g} s not shown (no neighbour packet yet)",
                transform=ax.transAxes, fontsize=7, color="0.3", ha="left", va="bottom",
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.75), gid="warmup_note")


def _alive(run: Run) -> np.ndarray:
    return np.asarray(run.alive, dtype=bool)


def _death_ticks(alive_i: np.ndarray) -> np.ndarray:
    """Ticks at which an agent goes from alive to dead."""
    return np.flatnonzero(np.diff(alive_i.astype(np.int8)) < 0) + 1


def _plot_series(ax, t, y, *, color, label=None, alive=None, how="envelope", lw=1.2, dead_body=False, **kw):
    """Draw one agent's series; with ``alive``: the live part in colour, and the dead part
    in grey when ``dead_body`` (a body's distance), else not at all."""
    dec = decimate_envelope if how == "envelope" else decimate_min
    y = np.asarray(y, dtype=np.float64)
    always = alive is None or alive.all()
    line = ax.plot(*dec(t, y if always else np.where(alive, y, np.nan)), color=color, lw=lw, label=label, **kw)[0]
    if always:
        return line
    if dead_body:
        td, yd = dec(t, np.where(alive, np.nan, y))
        ax.plot(td, yd, color=_DEAD, lw=lw * 0.8, ls="--")
    for k in _death_ticks(alive):
        if np.isfinite(y[k - 1]):
            ax.plot([t[k - 1]], [y[k - 1]], marker="x", color=_DEAD, ms=7, mew=2, zorder=5)
    return line


def _plot_agents(ax, run: Run, f: "_Facts", Y: np.ndarray, **kw) -> list:
    """Each agent's column of ``Y`` (K, N) over time (:func:`_plot_series`), in its colour
    and with its label."""
    cols, alive = _colors(f.n), _alive(run)
    return [_plot_series(ax, run.t, Y[:, i], color=cols[i], alive=alive[:, i], label=_agent_label(f, i), **kw)
            for i in range(f.n)]


def _time_axis(ax, t: np.ndarray) -> None:
    """A time x axis over ``t`` (s), with the grid."""
    if t.size:
        ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)


# ----------------------------------------------------------------------------- map layers

def _draw_density(ax, f: _Facts, *, colorbar_fig: Figure | None = None, n: int = 160):
    x0, y0, x1, y1 = f.bounds
    xs, ys = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
    X, Y = np.meshgrid(xs, ys)
    phi = f.density(np.stack([X, Y], axis=-1))
    cs = ax.contourf(X, Y, phi, levels=14, cmap="YlGnBu", alpha=0.45, zorder=0)
    if colorbar_fig is not None:
        cb = colorbar_fig.colorbar(cs, ax=ax, shrink=0.8, pad=0.02)
        cb.set_label(r"density $\phi(q)$")
    return cs


def _draw_obstacles(ax, f: _Facts):
    for c, r in zip(f.obs_c, f.obs_r):
        ax.add_patch(Circle(c, r, facecolor="0.55", edgecolor="0.25", lw=1.0, zorder=3))
        ax.add_patch(Circle(c, r + f.d_safe, fill=False, edgecolor="0.2", lw=1.0, ls="--", zorder=3))


def _partition_lines(f: _Facts, pos: np.ndarray, radii: np.ndarray) -> list[np.ndarray] | None:
    """Boundary polylines (segments and sampled arcs) of the partition (Eq. 14,
    :func:`agent.coverage.partition`) at the distinct positions of ``pos`` (M, 2), coincident
    agents sharing one cell of their largest sensing radius; ``None`` (with a warning) when
    the geometry fails."""
    from agent.errors import CoverageError
    from world.tools.cells import true_partition
    pos, group = np.unique(pos, axis=0, return_inverse=True)
    r = np.zeros(pos.shape[0])
    np.maximum.at(r, group.reshape(-1), radii)
    obstacles = () if f.obstacles_in_workload else [((c[0], c[1]), r) for c, r in zip(f.obs_c, f.obs_r)]
    try:
        part = true_partition(pos, r, f.density, f.bounds, f.mode, obstacles=obstacles)
    except (CoverageError, ValueError, ArithmeticError) as exc:  # a geometry failure must not cost the figure
        warnings.warn(f"partition at the final positions failed ({type(exc).__name__}: {exc}); "
                      f"drawn without it", RuntimeWarning, stacklevel=3)
        return None
    return [line for cell in part.cells for line in cell.polylines()]


def _draw_partition(ax, f: _Facts, p_final: np.ndarray, alive_final: np.ndarray) -> bool:
    idx = np.flatnonzero(alive_final & np.isfinite(p_final).all(axis=1))
    if idx.size == 0:
        return False
    lines = _partition_lines(f, p_final[idx], f.r_sense[idx])
    if lines is not None:
        ax.add_collection(LineCollection(lines, colors="k", linewidths=1.3, zorder=4, gid="partition"))
    if f.mode == "sensing":
        cols = _colors(f.n)
        for i in idx:
            ax.add_patch(Circle(p_final[i], f.r_sense[i], fill=False, ls=":", lw=1.2,
                                edgecolor=cols[i], zorder=4))
    return lines is not None


def _stride(k: int, max_points: int = TRAJ_POINTS) -> np.ndarray:
    s = max(1, math.ceil(k / max_points))
    idx = np.arange(0, k, s)
    if idx.size == 0 or idx[-1] != k - 1:
        idx = np.append(idx, k - 1)
    return idx


def _draw_trajectories(ax, run: Run, f: _Facts, *, lw: float = 1.6) -> list:
    """Each AUV's trajectory (start o, end * with its number, a cross where it was lost) over the
    domain; returns the legend handles."""
    cols = _colors(f.n)
    alive = _alive(run)
    idx = _stride(run.n_ticks)
    for i in range(f.n):
        p = run.p[idx, i, :]
        a = alive[idx, i]
        live = np.where(a[:, None], p, np.nan)
        ax.plot(live[:, 0], live[:, 1], color=cols[i], lw=lw, label=_agent_label(f, i), zorder=5)
        if not a.all():
            dead = np.where(a[:, None], np.nan, p)
            ax.plot(dead[:, 0], dead[:, 1], color=_DEAD, lw=lw * 0.7, ls="--", zorder=5)
            for k in _death_ticks(alive[:, i]):
                ax.plot(*run.p[k - 1, i], marker="x", color="0.3", ms=9, mew=2.2, zorder=7)
        ok = np.flatnonzero(np.isfinite(run.p[:, i, 0]))
        if ok.size == 0:
            continue
        ps, pe = run.p[ok[0], i], run.p[ok[-1], i]
        ax.plot(*ps, marker="o", ms=6, mfc="white", mec=cols[i], mew=1.8, zorder=6)
        end_col = cols[i] if alive[ok[-1], i] else _DEAD
        ax.plot(*pe, marker="*", ms=13, mfc=end_col, mec="k", mew=0.7, zorder=7)
        ax.annotate(str(i + 1), pe, xytext=(6, 6), textcoords="offset points", fontsize=10,
                    fontweight="bold", color="k", zorder=8,
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec=cols[i], alpha=0.85))
    x0, y0, x1, y1 = f.bounds
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    handles = ax.get_legend_handles_labels()[0] + [
        Line2D([], [], marker="o", ls="", mfc="white", mec="k", label="start"),
        Line2D([], [], marker="*", ls="", ms=11, mfc="0.5", mec="k", label="end")]
    if not alive.all():
        handles.append(Line2D([], [], marker="x", ls="--", color=_DEAD, mec="0.3", mew=2,
                              label="agent lost (after: grey)"))
    if f.has_obstacles:
        handles += [Patch(facecolor="0.55", edgecolor="0.25", label="obstacle"),
                    Line2D([], [], color="0.2", ls="--", label=f"{f.d_safe:g} m safety ring")]
    return handles


# ----------------------------------------------------------------------------- single run

@contextlib.contextmanager
def _figure(size, *grid, **kw):
    """``(figure, axes)``: a figure of ``size`` inches (constrained layout) drawn under the figures' rc
    settings, with one axes or ``subplots(*grid, **kw)``."""
    with matplotlib.rc_context(_RC):
        fig = Figure(figsize=size, dpi=DPI, layout="constrained")
        yield fig, fig.subplots(*grid, **kw) if grid else fig.add_subplot()


def fig_trajectories(run: Run) -> Figure:
    """Fig. 2 / Fig. 4: trajectories (start o, end *, numbered AUVs), the final partition
    at the final live positions, the density phi as background, obstacles (grey discs)
    with the d_safe ring (dashed); sensing circles in ``sensing`` mode."""
    run = _as_run(run)
    f = _Facts(run)
    with _figure((8.2, 7.0)) as (fig, ax):
        _draw_density(ax, f, colorbar_fig=fig)
        _draw_obstacles(ax, f)
        drawn = _draw_partition(ax, f, run.p[-1], _alive(run)[-1])
        handles = _draw_trajectories(ax, run, f)
        if drawn:
            handles.append(Line2D([], [], color="k", lw=1.3, label="final partition"))
        if f.mode == "sensing":
            handles.append(Line2D([], [], color="0.3", ls=":", label="sensing range"))
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.0, -0.09), ncol=4, frameon=False)
        num = 4 if f.has_obstacles else 2
        env = "obstacle environment" if f.has_obstacles else "obstacle-free environment"
        ax.set_title(f.title(f"Fig. {num}: trajectories and final {f.mode} partition, {env}"))
    return fig


def _inset_zoom(ax, t, Y, alive, cols, frac: float = 0.3):
    """Zoomed view of the last ``frac`` of the run (as the paper's Fig. 3a)."""
    if t.size < 4:
        return None
    k0 = int(t.size * (1 - frac))
    seg = np.where(alive[k0:], Y[k0:], np.nan)
    if not np.isfinite(seg).any():
        return None
    lo, hi = np.nanmin(seg), np.nanmax(seg)
    mid_abs = abs(0.5 * (lo + hi))
    # never zoom below 1e-4 relative: a run converged to rounding noise shows a flat line
    # with readable ticks instead of fifteen-digit labels
    floor = max(1e-4 * mid_abs, 1e-9)
    pad = 0.1 * (hi - lo) if hi - lo > floor else floor
    ylo, yhi = ax.get_ylim()
    mid = 0.5 * (lo + hi)
    upper = (mid - ylo) / (yhi - ylo) < 0.5 if yhi > ylo else True
    ins = ax.inset_axes([0.5, 0.52, 0.47, 0.42] if upper else [0.5, 0.06, 0.47, 0.42])
    for i in range(Y.shape[1]):
        _plot_series(ins, t[k0:], Y[k0:, i], color=cols[i], alive=alive[k0:, i], lw=1.0)
    ins.set_xlim(t[k0], t[-1])
    ins.set_ylim(lo - pad, hi + pad)
    ins.tick_params(labelsize=7)
    ins.set_title(f"zoom: last {int(frac * 100)} %", fontsize=7.5, pad=2)
    ins.ticklabel_format(axis="y", useOffset=False)
    ax.indicate_inset_zoom(ins, edgecolor="0.4")
    return ins


def fig_state(run: Run) -> Figure:
    """Fig. 3 / Fig. 5 (a-d): (a) R_i = T_i / E_i (Eq. 16) with a zoom on the last 30 %,
    (b) cell areas (x10^k m^2), (c) u_x and (d) u_y (m/s^2) with the actuator box
    +-u_max as red dashed lines."""
    run = _as_run(run)
    f = _Facts(run)
    alive = _alive(run)
    t = run.t
    ratio, area = _diag(run, "ratio"), _diag(run, "area_m2")
    k0 = _warmup_ticks(run)
    ratio[:k0] = np.nan
    area[:k0] = np.nan
    with _figure((12.0, 8.2), 2, 2) as (fig, axs):
        a, b, c, d = axs[0, 0], axs[0, 1], axs[1, 0], axs[1, 1]
        _plot_agents(a, run, f, ratio)
        a.set_ylabel(r"$R_i = T_i / E_i$")
        a.set_title("(a) workload-to-capability ratio")
        if np.isfinite(ratio).any():
            _inset_zoom(a, t, ratio, alive, _colors(f.n))
        else:
            a.text(0.5, 0.5, "no ratio recorded", transform=a.transAxes, ha="center", color="0.4")
        amax = np.nanmax(np.abs(area)) if np.isfinite(area).any() else 1.0
        ex = int(round(math.log10(amax))) if amax > 0 else 0  # 10^7 m^2 for the paper's domain
        _plot_agents(b, run, f, area / 10.0 ** ex)
        _warmup_note(a, run, k0)
        _warmup_note(b, run, k0)
        b.set_ylabel(rf"cell area ($\times 10^{{{ex}}}$ m$^2$)")
        b.set_title("(b) spatial area allocation")
        for ax, comp, name in ((c, 0, "x"), (d, 1, "y")):
            _plot_agents(ax, run, f, run.u[:, :, comp], lw=0.8)
            for j, um in enumerate(np.unique(f.u_max)):
                lab = r"$\pm u_{max}$" if j == 0 else None
                for sgn in (1, -1):
                    ax.axhline(sgn * um, color="red", ls="--", lw=1.3, label=lab if sgn == 1 else None,
                               gid="u_max_box", zorder=6)
            um = float(np.max(f.u_max))
            ax.set_ylim(-1.25 * um, 1.25 * um)
            ax.set_ylabel(rf"$u_{name}$ (m/s$^2$)")
            ax.set_title(f"({'c' if comp == 0 else 'd'}) control input $u_{name}$")
        for ax in (a, b, c, d):
            _time_axis(ax, t)
        h, lab = c.get_legend_handles_labels()
        fig.legend(h, lab, loc="outside lower center", ncol=min(len(h), 6), frameon=False)
        num = 5 if f.has_obstacles else 3
        fig.suptitle(f.title(f"Fig. {num}: coverage control state"))
    return fig


def _distance_axes(ax, f: _Facts, label: str):
    ax.axhline(f.d_safe, color="red", ls="--", lw=1.4, label=f"$d_{{safe}}$ = {f.d_safe:g} m", gid="d_safe")
    ax.set_ylabel(label)
    ax.set_ylim(bottom=0)


def fig_obstacle_distance(run: Run) -> Figure | None:
    """Fig. 6: each AUV's distance to the nearest obstacle surface, min_o ||p_i - p_o|| - r_o
    (m), over time, with the d_safe line; window minima when decimated. ``None`` without
    obstacles."""
    run = _as_run(run)
    f = _Facts(run)
    if not f.has_obstacles:
        return None
    dist = metrics.obstacle_distance(run.p, f.obs_c, f.obs_r)
    with _figure((9.0, 5.2)) as (fig, ax):
        for i, line in enumerate(_plot_agents(ax, run, f, dist, how="min", dead_body=True)):
            line.set_gid(f"obstacle_distance_{i}")
        _distance_axes(ax, f, "distance to nearest obstacle surface (m)")
        _time_axis(ax, run.t)
        mn = float(np.nanmin(dist)) if np.isfinite(dist).any() else math.nan
        if mn < 0:  # penetration: show it, do not clip it away
            ax.set_ylim(bottom=1.08 * mn)
            ax.axhspan(1.08 * mn, 0.0, color="0.85", zorder=0, label="inside an obstacle")
        ax.legend(loc="best", ncol=2)
        pen = ": inside an obstacle" if mn < 0 else ""
        ax.set_title(f.title(f"Fig. 6: distance between AUV and nearest obstacle (min {mn:.2f} m{pen})"))
    return fig


def fig_min_auv_distance(run: Run) -> Figure | None:
    """Fig. 9 (one run): minimum inter-AUV centre distance over time (m) with the d_safe
    line; window minima when decimated. ``None`` for a single agent."""
    run = _as_run(run)
    f = _Facts(run)
    if f.n < 2:
        return None
    dmin = metrics.pair_distance_min(run.p)
    with _figure((9.0, 5.0)) as (fig, ax):
        tt, yy = decimate_min(run.t, dmin)
        ax.plot(tt, yy, color="#1f77b4", lw=1.4, label=r"$\min_{i \neq j} \|p_i - p_j\|$", gid="min_auv_distance")
        _distance_axes(ax, f, "minimum inter-AUV distance (m)")
        _time_axis(ax, run.t)
        ax.legend(loc="best")
        mn = float(np.nanmin(dmin)) if np.isfinite(dmin).any() else math.nan
        ax.set_title(f.title(f"Fig. 9: minimum inter-AUV distance (min {mn:.2f} m)"))
    return fig


def _cost_series(run: Run) -> tuple[np.ndarray, np.ndarray, float | None]:
    ratio = _diag(run, "ratio")
    std, cv = metrics.ratio_spread(ratio, _alive(run))
    return std, cv, metrics.ctime(run.t, cv) if run.n_ticks else None


def _log_safe(y: np.ndarray) -> np.ndarray:
    """Non-positive values cannot be drawn on a log axis: shown as gaps."""
    return np.where(y > 0, y, np.nan)


def fig_cost(run: Run) -> Figure:
    """Fig. 7 for one run: CCost(t) = std of R_i across the live agents (log y), with
    CTime (the first time after which std/mean stays <= 1 %) marked when defined."""
    run = _as_run(run)
    f = _Facts(run)
    std, cv, ct = _cost_series(run)
    with _figure((9.0, 5.0)) as (fig, ax):
        tt, yy = decimate_envelope(run.t, _log_safe(std))
        ax.plot(tt, yy, color=_METHOD_COLORS.get(f.controller, "#e6a100"), lw=1.5,
                label=r"CCost = std$(R_i)$", gid="ccost")
        if np.isfinite(_log_safe(std)).any():
            ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, "ratio spread is zero or undefined", transform=ax.transAxes, ha="center", color="0.4")
        if ct is not None:
            ax.axvline(ct, color="k", ls=":", lw=1.3, gid="ctime",
                       label=f"CTime = {ct:.1f} s (std/mean $\\leq$ {metrics.CTIME_CV_THRESHOLD:.0%} after)")
        final = std[-1] if std.size else math.nan
        _time_axis(ax, run.t)
        ax.set_ylabel(r"CCost = std$(R_i)$")
        ax.grid(alpha=0.12, which="minor")
        ax.legend(loc="best")
        ct_txt = "N/A" if ct is None else f"{ct:.1f} s"
        ax.set_title(f.title(f"Fig. 7: coverage cost (final {final:.4g}, CTime {ct_txt})"))
    return fig


def _save(fig: Figure | None, path: Path, out: list[Path]) -> None:
    if fig is None:
        return
    fig.savefig(path, dpi=DPI)
    out.append(path)


def plot_run(run: Run | str | Path, out_dir: str | Path) -> list[Path]:
    """Write the single-run figures (Fig. 2/4, 3/5, 6, 9, 7) of ``run`` as PNG files into
    ``out_dir`` (created) and return their paths in that order; figures that do not
    apply (no obstacles: Fig. 6; one agent: Fig. 9) are skipped."""
    run = _as_run(run)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    obs = _Facts(run).has_obstacles
    out: list[Path] = []
    _save(fig_trajectories(run), out_dir / ("fig04_trajectories.png" if obs else "fig02_trajectories.png"), out)
    _save(fig_state(run), out_dir / ("fig05_state.png" if obs else "fig03_state.png"), out)
    _save(fig_obstacle_distance(run), out_dir / "fig06_obstacle_distance.png", out)
    _save(fig_min_auv_distance(run), out_dir / "fig09_min_auv_distance.png", out)
    _save(fig_cost(run), out_dir / "fig07_cost.png", out)
    return out
