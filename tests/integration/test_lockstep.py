"""Lockstep over Zenoh equals inproc: same seed, same trajectory_sha256 (docs/design.md §3)."""

from __future__ import annotations

import os
import tempfile

import pytest

from tests.integration.conftest import OBSTACLES
from world.engines import zenoh_engine
from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario

pytestmark = pytest.mark.zenoh

DURATION = "8"


@pytest.mark.timeout(90)
def test_lockstep_equals_inproc_and_itself(launch, tmp_path):
    ref = run_inproc(load_scenario(OBSTACLES, [f"duration_s={DURATION}"]), tmp_path / "inproc", progress=False)
    sums = []
    for name in ("a", "b"):
        lx = launch(name, OBSTACLES, "--engine", "lockstep", "--duration", DURATION)
        assert lx.wait(60) == 0, lx.stderr
        sums.append(lx.summary())
    for s in sums:
        assert s["engine"] == "lockstep"
        assert s["ticks"] == ref["ticks"]
        assert s["unresponsive_ticks"] == {} and s["rejected_messages"] == 0
        assert s["tick_rtt_ms"]["n"] == ref["ticks"]
    assert sums[0]["trajectory_sha256"] == ref["trajectory_sha256"], "lockstep differs from inproc"
    assert sums[1]["trajectory_sha256"] == sums[0]["trajectory_sha256"], "two lockstep runs differ"
    assert sums[0]["scenario_digest"] == ref["scenario_digest"]


@pytest.mark.timeout(90)
def test_scheduled_process_faults_stay_deterministic(launch, tmp_path):
    """faults.process executed on the real processes (kill: SIGKILL; restart: a new process
    with --incarnation 1 that joins; freeze/thaw: SIGSTOP/SIGCONT, long enough in wall time
    for the frozen agent's link lease to expire and the client to reconnect) gives the
    inproc trajectory."""
    faults = ('faults.process=[{t_s=1.0, agent=2, action="kill"}, {t_s=3.0, agent=2, action="restart"}, '
              '{t_s=4.0, agent=3, action="freeze"}, {t_s=24.0, agent=3, action="thaw"}]')
    duration = "30"
    ref = run_inproc(load_scenario(OBSTACLES, [f"duration_s={duration}", faults]), tmp_path / "inproc",
                     progress=False)
    lx = launch("faults", OBSTACLES, "--engine", "lockstep", "--duration", duration, "--set", faults)
    assert lx.wait(60) == 0, lx.stderr
    s = lx.summary()
    assert s["agents_lost"] == [2]
    assert [e[1:] for e in s["process_events"]] == [[2, "kill"], [2, "restart"], [3, "freeze"], [3, "thaw"]]
    assert s["unresponsive_ticks"] == {}
    assert s["trajectory_sha256"] == ref["trajectory_sha256"]


@pytest.mark.timeout(90)
def test_channel_faults_and_the_robust_agent_stay_deterministic(launch, tmp_path):
    """The same channel faults (bursty loss, latency, jitter, duplication,
    corruption) in lockstep give the inproc trajectory, with the robust agent."""
    sets = ["faults.channel.dropout=0.3", "faults.channel.burst_len=3.0", "faults.channel.latency_s=0.7",
            "faults.channel.jitter_s=0.3", "faults.channel.duplicate=0.1", "faults.channel.corrupt=0.1",
            "agent.robust=true"]
    ref = run_inproc(load_scenario(OBSTACLES, [f"duration_s={DURATION}", *sets]), tmp_path / "inproc",
                     progress=False)
    args = [a for s in sets for a in ("--set", s)]
    lx = launch("chan", OBSTACLES, "--engine", "lockstep", "--duration", DURATION, *args)
    assert lx.wait(60) == 0, lx.stderr
    s = lx.summary()
    assert s["corrupt_rejected"] == ref["corrupt_rejected"] > 0
    assert s["packets_delivered"] == ref["packets_delivered"]
    assert s["trajectory_sha256"] == ref["trajectory_sha256"]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("link", ["unix", "tcp"])
def test_spawned_agents_on_either_local_link_equal_inproc_and_leave_no_socket(tmp_path, monkeypatch, link):
    sock_root = tempfile.mkdtemp(prefix="auvswarm-t-")  # short: socket paths are limited to ~100 bytes
    monkeypatch.setattr(tempfile, "tempdir", sock_root)
    sc = load_scenario(OBSTACLES, [f"duration_s={DURATION}"])
    ref = run_inproc(sc, tmp_path / "inproc", progress=False)
    s = zenoh_engine.run(sc, tmp_path / link, engine="lockstep", progress=False, local_link=link)
    assert s["agents_link"] == link
    assert s["trajectory_sha256"] == ref["trajectory_sha256"]
    assert s["unresponsive_ticks"] == {} and s["rejected_messages"] == 0
    assert os.listdir(sock_root) == [], "the world's socket directory outlived the run"
    os.rmdir(sock_root)


def test_an_unknown_local_link_is_named(tmp_path):
    sc = load_scenario(OBSTACLES, [f"duration_s={DURATION}"])
    with pytest.raises(ValueError, match=r"^local_link: expected one of unix, tcp, found 'udp'$"):
        zenoh_engine.run(sc, tmp_path / "x", engine="lockstep", progress=False, local_link="udp")
