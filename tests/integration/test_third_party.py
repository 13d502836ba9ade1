"""A plain third-party Zenoh session (plain ``zenoh`` + plain ``msgpack``,
no auvswarm code) connected to a real run's ``--listen`` endpoint sees the traffic and
decodes every message per ``bus/SCHEMA.md``."""

from __future__ import annotations

import time

import msgpack
import pytest
import zenoh

from tests.integration.conftest import OBSTACLES

pytestmark = pytest.mark.zenoh


@pytest.mark.timeout(90)
def test_plain_zenoh_tool_on_listen_decodes_all_traffic(launch):
    lx = launch("spy", OBSTACLES, "--engine", "lockstep", "--duration", "30", port=True)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{lx.endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    deadline = time.monotonic() + 30
    session = None
    while session is None:  # the world opens its router once its agents are spawned
        try:
            session = zenoh.open(conf)
        except Exception:  # zenoh raises its own error type when the router is not up yet
            if time.monotonic() > deadline or lx.proc.poll() is not None:
                raise
            time.sleep(0.05)
    with session:
        raw: list[tuple[str, bytes]] = []
        sub = session.declare_subscriber(
            "auvswarm/**", lambda sample: raw.append((str(sample.key_expr), sample.payload.to_bytes())))
        assert lx.wait(60) == 0, lx.stderr
        time.sleep(0.2)
        sub.undeclare()
    seen = [(key, msgpack.unpackb(data, raw=False)) for key, data in raw]
    assert seen, "the tool received nothing"
    prefix = f"auvswarm/v1/{lx.run_id}/"
    assert all(key.startswith(prefix) for key, _ in seen)
    types = {m["type"] for _, m in seen}
    assert {"obs", "cmd"} <= types, types
    for key, m in seen:
        assert m["v"] == 1
        if m["type"] == "obs":
            assert key == prefix + f"obs/{m['id']}"
            assert len(m["pos"]) == 2 and len(m["vel"]) == 2 and isinstance(m["k"], int)
            for pkt in m.get("inbox", []):
                assert {"id", "seq", "ts", "pos", "vel", "E", "r", "T", "R"} <= set(pkt)
        elif m["type"] == "cmd":
            assert key == prefix + f"cmd/{m['id']}"
            assert len(m["u"]) == 2
    summary = lx.summary()
    n_obs = sum(1 for _, m in seen if m["type"] == "obs")
    # the tool joined before the first tick: it saw every observation of the run
    assert n_obs == summary["ticks"] * summary["n_agents"], (n_obs, summary["ticks"])
