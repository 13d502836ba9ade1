"""The channel's history (docs/channel.md "Fault testing"): its events, their tally and the
deliveries ``AcousticChannel.deliver`` hands out (the Jepsen-style check of a history is the tests'
oracle, tests/faults/history_check.py). An event is a named tuple, made once per receiver copy (why:
``deliveries_of``) and stored by the recorder as the row it already is (world/truth/recording.py).
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

TIME_EPS_S = 1e-9


class ChannelEvent(NamedTuple):
    """One entry of the channel's history (Jepsen style: every send, delivery and drop).

    ``kind``: ``"send"`` (one per packet, ``receiver = -1``), ``"deliver"`` (one per copy
    handed to a receiver) or ``"drop"`` (one per lost receiver copy, with ``reason`` in
    ``faults.channel.DROP_REASONS``). ``t`` is the simulated time of the event in s (the send time, or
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
    ``faults.channel.DROP_REASONS``), and the delivered copies' ages as ``ages`` {age in s: copies}. The
    channel adds a batch at once: a packet's copies released by one ``deliver(t)`` share one
    age ``t - t_sent``, so k of them add k to one entry. ``age_mean`` and ``age_max`` follow
    exactly from ``ages``."""

    sent: int = 0
    delivered: int = 0
    dropped: dict[str, int] = field(default_factory=dict)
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


def deliveries_of(t: float, sender: int, receivers: list[int], seq: int, t_sent: float, age: float,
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
