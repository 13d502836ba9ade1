"""The acoustic channel's ``send`` / ``deliver`` as they were before their rewrite for speed.

Kept verbatim (only the class around them is new) as the reference that
``tests/faults/test_channel_reference.py`` compares ``faults.channel.AcousticChannel``
against, event for event and delivery for delivery, and that ``bench/codec.py`` times it
against. Not used by the simulator.
"""

from __future__ import annotations

import heapq
import math
from typing import Any

import numpy as np

from faults import acoustics
from faults.channel import (_U_CORRUPT, _U_DUP, _U_DUP_CORRUPT, _U_DUP_DELAY, _U_DUP_SEED, _U_HOLD, _U_JITTER,
                            _U_LOSS, _U_RANGE, _U_REORDER, _U_SEED, DRAWS_PER_RECEIVER, TIME_EPS_S,
                            AcousticChannel, ChannelEvent, Delivery)


class ReferenceChannel(AcousticChannel):
    """``AcousticChannel`` with the reference ``send`` / ``deliver`` (and their heap layout)."""

    def send(self, packet: Any, size_bytes: int, t_send: float, positions) -> list[ChannelEvent]:
        """Hand ``packet`` (with integer attributes ``sender`` and ``seq``) to the medium.

        ``size_bytes`` is the encoded size (air time), ``t_send`` the send time in s,
        ``positions`` the (n_agents, 2) true positions in m at ``t_send``. Returns the
        ``"send"`` event followed by a ``"drop"`` event for each receiver that will not
        get it, in receiver order; surviving copies are scheduled for ``deliver``.
        """
        n = self.n_agents
        sender, seq = packet.sender, packet.seq
        self._check_agent(sender, "packet.sender")
        if isinstance(size_bytes, bool) or not isinstance(size_bytes, (int, np.integer)) or size_bytes < 0:
            raise ValueError(f"size_bytes: expected an integer >= 0, found {size_bytes!r}")
        if not math.isfinite(t_send):
            raise ValueError(f"t_send: expected a finite time in s, found {t_send!r}")
        pos = np.asarray(positions, dtype=float)
        if pos.shape != (n, 2):
            raise ValueError(f"positions: expected shape ({n}, 2), found {pos.shape}")
        p = self.params
        u = self._rng.random((n, DRAWS_PER_RECEIVER)).tolist()
        t_send = float(t_send)
        events = [ChannelEvent("send", t_send, sender, -1, seq, t_send)]

        pl = pos.tolist()
        sx, sy = pl[sender]
        dist = [math.hypot(x - sx, y - sy) for x, y in pl]
        per = None
        if p.range_model == "snr":
            per = acoustics.per_at_snr_db(
                acoustics.snr_db(np.asarray(dist), penalty_db=self._snr_penalty_db, **self._snr_kw),
                8 * size_bytes).tolist()
        elif p.range_model == "logistic":
            per = acoustics.logistic_per(np.asarray(dist), p.range_m, p.cliff_width_m).tolist()
        hard = p.range_m if (p.range_model == "hard" and p.range_m > 0.0) else math.inf
        gid = None
        for t0, t1, g in self._windows:
            if t0 <= t_send < t1:
                gid = g
                break
        base = t_send  # accumulate in a fixed order (exact float reproducibility)
        fixed = p.latency_s + (p.preamble_s + size_bytes * self._air_per_byte)
        sender_alive = self._alive[sender]
        bad = self._bad
        for r in range(n):
            if r == sender:
                continue
            ur = u[r]
            # Gilbert-Elliott: this packet sees the link's current state, then it moves.
            if bad is not None:
                burst = bad[sender][r]
                bad[sender][r] = (ur[_U_LOSS] >= self._ge_r) if burst else (ur[_U_LOSS] < self._ge_p)
                lost = False
            else:
                burst = False
                lost = ur[_U_LOSS] < p.dropout
            d = dist[r]
            if not sender_alive:
                reason = "dead_sender"
            elif not self._alive[r]:
                reason = "dead_receiver"
            elif gid is not None and gid[r] != gid[sender]:
                reason = "partition"
            elif d > hard:
                reason = "range"
            elif per is not None and ur[_U_RANGE] < per[r]:
                reason = "snr"
            elif burst:
                reason = "burst"
            elif lost:
                reason = "loss"
            else:
                reason = ""
            if reason:
                events.append(ChannelEvent("drop", t_send, sender, r, seq, t_send, reason))
                continue
            delay = fixed + d * self._inv_c + p.jitter_s * ur[_U_JITTER]
            reordered = ur[_U_REORDER] < p.reorder
            if reordered:
                delay += p.reorder_hold_s * ur[_U_HOLD]
            t_del = base + delay
            self._schedule(t_del, sender, seq, r, 0, packet, t_send, ur[_U_CORRUPT] < p.corrupt, reordered,
                           int(ur[_U_SEED] * 2.0**53))
            if ur[_U_DUP] < p.duplicate:
                self._schedule(t_del + p.duplicate_delay_s * ur[_U_DUP_DELAY], sender, seq, r, 1, packet, t_send,
                               ur[_U_DUP_CORRUPT] < p.corrupt, reordered, int(ur[_U_DUP_SEED] * 2.0**53))
        return events

    def deliver(self, t: float) -> tuple[list[Delivery], list[ChannelEvent]]:
        """Release every scheduled copy with t_deliver <= t (s, +1e-9 s rounding slack).

        Returns ``(deliveries, events)``: the deliveries sorted by (t_deliver, sender, seq,
        receiver, copy) (DESIGN determinism rule; filter by receiver for the inboxes) and
        one ``"deliver"`` or ``"drop"`` (``"dead_receiver"``) event per released copy, in
        the same order. Draws no random numbers.
        """
        pending = self._pending
        limit = t + TIME_EPS_S
        deliveries: list[Delivery] = []
        events: list[ChannelEvent] = []
        while pending and pending[0][0] <= limit:
            t_del, sender, seq, r, copy, _, (packet, t_sent, corrupt, reordered, cseed) = heapq.heappop(pending)
            age = t - t_sent
            if not self._alive[r]:
                events.append(ChannelEvent("drop", t, sender, r, seq, t_sent, "dead_receiver", age, t_del, copy,
                                           corrupt, reordered))
                continue
            deliveries.append(Delivery(r, sender, seq, packet, t_sent, t_del, age, corrupt, copy, reordered, cseed))
            events.append(ChannelEvent("deliver", t, sender, r, seq, t_sent, "", age, t_del, copy, corrupt, reordered))
        return deliveries, events

    # ---- internals ---------------------------------------------------------------
    def _schedule(self, t_del, sender, seq, receiver, copy, packet, t_sent, corrupt, reordered, cseed) -> None:
        self._counter += 1
        heapq.heappush(self._pending, (t_del, sender, seq, receiver, copy, self._counter,
                                       (packet, t_sent, corrupt, reordered, cseed)))
