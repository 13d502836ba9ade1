import hashlib
import json
import os
import signal
import sqlite3
import struct
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from bus.messages import Diagnostics
from faults.history import ChannelEvent
from world.errors import RecordingError
from world.truth.recording import (
    DIAG_FIELDS, RECORDING_FILE, Recorder, load_run, read_summary, trajectory_sha256, write_summary,
)
from world.truth.scenario import parse_scenario, scenario_to_dict

ROOT = Path(__file__).resolve().parents[2]


def fake_run(K=30, N=3, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(K, N, 2)) * 1000, rng.normal(size=(K, N, 2)), rng.normal(size=(K, N, 2))


def test_round_trip(tmp_path):
    s = parse_scenario({"swarm": {"n": 3, "capability": [1, 2, 3]}})
    P, V, U = fake_run()
    with Recorder(tmp_path, scenario_to_dict(s), 3) as rec:
        for k in range(30):
            diags = [Diagnostics(workload=k + i, ratio=0.5 * k, area_m2=1e6, grad_norm=float(i), slack=0.1,
                                 h_min=float("inf") if i == 0 else 3.0, n_active=i, qp_status="solved",
                                 fallbacks=k // 10, perturbed=(k == 5), compute_ms=0.7, n_neighbours=2)
                     for i in range(3)]
            if k == 7:
                diags[1] = None  # agent gave no reply
            rec.record_tick(k, k * 0.1, P[k], V[k], U[k], diags, alive=[True, k < 20, True])
            rec.record_packet_events([
                ChannelEvent(kind="send", t=k * 0.1, sender=0, receiver=-1, seq=k, t_sent=k * 0.1),
                {"kind": "drop", "t": k * 0.1, "sender": 0, "receiver": 2, "seq": k, "reason": "loss"},
            ])
        rec.record_event(1.0, "agent_died", 1, {"signal": "SIGKILL"})
        rec.set_meta("engine", "inproc")
    write_summary(tmp_path, {"ccost": np.float64(0.15), "ctime_s": None, "mod_m": float("inf"), "n": np.int64(3)})

    run = load_run(tmp_path)
    assert run.closed and run.n_agents == 3 and run.n_ticks == 30
    np.testing.assert_array_equal(run.k, np.arange(30))
    np.testing.assert_allclose(run.t, np.arange(30) * 0.1, rtol=0, atol=0)
    np.testing.assert_array_equal(run.p, P)
    np.testing.assert_array_equal(run.v, V)
    np.testing.assert_array_equal(run.u, U)
    assert trajectory_sha256(run.p, run.v) == trajectory_sha256(P, V)
    assert run.alive[19, 1] and not run.alive[20, 1]
    assert run.workload[4, 2] == 6.0 and run.ratio[4, 0] == 2.0
    assert np.isinf(run.h_min[0, 0]) and run.h_min[0, 1] == 3.0
    assert run.n_active.dtype == np.int64 and run.n_active[0, 2] == 2
    assert run.perturbed[5].all() and not run.perturbed[6].any()
    assert run.qp_status[0, 0] == "solved"
    # the missing diagnostics row: NaN / -1 / False / ""
    assert np.isnan(run.workload[7, 1]) and run.n_active[7, 1] == -1
    assert not run.perturbed[7, 1] and run.qp_status[7, 1] == ""
    assert set(DIAG_FIELDS) <= set(run.diag)
    assert run.packets.size == 60
    assert run.packets["kind"][0] == "send" and run.packets["receiver"][0] == -1
    assert np.isnan(run.packets["t_deliver"][0])
    assert run.packets["reason"][1] == "loss" and np.isnan(run.packets["t_sent"][1])
    assert run.events["kind"][0] == "agent_died" and json.loads(run.events["detail"][0]) == {"signal": "SIGKILL"}
    assert run.meta["engine"] == "inproc"
    assert run.scenario == scenario_to_dict(s)
    assert parse_scenario(tomllib.loads((tmp_path / "scenario.toml").read_text())) == s
    assert run.summary == {"ccost": 0.15, "ctime_s": None, "mod_m": None, "n": 3}
    assert read_summary(tmp_path) == run.summary


def test_navigation_columns_and_a_version_1_recording(tmp_path):
    """Version 2 stores each tick's navigation error and bound (NULL without navigation, NaN when
    loaded); a version-1 recording (no such columns) still loads, its navigation all NaN."""
    s = parse_scenario({"swarm": {"n": 3, "capability": [1, 2, 3]}})
    P, V, U = fake_run(K=5)
    err, bound = np.array([0.5, 1.5, 2.5]), np.array([1.0, 1.0, 3.0])
    for name, nav in (("nav", (err, bound)), ("plain", (None, None))):
        with Recorder(tmp_path / name, scenario_to_dict(s), 3) as rec:
            for k in range(5):
                rec.record_tick(k, k * 0.1, P[k], V[k], U[k], nav_error=nav[0], nav_bound=nav[1])
    run = load_run(tmp_path / "nav")
    assert run.meta["version"] == "2"
    np.testing.assert_array_equal(run.nav_error, np.tile(err, (5, 1)))
    np.testing.assert_array_equal(run.nav_bound, np.tile(bound, (5, 1)))
    assert np.isnan(load_run(tmp_path / "plain").nav_error).all()
    con = sqlite3.connect(tmp_path / "nav" / RECORDING_FILE)  # what version 1 wrote
    with con:
        con.execute("ALTER TABLE agents DROP COLUMN nav_error_m")
        con.execute("ALTER TABLE agents DROP COLUMN nav_bound_m")
        con.execute("UPDATE meta SET value = '1' WHERE key = 'version'")
    con.close()
    old = load_run(tmp_path / "nav")
    np.testing.assert_array_equal(old.p, P)
    assert np.isnan(old.nav_error).all() and np.isnan(old.nav_bound).all()


def test_refuses_to_overwrite(tmp_path):
    Recorder(tmp_path, {}, 1).close()
    with pytest.raises(RecordingError, match=r"^run_dir: expected a directory without a recording"):
        Recorder(tmp_path, {}, 1)
    Recorder(tmp_path, {}, 1, overwrite=True).close()


def test_closed_recorder_refuses_writes(tmp_path):
    rec = Recorder(tmp_path, {}, 1)
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RecordingError, match=r"^recorder: expected an open recording"):
        rec.record_event(0.0, "x")


def test_load_errors(tmp_path):
    with pytest.raises(RecordingError, match=r"^run_dir: expected a directory with recording.sqlite"):
        load_run(tmp_path)
    (tmp_path / RECORDING_FILE).write_bytes(b"not a database at all" * 100)
    with pytest.raises(RecordingError, match=r"expected an auvswarm recording"):
        load_run(tmp_path)


def test_unclosed_recording_is_readable_up_to_last_commit(tmp_path):
    P, V, U = fake_run(K=25, N=2)
    rec = Recorder(tmp_path, {}, 2, flush_every_s=1.0)
    for k in range(25):
        rec.record_tick(k, k * 0.1, P[k], V[k], U[k])
    # commits happened at t = 1.0 and 2.0 (ticks 0..20); 21..24 are still buffered
    run = load_run(tmp_path)
    assert not run.closed
    assert run.n_ticks == 21
    np.testing.assert_array_equal(run.p, P[:21])
    rec.close()
    assert load_run(tmp_path).n_ticks == 25


WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from world.truth.recording import Recorder
    rec = Recorder(sys.argv[1], {"name": "killed"}, 2, flush_every_s=1.0)
    p = np.zeros((2, 2))
    for k in range(35):
        rec.record_tick(k, k * 0.1, p + k, p, p)
        rec.record_event(k * 0.1, "tick")
    print("ready", flush=True)
    time.sleep(60)
""")


def test_killed_writer_leaves_a_readable_recording(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, env=env,
                            cwd=ROOT)
    try:
        assert proc.stdout.readline().strip() == b"ready"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    run = load_run(tmp_path)
    assert not run.closed
    assert run.n_ticks == 31  # committed at t = 1, 2, 3 s: ticks 0..30
    np.testing.assert_array_equal(run.p[:, 0, 0], np.arange(31))
    assert run.events.size >= 30
    # and any SQLite client can read it
    con = sqlite3.connect(tmp_path / RECORDING_FILE)
    assert con.execute("SELECT count(*) FROM agents").fetchone()[0] == 62
    con.close()


def test_trajectory_sha256_golden():
    p = np.array([[[1.0, 2.0], [3.0, 4.0]], [[1.5, 2.5], [-3.0, 0.25]]])
    v = np.array([[[0.1, 0.2], [0.0, -1.0]], [[5.0, 0.0], [1e-3, 2.0]]])
    golden = "b66a265ffa2f3a1f703a902524f89f848e688f2ab2873fe19db1c7e25653e0c3"
    assert trajectory_sha256(p, v) == golden
    order = [x for k in range(2) for a in range(2) for x in (*p[k, a], *v[k, a])]
    assert hashlib.sha256(struct.pack("<16d", *order)).hexdigest() == golden
    assert trajectory_sha256(p.astype(">f8"), v) == golden  # byte order of the input does not matter
    with pytest.raises(ValueError, match=r"^p, v: expected equal shapes \(K, N, 2\)"):
        trajectory_sha256(p[0], v[0])


def test_recording_overhead(tmp_path):
    """15000 ticks x 5 agents with diagnostics: well under the few-second budget."""
    K, N = 15000, 5
    P, V, U = fake_run(K=K, N=N)
    diags = [Diagnostics(workload=1.0, ratio=2.0, qp_status="solved", compute_ms=0.7) for _ in range(N)]
    t0 = time.perf_counter()
    with Recorder(tmp_path, {}, N) as rec:
        for k in range(K):
            rec.record_tick(k, k * 0.1, P[k], V[k], U[k], diags)
    elapsed = time.perf_counter() - t0
    assert elapsed < 5.0, elapsed  # measured ~0.5 s
    assert load_run(tmp_path).n_ticks == K
