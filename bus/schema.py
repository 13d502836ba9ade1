"""Wire schema: ``bus.messages`` values <-> msgpack bytes, with strict validation.

One declaration drives everything: the dataclasses of ``bus.messages`` (each field's
``wire`` metadata and type annotation) become ``STRUCTS`` (the field tables), from which
this module builds one checker per field, one decoder and one encoder per struct, and the
tables of ``bus/SCHEMA.md`` (``python -m bus.schema --update bus/SCHEMA.md``). Adding a
message type touches ``bus/messages.py`` (its dataclass and its ``MESSAGES`` entry) and
``bus/keys.py`` (its key); nothing here.

The rules (``bus/SCHEMA.md`` §3-4): ``decode`` raises :class:`SchemaError` and nothing
else, whatever the bytes, worded ``"<path>: expected X, found Y"`` with the path naming the
field (``obs.inbox[2].pos[0]``); unknown keys are ignored, missing required ones are not;
a bool is not an int, nor an integral float; float fields take float64, float32 and ints
up to 2^53; floats are finite unless a field allows +inf (``diag.h``). ``encode`` applies
the same checks to what it writes (numpy scalars and arrays converted first).

msgspec 0.22 was measured as the alternative (``python bench/codec.py --msgspec``, CPU us
per tick ``obs``: 2.0 into its own Structs, 14.5 with the conversion into these dataclasses,
21 here): it cannot rename dataclass fields (a second declaration and a conversion), it
accepts ints beyond 2^53 in float fields, its errors lack the found value, and it does
not check what it encodes, so these checkers would stay beside it for errors and encode.
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
import math
import numbers
import operator
import re
import struct
import sys
import types
import typing
import zlib
from dataclasses import dataclass
from typing import Any, Callable

import msgpack
import numpy as np

from bus.messages import MAX_ID, MESSAGES, NESTED, ROWS, RUN_ID_PATTERN, Message, as_row

__all__ = ["SchemaError", "Inbox", "inbox_columns", "PACKET_DTYPE", "encode", "encode_many", "decode", "encode_frame", "decode_frame", "FRAME_CRC_BYTES", "MESSAGES",
           "MAX_STATE_BYTES",
           "STRUCTS", "MAX_ID", "MAX_MESSAGE_BYTES", "RUN_ID_PATTERN", "describe", "markdown_tables"]

MAX_MESSAGE_BYTES = 64 * 1024
#: bytes of one ``state`` map at most (the largest id and seq, float64 everywhere, ``um`` set):
#: an entry of ``packet.rl`` costs at most this much (tests/bus/test_schema.py measures it)
MAX_STATE_BYTES = 150
MAX_INT64 = 2**63 - 1
MAX_TREE_DEPTH = 16
MAX_TREE_NODES = 4096
MAX_TREE_KEY = 128
MAX_TREE_STR = 4096
FRAME_CRC_BYTES = 4
_BIG = float(2**53)
_FMAX = sys.float_info.max


class SchemaError(ValueError):
    """A message that does not follow ``bus/SCHEMA.md``. ``str(err)`` is
    ``"<field path>: <expected ..., found ...>"``; ``err.path`` is the field path."""

    def __init__(self, path: str, what: str):
        super().__init__(f"{path}: {what}")
        self.path = path
        self.what = what


class _Bad(Exception):
    """Internal: a check failed; ``parts`` collects the path innermost-first."""

    def __init__(self, what: str, *parts: str):
        self.what = what
        self.parts = list(parts)

    def at(self, part: str) -> _Bad:  # the path one level up
        self.parts.append(part)
        return self


def _describe(x: Any) -> str:
    """A short, safe rendering of a found value for error messages."""
    t = type(x)
    if x is None:
        return "nil"
    if t is bool:
        return f"bool {x}"
    if t is int:
        return f"int {x}" if abs(x) < 10**30 else f"int {str(x)[:12]}... ({x.bit_length()} bits)"
    if t is float:
        return f"float {x!r}"
    if t is str:
        return f"str {x!r}" if len(x) <= 40 else f"str {x[:40]!r}... ({len(x)} chars)"
    if t is bytes:
        return f"bin of {len(x)} bytes"
    if t is tuple or t is list:
        return f"array of {len(x)} item{'' if len(x) == 1 else 's'}"
    if t is dict:
        return f"map of {len(x)} entr{'y' if len(x) == 1 else 'ies'}"
    return f"ext type {x.code}" if t is msgpack.ExtType else "timestamp ext" if t is msgpack.Timestamp else t.__name__


def _num(x: float) -> str:
    if x == MAX_INT64:
        return "2^63-1"
    return str(int(x)) if float(x).is_integer() else repr(x)


# --- the field tables, derived from bus.messages --------------------------------------------


@dataclass(frozen=True)
class Field:
    """One field of a struct: wire ``key``, dataclass attribute ``attr``, ``kind`` (one of
    int, float, vec2, str, bool, struct, list, optional, tree, records, from the annotation), the
    checks declared with ``bus.messages.wire`` and the defaults of each kind below."""

    key: str
    attr: str
    kind: str
    unit: str = ""
    doc: str = ""
    required: bool = True
    default: Callable[[], Any] | None = None  # makes the default of an optional field
    lo: float | None = None  # int: default 0
    lo_open: bool = False
    hi: float | None = None  # int: default 2^63-1
    inf_ok: bool = False  # float: +inf allowed
    sub: str | None = None  # struct name for struct / list / optional
    max_items: int = 256  # list
    max_len: int = 4096  # str: max characters
    min_len: int = 0  # str
    pattern: str | None = None  # str: full-match regex
    omit_default: bool = False  # the encoder leaves the field out when it holds its default

    def msgpack_type(self) -> str:
        return {"int": "int", "float": "float64", "vec2": "array[2] of float64", "str": "str", "bool": "bool",
                "struct": f"map `{self.sub}`", "optional": f"map `{self.sub}` or nil",
                "list": f"array of map `{self.sub}`", "tree": "map (config tree)",
                "records": f"map of records of `{self.sub}` (bus/SCHEMA.md, \"The inbox\")"}[self.kind]

    def range_text(self) -> str:
        if self.kind == "float":
            parts = [] if self.lo is None else [f"{'>' if self.lo_open else '>='} {_num(self.lo)}"]
            parts += [] if self.hi is None else [f"<= {_num(self.hi)}"]
            return ", ".join(parts + ["finite or +inf" if self.inf_ok else "finite"])
        if self.kind == "str":
            return f"`{self.pattern}`" if self.pattern else f"{self.min_len}..{self.max_len} chars"
        return {"int": f"{_num(self.lo or 0)} .. {_num(self.hi or 0)}", "vec2": "finite",
                "list": f"<= {self.max_items} items", "records": f"<= {self.max_items} records",
                "tree": f"depth <= {MAX_TREE_DEPTH}, <= {MAX_TREE_NODES} values"}.get(self.kind, "-")


@dataclass(frozen=True)
class Struct:
    name: str
    cls: type
    fields: tuple[Field, ...]


_SCALARS = {int: "int", float: "float", str: "str", bool: "bool", dict: "tree"}


def _kind(tp: Any, names: dict[type, str]) -> tuple[str, str | None]:
    """(kind, nested struct name) of a field annotation."""
    if tp in _SCALARS:
        return _SCALARS[tp], None
    if tp in names:
        return "struct", names[tp]
    if tp == tuple[float, float]:
        return "vec2", None
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple and args[1:] == (Ellipsis,) and args[0] in names:
        return "list", names[args[0]]
    if typing.get_origin(tp) is tuple and args[1:] == (Ellipsis,) and args[0] in ROWS:
        return "records", ROWS[args[0]]
    if len(args) == 2 and args[1] is type(None) and args[0] in names:
        return "optional", names[args[0]]
    raise TypeError(f"wire type: expected int, float, str, bool, dict, Vec2, a message struct, "
                    f"tuple[struct, ...], tuple[row, ...] (bus.messages.ROWS) or struct | None, found {tp!r}")


def _structs() -> dict[str, Struct]:
    names = {m.cls: name for name, m in MESSAGES.items()} | {cls: name for name, cls in NESTED.items()}
    out = {}
    for cls, name in names.items():
        hints = typing.get_type_hints(cls)
        fields = []
        for df in dataclasses.fields(cls):
            meta = dict(df.metadata)
            kind, sub = _kind(hints[df.name], names)
            if kind == "int":
                meta = {"lo": 0, "hi": MAX_INT64, **meta}
            default = None if df.default is dataclasses.MISSING else lambda d=df.default: d
            default = default if df.default_factory is dataclasses.MISSING else df.default_factory
            fields.append(Field(meta.pop("key", df.name), df.name, kind, sub=sub, required=default is None,
                                default=default, **meta))
        out[name] = Struct(name, cls, tuple(fields))
    return out


#: struct name -> field table: the messages (``MESSAGES``) and the nested structs.
STRUCTS: dict[str, Struct] = _structs()
_TYPE_LIST = ", ".join(sorted(MESSAGES))


# --- checkers: one per field, applied to what is decoded and to what is encoded --------------


def _float_checker(f: Field) -> Callable[[Any], float]:
    lo = -_FMAX if f.lo is None else float(f.lo)
    lo = math.nextafter(lo, math.inf) if f.lo_open else lo  # x > lo is x >= the next float
    hi = (math.inf if f.inf_ok else _FMAX) if f.hi is None else float(f.hi)
    fin = "a finite or +inf float" if f.inf_ok else "a finite float"

    def check(x: Any) -> float:
        if type(x) is float and lo <= x <= hi:  # NaN fails
            return x
        if type(x) is int and not -_BIG <= x <= _BIG:
            raise _Bad(f"expected a float, found {_describe(x)} (beyond 2^53)")
        if type(x) is bool or not isinstance(x, numbers.Real):  # ints and numpy scalars are converted
            raise _Bad(f"expected float64, found {_describe(x)}")
        x = float(x)
        if not math.isfinite(x) and not (f.inf_ok and x == math.inf):
            raise _Bad(f"expected {fin}, found {x!r}")
        if not lo <= x:
            raise _Bad(f"expected {'>' if f.lo_open else '>='} {_num(f.lo)}, found {x!r}")
        if not x <= hi:
            raise _Bad(f"expected <= {_num(hi)}, found {x!r}")
        return x

    return check


_elem = _float_checker(Field("", "", "float"))


def _vec2(x: Any) -> tuple[float, float]:
    t = type(x)
    if t is tuple and len(x) == 2:
        a, b = x
        if type(a) is float and type(b) is float and -_FMAX <= a <= _FMAX and -_FMAX <= b <= _FMAX:
            return x
    elif t is not list and t is not tuple and hasattr(x, "tolist"):  # a numpy array, when encoding
        x = tuple(x.tolist())
    elif t is not list:
        raise _Bad(f"expected array of 2 floats, found {_describe(x)}")
    if len(x) != 2:
        raise _Bad(f"expected array of 2 floats, found array of {len(x)} items")
    return tuple(_each(_elem, x))


def _each(check: Callable[[Any], Any], items: Any) -> list:
    """``[check(x) for x in items]``, naming the index of the item that fails."""
    out = []
    for i, x in enumerate(items):
        try:
            out.append(check(x))
        except _Bad as e:
            raise e.at(f"[{i}]") from None
    return out


def _int_checker(f: Field) -> Callable[[Any], int]:
    lo, hi = int(f.lo), int(f.hi)

    def check(x: Any) -> int:
        if type(x) is int and lo <= x <= hi:
            return x
        if type(x) is not bool and isinstance(x, numbers.Integral):  # numpy ints, when encoding
            x = int(x)
        if type(x) is not int:
            raise _Bad(f"expected int, found {_describe(x)}")
        if not lo <= x <= hi:
            raise _Bad(f"expected int in {_num(lo)} .. {_num(hi)}, found {_describe(x)[4:]}")
        return x

    return check


def _str_checker(f: Field) -> Callable[[Any], str]:
    full = re.compile(f.pattern).fullmatch if f.pattern else None
    lo, hi = (1, 256) if full else (f.min_len, f.max_len)
    exp = f"str matching {f.pattern}" if full else f"str of {lo}..{hi} chars"

    def check(x: Any) -> str:
        if type(x) is not str:
            raise _Bad(f"expected str, found {_describe(x)}")
        if not lo <= len(x) <= hi or (full is not None and full(x) is None):
            raise _Bad(f"expected {exp}, found {_describe(x)}")
        return x

    return check


def _bool(x: Any) -> bool:
    if type(x) is not bool:
        raise _Bad(f"expected bool, found {_describe(x)}")
    return x


def _tree(x: Any) -> dict:
    """A config tree (``bus/SCHEMA.md`` §3, Limits), as fresh dicts and lists."""
    if type(x) is not dict:
        raise _Bad(f"expected map, found {_describe(x)}")
    budget = [MAX_TREE_NODES]

    def value(x: Any, depth: int) -> Any:
        budget[0] -= 1
        if budget[0] < 0:
            raise _Bad(f"expected at most {MAX_TREE_NODES} values in the config tree, found more")
        t = type(x)
        if t is str and len(x) > MAX_TREE_STR:
            raise _Bad(f"expected str of at most {MAX_TREE_STR} chars, found {len(x)} chars")
        if t is int and not -(2**63) <= x <= MAX_INT64:
            raise _Bad(f"expected int64, found {_describe(x)}")
        if t is float and x != x:
            raise _Bad("expected a float that is not NaN, found nan")
        if t in (str, int, float, bool):
            return x
        if t is not dict and t is not tuple and t is not list:
            raise _Bad(f"expected str, int, float, bool, array or map, found {_describe(x)}")
        if depth >= MAX_TREE_DEPTH:
            raise _Bad(f"expected nesting depth <= {MAX_TREE_DEPTH}, found deeper")
        return table(x, depth + 1) if t is dict else _each(lambda v: value(v, depth + 1), x)

    def table(m: dict, depth: int) -> dict:
        out = {}
        for k, v in m.items():
            if type(k) is not str:
                raise _Bad(f"expected str keys, found key {_describe(k)}")
            if not 0 < len(k) <= MAX_TREE_KEY:
                raise _Bad(f"expected keys of 1..{MAX_TREE_KEY} chars, found key {_describe(k)}")
            try:
                out[k] = value(v, depth)
            except _Bad as e:
                raise e.at(f".{k}" if _SIMPLE_KEY(k) else f"[{k!r}]") from None
        return out

    return table(x, 1)


_SIMPLE_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*").fullmatch


#: kind -> the check of a scalar, vector or tree field of that kind (same value on the wire)
_CHECKERS: dict[str, Callable[[Field], Callable[[Any], Any]]] = {
    "int": _int_checker, "float": _float_checker, "str": _str_checker,
    "vec2": lambda f: _vec2, "bool": lambda f: _bool, "tree": lambda f: _tree}


# --- one decoder and one encoder per struct ----------------------------------------------------

_MISSING = object()
_DECODERS: dict[str, Callable[[Any], Any]] = {}
_ENCODERS: dict[str, Callable[[Any], dict]] = {}


def _nested(f: Field, codecs: dict[str, Callable[[Any], Any]]) -> Callable[[Any], Any]:
    """The decoder (``codecs`` = ``_DECODERS``) or encoder (``_ENCODERS``) of a struct,
    optional or list field; structs may refer to structs defined after them."""
    name, n_max = f.sub, f.max_items
    if f.kind == "records":
        codec = _Records(STRUCTS[name], n_max)
        return codec.decode if codecs is _DECODERS else codec.encode
    if f.kind == "struct":
        return lambda x: codecs[name](x)
    if f.kind == "optional":
        return lambda x: None if x is None else codecs[name](x)

    def items(x: Any) -> tuple:
        if type(x) is not tuple and type(x) is not list:
            raise _Bad(f"expected array, found {_describe(x)}")
        if len(x) > n_max:
            raise _Bad(f"expected at most {n_max} items, found {len(x)}")
        return tuple(_each(codecs[name], x))

    return items


_LAST = operator.itemgetter(-1)
_SCALAR_MAX = 8  # Records.decode checks at most this many records value by value (_columns), more by _array
_MEMO_MAX = 8192  # rows whose records _Records.columns keeps (a few ticks of a swarm of 100 under faults)
_TUPLE, _TWO, _FLOAT, _INT = {tuple}, {2}, {float}, {int}


class _Records:
    """The codec of a ``records`` field (``obs.inbox``; bus/SCHEMA.md, "The inbox"): rows of
    struct ``s`` (``bus.messages.ROWS``: named tuples of its fields) as one map, ``n`` the row
    count and ``rows`` one bin of n fixed-size records, each the struct's scalar fields in
    table order as little-endian 8-byte words (int: int64, float: float64, vec2: two float64,
    x then y): a numpy structured array, or ``struct`` format ``self.record`` n times. A list
    field of ``s`` (a packet's ``rl``) becomes a nested map of the same form for the items of
    all rows together, each record led by ``of``, the int64 index of the row that holds it
    (nondecreasing).

    Every value gets its field's checks, in C-level passes. Decoding: one ``sum`` over all
    the unpacked words (NaN and inf make it non-finite; ints are finite), then per field
    (a slice of the words) ``min`` / ``max`` against the bounds it has beyond finite.
    Encoding: per field ``sum``, ``min`` and ``max`` (``_in_range``), after its values were
    taken by type as the checkers take them (a value that is not already a float, or an int
    in an int field, goes through the checker). A field that fails its passes goes value by
    value through its checker, which names the first bad value as in a map of fields
    (``obs.inbox[3].ts``) with its own words (or finds none: a sum that overflowed)."""

    def __init__(self, s: Struct, n_max: int, of: bool = False):
        self.row = next(r for r, name in ROWS.items() if name == s.name)
        self.n_max = n_max
        self.of = of
        self.cols = []  # (key, kind, first word, lo, hi, check)
        self.sub: tuple[str, _Records] | None = None
        word = 1 if of else 0
        codes = ["q"] if of else []
        for f in s.fields:
            if f.kind == "list":
                if self.sub is not None or f.sub not in ROWS.values():
                    raise TypeError(f"{s.name}.{f.key}: records hold one list field of a row struct")
                self.sub = (f.key, _Records(STRUCTS[f.sub], f.max_items, of=True))
            elif f.kind in ("int", "float", "vec2"):
                lo, hi = (f.lo, f.hi) if f.kind == "int" else _bounds(f)[1:] if f.kind == "float" else (-_FMAX, _FMAX)
                self.cols.append((f.key, f.kind, word, lo, hi, _elem if f.kind == "vec2" else _CHECKERS[f.kind](f)))
                codes.append({"int": "q", "float": "d", "vec2": "dd"}[f.kind])
                word += 2 if f.kind == "vec2" else 1
            else:
                raise TypeError(f"{s.name}.{f.key}: a {f.kind} field cannot travel in records")
        self.words = word
        self.record = "".join(codes)  # one record, without the byte-order prefix
        self._packers: dict[int, struct.Struct] = {}
        self._memo: dict[int, tuple[Any, bytes, Any]] = {}  # columns: id -> (row, its record, its list items)
        # the records as a numpy structured array (bus/SCHEMA.md, "The inbox": the dtype), and
        # the bounds of every word for the vectorised checks of ``_array``
        self.dtype = np.dtype(([("of", "<i8")] if of else []) + [
            (key, "<i8") if kind == "int" else (key, "<f8", (2,)) if kind == "vec2" else (key, "<f8")
            for key, kind, *_ in self.cols])
        ints, floats, f_lo, f_hi, i_lo, i_hi = [], [], [], [], [], []
        for key, kind, first, lo, hi, _check in self.cols:
            for w in range(first, first + (2 if kind == "vec2" else 1)):
                if kind == "int":
                    ints.append(w), i_lo.append(lo), i_hi.append(hi)
                else:
                    floats.append(w), f_lo.append(lo), f_hi.append(hi)
        # a contiguous run of words is a slice (a view); otherwise an index array (a copy)
        self._ints = slice(ints[0], ints[-1] + 1) if ints == list(range(ints[0], ints[-1] + 1)) else np.array(ints)
        self._floats = (slice(floats[0], floats[-1] + 1) if floats == list(range(floats[0], floats[-1] + 1))
                        else np.array(floats))
        self._i_lo, self._i_hi = np.array(i_lo, np.int64), np.array(i_hi, np.int64)
        self._f_lo, self._f_hi = np.array(f_lo), np.array(f_hi)

    def _packer(self, n: int) -> struct.Struct:
        p = self._packers.get(n)
        if p is None:
            p = self._packers[n] = struct.Struct("<" + self.record * n)
        return p

    @staticmethod
    def _in_range(vals: Any, kind: str, lo: Any, hi: Any) -> bool:
        """Every value within [lo, hi] (floats: and finite, +inf only where hi is)."""
        if not vals:
            return True
        if kind != "int" and hi != math.inf and not math.isfinite(sum(vals)):
            return False
        return lo <= min(vals) and max(vals) <= hi

    @staticmethod
    def _culprit(vals: Any, key: str, check: Callable[[Any], Any], axis: int | None = None) -> None:
        """Raise the field checker's error for the first bad value, if any."""
        for i, v in enumerate(vals):
            try:
                check(v)
            except _Bad as e:
                if axis is not None:
                    e.at(f"[{axis}]")
                raise e.at(f".{key}").at(f"[{i}]") from None

    # -- decode -----------------------------------------------------------------------------

    def _words(self, m: Any, n_max: int | None = None) -> tuple[int, tuple]:
        """(n, the unpacked words of the n records) of a records map of at most ``n_max``
        records (default: the field's)."""
        n, x = self._bin(m, n_max)
        return n, self._packer(n).unpack(x)

    def _bin(self, m: Any, n_max: int | None = None) -> tuple[int, bytes]:
        """(n, the bin of the n records) of a records map of at most ``n_max`` records
        (default: the field's), its structure checked."""
        n_max = self.n_max if n_max is None else n_max
        if type(m) is not dict:
            raise _Bad(f"expected map, found {_describe(m)}")
        n = m.get("n", _MISSING)
        if n is _MISSING:
            raise _Bad("missing required field", ".n")
        if type(n) is not int or n < 0:
            raise _Bad(f"expected int >= 0, found {_describe(n)}", ".n")
        if n > n_max:
            raise _Bad(f"expected at most {n_max} items, found {n}")
        x = m.get("rows", _MISSING)
        if x is _MISSING:
            raise _Bad("missing required field", ".rows")
        if type(x) is not bytes:
            raise _Bad(f"expected bin, found {_describe(x)}", ".rows")
        if len(x) != 8 * self.words * n:
            raise _Bad(f"expected bin of {8 * self.words * n} bytes ({n} records of {8 * self.words} bytes), "
                       f"found bin of {len(x)} bytes", ".rows")
        return n, x

    def _columns(self, n: int, words: tuple) -> list:
        """The checked values field by field (a vec2 field as (x, y) tuples). One sum over
        all the words tells that every float is finite (ints are); then only the bounds a
        field has beyond finite are compared. Where the sum is not finite, or a bound fails,
        the field's values go through its checker (``_culprit``)."""
        w = self.words
        finite = not words or math.isfinite(sum(words))
        out = []
        for key, kind, first, lo, hi, check in self.cols:
            col = words[first::w]
            axes = (col, words[first + 1::w]) if kind == "vec2" else (col,)
            for axis, vals in enumerate(axes):
                if not vals or finite and (lo == -_FMAX or lo <= min(vals)) and (hi == _FMAX or max(vals) <= hi):
                    continue
                self._culprit(vals, key, check, axis if kind == "vec2" else None)
            out.append(list(zip(*axes)) if kind == "vec2" else col)
        return out

    def decode(self, m: Any) -> Inbox | tuple:
        """The rows of records map ``m`` as an ``Inbox`` (its words checked by ``_array``, or
        value by value by ``_columns`` when there are at most ``_SCALAR_MAX`` records: fewer
        calls than _array's dozen numpy ones, which cost most with cold caches, as in an agent
        process; the rows made on demand), ``()`` when empty. Where the vectorised checks
        fail, the rows are decoded value by value first (``_rows``), which raises the error
        naming the first bad value (or finds none: a value the checks flag that the checkers
        pass); the list field (``rl``) always goes through ``_decode_sub``."""
        n, x = self._bin(m)
        if not n:
            if self.sub is not None and self.sub[0] in m:
                self._decode_sub(m, n)  # its errors (an entry naming a row of none)
            return ()
        a = np.frombuffer(x, "<i8")
        if n <= _SCALAR_MAX:  # a few records: checked value by value (raising naming the first bad one)
            self._columns(n, self._packer(n).unpack(x))
        elif not self._array(n, a):
            rows = self._rows(n, x, m)
            return Inbox(a, n, self.dtype, self._relay_of(rows), lambda: rows)
        sub = None
        if self.sub is not None and self.sub[0] in m:
            sub = self._decode_sub(m, n)
        return Inbox(a, n, self.dtype, sub, lambda: self._rows(n, x, m, sub))

    def _array(self, n: int, a: np.ndarray) -> bool:
        """Whether every value of the n records (their words ``a``, int64) passes its field's
        checks: one comparison of every float word with its bounds (NaN fails it; +-inf fails
        the finite bound) and one of every int word, over the n x words matrix."""
        a = a.reshape(n, self.words)
        f = a.view("<f8")[:, self._floats]
        if not ((f >= self._f_lo) & (f <= self._f_hi)).all():
            return False
        i = a[:, self._ints]
        return bool(((i >= self._i_lo) & (i <= self._i_hi)).all())

    def _rows(self, n: int, x: bytes, m: dict, sub: Any = None) -> tuple:
        """The rows, value by value (each through its checker where the passes flag it)."""
        cols = self._columns(n, self._packer(n).unpack(x))
        if self.sub is not None:
            cols.append(self._decode_sub(m, n) if sub is None else sub)
        return tuple(map(tuple.__new__, itertools.repeat(self.row, n), zip(*cols)))

    def _relay_of(self, rows: tuple) -> list | None:
        if self.sub is None:
            return None
        out = list(map(_LAST, rows))
        return out if any(out) else None

    def columns(self, rows: Any) -> tuple[np.ndarray, list | None]:
        """(structured array, each row's list items or None when none has any) of rows that
        were not decoded (the in-process engine's ``InboxPacket`` rows, ``Packet`` objects):
        the encoder's records of them (``_encode_rows``).

        In one process the inboxes of a tick share their row objects (the in-process engine:
        one object per packet, docs/architecture.md "One tick"), so each object's record is
        packed once and kept with the object (``_memo``, by identity: the object stays alive
        while its entry does; rows are immutable), and an inbox is the join of its records."""
        if type(rows) is Inbox:
            return rows.array, rows.relay
        n = len(rows)
        if not n:
            return np.zeros(0, self.dtype), None
        memo = self._memo
        if len(memo) > _MEMO_MAX:
            memo.clear()
        get = memo.get
        found = list(map(get, map(id, rows)))
        if None in found:
            new = [r for r, f in zip(rows, found) if f is None]
            conv = [r if type(r) is self.row else as_row(self.row, r) for r in new]
            data = self._encode_rows(conv)["rows"]  # the encoder's records
            size = 8 * self.words
            for j, (r, c) in enumerate(zip(new, conv)):
                memo[id(r)] = (r, data[j * size:(j + 1) * size], c[-1] if self.sub is not None else ())
            found = list(map(get, map(id, rows)))
        a = np.frombuffer(b"".join([f[1] for f in found]), self.dtype)
        if self.sub is None:
            return a, None
        relay = [f[2] for f in found]
        return a, (relay if any(relay) else None)

    def _decode_sub(self, m: dict, n: int) -> Any:
        key, sub = self.sub
        x = m.get(key, _MISSING)
        if x is _MISSING:
            return itertools.repeat((), n)
        try:  # each of the n rows holds at most sub.n_max items
            k, words = sub._words(x, n * sub.n_max)
        except _Bad as e:
            raise e.at(f".{key}") from None
        of = words[0::sub.words]
        for j, i in enumerate(of):
            if not (0 <= i < n and (j == 0 or i >= of[j - 1])):
                raise _Bad(f"expected nondecreasing row indices in 0 .. {n - 1}, found {i}", f".{key}[{j}].of")
        spans = []
        j = 0
        for i, group in itertools.groupby(of):
            c = len(list(group))
            if c > sub.n_max:
                raise _Bad(f"expected at most {sub.n_max} items, found {c}", f"[{i}].{key}")
            spans.append((i, j, j + c))
            j += c
        try:
            cols = sub._columns(k, words)
        except _Bad as e:
            raise self._item_error(e, of) from None
        rows = list(map(tuple.__new__, itertools.repeat(sub.row, k), zip(*cols)))
        out = [()] * n
        for i, a, b in spans:
            out[i] = tuple(rows[a:b])
        return out

    def _item_error(self, e: _Bad, of: typing.Sequence[int]) -> _Bad:
        """Error ``e`` of item j of the list's records (path ``[j]...``), renamed by its row and
        its place in that row's list (``[i].rl[k]``, as in a map of fields); ``of``: each
        item's row."""
        head, _, tail = e.parts[-1][1:].partition("]")
        j = int(head)
        e.parts[-1] = f"[{j - of.index(of[j])}]{tail}"
        return e.at(f".{self.sub[0]}").at(f"[{of[j]}]")

    # -- encode -----------------------------------------------------------------------------

    def encode(self, x: Any, memo: dict[int, Any] | None = None) -> dict:
        """The records map of rows ``x``. ``memo`` (``encode_many``): a row without list
        items is checked and packed once per object (keyed by ``id``: the caller keeps the
        rows alive), and a message's ``rows`` is the join of its rows' records."""
        if type(x) is Inbox:
            x = x.rows()
        if type(x) is not tuple and type(x) is not list:
            raise _Bad(f"expected array, found {_describe(x)}")
        if len(x) > self.n_max:
            raise _Bad(f"expected at most {self.n_max} items, found {len(x)}")
        row = self.row
        rows = x if set(map(type, x)) <= {row} else [r if type(r) is row else self._row(r, i)
                                                     for i, r in enumerate(x)]
        if memo is None or (self.sub is not None and any(map(_LAST, rows))):
            return self._encode_rows(rows)
        seen = memo.get(self)  # this field's own table: a row's record, never a list item's bytes
        if seen is None:
            seen = memo[self] = {}
        ids = list(map(id, x))  # the caller's objects (a row converted from a Packet is a temporary)
        if not all(map(seen.__contains__, ids)):
            # the rows not seen before, checked and packed together; then each one's record
            new = [i for i, key in enumerate(ids) if key not in seen]
            try:
                data = self._encode_rows([rows[i] for i in new])["rows"]
            except _Bad as e:  # the path starts at the index among the new rows: renumber it
                head, _, tail = e.parts[-1][1:].partition("]")
                e.parts[-1] = f"[{new[int(head)]}]{tail}"
                raise
            size = 8 * self.words
            for j, i in enumerate(new):
                seen[ids[i]] = data[j * size:(j + 1) * size]
        return {"n": len(rows), "rows": b"".join(map(seen.__getitem__, ids))}

    def _row(self, r: Any, i: int) -> tuple:
        try:
            return as_row(self.row, r)
        except AttributeError:
            raise _Bad(f"expected a {self.row.__name__} (or an object with its fields), found "
                       f"{_describe(r)}", f"[{i}]") from None

    def _encode_rows(self, rows: list, of: list[int] | None = None) -> dict:
        n = len(rows)
        cols = list(zip(*rows)) if n else [()] * (len(self.cols) + (self.sub is not None))
        words = [of] if self.of else []
        for (key, kind, first, lo, hi, check), col in zip(self.cols, cols):
            if kind == "vec2":
                axes = list(zip(*col)) if set(map(type, col)) == _TUPLE and set(map(len, col)) == _TWO else None
                if axes is None or not set(map(type, axes[0])) | set(map(type, axes[1])) <= _FLOAT:
                    vals = []  # not (float, float) tuples throughout: each through the checker
                    for i, p in enumerate(col):
                        try:
                            vals.append(_vec2(p))
                        except _Bad as e:
                            raise e.at(f".{key}").at(f"[{i}]") from None
                    axes = list(zip(*vals)) if vals else [(), ()]
                for axis, axis_vals in enumerate(axes):
                    if not self._in_range(axis_vals, kind, lo, hi):
                        self._culprit(axis_vals, key, check, axis)
                    words.append(axis_vals)
                continue
            if set(map(type, col)) <= (_INT if kind == "int" else _FLOAT):
                vals = col
            else:  # numpy scalars, ints in a float field, wrong types: the field's checker
                vals = []
                for i, v in enumerate(col):
                    try:
                        vals.append(check(v))
                    except _Bad as e:
                        raise e.at(f".{key}").at(f"[{i}]") from None
            if not self._in_range(vals, kind, lo, hi):
                self._culprit(vals, key, check)
            words.append(vals)
        out: dict[str, Any] = {"n": n, "rows": self._packer(n).pack(*itertools.chain.from_iterable(zip(*words)))}
        if self.sub is not None:
            key, sub = self.sub
            items, owner = [], []
            for i, rl in enumerate(cols[-1]):
                if type(rl) is not tuple and type(rl) is not list:
                    raise _Bad(f"expected array, found {_describe(rl)}", f"[{i}].{key}")
                if len(rl) > sub.n_max:
                    raise _Bad(f"expected at most {sub.n_max} items, found {len(rl)}", f"[{i}].{key}")
                for j, st in enumerate(rl):
                    try:
                        items.append(st if type(st) is sub.row else sub._row(st, j))
                    except _Bad as e:
                        raise e.at(f"[{i}].{key}") from None
                owner.extend([i] * len(rl))
            if items:
                try:
                    out[key] = sub._encode_rows(items, owner)
                except _Bad as e:
                    raise self._item_error(e, owner) from None
        return out


class Inbox(typing.Sequence):
    """A decoded ``obs.inbox``: ``words``, its records' words as one read-only int64 vector
    (bus/SCHEMA.md "The inbox": n records of 13 words, the float words as their bits; zero copy
    of the message's bin, the form the agent's neighbour kernel reads), ``array`` the same
    memory as a numpy structured array (``PACKET_DTYPE``, made on use), ``relay`` each row's
    relayed entries (tuples of ``StateRow``) or None when no row relays, and the row API of the
    tuple of ``InboxPacket`` it stands for (``len``, indexing, iteration, equality with a tuple
    of rows), the rows made on first use."""

    __slots__ = ("words", "relay", "_n", "_dtype", "_rows", "_make")

    def __init__(self, words: np.ndarray, n: int, dtype: np.dtype, relay: list | None,
                 make_rows: Callable[[], tuple]):
        self.words, self._n, self._dtype, self.relay = words, n, dtype, relay
        self._rows, self._make = None, make_rows

    @property
    def array(self) -> np.ndarray:
        return self.words.view(self._dtype)

    def rows(self) -> tuple:
        if self._rows is None:
            self._rows, self._make = self._make(), None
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


class _NoFastPath:
    """Internal: the ``fast`` type of a field whose every value goes through its checker."""


def _bounds(f: Field) -> tuple[type, Any, Any]:
    """(type, lo, hi) of a field's fast path in the decoder: a value of exactly that type
    with lo <= x <= hi is what its checker would return unchanged (NaN fails the
    comparison); anything else goes through the checker, which converts or raises."""
    if f.kind == "float":
        lo = -_FMAX if f.lo is None else float(f.lo)
        lo = math.nextafter(lo, math.inf) if f.lo_open else lo
        hi = (math.inf if f.inf_ok else _FMAX) if f.hi is None else float(f.hi)
        return float, lo, hi
    if f.kind == "int":
        return int, int(f.lo), int(f.hi)
    return _NoFastPath, None, None


def _setter(cls: type, attr: str) -> Callable[[Any, Any], None]:
    """``set(obj, value)`` of attribute ``attr`` of a (frozen) dataclass instance: its slot's
    descriptor, or ``object.__setattr__`` for a class without slots."""
    slot = inspect.getattr_static(cls, attr, None)
    if type(slot) is types.MemberDescriptorType:
        return slot.__set__
    osa = object.__setattr__
    return lambda obj, x: osa(obj, attr, x)


def _decoder(s: Struct) -> Callable[[Any], Any]:
    """msgpack map -> dataclass ``s.cls`` (missing optional fields take their defaults).

    The message classes are frozen, slotted dataclasses without ``__post_init__``
    (``bus.messages``), so the decoder fills a new instance's slots directly, as its
    ``__init__`` would, without its ``object.__setattr__`` call per field: an observation at
    N = 100 decodes 99 packets of 12 fields (``bench/codec.py``, ``obs100``)."""
    cls = s.cls
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"{cls.__name__}: expected a dataclass without __post_init__ (bus.messages)")
    new = object.__new__
    rows = tuple((f.key, _setter(cls, f.attr), *_bounds(f),
                  _nested(f, _DECODERS) if f.sub else _CHECKERS[f.kind](f), f.default) for f in s.fields)

    def decode_struct(m: Any) -> Any:
        if type(m) is not dict:
            raise _Bad(f"expected map, found {_describe(m)}")
        obj = new(cls)
        get = m.get
        for key, put, fast, lo, hi, check, default in rows:
            x = get(key, _MISSING)
            if type(x) is fast and lo <= x <= hi:
                put(obj, x)
            elif x is _MISSING:
                if default is None:
                    raise _Bad("missing required field", f".{key}")
                put(obj, default())
            else:
                try:
                    put(obj, check(x))
                except _Bad as e:
                    raise e.at(f".{key}") from None
        return obj

    return decode_struct


class _Spliced(list):
    """Internal: a list field's items, each already packed (``encode_many``), packed as an
    array of them: the bytes are those of packing the items' maps in place."""


def _encoder(s: Struct) -> Callable[..., dict]:
    """dataclass ``s.cls`` -> checked msgpack-ready map (every field in table order, but an
    ``omit_default`` field that holds its default).

    ``memo`` (``encode_many``): a list field's items are packed once per object, keyed by
    ``id`` (the caller keeps them alive), and the field becomes a ``_Spliced`` of their bytes."""
    cls = s.cls
    rows = tuple((f.key, f.attr, _nested(f, _ENCODERS) if f.sub else _CHECKERS[f.kind](f), f,
                  f.default() if f.omit_default else _MISSING) for f in s.fields)
    listed = {f.attr: (f.sub, f.max_items) for f in s.fields if f.kind == "list"}
    records = {f.attr: row[2] for f, row in zip(s.fields, rows) if f.kind == "records"}

    def spliced(x: Any, name: str, n_max: int, memo: dict[int, bytes]) -> _Spliced:
        if type(x) is not tuple and type(x) is not list:
            raise _Bad(f"expected array, found {_describe(x)}")
        if len(x) > n_max:
            raise _Bad(f"expected at most {n_max} items, found {len(x)}")
        out = _Spliced(map(memo.get, map(id, x)))
        if None in out:  # items not seen before: check and pack them
            enc = _ENCODERS[name]
            for i, item in enumerate(x):
                if out[i] is None:
                    try:
                        out[i] = memo[id(item)] = _PACK(enc(item))
                    except _Bad as e:
                        raise e.at(f"[{i}]") from None
        return out

    def encode_struct(obj: Any, memo: dict[int, bytes] | None = None) -> dict:
        if type(obj) is not cls:
            raise _Bad(f"expected {cls.__name__}, found {type(obj).__name__}")
        out = {}
        for key, attr, check, f, omit in rows:
            x = getattr(obj, attr)
            if x is omit or (omit is not _MISSING and type(x) is type(omit) and x == omit):
                continue  # an omit_default field at its default: not written (bus/SCHEMA.md §3)
            try:
                if memo is not None and attr in listed:
                    out[key] = spliced(x, *listed[attr], memo)
                elif memo is not None and attr in records:
                    out[key] = records[attr](x, memo)
                else:
                    out[key] = check(x)
            except _Bad as e:
                raise e.at(f".{key}") from None
            except (TypeError, ValueError, OverflowError):  # e.g. float() of a huge numpy value
                raise _Bad(f"expected {f.msgpack_type()}, found {_describe(x)}", f".{key}") from None
        return out

    return encode_struct


for _s in STRUCTS.values():
    _DECODERS[_s.name] = _decoder(_s)
    _ENCODERS[_s.name] = _encoder(_s)
_INBOX = _Records(STRUCTS["packet"], 256)
#: the numpy dtype of an inbox record (bus/SCHEMA.md, "The inbox")
PACKET_DTYPE = _INBOX.dtype


def inbox_columns(inbox: Any) -> tuple[np.ndarray, list | None]:
    """An ``Observation.inbox`` (a decoded ``Inbox``, or a tuple of rows or ``Packet`` objects
    as the in-process engine and the tests hand it) as (structured array of ``PACKET_DTYPE``,
    each row's relayed entries or None when no row relays)."""
    return _INBOX.columns(inbox)
_BY_CLASS: dict[type, tuple[str, Message]] = {m.cls: (name, m) for name, m in MESSAGES.items()}


# --- decode and encode -----------------------------------------------------------------------


def _garbage(exc: Exception) -> str:
    """Stable wording for msgpack's parse failures (their texts vary across versions)."""
    if isinstance(exc, msgpack.ExtraData):
        return "extra bytes after the first value"
    if isinstance(exc, msgpack.StackError):
        return "nesting deeper than msgpack's limit"
    text = str(exc)
    if "incomplete" in text:
        return "truncated msgpack"
    return "a map key that is not str" if "map key" in text else "invalid msgpack"


def _bytes(data: Any, path: str) -> bytes:
    if type(data) is bytes:
        return data
    if isinstance(data, (bytearray, memoryview)):
        return bytes(data)
    raise SchemaError(path, f"expected bytes, found {_describe(data)}")


def decode(data: bytes) -> Any:
    """One message (``bytes``, ``bytearray`` or ``memoryview``) as its frozen dataclass
    (``Observation``, ``Decision``, ...); ``SchemaError``, and nothing else, if it is invalid."""
    data = _bytes(data, "message")
    if len(data) > MAX_MESSAGE_BYTES:
        raise SchemaError("message", f"expected at most {MAX_MESSAGE_BYTES} bytes, found {len(data)}")
    try:
        top = msgpack.unpackb(data, raw=False, use_list=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types (ValueError subclasses, TypeError, ...)
        raise SchemaError("message", f"expected one msgpack map, found {_garbage(exc)}") from None
    if type(top) is not dict:
        raise SchemaError("message", f"expected map, found {_describe(top)}")
    name = top.get("type", _MISSING)
    if name is _MISSING:
        raise SchemaError("message.type", "missing required field")
    if type(name) is not str:
        raise SchemaError("message.type", f"expected str, found {_describe(name)}")
    m = MESSAGES.get(name)
    if m is None:
        raise SchemaError("message.type", f"expected one of {_TYPE_LIST}, found {_describe(name)}")
    v = top.get("v", _MISSING)
    if v is _MISSING:
        raise SchemaError(f"{name}.v", "missing required field")
    if type(v) is not int:
        raise SchemaError(f"{name}.v", f"expected int, found {_describe(v)}")
    if v != m.version:
        raise SchemaError(f"{name}.v", f"expected supported version {m.version}, found {v}")
    try:
        return _DECODERS[name](top)
    except _Bad as e:
        raise SchemaError(name + "".join(reversed(e.parts)), e.what) from None


_PACKER = msgpack.Packer(use_bin_type=True, use_single_float=False)
_PACK = _PACKER.pack


def encode(msg: Any) -> bytes:
    """Encode a message dataclass into msgpack bytes (float64 vectors, every field in
    the order of ``bus/SCHEMA.md``), checked by the decoder's rules: ``SchemaError``."""
    return _encode(msg, None)


def encode_many(msgs: typing.Sequence[Any]) -> list[bytes]:
    """``[encode(m) for m in msgs]``, byte for byte, with each nested item of a list field
    (an ``obs``'s inbox packets and obstacles) checked and packed once per object and its
    bytes reused in every message that carries it: one tick's observations share the
    packets the channel delivered, so their encoding costs O(N) checks, not O(N^2)."""
    memo: dict[int, bytes] = {}
    return [_encode(m, memo) for m in msgs]


def _encode(msg: Any, memo: dict[int, bytes] | None) -> bytes:
    found = _BY_CLASS.get(type(msg))
    if found is None:
        raise SchemaError("message", f"expected a message ({', '.join(c.__name__ for c in _BY_CLASS)}),"
                                     f" found {type(msg).__name__}")
    name, m = found
    try:
        body = _ENCODERS[name](msg, memo)
    except _Bad as e:
        raise SchemaError(name + "".join(reversed(e.parts)), e.what) from None
    top = {"type": name, "v": m.version, **body}
    if memo is None:
        data = _PACK(top)
    else:  # a map is its header and its packed keys and values, in order
        parts = [_PACKER.pack_map_header(len(top))]
        for key, x in top.items():
            parts.append(_PACK(key))
            if type(x) is _Spliced:
                parts.append(_PACKER.pack_array_header(len(x)))
                parts.extend(x)
            else:
                parts.append(_PACK(x))
        data = b"".join(parts)
    if len(data) > MAX_MESSAGE_BYTES:
        raise SchemaError("message", f"expected at most {MAX_MESSAGE_BYTES} bytes, found {len(data)}")
    return data


def encode_frame(msg: Any) -> bytes:
    """An acoustic-modem frame: ``encode(msg)`` followed by its CRC-32 (zlib polynomial,
    4 bytes little-endian), the frame check sequence every acoustic modem appends. The
    world's channel sizes and corrupts frames, not bare messages (``bus/SCHEMA.md`` §8)."""
    data = encode(msg)
    return data + struct.pack("<I", zlib.crc32(data))


def decode_frame(data: bytes) -> Any:
    """Check a frame's CRC-32, then ``decode`` its message. A frame with flipped bytes is
    rejected with ``SchemaError`` at ``frame.crc`` (or ``frame`` when too short)."""
    data = _bytes(data, "frame")
    if len(data) <= FRAME_CRC_BYTES:
        raise SchemaError("frame", f"expected more than {FRAME_CRC_BYTES} bytes, found {len(data)}")
    body = data[:-FRAME_CRC_BYTES]
    want, got = zlib.crc32(body), struct.unpack("<I", data[-FRAME_CRC_BYTES:])[0]
    if want != got:
        raise SchemaError("frame.crc", f"expected 0x{want:08x} (CRC-32 of the message), found 0x{got:08x}")
    return decode(body)


# --- documentation ------------------------------------------------------------------------

TABLE_HEADER = ("key", "field", "msgpack type", "unit", "range", "required", "default", "meaning")


def _default_text(f: Field) -> str:
    d = None if f.required else f.default()
    if f.required or dataclasses.is_dataclass(d):
        return "-" if f.required else "all defaults"
    if d is None or d == () or type(d) is bool:
        return {None: "nil", (): "[]", True: "true", False: "false"}[d]
    if d == math.inf:
        return "+inf"
    return f'"{d}"' if type(d) is str else repr(d)


def describe() -> dict[str, list[tuple[str, ...]]]:
    """The field tables: struct name -> rows of ``TABLE_HEADER`` strings (the source of the
    tables in ``bus/SCHEMA.md``)."""
    return {s.name: [(f.key, f.attr, f.msgpack_type(), f.unit or "-", f.range_text(), "yes" if f.required else "no",
                      _default_text(f), f.doc) for f in s.fields] for s in STRUCTS.values()}


def markdown_tables() -> dict[str, str]:
    """Markdown text of each field table, as it appears in ``bus/SCHEMA.md``."""
    out = {}
    for name, rows in describe().items():
        lines = ["| " + " | ".join(TABLE_HEADER) + " |", "|" + "|".join("---" for _ in TABLE_HEADER) + "|"]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
        out[name] = "\n".join(lines)
    return out


def update_doc(text: str) -> str:
    """``text`` (``bus/SCHEMA.md``) with every table under a ``<!-- fields:NAME -->``
    marker replaced by the current ``markdown_tables()[NAME]``."""
    tables = markdown_tables()
    out, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        out.append(lines[i])
        m = re.fullmatch(r"<!-- fields:(\w+) -->", lines[i].strip())
        i += 1
        if m:
            out.extend(tables[m.group(1)].splitlines())
            while i < len(lines) and lines[i].startswith("|"):
                i += 1
    return "\n".join(out) + "\n"


if __name__ == "__main__":  # python -m bus.schema [--update bus/SCHEMA.md]
    if sys.argv[1:2] == ["--update"]:
        with open(sys.argv[2], "r+", encoding="utf-8") as fh:
            doc = update_doc(fh.read())
            fh.seek(0), fh.truncate(), fh.write(doc)
    else:
        for _name, _table in markdown_tables().items():
            print(f"<!-- fields:{_name} -->\n{_table}\n")
