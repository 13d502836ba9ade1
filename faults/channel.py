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
        (or all of them in one channel.send_many, as the world does: the same events)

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
parameter values (``send_many`` of m packets draws the m blocks in one call: the same
stream); ``deliver`` draws nothing.

History and tallies: with ``history=True`` (the default) ``send`` / ``send_many`` /
``deliver`` return every event of the run's history (``ChannelEvent``, one per send and per
receiver copy), which ``history_violations`` checks (docs/channel.md "Fault testing"); with
``history=False`` they return no events and build none. Either way ``AcousticChannel.tally``
(a ``ChannelTally``) counts the events that history holds, per batch of copies rather than per
copy: the world's summary reads its packet counts and ages from there, and turns the history
on only for a consumer of the events (the recorder with ``run.record_packets``, a live view).
Events or not, the draws, the deliveries and the state are the same.
"""

from __future__ import annotations

import functools
import heapq
import itertools
import math
import operator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from faults import acoustics
from bus.declare import FieldError, check, declare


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

    t_start_s: float = declare(0.0, "window start (inclusive)", "s", min=0.0)
    t_end_s: float = declare(0.0, "window end (exclusive)", "s", min=0.0)
    groups: tuple[tuple[int, ...], ...] = declare((), "disjoint groups of agent indices; unlisted agents form one more group")


@dataclass(frozen=True, slots=True)
class ChannelParams:
    """Acoustic channel between every sender-receiver pair (docs/channel.md "Models"). The
    defaults are the paper's perfect channel: every packet to every other agent at the
    next control step, no loss."""

    sound_speed_mps: float = declare(1500.0, "propagation speed", "m/s", min=0.0, min_exclusive=True)
    propagation: bool = declare(False, "add the propagation delay distance (at send time) / sound speed")
    bitrate_bps: float = declare(0.0, "modem bit rate for air time 8 size / bitrate (0: no air time)", "bit/s", min=0.0)
    preamble_s: float = declare(0.0, "per-packet preamble, part of the air time", "s", min=0.0)
    latency_s: float = declare(0.0, "fixed delay on top of the physical ones", "s", min=0.0)
    jitter_s: float = declare(0.0, "uniform jitter [0, jitter_s] added to the delay", "s", min=0.0)
    dropout: float = declare(0.0, "independent loss probability, or mean loss rate with bursts", "", min=0.0, max=1.0)
    burst_len: float = declare(1.0, "Gilbert-Elliott mean burst length in packets (1: independent)", "packets", min=1.0)
    range_model: str = declare("none", "range loss model", "", choices=RANGE_MODELS)
    range_m: float = declare(0.0, "hard cutoff, or 50 % PER range for 'snr'/'logistic' (0: unlimited)", "m", min=0.0)
    duplicate: float = declare(0.0, "duplication probability", "", min=0.0, max=1.0)
    reorder: float = declare(0.0, "probability a packet is held back an extra delay", "", min=0.0, max=1.0)
    corrupt: float = declare(0.0, "probability of flipped bytes (decoders must reject)", "", min=0.0, max=1.0)
    schedule: str = declare("every_step", "transmit schedule", "", choices=SCHEDULES)
    period_s: float = declare(0.0, "fixed transmit period for schedule='period'", "s", min=0.0)
    slot_s: float = declare(0.0, "TDMA slot length for schedule='tdma' (cycle = n_agents slots)", "s", min=0.0)
    # --- the fault and range models' details (defaults keep the perfect channel) ---
    reorder_hold_s: float = declare(1.0, "a reordered copy is held back a uniform [0, reorder_hold_s] extra", "s", min=0.0)
    duplicate_delay_s: float = declare(0.5, "a duplicate arrives a uniform [0, duplicate_delay_s] after the original", "s", min=0.0)
    cliff_width_m: float = declare(50.0, "logistic cliff width for range_model='logistic'", "m", min=0.0, min_exclusive=True)
    freq_khz: float = declare(25.0, "carrier frequency for range_model='snr'", "kHz", min=0.0, min_exclusive=True)
    source_level_db: float = declare(170.0, "source level for 'snr' (cancels out in the calibration at range_m)", "dB re 1 uPa @ 1 m")
    bandwidth_hz: float = declare(5000.0, "receiver bandwidth for 'snr'", "Hz", min=0.0, min_exclusive=True)
    spreading_k: float = declare(1.5, "path-loss spreading exponent k for 'snr' (1.5: practical)", "", min=1.0, max=2.0)
    shipping: float = declare(0.5, "Urick shipping activity s for 'snr'", "", min=0.0, max=1.0)
    wind_mps: float = declare(0.0, "wind speed for the Urick noise of 'snr'", "m/s", min=0.0)
    snr_ref_bytes: int = declare(64, "packet size at which 'snr' has PER = 0.5 at range_m", "B", min=1)
    partitions: tuple[PartitionWindow, ...] = declare((), "partition windows (PartitionWindow)")


def validate_channel_params(params: ChannelParams, *, n_agents: int, path: str = "faults.channel") -> None:
    """Check ``params`` for a swarm of ``n_agents``; raise ``FieldError`` naming
    the field path, the expected and the found value."""
    check(params, path)
    p = params
    if p.schedule == "period" and not p.period_s > 0.0:
        raise FieldError(f"{path}.period_s", "> 0 with schedule = 'period'", p.period_s)
    if p.schedule == "tdma" and not p.slot_s > 0.0:
        raise FieldError(f"{path}.slot_s", "> 0 with schedule = 'tdma'", p.slot_s)
    if p.range_model in ("snr", "logistic") and not p.range_m > 0.0:
        raise FieldError(f"{path}.range_m", f"> 0 with range_model = {p.range_model!r}", p.range_m)
    limit = p.burst_len / (1.0 + p.burst_len)
    if p.burst_len > 1.0 and limit < p.dropout < 1.0:
        raise FieldError(f"{path}.dropout", f"<= burst_len / (1 + burst_len) = {limit:.6g} for Gilbert-Elliott "
                               f"bursts with burst_len = {p.burst_len:g} (a good run lasts at least one packet), or 1",
                               p.dropout)
    if not isinstance(p.partitions, tuple):
        raise FieldError(f"{path}.partitions", "a tuple of PartitionWindow", p.partitions)
    for w, win in enumerate(p.partitions):
        wpath = f"{path}.partitions[{w}]"
        if not isinstance(win, PartitionWindow):
            raise FieldError(wpath, "a PartitionWindow", win)
        check(win, wpath)
        if not win.t_end_s > win.t_start_s:
            raise FieldError(f"{wpath}.t_end_s", f"> t_start_s = {win.t_start_s:g}", win.t_end_s)
        seen: dict[int, str] = {}
        if not isinstance(win.groups, tuple):
            raise FieldError(f"{wpath}.groups", "a tuple of tuples of agent indices", win.groups)
        for g, group in enumerate(win.groups):
            if not isinstance(group, tuple):
                raise FieldError(f"{wpath}.groups[{g}]", "a tuple of agent indices", group)
            for m, agent in enumerate(group):
                apath = f"{wpath}.groups[{g}][{m}]"
                if isinstance(agent, bool) or not isinstance(agent, int) or not 0 <= agent < n_agents:
                    raise FieldError(apath, f"an agent index in [0, {n_agents - 1}]", agent)
                if agent in seen:
                    raise FieldError(apath, f"each agent in one group only (already in {seen[agent]})", agent)
                seen[agent] = f"groups[{g}]"


# An event is a NamedTuple: it is made once per receiver copy (N (N - 1) per tick) and the
# recorder stores it as the row it already is (world/truth/recording.py); a slots dataclass cost
# 1.5x to make and as much again to turn into a row. Deliveries are plain (not frozen) slots
# dataclasses: a frozen one's __init__ costs 5x as much.
class ChannelEvent(NamedTuple):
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


_new_event = functools.partial(tuple.__new__, ChannelEvent)


@dataclass(slots=True)
class ChannelTally:
    """The counts of a channel's history, kept whether or not its events are built
    (``AcousticChannel.history``): ``sent`` packets (its ``"send"`` events), ``delivered``
    copies (``"deliver"``), ``dropped`` copies per reason (``"drop"``, keyed by
    ``DROP_REASONS``), and the delivered copies' ages as ``ages`` {age in s: copies}. The
    channel adds a batch at once: a packet's copies released by one ``deliver(t)`` share one
    age ``t - t_sent``, so k of them add k to one entry. ``age_mean`` and ``age_max`` follow
    exactly from ``ages``."""

    sent: int = 0
    delivered: int = 0
    dropped: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DROP_REASONS, 0))
    ages: dict[float, int] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        """Events per kind (``"send"``, ``"deliver"``, ``"drop"``), as counting the history's
        ``kind`` fields would give them."""
        return {"send": self.sent, "deliver": self.delivered, "drop": sum(self.dropped.values())}

    def age_mean(self) -> float | None:
        """Mean age (s) of the delivered copies, None without any: the exact sum of every
        copy's age (each float an integer multiple of 2^-1074, so the sum is an exact integer
        in those units) divided by their count with one rounding (Python's int / int is
        correctly rounded). It does not depend on the order or grouping of the copies."""
        if not self.ages:
            return None
        total = count = 0
        for age, k in self.ages.items():
            num, den = age.as_integer_ratio()  # den = 2^e, e <= 1074
            total += num * k * ((1 << 1074) // den)
            count += k
        return total / (count << 1074)

    def age_max(self) -> float | None:
        """Largest age (s) of a delivered copy, None without any."""
        return float(max(self.ages)) if self.ages else None


def _deliveries(t: float, sender: int, receivers: list[int], seq: int, t_sent: float, age: float,
                t_del: float) -> map:
    """The ``"deliver"`` events of one packet's unflagged copies, built in C (the common batch:
    at N = 100 the world makes N^2 of them per tick, and ``ChannelEvent(...)`` costs a Python
    call each)."""
    rep = itertools.repeat
    return map(_new_event, zip(rep("deliver"), rep(t), rep(sender), receivers, rep(seq), rep(t_sent), rep(""),
                               rep(age), rep(t_del), rep(0), rep(False), rep(False)))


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


@dataclass(slots=True)
class DeliveryBatch:
    """The copies of one packet released by one ``deliver_batches(t)`` with one t_deliver: a
    ``Delivery`` per entry of ``receivers`` (ascending, then by copy), the other columns
    aligned with it (``copies`` None: all originals)."""

    sender: int
    seq: int
    packet: Any
    t_sent: float
    t_deliver: float
    age: float
    receivers: list[int]
    copies: list[int] | None
    corrupt: list[bool]
    reordered: list[bool]
    seeds: list[int]

    def delivery(self, j: int) -> Delivery:
        """Entry ``j`` as a ``Delivery``."""
        return Delivery(self.receivers[j], self.sender, self.seq, self.packet, self.t_sent, self.t_deliver, self.age,
                        self.corrupt[j], 0 if self.copies is None else self.copies[j], self.reordered[j],
                        self.seeds[j])

    def deliveries(self) -> list[Delivery]:
        return [self.delivery(j) for j in range(len(self.receivers))]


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
_DEAD_SENDER, _DEAD_RECEIVER, _PARTITION, _RANGE, _SNR, _BURST, _LOSS = range(len(DROP_REASONS))
_SELF = -2  # the sender's own row: no outcome
_ROW_ORDER = operator.itemgetter(0, 1, 2)  # (receiver, copy, counter) of ``AcousticChannel._rows``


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

    ``history``: whether ``send`` / ``send_many`` / ``deliver`` / ``deliver_batches`` build
    and return the events (``ChannelEvent``); without it they return empty event lists and the
    history is known only by its counts, ``tally`` (module docstring, "History and tallies").
    The attribute may be switched at any time; the tally is kept either way.
    """

    def __init__(self, params: ChannelParams, n_agents: int, rng: np.random.Generator, *,
                 step_s: float = 0.1, history: bool = True) -> None:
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
        self.history = bool(history)
        self.tally = ChannelTally()
        self._rng = rng
        self._alive = np.ones(n_agents, dtype=bool)
        self._all_alive = True
        self._not_self = ~np.eye(n_agents, dtype=bool)  # [sender, receiver]: a receiver of sender's packets
        self._pending: list[tuple] = []  # heap of batches (``_push``)
        self._counter = 0
        self._in_flight = 0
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
            self._bad = rng.random((n_agents, n_agents)) < p.dropout
        if p.range_model == "snr":
            self._snr_kw = dict(f_khz=p.freq_khz, source_level_db=p.source_level_db, bandwidth_hz=p.bandwidth_hz,
                                shipping=p.shipping, wind_mps=p.wind_mps, k=p.spreading_k)
            self._snr_penalty_db = acoustics.snr_penalty_db(p.range_m, 8 * p.snr_ref_bytes, **self._snr_kw)
        self._hard = p.range_m if (p.range_model == "hard" and p.range_m > 0.0) else math.inf
        # every distance exactly (math.hypot) when a delay or a PER depends on its value;
        # a hard cutoff alone needs only which side of range_m each receiver is on
        self._exact_dist = p.propagation or p.range_model in ("snr", "logistic")
        # Partition windows as (t0, t1, group id per agent; unlisted agents: len(groups)).
        self._windows = []
        for win in p.partitions:
            group_of = {a: g for g, group in enumerate(win.groups) for a in group}
            gid = np.array([group_of.get(a, len(win.groups)) for a in range(n_agents)])
            self._windows.append((win.t_start_s, win.t_end_s, gid))

    # ---- liveness ----------------------------------------------------------------
    def set_alive(self, agent: int, alive: bool) -> None:
        """Mark ``agent`` alive or dead (``faults.process`` kill / restart). A dead agent
        receives nothing: copies addressed to it are dropped with ``"dead_receiver"``, at
        send time and at delivery time (copies in flight when it dies are lost)."""
        self._check_agent(agent, "agent")
        self._alive[agent] = bool(alive)
        self._all_alive = bool(self._alive.all())

    @property
    def in_flight(self) -> int:
        """Number of scheduled copies not yet delivered (the history's open operations)."""
        return self._in_flight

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
        get it, in receiver order (no events without ``history``; ``tally`` counts them either
        way); surviving copies are scheduled for ``deliver``.
        """
        return self.send_many([packet], [size_bytes], t_send, positions)

    def send_many(self, packets, sizes, t_send: float, positions) -> list[ChannelEvent]:
        """``send`` of each of ``packets`` (with its encoded size in ``sizes``) in turn, all at
        ``t_send`` from the same ``positions``: the events of one ``send`` after another.

        Every (sender, receiver) decision is taken at once (numpy over the receiver rows of
        the senders' ``DRAWS_PER_RECEIVER`` uniforms, drawn in one call: the same stream as one
        call per send; the same comparisons as one receiver at a time, which
        ``tests/faults/reference_channel.py`` is, held equal event for event by the tests).
        Every receiver gets an outcome, a drop being an event of the history, so no receiver
        is skipped (a spatial index would save nothing). The arguments are checked before
        anything is drawn.
        """
        n, p = self.n_agents, self.params
        senders, seqs = [], []
        for packet, size_bytes in zip(packets, sizes, strict=True):
            self._check_agent(packet.sender, "packet.sender")
            if isinstance(size_bytes, bool) or not isinstance(size_bytes, (int, np.integer)) or size_bytes < 0:
                raise ValueError(f"size_bytes: expected an integer >= 0, found {size_bytes!r}")
            senders.append(int(packet.sender))
            seqs.append(packet.seq)
        if not math.isfinite(t_send):
            raise ValueError(f"t_send: expected a finite time in s, found {t_send!r}")
        pos = np.asarray(positions, dtype=float)
        if pos.shape != (n, 2):
            raise ValueError(f"positions: expected shape ({n}, 2), found {pos.shape}")
        m = len(senders)
        if not m:
            return []
        if self._bad is not None and len(set(senders)) < m:
            # one link's Gilbert-Elliott chain moved twice in one call: one send after another
            return [e for pk, sz in zip(packets, sizes) for e in self.send_many([pk], [sz], t_send, pos)]
        t_send = float(t_send)
        S = np.array(senders)
        rows = np.arange(m)
        u = self._rng.random((m, n, DRAWS_PER_RECEIVER))
        # the drop reason per (sender, receiver) (index into DROP_REASONS, -1: delivered), the
        # lowest priority first so that the first reason of the chain in the class docstring wins;
        # a rule at its neutral value (dropout 0, no cutoff, all alive, ...) drops nobody and is
        # skipped (a uniform is never < 0)
        reason = np.full((m, n), -1, dtype=np.int8)
        cut = self._bad is not None or p.dropout > 0.0 or self._exact_dist or self._hard < math.inf \
            or not self._all_alive
        if self._bad is not None:
            # Gilbert-Elliott: this packet sees the link's current state, then it moves.
            burst = self._bad[S]
            moved = np.where(burst, u[:, :, 0] >= self._ge_r, u[:, :, 0] < self._ge_p)
            moved[rows, S] = burst[rows, S]
            self._bad[S] = moved
            reason[burst] = _BURST
        elif p.dropout > 0.0:
            reason[u[:, :, 0] < p.dropout] = _LOSS
        dist = None
        if self._exact_dist:
            pl = pos.tolist()
            dist = np.array([[math.hypot(x - sx, y - sy) for x, y in pl] for sx, sy in (pl[s] for s in senders)])
            if p.range_model in ("snr", "logistic"):
                for i, size_bytes in enumerate(sizes):  # one row at a time: the transcendental
                    if p.range_model == "snr":          # functions see the arrays they always saw
                        snr = acoustics.snr_db(dist[i], penalty_db=self._snr_penalty_db, **self._snr_kw)
                        per = acoustics.per_at_snr_db(snr, 8 * size_bytes)
                    else:
                        per = acoustics.logistic_per(dist[i], p.range_m, p.cliff_width_m)
                    reason[i, u[i, :, 1] < per] = _SNR
            reason[dist > self._hard] = _RANGE
        elif self._hard < math.inf:
            reason[self._beyond(pos, S)] = _RANGE
        group = next((g for t0, t1, g in self._windows if t0 <= t_send < t1), None)
        if group is not None:
            reason[group[None, :] != group[S][:, None]] = _PARTITION
            cut = True
        self.tally.sent += m
        if not cut:  # every receiver gets every packet
            self._schedule(self._not_self[S], u, None, sizes, packets, t_send)
            if not self.history:
                return []
            return [ChannelEvent("send", t_send, sender, -1, seq, t_send) for sender, seq in zip(senders, seqs)]
        if not self._all_alive:
            reason[:, ~self._alive] = _DEAD_RECEIVER
            reason[~self._alive[S]] = _DEAD_SENDER
        reason[rows, S] = _SELF
        events: list[ChannelEvent] = []
        if self.history:
            # the drops, row by row in receiver order (np.nonzero is row-major)
            d_row, d_col = np.nonzero(reason >= 0)
            codes = reason[d_row, d_col]
            d_code = codes.tolist()
            ends = np.cumsum(np.bincount(d_row, minlength=m)).tolist()
            d_col = d_col.tolist()
            start = 0
            for i, (sender, seq, end) in enumerate(zip(senders, seqs, ends)):
                events.append(ChannelEvent("send", t_send, sender, -1, seq, t_send))
                if end > start:
                    events.extend([ChannelEvent("drop", t_send, sender, r, seq, t_send, DROP_REASONS[c])
                                   for r, c in zip(d_col[start:end], d_code[start:end])])
                start = end
        else:
            codes = reason[reason >= 0]
        dropped = self.tally.dropped
        for c, count in enumerate(np.bincount(codes, minlength=len(DROP_REASONS)).tolist()):
            if count:
                dropped[DROP_REASONS[c]] += count
        keep = reason == -1
        if keep.any():
            self._schedule(keep, u, dist, sizes, packets, t_send)
        return events

    def deliver(self, t: float) -> tuple[list[Delivery], list[ChannelEvent]]:
        """Release every scheduled copy with t_deliver <= t (s, +1e-9 s rounding slack).

        Returns ``(deliveries, events)``: the deliveries sorted by (t_deliver, sender, seq,
        receiver, copy) (the determinism rule of docs/design.md §3; filter by receiver for
        the inboxes) and one ``"deliver"`` or ``"drop"`` (``"dead_receiver"``) event per
        released copy, in the same order (none without ``history``; ``tally`` counts them
        either way). Draws no random numbers.
        """
        batches, events = self.deliver_batches(t)
        return [d for b in batches for d in b.deliveries()], events

    def deliver_batches(self, t: float) -> tuple[list[DeliveryBatch], list[ChannelEvent]]:
        """``deliver(t)`` with the deliveries grouped by packet: one ``DeliveryBatch`` per run
        of copies sharing (t_deliver, sender, seq), in ``deliver``'s order (the world fills the
        inboxes from them without a ``Delivery`` per copy). Same events, same state change."""
        batches: list[DeliveryBatch] = []
        events: list[ChannelEvent] = []
        pending = self._pending
        if not pending or pending[0][0] > t + TIME_EPS_S:
            return batches, events
        alive = self._alive.tolist()
        all_alive = self._all_alive
        plain = not (self.params.corrupt > 0.0 or self.params.reorder > 0.0)  # no copy is ever flagged
        history = self.history
        tally = self.tally
        ages = tally.ages  # a batch's copies share one age: k copies add k to its entry
        while pending and pending[0][0] <= t + TIME_EPS_S:
            item = heapq.heappop(pending)
            t_del, sender, seq, _, receivers, copies, corrupt, reordered, seeds, packet, t_sent = item
            if pending and pending[0][:3] == item[:3]:
                # copies of another packet with the same (t_deliver, sender, seq) (a sender
                # that reuses a seq): one merged batch, in (receiver, copy, push) order
                rows = self._rows(item)
                while pending and pending[0][:3] == item[:3]:
                    rows += self._rows(heapq.heappop(pending))
                rows.sort(key=_ROW_ORDER)
                receivers, copies, _, corrupt, reordered, seeds = (list(c) for c in zip(*rows))
            self._in_flight -= len(receivers)
            age = t - t_sent
            if copies is None and (plain or not (any(corrupt) or any(reordered))) \
                    and (all_alive or all([alive[r] for r in receivers])):
                # one packet to every receiver, no flags: the common batch (perfect channel, latency)
                batches.append(DeliveryBatch(sender, seq, packet, t_sent, t_del, age, receivers, None, corrupt,
                                             reordered, seeds))
                k = len(receivers)
                tally.delivered += k
                ages[age] = ages.get(age, 0) + k
                if history:
                    events.extend(_deliveries(t, sender, receivers, seq, t_sent, age, t_del))
                continue
            if copies is None:
                copies = [0] * len(receivers)
            kept = DeliveryBatch(sender, seq, packet, t_sent, t_del, age, [], [], [], [], [])
            for r, copy, bad, held, cs in zip(receivers, copies, corrupt, reordered, seeds):
                if not alive[r]:
                    tally.dropped["dead_receiver"] += 1
                    if history:
                        events.append(ChannelEvent("drop", t, sender, r, seq, t_sent, "dead_receiver", age, t_del,
                                                   copy, bad, held))
                    continue
                for col, x in zip((kept.receivers, kept.copies, kept.corrupt, kept.reordered, kept.seeds),
                                  (r, copy, bad, held, cs)):
                    col.append(x)
                if history:
                    events.append(ChannelEvent("deliver", t, sender, r, seq, t_sent, "", age, t_del, copy, bad,
                                               held))
            if kept.receivers:
                batches.append(kept)
                k = len(kept.receivers)
                tally.delivered += k
                ages[age] = ages.get(age, 0) + k
        return batches, events

    # ---- internals ---------------------------------------------------------------
    def _beyond(self, pos: np.ndarray, senders: np.ndarray) -> np.ndarray:
        """(senders, receivers): farther than the hard cutoff. Squared distances against
        range_m^2, and ``math.hypot`` (what the delay and PER use) for the pairs within a
        relative 1e-9 of the boundary, where float rounding could decide."""
        d = pos[None, :, :] - pos[senders][:, None, :]
        d2 = d[:, :, 0] * d[:, :, 0] + d[:, :, 1] * d[:, :, 1]
        h2 = self._hard * self._hard
        out = d2 > h2
        pl = pos.tolist()
        for i, r in zip(*(a.tolist() for a in np.nonzero(np.abs(d2 - h2) <= 1e-9 * h2))):
            (sx, sy), (x, y) = pl[senders[i]], pl[r]
            out[i, r] = math.hypot(x - sx, y - sy) > self._hard
        return out

    def _schedule(self, keep: np.ndarray, u: np.ndarray, dist, sizes, packets, t_send: float) -> None:
        """Schedule the copies of each of ``packets`` (row i) for the receivers ``keep[i]``
        (``u`` the draws, ``dist`` every distance or None when no delay depends on it).

        The delay is accumulated in a fixed order (exact float reproducibility), as in the
        class docstring. The copies go to the heap in batches, one per packet and t_deliver,
        each in (receiver, copy) order: the heap item (t_deliver, sender, seq, counter,
        receivers, copies (None: all 0), corrupt, reordered, corrupt seeds, packet, t_sent) is
        ordered by its first four fields (the counter is unique and grows with every batch,
        packet after packet), so the deliveries come out in (t_deliver, sender, seq, receiver,
        copy) order."""
        p = self.params
        m = len(packets)
        fixed = p.latency_s + (p.preamble_s + np.asarray(sizes, dtype=np.int64) * self._air_per_byte)
        # fixed + dist * 0.0 + 0.0 * u == fixed for every finite distance and draw: without a
        # jitter or a distance term every copy of row i has delay fixed[i] (delay None)
        delay = None
        if dist is not None:
            delay = fixed[:, None] + dist * self._inv_c + p.jitter_s * u[:, :, 2]
        elif p.jitter_s:
            delay = fixed[:, None] + p.jitter_s * u[:, :, 2]
        reordered = None
        if p.reorder > 0.0:
            reordered = u[:, :, 3] < p.reorder
            if reordered.any():
                base = np.broadcast_to(fixed[:, None], u.shape[:2]) if delay is None else delay
                delay = np.where(reordered, base + p.reorder_hold_s * u[:, :, 4], base)
        dup = (u[:, :, 6] < p.duplicate) & keep if p.duplicate > 0.0 else None
        if delay is None:
            lo = (t_send + fixed).tolist()
            t_del = np.broadcast_to((t_send + fixed)[:, None], u.shape[:2])
            simple = [True] * m if dup is None else (~dup.any(axis=1)).tolist()
        else:
            t_del = t_send + delay
            # the rows whose copies are all originals with one t_deliver: one batch each
            lo = np.where(keep, t_del, np.inf).min(axis=1)
            hi = np.where(keep, t_del, -np.inf).max(axis=1)
            simple = (lo == hi) if dup is None else ((lo == hi) & ~dup.any(axis=1))
            simple, lo = simple.tolist(), lo.tolist()
        k_row, k_col = np.nonzero(keep)
        ends = np.cumsum(np.bincount(k_row, minlength=m)).tolist()
        cols = k_col.tolist()
        corrupt = (u[k_row, k_col, 5] < p.corrupt).tolist() if p.corrupt > 0.0 else [False] * len(cols)
        held = reordered[k_row, k_col].tolist() if reordered is not None else [False] * len(cols)
        seeds = (u[k_row, k_col, 9] * 2.0**53).astype(np.int64).tolist()
        start = 0
        for i, (packet, end) in enumerate(zip(packets, ends)):
            if end == start:
                continue
            sl = slice(start, end)
            start = end
            if simple[i]:
                self._push(lo[i], packet.sender, packet.seq, cols[sl], None, corrupt[sl], held[sl], seeds[sl],
                           packet, t_send)
                continue
            ks = np.array(cols[sl])
            ui = u[i, ks]
            t_dup = (t_del[i, ks] + p.duplicate_delay_s * ui[:, 7]).tolist()
            dup_corrupt = (ui[:, 8] < p.corrupt).tolist()
            dup_seeds = (ui[:, 10] * 2.0**53).astype(np.int64).tolist()
            dups = [False] * len(ks) if dup is None else dup[i, ks].tolist()
            groups: dict[float, list[list]] = {}  # t_deliver -> columns, in push order
            for j, (r, td, bad, h, cs, d) in enumerate(zip(cols[sl], t_del[i, ks].tolist(), corrupt[sl], held[sl],
                                                           seeds[sl], dups)):
                g = groups.setdefault(td, [[], [], [], [], []])
                for col, x in zip(g, (r, 0, bad, h, cs)):
                    col.append(x)
                if d:
                    g = groups.setdefault(t_dup[j], [[], [], [], [], []])
                    for col, x in zip(g, (r, 1, dup_corrupt[j], h, dup_seeds[j])):
                        col.append(x)
            for td, (rs, copies, bad, h, cs) in groups.items():
                self._push(td, packet.sender, packet.seq, rs, copies, bad, h, cs, packet, t_send)

    def _push(self, t_del, sender, seq, receivers, copies, corrupt, reordered, seeds, packet, t_sent) -> None:
        self._counter += 1
        self._in_flight += len(receivers)
        heapq.heappush(self._pending, (t_del, sender, seq, self._counter, receivers, copies, corrupt, reordered,
                                       seeds, packet, t_sent))

    @staticmethod
    def _rows(item: tuple) -> list[tuple]:
        """A batch as (receiver, copy, counter, corrupt, reordered, seed) rows."""
        _, _, _, counter, receivers, copies, corrupt, reordered, seeds, _, _ = item
        copies = [0] * len(receivers) if copies is None else copies
        return [(r, c, counter, b, h, s) for r, c, b, h, s in zip(receivers, copies, corrupt, reordered, seeds)]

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
