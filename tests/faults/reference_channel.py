"""The acoustic channel written one receiver at a time: the reference the vectorised
``faults.channel.AcousticChannel`` must equal bit for bit (every event, every delivery, the
random stream), as ``tests/agent/reference_coverage.py`` is for the coverage kernel.

This is the implementation ``faults/channel.py`` had before the receivers were vectorised
(docs/channel.md "Models"; its draws: ``DRAWS_PER_RECEIVER`` uniforms per receiver row).
"""

from __future__ import annotations

import heapq
import math
from typing import Any

import numpy as np

from faults import acoustics
from faults.channel import DRAWS_PER_RECEIVER, ChannelParams, validate_channel_params
from faults.history import TIME_EPS_S, ChannelEvent, Delivery
from bus.declare import FieldError


class ReferenceChannel:
    """The scalar channel (one receiver at a time), as ``faults.channel.AcousticChannel`` was
    before it was vectorised over the receivers."""

    def __init__(self, params: ChannelParams, n_agents: int, rng: np.random.Generator, *,
                 step_s: float = 0.1) -> None:
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise FieldError("n_agents", "an integer >= 1", n_agents)
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected a numpy.random.Generator, found {type(rng).__name__}")
        if not (isinstance(step_s, (int, float)) and math.isfinite(step_s) and step_s > 0):
            raise FieldError("step_s", "a finite number > 0", step_s)
        validate_channel_params(params, n_agents=n_agents)
        self.params = params
        self.n_agents = n_agents
        self.step_s = float(step_s)
        self._rng = rng
        self._alive = [True] * n_agents
        self._pending: list[tuple] = []
        self._counter = 0
        p = params
        self._air_per_byte = 8.0 / p.bitrate_bps if p.bitrate_bps > 0 else 0.0
        self._inv_c = 1.0 / p.sound_speed_mps if p.propagation else 0.0
        # Gilbert-Elliott (simple Gilbert: no loss in good, all lost in bad), one chain per
        # ordered link, drawn from its stationary start; None: independent loss.
        self._bad = None
        if p.burst_len > 1.0 and p.dropout > 0.0:
            if p.dropout >= 1.0:
                self._ge_r, self._ge_p = 0.0, 1.0
            else:
                self._ge_r = 1.0 / p.burst_len  # bad -> good; mean burst 1/r
                self._ge_p = p.dropout * self._ge_r / (1.0 - p.dropout)  # good -> bad
            self._bad = (rng.random((n_agents, n_agents)) < p.dropout).tolist()
        if p.range_model == "snr":
            self._snr_kw = dict(f_khz=p.freq_khz, source_level_db=p.source_level_db, bandwidth_hz=p.bandwidth_hz,
                                shipping=p.shipping, wind_mps=p.wind_mps, k=p.spreading_k)
            self._snr_penalty_db = acoustics.snr_penalty_db(p.range_m, 8 * p.snr_ref_bytes, **self._snr_kw)
        self._hard = p.range_m if (p.range_model == "hard" and p.range_m > 0.0) else math.inf
        # Partition windows as (t0, t1, group id per agent; unlisted agents: len(groups)).
        self._windows = []
        for win in p.partitions:
            group_of = {a: g for g, group in enumerate(win.groups) for a in group}
            gid = [group_of.get(a, len(win.groups)) for a in range(n_agents)]
            self._windows.append((win.t_start_s, win.t_end_s, gid))

    # ---- liveness ----------------------------------------------------------------
    def set_alive(self, agent: int, alive: bool) -> None:
        """Mark ``agent`` alive or dead (``faults.process`` kill / restart). A dead agent
        receives nothing: copies addressed to it are dropped with ``"dead_receiver"``, at
        send time and at delivery time (copies in flight when it dies are lost)."""
        self._check_agent(agent, "agent")
        self._alive[agent] = bool(alive)

    @property
    def in_flight(self) -> int:
        """Number of scheduled copies not yet delivered (the history's open operations)."""
        return len(self._pending)

    # ---- schedule ----------------------------------------------------------------
    def may_transmit(self, agent: int, t: float) -> bool:
        """Whether ``agent``'s transmit schedule allows a packet at the tick at ``t`` (s).

        ``"every_step"``: always. ``"period"``: opportunities at m period_s; ``"tdma"``:
        at m (n_agents slot_s) + agent slot_s (agent i owns slot i of each cycle). The tick
        at ``t`` gets an opportunity that falls in (t - step_s, t], so each opportunity
        goes to exactly one tick. Liveness is not considered here. Stateless and pure.
        """
        p = self.params
        self._check_agent(agent, "agent")
        if p.schedule == "every_step":
            return True
        if p.schedule == "period":
            period, offset = p.period_s, 0.0
        else:
            period, offset = p.slot_s * self.n_agents, p.slot_s * agent
        m = math.floor((t - offset + TIME_EPS_S) / period)
        return m >= 0 and offset + m * period > t - self.step_s + TIME_EPS_S

    # ---- send / deliver ----------------------------------------------------------
    def send(self, packet: Any, size_bytes: int, t_send: float, positions) -> list[ChannelEvent]:
        """Hand ``packet`` (with integer attributes ``sender`` and ``seq``) to the medium.

        ``size_bytes`` is the encoded size (air time), ``t_send`` the send time in s,
        ``positions`` the (n_agents, 2) true positions in m at ``t_send``. Returns the
        ``"send"`` event followed by a ``"drop"`` event for each receiver that will not
        get it, in receiver order; surviving copies are scheduled for ``deliver``.
        """
        n, p = self.n_agents, self.params
        sender, seq = packet.sender, packet.seq
        self._check_agent(sender, "packet.sender")
        if isinstance(size_bytes, bool) or not isinstance(size_bytes, (int, np.integer)) or size_bytes < 0:
            raise ValueError(f"size_bytes: expected an integer >= 0, found {size_bytes!r}")
        if not math.isfinite(t_send):
            raise ValueError(f"t_send: expected a finite time in s, found {t_send!r}")
        pos = np.asarray(positions, dtype=float)
        if pos.shape != (n, 2):
            raise ValueError(f"positions: expected shape ({n}, 2), found {pos.shape}")
        u = self._rng.random((n, DRAWS_PER_RECEIVER)).tolist()
        t_send = float(t_send)
        events = [ChannelEvent("send", t_send, sender, -1, seq, t_send)]
        pl = pos.tolist()
        sx, sy = pl[sender]
        dist = [math.hypot(x - sx, y - sy) for x, y in pl]
        per = None
        if p.range_model == "snr":
            snr = acoustics.snr_db(np.asarray(dist), penalty_db=self._snr_penalty_db, **self._snr_kw)
            per = acoustics.per_at_snr_db(snr, 8 * size_bytes).tolist()
        elif p.range_model == "logistic":
            per = acoustics.logistic_per(np.asarray(dist), p.range_m, p.cliff_width_m).tolist()
        group = next((g for t0, t1, g in self._windows if t0 <= t_send < t1), None)
        fixed = p.latency_s + (p.preamble_s + size_bytes * self._air_per_byte)
        for r in range(n):
            if r == sender:
                continue
            (u_loss, u_range, u_jitter, u_reorder, u_hold, u_corrupt, u_dup, u_dup_delay, u_dup_corrupt,
             u_seed, u_dup_seed) = u[r]
            if self._bad is not None:
                # Gilbert-Elliott: this packet sees the link's current state, then it moves.
                burst, lost = self._bad[sender][r], False
                self._bad[sender][r] = (u_loss >= self._ge_r) if burst else (u_loss < self._ge_p)
            else:
                burst, lost = False, u_loss < p.dropout
            if not self._alive[sender]:
                reason = "dead_sender"
            elif not self._alive[r]:
                reason = "dead_receiver"
            elif group is not None and group[r] != group[sender]:
                reason = "partition"
            elif dist[r] > self._hard:
                reason = "range"
            elif per is not None and u_range < per[r]:
                reason = "snr"
            elif burst:
                reason = "burst"
            elif lost:
                reason = "loss"
            else:
                # accumulated in a fixed order (exact float reproducibility)
                delay = fixed + dist[r] * self._inv_c + p.jitter_s * u_jitter
                reordered = u_reorder < p.reorder
                if reordered:
                    delay += p.reorder_hold_s * u_hold
                t_del = t_send + delay
                self._schedule(t_del, sender, seq, r, 0, packet, t_send, u_corrupt < p.corrupt, reordered, u_seed)
                if u_dup < p.duplicate:
                    self._schedule(t_del + p.duplicate_delay_s * u_dup_delay, sender, seq, r, 1, packet, t_send,
                                   u_dup_corrupt < p.corrupt, reordered, u_dup_seed)
                continue
            events.append(ChannelEvent("drop", t_send, sender, r, seq, t_send, reason))
        return events

    def deliver(self, t: float) -> tuple[list[Delivery], list[ChannelEvent]]:
        """Release every scheduled copy with t_deliver <= t (s, +1e-9 s rounding slack).

        Returns ``(deliveries, events)``: the deliveries sorted by (t_deliver, sender, seq,
        receiver, copy) (the determinism rule of docs/design.md §3; filter by receiver for
        the inboxes) and one ``"deliver"`` or ``"drop"`` (``"dead_receiver"``) event per
        released copy, in the same order. Draws no random numbers.
        """
        deliveries: list[Delivery] = []
        events: list[ChannelEvent] = []
        while self._pending and self._pending[0][0] <= t + TIME_EPS_S:
            t_del, sender, seq, r, copy, _, packet, t_sent, corrupt, reordered, cseed = heapq.heappop(self._pending)
            age = t - t_sent
            if not self._alive[r]:
                events.append(ChannelEvent("drop", t, sender, r, seq, t_sent, "dead_receiver", age, t_del, copy,
                                           corrupt, reordered))
                continue
            deliveries.append(Delivery(r, sender, seq, packet, t_sent, t_del, age, corrupt, copy, reordered, cseed))
            events.append(ChannelEvent("deliver", t, sender, r, seq, t_sent, "", age, t_del, copy, corrupt, reordered))
        return deliveries, events

    # ---- internals ---------------------------------------------------------------
    def _schedule(self, t_del, sender, seq, receiver, copy, packet, t_sent, corrupt, reordered, u_seed) -> None:
        """Push a copy: the heap item (t_deliver, sender, seq, receiver, copy, counter,
        packet, t_sent, corrupt, reordered, corrupt_seed) is ordered by its first six fields
        (the counter is unique, so the rest is never compared)."""
        self._counter += 1
        heapq.heappush(self._pending, (t_del, sender, seq, receiver, copy, self._counter, packet, t_sent, corrupt,
                                       reordered, int(u_seed * 2.0**53)))

    def _check_agent(self, agent: int, name: str) -> None:
        if isinstance(agent, bool) or not isinstance(agent, (int, np.integer)) or not 0 <= agent < self.n_agents:
            raise ValueError(f"{name}: expected an agent index in [0, {self.n_agents - 1}], found {agent!r}")
