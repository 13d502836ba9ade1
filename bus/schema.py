"""Wire schema: ``bus.messages`` values <-> msgpack bytes, with strict validation.

Every message is one msgpack map holding ``type`` (str), ``v`` (int, the schema version
of that type) and the type's fields under short keys. Nested values (packets inside an
observation, obstacles, diagnostics) are maps of the same kind without ``type``/``v``.

One description drives everything: ``STRUCTS`` (the field tables) is compiled into the
decoder's checkers and the encoder, rendered into ``bus/SCHEMA.md`` (``markdown_tables``)
and checked against that document and the golden vectors by ``tests/bus``.

Decoding rules (normative text in ``bus/SCHEMA.md``):

* ``decode`` raises :class:`SchemaError` and nothing else, whatever the bytes. Its message
  is ``"<path>: <what>"``, the path naming the field (``obs.inbox[2].p[0]``), ``what``
  saying what was expected and what was found.
* Unknown extra keys are ignored (forward compatibility); missing required keys are not.
* ``int`` fields accept msgpack integers only: a bool is *not* an int, a float is not one
  even if integral. ``float`` fields accept float64, float32 and integers (converted);
  never bools. Vectors are 2-element arrays of floats. ``bool`` fields accept bools only.
* Floats must be finite unless the field says ``+inf`` is allowed (``diag.h``); NaN never.
* Limits: at most ``MAX_MESSAGE_BYTES`` per message, array lengths as in the tables,
  strings as in the tables, config trees at most ``MAX_TREE_DEPTH`` deep.
"""

from __future__ import annotations

import dataclasses
import math
import re
import struct
import threading
import zlib
from dataclasses import dataclass
from typing import Any, Callable

import msgpack

from bus.messages import (
    Bye,
    Config,
    Decision,
    Diagnostics,
    Hello,
    Observation,
    Obstacle,
    Packet,
    Start,
    Stop,
)

__all__ = [
    "SchemaError",
    "encode",
    "decode",
    "encode_frame",
    "decode_frame",
    "FRAME_CRC_BYTES",
    "MESSAGES",
    "STRUCTS",
    "MAX_MESSAGE_BYTES",
    "RUN_ID_PATTERN",
    "describe",
    "markdown_tables",
]

MAX_MESSAGE_BYTES = 64 * 1024
MAX_ID = 65535
MAX_INT64 = 2**63 - 1
MAX_TREE_DEPTH = 16
MAX_TREE_NODES = 4096
MAX_TREE_KEY = 128
MAX_TREE_STR = 4096

#: run ids: 1-64 chars, letters, digits, ``_ . -``, starting with a letter or digit.
RUN_ID_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"
_RUN_ID_RE = re.compile(RUN_ID_PATTERN)
_WORD_PATTERN = r"[a-z][a-z0-9_]{0,31}"


class SchemaError(ValueError):
    """A message that does not follow ``bus/SCHEMA.md``. ``str(err)`` is
    ``"<field path>: <expected ..., found ...>"``; ``err.path`` is the field path."""

    def __init__(self, path: str, what: str):
        super().__init__(f"{path}: {what}")
        self.path = path
        self.what = what


class _Bad(Exception):
    """Internal: a check failed; ``parts`` collects the path innermost-first."""

    __slots__ = ("what", "parts")

    def __init__(self, what: str):
        self.what = what
        self.parts: list[str] = []


def _describe(x: Any) -> str:
    """A short, safe rendering of a found value for error messages."""
    t = type(x)
    if x is None:
        return "nil"
    if t is bool:
        return f"bool {x}"
    if t is int:
        s = str(x) if abs(x) < 10**30 else f"{str(x)[:12]}... ({x.bit_length()} bits)"
        return f"int {s}"
    if t is float:
        return f"float {x!r}"
    if t is str:
        r = repr(x) if len(x) <= 40 else repr(x[:40]) + f"... ({len(x)} chars)"
        return f"str {r}"
    if t is bytes:
        return f"bin of {len(x)} bytes"
    if t is tuple or t is list:
        return f"array of {len(x)} item{'' if len(x) == 1 else 's'}"
    if t is dict:
        return f"map of {len(x)} entr{'y' if len(x) == 1 else 'ies'}"
    if t is msgpack.ExtType:
        return f"ext type {x.code}"
    if t is msgpack.Timestamp:
        return "timestamp ext"
    return t.__name__


# --- the description ------------------------------------------------------------------


@dataclass(frozen=True)
class Field:
    """One field of a struct: wire ``key``, dataclass attribute ``attr``, ``kind`` (one of
    int, float, vec2, str, bool, struct, list, optional, tree), optional bounds and doc."""

    key: str
    attr: str
    kind: str
    unit: str = ""
    doc: str = ""
    required: bool = True
    lo: float | None = None
    lo_open: bool = False
    hi: float | None = None
    inf_ok: bool = False  # float: +inf allowed
    sub: str | None = None  # struct name for struct / list / optional
    max_items: int = 0  # list
    max_len: int = 0  # str: max characters
    min_len: int = 0  # str
    pattern: str | None = None  # str: full-match regex

    def msgpack_type(self) -> str:
        k = self.kind
        if k == "int":
            return "int"
        if k == "float":
            return "float64"
        if k == "vec2":
            return "array[2] of float64"
        if k == "str":
            return "str"
        if k == "bool":
            return "bool"
        if k == "struct":
            return f"map `{self.sub}`"
        if k == "optional":
            return f"map `{self.sub}` or nil"
        if k == "list":
            return f"array of map `{self.sub}`"
        if k == "tree":
            return "map (config tree)"
        raise ValueError(f"field kind: unknown {k!r}")

    def range_text(self) -> str:
        k = self.kind
        if k in ("int", "float"):
            fin = "" if k == "int" else ("finite or +inf" if self.inf_ok else "finite")
            parts = []
            if self.lo is not None and self.hi is not None:
                parts.append(f"{_num(self.lo)} .. {_num(self.hi)}")
            elif self.lo is not None:
                parts.append(f"{'>' if self.lo_open else '>='} {_num(self.lo)}")
            elif self.hi is not None:
                parts.append(f"<= {_num(self.hi)}")
            if fin:
                parts.append(fin)
            return ", ".join(parts) or "any"
        if k == "vec2":
            return "finite"
        if k == "str":
            if self.pattern:
                return f"`{self.pattern}`"
            return f"{self.min_len}..{self.max_len} chars"
        if k == "list":
            return f"<= {self.max_items} items"
        if k == "tree":
            return f"depth <= {MAX_TREE_DEPTH}, <= {MAX_TREE_NODES} values"
        return "-"


def _num(x: float) -> str:
    if x == MAX_INT64:
        return "2^63-1"
    if float(x).is_integer():
        return str(int(x))
    return repr(x)


@dataclass(frozen=True)
class Struct:
    name: str
    cls: type
    fields: tuple[Field, ...]
    doc: str = ""


@dataclass(frozen=True)
class MessageType:
    type: str
    version: int
    struct: str  # name in STRUCTS
    key: str  # key expression pattern (documentation; see bus.keys)
    doc: str = ""


def _id(key: str, attr: str, doc: str) -> Field:
    return Field(key, attr, "int", "", doc, lo=0, hi=MAX_ID)


def _t(key: str, attr: str, doc: str, **kw) -> Field:
    return Field(key, attr, "float", "s", doc, lo=0.0, **kw)


_PACKET = (
    _id("id", "sender", "sender AUV id"),
    Field("seq", "seq", "int", "", "sender's packet counter", lo=0, hi=MAX_INT64),
    _t("ts", "t_sent", "simulated send time"),
    Field("pos", "p", "vec2", "m", "sender position at t_sent"),
    Field("vel", "v", "vec2", "m/s", "sender velocity at t_sent"),
    Field("E", "capability", "float", "1", "capability E_i (Sec. 2.3.1)", lo=0.0, lo_open=True),
    Field("r", "r_sense_m", "float", "m", "sensing radius r_i", lo=0.0, lo_open=True),
    Field("T", "workload", "float", "workload unit", "workload T_i (Eq. 15)", lo=0.0),
    Field("R", "ratio", "float", "workload unit", "ratio R_i = T_i / E_i (Eq. 16)", lo=0.0),
    Field("dR", "ratio_rate", "float", "workload unit/s", "dR_i/dt over the sender's last control step "
          "(receivers extrapolate R_i to the current time)", required=False),
)

_OBSTACLE = (
    Field("c", "center", "vec2", "m", "centre"),
    Field("r", "radius_m", "float", "m", "radius", lo=0.0, lo_open=True),
)

_OBS = (
    Field("k", "k", "int", "", "tick index", lo=0, hi=MAX_INT64),
    _t("t", "t", "simulated time of tick k"),
    _id("id", "agent", "receiving AUV id"),
    Field("pos", "p", "vec2", "m", "own position (navigation)"),
    Field("vel", "v", "vec2", "m/s", "own velocity (navigation)"),
    Field("obst", "obstacles", "list", "", "obstacles within sensing range",
          required=False, sub="obstacle", max_items=256),
    Field("inbox", "inbox", "list", "", "packets delivered since the previous observation, "
          "sorted by (t_deliver, sender, seq)", required=False, sub="packet", max_items=256),
)

_D = Diagnostics()
_DIAG = (
    Field("T", "workload", "float", "workload unit", "workload T_i", required=False, lo=0.0),
    Field("R", "ratio", "float", "workload unit", "ratio R_i", required=False, lo=0.0),
    Field("A", "area_m2", "float", "m^2", "cell area", required=False, lo=0.0),
    Field("g", "grad_norm", "float", "1", "cost gradient norm", required=False, lo=0.0),
    Field("s", "slack", "float", "1", "QP slack delta (solvers may report tiny negatives)",
          required=False),
    Field("h", "h_min", "float", "1", "smallest barrier value (+inf: no active rows)",
          required=False, inf_ok=True),
    Field("na", "n_active", "int", "", "active safety rows", required=False, lo=0, hi=MAX_INT64),
    Field("qp", "qp_status", "str", "", 'QP status, e.g. "solved", "solved inaccurate", '
          '"fallback", "none" (free text)', required=False, min_len=1, max_len=64),
    Field("fb", "fallbacks", "int", "", "solver failures so far", required=False, lo=0, hi=MAX_INT64),
    Field("pt", "perturbed", "bool", "", "deadlock perturbation applied (Remark 2)", required=False),
    Field("ms", "compute_ms", "float", "ms", "controller compute time", required=False, lo=0.0),
    Field("nn", "n_neighbours", "int", "", "neighbours in the partition", required=False,
          lo=0, hi=MAX_INT64),
    Field("age", "info_age_s", "float", "s", "age of the stalest neighbour packet used this step",
          required=False, lo=0.0),
)

_CMD = (
    Field("k", "k", "int", "", "tick index this command answers", lo=0, hi=MAX_INT64),
    _id("id", "agent", "commanding AUV id"),
    Field("u", "u", "vec2", "m/s^2", "commanded acceleration (the world clips to the box)"),
    Field("pkt", "packet", "optional", "", "packet transmitted this step (nil/absent: none)",
          required=False, sub="packet"),
    Field("diag", "diagnostics", "struct", "", "controller diagnostics (absent: defaults)",
          required=False, sub="diag"),
)

_HELLO = (
    _id("id", "agent", "AUV id"),
    Field("pid", "pid", "int", "", "OS process id", lo=0, hi=2**32 - 1),
    Field("controller", "controller", "str", "", "control law, e.g. proposed, lloyd, apf, cbf_only",
          pattern=_WORD_PATTERN),
)

_RUN = Field("run", "run", "str", "", "run id", pattern=RUN_ID_PATTERN)
_DIGEST = Field("digest", "digest", "str", "", "digest of the served setup (sha256 hex)",
                min_len=1, max_len=128)

_START = (
    _RUN,
    _DIGEST,
    _t("t0", "t0", "simulated time of the first observation", required=False),
)

_STOP = (Field("reason", "reason", "str", "", 'why, e.g. "done", "aborted"', max_len=256),)

_CONFIG = (
    _RUN,
    _DIGEST,
    Field("setup", "setup", "tree", "", "every agent's setup (agent.setup.served_tree): str keys, "
          "values str, int, float (no NaN), bool, arrays, maps"),
)

_BYE = (
    _id("id", "agent", "AUV id"),
    Field("reason", "reason", "str", "", 'why, e.g. "stop", "signal"', required=False, max_len=256),
)

STRUCTS: dict[str, Struct] = {
    s.name: s
    for s in (
        Struct("packet", Packet, _PACKET, "acoustic state packet (Sec. 3.1.2)"),
        Struct("obstacle", Obstacle, _OBSTACLE, "circular obstacle"),
        Struct("obs", Observation, _OBS, "observation of tick k"),
        Struct("diag", Diagnostics, _DIAG, "controller diagnostics"),
        Struct("cmd", Decision, _CMD, "command / decision for tick k"),
        Struct("hello", Hello, _HELLO, "agent announces itself"),
        Struct("start", Start, _START, "run starts"),
        Struct("stop", Stop, _STOP, "run stops"),
        Struct("config", Config, _CONFIG, "the agents' setup"),
        Struct("bye", Bye, _BYE, "agent leaves"),
    )
}

#: message type name -> description; every message type is version 1 so far.
MESSAGES: dict[str, MessageType] = {
    m.type: m
    for m in (
        MessageType("obs", 1, "obs", "auvswarm/v1/<run>/obs/<id>", "world -> agent <id>, every tick"),
        MessageType("cmd", 1, "cmd", "auvswarm/v1/<run>/cmd/<id>", "agent <id> -> world, every tick"),
        MessageType("packet", 1, "packet", "auvswarm/v1/<run>/pkt/<id>",
                    "one acoustic packet on its own (tools, channel taps)"),
        MessageType("hello", 1, "hello", "auvswarm/v1/<run>/ctl/hello/<id>", "agent -> world"),
        MessageType("start", 1, "start", "auvswarm/v1/<run>/ctl/start", "world -> agents"),
        MessageType("stop", 1, "stop", "auvswarm/v1/<run>/ctl/stop", "world -> agents"),
        MessageType("config", 1, "config", "auvswarm/v1/<run>/config",
                    "world -> agents (also served to queries)"),
        MessageType("bye", 1, "bye", "auvswarm/v1/<run>/ctl/bye/<id>", "agent -> world"),
    )
}

_CLASS_TO_TYPE: dict[type, str] = {STRUCTS[m.struct].cls: t for t, m in MESSAGES.items()}
_TYPE_LIST = ", ".join(sorted(MESSAGES))


# --- checkers (compiled from the description) -------------------------------------------

_isfinite = math.isfinite
_MISSING = object()


def _float_checker(f: Field) -> Callable[[Any], float]:
    lo, hi, lo_open, inf_ok = f.lo, f.hi, f.lo_open, f.inf_ok
    fin = "a finite or +inf float" if inf_ok else "a finite float"
    if lo is not None:
        lo_txt = f"{'>' if lo_open else '>='} {_num(lo)}"
    big = float(2**53)

    def check(x: Any) -> float:
        t = type(x)
        if t is not float:
            if t is int:
                if not -big <= x <= big:
                    raise _Bad(f"expected a float, found {_describe(x)} (beyond 2^53)")
                x = float(x)
            else:
                raise _Bad(f"expected float64, found {_describe(x)}")
        if not _isfinite(x):
            if not (inf_ok and x == math.inf):
                raise _Bad(f"expected {fin}, found {x!r}")
        if lo is not None and (x <= lo if lo_open else x < lo):
            raise _Bad(f"expected {lo_txt}, found {x!r}")
        if hi is not None and x > hi:
            raise _Bad(f"expected <= {_num(hi)}, found {x!r}")
        return x

    return check


def _elem(x: Any) -> float:
    t = type(x)
    if t is float:
        if _isfinite(x):
            return x
        raise _Bad(f"expected a finite float, found {x!r}")
    if t is int and -(2**53) <= x <= 2**53:
        return float(x)
    raise _Bad(f"expected float64, found {_describe(x)}")


def _vec2(x: Any) -> tuple[float, float]:
    t = type(x)
    if t is not tuple and t is not list:
        raise _Bad(f"expected array of 2 floats, found {_describe(x)}")
    if len(x) != 2:
        raise _Bad(f"expected array of 2 floats, found array of {len(x)} items")
    a, b = x
    if type(a) is float and type(b) is float and _isfinite(a) and _isfinite(b):
        return (a, b)
    try:
        a = _elem(a)
    except _Bad as e:
        e.parts.append("[0]")
        raise
    try:
        b = _elem(b)
    except _Bad as e:
        e.parts.append("[1]")
        raise
    return (a, b)


def _int_checker(f: Field) -> Callable[[Any], int]:
    lo, hi = int(f.lo), int(f.hi)
    rng = f"{_num(lo)} .. {_num(hi)}"

    def check(x: Any) -> int:
        if type(x) is not int:
            raise _Bad(f"expected int, found {_describe(x)}")
        if x < lo or x > hi:
            raise _Bad(f"expected int in {rng}, found {_describe(x)[4:]}")
        return x

    return check


def _str_checker(f: Field) -> Callable[[Any], str]:
    if f.pattern:
        full = re.compile(f.pattern).fullmatch
        exp = f"str matching {f.pattern}"
    else:
        full = None
        exp = f"str of {f.min_len}..{f.max_len} chars"
    lo, hi = f.min_len, f.max_len

    def check(x: Any) -> str:
        if type(x) is not str:
            raise _Bad(f"expected str, found {_describe(x)}")
        if full is not None:
            if len(x) > 256 or full(x) is None:
                raise _Bad(f"expected {exp}, found {_describe(x)}")
        elif not lo <= len(x) <= hi:
            raise _Bad(f"expected {exp}, found {_describe(x)}")
        return x

    return check


def _bool(x: Any) -> bool:
    if type(x) is not bool:
        raise _Bad(f"expected bool, found {_describe(x)}")
    return x


def _tree(x: Any) -> dict:
    if type(x) is not dict:
        raise _Bad(f"expected map, found {_describe(x)}")
    budget = [MAX_TREE_NODES]
    return _tree_map(x, 1, budget)


def _tree_value(x: Any, depth: int, budget: list[int]) -> Any:
    budget[0] -= 1
    if budget[0] < 0:
        raise _Bad(f"expected at most {MAX_TREE_NODES} values in the config tree, found more")
    t = type(x)
    if t is str:
        if len(x) > MAX_TREE_STR:
            raise _Bad(f"expected str of at most {MAX_TREE_STR} chars, found {len(x)} chars")
        return x
    if t is int:
        if not -(2**63) <= x <= MAX_INT64:
            raise _Bad(f"expected int64, found {_describe(x)}")
        return x
    if t is bool:
        return x
    if t is float:
        if x != x:
            raise _Bad("expected a float that is not NaN, found nan")
        return x
    if t is dict:
        if depth >= MAX_TREE_DEPTH:
            raise _Bad(f"expected nesting depth <= {MAX_TREE_DEPTH}, found deeper")
        return _tree_map(x, depth + 1, budget)
    if t is tuple or t is list:
        if depth >= MAX_TREE_DEPTH:
            raise _Bad(f"expected nesting depth <= {MAX_TREE_DEPTH}, found deeper")
        out = []
        for i, item in enumerate(x):
            try:
                out.append(_tree_value(item, depth + 1, budget))
            except _Bad as e:
                e.parts.append(f"[{i}]")
                raise
        return out
    raise _Bad(f"expected str, int, float, bool, array or map, found {_describe(x)}")


def _tree_map(m: dict, depth: int, budget: list[int]) -> dict:
    out = {}
    for k, val in m.items():
        if type(k) is not str:
            raise _Bad(f"expected str keys, found key {_describe(k)}")
        if not 0 < len(k) <= MAX_TREE_KEY:
            raise _Bad(f"expected keys of 1..{MAX_TREE_KEY} chars, found key {_describe(k)}")
        try:
            out[k] = _tree_value(val, depth, budget)
        except _Bad as e:
            e.parts.append(f".{k}" if _SIMPLE_KEY(k) else f"[{k!r}]")
            raise
    return out


_SIMPLE_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*").fullmatch


@dataclass(frozen=True)
class _Compiled:
    cls: type
    fields: tuple[tuple[str, str, Callable[[Any], Any], bool, Any], ...]
    # key, attr, check, required, default (_MISSING: use the dataclass default)


_COMPILED: dict[str, _Compiled] = {}


def _struct_checker(name: str) -> Callable[[Any], Any]:
    def check(x: Any) -> Any:
        if type(x) is not dict:
            raise _Bad(f"expected map, found {_describe(x)}")
        return _decode_struct(_COMPILED[name], x)

    return check


def _list_checker(f: Field) -> Callable[[Any], tuple]:
    item = _struct_checker(f.sub)
    n_max = f.max_items

    def check(x: Any) -> tuple:
        t = type(x)
        if t is not tuple and t is not list:
            raise _Bad(f"expected array, found {_describe(x)}")
        if len(x) > n_max:
            raise _Bad(f"expected at most {n_max} items, found {len(x)}")
        out = []
        i = 0
        try:
            for i, it in enumerate(x):
                out.append(item(it))
        except _Bad as e:
            e.parts.append(f"[{i}]")
            raise
        return tuple(out)

    return check


def _optional_checker(f: Field) -> Callable[[Any], Any]:
    inner = _struct_checker(f.sub)

    def check(x: Any) -> Any:
        if x is None:
            return None
        return inner(x)

    return check


def _checker(f: Field) -> Callable[[Any], Any]:
    k = f.kind
    if k == "int":
        return _int_checker(f)
    if k == "float":
        return _float_checker(f)
    if k == "vec2":
        return _vec2
    if k == "str":
        return _str_checker(f)
    if k == "bool":
        return _bool
    if k == "struct":
        return _struct_checker(f.sub)
    if k == "optional":
        return _optional_checker(f)
    if k == "list":
        return _list_checker(f)
    if k == "tree":
        return _tree
    raise ValueError(f"field kind: unknown {k!r}")


def _default(cls: type, attr: str) -> Any:
    for df in dataclasses.fields(cls):
        if df.name == attr:
            if df.default is not dataclasses.MISSING:
                return df.default
            if df.default_factory is not dataclasses.MISSING:
                return _Factory(df.default_factory)
            return _MISSING
    raise ValueError(f"{cls.__name__}: no attribute {attr!r}")


class _Factory:
    __slots__ = ("make",)

    def __init__(self, make: Callable[[], Any]):
        self.make = make


def _compile() -> None:
    top_level = {m.struct for m in MESSAGES.values()}
    for s in STRUCTS.values():
        if s.name in top_level and {"type", "v"} & {f.key for f in s.fields}:
            raise ValueError(f"schema {s.name}: keys 'type' and 'v' are reserved")
        attrs = {f.name for f in dataclasses.fields(s.cls)}
        declared = {f.attr for f in s.fields}
        if attrs != declared:
            raise ValueError(f"schema {s.name}: fields {sorted(declared)} != {s.cls.__name__} "
                             f"attributes {sorted(attrs)}")
        rows = []
        for f in s.fields:
            d = _default(s.cls, f.attr)
            if not f.required and d is _MISSING:
                raise ValueError(f"schema {s.name}.{f.key}: optional field without a default")
            rows.append((f.key, f.attr, _checker(f), f.required, d))
        _COMPILED[s.name] = _Compiled(s.cls, tuple(rows))


def _decode_struct(c: _Compiled, m: dict) -> Any:
    kw = {}
    for key, attr, check, required, default in c.fields:
        x = m.get(key, _MISSING)
        if x is _MISSING:
            if required:
                e = _Bad("missing required field")
                e.parts.append(f".{key}")
                raise e
            kw[attr] = default.make() if type(default) is _Factory else default
            continue
        try:
            kw[attr] = check(x)
        except _Bad as e:
            e.parts.append(f".{key}")
            raise
    return c.cls(**kw)


_compile()


# --- decode -------------------------------------------------------------------------------

_unpackb = msgpack.unpackb


def _garbage(exc: Exception) -> str:
    """Stable wording for msgpack's parse failures (their texts vary across versions)."""
    text = str(exc)
    if isinstance(exc, msgpack.ExtraData):
        return "extra bytes after the first value"
    if isinstance(exc, msgpack.StackError):
        return "nesting deeper than msgpack's limit"
    if "incomplete" in text:
        return "truncated msgpack"
    if "map key" in text:
        return "a map key that is not str"
    return "invalid msgpack"


def _decode_full(data: bytes) -> Any:
    """The reference decoder: every check of the field tables, in table order, and the
    precise ``SchemaError`` of the first one that fails. ``decode`` takes a compiled
    fast path for well-formed messages and comes here for everything else."""
    t = type(data)
    if t is not bytes:
        if t is bytearray or t is memoryview:
            data = bytes(data)
        else:
            raise SchemaError("message", f"expected bytes, found {_describe(data)}")
    n = len(data)
    if n > MAX_MESSAGE_BYTES:
        raise SchemaError("message", f"expected at most {MAX_MESSAGE_BYTES} bytes, found {n}")
    try:
        top = _unpackb(data, raw=False, use_list=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types (ValueError subclasses, TypeError, ...)
        raise SchemaError("message", f"expected one msgpack map, found {_garbage(exc)}") from None
    if type(top) is not dict:
        raise SchemaError("message", f"expected map, found {_describe(top)}")
    name = top.get("type", _MISSING)
    if name is _MISSING:
        raise SchemaError("message.type", "missing required field")
    if type(name) is not str:
        raise SchemaError("message.type", f"expected str, found {_describe(name)}")
    mt = MESSAGES.get(name)
    if mt is None:
        raise SchemaError("message.type", f"expected one of {_TYPE_LIST}, found {_describe(name)}")
    v = top.get("v", _MISSING)
    if v is _MISSING:
        raise SchemaError(f"{name}.v", "missing required field")
    if type(v) is not int:
        raise SchemaError(f"{name}.v", f"expected int, found {_describe(v)}")
    if v != mt.version:
        raise SchemaError(f"{name}.v", f"expected supported version {mt.version}, found {_describe(v)[4:]}")
    try:
        return _decode_struct(_COMPILED[mt.struct], top)
    except _Bad as e:
        raise SchemaError(name + "".join(reversed(e.parts)), e.what) from None


# --- encode -------------------------------------------------------------------------------


def _to_wire(f: Field, x: Any) -> Any:
    """Domain value -> msgpack-ready value (numpy scalars become Python scalars)."""
    k = f.kind
    if k == "float":
        return float(x)
    if k == "vec2":
        return (float(x[0]), float(x[1])) if len(x) == 2 else tuple(x)
    if k == "int":
        return x if type(x) is bool else int(x)  # bools are left for the check to reject
    if k == "struct":
        return _struct_to_wire(STRUCTS[f.sub], x)
    if k == "optional":
        return None if x is None else _struct_to_wire(STRUCTS[f.sub], x)
    if k == "list":
        sub = STRUCTS[f.sub]
        out = []
        for i, it in enumerate(x):
            try:
                out.append(_struct_to_wire(sub, it))
            except _Bad as e:
                e.parts.append(f"[{i}]")
                raise
        return tuple(out)
    return x


def _struct_to_wire(s: Struct, obj: Any) -> dict:
    if type(obj) is not s.cls:
        raise _Bad(f"expected {s.cls.__name__}, found {type(obj).__name__}")
    out = {}
    for f in s.fields:
        try:
            out[f.key] = _to_wire(f, getattr(obj, f.attr))
        except _Bad as e:
            e.parts.append(f".{f.key}")
            raise
        except (TypeError, ValueError, IndexError) as exc:
            e = _Bad(f"cannot encode {type(getattr(obj, f.attr)).__name__} ({exc})")
            e.parts.append(f".{f.key}")
            raise e from None
    return out


def _field_encoder(f: Field) -> Callable[[Any], Any]:
    """Convert a domain value to its wire form and check it (one pass, for ``encode``)."""
    check = _checker(f)
    k = f.kind
    if k == "float":
        return lambda x: check(float(x))
    if k == "vec2":
        def vec(x: Any) -> tuple:
            if len(x) != 2:
                return check(tuple(x))
            return check((float(x[0]), float(x[1])))
        return vec
    if k == "int":
        return lambda x: check(x if type(x) is int or type(x) is bool else int(x))
    if k in ("struct", "optional", "list"):
        enc = _lazy_struct_encoder(f.sub)
        if k == "struct":
            return enc
        if k == "optional":
            return lambda x: None if x is None else enc(x)
        n_max = f.max_items

        def lst(x: Any) -> tuple:
            if len(x) > n_max:
                raise _Bad(f"expected at most {n_max} items, found {len(x)}")
            out = []
            for i, it in enumerate(x):
                try:
                    out.append(enc(it))
                except _Bad as e:
                    e.parts.append(f"[{i}]")
                    raise
            return tuple(out)
        return lst
    if k == "tree":
        return lambda x: (check(x), x)[1]
    return check


_STRUCT_ENCODERS: dict[str, Callable[[Any], dict]] = {}


def _lazy_struct_encoder(name: str) -> Callable[[Any], dict]:
    """Late binding: structs refer to structs defined after them."""

    def enc(obj: Any) -> dict:
        return _STRUCT_ENCODERS[name](obj)
    return enc


def _make_struct_encoder(s: Struct) -> Callable[[Any], dict]:
    cls = s.cls
    rows = tuple((f.key, f.attr, _field_encoder(f)) for f in s.fields)

    def enc(obj: Any) -> dict:
        if type(obj) is not cls:
            raise _Bad(f"expected {cls.__name__}, found {type(obj).__name__}")
        out = {}
        for key, attr, fenc in rows:
            x = getattr(obj, attr)
            try:
                out[key] = fenc(x)
            except _Bad as e:
                e.parts.append(f".{key}")
                raise
            except (TypeError, ValueError, IndexError, OverflowError) as exc:
                e = _Bad(f"cannot encode {type(x).__name__} ({exc})")
                e.parts.append(f".{key}")
                raise e from None
        return out

    return enc


for _s in STRUCTS.values():
    _STRUCT_ENCODERS[_s.name] = _make_struct_encoder(_s)

_packer_opts = {"use_bin_type": True, "use_single_float": False}


def _encode_full(msg: Any, validate: bool = True) -> bytes:
    """The reference encoder (``encode`` without its compiled fast path)."""
    name = _CLASS_TO_TYPE.get(type(msg))
    if name is None:
        raise SchemaError("message", f"expected a message ({', '.join(c.__name__ for c in _CLASS_TO_TYPE)}),"
                                     f" found {type(msg).__name__}")
    mt = MESSAGES[name]
    try:
        if validate:
            body = _STRUCT_ENCODERS[mt.struct](msg)
        else:
            body = _struct_to_wire(STRUCTS[mt.struct], msg)
    except _Bad as e:
        raise SchemaError(name + "".join(reversed(e.parts)), e.what) from None
    wire = {"type": name, "v": mt.version}
    wire.update(body)
    data = msgpack.packb(wire, **_packer_opts)
    if len(data) > MAX_MESSAGE_BYTES:
        raise SchemaError("message", f"expected at most {MAX_MESSAGE_BYTES} bytes, found {len(data)}")
    return data


# --- compiled fast paths ----------------------------------------------------------------
#
# ``decode`` and ``encode`` first try a function generated once, at import, from the same
# field tables: straight-line code per struct that reads each key once, checks exact types
# and bounds in one chained comparison, and builds the dataclass without its frozen
# ``__init__`` (``_mutable_twin``; no keyword dicts). It only ever *accepts* what the reference path accepts,
# with the same result: anything it is not sure about (a missing or mistyped field, an
# integer in a float field, a list instead of a tuple, a bound crossed, any exception)
# makes it give up, and the reference path above runs from the start and produces the
# accepted value or the precise ``SchemaError``. So the accepted set and every error
# message are those of the reference path by construction; ``tests/bus`` also compares the
# two paths on the golden vectors, the fuzz corpus and random messages.


class _Fallback(Exception):
    """Internal: the fast path gives up; the reference path decides."""


class _Consts:
    """Names for the constants of the generated code: exact literals for ints and finite
    floats (``repr`` round-trips), ``INF`` / ``NINF``, else a name bound in ``ns``."""

    def __init__(self, ns: dict, prefix: str):
        self.ns, self.prefix, self.n = ns, prefix, 0

    def __call__(self, value: Any) -> str:
        t = type(value)
        if t is int:
            return repr(value)
        if t is float:
            if value == math.inf:
                return "INF"
            if value == -math.inf:
                return "NINF"
            text = repr(value)
            if _isfinite(value) and float(text) == value:
                return f"({text})"
        self.n += 1
        name = f"K_{self.prefix}_{self.n}"
        self.ns[name] = value
        return name


def _nested_lines(f: Field, x: str, k: _Consts, ind: str, prefix: str, seq: str) -> list[str]:
    """Generated lines for a struct / optional / list field, calling the per-struct fast
    function ``prefix + f.sub`` (decode ``_fd_``, encode ``_fe_``); ``seq`` wraps a list's
    comprehension ("tuple([{}])" when decoding, "[{}]" when encoding); [] for other kinds."""
    call = f"{prefix}{f.sub}"
    if f.kind == "struct":
        return [f"{ind}{x} = {call}({x})"]
    if f.kind == "optional":
        return [f"{ind}if {x} is not None: {x} = {call}({x})"]
    if f.kind == "list":
        return [f"{ind}if type({x}) is not tuple or len({x}) > {k(f.max_items)}: raise F",
                f"{ind}{x} = " + seq.format(f"{call}(it) for it in {x}")]
    return []


def _fast_check(f: Field, x: str, k: _Consts, ind: str) -> list[str]:
    """Lines that ``raise F`` unless ``x`` is, in the common case, a valid value of an
    int, float, vec2, non-pattern str or bool field; ``[]`` for the other kinds.

    Floats: exact ``float``; the lower bound (``NINF <`` when there is none) also rejects
    NaN (every comparison with NaN is false), ``< INF`` (unless ``inf_ok``) +inf."""
    kind = f.kind
    if kind == "int":
        return [f"{ind}if type({x}) is not int or not {k(int(f.lo))} <= {x} <= {k(int(f.hi))}: raise F"]
    if kind == "float":
        lower = "NINF <" if f.lo is None else f"{k(float(f.lo))} {'<' if f.lo_open else '<='}"
        if f.hi is not None:  # a finite upper bound also excludes +inf
            upper = f" <= {k(float(f.hi))}"
        else:
            upper = "" if f.inf_ok else " < INF"
        return [f"{ind}if type({x}) is not float or not {lower} {x}{upper}: raise F"]
    if kind == "vec2":
        return [f"{ind}if type({x}) is not tuple or len({x}) != 2: raise F",
                f"{ind}{x}_0, {x}_1 = {x}",
                f"{ind}if type({x}_0) is not float or type({x}_1) is not float "
                f"or not (NINF < {x}_0 < INF and NINF < {x}_1 < INF): raise F"]
    if kind == "str" and not f.pattern:
        return [f"{ind}if type({x}) is not str or not {k(f.min_len)} <= len({x}) <= {k(f.max_len)}: raise F"]
    if kind == "bool":
        return [f"{ind}if type({x}) is not bool: raise F"]
    return []


def _mutable_twin(cls: type) -> type | None:
    """A plain class with the slots of the frozen slots dataclass ``cls`` (so the same
    memory layout), or None. The fast decoders fill an instance of it with ordinary
    attribute stores and then switch its ``__class__`` to ``cls`` (Python checks that the
    layouts match): an ordinary frozen ``cls`` object, equal to ``cls(...)`` with the same
    values, at a fraction of the cost of the frozen ``__init__`` (one ``object.__setattr__``
    call per field)."""
    names = tuple(f.name for f in dataclasses.fields(cls))
    if tuple(getattr(cls, "__slots__", ())) != names or hasattr(cls, "__post_init__") or \
            not all(f.init for f in dataclasses.fields(cls)):
        return None
    twin = type(f"_{cls.__name__}Twin", (), {"__slots__": names})
    try:
        object.__new__(twin).__class__ = cls
    except TypeError:  # pragma: no cover
        return None
    return twin


def _gen_fast_decoder(s: Struct, ns: dict) -> str:
    """Source of ``_fd_<name>(m)``: the fast decoder of struct ``s`` (map -> dataclass)."""
    k = _Consts(ns, f"d_{s.name}")
    by_attr: dict[str, str] = {}
    body = ["    if type(m) is not dict: raise F", "    g = m.get"]
    for i, f in enumerate(s.fields):
        x = f"x{i}"
        by_attr[f.attr] = x
        body.append(f"    {x} = g({f.key!r}, MISSING)")
        ind = "    "
        if not f.required:
            d = _default(s.cls, f.attr)
            body.append(f"    if {x} is MISSING: {x} = {k(d.make) + '()' if type(d) is _Factory else k(d)}")
            body.append("    else:")
            ind = "        "
        lines = _fast_check(f, x, k, ind)
        if not lines:
            lines = _nested_lines(f, x, k, ind, "_fd_", "tuple([{}])")
        if not lines:  # str with a pattern, tree: the reference checker (raises _Bad)
            lines = [f"{ind}{x} = {k(_checker(f))}({x})"]
        body.extend(lines)
    twin = _mutable_twin(s.cls)
    if twin is not None:
        body.append(f"    o = NEW({k(twin)})")
        body.extend(f"    o.{df.name} = {by_attr[df.name]}" for df in dataclasses.fields(s.cls))
        body.append(f"    o.__class__ = {k(s.cls)}")
    else:  # pragma: no cover -- every message class is a plain frozen slots dataclass
        body.append(f"    o = NEW({k(s.cls)})")
        for df in dataclasses.fields(s.cls):
            body.append(f"    {k(s.cls.__dict__[df.name].__set__)}(o, {by_attr[df.name]})")
    body.append("    return o")
    return f"def _fd_{s.name}(m):\n" + "\n".join(body) + "\n"


def _gen_fast_encoder(s: Struct, ns: dict, top: MessageType | None) -> str:
    """Source of ``_fe_<name>(o)`` (``_fet_<name>`` with ``top``: the whole message map,
    ``type`` and ``v`` first): dataclass -> checked msgpack-ready map, packing to the
    bytes of what the reference encoders build for a valid value."""
    k = _Consts(ns, f"e{'t' if top else ''}_{s.name}")
    body = [f"    if type(o) is not {k(s.cls)}: raise F"]
    items = [f"'type': {top.type!r}", f"'v': {k(top.version)}"] if top else []
    for i, f in enumerate(s.fields):
        x = f"x{i}"
        body.append(f"    {x} = o.{f.attr}")
        lines = _fast_check(f, x, k, "    ")
        if not lines:
            lines = _nested_lines(f, x, k, "    ", "_fe_", "[{}]")
        if not lines:  # str with a pattern, tree: the reference checker; the value goes out as is
            lines = [f"    {k(_checker(f))}({x})"]
        body.extend(lines)
        items.append(f"{f.key!r}: {x}")
    body.append("    return {" + ", ".join(items) + "}")
    return f"def _fe{'t' if top else ''}_{s.name}(o):\n" + "\n".join(body) + "\n"


def _compile_fast() -> tuple[dict[str, tuple[Callable[[dict], Any], int]], dict[type, Callable[[Any], dict]], dict]:
    ns: dict[str, Any] = {"F": _Fallback, "MISSING": _MISSING, "NEW": object.__new__,
                          "INF": math.inf, "NINF": -math.inf}
    src = []
    for s in STRUCTS.values():
        src.append(_gen_fast_decoder(s, ns))
        src.append(_gen_fast_encoder(s, ns, None))
    for m in MESSAGES.values():
        src.append(_gen_fast_encoder(STRUCTS[m.struct], ns, m))
    text = "\n".join(src)
    exec(compile(text, "<bus.schema fast paths>", "exec"), ns)
    ns["__source__"] = text
    dec = {name: (ns[f"_fd_{m.struct}"], m.version) for name, m in MESSAGES.items()}
    enc = {STRUCTS[m.struct].cls: ns[f"_fet_{m.struct}"] for m in MESSAGES.values()}
    return dec, enc, ns


_FAST_DECODE, _FAST_ENCODE, _FAST_NS = _compile_fast()
_fast_decode_get = _FAST_DECODE.get
_fast_encode_get = _FAST_ENCODE.get
_local = threading.local()


def _packer() -> Any:
    """This thread's reusable ``msgpack.Packer`` (same options as ``_packer_opts``)."""
    p = _local.__dict__.get("packer")
    if p is None:
        p = _local.packer = msgpack.Packer(**_packer_opts)
    return p


def decode(data: bytes) -> Any:
    """Decode one message (``bytes``, ``bytearray`` or ``memoryview``) into its frozen
    dataclass (``Observation``, ``Decision``, ``Packet``, ``Hello``, ...).

    Raises ``SchemaError`` (and nothing else) naming the field path and what was wrong.
    """
    if type(data) is bytes and len(data) <= MAX_MESSAGE_BYTES:
        try:
            top = _unpackb(data, raw=False, use_list=False, strict_map_key=True)
            if type(top) is dict:
                name = top.get("type")
                fast = _fast_decode_get(name) if type(name) is str else None
                if fast is not None:
                    v = top.get("v")
                    if type(v) is int and v == fast[1]:
                        return fast[0](top)
        except Exception:  # noqa: BLE001 -- anything unusual: the reference path decides
            pass
    return _decode_full(data)


def encode(msg: Any, *, validate: bool = True) -> bytes:
    """Encode a message dataclass into msgpack bytes (float64 vectors, field order as in
    ``bus/SCHEMA.md``). With ``validate`` (default) the value is checked by the decoder's
    rules first, so an encoder never emits what a decoder rejects: ``SchemaError``."""
    fast = _fast_encode_get(type(msg))
    if fast is not None:
        try:
            data = _packer().pack(fast(msg))
        except Exception:  # noqa: BLE001 -- anything unusual: the reference path decides
            return _encode_full(msg, validate)
        if len(data) <= MAX_MESSAGE_BYTES:
            return data
    return _encode_full(msg, validate)


FRAME_CRC_BYTES = 4


def encode_frame(msg: Any) -> bytes:
    """An acoustic-modem frame: ``encode(msg)`` followed by its CRC-32 (zlib polynomial,
    4 bytes little-endian), the frame check sequence every acoustic modem appends. The
    world's channel sizes and corrupts frames, not bare messages (``bus/SCHEMA.md`` §8)."""
    data = encode(msg)
    return data + struct.pack("<I", zlib.crc32(data))


def decode_frame(data: bytes) -> Any:
    """Check a frame's CRC-32, then ``decode`` its message. A frame with flipped bytes is
    rejected with ``SchemaError`` at ``frame.crc`` (or ``frame`` when too short)."""
    if type(data) is not bytes:
        if isinstance(data, (bytearray, memoryview)):
            data = bytes(data)
        else:
            raise SchemaError("frame", f"expected bytes, found {_describe(data)}")
    if len(data) <= FRAME_CRC_BYTES:
        raise SchemaError("frame", f"expected more than {FRAME_CRC_BYTES} bytes, found {len(data)}")
    body, tail = data[:-FRAME_CRC_BYTES], data[-FRAME_CRC_BYTES:]
    want = zlib.crc32(body)
    got = struct.unpack("<I", tail)[0]
    if want != got:
        raise SchemaError("frame.crc", f"expected 0x{want:08x} (CRC-32 of the message), found 0x{got:08x}")
    return decode(body)


# --- documentation ------------------------------------------------------------------------

TABLE_HEADER = ("key", "field", "msgpack type", "unit", "range", "required", "default", "meaning")


def _default_text(s: Struct, f: Field) -> str:
    if f.required:
        return "-"
    d = _default(s.cls, f.attr)
    if type(d) is _Factory:
        return "all defaults"
    if d is None:
        return "nil"
    if d == ():
        return "[]"
    if type(d) is bool:
        return "true" if d else "false"
    if type(d) is float and d == math.inf:
        return "+inf"
    if type(d) is str:
        return f'"{d}"'
    return repr(d)


def describe() -> dict[str, list[tuple[str, ...]]]:
    """The field tables: struct name -> rows of ``TABLE_HEADER`` strings (the source of the
    tables in ``bus/SCHEMA.md``)."""
    out = {}
    for s in STRUCTS.values():
        rows = []
        for f in s.fields:
            rows.append((f.key, f.attr, f.msgpack_type(), f.unit or "-", f.range_text(),
                         "yes" if f.required else "no", _default_text(s, f), f.doc))
        out[s.name] = rows
    return out


def markdown_tables() -> dict[str, str]:
    """Markdown text of each field table, as it appears in ``bus/SCHEMA.md``."""
    out = {}
    for name, rows in describe().items():
        lines = ["| " + " | ".join(TABLE_HEADER) + " |",
                 "|" + "|".join("---" for _ in TABLE_HEADER) + "|"]
        for r in rows:
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in r) + " |")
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
    import sys

    if sys.argv[1:2] == ["--update"]:
        with open(sys.argv[2], encoding="utf-8") as fh:
            doc = fh.read()
        with open(sys.argv[2], "w", encoding="utf-8") as fh:
            fh.write(update_doc(doc))
    else:
        for _name, _table in markdown_tables().items():
            print(f"<!-- fields:{_name} -->\n{_table}\n")
