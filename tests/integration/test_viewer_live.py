"""The live view over the Foxglove WebSocket protocol, with a real client (``websockets``,
subprotocol ``foxglove.sdk.v1``): ``auvswarm run --foxglove`` on each engine, and ``auvswarm
watch`` as a Zenoh observer of a lockstep run over real Zenoh."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import websockets

from bus.zconfig import free_port
from tests.integration.conftest import OBSTACLES, REPO
from world.truth.recording import load_run

pytestmark = pytest.mark.zenoh

SUBPROTOCOL = "foxglove.sdk.v1"


async def _client(port: int, want: dict[str, int], timeout_s: float) -> dict:
    """Connect (retrying until the server is up), read the advertisement, subscribe to the
    topics of ``want`` and collect messages until each has ``want[topic]`` of them; then
    disconnect. Returns {"channels": {topic: channel}, "messages": {topic: [(time, bytes)]}}."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=5)
            break
        except (OSError, websockets.exceptions.InvalidHandshake, asyncio.TimeoutError):
            if time.monotonic() > deadline:
                raise AssertionError(f"no Foxglove server on port {port} within {timeout_s} s")
            await asyncio.sleep(0.02)
    channels: dict[str, dict] = {}
    subs: dict[int, str] = {}
    got: dict[str, list] = {t: [] for t in want}
    async with ws:
        assert ws.subprotocol == SUBPROTOCOL
        while any(len(got[t]) < n for t, n in want.items()):
            remaining = deadline - time.monotonic()
            assert remaining > 0, ({t: len(v) for t, v in got.items()}, sorted(channels))
            m = await asyncio.wait_for(ws.recv(), remaining)
            if isinstance(m, str):
                d = json.loads(m)
                if d["op"] == "advertise":
                    new = []
                    for c in d["channels"]:
                        channels[c["topic"]] = c
                        if c["topic"] in want and c["topic"] not in subs.values():
                            sid = len(subs) + 1
                            subs[sid] = c["topic"]
                            new.append({"id": sid, "channelId": c["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif m[0] == 1:  # MessageData: opcode, subscription id (u32), log time (u64 ns), payload
                topic = subs[int.from_bytes(m[1:5], "little")]
                got[topic].append((int.from_bytes(m[5:13], "little"), m[13:]))
    return {"channels": channels, "messages": got}


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "world.tools.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, start_new_session=True, text=True)


def _finish(proc: subprocess.Popen, timeout_s: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise AssertionError(f"did not finish within {timeout_s} s; stderr:\n{err}")
    return proc.returncode, out, err


@pytest.fixture
def procs():
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


WANT = {"/scene": 1, "/agent/0": 20, "/swarm": 1, "/scene/static": 1}


@pytest.mark.timeout(180)
@pytest.mark.parametrize("engine, extra", [("inproc", ["--duration", "300"]),
                                           ("lockstep", ["--duration", "100"]),
                                           ("realtime", ["--duration", "100", "--speed", "40"])])
def test_run_streams_live_and_goes_on_after_the_client_leaves(engine, extra, tmp_path, procs):
    port = free_port()
    out = tmp_path / "run"
    p = _start(["run", OBSTACLES, "--engine", engine, *extra, "--no-figures", "--out", str(out),
                "--foxglove", f"127.0.0.1:{port}"])
    procs.append(p)
    got = asyncio.run(_client(port, WANT, timeout_s=90))
    ch = got["channels"]
    assert ch["/scene"]["schemaName"] == "foxglove.SceneUpdate" and ch["/scene"]["encoding"] == "protobuf"
    assert ch["/agent/0"]["schemaName"] == "auvswarm.AgentState" and ch["/agent/0"]["encoding"] == "json"
    assert {"/swarm", "/channel", "/events", "/agent/4"} <= set(ch)
    rows = [json.loads(data) for _, data in got["messages"]["/agent/0"]]
    ts = [r["t"] for r in rows]
    assert ts == sorted(ts) and all(r["ratio"] is None or r["ratio"] > 0 for r in rows)
    assert any(r["ratio"] is not None for r in rows)  # null until the agent's first command (realtime)
    assert [lt for lt, _ in got["messages"]["/agent/0"]] == [round(t * 1e9) for t in ts]  # simulated time
    rc, _, err = _finish(p, 150)  # the client has gone: the run goes on to its end
    assert rc == 0, err
    assert "Foxglove WebSocket server on ws://127.0.0.1:" in err and "no authentication" in err
    run = load_run(out)
    k = rows[-1]["k"]
    assert run.n_ticks == int(round(float(extra[1]) / 0.1))
    assert k < run.n_ticks - 100, "the client left after the run's end: make the run longer"
    assert (rows[-1]["x"], rows[-1]["y"]) == tuple(run.p[k, 0])  # what was shown is the truth of that tick
    last = [r for r in rows if r["ratio"] is not None][-1]
    assert last["ratio"] == run.ratio[last["k"], 0]


@pytest.mark.timeout(180)
def test_watch_observes_a_lockstep_run_over_zenoh(tmp_path, procs):
    zport, fport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    run_id = f"t-watch-{os.getpid()}"
    out = tmp_path / "run"
    join = tmp_path / "join"
    world = _start(["run", OBSTACLES, "--engine", "lockstep", "--duration", "150", "--no-figures", "--out", str(out),
                    "--listen", endpoint, "--run-id", run_id, "--credentials", str(join)])
    procs.append(world)
    deadline = time.monotonic() + 60
    while not (join / "observer.json").exists():  # written before the world's router opens
        assert time.monotonic() < deadline and world.poll() is None, "no observer.json"
        time.sleep(0.02)
    watcher = _start(["watch", "--connect", endpoint, "--foxglove", f"127.0.0.1:{fport}", "--timeout", "60",
                      "--credentials", str(join / "observer.json")])
    procs.append(watcher)
    got = asyncio.run(_client(fport, WANT, timeout_s=90))
    rc, _, err = _finish(world, 150)
    assert rc == 0, err
    rc, wout, werr = _finish(watcher, 60)  # it leaves when the run stops
    assert rc == 0, werr
    assert f"watched run {run_id}:" in wout
    run = load_run(out)
    frames = int(wout.rsplit(":", 1)[1].split()[0])
    assert 0 < frames <= run.n_ticks
    rows = [json.loads(data) for _, data in got["messages"]["/agent/0"]]
    for r in rows:  # the observer's frames are the world's truth and the controller's diagnostics
        k = r["k"]
        assert (r["x"], r["y"]) == tuple(run.p[k, 0]) and r["t"] == run.t[k]
        assert (r["ux"], r["uy"]) == tuple(run.u[k, 0]), (k, [q["k"] for q in rows], r)
        assert r["ratio"] == run.ratio[k, 0] and r["workload"] == run.workload[k, 0]
    static = got["messages"]["/scene/static"]
    assert static and got["messages"]["/scene"]
    assert np.all(np.diff([r["t"] for r in rows]) > 0)


@pytest.mark.timeout(60)
def test_watch_without_a_world_is_one_line_and_exit_1():
    p = _start(["watch", "--connect", f"tcp/127.0.0.1:{free_port()}", "--foxglove", "0", "--timeout", "1"])
    rc, out, err = _finish(p, 40)
    assert rc == 1 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("auvswarm: --connect: cannot open a Zenoh session to tcp/127.0.0.1:")
