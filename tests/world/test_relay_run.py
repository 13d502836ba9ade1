"""Relayed neighbour state in closed loop (Experiment 3, the robust agent, a hard acoustic range)."""

from __future__ import annotations

import os

import pytest

from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario

EXP3 = "scenarios/paper_obstacles.toml"
FULL = os.environ.get("AUVSWARM_FULL") == "1"  # the experiment-scale check below; its bounded variant is the first test


def _run(tmp_path, name, *sets):
    s = load_scenario(EXP3, ["agent.robust=true", "faults.channel.range_model=hard", "run.record_packets=false",
                             "agent.relay=false", "safety.link_range_m=0", *sets])  # relay alone, by name
    return run_inproc(s, tmp_path / name, progress=False)


def test_relay_keeps_everyone_informed_while_the_graph_is_connected(tmp_path):
    """200 s at a 600 m range: the start spreads beyond one acoustic hop within the first
    minutes. With relay the stalest state an agent uses is younger on average than without
    (states hop instead of waiting for a direct packet; measured 5.0 s against 6.8 s: once the
    graph splits both age to the 30 s timeout), at 4 relayed states per packet, and no distance
    goes below d_safe. A packet carries up to 4 relayed states (fewer once some are older than
    relay_max_age_s): 543 bytes on average against 145."""
    off = _run(tmp_path, "off", "faults.channel.range_m=600", "duration_s=200")
    on = _run(tmp_path, "on", "faults.channel.range_m=600", "duration_s=200", "agent.relay=true")
    for r in (off, on):
        assert r["violations"] == 0 and r["mad_m"] >= 50.0
    assert on["delivery_ratio"] < 0.9  # the range does cut links
    assert on["info_age_mean_s"] < 0.85 * off["info_age_mean_s"]
    assert off["packet_bytes_mean"] + 2 * 120 < on["packet_bytes_mean"] < off["packet_bytes_mean"] + 4 * 150 + 16


@pytest.mark.slow
@pytest.mark.skipif(not FULL, reason="three 1500 s runs: AUVSWARM_FULL=1")
def test_relay_restores_consensus_where_the_graph_stays_connected(tmp_path):
    """Experiment 3 (seed 1), 1500 s, 2000 m hard range: with relay every agent knows every
    other through a hop or two and the run is the perfect channel's to the digits that matter
    (ccost_cv 8.0e-16, CTime 381 s against 9.6e-16, 382 s); without relay an agent partitions
    with neighbours it has not heard for up to 30 s and the ratios balance only at the very end
    (9.4e-3 at CTime 1490 s). At 1000 m the perfect channel's equilibrium is itself split
    (its longest spanning-tree edge is 1609 m): relay keeps the run safe and halves the spread
    (0.13 against 0.25) but cannot balance it (README, "Acoustic range and relayed state")."""
    on = _run(tmp_path, "on", "faults.channel.range_m=2000", "agent.relay=true")
    off = _run(tmp_path, "off", "faults.channel.range_m=2000")
    assert on["violations"] == 0 and on["ccost_cv"] <= 1e-12 and on["ctime_s"] <= 400.0
    assert off["ccost_cv"] > 1e-3 and off["ctime_s"] > on["ctime_s"] + 600.0
    short = _run(tmp_path, "short", "faults.channel.range_m=1000", "agent.relay=true")
    assert short["violations"] == 0 and short["ccost_cv"] < 0.2


def test_the_channel_charges_the_relay_digest_air_time(tmp_path):
    """bitrate_bps: a delivered copy's age is the air time of its own frame (8 size / bitrate)
    rounded up to the next tick; 1200 bit/s makes a plain 145-byte frame take 0.97 s (age
    1.0 s) and a relay frame with four states (about 670 bytes) 4.5 s."""
    sets = ["faults.channel.bitrate_bps=1200", "duration_s=20", "faults.channel.range_model=none"]
    plain = _run(tmp_path, "plain", *sets)
    relay = _run(tmp_path, "relay", *sets, "agent.relay=true")
    assert plain["packet_age_max_s"] == pytest.approx(1.0, abs=0.05)
    air = 8.0 * relay["packet_bytes_mean"] / 1200.0
    assert relay["packet_age_mean_s"] == pytest.approx(air, abs=0.6)
    assert relay["packet_age_max_s"] > 3.5
