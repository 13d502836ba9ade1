"""The world transition and the in-process engine (docs/design.md §3)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from world.truth.loop import InprocAgents, run_inproc
from world.truth.recording import RecordingSink, load_run, read_summary
from world.truth.scenario import load_scenario
from world.truth.sim import World

SUMMARY_KEYS = {"engine", "controller", "seed", "ccost", "ccost_cv", "ctime_s", "mod_m", "mad_m", "violations",
                "runtime_ms", "ratios_final", "areas_final", "slack_max", "trajectory_sha256"}


def _scenario(*overrides: str):
    return load_scenario("scenarios/paper_obstacles.toml", ["duration_s=20.0", *overrides])


def _first_difference(a, b) -> int | None:
    bad = np.flatnonzero(~np.all(np.isclose(a, b, rtol=0, atol=0).reshape(len(a), -1), axis=1))
    return int(bad[0]) if bad.size else None


def test_same_seed_same_run_and_a_different_seed_differs(tmp_path):
    s = _scenario()
    one = run_inproc(s, tmp_path / "a", progress=False)
    two = run_inproc(s, tmp_path / "b", progress=False)
    ra, rb = load_run(tmp_path / "a"), load_run(tmp_path / "b")
    assert _first_difference(ra.p, rb.p) is None, f"first differing tick {_first_difference(ra.p, rb.p)}"
    assert one["trajectory_sha256"] == two["trajectory_sha256"]
    other = run_inproc(_scenario("seed=2"), tmp_path / "c", progress=False)
    assert other["trajectory_sha256"] != one["trajectory_sha256"]
    assert SUMMARY_KEYS <= set(one)


def test_perfect_channel_delivers_each_packet_at_the_next_tick():
    s = _scenario()
    w = World(s)
    pool = InprocAgents(s)
    obs0 = w.observe()
    assert all(o.inbox == () for o in obs0)
    w.apply(pool.exchange(w, obs0))
    obs1 = w.observe()
    for o in obs1:
        assert sorted(p.sender for p in o.inbox) == [j for j in range(s.swarm.n) if j != o.agent]
        assert all(p.t_sent == 0.0 for p in o.inbox)


def test_a_killed_agent_stops_observing_and_its_vehicle_brakes(tmp_path):
    s = _scenario("faults.process=[{t_s = 5.0, agent = 3, action = \"kill\"}]")
    out = run_inproc(s, tmp_path / "k", progress=False)
    run = load_run(tmp_path / "k")
    k_dead = 50
    assert not run.alive[k_dead:, 3].any() and run.alive[:k_dead, 3].all()
    speed = np.hypot(run.v[k_dead:, 3, 0], run.v[k_dead:, 3, 1])
    assert np.all(np.diff(speed) <= 1e-12) and speed[-1] < 1e-9
    assert np.isnan(run.diag["ratio"][k_dead:, 3]).all()
    assert out["agents_lost"] == [3] and out["violations"] == 0


def test_corrupted_frames_are_all_rejected_and_counted(tmp_path):
    out = run_inproc(_scenario("faults.channel.corrupt=1.0", "duration_s=5.0"), tmp_path / "c", progress=False)
    assert out["packets_delivered"] > 0
    assert out["corrupt_rejected"] == out["packets_delivered"]


PACKET_FIGURES = ("packets_sent", "packets_delivered", "delivery_ratio", "packet_bytes_mean", "packet_age_mean_s",
                  "packet_age_max_s", "corrupt_rejected", "trajectory_sha256")


def test_the_packet_figures_are_the_same_with_and_without_the_recorded_history(tmp_path):
    """Loss, latency with jitter, duplicates, reordering, corruption and a killed agent (its
    copies dropped at send time and in flight): summary.json's packet figures come from the
    channel's tally, so they do not depend on whether the history was built, and they equal the
    counts and ages of the recorded history."""
    import json
    from fractions import Fraction

    faults = ["faults.channel.dropout=0.3", "faults.channel.latency_s=0.4", "faults.channel.jitter_s=0.3",
              "faults.channel.duplicate=0.1", "faults.channel.reorder=0.2", "faults.channel.corrupt=0.05",
              'faults.process=[{t_s = 4.0, agent = 2, action = "kill"}]', "agent.robust=true", "duration_s=8.0"]
    got = {}
    for rec in ("true", "false"):
        run_inproc(_scenario(*faults, f"run.record_packets={rec}"), tmp_path / rec, progress=False)
        summary = json.loads((tmp_path / rec / "summary.json").read_text())
        got[rec] = {k: summary[k] for k in PACKET_FIGURES}
    assert got["false"] == got["true"]
    assert 0.3 < got["true"]["delivery_ratio"] < 0.7 and got["true"]["packet_age_max_s"] > 0.7
    pk = load_run(tmp_path / "true").packets
    assert load_run(tmp_path / "false").packets.size == 0
    assert got["true"]["packets_sent"] == int((pk["kind"] == "send").sum())
    assert got["true"]["packets_delivered"] == int((pk["kind"] == "deliver").sum())
    ages = pk["age"][pk["kind"] == "deliver"].tolist()
    assert got["true"]["packet_age_mean_s"] == float(sum(map(Fraction, ages), Fraction(0)) / len(ages))
    assert got["true"]["packet_age_max_s"] == max(ages)
    dead = pk[pk["reason"] == "dead_receiver"]
    assert (pk["reason"] == "loss").any() and np.isnan(dead["t_deliver"]).any() and np.isfinite(dead["t_deliver"]).any()


def test_the_channel_history_is_built_for_the_recorder_or_a_live_view_only(tmp_path):
    from world.truth.loop import run_loop

    w = World(_scenario("run.record_packets=false"))
    pool = InprocAgents(w.scenario)
    w.apply(pool.exchange(w, w.observe()))
    assert not w.channel.history and w.apply(pool.exchange(w, w.observe())).events == []
    assert w.channel.tally.sent == 10 and w.channel.tally.delivered == 20
    assert World(_scenario()).channel.history

    class View:  # a sink that reads the packet events, as world.tools.viewer.live.LiveView does
        events = True
        kinds: set = set()
        closed = None

        def on_tick(self, world, res):
            self.kinds |= {e.kind for e in res.events}

        def on_close(self, world, summary):
            self.closed = summary

    view = View()
    sc = _scenario("run.record_packets=false", "duration_s=0.5")
    summary = run_loop(sc, InprocAgents(sc), [RecordingSink(sc, tmp_path / "view", engine="inproc"), view],
                       progress=False)
    assert view.kinds == {"send", "deliver"} and load_run(tmp_path / "view").packets.size == 0
    assert view.closed is summary and read_summary(tmp_path / "view") == json.loads(json.dumps(summary))


@pytest.mark.parametrize("bad, message", [
    ("faults.channel.corrupt=2.0", "faults.channel.corrupt: expected a number in [0, 1], found 2.0"),
    ("agent.predict_horizon_s=-1.0", "agent.predict_horizon_s: expected a finite number >= 0, found -1.0"),
])
def test_bad_fault_settings_name_the_key(bad, message):
    from world.errors import ScenarioError

    with pytest.raises(ScenarioError) as err:
        _scenario(bad)
    assert str(err.value) == message




def test_observations_match_a_direct_construction():
    """Obstacles within sensing range (computed for all agents at once) and the inbox order."""
    from bus.messages import Observation

    s = _scenario()
    w = World(s)
    pool = InprocAgents(s)
    seen = 0
    for _ in range(30):
        obs = w.observe()
        for i, o in enumerate(obs):
            near = tuple(ob for ob in w.obstacles
                         if np.hypot(ob.center[0] - w.p[i, 0], ob.center[1] - w.p[i, 1]) - ob.radius_m
                         <= w.r_sense[i])
            assert o == Observation(k=w.k, t=w.t, agent=i, p=(float(w.p[i, 0]), float(w.p[i, 1])),
                                    v=(float(w.v[i, 0]), float(w.v[i, 1])), obstacles=near, inbox=o.inbox)
            assert len({p.sender for p in o.inbox}) == len(o.inbox) and i not in {p.sender for p in o.inbox}
            seen += len(near)
        w.apply(pool.exchange(w, obs))
    assert seen  # some agent had an obstacle in range


class _FailingSend(InprocAgents):
    """The in-process pool, but sending tick ``fail_at``'s observations raises (as an abort
    on a Zenoh engine does)."""

    def __init__(self, scenario, fail_at: int):
        super().__init__(scenario)
        self.fail_at = fail_at
        self.sent: list[int] = []

    def send(self, world, observations):
        if world.k == self.fail_at:
            raise KeyboardInterrupt(f"abort at tick {world.k}")
        self.sent.append(world.k)
        super().send(world, observations)


def test_run_loop_sends_each_tick_before_recording_the_previous_and_an_abort_loses_no_applied_tick(tmp_path):
    from world.truth.loop import run_loop

    sc = _scenario("duration_s=2.0")
    ref = load_run(_run(sc, tmp_path / "ref"))
    pool = _FailingSend(sc, fail_at=7)
    with pytest.raises(KeyboardInterrupt, match="abort at tick 7"):
        run_loop(sc, pool, [RecordingSink(sc, tmp_path / "aborted", engine="inproc")], progress=False)
    assert pool.sent == list(range(7))
    run = load_run(tmp_path / "aborted")
    # ticks 0..6 were applied (tick 6 before tick 7's send failed): all of them recorded, as in the full run
    assert run.k.tolist() == list(range(7))
    np.testing.assert_array_equal(run.p, ref.p[:7])
    np.testing.assert_array_equal(run.u, ref.u[:7])


def _run(sc, out):
    run_inproc(sc, out, progress=False)
    return out
