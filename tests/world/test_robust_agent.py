"""The robust agent against the paper's agent under stale information."""

import math

import numpy as np
import pytest

from agent.controllers import Controller
from bus.messages import Observation, Packet
from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario
from world.truth.sim import controller_config
from tests.agent.reference_neighbours import neighbour_rows


def _controller(robust: bool, **agent):
    s = load_scenario("scenarios/paper_obstacles.toml",
                      [f"agent.robust={str(robust).lower()}"] + [f"agent.{k}={v}" for k, v in agent.items()])
    return Controller(controller_config(s, 0), np.random.default_rng(0)), s


def _packet(sender, t_sent, p, v=(0.0, 0.0)):
    return Packet(sender=sender, seq=0, t_sent=t_sent, p=p, v=v, capability=1.5, r_sense_m=600.0,
                  workload=500.0, ratio=333.0)


def test_staleness_margin_formula():
    """The margin the robust agent's beliefs carry for a neighbour whose packet is tau old
    (agent/_neighbour_kernel.py ``beliefs``), against the formula of docs/channel.md
    "Staleness margin"; nondecreasing in the age; 0 for the paper's agent."""
    ctl, s = _controller(True, neighbour_timeout_s=100.0)
    u, vmax = s.swarm.u_max_mps2, s.swarm.v_max_mps
    a = math.sqrt(2.0) * u
    ctl.step(Observation(k=0, t=0.0, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0),
                         inbox=(_packet(1, 0.0, (2600.0, 2500.0)),)))

    def margin(c, tau):
        (row,) = neighbour_rows(c, tau)
        return row[3]

    for tau in (0.1, 1.0, 5.0, 60.0):
        e_p = min(0.5 * a * tau * tau, 2 * vmax * tau)
        e_v = min(a * tau, 2 * vmax)
        assert margin(ctl, tau) == pytest.approx(2 * (e_p + e_v ** 2 / (4 * u)), rel=1e-12)
    margins = [margin(ctl, t) for t in np.linspace(0, 30, 61)]
    assert margins[0] == 0.0 and all(b >= a_ for a_, b in zip(margins, margins[1:]))
    paper, _ = _controller(False)
    paper.step(Observation(k=0, t=0.0, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0),
                           inbox=(_packet(1, 0.0, (2600.0, 2500.0)),)))
    assert margin(paper, 5.0) == 0.0


def test_robust_agent_drops_silent_neighbours_and_dead_reckons():
    ctl, s = _controller(True, neighbour_timeout_s=10.0)
    pkt = _packet(1, 0.0, (2600.0, 2500.0), (1.0, 0.0))
    obs = Observation(k=0, t=0.5, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0), inbox=(pkt,))
    d = ctl.step(obs)
    assert d.diagnostics.n_neighbours == 1
    believed = neighbour_rows(ctl, 4.0)  # the packet is 4 s old: dead-reckoned over the whole age
    assert believed[0][1] == pytest.approx([2604.0, 2500.0])
    d = ctl.step(Observation(k=1, t=10.5, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0)))
    assert d.diagnostics.n_neighbours == 0  # silent for 10.5 s > 10 s timeout: out of the partition
    assert [j for j, _, _ in ctl.stopped] == [1]  # but kept as a static obstacle (tests/world/test_failsafe.py)
    paper, _ = _controller(False)
    paper.step(obs)
    assert neighbour_rows(paper, 4.0)[0][1] == pytest.approx([2601.0, 2500.0])  # horizon 1 s
    d = paper.step(Observation(k=1, t=60.0, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0)))
    assert d.diagnostics.n_neighbours == 1  # the paper's agent trusts the last packet forever


def test_robust_agent_keeps_separation_under_latency_where_the_paper_agent_does_not(tmp_path):
    """Experiment 3 start, 5 s of acoustic latency, 120 s: the paper's agent collides, the
    robust agent keeps every true distance above 50 m."""
    out = {}
    for robust in (False, True):
        s = load_scenario("scenarios/paper_obstacles.toml", [
            "duration_s=120.0", "faults.channel.latency_s=5.0", f"agent.robust={str(robust).lower()}",
            "run.record_packets=false"])
        out[robust] = run_inproc(s, tmp_path / str(robust), progress=False)
    assert out[False]["violations"] > 0
    assert out[True]["violations"] == 0
    assert out[True]["mad_m"] >= 50.0


def test_a_nonfinite_command_brakes_the_vehicle_and_is_counted():
    from bus.messages import Decision
    from world.truth.sim import World

    s = load_scenario("scenarios/paper_obstacles.toml", ["duration_s=1.0"])
    w = World(s)
    w.observe()
    w.v[:] = [[2.0, 0.0]] * s.swarm.n
    decisions = {i: Decision(k=0, agent=i, u=(1.0, 0.0)) for i in range(s.swarm.n)}
    decisions[2] = Decision(k=0, agent=2, u=(float("nan"), 0.0))
    res = w.apply(decisions)
    assert w.nonfinite_commands == 1
    assert (0.0, 2, "nonfinite_command") in w.process_events
    assert res.u[2, 0] == -s.swarm.u_max_mps2  # full braking against v = (2, 0)
    assert res.u[0, 0] == 1.0
    assert np.isfinite(w.p).all() and np.isfinite(w.v).all()
