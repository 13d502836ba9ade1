"""The lockstep twin of tests/world/test_pinned.py's channel-fault pin: the same run over real
agent processes and real Zenoh sessions gives the pinned trajectory."""

from __future__ import annotations

import pytest

from tests.integration.conftest import OBSTACLES
from tests.world.test_pinned import CHANNEL_FAULTS, PINNED_CHANNEL_FAULTS

pytestmark = pytest.mark.zenoh


@pytest.mark.timeout(180)
def test_lockstep_channel_faults_with_the_robust_agent_are_pinned(launch):
    args = [a for s in CHANNEL_FAULTS for a in ("--set", s)]
    lx = launch("pinned", OBSTACLES, "--engine", "lockstep", *args)
    assert lx.wait(150) == 0, lx.stderr
    s = lx.summary()
    assert s["engine"] == "lockstep" and s["ticks"] == 80
    assert s["unresponsive_ticks"] == {}
    assert s["trajectory_sha256"] == PINNED_CHANNEL_FAULTS
