"""Connectivity maintenance in closed loop (``safety.link_range_m``, beyond the paper): Experiment 3,
the robust agent with relay, a hard acoustic range; and the scenario keys' validation."""

from __future__ import annotations

import numpy as np
import pytest

from world.truth.loop import run_inproc
from world.errors import ScenarioError
from world.truth.recording import load_run
from world.truth.scenario import load_scenario

EXP3 = "scenarios/paper_obstacles.toml"


def _split_times(run_dir, range_m: float) -> list[float]:
    """Times (every 1 s) at which the disk graph of radius ``range_m`` on the true positions has
    more than one component."""
    run = load_run(run_dir)
    out = []
    for k in range(0, run.n_ticks, 10):
        P = run.p[k]
        near = np.linalg.norm(P[:, None] - P[None, :], axis=-1) <= range_m
        seen, todo = {0}, [0]
        while todo:
            i = todo.pop()
            new = set(np.flatnonzero(near[i]).tolist()) - seen
            seen |= new
            todo += list(new)
        if len(seen) < len(P):
            out.append(float(run.t[k]))
    return out


def test_link_rows_keep_the_acoustic_graph_connected_where_it_splits_without_them(tmp_path):
    """300 s at a 1000 m hard range with relay: without link rows the swarm spreads beyond one
    connected acoustic graph within the first 200 s (the perfect channel's equilibrium has links
    of 1.6 km; README "Acoustic range and relayed neighbour state"); with link rows at 950 m the
    graph is connected at every sampled second (950 m is what ``safety.link_range_m = "auto"``,
    the default, gives at this range), every relayed state stays fresh, and no distance
    goes below d_safe."""
    sets = ["agent.robust=true", "agent.relay=true", "faults.channel.range_model=hard", "faults.channel.range_m=1000",
            "run.record_packets=false", "duration_s=300"]
    off = run_inproc(load_scenario(EXP3, sets + ["safety.link_range_m=0"]), tmp_path / "off", progress=False)
    on = run_inproc(load_scenario(EXP3, sets + ["safety.link_range_m=950"]), tmp_path / "on", progress=False)
    assert _split_times(tmp_path / "off", 1000.0)  # it does split without the rows
    assert _split_times(tmp_path / "on", 1000.0) == []
    assert off["info_age_max_s"] >= 29.0 and on["info_age_max_s"] < 1.0  # 30 s: the robust agent's timeout
    for r in (off, on):
        assert r["violations"] == 0 and r["mad_m"] >= 50.0 and r["mod_m"] >= 50.0


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_relay_links_and_the_capped_field_balance_at_1000_m(tmp_path):
    """The range target (README "Acoustic range and relayed neighbour state"): Experiment 3 at a
    1000 m hard range with relay, link rows at 950 m and the capped bisector with the stiffness
    cap balances the ratios (CTime 562 s for seed 1 at the defaults, which set relay and the link
    rows themselves at this range) with 0 violations; without the link rows the same field does
    not. Bounded: 700 s with the link rows only (the full 1500 s, and the run without the rows,
    with AUVSWARM_FULL=1; the 300 s test above shows the graph splitting without them)."""
    import os

    full = os.environ.get("AUVSWARM_FULL") == "1"
    duration = 1500.0 if full else 700.0
    sets = ["agent.robust=true", "agent.relay=true", "faults.channel.range_model=hard", "faults.channel.range_m=1000",
            "agent.bisector_force=capped", "agent.stiffness_cap=5", "run.record_packets=false",
            f"duration_s={duration}"]
    on = run_inproc(load_scenario(EXP3, sets + ["safety.link_range_m=950"]), tmp_path / "on", progress=False)
    assert on["ccost_cv"] <= 1e-2 and on["ctime_s"] is not None, (on["ccost_cv"], on["ctime_s"])
    assert on["violations"] == 0 and on["mad_m"] >= 50.0 and on["mod_m"] >= 50.0
    if full:
        off = run_inproc(load_scenario(EXP3, sets + ["safety.link_range_m=0"]), tmp_path / "off", progress=False)
        assert off["ccost_cv"] > 1e-2, off["ccost_cv"]


@pytest.mark.parametrize("sets, message", [
    (["safety.link_range_m=40"], "safety.link_range_m: expected 0 (off) or a range > safety.d_safe_m + "
                                 "safety.margin_m = 51 m, found 40"),
    (["safety.link_range_m=900", "agent.controller=lloyd"], "safety.link_range_m: expected 0 with "
                                                             "agent.controller = 'lloyd'"),
    (["safety.link_graph=ring"], "safety.link_graph: expected one of"),
    (["safety.link_hysteresis_m=-1"], "safety.link_hysteresis_m: expected"),
])
def test_link_keys_are_validated_in_one_line(sets, message):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(EXP3, sets)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_the_defaults_keep_the_graph_connected_at_a_hard_range(tmp_path):
    """With only the range set, the defaults turn on what the range needs (relay, link rows at
    0.95 of it: ``"auto"``) and the run is the one with those keys set by hand."""
    sets = ["faults.channel.range_model=hard", "faults.channel.range_m=1000", "run.record_packets=false",
            "duration_s=60"]
    auto = run_inproc(load_scenario(EXP3, sets), tmp_path / "auto", progress=False)
    hand = run_inproc(load_scenario(EXP3, sets + ["agent.relay=true", "safety.link_range_m=950"]), tmp_path / "hand",
                      progress=False)
    assert auto["trajectory_sha256"] == hand["trajectory_sha256"]
    free = ["run.record_packets=false", "duration_s=60"]
    assert run_inproc(load_scenario(EXP3, free), tmp_path / "free", progress=False)["trajectory_sha256"] == \
        run_inproc(load_scenario(EXP3, free + ["agent.relay=false", "safety.link_range_m=0"]), tmp_path / "off",
                   progress=False)["trajectory_sha256"]  # no range limit: "auto" changes no bit
