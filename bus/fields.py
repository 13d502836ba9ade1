"""The field tables of the wire schema and one checker per field (bus/SCHEMA.md §3-4).

The dataclasses of ``bus.messages`` (each field's ``wire`` metadata and type annotation)
become ``STRUCTS``, one ``Struct`` (a table of ``Field``) per message and nested struct; each
field gets one checker (``CHECKERS``, the number rules of bus/SCHEMA.md §3), applied to what is
decoded and to what is encoded. A failed check raises ``Bad``, whose path the codecs
(``bus.schema``, ``bus.inbox``) extend field by field and turn into one ``SchemaError`` worded
``"<path>: expected X, found Y"``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
import sys
import typing
from dataclasses import dataclass
from typing import Any, Callable

import msgpack

from bus.declare import num
from bus.messages import MESSAGES, NESTED, ROWS

MAX_INT64 = 2**63 - 1
MAX_TREE_DEPTH = 16
MAX_TREE_NODES = 4096
MAX_TREE_KEY = 128
MAX_TREE_STR = 4096
FMAX = sys.float_info.max
_BIG = float(2**53)
#: the value ``dict.get`` returns for an absent key (a map's missing field)
MISSING = object()


class SchemaError(ValueError):
    """A message that does not follow ``bus/SCHEMA.md``. ``str(err)`` is
    ``"<field path>: <expected ..., found ...>"``; ``err.path`` is the field path."""

    def __init__(self, path: str, what: str):
        super().__init__(f"{path}: {what}")
        self.path = path
        self.what = what


class Bad(Exception):
    """A check failed (inside the codecs; ``decode`` and ``encode`` raise ``SchemaError``):
    ``what`` says what was expected and found, ``parts`` collects the path innermost-first."""

    def __init__(self, what: str, *parts: str):
        self.what = what
        self.parts = list(parts)

    def at(self, part: str) -> Bad:  # the path one level up
        self.parts.append(part)
        return self


def describe_value(x: Any) -> str:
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
    return "2^63-1" if x == MAX_INT64 else num(x)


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
            meta = dict(df.metadata)  # bus.declare's limits as the Field's bounds
            for name_, attr in (("min", "lo"), ("max", "hi"), ("min_exclusive", "lo_open")):
                if name_ in meta:
                    meta[attr] = meta.pop(name_)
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


class NoFastPath:
    """The ``fast`` type (``bounds``) of a field whose every value goes through its checker."""


def bounds(f: Field) -> tuple[type, Any, Any]:
    """(type, lo, hi) of a field's fast path in the decoder: a value of exactly that type
    with lo <= x <= hi is what its checker would return unchanged (NaN fails the
    comparison); anything else goes through the checker, which converts or raises."""
    if f.kind == "float":
        lo = -FMAX if f.lo is None else float(f.lo)
        lo = math.nextafter(lo, math.inf) if f.lo_open else lo  # x > lo is x >= the next float
        hi = (math.inf if f.inf_ok else FMAX) if f.hi is None else float(f.hi)
        return float, lo, hi
    if f.kind == "int":
        return int, int(f.lo), int(f.hi)
    return NoFastPath, None, None


# --- checkers: one per field, applied to what is decoded and to what is encoded --------------


def _float_checker(f: Field) -> Callable[[Any], float]:
    _, lo, hi = bounds(f)
    fin = "a finite or +inf float" if f.inf_ok else "a finite float"

    def check(x: Any) -> float:
        if type(x) is float and lo <= x <= hi:  # NaN fails
            return x
        if type(x) is int and not -_BIG <= x <= _BIG:
            raise Bad(f"expected a float, found {describe_value(x)} (beyond 2^53)")
        if type(x) is bool or not isinstance(x, numbers.Real):  # ints and numpy scalars are converted
            raise Bad(f"expected float64, found {describe_value(x)}")
        x = float(x)
        if not math.isfinite(x) and not (f.inf_ok and x == math.inf):
            raise Bad(f"expected {fin}, found {x!r}")
        if not lo <= x:
            raise Bad(f"expected {'>' if f.lo_open else '>='} {_num(f.lo)}, found {x!r}")
        if not x <= hi:
            raise Bad(f"expected <= {_num(hi)}, found {x!r}")
        return x

    return check


ELEM = _float_checker(Field("", "", "float"))


def vec2(x: Any) -> tuple[float, float]:
    t = type(x)
    if t is tuple and len(x) == 2:
        a, b = x
        if type(a) is float and type(b) is float and -FMAX <= a <= FMAX and -FMAX <= b <= FMAX:
            return x
    elif t is not list and t is not tuple and hasattr(x, "tolist"):  # a numpy array, when encoding
        x = tuple(x.tolist())
    elif t is not list:
        raise Bad(f"expected array of 2 floats, found {describe_value(x)}")
    if len(x) != 2:
        raise Bad(f"expected array of 2 floats, found array of {len(x)} items")
    return tuple(each(ELEM, x))


def array(x: Any, n_max: int) -> Any:
    """``x`` if it is an array (tuple or list) of at most ``n_max`` items, else ``Bad``."""
    if type(x) is not tuple and type(x) is not list:
        raise Bad(f"expected array, found {describe_value(x)}")
    if len(x) > n_max:
        raise Bad(f"expected at most {n_max} items, found {len(x)}")
    return x


def each(check: Callable[[Any], Any], items: Any, key: str | None = None) -> list:
    """``[check(x) for x in items]``, naming the index of the item that fails (with ``key``: and
    its field ``key``, the items being one field's values of records, ``[3].ts``)."""
    out = []
    for i, x in enumerate(items):
        try:
            out.append(check(x))
        except Bad as e:
            raise (e if key is None else e.at(f".{key}")).at(f"[{i}]") from None
    return out


def _int_checker(f: Field) -> Callable[[Any], int]:
    lo, hi = int(f.lo), int(f.hi)

    def check(x: Any) -> int:
        if type(x) is int and lo <= x <= hi:
            return x
        if type(x) is not bool and isinstance(x, numbers.Integral):  # numpy ints, when encoding
            x = int(x)
        if type(x) is not int:
            raise Bad(f"expected int, found {describe_value(x)}")
        if not lo <= x <= hi:
            raise Bad(f"expected int in {_num(lo)} .. {_num(hi)}, found {describe_value(x)[4:]}")
        return x

    return check


def _str_checker(f: Field) -> Callable[[Any], str]:
    full = re.compile(f.pattern).fullmatch if f.pattern else None
    lo, hi = (1, 256) if full else (f.min_len, f.max_len)
    exp = f"str matching {f.pattern}" if full else f"str of {lo}..{hi} chars"

    def check(x: Any) -> str:
        if type(x) is not str:
            raise Bad(f"expected str, found {describe_value(x)}")
        if not lo <= len(x) <= hi or (full is not None and full(x) is None):
            raise Bad(f"expected {exp}, found {describe_value(x)}")
        return x

    return check


def _bool(x: Any) -> bool:
    if type(x) is not bool:
        raise Bad(f"expected bool, found {describe_value(x)}")
    return x


def _tree(x: Any) -> dict:
    """A config tree (``bus/SCHEMA.md`` §3, Limits), as fresh dicts and lists."""
    if type(x) is not dict:
        raise Bad(f"expected map, found {describe_value(x)}")
    budget = [MAX_TREE_NODES]

    def value(x: Any, depth: int) -> Any:
        budget[0] -= 1
        if budget[0] < 0:
            raise Bad(f"expected at most {MAX_TREE_NODES} values in the config tree, found more")
        t = type(x)
        if t is str and len(x) > MAX_TREE_STR:
            raise Bad(f"expected str of at most {MAX_TREE_STR} chars, found {len(x)} chars")
        if t is int and not -(2**63) <= x <= MAX_INT64:
            raise Bad(f"expected int64, found {describe_value(x)}")
        if t is float and x != x:
            raise Bad("expected a float that is not NaN, found nan")
        if t in (str, int, float, bool):
            return x
        if t is not dict and t is not tuple and t is not list:
            raise Bad(f"expected str, int, float, bool, array or map, found {describe_value(x)}")
        if depth >= MAX_TREE_DEPTH:
            raise Bad(f"expected nesting depth <= {MAX_TREE_DEPTH}, found deeper")
        return table(x, depth + 1) if t is dict else each(lambda v: value(v, depth + 1), x)

    def table(m: dict, depth: int) -> dict:
        out = {}
        for k, v in m.items():
            if type(k) is not str:
                raise Bad(f"expected str keys, found key {describe_value(k)}")
            if not 0 < len(k) <= MAX_TREE_KEY:
                raise Bad(f"expected keys of 1..{MAX_TREE_KEY} chars, found key {describe_value(k)}")
            try:
                out[k] = value(v, depth)
            except Bad as e:
                raise e.at(f".{k}" if _SIMPLE_KEY(k) else f"[{k!r}]") from None
        return out

    return table(x, 1)


_SIMPLE_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*").fullmatch


#: kind -> the check of a scalar, vector or tree field of that kind (same value on the wire)
CHECKERS: dict[str, Callable[[Field], Callable[[Any], Any]]] = {
    "int": _int_checker, "float": _float_checker, "str": _str_checker,
    "vec2": lambda f: vec2, "bool": lambda f: _bool, "tree": lambda f: _tree}


def as_bytes(data: Any, path: str) -> bytes:
    """``data`` (``bytes``, ``bytearray`` or ``memoryview``) as bytes; ``SchemaError`` at ``path``."""
    if type(data) is bytes:
        return data
    if isinstance(data, (bytearray, memoryview)):
        return bytes(data)
    raise SchemaError(path, f"expected bytes, found {describe_value(data)}")
