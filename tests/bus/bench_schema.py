"""Micro-benchmark of ``bus.schema``: ``python -m tests.bus.bench_schema``.

Times encode and decode of an ``obs`` with 4 inbox packets and one obstacle (the message
every agent decodes on every tick), of a ``cmd`` with a packet, and of the raw msgpack
calls for comparison. Prints microseconds per call (best of 5 repeats).
"""

from __future__ import annotations

import timeit

import msgpack

from bus.messages import Decision, Diagnostics, Observation, Obstacle, Packet
from bus.schema import decode, encode


def main(number: int = 20000) -> None:
    pk = tuple(Packet(sender=i, seq=10 + i, t_sent=12.3, p=(100.0 * i, 200.5), v=(0.1, -0.2),
                      capability=1.5, r_sense_m=600.0, workload=900.0, ratio=600.0)
               for i in range(4))
    obs = Observation(k=123, t=12.3, agent=2, p=(2500.0, 2400.0), v=(1.0, 0.5),
                      obstacles=(Obstacle((2500.0, 3300.0), 300.0),), inbox=pk)
    cmd = Decision(k=123, agent=2, u=(0.1, 0.2), packet=pk[0],
                   diagnostics=Diagnostics(h_min=12.0, qp_status="solved"))
    b_obs, b_cmd = encode(obs), encode(cmd)
    cases = {
        f"decode obs ({len(b_obs)} B, 4 packets)": lambda: decode(b_obs),
        "encode obs (validating)": lambda: encode(obs),
        "encode obs (validate=False)": lambda: encode(obs, validate=False),
        f"decode cmd ({len(b_cmd)} B, 1 packet)": lambda: decode(b_cmd),
        "encode cmd (validating)": lambda: encode(cmd),
        "msgpack.unpackb obs only": lambda: msgpack.unpackb(b_obs, raw=False, use_list=False),
    }
    for name, fn in cases.items():
        best = min(timeit.repeat(fn, number=number, repeat=5)) / number
        print(f"{name:38s} {best * 1e6:7.1f} us")


if __name__ == "__main__":
    main()
