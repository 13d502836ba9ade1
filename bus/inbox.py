"""The inbox (bus/SCHEMA.md, "The inbox": the records, their checks in order, the decoded form):
the one declaration of its record, its codec, and ``Inbox``, the typed value the decoder hands the
agent and the world hands its engines.

``Layout`` declares a record from a struct's field table (``bus.fields.STRUCTS``): its numpy
``dtype``, ``struct`` ``format``, the first ``word`` of each attribute (what the agent's neighbour
table reads by name) and its table in bus/SCHEMA.md (``markdown``). ``PACKET_RECORD`` is an inbox
row, ``STATE_RECORD`` a relayed entry (led by ``of``, its row's index). Every value gets its field's
checker (``bus.fields``) at the boundary: ``Layout.check`` on decoded words, ``Inbox.of`` on the rows
it packs, as the encoder does; an ``Inbox`` holds only checked records, so the encoder writes its
bytes as they are.
"""

from __future__ import annotations

import itertools
import math
import operator
import struct
import typing
from typing import Any, Callable

import numpy as np

from bus.fields import (ELEM, FMAX, MISSING, STRUCTS, Bad, CHECKERS, SchemaError, Struct, array, bounds, describe_value,
                        each, vec2)
from bus.messages import ROWS, InboxPacket, StateRow

__all__ = ["Layout", "PACKET_RECORD", "STATE_RECORD", "Inbox", "MAX_RECORDS"]

MAX_RECORDS = 256  # records of one inbox, and relayed entries of one row (bus/SCHEMA.md, "The inbox")
_CODE = {"int": "q", "float": "d", "vec2": "dd"}
_TUPLE, _TWO, _FLOAT, _INT = {tuple}, {2}, {float}, {int}


class Layout:
    """The record of struct ``s`` (module docstring); ``of``: led by the int64 row index.

    ``columns``: (key, attr, kind, first word, lo, hi, check) per scalar field; ``sub``: the
    struct's one list field of a row struct (a packet's ``rl``) or None; ``words`` and
    ``size`` (bytes) of a record; ``row``: the named tuple of the struct's fields
    (``bus.messages.ROWS``)."""

    def __init__(self, s: Struct, of: bool = False):
        self.name = s.name
        self.row = next(r for r, name in ROWS.items() if name == s.name)
        self._get = operator.attrgetter(*self.row._fields)
        self.of = of
        self.columns: list[tuple] = []
        self.sub = None
        word = 1 if of else 0
        for f in s.fields:
            if f.kind == "list":
                if self.sub is not None or f.sub not in ROWS.values():
                    raise TypeError(f"{s.name}.{f.key}: records hold one list field of a row struct")
                self.sub = f
            elif f.kind in _CODE:
                lo, hi = (f.lo, f.hi) if f.kind == "int" else bounds(f)[1:] if f.kind == "float" else (-FMAX, FMAX)
                self.columns.append((f.key, f.attr, f.kind, word, lo, hi, ELEM if f.kind == "vec2" else CHECKERS[f.kind](f)))
                word += 2 if f.kind == "vec2" else 1
            else:
                raise TypeError(f"{s.name}.{f.key}: a {f.kind} field cannot travel in records")
        self.words, self.size = word, 8 * word
        self.format = ("q" if of else "") + "".join(_CODE[c[2]] for c in self.columns)  # without the "<"
        self.word = {c[1]: c[3] for c in self.columns}
        self.dtype = np.dtype(([("of", "<i8")] if of else []) + [
            (key, "<i8") if kind == "int" else (key, "<f8", (2,)) if kind == "vec2" else (key, "<f8")
            for key, _, kind, *_ in self.columns])
        ints, floats = [], []
        for _, _, kind, first, lo, hi, _ in self.columns:
            for w in range(first, first + (2 if kind == "vec2" else 1)):
                (ints if kind == "int" else floats).append((w, lo, hi))
        self._ints, self._floats = (_words(c) for c in (ints, floats))
        self._packers: dict[int, struct.Struct] = {}

    def packer(self, n: int) -> struct.Struct:
        """The ``struct`` of n records."""
        p = self._packers.get(n)
        if p is None:
            p = self._packers[n] = struct.Struct("<" + self.format * n)
        return p

    def markdown(self) -> str:
        """The table of the record's words in bus/SCHEMA.md (``<!-- layout:inbox -->``)."""
        lines = ["| word | byte offset | key | type |", "|---|---|---|---|"]
        for key, _, kind, first, *_ in self.columns:
            words = [first, first + 1] if kind == "vec2" else [first]
            typ = "float64 x, y" if kind == "vec2" else "int64" if kind == "int" else "float64"
            lines.append(f"| {', '.join(map(str, words))} | {', '.join(str(8 * w) for w in words)} | {key} | {typ} |")
        return "\n".join(lines)

    # -- the one check of decoded words ---------------------------------------------------------

    def check(self, n: int, a: np.ndarray) -> None:
        """Raise ``Bad`` naming the first bad value of the n records ``a`` (int64 words), if any:
        field by field in the record's order (a vec2's x of every record, then its y), record
        by record (bus/SCHEMA.md §4). Every word is compared with its field's bounds at once
        (NaN fails; +-inf fails the finite bound); where a comparison fails, the field's
        checker runs on that field's values and raises its error."""
        m = a.reshape(n, self.words)
        ok = True
        for view, (cols, lo, hi) in ((m.view("<f8"), self._floats), (m, self._ints)):
            if cols is not None:
                v = view[:, cols]
                ok = ok and bool(((v >= lo) & (v <= hi)).all())
        if ok:
            return
        f = a.view("<f8")
        for key, _, kind, first, _lo, _hi, check in self.columns:
            for axis in (0, 1) if kind == "vec2" else (None,):
                vals = (a if kind == "int" else f)[first + (axis or 0)::self.words].tolist()
                culprit(vals, key, check, axis)

    def rows(self, n: int, data: bytes, *extra: Any) -> list:
        """The n records as ``self.row`` tuples (without ``of``; a vec2 as an (x, y) tuple), ``extra``
        columns appended; unchecked: the caller checked them."""
        words, w = self.packer(n).unpack(data), self.words
        cols = [list(zip(words[first::w], words[first + 1::w])) if kind == "vec2" else words[first::w]
                for _, _, kind, first, *_ in self.columns]
        return list(map(tuple.__new__, itertools.repeat(self.row, n), zip(*cols, *extra)))

    # -- packing checked rows -------------------------------------------------------------------

    def as_row(self, r: Any, i: int) -> tuple:
        """``r`` (a row, a dataclass or any object with the row's fields) as a ``self.row``."""
        if type(r) is self.row:
            return r
        try:
            return tuple.__new__(self.row, self._get(r))
        except AttributeError:
            raise Bad(f"expected a {self.row.__name__} (or an object with its fields), found "
                      f"{describe_value(r)}", f"[{i}]") from None

    def pack(self, rows: typing.Sequence, of: list[int] | None = None) -> bytes:
        """The checked records of ``rows`` (``self.row`` tuples; ``of``: each one's row index):
        per field, values taken by type as the checkers take them (a value that is not already a
        float, or an int in an int field, goes through the checker), then ``sum`` (finite),
        ``min`` and ``max`` against the bounds; a field that fails goes value by value through
        its checker, which names the first bad value (``[3].ts``)."""
        n = len(rows)
        cols = list(zip(*rows)) if n else [()] * len(self.columns)
        words = [of] if self.of else []
        for (key, _, kind, _, lo, hi, check), col in zip(self.columns, cols):
            if kind == "vec2":
                axes = list(zip(*col)) if set(map(type, col)) == _TUPLE and set(map(len, col)) == _TWO else None
                if axes is None or not set(map(type, axes[0])) | set(map(type, axes[1])) <= _FLOAT:
                    axes = list(zip(*each(vec2, col, key))) if col else [(), ()]  # each through the checker
                for axis, vals in enumerate(axes):
                    if not _in_range(vals, kind, lo, hi):
                        culprit(vals, key, check, axis)
                    words.append(vals)
                continue
            vals = col if set(map(type, col)) <= (_INT if kind == "int" else _FLOAT) else each(check, col, key)
            if not _in_range(vals, kind, lo, hi):
                culprit(vals, key, check)
            words.append(vals)
        return self.packer(n).pack(*itertools.chain.from_iterable(zip(*words)))


def _words(cols: list[tuple[int, Any, Any]]) -> tuple[Any, np.ndarray, np.ndarray]:
    """(the words, a slice where contiguous (a view) or an index array, their lows, highs)."""
    if not cols:
        return None, None, None
    ws = [w for w, _, _ in cols]
    sel = slice(ws[0], ws[-1] + 1) if ws == list(range(ws[0], ws[-1] + 1)) else np.array(ws)
    dt = np.int64 if type(cols[0][1]) is int else np.float64
    return sel, np.array([lo for _, lo, _ in cols], dt), np.array([hi for _, _, hi in cols], dt)


def _in_range(vals: Any, kind: str, lo: Any, hi: Any) -> bool:
    """Every value within [lo, hi] (floats: and finite, +inf only where hi is)."""
    if not vals:
        return True
    if kind != "int" and hi != math.inf and not math.isfinite(sum(vals)):
        return False
    return lo <= min(vals) and max(vals) <= hi


def culprit(vals: Any, key: str, check: Callable[[Any], Any], axis: int | None = None) -> None:
    """Raise the field checker's error for the first bad value of a column, if any."""
    for i, v in enumerate(vals):
        try:
            check(v)
        except Bad as e:
            if axis is not None:
                e.at(f"[{axis}]")
            raise e.at(f".{key}").at(f"[{i}]") from None


PACKET_RECORD = Layout(STRUCTS["packet"])
STATE_RECORD = Layout(STRUCTS["state"], of=True)
_RL = PACKET_RECORD.sub.key  # "rl"


class Inbox(typing.Sequence):
    """Checked inbox records (bus/SCHEMA.md, "The inbox", the decoded form): ``data`` the n records
    of ``PACKET_RECORD`` (bytes), ``words`` the same memory as a read-only int64 vector, ``array``
    as a structured array, ``relay`` each row's relayed entries (tuples of ``StateRow``) or None;
    and the row API of the tuple of ``InboxPacket`` it stands for, the rows made on first use.

    Made by the decoder (``bus.schema.decode``), by ``Inbox.of`` (rows or ``Packet`` objects,
    checked as the encoder checks) and by ``Inbox.join`` (the concatenation of inboxes: the world
    makes each sent packet's record once, ``each``, and joins a receiver's)."""

    __slots__ = ("data", "words", "relay", "_n", "_rows")

    def __init__(self, data: bytes, n: int, relay: list | None = None):
        self.data, self._n, self.relay, self._rows = data, n, relay, None
        self.words = np.frombuffer(data, "<i8")

    @classmethod
    def of(cls, packets: typing.Sequence) -> Inbox:
        """The inbox of ``packets`` (``InboxPacket`` rows, ``Packet`` objects, or objects with
        their fields), checked; ``SchemaError`` at ``inbox[i]...`` for a bad value."""
        if type(packets) is Inbox:
            return packets
        try:
            return _of(packets)
        except Bad as e:
            raise SchemaError("inbox" + "".join(reversed(e.parts)), e.what) from None

    @classmethod
    def join(cls, parts: typing.Sequence[Inbox]) -> Inbox:
        """The inboxes ``parts`` one after the other."""
        if len(parts) == 1:
            return parts[0]
        relay = None
        if any(p.relay for p in parts):
            relay = [rl for p in parts for rl in (p.relay or itertools.repeat((), p._n))]
        return cls(b"".join([p.data for p in parts]), sum([p._n for p in parts]), relay)

    def each(self) -> list[Inbox]:
        """One inbox per record (the same bytes)."""
        size = PACKET_RECORD.size
        return [Inbox(self.data[i * size:(i + 1) * size], 1, None if self.relay is None or not self.relay[i]
                      else [self.relay[i]]) for i in range(self._n)]

    @property
    def array(self) -> np.ndarray:
        return self.words.view(PACKET_RECORD.dtype)

    def rows(self) -> tuple:
        if self._rows is None:
            rl = self.relay if self.relay is not None else itertools.repeat((), self._n)
            self._rows = tuple(PACKET_RECORD.rows(self._n, self.data, rl))
        return self._rows

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: Any) -> Any:
        return self.rows()[i]

    def __iter__(self):
        return iter(self.rows())

    def __eq__(self, other: Any) -> bool:
        if type(other) is Inbox:
            other = other.rows()
        if type(other) is tuple or type(other) is list:
            return self.rows() == tuple(other)
        return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return f"Inbox({self.rows()!r})"


_EMPTY = Inbox(b"", 0)


def _of(x: Any) -> Inbox:
    """``Inbox.of`` raising ``Bad``: the rows checked and packed, their relays as ``StateRow``."""
    if not array(x, MAX_RECORDS):
        return _EMPTY
    rows = x if set(map(type, x)) <= {InboxPacket} else [PACKET_RECORD.as_row(r, i) for i, r in enumerate(x)]
    inbox = Inbox(PACKET_RECORD.pack(rows), len(rows))
    rls = [r[-1] for r in rows]
    if any(rls) or not set(map(type, rls)) <= {tuple}:
        relay = [tuple(_relay_items(rl, i)) for i, rl in enumerate(rls)]
        if any(relay):
            _pack_relay(relay)  # their checks
            inbox.relay = relay
    return inbox


def _relay_items(rl: Any, i: int) -> list:
    try:
        rl = array(rl, MAX_RECORDS)
        return [st if type(st) is StateRow else STATE_RECORD.as_row(st, j) for j, st in enumerate(rl)]
    except Bad as e:
        raise e.at(f"[{i}].{_RL}") from None


def _pack_relay(relay: list) -> dict:
    """The ``rl`` map of each row's relayed entries (``STATE_RECORD``, led by the row index)."""
    items = [st for rl in relay for st in rl]
    of = [i for i, rl in enumerate(relay) for _ in rl]
    try:
        return {"n": len(items), "rows": STATE_RECORD.pack(items, of)}
    except Bad as e:
        raise _item_error(e, of) from None


def _item_error(e: Bad, of: typing.Sequence[int]) -> Bad:
    """Error ``e`` of relayed entry j of all rows (path ``[j]...``), renamed by its row and its
    place in that row's relay (``[i].rl[k]``, as in a map of fields); ``of``: each entry's row."""
    head, _, tail = e.parts[-1][1:].partition("]")
    j = int(head)
    e.parts[-1] = f"[{j - of.index(of[j])}]{tail}"
    return e.at(f".{_RL}").at(f"[{of[j]}]")


# --- the codec of the records map -----------------------------------------------------------------


def _records(m: Any, layout: Layout, n_max: int) -> tuple[int, bytes]:
    """(n, the bin of the n records) of a records map of at most ``n_max`` records, its
    structure checked."""
    if type(m) is not dict:
        raise Bad(f"expected map, found {describe_value(m)}")
    n = m.get("n", MISSING)
    if n is MISSING:
        raise Bad("missing required field", ".n")
    if type(n) is not int or n < 0:
        raise Bad(f"expected int >= 0, found {describe_value(n)}", ".n")
    if n > n_max:
        raise Bad(f"expected at most {n_max} items, found {n}")
    x = m.get("rows", MISSING)
    if x is MISSING:
        raise Bad("missing required field", ".rows")
    if type(x) is not bytes:
        raise Bad(f"expected bin, found {describe_value(x)}", ".rows")
    if len(x) != layout.size * n:
        raise Bad(f"expected bin of {layout.size * n} bytes ({n} records of {layout.size} bytes), "
                  f"found bin of {len(x)} bytes", ".rows")
    return n, x


def decode(m: Any) -> Inbox | tuple:
    """The records map ``m`` of ``obs.inbox`` as an ``Inbox`` (``()`` when empty), checked:
    its structure, its records' values (``Layout.check``), then ``rl``."""
    n, x = _records(m, PACKET_RECORD, MAX_RECORDS)
    if n:
        PACKET_RECORD.check(n, np.frombuffer(x, "<i8"))
    relay = _decode_relay(m[_RL], n) if _RL in m else None
    return Inbox(x, n, relay) if n else ()


def _decode_relay(x: Any, n: int) -> list | None:
    """Each of the n rows' relayed entries (tuples of ``StateRow``) of an ``rl`` map, or None
    when no row relays."""
    try:  # each of the n rows holds at most MAX_RECORDS entries
        k, data = _records(x, STATE_RECORD, n * MAX_RECORDS)
        words = np.frombuffer(data, "<i8")
        of = words[0::STATE_RECORD.words].tolist()
    except Bad as e:
        raise e.at(f".{_RL}") from None
    for j, i in enumerate(of):
        if not (0 <= i < n and (j == 0 or i >= of[j - 1])):
            raise Bad(f"expected nondecreasing row indices in 0 .. {n - 1}, found {i}", f".{_RL}[{j}].of")
    spans, j = [], 0
    for i, group in itertools.groupby(of):
        c = len(list(group))
        if c > MAX_RECORDS:
            raise Bad(f"expected at most {MAX_RECORDS} items, found {c}", f"[{i}].{_RL}")
        spans.append((i, j, j + c))
        j += c
    if not k:
        return None
    try:
        STATE_RECORD.check(k, words)
    except Bad as e:
        raise _item_error(e, of) from None
    rows = STATE_RECORD.rows(k, data)
    out = [()] * n
    for i, a, b in spans:
        out[i] = tuple(rows[a:b])
    return out


def encode(x: Any) -> dict:
    """The records map of ``x`` (an ``Inbox``, or rows ``Inbox.of`` takes)."""
    inbox = x if type(x) is Inbox else _of(x)
    out: dict[str, Any] = {"n": inbox._n, "rows": inbox.data}
    if inbox.relay is not None:
        out[_RL] = _pack_relay(inbox.relay)
    return out
