"""Benchmark: per-message cost of ``bus.schema`` and per-tick cost of ``faults.channel``.

    python bench/codec.py [--repeats 21] [--number 2000] [--ticks 400]

Codec: encode / decode of the messages of every tick as the engines send them (an ``obs``
with 4 inbox packets and 2 obstacles, a ``cmd`` with a packet and full diagnostics, a bare
``packet``), by ``schema.encode`` / ``schema.decode`` (the compiled fast paths) against
the reference paths they fall back to (``schema._encode_full`` / ``_decode_full``: the
implementation before the fast paths, unchanged) and against plain ``msgpack``.

Channel: one tick = ``deliver(t)`` + one ``send`` per agent (5 agents, every_step) of
``AcousticChannel`` (``bench/against.py`` compares it with an earlier commit's).

Every figure is the median over ``--repeats`` interleaved repeats (fast, reference, fast,
...), so that both sides see the same machine load; ratios are of those medians.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import msgpack  # noqa: E402
import numpy as np  # noqa: E402

from bus import schema  # noqa: E402
from bus.messages import Decision, Diagnostics, Observation, Obstacle, Packet  # noqa: E402
from faults.channel import AcousticChannel, ChannelParams  # noqa: E402


def tick_messages():
    """Messages shaped like those of a paper run (all plain floats, as the engines send)."""
    pk = tuple(Packet(sender=i, seq=190 + i, t_sent=19.0, p=(2585.19 + 37.1 * i, 2390.18 - 11.3 * i),
                      v=(-2.06, -2.4 + 0.3 * i), capability=1.0 + 0.5 * i, r_sense_m=600.0,
                      workload=926.02 * (i + 1), ratio=617.35 * (i + 1) / (1.0 + 0.5 * i),
                      ratio_rate=-38.83 + i)
               for i in range(5))
    obs = Observation(k=191, t=19.1, agent=0, p=(2621.57, 2302.55), v=(2.55, -2.07),
                      obstacles=(Obstacle((3200.0, 1900.0), 250.0), Obstacle((2000.0, 2600.0), 300.0)),
                      inbox=pk[1:])
    diag = Diagnostics(workload=2466.70, ratio=2466.70, area_m2=6597838.02, grad_norm=2303.14, slack=0.0,
                       h_min=17.68, n_active=5, qp_status="solved", fallbacks=0, perturbed=False,
                       compute_ms=0.1749, n_neighbours=4, info_age_s=0.1)
    cmd = Decision(k=191, agent=0, u=(1.5, 0.1304), packet=pk[0], diagnostics=diag)
    return {"obs": obs, "cmd": cmd, "packet": pk[0]}


def _per_call_us(fn, number: int) -> float:
    t0 = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - t0) / number * 1e6


def compare(cases: dict, repeats: int, number: int) -> dict[str, float]:
    """Median us per call of each case, the cases interleaved in every repeat."""
    samples: dict[str, list[float]] = {k: [] for k in cases}
    for fn in cases.values():
        fn()  # warm up
    for _ in range(repeats):
        for name, fn in cases.items():
            samples[name].append(_per_call_us(fn, number))
    return {k: statistics.median(v) for k, v in samples.items()}


def codec(repeats: int, number: int) -> None:
    print(f"codec: median us per call over {repeats} interleaved repeats of {number} calls")
    print(f"{'':36s} {'fast':>8s} {'reference':>10s} {'ratio':>7s} {'msgpack':>8s} {'fast/msgpack':>12s}")
    unpackb, packb = msgpack.unpackb, msgpack.packb
    for name, msg in tick_messages().items():
        data = schema.encode(msg)
        wire = unpackb(data, raw=False, use_list=False)
        assert schema.decode(data) == msg and schema._decode_full(data) == msg
        assert schema._encode_full(msg) == data
        m = compare({
            "decode": lambda: schema.decode(data),
            "decode_ref": lambda: schema._decode_full(data),
            "unpackb": lambda: unpackb(data, raw=False, use_list=False),
            "encode": lambda: schema.encode(msg),
            "encode_ref": lambda: schema._encode_full(msg, True),
            "encode_nv": lambda: schema.encode(msg, validate=False),
            "encode_nv_ref": lambda: schema._encode_full(msg, False),
            "packb": lambda: packb(wire, use_bin_type=True),
        }, repeats, number)
        label = f"{name} ({len(data)} B)"
        for op, ref, raw in (("decode", "decode_ref", "unpackb"), ("encode", "encode_ref", "packb"),
                             ("encode_nv", "encode_nv_ref", "packb")):
            text = {"decode": "decode", "encode": "encode", "encode_nv": "encode validate=False"}[op]
            print(f"{label + ' ' + text:36s} {m[op]:8.2f} {m[ref]:10.2f} {m[ref] / m[op]:6.2f}x "
                  f"{m[raw]:8.2f} {m[op] / m[raw]:11.2f}x")
            label = " " * len(label)


CHANNELS = {
    "perfect": ChannelParams(),
    "lossy": ChannelParams(propagation=True, bitrate_bps=4800.0, latency_s=0.5, jitter_s=0.2, dropout=0.3,
                           duplicate=0.05, reorder=0.05, corrupt=0.01, range_model="hard", range_m=2500.0),
    "snr+GE": ChannelParams(propagation=True, range_model="snr", range_m=2000.0, dropout=0.2, burst_len=3.0),
}


def channel_tick_us(cls, params: ChannelParams, n: int, ticks: int) -> float:
    """us per tick of deliver + n sends (positions moving a little every tick, as in a run)."""
    ch = cls(params, n, np.random.default_rng(0))
    pos = np.random.default_rng(1).uniform(0, 3000, (n, 2))
    step = np.random.default_rng(2).uniform(-0.3, 0.3, (n, 2))
    pkts = [Packet(i, 0, 0.0, (0.0, 0.0), (0.0, 0.0), 1.0, 600.0, 1.0, 1.0) for i in range(n)]
    t0 = time.perf_counter()
    for k in range(ticks):
        t = k * 0.1
        ch.deliver(t)
        for i in range(n):
            if ch.may_transmit(i, t):
                ch.send(pkts[i], 139, t, pos)
        pos = pos + step
    return (time.perf_counter() - t0) / ticks * 1e6


def channel(repeats: int, ticks: int, n: int = 5) -> None:
    print(f"\nchannel: median us per tick (deliver + {n} sends) over {repeats} interleaved repeats of {ticks} ticks")
    for name, params in CHANNELS.items():
        us = statistics.median(channel_tick_us(AcousticChannel, params, n, ticks) for _ in range(repeats))
        print(f"{name:12s} {us:8.1f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=21)
    p.add_argument("--number", type=int, default=2000, help="calls per codec repeat")
    p.add_argument("--ticks", type=int, default=400, help="ticks per channel repeat")
    p.add_argument("--only", choices=("codec", "channel"), default=None)
    args = p.parse_args(argv)
    if args.only in (None, "codec"):
        codec(args.repeats, args.number)
    if args.only in (None, "channel"):
        channel(args.repeats, args.ticks)
    return 0


if __name__ == "__main__":
    sys.exit(main())
