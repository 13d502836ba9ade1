"""Relayed neighbour state over real agent processes and real Zenoh sessions: the relay digests
travel in cmd.pkt and obs.inbox through the schema, and the run is the inproc one."""

from __future__ import annotations

import pytest

from tests.integration.conftest import OBSTACLES
from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario

pytestmark = pytest.mark.zenoh


@pytest.mark.timeout(120)
def test_lockstep_with_relay_equals_inproc(launch, tmp_path):
    """A 400 m hard range cuts some links of the +-300 m start, so relayed states matter."""
    sets = ["agent.robust=true", "agent.relay=true", "faults.channel.range_model=hard",
            "faults.channel.range_m=400", "duration_s=8"]
    ref = run_inproc(load_scenario(OBSTACLES, sets), tmp_path / "inproc", progress=False)
    plain = run_inproc(load_scenario(OBSTACLES, sets[:1] + sets[2:] + ["agent.relay=false"]), tmp_path / "plain",
                       progress=False)
    assert plain["trajectory_sha256"] != ref["trajectory_sha256"]  # the relay changes what the agents know
    assert ref["packet_bytes_mean"] > plain["packet_bytes_mean"] + 300
    lx = launch("relay", OBSTACLES, "--engine", "lockstep", *[a for s in sets for a in ("--set", s)])
    assert lx.wait(90) == 0, lx.stderr
    s = lx.summary()
    assert s["unresponsive_ticks"] == {} and s["rejected_messages"] == 0
    assert s["packet_bytes_mean"] == ref["packet_bytes_mean"]
    assert s["trajectory_sha256"] == ref["trajectory_sha256"]
