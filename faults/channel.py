"""Acoustic channel between every sender-receiver pair (docs/design.md §3; the models:
docs/channel.md "Models").

Layers: ``ChannelParams`` (frozen, scenario keys ``faults.channel.*``) -> validated by
``validate_channel_params`` -> one stateful but pure ``AcousticChannel`` per run, owned
by the world, drawing every random number from the ``numpy.random.Generator`` it is given
(spawned by the caller from the run's ``SeedSequence``). No clock, no I/O.

Timing convention (the world's tick loop, dt = ``step_s``)::

    for k: t_k = k * dt
        deliveries, events = channel.deliver(t_k)      # -> inboxes of tick k
        ... agents decide; for each agent i allowed by channel.may_transmit(i, t_k):
        events += channel.send(packet_i, len(encoded_i), t_k, true_positions_at_t_k)

``deliver(t)`` releases every copy with t_deliver <= t (+1e-9 s for float rounding), so
with the paper's perfect channel (all delays 0) a packet sent at tick k is in the
observation of tick k+1, never of tick k (it is sent after tick k's inboxes were built).

Geometry: every decision about a packet (range/SNR loss, propagation delay, partition) is
taken once, from the true positions at send time of the sender and the receiver
(docs/channel.md "Models"; a receiver moves a few metres during a flight of a few
seconds). The only delivery-time check is liveness: a copy reaching a dead receiver is
dropped with reason ``"dead_receiver"``.

Random draws: each ``send`` draws exactly ``n_agents * DRAWS_PER_RECEIVER`` uniforms in
one call, whatever the outcome, so the stream stays aligned across engines and
parameter values; ``deliver`` draws nothing. Every event goes to the run's history, which
``history_violations`` checks (docs/channel.md "Fault testing").
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from faults import acoustics
from faults._fields import validate_fields
from faults.errors import FaultConfigError


def _f(default, doc: str, unit: str = "", **limits):
    return field(default=default, metadata={"doc": doc, "unit": unit, **limits})


SCHEDULES = ("every_step", "period", "tdma")
RANGE_MODELS = ("none", "hard", "snr", "logistic")
DROP_REASONS = ("dead_sender", "dead_receiver", "partition", "range", "snr", "burst", "loss")
EVENT_KINDS = ("send", "deliver", "drop")
TIME_EPS_S = 1e-9


@dataclass(frozen=True, slots=True)
class PartitionWindow:
    """A network partition: during ``t_start_s <= t_send < t_end_s`` packets between
    agents in different groups are dropped (reason ``"partition"``).

    ``groups``: disjoint tuples of agent indices; the agents not listed form one more
    group. ``((3,),)`` isolates agent 3, ``((0, 1), (2, 3, 4))`` splits a 5-swarm in two.
    Packets in flight when a window opens still arrive (the cut is decided at send time).
    """

    t_start_s: float = _f(0.0, "window start (inclusive)", "s", min=0.0)
    t_end_s: float = _f(0.0, "window end (exclusive)", "s", min=0.0)
    groups: tuple[tuple[int, ...], ...] = _f((), "disjoint groups of agent indices; unlisted agents form one more group")


@dataclass(frozen=True, slots=True)
class ChannelParams:
    """Acoustic channel between every sender-receiver pair (docs/channel.md "Models"). The
    defaults are the paper's perfect channel: every packet to every other agent at the
    next control step, no loss."""

    sound_speed_mps: float = _f(1500.0, "propagation speed", "m/s", min=0.0, min_exclusive=True)
    propagation: bool = _f(False, "add the propagation delay distance (at send time) / sound speed")
    bitrate_bps: float = _f(0.0, "modem bit rate for air time 8 size / bitrate (0: no air time)", "bit/s", min=0.0)
    preamble_s: float = _f(0.0, "per-packet preamble, part of the air time", "s", min=0.0)
    latency_s: float = _f(0.0, "fixed delay on top of the physical ones", "s", min=0.0)
    jitter_s: float = _f(0.0, "uniform jitter [0, jitter_s] added to the delay", "s", min=0.0)
    dropout: float = _f(0.0, "independent loss probability, or mean loss rate with bursts", "", min=0.0, max=1.0)
    burst_len: float = _f(1.0, "Gilbert-Elliott mean burst length in packets (1: independent)", "packets", min=1.0)
    range_model: str = _f("none", "range loss model", "", choices=RANGE_MODELS)
    range_m: float = _f(0.0, "hard cutoff, or 50 % PER range for 'snr'/'logistic' (0: unlimited)", "m", min=0.0)
    duplicate: float = _f(0.0, "duplication probability", "", min=0.0, max=1.0)
    reorder: float = _f(0.0, "probability a packet is held back an extra delay", "", min=0.0, max=1.0)
    corrupt: float = _f(0.0, "probability of flipped bytes (decoders must reject)", "", min=0.0, max=1.0)
    schedule: str = _f("every_step", "transmit schedule", "", choices=SCHEDULES)
    period_s: float = _f(0.0, "fixed transmit period for schedule='period'", "s", min=0.0)
    slot_s: float = _f(0.0, "TDMA slot length for schedule='tdma' (cycle = n_agents slots)", "s", min=0.0)
    # --- the fault and range models' details (defaults keep the perfect channel) ---
    reorder_hold_s: float = _f(1.0, "a reordered copy is held back a uniform [0, reorder_hold_s] extra", "s", min=0.0)
    duplicate_delay_s: float = _f(0.5, "a duplicate arrives a uniform [0, duplicate_delay_s] after the original", "s", min=0.0)
    cliff_width_m: float = _f(50.0, "logistic cliff width for range_model='logistic'", "m", min=0.0, min_exclusive=True)
    freq_khz: float = _f(25.0, "carrier frequency for range_model='snr'", "kHz", min=0.0, min_exclusive=True)
    source_level_db: float = _f(170.0, "source level for 'snr' (cancels out in the calibration at range_m)", "dB re 1 uPa @ 1 m")
    bandwidth_hz: float = _f(5000.0, "receiver bandwidth for 'snr'", "Hz", min=0.0, min_exclusive=True)
    spreading_k: float = _f(1.5, "path-loss spreading exponent k for 'snr' (1.5: practical)", "", min=1.0, max=2.0)
    shipping: float = _f(0.5, "Urick shipping activity s for 'snr'", "", min=0.0, max=1.0)
    wind_mps: float = _f(0.0, "wind speed for the Urick noise of 'snr'", "m/s", min=0.0)
    snr_ref_bytes: int = _f(64, "packet size at which 'snr' has PER = 0.5 at range_m", "B", min=1)
    partitions: tuple[PartitionWindow, ...] = _f((), "partition windows (PartitionWindow)")


def validate_channel_params(params: ChannelParams, *, n_agents: int, path: str = "faults.channel") -> None:
    """Check ``params`` for a swarm of ``n_agents``; raise ``FaultConfigError`` naming
    the field path, the expected and the found value."""
    validate_fields(params, path)
    p = params
    if p.schedule == "period" and not p.period_s > 0.0:
        raise FaultConfigError(f"{path}.period_s", "> 0 with schedule = 'period'", p.period_s)
    if p.schedule == "tdma" and not p.slot_s > 0.0:
        raise FaultConfigError(f"{path}.slot_s", "> 0 with schedule = 'tdma'", p.slot_s)
    if p.range_model in ("snr", "logistic") and not p.range_m > 0.0:
        raise FaultConfigError(f"{path}.range_m", f"> 0 with range_model = {p.range_model!r}", p.range_m)
    limit = p.burst_len / (1.0 + p.burst_len)
    if p.burst_len > 1.0 and limit < p.dropout < 1.0:
        raise FaultConfigError(f"{path}.dropout", f"<= burst_len / (1 + burst_len) = {limit:.6g} for Gilbert-Elliott "
                               f"bursts with burst_len = {p.burst_len:g} (a good run lasts at least one packet), or 1",
                               p.dropout)
    if not isinstance(p.partitions, tuple):
        raise FaultConfigError(f"{path}.partitions", "a tuple of PartitionWindow", p.partitions)
    for w, win in enumerate(p.partitions):
        wpath = f"{path}.partitions[{w}]"
        if not isinstance(win, PartitionWindow):
            raise FaultConfigError(wpath, "a PartitionWindow", win)
        validate_fields(win, wpath)
        if not win.t_end_s > win.t_start_s:
            raise FaultConfigError(f"{wpath}.t_end_s", f"> t_start_s = {win.t_start_s:g}", win.t_end_s)
        seen: dict[int, str] = {}
        if not isinstance(win.groups, tuple):
            raise FaultConfigError(f"{wpath}.groups", "a tuple of tuples of agent indices", win.groups)
        for g, group in enumerate(win.groups):
            if not isinstance(group, tuple):
                raise FaultConfigError(f"{wpath}.groups[{g}]", "a tuple of agent indices", group)
            for m, agent in enumerate(group):
                apath = f"{wpath}.groups[{g}][{m}]"
                if isinstance(agent, bool) or not isinstance(agent, int) or not 0 <= agent < n_agents:
                    raise FaultConfigError(apath, f"an agent index in [0, {n_agents - 1}]", agent)
                if agent in seen:
                    raise FaultConfigError(apath, f"each agent in one group only (already in {seen[agent]})", agent)
                seen[agent] = f"groups[{g}]"


# Events and deliveries are plain (not frozen) slots dataclasses: a frozen one's __init__
# costs 5x as much (about 45 per tick for N = 5: a tenth of an in-process world tick).
@dataclass(slots=True)
class ChannelEvent:
    """One entry of the channel's history (Jepsen style: every send, delivery and drop).

    ``kind``: ``"send"`` (one per packet, ``receiver = -1``), ``"deliver"`` (one per copy
    handed to a receiver) or ``"drop"`` (one per lost receiver copy, with ``reason`` in
    ``DROP_REASONS``). ``t`` is the simulated time of the event in s (the send time, or
    the ``deliver(t)`` call); ``age = t - t_sent`` in s; ``t_deliver`` the scheduled
    arrival time (NaN for sends and drops at send time); ``copy`` 0 for the original, 1
    for a duplicate; ``corrupt`` and ``reordered`` flag the copy.
    """

    kind: str
    t: float
    sender: int
    receiver: int
    seq: int
    t_sent: float
    reason: str = ""
    age: float = 0.0
    t_deliver: float = math.nan
    copy: int = 0
    corrupt: bool = False
    reordered: bool = False


@dataclass(slots=True)
class Delivery:
    """A packet copy handed to ``receiver`` by ``deliver(t)``.

    ``age = t - t_sent`` (s) is the age of the information at the observation time ``t``.
    When ``corrupt`` is true the world must pass the encoded bytes through
    ``corrupted(data)`` before decoding (the decoder must then reject them).
    """

    receiver: int
    sender: int
    seq: int
    packet: Any
    t_sent: float
    t_deliver: float
    age: float
    corrupt: bool = False
    copy: int = 0
    reordered: bool = False
    corrupt_seed: int = 0

    def corrupted(self, data: bytes) -> bytes:
        """``data`` with bytes flipped if this copy is corrupt (deterministic from the
        channel's stream via ``corrupt_seed``), else ``data`` unchanged."""
        if not self.corrupt:
            return data
        return corrupt_bytes(data, np.random.default_rng(self.corrupt_seed))


def corrupt_bytes(data: bytes, rng: np.random.Generator, *, max_flips: int = 4) -> bytes:
    """Flip between 1 and ``max_flips`` bytes of ``data`` (XOR with non-zero masks at
    distinct positions), so the result always differs from a non-empty ``data``.

    Like tc-netem's ``corrupt`` (docs/channel.md "Fault testing"). Draws a fixed number of values from
    ``rng`` (1 + 2 ``max_flips``) whatever the data. Empty data is returned unchanged.
    """
    n_flips = int(rng.integers(1, max_flips + 1))
    pos = rng.integers(0, max(len(data), 1), size=max_flips)
    masks = rng.integers(1, 256, size=max_flips)
    if not data:
        return data
    flips: dict[int, int] = {}  # position -> mask, the first draw for a position wins
    for p, mask in zip(pos[:n_flips].tolist(), masks[:n_flips].tolist()):
        flips.setdefault(p, mask)
    out = bytearray(data)
    for p, mask in flips.items():
        out[p] ^= mask
    return bytes(out)


# Uniforms drawn per receiver row on every send, in column order: loss (or the Gilbert-Elliott
# step), range/snr cliff, jitter, reorder, hold, corrupt, duplicate, duplicate delay,
# duplicate corrupt, corrupt seed, duplicate corrupt seed.
DRAWS_PER_RECEIVER = 11


class AcousticChannel:
    """The acoustic medium of one run (timing and geometry: the module docstring).

    ``AcousticChannel(params, n_agents, rng, *, step_s=0.1)``: ``step_s`` is the control
    period (dt = 0.1 s, docs/design.md §3), used only by the ``"period"`` and ``"tdma"`` schedules to
    give each transmit opportunity to exactly one tick.

    Loss per receiver copy, first reason wins: ``dead_sender``, ``dead_receiver``,
    ``partition``, ``range`` (hard cutoff, distance > range_m), ``snr`` (probabilistic
    range cliff, 'snr' or 'logistic'), then ``burst`` (Gilbert-Elliott bad state, one
    chain per ordered link advanced by every packet on that link) or ``loss``
    (independent). Surviving copies are scheduled at

        t_deliver = t_send + latency_s + [distance / sound_speed] + [preamble_s + 8 size / bitrate]
                    + U[0, jitter_s] + (reordered ? U[0, reorder_hold_s] : 0)

    and, with probability ``duplicate``, a second copy at t_deliver + U[0, duplicate_delay_s].
    Each copy is independently corrupt with probability ``corrupt``.
    """

    def __init__(self, params: ChannelParams, n_agents: int, rng: np.random.Generator, *,
                 step_s: float = 0.1) -> None:
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise FaultConfigError("n_agents", "an integer >= 1", n_agents)
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected a numpy.random.Generator, found {type(rng).__name__}")
        if not (isinstance(step_s, (int, float)) and math.isfinite(step_s) and step_s > 0):
            raise FaultConfigError("step_s", "a finite number > 0", step_s)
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


def history_violations(events) -> list[str]:
    """Check a channel history (``ChannelEvent``s in recorded order) against the model,
    Jepsen style (docs/channel.md "Fault testing"); returns the violations, each worded
    ``"event <i>.<field>: expected X, found Y"`` (empty when the history is valid).

    Invariants: times never go backwards; every deliver/drop follows the send of its
    packet (keyed by sender, seq, t_sent) and names another agent; each receiver copy
    has at most one outcome (copy 0: dropped at send time, or later delivered / dropped);
    a duplicate (copy 1) only exists for a copy 0 that was not dropped at send time; a
    delivery happens at or after its t_deliver, which is not before t_sent;
    ``age = t - t_sent``. Copies still in flight at the end have no outcome yet.
    """
    out: list[str] = []
    sent: set[tuple] = set()
    outcome: dict[tuple, str] = {}
    t_last = -math.inf

    def bad(i: int, name: str, expected: str, found) -> None:
        out.append(f"event {i}.{name}: expected {expected}, found {found!r}")

    for i, e in enumerate(events):
        if e.kind not in EVENT_KINDS:
            bad(i, "kind", "one of " + ", ".join(map(repr, EVENT_KINDS)), e.kind)
            continue
        if e.t < t_last - TIME_EPS_S:
            bad(i, "t", f">= {t_last} (the time of an earlier event)", e.t)
        t_last = max(t_last, e.t)
        pkt = (e.sender, e.seq, e.t_sent)
        if e.kind == "send":
            if pkt in sent:
                bad(i, "seq", f"a packet not sent before (sender, seq, t_sent) = {pkt}", e.seq)
            sent.add(pkt)
            continue
        if pkt not in sent:
            bad(i, "seq", f"a packet that was sent (never sent: {pkt})", e.seq)
        if e.receiver == e.sender:
            bad(i, "receiver", "an agent other than the sender", e.receiver)
        if abs(e.age - (e.t - e.t_sent)) > TIME_EPS_S:
            bad(i, "age", f"t - t_sent = {e.t - e.t_sent}", e.age)
        key = pkt + (e.receiver, e.copy)
        if key in outcome:
            bad(i, "kind", f"no second outcome for copy {key} (first: {outcome[key]})", e.kind)
        outcome[key] = "drop at send" if e.kind == "drop" and math.isnan(e.t_deliver) else e.kind
        if e.copy == 1 and outcome.get(pkt + (e.receiver, 0)) in (None, "drop at send"):
            bad(i, "copy", f"a duplicate of a scheduled copy 0 ({pkt + (e.receiver, 0)} was not)", e.copy)
        if e.kind == "deliver" and e.t < e.t_deliver - TIME_EPS_S:
            bad(i, "t", f">= t_deliver = {e.t_deliver} (not delivered before t_deliver)", e.t)
        if e.kind == "deliver" and e.t_deliver < e.t_sent - TIME_EPS_S:
            bad(i, "t_deliver", f">= t_sent = {e.t_sent}", e.t_deliver)
    return out
