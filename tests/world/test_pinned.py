"""Pinned behaviour: the trajectories of the four paper scenarios and the paper's main claim.

``trajectory_sha256`` (world.truth.recording) hashes every AUV's position and velocity at every
tick, so any change to the controller, the channel, the dynamics or the seed streams that
moves a single bit of one trajectory changes it. A commit that changes a pinned value must
say why (a bug fixed) in its message; a refactor never does. The lockstep twin of the last
pin (same run over real processes and Zenoh) is in tests/integration/test_pinned_lockstep.py.
"""

from __future__ import annotations

import pytest

from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario

# first 300 ticks (30 s) of each paper scenario under the paper preset (the paper's laws), in-process
PINNED_300_TICKS = {
    "paper_free": "84f93460b29719b40b326e57cc228a8c29fc5556580aea5fd7952894d4ee0982",
    "paper_free_sensing": "d6c8dcc8543c864cfc845ee623318265368e19d6fbc56db2d832da05b8669e13",
    "paper_obstacles": "b97bb1b673f61ab9e7119fd618bb854b603277dd9c7acfd1e24cdb13109f1365",
    "paper_obstacles_sensing": "d6c8dcc8543c864cfc845ee623318265368e19d6fbc56db2d832da05b8669e13",
}

# first 1000 ticks (100 s) of the obstacle scenarios: in the first 300 no obstacle row binds (the
# commands agree with the obstacle-free runs to 1.1e-13 m/s^2; an active obstacle row that does
# not bind can still enter DAQP's working set on the way and move the last bits: paper_obstacles'
# pin differs from paper_free's, the sensing pair's agree); from tick 798 (sensing: 799) the
# obstacle rows bend the trajectories away from the obstacle-free runs, so these pins hold the HOCBF rows
PINNED_OBSTACLES_1000_TICKS = {
    "paper_obstacles": "5c747613a76fc268a9af960bd8bc94e56c27675227d1156d618684741268ad0c",
    "paper_obstacles_sensing": "6fecca7c081753c854cc9f781252b6131b4c560f5cc3842dd3dd29b61efe6885",
}

# Experiment 3 under channel faults at the defaults (the robust agent), 8 s (80 ticks)
CHANNEL_FAULTS = [
    "faults.channel.dropout=0.3", "faults.channel.burst_len=3.0", "faults.channel.latency_s=0.7",
    "faults.channel.jitter_s=0.3", "faults.channel.duplicate=0.1", "faults.channel.corrupt=0.1",
    "agent.robust=true", "duration_s=8",
]
PINNED_CHANNEL_FAULTS = "0f175bb8a14efbbb5b2853092cb4d7a26982f2749f04304c8852033ebeeff3ae"


@pytest.mark.parametrize("name", sorted(PINNED_300_TICKS))
def test_paper_scenario_trajectory_is_pinned(name, tmp_path):
    s = load_scenario(f"scenarios/{name}.toml", ["preset=paper", "duration_s=30", "run.record_packets=false"])
    r = run_inproc(s, tmp_path / name, progress=False)
    assert r["ticks"] == 300
    assert r["trajectory_sha256"] == PINNED_300_TICKS[name]


@pytest.mark.parametrize("name", sorted(PINNED_OBSTACLES_1000_TICKS))
def test_obstacle_rows_are_pinned(name, tmp_path):
    s = load_scenario(f"scenarios/{name}.toml", ["preset=paper", "duration_s=100", "run.record_packets=false"])
    r = run_inproc(s, tmp_path / name, progress=False)
    assert r["ticks"] == 1000 and r["violations"] == 0
    assert r["trajectory_sha256"] == PINNED_OBSTACLES_1000_TICKS[name]


def test_channel_faults_with_the_robust_agent_are_pinned(tmp_path):
    r = run_inproc(load_scenario("scenarios/paper_obstacles.toml", CHANNEL_FAULTS), tmp_path / "chan",
                   progress=False)
    assert r["ticks"] == 80 and r["corrupt_rejected"] > 0
    assert r["trajectory_sha256"] == PINNED_CHANNEL_FAULTS


# first 300 ticks of each paper scenario at the defaults (docs/design.md, "The defaults")
PINNED_DEFAULTS_300_TICKS = {
    "paper_free": "e0edebd3d001061c1f06524c8f8ed4ea0709e662baf497f8394b528834c5c851",
    "paper_obstacles": "e0edebd3d001061c1f06524c8f8ed4ea0709e662baf497f8394b528834c5c851",
}


@pytest.mark.parametrize("name", sorted(PINNED_DEFAULTS_300_TICKS))
def test_the_defaults_trajectory_is_pinned(name, tmp_path):
    s = load_scenario(f"scenarios/{name}.toml", ["duration_s=30", "run.record_packets=false"])
    r = run_inproc(s, tmp_path / name, progress=False)
    assert r["ticks"] == 300 and r["violations"] == 0
    assert r["trajectory_sha256"] == PINNED_DEFAULTS_300_TICKS[name]


def test_experiment1_converges_to_consensus(tmp_path):
    """The paper's main claim (Sec. 5.1, Fig. 3a: the ratios agree "around t = 400 s"), bounded
    for CI: Experiment 1 from the paper's start reaches workload-to-capability consensus (ccost_cv
    below 1e-6; it is 2.3e-11 at 400 s and 6e-16 at 1500 s) with a convergence time under 400 s
    and no violation. Fails if the proposed controller stops converging or converges slower."""
    s = load_scenario("scenarios/paper_free.toml", ["duration_s=400", "run.record_packets=false"])
    r = run_inproc(s, tmp_path / "exp1", progress=False)
    assert r["ccost_cv"] < 1e-6, r["ccost_cv"]
    assert r["ctime_s"] is not None and r["ctime_s"] < 400.0, r["ctime_s"]
    assert r["violations"] == 0
