"""The agent launcher (agent/launcher.py) and swarms of many agent processes over real Zenoh
(README "Scaling", docs/zenoh.md "Many agents")."""

from __future__ import annotations

import math
import os
import signal

import pytest

from agent.launcher import Launcher, LauncherError
from tests.integration.conftest import REPO, agent_pids, pid_running, wait_for
from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario

pytestmark = pytest.mark.zenoh

FREE = str(REPO / "scenarios" / "paper_free.toml")
FULL = os.environ.get("AUVSWARM_FULL") == "1"


def _argv(i: int, launcher: Launcher, *extra: str) -> list[str]:
    """An agent of a run that has no world (it retries its connection until the join timeout)."""
    return ["--id", str(i), "--run", "nobody-here", "--connect", "tcp/127.0.0.1:9",
            "--no-credentials-for-benchmark", "--parent", str(launcher.pid), "--join-timeout", "60", *extra]


@pytest.mark.timeout(120)
def test_a_child_s_usage_error_and_exit_code_come_back(capfd):
    lx = Launcher("t-launcher-usage", ready_timeout_s=90)
    try:
        [bad] = lx.spawn_many([(["--id", "0", "--run", "r", "--connect", "tcp/127.0.0.1:9", "--join-timeout", "-1",
                                 "--no-credentials-for-benchmark"], "agent-0")])
        assert bad.wait(30) == 2
        [ok] = lx.spawn_many([(_argv(1, lx), "agent-1")])
        assert ok.poll() is None
        wait_for(lambda: open(f"/proc/{ok.pid}/comm").read().strip() == "agent-1", 30.0, "the child's name")
        with open(f"/proc/{ok.pid}/status") as f:
            ppid = next(int(line.split()[1]) for line in f if line.startswith("PPid:"))
        assert ppid == lx.pid  # forked by the launcher, not by us
        ok.send_signal(signal.SIGKILL)
        assert ok.wait(30) == -signal.SIGKILL  # as subprocess.Popen.returncode
        lx.check()
    finally:
        lx.close()
    err = capfd.readouterr().err
    lines = [line for line in err.splitlines() if "join_timeout_s" in line]
    assert len(lines) == 1 and "expected > 0, found -1" in lines[0], err


@pytest.mark.timeout(120)
def test_agents_die_with_the_launcher_and_its_death_is_an_error():
    lx = Launcher("t-launcher-death", ready_timeout_s=90)
    try:
        kids = lx.spawn_many([(_argv(i, lx), f"agent-{i}") for i in range(3)])
        assert all(pid_running(k.pid) for k in kids)
        os.kill(lx.pid, signal.SIGKILL)
        wait_for(lambda: not any(pid_running(k.pid) for k in kids), 30.0, "the children to die with the launcher")
        with pytest.raises(LauncherError, match=r"agent launcher: expected the launcher process \d+ to run until "
                                                r"the end, found it exited with code -9"):
            wait_for(lambda: lx.check() and False, 30.0, "check() to raise")
        assert all(k.poll() is not None for k in kids)
        with pytest.raises(LauncherError):
            lx.spawn_many([(_argv(9, lx), "agent-9")])
    finally:
        lx.close()


@pytest.mark.timeout(180)
def test_a_run_whose_launcher_dies_fails_with_one_clear_line(launch):
    lx = launch("launcher-dies", FREE, "--engine", "lockstep", "--duration", "600")
    wait_for(lambda: (lx.out / "recording.sqlite").exists() or lx.proc.poll() is not None, 90.0, "the run to start")
    assert lx.proc.poll() is None, lx.proc.communicate()[1]
    pids = wait_for(lambda: p if len(p := agent_pids(lx.run_id)) == 5 else None, 30.0, "5 agents")
    ppid = int(open(f"/proc/{pids[0]}/stat").read().rsplit(")", 1)[1].split()[1])
    os.kill(ppid, signal.SIGKILL)  # the launcher
    assert lx.wait(60) != 0
    assert "agent launcher: expected the launcher process" in lx.stderr, lx.stderr
    assert "Traceback" not in lx.stderr, lx.stderr
    assert not any(pid_running(p) for p in pids.values())


def _swarm(n: int, duration_s: float) -> list[str]:
    """``--set`` entries for an N-agent Experiment 1 (bench/scale.py's: the capability list
    repeated, the start square widened to keep the area per vehicle)."""
    caps = [1.0, 1.5, 2.0, 2.5, 3.0]
    cap = "[" + ",".join(str(caps[i % 5]) for i in range(n)) + "]"
    return [f"duration_s={duration_s}", f"swarm.n={n}", f"swarm.capability={cap}",
            f"swarm.start_half_width_m={300 * math.sqrt(n / 5):.1f}"]


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("n", [50, 100] if FULL else [20])
def test_many_agents_join_and_lockstep_equals_inproc(launch, tmp_path, n):
    """N agent processes join at once without a failed handshake, lockstep completes with 0
    violations and the inproc trajectory (N = 20 bounded; N = 50 and 100 with AUVSWARM_FULL=1)."""
    sets = _swarm(n, 2.0)
    ref = run_inproc(load_scenario(FREE, sets), tmp_path / "inproc", progress=False)
    args = [a for s in sets for a in ("--set", s)]
    lx = launch(f"swarm-{n}", FREE, "--engine", "lockstep", *args)
    assert lx.wait(600) == 0, lx.stderr[-3000:]
    s = lx.summary()
    assert s["n_agents"] == n and s["ticks"] == ref["ticks"]
    assert s["violations"] == 0
    assert s["unresponsive_ticks"] == {} and s["rejected_messages"] == 0, lx.stderr[-3000:]
    assert s["agents_lost"] == [] and s["joins"] == []
    # every agent joined at its first attempt (agent.node logs a repeated one) and said nothing else
    agent_lines = [line for line in lx.stderr.splitlines() if line.startswith("agent ")]
    assert agent_lines == [], agent_lines[:5]
    assert s["trajectory_sha256"] == ref["trajectory_sha256"], "lockstep differs from inproc"
    mem = s["memory_mb"]
    assert mem["n_agents"] == n and mem["total_pss"] > 0
    assert s["startup_s"] > 0 and s["cpu_ms_per_tick"]["n_agents"] == n
