"""The failsafe contract (README "The failsafe") in the Zenoh engines, over real processes:
a vehicle whose agent process dies or stops answering brakes at full box authority to a stop
after at most one missed step (lockstep) or ``run.failsafe_hold_s`` (realtime), and the robust
agents keep clear of it for good (README "Process faults")."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from agent.controllers import failsafe_envelope
from tests.integration.conftest import OBSTACLES, agent_pids, wait_for
from tests.world.test_failsafe import assert_failsafe_from
from world.truth.recording import load_run
from world.truth.scenario import load_scenario
from world.truth.sim import failsafe_params

pytestmark = pytest.mark.zenoh
N = 5


def assert_inside_envelope(run, agent: int, fs) -> None:
    """From the state its last packet carried on, the vehicle stays inside the failsafe
    envelope of that packet, received at the earliest delivery to any other vehicle."""
    pk = run.packets
    sent = pk[(pk["kind"] == "send") & (pk["sender"] == agent)]
    last = sent[np.argmax(sent["t"])]
    got = pk[(pk["kind"] == "deliver") & (pk["sender"] == agent) & (pk["seq"] == last["seq"])]
    k0 = int(round(last["t_sent"] / fs.step_s))
    t_free = got["t"].min() - fs.step_s - last["t_sent"] + fs.hold_s
    (cx, cy), r = failsafe_envelope(run.p[k0, agent], run.v[k0, agent], t_free, fs)
    d = np.hypot(run.p[k0:, agent, 0] - cx, run.p[k0:, agent, 1] - cy)
    assert d.max() <= r, (d.max(), r)
    assert np.hypot(*run.v[k0, agent]) > 0.5  # it was moving: the envelope is not a point


@pytest.mark.timeout(180)
def test_lockstep_brakes_a_killed_agents_vehicle_from_the_next_step(launch):
    lx = launch("ls-kill", OBSTACLES, "--engine", "lockstep", "--duration", "20",
                "--set", 'faults.process=[{t_s = 5.0, agent = 2, action = "kill"}]')
    assert lx.wait(120) == 0, lx.stderr
    run = load_run(lx.out)
    assert np.all(np.isfinite(run.diag["compute_ms"][:50, 2])) and np.all(np.isnan(run.diag["compute_ms"][50:, 2]))
    assert_failsafe_from(run, 2, 50)
    assert_inside_envelope(run, 2, failsafe_params(load_scenario(OBSTACLES), "lockstep"))
    assert lx.summary()["agents_lost"] == [2]


@pytest.mark.timeout(180)
def test_realtime_holds_a_silent_agents_command_only_for_the_stated_hold(launch):
    """SIGSTOP from outside (the world is not told): the world flies the stopped agent's last
    command for at most ``run.failsafe_hold_s`` of simulated time, then brakes the vehicle
    (before the link's lease even expires), and the vehicle stays inside the failsafe envelope
    of its last packet (agent.controllers.failsafe_envelope, what the robust agents keep
    clear of)."""
    lx = launch("rt-stop", OBSTACLES, "--engine", "realtime", "--speed", "10", "--duration", "40",
                "--set", "run.failsafe_hold_s=0.2")
    wait_for(lambda: (lx.out / "recording.sqlite").exists() or lx.proc.poll() is not None, 60.0, "the run to start")
    pids = wait_for(lambda: p if len(p := agent_pids(lx.run_id)) == N else None, 30.0, "5 agent processes")
    time.sleep(1.0)  # about 10 s of simulated time: the swarm is dispersing
    os.kill(pids[2], signal.SIGSTOP)
    try:
        assert lx.wait(120) == 0, lx.stderr
    finally:
        try:
            os.kill(pids[2], signal.SIGCONT)
        except ProcessLookupError:
            pass
    run = load_run(lx.out)
    s = load_scenario(OBSTACLES, ["run.failsafe_hold_s=0.2"])
    fs = failsafe_params(s, "realtime")
    ms = run.diag["compute_ms"][:, 2]
    k_f = int(np.flatnonzero(np.isfinite(ms))[-1]) + 1  # no command from this tick on
    assert 20 < k_f < 300, k_f
    # the last command (identified by its measured compute time) flew at most hold_ticks ticks
    flown = int(np.sum(ms[:k_f] == ms[k_f - 1]))
    assert 1 <= flown <= round(fs.hold_s / s.dt_s), flown
    assert_failsafe_from(run, 2, k_f)
    assert_inside_envelope(run, 2, fs)


@pytest.mark.timeout(240)
def test_realtime_robust_swarm_survives_a_real_sigkill(launch):
    """The case of README "Process faults" over real processes: ``--speed 10``, AUV 0's process
    gets SIGKILL at t = 13.4 s (the launcher executes the scheduled kill), 120 s: the robust
    agents end with 0 violation ticks (before the failsafe contract: 400)."""
    lx = launch("rt-kill", OBSTACLES, "--engine", "realtime", "--speed", "10", "--duration", "120",
                "--set", "agent.robust=true", "--set", "run.record_packets=false",
                "--set", 'faults.process=[{t_s = 13.4, agent = 0, action = "kill"}]')
    assert lx.wait(200) == 0, lx.stderr
    s = lx.summary()
    assert s["agents_lost"] == [0] and s["ticks"] == 1200
    assert s["violations"] == 0, {k: s[k] for k in ("violations_auv", "mad_m", "stale_ticks", "late_ticks")}
