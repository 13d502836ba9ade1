"""Micro-benchmark of the channel's per-tick cost (not collected by pytest).

    python -m tests.faults.bench_channel

One tick = ``deliver(t)`` + one ``send`` per agent (every_step schedule), the world's
per-tick work. Compares the shipped per-receiver Python loop against a numpy-vectorised
decision step (same draws, same semantics for the parameters used here).
"""

from __future__ import annotations

import math
import time

import numpy as np

from bus.messages import Packet
from faults.channel import (_U_CORRUPT, _U_DUP, _U_DUP_CORRUPT, _U_DUP_DELAY, _U_DUP_SEED, _U_HOLD, _U_JITTER,
                            _U_LOSS, _U_REORDER, _U_SEED, DRAWS_PER_RECEIVER, AcousticChannel, ChannelEvent,
                            ChannelParams)

_REASONS = ("", "dead_sender", "dead_receiver", "partition", "range", "snr", "burst", "loss")


class VectorisedChannel(AcousticChannel):
    """numpy over receivers for the decisions and delays (no partitions / snr here)."""

    def send(self, packet, size_bytes, t_send, positions):
        n = self.n_agents
        s, seq = packet.sender, packet.seq
        p = self.params
        u = self._rng.random((n, DRAWS_PER_RECEIVER))
        pos = np.asarray(positions, dtype=float)
        d = np.hypot(pos[:, 0] - pos[s, 0], pos[:, 1] - pos[s, 1])
        alive = np.asarray(self._alive)
        hard = p.range_m if (p.range_model == "hard" and p.range_m > 0.0) else math.inf
        lost = u[:, _U_LOSS] < p.dropout
        code = np.select([~alive, d > hard, lost], [2, 4, 7], 0)
        if not self._alive[s]:
            code[:] = 1
        delay = (p.latency_s + (p.preamble_s + size_bytes * self._air_per_byte)) + d * self._inv_c \
            + p.jitter_s * u[:, _U_JITTER]
        reordered = u[:, _U_REORDER] < p.reorder
        delay = delay + np.where(reordered, p.reorder_hold_s * u[:, _U_HOLD], 0.0)
        t_del = (t_send + delay).tolist()
        corrupt = (u[:, _U_CORRUPT] < p.corrupt).tolist()
        dup = (u[:, _U_DUP] < p.duplicate).tolist()
        seeds = (u[:, _U_SEED] * 2.0**53).astype(np.int64).tolist()
        code_l = code.tolist()
        reo_l = reordered.tolist()
        events = [ChannelEvent("send", t_send, s, -1, seq, t_send)]
        for r in range(n):
            if r == s:
                continue
            if code_l[r]:
                events.append(ChannelEvent("drop", t_send, s, r, seq, t_send, _REASONS[code_l[r]]))
                continue
            self._schedule(t_del[r], s, seq, r, 0, packet, t_send, corrupt[r], reo_l[r], seeds[r])
            if dup[r]:
                ur = u[r]
                self._schedule(t_del[r] + p.duplicate_delay_s * ur[_U_DUP_DELAY], s, seq, r, 1, packet, t_send,
                               bool(ur[_U_DUP_CORRUPT] < p.corrupt), reo_l[r], int(ur[_U_DUP_SEED] * 2.0**53))
        return events


def per_tick_us(cls, params: ChannelParams, n: int, ticks: int) -> float:
    ch = cls(params, n, np.random.default_rng(0))
    pos = np.random.default_rng(1).uniform(0, 3000, (n, 2))
    pkts = [Packet(i, 0, 0.0, (0.0, 0.0), (0.0, 0.0), 1.0, 600.0, 1.0, 1.0) for i in range(n)]
    t0 = time.perf_counter()
    for k in range(ticks):
        t = k * 0.1
        ch.deliver(t)
        for i in range(n):
            if ch.may_transmit(i, t):
                ch.send(pkts[i], 64, t, pos)
    return (time.perf_counter() - t0) / ticks * 1e6


def main() -> None:
    cases = {
        "perfect": ChannelParams(),
        "lossy": ChannelParams(propagation=True, bitrate_bps=4800.0, latency_s=0.5, jitter_s=0.2, dropout=0.3,
                               duplicate=0.05, reorder=0.05, corrupt=0.01, range_model="hard", range_m=2500.0),
    }
    snr = ChannelParams(propagation=True, range_model="snr", range_m=2000.0, dropout=0.2, burst_len=3.0)
    for n, ticks in ((5, 4000), (50, 200)):
        for name, params in cases.items():
            a = min(per_tick_us(AcousticChannel, params, n, ticks) for _ in range(3))
            b = min(per_tick_us(VectorisedChannel, params, n, ticks) for _ in range(3))
            print(f"N={n:3d} {name:8s} loop {a:9.1f} us/tick   numpy {b:9.1f} us/tick")
        c = min(per_tick_us(AcousticChannel, snr, n, ticks) for _ in range(3))
        print(f"N={n:3d} snr+GE   loop {c:9.1f} us/tick")


if __name__ == "__main__":
    main()
