"""Figures from synthetic recordings (no controllers involved): files, PNG validity,
and that what is drawn is the data (distance minima, the actuator box, CTime)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from world.truth import metrics
from world.tools import comparison_plots, plots
from world.truth.recording import Recorder, load_run
from world.truth.scenario import parse_scenario, scenario_to_dict

PAPER_OBSTACLES = [{"center_m": [2500.0, 3300.0], "radius_m": 300.0},
                   {"center_m": [1800.0, 1900.0], "radius_m": 250.0},
                   {"center_m": [3200.0, 1900.0], "radius_m": 250.0}]
TARGETS = np.array([[2250.0, 4150.0], [1250.0, 1250.0], [3750.0, 1250.0], [2850.0, 4100.0], [1400.0, 900.0]])


def make_run(run_dir: Path, *, n: int = 5, ticks: int = 800, dt: float = 0.1, obstacles: bool = True,
             mode: str = "full", die: dict | None = None, nan_ticks: tuple = (), seed: int = 0,
             controller: str = "proposed", u_max: float = 1.5):
    """A synthetic but paper-like run: agents leave the centre for the Gaussian peaks with
    saturated, then decaying accelerations; R_i converge to 908, areas stratify.
    ``die`` = {agent: tick} kills agents; ``nan_ticks`` blanks the diagnostics there."""
    rng = np.random.default_rng(seed)
    s = parse_scenario({
        "name": "synthetic", "duration_s": ticks * dt, "dt_s": dt,
        "obstacles": PAPER_OBSTACLES if obstacles else [],
        "partition": {"mode": mode},
        "swarm": {"n": n, "capability": [1.0, 1.5, 2.0, 2.5, 3.0][:n] + [1.0] * max(0, n - 5),
                  "u_max_mps2": u_max},
        "agent": {"controller": controller},
    })
    sd = scenario_to_dict(s)
    die = die or {}
    p = 2500.0 + rng.uniform(-300, 300, size=(n, 2))
    v = np.zeros((n, 2))
    tgt = TARGETS[np.arange(n) % len(TARGETS)] + 40.0 * np.arange(n)[:, None] // len(TARGETS)
    r0 = rng.uniform(0, 2500, n)
    a_inf = np.linspace(0.35e7, 0.7e7, n)
    a0 = rng.uniform(0.2e7, 0.8e7, n)
    oc = np.array([o["center_m"] for o in PAPER_OBSTACLES]) if obstacles else np.zeros((0, 2))
    orad = np.array([o["radius_m"] for o in PAPER_OBSTACLES]) if obstacles else np.zeros(0)
    tau = ticks * dt / 6
    with Recorder(run_dir, sd, n) as rec:
        rec.set_meta("engine", "inproc")
        rec.set_meta("controller", controller)
        for k in range(ticks):
            t = k * dt
            alive = np.array([k < die.get(i, ticks + 1) for i in range(n)])
            e = tgt - p
            dist = np.linalg.norm(e, axis=1, keepdims=True)
            v_des = e / np.maximum(dist, 1e-9) * np.minimum(5.0, 0.01 * dist)
            a = 1.5 * (v_des - v)
            for c, r in zip(oc, orad):
                d = p - c
                dn = np.linalg.norm(d, axis=1, keepdims=True)
                push = np.clip((r + 150.0 - dn) / 50.0, 0.0, None)
                a += 1.5 * push * d / dn
            a += rng.normal(0, 0.05, a.shape) * (t > tau)
            u = np.clip(a, -u_max, u_max)
            u[~alive] = 0.0
            decay = np.exp(-t / tau)
            diags = []
            for i in range(n):
                if not alive[i] or k in nan_ticks:
                    diags.append(None)
                    continue
                if k == 0:  # before the first packet every agent believes it owns the domain
                    diags.append({"ratio": 2.5e7 / 929.79 / s.swarm.capability[i], "area_m2": 2.5e7,
                                  "n_neighbours": 0, "compute_ms": 0.5})
                    continue
                diags.append({"ratio": 908.0 + (r0[i] - 908.0) * decay + rng.normal(0, 0.3),
                              "area_m2": a_inf[i] + (a0[i] - a_inf[i]) * decay, "n_neighbours": n - 1,
                              "workload": 0.0, "compute_ms": 0.5, "slack": 0.0, "h_min": 1.0})
            rec.record_tick(k, t, p, v, u, diags, alive=alive)
            v_new = v + u * dt
            p = p + v * dt + 0.5 * u * dt * dt
            v = v_new
            p = np.clip(p, 1.0, 4999.0)
    return load_run(run_dir)


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def _check_pngs(paths, names, scale=1.0):
    assert [p.name for p in paths] == names
    for p in paths:
        w, h = _png_size(p)
        assert 600 * scale <= w <= 2500 * scale and 400 * scale <= h <= 2500 * scale, (p.name, w, h)
        assert p.stat().st_size > 20_000 * scale ** 2, p.name


@pytest.fixture
def low_dpi(monkeypatch):
    """Render at half resolution where only the file set matters (keeps the suite fast)."""
    monkeypatch.setattr(plots, "DPI", plots.DPI // 2)
    return 0.5


@pytest.fixture(scope="module")
def obstacle_run(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("obst") / "run")


@pytest.fixture(scope="module")
def free_run(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("free") / "run", obstacles=False, ticks=600)


def test_plot_run_obstacles_writes_all_figures(obstacle_run, tmp_path):
    paths = plots.plot_run(obstacle_run, tmp_path / "fig")
    _check_pngs(paths, ["fig04_trajectories.png", "fig05_state.png", "fig06_obstacle_distance.png",
                        "fig09_min_auv_distance.png", "fig07_cost.png"])


def test_plot_run_free_skips_obstacle_figure(free_run, tmp_path, low_dpi):
    paths = plots.plot_run(free_run.run_dir, tmp_path)  # a run directory works too
    _check_pngs(paths, ["fig02_trajectories.png", "fig03_state.png", "fig09_min_auv_distance.png",
                        "fig07_cost.png"], low_dpi)
    assert plots.fig_obstacle_distance(free_run) is None


def test_obstacle_distance_lines_are_the_true_distances(obstacle_run):
    fig = plots.fig_obstacle_distance(obstacle_run)
    f = plots._Facts(obstacle_run)
    expect = metrics.obstacle_distance(obstacle_run.p, f.obs_c, f.obs_r)
    ax = fig.axes[0]
    lines = {ln.get_gid(): ln for ln in ax.get_lines()}
    for i in range(obstacle_run.n_agents):
        ln = lines[f"obstacle_distance_{i}"]
        np.testing.assert_array_equal(ln.get_xdata(), obstacle_run.t)
        np.testing.assert_array_equal(ln.get_ydata(), expect[:, i])
    assert lines["d_safe"].get_ydata()[0] == 50.0


def test_min_auv_distance_line_is_the_pairwise_minimum(obstacle_run):
    fig = plots.fig_min_auv_distance(obstacle_run)
    ln = {ln.get_gid(): ln for ln in fig.axes[0].get_lines()}["min_auv_distance"]
    np.testing.assert_array_equal(ln.get_ydata(), metrics.pair_distance_min(obstacle_run.p))


def test_state_figure_box_lines_at_u_max(obstacle_run):
    fig = plots.fig_state(obstacle_run)
    main = [ax for ax in fig.axes if ax.get_title().startswith(("(c)", "(d)"))]
    assert len(main) == 2
    for ax in main:
        box = sorted(ln.get_ydata()[0] for ln in ax.get_lines() if ln.get_gid() == "u_max_box")
        assert box == [-1.5, 1.5]
        # every drawn command lies inside the box
        for ln in ax.get_lines():
            if ln.get_gid() is None:
                y = np.asarray(ln.get_ydata(), dtype=float)
                assert np.nanmax(np.abs(y)) <= 1.5 + 1e-12
    a = next(ax for ax in fig.axes if ax.get_title().startswith("(a)"))
    assert [ins.get_title() for ins in a.child_axes] == ["zoom: last 30 %"]


def test_cost_figure_marks_ctime(obstacle_run):
    std, cv = metrics.ratio_spread(obstacle_run.ratio, obstacle_run.alive)
    ct = metrics.ctime(obstacle_run.t, cv)
    assert ct is not None  # the synthetic ratios converge
    fig = plots.fig_cost(obstacle_run)
    ax = fig.axes[0]
    lines = {ln.get_gid(): ln for ln in ax.get_lines()}
    assert lines["ctime"].get_xdata()[0] == ct
    np.testing.assert_allclose(lines["ccost"].get_ydata(), std)
    assert ax.get_yscale() == "log"


def test_comparison_figures(obstacle_run, tmp_path, low_dpi):
    other = make_run(tmp_path / "lloyd", ticks=400, seed=3, controller="lloyd")
    runs = {"proposed": obstacle_run, "lloyd": other, "apf": other, "cbf_only": obstacle_run}
    paths = comparison_plots.plot_comparison(runs, tmp_path / "cmp")
    _check_pngs(paths, ["fig07_cost_comparison.png", "fig08_obstacle_distance_comparison.png",
                        "fig09_auv_distance_comparison.png", "fig10_trajectories_comparison.png",
                        "fig11_ratios_comparison.png"], low_dpi)
    fig = comparison_plots.fig_obstacle_distance_comparison(runs)
    lines = {ln.get_gid(): ln for ln in fig.axes[0].get_lines()}
    f = plots._Facts(other)
    expect = np.maximum(metrics.obstacle_distance(other.p, f.obs_c, f.obs_r).min(axis=1), 0.0)
    np.testing.assert_array_equal(lines["mod_lloyd"].get_ydata(), expect)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert labels[0].startswith("Proposed") and labels[1].startswith("Standard Lloyd")
    assert labels[2].startswith("APF-Based") and labels[3].startswith("CBF-Only")
    traj = comparison_plots.fig_trajectories_comparison(runs)
    assert [ax.get_title() for ax in traj.axes if ax.get_title()][:4] == [
        "(a) Proposed", "(b) Standard Lloyd", "(c) APF-Based", "(d) CBF-Only"]


def test_comparison_rejects_empty():
    with pytest.raises(ValueError, match="runs: expected a non-empty mapping"):
        comparison_plots.plot_comparison({}, "unused")


def test_dead_agent_nan_diagnostics_sensing_mode(tmp_path):
    run = make_run(tmp_path / "r", ticks=400, mode="sensing", die={1: 200}, nan_ticks=tuple(range(50, 60)))
    assert not run.alive[-1, 1]
    for build in (plots.fig_trajectories, plots.fig_obstacle_distance, plots.fig_min_auv_distance, plots.fig_cost):
        assert build(run) is not None
    # sensing circles of the live agents only (agent 2 is dead at the end)
    traj = plots.fig_trajectories(run)
    circles = [pt for pt in traj.axes[0].patches if pt.get_linestyle() == ":"]
    assert len(circles) == 4 and all(c.radius == 600.0 for c in circles)
    # the dead agent's ratio curve stops at its death
    fig = plots.fig_state(run)
    ax = next(ax for ax in fig.axes if ax.get_title().startswith("(a)"))
    ln = next(ln for ln in ax.get_lines() if ln.get_label().startswith("AUV 2"))
    y = np.asarray(ln.get_ydata(), dtype=float)
    assert np.isnan(y[200:]).all() and np.isfinite(y[1:50]).all()


def test_single_agent(tmp_path, low_dpi):
    run = make_run(tmp_path / "one", n=1, ticks=200, obstacles=False)
    paths = plots.plot_run(run, tmp_path / "fig")
    assert [p.name for p in paths] == ["fig02_trajectories.png", "fig03_state.png", "fig07_cost.png"]
    assert plots.fig_min_auv_distance(run) is None


def test_coincident_agents_share_one_exact_cell(tmp_path):
    """Coincident agents (which agent.coverage.partition rejects) share one cell of the exact
    partition, drawn as lines like any other."""
    run = make_run(tmp_path / "r", n=2, ticks=50, obstacles=False)
    f = plots._Facts(run)
    both = plots._partition_lines(f, np.array([[100.0, 100.0], [100.0, 100.0]]), np.array([600.0, 300.0]))
    one = plots._partition_lines(f, np.array([[100.0, 100.0]]), np.array([600.0]))
    assert both is not None and len(both) == len(one)
    assert all(np.array_equal(a, b) for a, b in zip(both, one))


def test_decimate_min_keeps_every_dip():
    t = np.arange(100_000) * 0.1
    y = 200.0 + 50.0 * np.sin(t / 30.0)
    y[12_345] = 3.0
    y[77_777] = np.nan
    tt, yy = plots.decimate_min(t, y, max_points=1000)
    assert tt.size <= 1000
    assert np.nanmin(yy) == 3.0 and tt[np.nanargmin(yy)] == t[12_345]
    assert np.all(np.diff(tt) > 0)
    # short series pass through unchanged
    t2, y2 = plots.decimate_min(t[:10], y[:10], max_points=1000)
    np.testing.assert_array_equal(y2, y[:10])


def test_decimate_envelope_keeps_extremes():
    t = np.arange(30_000) * 0.1
    y = np.where(np.arange(30_000) % 2 == 0, 1.5, -1.5)  # bang-bang chattering
    tt, yy = plots.decimate_envelope(t, y, max_points=500)
    assert tt.size <= 500 and yy.max() == 1.5 and yy.min() == -1.5
    assert np.all(np.diff(tt) >= 0)
    with pytest.raises(ValueError, match="t, y: expected equal 1-D shapes"):
        plots.decimate_envelope(t, y[:-1])


def test_long_run_is_decimated(tmp_path):
    run = make_run(tmp_path / "long", ticks=plots.MAX_POINTS + 500, obstacles=True)
    fig = plots.fig_obstacle_distance(run)
    lines = {ln.get_gid(): ln for ln in fig.axes[0].get_lines()}
    ln = lines["obstacle_distance_0"]
    assert len(ln.get_ydata()) <= plots.MAX_POINTS
    f = plots._Facts(run)
    d = metrics.obstacle_distance(run.p, f.obs_c, f.obs_r)[:, 0]
    assert np.min(ln.get_ydata()) == d.min()


def test_startup_tick_before_first_packet_is_left_out_of_ratio_and_area(obstacle_run):
    assert plots._warmup_ticks(obstacle_run) == 1
    fig = plots.fig_state(obstacle_run)
    assert obstacle_run.ratio[0, 0] > 20_000  # the run is not changed by plotting
    for title in ("(a)", "(b)"):
        ax = next(ax for ax in fig.axes if ax.get_title().startswith(title))
        assert ax.get_ylim()[1] < 3000 if title == "(a)" else ax.get_ylim()[1] < 10
        assert any(t.get_gid() == "warmup_note" for t in ax.texts)
        ln = next(ln for ln in ax.get_lines() if ln.get_label().startswith("AUV 1"))
        y = np.asarray(ln.get_ydata(), dtype=float)
        assert np.isnan(y[0]) and np.isfinite(y[1:]).all()


def test_trajectories_draw_the_path_and_the_final_voronoi_partition(obstacle_run):
    fig = plots.fig_trajectories(obstacle_run)
    ax = fig.axes[0]
    p = obstacle_run.p
    ln = next(ln for ln in ax.get_lines() if ln.get_label().startswith("AUV 3"))
    np.testing.assert_array_equal(np.column_stack([ln.get_xdata(), ln.get_ydata()]), p[:, 2, :])
    coll = next(c for c in ax.collections if c.get_gid() == "partition")
    segs = coll.get_segments()
    assert len(segs) >= 5
    final = p[-1]
    on_bisector = 0
    for seg in segs:
        mid = seg.mean(axis=0)
        d = np.sort(np.linalg.norm(final - mid, axis=1))
        on_edge = min(mid[0], mid[1], 5000.0 - mid[0], 5000.0 - mid[1]) < 1e-6
        assert on_edge or abs(d[0] - d[1]) < 1e-6 * d[1]  # full mode: plain Voronoi edges
        on_bisector += not on_edge
    assert on_bisector >= 4
    # obstacles: grey discs plus the dashed d_safe ring
    rings = sorted(pt.radius for pt in ax.patches if pt.get_linestyle() == "--")
    assert rings == [300.0, 300.0, 350.0]


def test_inputs_comparison_side_by_side(obstacle_run, free_run, tmp_path):
    """``auvswarm plot A B --inputs FILE``: one column per run, its title carrying the run's
    input metrics (world.truth.metrics), the box drawn at u_max in every panel."""
    from world.truth import metrics
    from world.tools.cli import main as cli_main

    fig = comparison_plots.fig_inputs_comparison({"first": obstacle_run, "second": free_run})
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    for key, run in (("first", obstacle_run), ("second", free_run)):
        m = metrics.input_metrics(run.u, 0.1, 1.5)
        assert any(t.startswith(f"({'a' if key == 'first' else 'b'}) {key}") and
                   f"{m['input_reversals']} full-box reversals" in t for t in titles), titles
    boxes = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid() == "u_max_box"]
    assert len(boxes) == 2 * 3 * 2 and {abs(ln.get_ydata()[0]) for ln in boxes} == {1.5}
    out = tmp_path / "inputs.png"
    assert cli_main(["plot", str(obstacle_run.run_dir), str(free_run.run_dir), "--inputs", str(out)]) == 0
    assert _png_size(out)[0] > 1000
