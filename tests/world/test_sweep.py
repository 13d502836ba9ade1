"""``auvswarm sweep``: the grid, the CSV, resuming, determinism, up-front
validation, failed runs, and the figures. Real runs are 3 s of simulated time on 2
spawn workers so the module stays well under a minute; the Dask path runs on real
``dask.distributed`` LocalClusters with worker processes (dask and distributed are in
the test extra)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from world.tools.cli import main as cli_main
from world.errors import ScenarioError
from world.tools.sweep import (MAIN_METRICS, _CsvSink, build_grid, parse_vary, split_values, sweep)
from world.truth.scenario import parse_value
from world.tools.sweep_plots import MIN_SEEDS_FOR_HISTOGRAMS, distribution_groups, metric_stats, plot_sweep

SCENARIO = str(Path(__file__).resolve().parents[2] / "scenarios" / "paper_obstacles.toml")
DURATION = 3.0
ROBUST = "agent.robust"


def read_csv(path: str | Path) -> list[dict]:
    """Rows of a ``sweep.csv`` with values parsed back (numbers, booleans, empty -> None)."""
    out = []
    with Path(path).open(newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            row = {}
            for k, v in r.items():
                if k in ("error", "run_dir", "status", "trajectory_sha256", "scenario_digest"):
                    row[k] = v
                else:
                    row[k] = None if v == "" else parse_value(v)
            out.append(row)
    return out


@pytest.fixture(scope="module")
def first(tmp_path_factory):
    """robust false/true x seeds 1, 2 on two workers, with figures."""
    out = tmp_path_factory.mktemp("sweep")
    res = sweep(SCENARIO, vary=[f"{ROBUST}=false,true"], seeds=2, duration_s=DURATION, jobs=2, out_dir=out,
                progress=False, log=lambda m: None)
    return res


# ----------------------------------------------------------------------------- parsing

def test_split_values_keeps_arrays_and_quoted_commas():
    assert split_values('0,0.5, 1') == ["0", "0.5", "1"]
    assert split_values('[1, 2],[3, 4]') == ["[1, 2]", "[3, 4]"]
    assert split_values('"a,b",lloyd') == ['"a,b"', "lloyd"]


def test_parse_vary_types_and_errors():
    assert parse_vary(["agent.robust=false,true", "faults.channel.dropout=0,0.25"]) == [
        ("agent.robust", [False, True]), ("faults.channel.dropout", [0, 0.25])]
    assert parse_vary(["agent.controller=proposed,lloyd"]) == [("agent.controller", ["proposed", "lloyd"])]
    with pytest.raises(ScenarioError, match=r"^--vary: expected KEY=V1,V2,\.\.\., found 'agent\.robust'$"):
        parse_vary(["agent.robust"])
    with pytest.raises(ScenarioError, match=r"^--vary agent\.robust: expected each key once, found it twice$"):
        parse_vary(["agent.robust=true", "agent.robust=false"])
    with pytest.raises(ScenarioError, match=r"^--vary faults\.channel\.dropout: expected distinct values, "
                                            r"found 0\.5 twice$"):
        parse_vary(["faults.channel.dropout=0.5,0.5"])
    with pytest.raises(ScenarioError, match=r"^--vary seed: expected the seeds from --seeds"):
        parse_vary(["seed=1,2"])


def test_a_per_agent_form_can_be_varied():
    """A table value (a per-agent form) is passed on as an inline TOML table: the swarm size
    and the form vary together."""
    from world.truth.scenario import load_scenario

    vary = parse_vary(["swarm.capability={pattern = [1, 2]},{linspace = [1, 3]}", "swarm.n=3,4"])
    grid = build_grid(SCENARIO, vary, [1], duration_s=DURATION)
    caps = [load_scenario(SCENARIO, p.overrides).swarm.capability for p in grid]
    assert caps[:3] == [(1.0, 2.0, 1.0), (1.0, 2.0, 1.0, 2.0), (1.0, 2.0, 3.0)]
    assert caps[3] == pytest.approx((1.0, 5 / 3, 7 / 3, 3.0), abs=1e-15)


def test_unknown_keyword_argument_raises(tmp_path):
    with pytest.raises(TypeError, match="duration"):
        sweep(SCENARIO, vary=[f"{ROBUST}=true"], seeds=1, duration=3.0, out_dir=tmp_path)  # type: ignore[call-arg]


def test_seeds_and_jobs_validated(tmp_path):
    with pytest.raises(ValueError, match=r"^seeds: expected an integer >= 1, found 0$"):
        sweep(SCENARIO, vary=[f"{ROBUST}=true"], seeds=0, out_dir=tmp_path)
    with pytest.raises(ValueError, match=r"^jobs: expected an integer >= 1 or None, found 0$"):
        sweep(SCENARIO, vary=[f"{ROBUST}=true"], seeds=1, jobs=0, out_dir=tmp_path)


# ----------------------------------------------------------------------------- validation up front

def test_typo_in_a_vary_key_fails_before_any_run(tmp_path):
    out = tmp_path / "typo"
    with pytest.raises(ScenarioError) as info:
        sweep(SCENARIO, vary=["faults.channel.dropotu=0,0.5"], seeds=2, duration_s=DURATION, out_dir=out)
    assert str(info.value) == "faults.channel.dropotu: unknown key, did you mean 'dropout'?"
    assert info.value.key == "faults.channel.dropotu"
    assert not out.exists()


def test_bad_value_anywhere_in_the_grid_fails_before_any_run(tmp_path, capsys):
    out = tmp_path / "bad"
    rc = cli_main(["sweep", SCENARIO, "--vary", f"{ROBUST}=false,true", "--vary", "faults.channel.dropout=0,1.5",
                   "--seeds", "2", "--duration", "3", "--out", str(out)])
    assert rc == 2
    assert capsys.readouterr().err == ("auvswarm: scenario error: faults.channel.dropout: expected a number in "
                                       "[0, 1], found 1.5\n")
    assert not out.exists()


# ----------------------------------------------------------------------------- a real sweep

def test_csv_has_one_row_per_grid_point(first):
    res = first
    assert (res.ran, res.reused, res.failed) == (4, 0, 0)
    rows = read_csv(res.csv_path)
    assert [(r["index"], r[ROBUST], r["seed"]) for r in rows] == [
        (0, False, 1), (1, False, 2), (2, True, 1), (3, True, 2)]
    with res.csv_path.open(newline="") as fh:
        header = next(csv.reader(fh))
    assert header[:5] == ["index", ROBUST, "seed", "status", "error"]
    assert header[-1] == "run_dir"
    for col in (*MAIN_METRICS, "ccost", "runtime_ms", "packet_age_max_s", "wall_s", "trajectory_sha256",
                "scenario_digest", "packets_sent"):
        assert col in header, col
    for r in rows:
        assert r["status"] == "ran" and r["error"] == ""
        assert r["duration_s"] == pytest.approx(DURATION)
        run_dir = res.out_dir / r["run_dir"]
        assert run_dir.parent == res.out_dir / "runs"
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["trajectory_sha256"] == r["trajectory_sha256"]
        assert summary["seed"] == r["seed"]
        assert not (run_dir / "figures").exists()  # figures off per run
    grid = json.loads(res.json_path.read_text())
    assert grid["vary"] == [{"key": ROBUST, "values": [False, True]}]
    assert grid["seeds"] == [1, 2] and len(grid["points"]) == 4
    assert grid["points"][2]["run_dir"] == "runs/0002-robust=true_seed=1"


def test_figures_for_every_metric(first):
    names = {p.name for p in first.figures}
    assert {f"{m}_vs_{ROBUST}.png" for m in MAIN_METRICS} <= names
    assert f"overview_{ROBUST}.png" in names
    assert all(p.stat().st_size > 5000 for p in first.figures)


def test_resume_does_not_rerun(first, capsys):
    res = first
    db = {r["run_dir"]: (res.out_dir / r["run_dir"] / "recording.sqlite").stat().st_mtime_ns for r in res.rows}
    said: list[str] = []
    again = sweep(SCENARIO, vary=[f"{ROBUST}=false,true"], seeds=2, duration_s=DURATION, jobs=2,
                  out_dir=res.out_dir, progress=False, figures=False, log=said.append)
    assert (again.ran, again.reused, again.failed) == (0, 4, 0)
    assert said == ["sweep: 4 of 4 runs already done (summary.json with the same scenario digest), not rerun"]
    assert {r["run_dir"]: (res.out_dir / r["run_dir"] / "recording.sqlite").stat().st_mtime_ns
            for r in again.rows} == db
    rows = read_csv(again.csv_path)
    assert [r["status"] for r in rows] == ["reused"] * 4
    assert [r["trajectory_sha256"] for r in rows] == [r["trajectory_sha256"] for r in res.rows]


def test_same_seed_same_trajectory_across_sweeps(first, tmp_path):
    """A second sweep (seed base 2, one seed, robust only) reproduces the first sweep's
    (robust=true, seed=2) trajectory byte for byte; the seeds differ from each other."""
    second = sweep(SCENARIO, vary=[f"{ROBUST}=true"], seeds=1, seed_base=2, duration_s=DURATION, jobs=1,
                   out_dir=tmp_path, progress=False, figures=False, log=lambda m: None)
    (row,) = read_csv(second.csv_path)
    ref = {(r[ROBUST], r["seed"]): r["trajectory_sha256"] for r in read_csv(first.csv_path)}
    assert row["seed"] == 2 and row[ROBUST] is True
    assert row["trajectory_sha256"] == ref[(True, 2)]
    assert ref[(True, 1)] != ref[(True, 2)]


def test_failed_run_is_a_row_and_the_exit_code_is_nonzero(tmp_path, capsys):
    """A worker that raises (here: its run directory is a file) becomes an ``error`` row;
    the other run completes."""
    out = tmp_path / "fail"
    grid = build_grid(SCENARIO, [("faults.channel.dropout", [0.0, 0.5])], [1], duration_s=DURATION)
    blocker = out / grid[1].run_dir
    blocker.parent.mkdir(parents=True)
    blocker.write_text("not a directory")
    rc = cli_main(["sweep", SCENARIO, "--vary", "faults.channel.dropout=0.0,0.5", "--seeds", "1", "--duration", "3",
                   "--jobs", "2", "--out", str(out), "--no-figures"])
    assert rc == 1
    captured = capsys.readouterr()
    assert "sweep: 2 runs (1 ran, 0 reused, 1 failed)" in captured.out
    ok, bad = read_csv(out / "sweep.csv")
    assert ok["status"] == "ran" and ok["violations"] is not None
    assert bad["status"] == "error" and bad["error"].startswith("RecordingError: run_dir: expected a directory, found a file")
    assert bad["faults.channel.dropout"] == 0.5 and bad["violations"] is None


# ----------------------------------------------------------------------------- pure pieces

def test_csv_sink_flushes_each_row(tmp_path):
    path = tmp_path / "sweep.csv"
    sink = _CsvSink(path, ["k"])
    sink.add({"index": 1, "k": 2, "seed": 1, "status": "error", "error": "boom", "run_dir": "runs/1"}, None)
    assert not path.exists()  # waits for a summary to fix the columns
    sink.add({"index": 0, "k": 1, "seed": 1, "status": "ran", "error": "", "run_dir": "runs/0", "violations": 0},
             {"violations": 0, "seed": 1, "ratios_final": [1.0]})
    rows = read_csv(path)  # before close: already on disk
    assert [(r["index"], r["status"]) for r in rows] == [(1, "error"), (0, "ran")]
    assert "ratios_final" not in rows[0]
    sink.close()


def _synthetic_rows():
    rows = []
    i = 0
    for robust in (False, True):
        for d in (0.0, 0.4, 0.8):
            for seed in (1, 2, 3):
                rows.append({"index": i, "faults.channel.dropout": d, ROBUST: robust, "seed": seed, "status": "ran",
                             "violations": 0 if robust else int(100 * d * seed), "ccost_cv": 1e-3 * (1 + d) * seed,
                             "ctime_s": None if d > 0.5 else 500.0 + seed})
                i += 1
    rows[-1] = {**rows[-1], "status": "error", "violations": None}
    return rows


def test_metric_stats_median_quartiles_and_na():
    rows = _synthetic_rows()
    lines = metric_stats(rows, "faults.channel.dropout", "violations", ["faults.channel.dropout", ROBUST])
    paper = dict(lines[((ROBUST, False),)])
    assert paper[0.4] == {"median": 80.0, "q1": 60.0, "q3": 100.0, "min": 40.0, "max": 120.0, "n": 3, "missing": 0}
    robust = dict(lines[((ROBUST, True),)])
    assert robust[0.8]["n"] == 2  # the error row is left out
    ct = dict(metric_stats(rows, "faults.channel.dropout", "ctime_s", ["faults.channel.dropout", ROBUST])
              [((ROBUST, False),)])
    assert ct[0.8] == {"n": 0, "missing": 3}


def test_plot_sweep_numeric_and_categorical(tmp_path):
    rows = _synthetic_rows()
    paths = plot_sweep(rows, ["faults.channel.dropout", ROBUST], tmp_path,
                       metrics=["violations", "ccost_cv", "ctime_s"], title="synthetic")
    assert sorted(p.name for p in paths) == sorted(
        [f"{m}_vs_{k}.png" for k in ("faults.channel.dropout", ROBUST) for m in ("violations", "ccost_cv", "ctime_s")]
        + ["overview_faults.channel.dropout.png", f"overview_{ROBUST}.png"])
    assert plot_sweep([], ["x"], tmp_path / "none") == []


def test_distributions_per_grid_point_and_their_figure(tmp_path):
    """A Monte-Carlo sweep (one key, many seeds): each grid point's finite values, sorted, the
    n/a and error rows left out; ``distributions.png`` only from MIN_SEEDS_FOR_HISTOGRAMS seeds on."""
    n = MIN_SEEDS_FOR_HISTOGRAMS
    rows = [{"index": i, "agent.nominal": nom, "seed": s, "status": "ran", "violations": 0,
             "ctime_s": None if s == 1 and nom == "smooth" else 100.0 * s + (nom == "smooth"),
             "ccost_cv": 10.0 ** -s} for i, (nom, s) in enumerate((nom, s) for nom in ("paper", "smooth")
                                                                   for s in range(1, n + 1))]
    rows[-1] = {**rows[-1], "status": "error", "ctime_s": None}
    g = distribution_groups(rows, ["agent.nominal"], "ctime_s")
    assert g == {(("agent.nominal", "paper"),): [100.0 * s for s in range(1, n + 1)],
                 (("agent.nominal", "smooth"),): [100.0 * s + 1 for s in range(2, n)]}
    names = {p.name for p in plot_sweep(rows, ["agent.nominal"], tmp_path, metrics=["ctime_s", "ccost_cv"])}
    assert "distributions.png" in names and (tmp_path / "distributions.png").read_bytes()[:4] == b"\x89PNG"
    fewer = [r for r in rows if r["seed"] < n]
    assert "distributions.png" not in {p.name for p in plot_sweep(fewer, ["agent.nominal"], tmp_path / "few")}


def test_one_process_fault_is_swept_by_its_fields():
    """``faults.process.0.<field>`` sets the one fault of a sweep point (the array entry is made
    on first use), so a grid of actions x agents x times x freeze durations is a product."""
    from world.truth.scenario import load_scenario

    grid = build_grid(SCENARIO, parse_vary(["faults.process.0.agent=1,4", "faults.process.0.for_s=5,20"]), [1],
                      duration_s=DURATION, overrides=["faults.process.0.action=freeze", "faults.process.0.t_s=3"])
    faults = [load_scenario(SCENARIO, p.overrides).faults.process for p in grid]
    assert [(f[0].agent, f[0].for_s, f[0].action, f[0].t_s) for f in faults] == [
        (1, 5.0, "freeze", 3.0), (1, 20.0, "freeze", 3.0), (4, 5.0, "freeze", 3.0), (4, 20.0, "freeze", 3.0)]
    assert len({p.digest for p in grid}) == 4


# ----------------------------------------------------------------------------- Dask

@pytest.fixture(scope="module")
def cluster():
    """A real dask.distributed LocalCluster: two single-threaded worker processes on
    127.0.0.1, and no retry of a task whose worker died (so a killed worker fails its run)."""
    import dask
    import distributed
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        lc = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                      dashboard_address=None)
    try:
        yield lc
    finally:
        lc.close()


def _comparable(rows):
    """The rows without what depends on the machine or the executor (timings)."""
    return [{k: v for k, v in r.items() if k not in ("wall_s", "runtime_ms", "realtime_factor", "status")} for r in rows]


def test_dask_cluster_gives_the_same_rows(first, cluster, tmp_path):
    """The same grid on a Dask cluster: the same rows (every metric, every trajectory hash) in
    the same resumable sweep.csv as the local pool's; rerun, nothing runs again."""
    said: list[str] = []
    res = sweep(SCENARIO, vary=[f"{ROBUST}=false,true"], seeds=2, duration_s=DURATION, out_dir=tmp_path,
                progress=False, figures=False, dask=cluster.scheduler_address, log=said.append)
    assert (res.ran, res.failed) == (4, 0)
    assert said[0] == f"sweep: on the Dask cluster at {cluster.scheduler_address} (2 workers now)"
    assert _comparable(read_csv(res.csv_path)) == _comparable(read_csv(first.csv_path))
    again = sweep(SCENARIO, vary=[f"{ROBUST}=false,true"], seeds=2, duration_s=DURATION, out_dir=tmp_path,
                  progress=False, figures=False, dask=cluster.scheduler_address, log=lambda m: None)
    assert (again.ran, again.reused) == (0, 4)


def test_dask_dead_worker_is_an_error_row(cluster, tmp_path):
    """A worker killed (SIGKILL) under a run: that run is a row with status error (KilledWorker),
    the other run completes; no hang."""
    import os
    import signal
    import threading
    import time

    from distributed import Client

    killed: list[str] = []

    def kill_one():
        with Client(cluster.scheduler_address) as c:
            end = time.monotonic() + 120
            while time.monotonic() < end:
                busy = [w for w, keys in c.processing().items() if keys]
                if busy:
                    pid = c.run(os.getpid, workers=[busy[0]])[busy[0]]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(busy[0])
                    return
                time.sleep(0.05)

    killer = threading.Thread(target=kill_one, daemon=True)
    killer.start()
    res = sweep(SCENARIO, vary=["faults.channel.dropout=0.0,0.5"], seeds=1, duration_s=150.0, out_dir=tmp_path,
                progress=False, figures=False, dask=cluster.scheduler_address, log=lambda m: None)
    killer.join(timeout=60)
    assert killed
    statuses = sorted(r["status"] for r in read_csv(res.csv_path))
    assert statuses == ["error", "ran"] and res.failed == 1
    (bad,) = [r for r in res.rows if r["status"] == "error"]
    assert bad["error"].startswith("KilledWorker") and bad.get("violations") is None


def test_dask_without_workers_fails_the_rows(tmp_path, monkeypatch):
    """A cluster with no worker: the waiting runs become error rows after DASK_NO_WORKER_S."""
    import distributed
    from world.tools import sweep_pools

    monkeypatch.setattr(sweep_pools, "DASK_NO_WORKER_S", 1.0)
    monkeypatch.setattr(sweep_pools, "WATCH_S", 0.2)
    with distributed.LocalCluster(n_workers=0, processes=True, host="127.0.0.1", dashboard_address=None) as lc:
        res = sweep(SCENARIO, vary=[f"{ROBUST}=false,true"], seeds=1, duration_s=DURATION, out_dir=tmp_path,
                    progress=False, figures=False, dask=lc.scheduler_address, log=lambda m: None)
    assert res.failed == 2
    assert [r["error"] for r in read_csv(res.csv_path)] == ["DaskError: no worker on the cluster for 1 s"] * 2


def test_dask_local_cluster_is_local_and_tls(tmp_path):
    """``dask="local"`` starts its own LocalCluster: every socket on 127.0.0.1, the scheduler
    and workers on TLS only (a plain client is refused), the HTTP listeners without pages."""
    import urllib.error
    import urllib.request

    import distributed
    import psutil
    from world.tools.sweep_pools import dask_pool

    def listeners():
        return {c.laddr for c in psutil.Process().net_connections("tcp") if c.status == psutil.CONN_LISTEN}

    before = listeners()  # another test's cluster may live in this process
    with dask_pool("local", 1, lambda m: None) as (executor, _, _):
        client = executor._client
        addr = client.scheduler.address
        assert addr.startswith("tls://127.0.0.1:")
        assert all(w.startswith("tls://127.0.0.1:") for w in client.scheduler_info()["workers"])
        with pytest.raises(Exception):
            distributed.Client(addr, timeout="3s")
        listening = sorted(listeners() - before)
        assert listening and all(ip == "127.0.0.1" for ip, _ in listening)
        answers = []
        for ip, port in listening:  # the TLS listeners drop a plain request; the HTTP ones have no pages
            try:
                urllib.request.urlopen(f"http://{ip}:{port}/info/main/workers.html", timeout=30)
                answers.append(200)
            except urllib.error.HTTPError as exc:
                answers.append(exc.code)
            except (ConnectionError, urllib.error.URLError):
                answers.append("dropped")
        assert 404 in answers and 200 not in answers and set(answers) <= {404, "dropped"}
    said: list[str] = []
    res = sweep(SCENARIO, vary=[f"{ROBUST}=true"], seeds=1, duration_s=DURATION, out_dir=tmp_path, jobs=1,
                progress=False, figures=False, dask="local", log=said.append)
    assert res.ran == 1 and res.rows[0]["violations"] == 0
    assert said[0].startswith("sweep: Dask LocalCluster at tls://127.0.0.1:") and said[0].endswith("(1 worker processes)")


def test_unreachable_scheduler_is_an_engine_error(tmp_path, monkeypatch):
    from world.errors import EngineError
    from world.tools import sweep_pools

    monkeypatch.setattr(sweep_pools, "DASK_CONNECT_S", 2.0)
    with pytest.raises(EngineError, match=r"^--dask: expected a Dask scheduler at tcp://127\.0\.0\.1:1, found none "):
        sweep(SCENARIO, vary=[f"{ROBUST}=true"], seeds=1, duration_s=DURATION, out_dir=tmp_path, progress=False,
              figures=False, dask="tcp://127.0.0.1:1", log=lambda m: None)


def test_bad_dask_address_is_one_line(capsys):
    with pytest.raises(SystemExit) as info:
        cli_main(["sweep", SCENARIO, "--vary", f"{ROBUST}=true", "--seeds", "1", "--out", "x", "--dask", "scheduler"])
    assert info.value.code == 2
    assert capsys.readouterr().err.strip() == ("auvswarm sweep: --dask: expected 'local' or a scheduler address "
                                               "tls://HOST:PORT (or tcp://), found 'scheduler'")


def test_a_sweep_without_vary_is_the_seeds_alone(tmp_path, capsys):
    """``auvswarm sweep SCENARIO --seeds N`` (no ``--vary``): one grid point, N seeded runs, each
    its own start (a Monte Carlo, as docs/results.md's Monte Carlo section prints it)."""
    rc = cli_main(["sweep", SCENARIO, "--seeds", "2", "--duration", "1", "--out", str(tmp_path / "mc"), "--no-figures"])
    assert rc == 0, capsys.readouterr()
    rows = list(csv.DictReader((tmp_path / "mc" / "sweep.csv").open()))
    assert [r["seed"] for r in rows] == ["1", "2"] and all(r["status"] == "ran" for r in rows)
    assert rows[0]["trajectory_sha256"] != rows[1]["trajectory_sha256"]
