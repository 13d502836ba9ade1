"""What the live view costs a run (world/tools/viewer/, README *Viewing a run*).

The same run (Experiment 3, seed 1, the first ``--duration`` seconds) three ways, in
interleaved rounds: without ``--foxglove`` (baseline), with the Foxglove server up and no
client, and with a client (a separate process, ``websockets`` with ``foxglove.sdk.v1``)
subscribed to every channel before the run starts. Per way: the median wall time and the
median CPU time of the run's process (the server's threads included; the client's CPU is its
own process's), and their ratios to the baseline.

    python bench/viewer.py [--engine inproc|lockstep] [--duration 100] [--rounds 5]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


async def _client(port: int) -> None:
    """Subscribe to everything the server advertises; read until it closes."""
    import websockets

    deadline = time.monotonic() + 30
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.05)
    n = 0
    sid = 0
    async with ws:
        try:
            async for m in ws:
                if isinstance(m, str):
                    d = json.loads(m)
                    if d["op"] == "advertise":
                        subs = []
                        for c in d["channels"]:
                            sid += 1
                            subs.append({"id": sid, "channelId": c["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    n += 1
        except websockets.exceptions.ConnectionClosed:
            pass
    print(n, flush=True)


def _one(way: str, engine: str, duration: float) -> dict:
    from bus.zconfig import free_port
    from world.tools.cli import load
    from world.tools.viewer.frames import ViewSpec
    from world.tools.viewer.live import LiveView

    sc = load(str(REPO / "scenarios" / "paper_obstacles.toml"), overrides=[], duration=duration)
    view = client = None
    if way != "baseline":
        view = LiveView(ViewSpec.from_scenario(sc), "127.0.0.1", free_port(), announce=False)
    if way == "connected":
        client = subprocess.Popen([sys.executable, __file__, "--client", str(view.port)], stdout=subprocess.PIPE,
                                  text=True)
        n_channels = len(view.view.channels)
        deadline = time.monotonic() + 30
        while view.listener.count < n_channels:
            if time.monotonic() > deadline:
                raise RuntimeError("the client did not subscribe within 30 s")
            time.sleep(0.01)
    with tempfile.TemporaryDirectory() as tmp:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        try:
            if engine == "inproc":
                from world.truth.loop import run_inproc

                run_inproc(sc, Path(tmp) / "run", progress=False, view=view)
            else:
                from world.engines import zenoh_engine

                zenoh_engine.run(sc, Path(tmp) / "run", engine=engine, progress=False, view=view)
            wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        finally:
            if view is not None:
                view.close()
    out = {"wall_s": wall, "cpu_s": cpu}
    if client is not None:
        got = client.communicate(timeout=60)[0].strip()
        out["messages"] = int(got) if got.isdigit() else None
        out["published_ticks"] = view.published
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--engine", choices=("inproc", "lockstep"), default="inproc")
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--client", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.client is not None:
        asyncio.run(_client(a.client))
        return 0
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    ways = ("baseline", "server, no client", "connected")
    res: dict[str, list[dict]] = {w: [] for w in ways}
    _one("baseline", a.engine, min(a.duration, 5.0))  # warm-up: the kernel, imports
    for r in range(a.rounds):
        for w in ways:
            res[w].append(_one(w if w != "server, no client" else "idle", a.engine, a.duration))
        print(f"round {r + 1}: " + ", ".join(f"{w} {res[w][-1]['wall_s']:.2f} s wall / {res[w][-1]['cpu_s']:.2f} s CPU"
                                             for w in ways), flush=True)
    base = {k: statistics.median(x[k] for x in res["baseline"]) for k in ("wall_s", "cpu_s")}
    ticks = int(round(a.duration / 0.1))
    print(f"\n{a.engine}, Experiment 3, {a.duration:g} s simulated ({ticks} ticks), {a.rounds} interleaved rounds, medians:")
    for w in ways:
        wall = statistics.median(x["wall_s"] for x in res[w])
        cpu = statistics.median(x["cpu_s"] for x in res[w])
        extra = ""
        if w == "connected":
            msgs = [x.get("messages") for x in res[w] if x.get("messages") is not None]
            if msgs:
                extra = f"; the client received {statistics.median(msgs):.0f} messages per run"
        print(f"  {w:<18} wall {wall:6.2f} s (x{wall / base['wall_s']:.3f})   CPU {cpu:6.2f} s "
              f"(x{cpu / base['cpu_s']:.3f}, {1e3 * (cpu - base['cpu_s']) / ticks:+.3f} ms per tick){extra}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
