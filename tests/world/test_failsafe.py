"""The failsafe contract (README "The failsafe", bus/SCHEMA.md §9) in the in-process engine and
the failsafe envelope the robust agent builds on it (agent.controllers.failsafe_envelope).

The engines' own failsafe over real processes: tests/integration/test_failsafe.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.controllers import Controller, failsafe_envelope
from agent.params import FailsafeParams
from agent.qp import braking_command
from bus.messages import Decision, Observation, Packet
from world.truth.loop import run_inproc
from world.errors import ScenarioError
from world.truth.recording import load_run
from world.truth.scenario import load_scenario
from world.truth.sim import World, agent_setups, controller_config, failsafe_params

EXP3 = "scenarios/paper_obstacles.toml"


def _scenario(*overrides: str):
    return load_scenario(EXP3, ["run.record_packets=false", *overrides])


def assert_failsafe_from(run, agent: int, k0: int, k1: int | None = None) -> None:
    """From tick ``k0`` (to ``k1``) the vehicle gets the failsafe and nothing else: the applied
    command is ``braking_command`` of its velocity (full box authority per axis until that axis
    stops), its speed never grows, it comes to rest and then holds station."""
    s = run.scenario
    u_max, dt = s["swarm"]["u_max_mps2"], s["dt_s"]
    v, u, p = run.v[k0:k1, agent], run.u[k0:k1, agent], run.p[k0:k1, agent]
    law = np.array([braking_command(vk, u_max=u_max, dt=dt) for vk in v])
    np.testing.assert_array_equal(u, law)
    moving = np.abs(v) > u_max * dt
    assert np.all(np.abs(u[moving]) == u_max)  # full authority while the axis cannot stop in one step
    speed = np.hypot(v[:, 0], v[:, 1])
    assert np.all(np.diff(speed) <= 1e-12)
    stop = int(np.argmax(speed == 0.0))
    assert speed[stop] == 0.0, "the vehicle never came to rest"
    assert stop <= math.ceil(float(np.abs(v[0]).max()) / (u_max * dt)) + 1
    assert np.all(p[stop:] == p[stop]) and np.all(u[stop:] == 0.0)


@pytest.mark.parametrize("action", ["kill", "freeze"])
def test_inproc_failsafe_brakes_from_the_first_missed_step_and_holds_station(tmp_path, action):
    faults = f'[{{t_s = 5.0, agent = 2, action = "{action}"}}]'
    run_inproc(_scenario("duration_s=30", f"faults.process={faults}"), tmp_path / action, progress=False)
    run = load_run(tmp_path / action)
    assert np.all(np.isfinite(run.diag["compute_ms"][:50, 2]))  # commanded up to tick 49
    assert np.all(np.isnan(run.diag["compute_ms"][50:, 2]))  # no command from tick 50 (t = 5 s)
    assert np.hypot(*run.v[50, 2]) > 0.5  # it was moving: the test sees braking
    assert_failsafe_from(run, 2, 50)


def test_each_engine_states_its_hold():
    s = _scenario("run.failsafe_hold_s=0.35")
    for engine in ("inproc", "lockstep"):
        fs = failsafe_params(s, engine)
        assert fs.hold_s == s.dt_s == fs.step_s
    assert failsafe_params(s, "realtime").hold_s == pytest.approx(0.3)  # whole steps
    assert [a.controller.failsafe for a in agent_setups(s, "realtime")] == [failsafe_params(s, "realtime")] * 5
    assert controller_config(s, 0).failsafe == failsafe_params(s, "inproc")
    with pytest.raises(ScenarioError) as err:
        _scenario("run.failsafe_hold_s=0.05")
    assert str(err.value) == "run.failsafe_hold_s: expected at least one control step, dt_s = 0.1, found 0.05"


# --- the envelope --------------------------------------------------------------------------------


def _fly(world: World, agent: int, p0, v0, rng, n_free: int, n_after: int) -> np.ndarray:
    """Put ``agent`` at (p0, v0), fly ``n_free`` random box commands through ``World.apply``
    (bang-bang or uniform per axis, the worst and a typical case), then ``n_after`` steps without
    a command (the world's failsafe); the positions at every tick and the last one."""
    world.p[agent], world.v[agent] = p0, v0
    u_max = world.u_max[agent, 0]
    out = [world.p[agent].copy()]
    for k in range(n_free + n_after):
        decisions = {}
        if k < n_free:
            u = rng.choice([-u_max, u_max], 2) if rng.random() < 0.5 else rng.uniform(-u_max, u_max, 2)
            decisions[agent] = Decision(k=world.k, agent=agent, u=(float(u[0]), float(u[1])))
        world.apply(decisions)
        out.append(world.p[agent].copy())
    return np.array(out)


@pytest.mark.parametrize("engine", ["inproc", "lockstep", "realtime"])
def test_the_envelope_holds_every_position_of_a_vehicle_that_falls_silent(engine):
    """Random last states within the box and speed limits; the vehicle flies random box commands
    for as long as the engine's contract lets a command be flown after the state its last packet
    carried (its command lag at the world, then ``hold_s``), then the world's own failsafe
    (``World.apply``; lockstep gets its commands the same way); the packet reached the observer
    one or more ticks after it left. Every position from then on lies in the envelope the robust
    agent computes from that packet (``Controller.silent_envelope``)."""
    s = _scenario("duration_s=1000", "run.failsafe_hold_s=0.3", "agent.robust=true")
    fs = failsafe_params(s, engine)
    world = World(s)
    ctl = Controller(controller_config(s, 1, engine), np.random.default_rng(1))
    dt, v_max = s.dt_s, s.swarm.v_max_mps
    hold = round(fs.hold_s / dt)
    rng = np.random.default_rng(16)
    worst = 0.0
    for trial in range(150):
        p0 = rng.uniform(1000.0, 4000.0, 2)
        v0 = rng.uniform(-1.0, 1.0, 2) * v_max
        v0 *= min(1.0, v_max / np.hypot(*v0))
        lag = int(rng.integers(0, 4)) if engine == "realtime" else 0  # ticks from t_sent to first use
        delay = int(rng.integers(1, 4))  # ticks from first use to the observer's inbox
        t0 = world.t
        path = _fly(world, 0, p0, v0, rng, lag + hold, 60)
        assert np.hypot(*world.v[0]) < 1e-12  # stopped within the 60 failsafe steps
        pkt = Packet(sender=0, seq=trial, t_sent=t0, p=tuple(p0), v=tuple(v0), capability=1.0, r_sense_m=600.0,
                     workload=1.0, ratio=1.0)
        ctl._table.update((pkt,), 1, t0 + (lag + delay) * dt)
        (cx, cy), r = ctl.silent_envelope(pkt)
        d = np.hypot(path[:, 0] - cx, path[:, 1] - cy)
        assert d.max() <= r, (trial, d.max(), r)
        worst = max(worst, d.max() / r)
    assert worst > 0.5  # the bound is not vacuous: some paths reach well out into it


def test_the_envelope_is_a_stopping_disc():
    fs = FailsafeParams(hold_s=0.1, step_s=0.1, u_max_mps2=1.5, u_brake_mps2=1.5)
    (cx, cy), r = failsafe_envelope((0.0, 0.0), (0.0, 0.0), 0.0, fs)
    assert (cx, cy) == (0.0, 0.0) and r < 3e-3  # at rest, silent at once: where it is (+ u dt^2 / 8)
    (cx, cy), r = failsafe_envelope((0.0, 0.0), (3.0, 4.0), 0.0, fs)
    # braking per axis: 3^2 / 3 = 3 m in x, 4^2 / 3 = 5.33 m in y; the disc is the box's circle
    assert cx == pytest.approx(1.5, abs=1e-3) and cy == pytest.approx(8 / 3, abs=1e-3)
    assert r == pytest.approx(0.5 * math.hypot(3.0, 16 / 3), abs=1e-2)
    r_late = failsafe_envelope((0.0, 0.0), (3.0, 4.0), 5.0, fs)[1]
    assert r_late > r  # longer free flight, larger set


# --- the robust agent ----------------------------------------------------------------------------


def _heard_once(robust: bool):
    """Agent 0's controller after one step in which it heard AUV 1 (200 m away, 2 m/s toward it)."""
    s = _scenario(f"agent.robust={str(robust).lower()}", "agent.neighbour_timeout_s=10")
    ctl = Controller(controller_config(s, 0), np.random.default_rng(0))
    pkt = Packet(sender=1, seq=0, t_sent=0.0, p=(2600.0, 2500.0), v=(-2.0, 0.0), capability=1.5, r_sense_m=600.0,
                 workload=500.0, ratio=333.0)
    ctl.step(Observation(k=1, t=0.1, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0), inbox=(pkt,)))
    return ctl, pkt


def test_a_silent_neighbour_becomes_its_envelope_and_comes_back_when_heard():
    ctl, pkt = _heard_once(robust=True)
    assert ctl.stopped == []
    d = ctl.step(Observation(k=101, t=10.1 + 1e-9, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0)))
    assert d.diagnostics.n_neighbours == 0  # out of the partition and the consensus
    [(j, c, r)] = ctl.stopped
    assert j == 1 and ((c, r) == ctl.silent_envelope(pkt))
    assert c[0] == pytest.approx(2600.0 - 4.0 / 3.0, abs=0.5) and r < 5.0  # braked from 2 m/s, 1.33 m
    d = ctl.step(Observation(k=5000, t=500.0, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0)))
    assert ctl.stopped == [(1, c, r)]  # never forgotten, never moving
    # the envelope is an obstacle of the filter: heading into it at 4 m/s, the agent brakes
    near = Observation(k=5001, t=500.1, agent=0, p=(2540.0, 2500.0), v=(4.0, 0.0))
    assert ctl.step(near).u[0] < 0.0
    again = Packet(sender=1, seq=1, t_sent=500.1, p=(2598.0, 2500.0), v=(0.0, 0.0), capability=1.5,
                   r_sense_m=600.0, workload=500.0, ratio=333.0)
    d = ctl.step(Observation(k=5002, t=500.2, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0), inbox=(again,)))
    assert ctl.stopped == [] and d.diagnostics.n_neighbours == 1


def test_the_paper_agent_keeps_the_paper_model():
    ctl, _ = _heard_once(robust=False)
    d = ctl.step(Observation(k=500, t=50.0, agent=0, p=(2400.0, 2500.0), v=(0.0, 0.0)))
    assert ctl.stopped == [] and d.diagnostics.n_neighbours == 1


def test_a_robust_swarm_stays_clear_of_a_vehicle_killed_while_dispersing(tmp_path):
    """The case of README "Process faults": AUV 0 killed at t = 13.4 s (the swarm still
    dispersing from its start); the robust agents keep their distance from its hull for good."""
    r = run_inproc(_scenario("agent.robust=true", "duration_s=150",
                             'faults.process=[{t_s = 13.4, agent = 0, action = "kill"}]'), tmp_path / "k",
                   progress=False)
    assert r["agents_lost"] == [0]
    assert r["violations"] == 0, (r["violations_auv"], r["mad_m"])
