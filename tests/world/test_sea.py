"""The sea in the world (docs/sea.md, "In the world"): the current moves the truth, navigation is
what the agents see and send, the metrics are of the truth, and the load-time checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.controllers import Controller
from bus.messages import Decision, Observation, Packet
from bus.inbox import Inbox
from faults.channel import AcousticChannel, ChannelParams
from world.errors import ScenarioError
from world.truth.loop import run_inproc
from world.truth.recording import load_run
from world.truth.scenario import load_scenario
from world.truth.sim import World, controller_config

OBSTACLES = "scenarios/paper_obstacles.toml"
SEA = "scenarios/paper_obstacles_sea.toml"
UNIFORM = ['current.model="gauss_markov"', "current.mean_mps=[0.3, -0.1]", "current.sigma_mps=0.0"]


def _hold(world: World) -> dict[int, Decision]:
    """Zero thrust for every agent: the vehicles go with the water."""
    return {i: Decision(k=o.k, agent=i, u=(0.0, 0.0)) for i, o in enumerate(world.observe()) if o is not None}


def test_a_uniform_current_carries_every_vehicle_alike_and_cancels_in_their_relative_motion():
    w = World(load_scenario(OBSTACLES, ["duration_s=10", *UNIFORM]))
    p0 = w.p.copy()
    assert np.allclose(w.v, [0.3, -0.1])  # at rest in the water: drifting with it from the start
    for _ in range(100):
        w.apply(_hold(w))
    assert np.allclose(w.p - p0, [[3.0, -1.0]] * 5, atol=1e-9)  # 10 s at (0.3, -0.1) m/s
    rel0, rel = p0[1:] - p0[0], w.p[1:] - w.p[0]
    assert np.allclose(rel, rel0, atol=1e-9)


def test_a_shear_moves_vehicles_apart_by_its_rate_and_the_world_integrates_it_along_the_path():
    w = World(load_scenario(OBSTACLES, ["duration_s=10", 'current.field="shear"', "current.shear_per_s=1e-3",
                                        "current.shear_origin_m=2500"]))
    p0 = w.p.copy()
    for _ in range(100):
        w.apply(_hold(w))
    # dx/dt = k (y - y0), y constant: x moves by k (y - y0) 10 s, exactly
    assert np.allclose(w.p[:, 0] - p0[:, 0], 1e-3 * (p0[:, 1] - 2500.0) * 10.0, atol=1e-9)
    assert np.allclose(w.p[:, 1], p0[:, 1])


def test_the_current_is_part_of_the_seeded_run():
    s = load_scenario(SEA, ["duration_s=5"])
    a, b = World(s), World(s)
    for _ in range(50):
        a.apply(_hold(a))
        b.apply(_hold(b))
    assert np.array_equal(a.p, b.p) and np.array_equal(a.v, b.v)
    c = World(load_scenario(SEA, ["duration_s=5", "seed=2"]))
    for _ in range(50):
        c.apply(_hold(c))
    assert not np.allclose(c.current.uniform, a.current.uniform)


def test_the_agents_see_their_estimates_and_bounds_and_send_them():
    s = load_scenario(SEA, ["duration_s=120"])
    w = World(s)
    ctl = Controller(controller_config(s, 0), np.random.default_rng(0))
    for k in range(650):  # past the first fix (60 s)
        obs = w.observe()
        o = obs[0]
        d = ctl.step(o)
        w.apply({0: d, **{i: Decision(k=o.k, agent=i, u=(0.0, 0.0)) for i in range(1, 5)}})
    assert o.nav_error_m > 0.0 and o.nav_error_m == w.nav_radius[0]
    assert 0.0 < w.nav_error[0] < 50.0  # the observation is the estimate, not the truth
    assert d.packet.nav_error_m == o.nav_error_m and d.packet.p == o.p
    assert w.navigation.fix_count[0] >= 1


def test_nav_margins_inflate_the_barriers_by_both_bounds():
    """A neighbour 80 m away at rest, its packet's bound e_j = 10 m: the inter-AUV barrier (Eq. 39,
    h = 2 sqrt(u_bar (d - d_s)) at zero relative velocity) has d_s = d_safe + margin_m + e_i + e_j."""
    pk = Packet(sender=1, seq=0, t_sent=0.0, p=(2580.0, 2500.0), v=(0.0, 0.0), capability=1.0, r_sense_m=600.0,
                workload=10.0, ratio=10.0, nav_error_m=10.0)

    def h_min(nav_margin: bool, e_own: float) -> float:
        s = load_scenario(OBSTACLES, ["duration_s=10", f"safety.nav_margin={str(nav_margin).lower()}"])
        ctl = Controller(controller_config(s, 0), np.random.default_rng(0), "shield")
        o = Observation(k=0, t=0.0, agent=0, p=(2500.0, 2500.0), v=(0.0, 0.0), inbox=Inbox.of((pk,)),
                        nav_error_m=e_own)
        d = ctl.step(o, (0.0, 0.0))
        assert d.packet.nav_error_m == e_own  # sent on whatever the barriers do
        return d.diagnostics.h_min

    u_bar = 1.5  # equal boxes: the pair's braking bound is u_max (agent/cbf.py, braking_split)
    assert h_min(False, 5.0) == pytest.approx(2 * math.sqrt(u_bar * (80.0 - 51.0)), rel=1e-12)
    assert h_min(True, 0.0) == pytest.approx(2 * math.sqrt(u_bar * (80.0 - 51.0 - 10.0)), rel=1e-12)
    assert h_min(True, 5.0) == pytest.approx(2 * math.sqrt(u_bar * (80.0 - 51.0 - 15.0)), rel=1e-12)


def test_the_paper_preset_treats_estimates_as_truth():
    s = load_scenario(SEA, ["duration_s=10", 'preset="paper"'])
    assert (s.safety.nav_margin, s.safety.disturbance_mps2, s.safety.relative_disturbance_mps2) == (False, 0.0, 0.0)
    d = load_scenario(SEA, ["duration_s=10"]).safety
    assert d.nav_margin and d.disturbance_mps2 > 0.0 and d.relative_disturbance_mps2 == pytest.approx(2 * 1e-4 * 5.0)


def test_a_current_beyond_the_vehicles_authority_is_an_error_at_load_time():
    with pytest.raises(ScenarioError) as exc:
        load_scenario(OBSTACLES, ['current.model="gauss_markov"', "current.mean_mps=[5.0, 0.0]",
                                  "current.max_mps=[6.0, 6.0]"])
    assert exc.value.key == "current" and "v_max_mps = 5 m/s" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(OBSTACLES, [*UNIFORM, "safety.disturbance_mps2=2.0"])
    assert exc.value.key == "safety.disturbance_mps2"


def test_a_fix_goes_through_the_channels_range_model():
    ch = AcousticChannel(ChannelParams(range_model="hard", range_m=1000.0, dropout=0.2), 3, np.random.default_rng(0))
    assert ch.loss_probability(np.array([500.0, 1500.0]), 32).tolist() == pytest.approx([0.2, 1.0])
    s = load_scenario(SEA, ["duration_s=130", 'faults.channel.range_model="hard"', "faults.channel.range_m=90"])
    w = World(s)
    for _ in range(s.n_ticks):
        w.apply(_hold(w))
    assert w.navigation.fix_count.sum() == 0 and w.navigation.fix_lost.sum() == 2 * 5  # slant >= 100 m


def test_a_sea_run_reports_the_truth_and_the_navigation(tmp_path):
    s = load_scenario(SEA, ["duration_s=70"])
    summary = run_inproc(s, tmp_path / "run")
    nav = summary["navigation"]
    assert summary["violations"] == 0
    assert len(nav["error_mean_m"]) == 5 and all(e > 0.0 for e in nav["error_mean_m"])
    assert sum(nav["fixes"]) + sum(nav["fixes_lost"]) == 5  # one fix each, at 60 s
    assert summary["nav_error_max_m"] == max(nav["error_max_m"])
    # the recording holds each tick's error and bound, the statistics' input
    run = load_run(tmp_path / "run")
    assert run.nav_error.shape == run.alive.shape and np.isfinite(run.nav_bound).all()
    assert np.nanmax(run.nav_error, axis=0).tolist() == nav["error_max_m"]
    assert np.mean(run.nav_error > run.nav_bound, axis=0).tolist() == nav["outside_bound_fraction"]
    # the coverage metrics are of the true partition, the agents' own beside them
    assert summary["ccost_cv"] != summary["ccost_cv_believed"]
    plain = run_inproc(load_scenario(OBSTACLES, ["duration_s=70"]), tmp_path / "plain")
    assert "navigation" not in plain and "ccost_believed" not in plain
    assert np.isnan(load_run(tmp_path / "plain").nav_error).all()
