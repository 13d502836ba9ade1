"""Nobody joins a run uninvited (README *Security*): real launchers, real agent processes, real
Zenoh. A client without credentials or with wrong ones is refused; agent 1's credentials
cannot act as agent 0; a command whose packet is not its sender's is rejected and counted;
the same over mutual TLS; a flood on an agent's own key neither stalls the tick loop nor
grows the world's memory."""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from pathlib import Path

import pytest
import zenoh

from bus import schema
from bus.credentials import Identity
from bus.keys import RunKeys
from bus.messages import Decision, Packet
from bus.zconfig import client_config
from bus.session import SessionError, command_publisher, open_session
from tests.integration.conftest import OBSTACLES, wait_for
from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario

pytestmark = pytest.mark.zenoh
FULL = os.environ.get("AUVSWARM_FULL") == "1"


def undisturbed(duration: str, tmp_path: Path) -> dict:
    return run_inproc(load_scenario(OBSTACLES, [f"duration_s={duration}"]), tmp_path / "inproc", progress=False)


def started(lx, timeout_s: float = 60.0) -> None:
    wait_for(lambda: (lx.out / "recording.sqlite").exists() or lx.proc.poll() is not None, timeout_s,
             "the run to start")
    assert lx.proc.poll() is None, f"launcher exited early:\n{lx.proc.communicate()[1]}"


def plain_client(endpoint: str, user: str | None = None, password: str | None = None) -> zenoh.Config:
    """A plain Zenoh client configuration, as a stranger on the network would write it."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return conf


def refused(conf: zenoh.Config) -> bool:
    try:
        zenoh.open(conf).close()
    except zenoh.ZError:
        return True
    return False


def spoofed_packet(t: float = 0.0) -> Packet:
    """AUV 0 'at (10, 10)': the packet the issue's intruder sent so that the others stop
    avoiding it."""
    return Packet(sender=0, seq=0, t_sent=t, p=(10.0, 10.0), v=(0.0, 0.0), capability=1.0, r_sense_m=600.0,
                  workload=1.0, ratio=1.0)


class Intruder:
    """With agent 1's credentials: answers every ``obs/0`` it hears with a ``cmd/0`` of full
    thrust and the spoofed packet (the issue's experiment), and meanwhile, blind, puts on
    ``cmd/0`` and ``pkt/0`` for every tick and, on its own key ``cmd/1``, commands carrying
    agent 0's packet (every ``period_s``, below one per tick: not a flood)."""

    def __init__(self, endpoint: str, ident: Identity, keys: RunKeys, period_s: float = 0.02):
        self.keys = keys
        self.cm = open_session(client_config(connect=[endpoint], identity=ident), retry_s=10)
        self.session = self.cm.__enter__()
        self.heard = 0
        self.answered = 0
        self.spoofs_on_own_key = 0
        self.cmd0 = command_publisher(self.session, keys.cmd(0))
        self.pkt0 = command_publisher(self.session, keys.pkt(0))
        self.cmd1 = command_publisher(self.session, keys.cmd(1))
        self.subs = [self.session.declare_subscriber(ke, self._on_obs)
                     for ke in ("auvswarm/**/obs/*", keys.obs(0), keys.obs_all)]
        self.period_s = period_s
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._blind, daemon=True)
        self.thread.start()

    def _thrust(self, k: int, agent: int = 0) -> bytes:
        return schema.encode(Decision(k=k, agent=agent, u=(0.5, 0.5), packet=spoofed_packet(k * 0.1)))

    def _on_obs(self, sample) -> None:  # Zenoh thread
        self.heard += 1
        if str(sample.key_expr).endswith("/obs/0"):
            obs = schema.decode(sample.payload.to_bytes())
            self.cmd0.put_bytes(self._thrust(obs.k))
            self.answered += 1

    def _blind(self) -> None:
        k = 0
        while not self.stop.wait(self.period_s):
            self.cmd0.put_bytes(self._thrust(k))
            self.pkt0.put_bytes(schema.encode(spoofed_packet(k * 0.1)))
            self.cmd1.put_bytes(schema.encode(Decision(k=k, agent=1, u=(0.5, 0.5), packet=spoofed_packet(k * 0.1))))
            self.spoofs_on_own_key += 1
            k += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for s in self.subs:
            s.undeclare()
        self.cm.__exit__(None, None, None)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_intruder_experiment_finds_a_closed_run(launch, tmp_path):
    """The issue's experiment: a lockstep run of Experiment 3 with --listen, and beside it a
    plain client that subscribes to the observations and answers agent 0's with its own
    commands. Without credentials it is refused; with agent 1's it hears nothing of agent 0
    and what it puts on agent 0's keys never arrives: 0 violations and the undisturbed
    trajectory. (200 s with AUVSWARM_FULL=1, as in the issue; 20 s otherwise.)"""
    duration = "200" if FULL else "20"
    ref = undisturbed(duration, tmp_path)
    lx = launch("intruder", OBSTACLES, "--engine", "lockstep", "--duration", duration, port=True)
    a1 = lx.identity("agent-1")
    started(lx)
    assert refused(plain_client(lx.endpoint)), "a client without credentials was let in"
    assert refused(plain_client(lx.endpoint, "agent-1", "not-the-password-of-agent-1")), "a wrong password was let in"
    assert refused(plain_client(lx.endpoint, "intruder", a1.password)), "an unknown user was let in"
    intruder = Intruder(lx.endpoint, a1, RunKeys(lx.run_id))
    try:
        assert lx.wait(400) == 0, lx.stderr
    finally:
        intruder.close()
    s = lx.summary()
    print(f"intruder: heard {intruder.heard}, answered {intruder.answered}, put {intruder.spoofs_on_own_key} spoofed "
          f"commands on its own key; violations {s['violations']}, MAD {s['mad_m']:.1f} m, rejected "
          f"{s['rejected_by_reason']}, undisturbed trajectory {s['trajectory_sha256'] == ref['trajectory_sha256']}")
    assert intruder.heard == 0 and intruder.answered == 0
    assert intruder.spoofs_on_own_key > 0
    assert s["violations"] == 0 and s["unresponsive_ticks"] == {}
    assert s["trajectory_sha256"] == ref["trajectory_sha256"], "the intruder changed the run"
    # only what it put on its own key reached the world, and was rejected, never applied
    assert set(s["rejected_by_reason"]) == {"packet_sender"}, s["rejected_by_reason"]
    assert 1 <= s["rejected_by_reason"]["packet_sender"] <= intruder.spoofs_on_own_key


@pytest.mark.timeout(300)
def test_a_tls_run_admits_only_its_certificates_and_rejects_a_spoofed_packet(launch, tmp_path):
    duration = "20"
    ref = undisturbed(duration, tmp_path)
    lx = launch("tls", OBSTACLES, "--engine", "lockstep", "--duration", duration, "--tls", port=True)
    a1, ob = lx.identity("agent-1"), lx.identity("observer")
    assert lx.endpoint.startswith("tls/") and a1.tls is not None
    started(lx)
    got: list[str] = []
    # the tap and the intruder first, while the agents are still starting (a 20 s lockstep run
    # ticks through in well under a second), then the refusals, while the run goes on
    with open_session(client_config(connect=[lx.endpoint], identity=ob)) as tap:
        sub = tap.declare_subscriber(RunKeys(lx.run_id).all, lambda smp: got.append(str(smp.key_expr)))
        intruder = Intruder(lx.endpoint, a1, RunKeys(lx.run_id))
        try:
            plain = Identity(a1.run, "agent", 1, "agent-1", a1.password)  # the right password, no certificate
            for conf in (plain_client(lx.endpoint), plain_client(lx.endpoint, "agent-1", a1.password),
                         plain_client(lx.endpoint.replace("tls/", "tcp/"), "agent-1", a1.password)):
                assert refused(conf)
            with pytest.raises(ValueError, match=r"^connect: expected TLS credentials"):
                client_config(connect=[lx.endpoint], identity=plain)
            forged = dataclasses.replace(a1, password="x" * 32)
            with pytest.raises(SessionError):
                with open_session(client_config(connect=[lx.endpoint], identity=forged)):
                    pass
            assert lx.wait(200) == 0, lx.stderr
        finally:
            intruder.close()
            sub.undeclare()
    s = lx.summary()
    assert s["security"] == "tls"
    assert intruder.heard == 0
    assert s["trajectory_sha256"] == ref["trajectory_sha256"]
    assert set(s["rejected_by_reason"]) == {"packet_sender"}, s["rejected_by_reason"]
    kinds = {key.split("/")[3] for key in got}
    assert {"obs", "cmd", "ctl"} <= kinds, kinds  # the observer read the run over TLS


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


@pytest.mark.timeout(300)
def test_a_flood_on_an_agents_own_key_neither_stalls_the_world_nor_grows_its_memory(launch):
    """Agent 1's credentials, its own key ``cmd/1``, as fast as one Python thread can put for
    the whole run: the world drops what exceeds its bounds unread (counted as ``flood``),
    every other agent answers every tick, and the world's resident memory stays flat."""
    duration = "40"
    lx = launch("flood", OBSTACLES, "--engine", "lockstep", "--duration", duration, port=True)
    a1 = lx.identity("agent-1")
    started(lx)
    keys = RunKeys(lx.run_id)
    stop = threading.Event()
    sent = [0]
    rss: list[float] = []

    def flood() -> None:
        with open_session(client_config(connect=[lx.endpoint], identity=a1)) as s:
            pub = command_publisher(s, keys.cmd(1))
            junk = schema.encode(Decision(k=0, agent=1, u=(0.5, 0.5)))
            while not stop.is_set():
                for _ in range(1000):
                    pub.put_bytes(junk)
                sent[0] += 1000

    t = threading.Thread(target=flood, daemon=True)
    t0 = time.monotonic()
    t.start()
    try:
        while lx.proc.poll() is None and time.monotonic() - t0 < 240:
            rss.append(_rss_mb(lx.proc.pid))
            time.sleep(0.2)
        assert lx.wait(30) == 0, lx.stderr
    finally:
        stop.set()
        t.join(10)
    s = lx.summary()
    facts = {k: s[k] for k in ("wall_s", "rejected_by_reason", "unresponsive_ticks", "flood_ticks")}
    facts.update(sent=sent[0], rss_mb=(min(rss, default=None), max(rss, default=None)))
    print(f"flood: {facts}")  # pytest -s shows the figures (README *Security*)
    assert s["ticks"] == 400
    assert sent[0] >= 20_000, facts
    assert set(s["unresponsive_ticks"]) <= {"1"}, facts  # only the flooder's own vehicle may brake
    assert s["rejected_by_reason"].get("flood", 0) + s["rejected_by_reason"].get("stale_tick", 0) >= 10_000, facts
    assert len(rss) >= 3 and max(rss) - rss[0] < 100, facts
    assert s["wall_s"] < 200, facts


def test_security_options_that_do_not_fit_are_named_before_anything_starts(tmp_path):
    from world.engines import zenoh_engine
    from world.errors import EngineError

    sc = load_scenario(OBSTACLES, ["duration_s=1"])
    with pytest.raises(EngineError, match=r"^--listen: expected a tls/HOST:PORT endpoint with --tls, "
                                          r"found 'tcp/127.0.0.1:7447'$"):
        zenoh_engine.run(sc, tmp_path / "a", engine="lockstep", tls=True, listen="tcp/127.0.0.1:7447")
    with pytest.raises(EngineError, match=r"^--listen: expected --tls with a tls/ endpoint, found "):
        zenoh_engine.run(sc, tmp_path / "b", engine="lockstep", listen="tls/127.0.0.1:7447")
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o755)
    with pytest.raises(EngineError, match=r"^--credentials: expected a directory only its owner can read \(mode "
                                          r"0700\), found mode 0755: "):
        zenoh_engine.run(sc, tmp_path / "c", engine="lockstep", credentials_dir=shared)
    assert not any(shared.iterdir()) and not (tmp_path / "c").exists()


@pytest.mark.timeout(60)
def test_an_agent_refuses_another_agents_credentials(tmp_path):
    import subprocess
    import sys

    from bus.credentials import RunCredentials
    from tests.integration.conftest import REPO

    files = RunCredentials.make("r", 3).write_join_files(tmp_path / "join")
    p = subprocess.run([sys.executable, "-m", "agent", "--id", "2", "--run", "r", "--connect", "tcp/127.0.0.1:1",
                        "--credentials", str(files["agent-1"])], cwd=REPO, capture_output=True, text=True, timeout=50)
    assert p.returncode == 2, p.stderr
    assert "--credentials: expected the credentials of agent 2 of run 'r', found those of agent 1 of run 'r'" in p.stderr
    assert "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "agent", "--id", "2", "--run", "r", "--connect", "tcp/127.0.0.1:1"],
                       cwd=REPO, capture_output=True, text=True, timeout=50)
    assert p.returncode == 2 and "--credentials: expected this agent's join file of the run" in p.stderr, p.stderr
