"""Field declarations and the one validator that reads them.

Every parameter dataclass of the package (``agent.params``, ``faults.channel``,
``faults.process``, ``world.truth.scenario``) declares its fields with :func:`declare`: a
default, a ``doc``, a ``unit`` and the limits, kept in the field's metadata. The same
metadata drives both ways a value is checked, so a rule is written once:

- :func:`build` turns a mapping (a TOML table) into the dataclass, walking the fields' type
  hints; an unknown key gets a "did you mean" suggestion.
- :func:`check` checks a dataclass built in Python (``ChannelParams(dropout=1.5)``) against
  the same declarations.

Type rules (value -> Python): ``float``: an integer or a float (not a boolean), finite;
``int``: an integer (not a boolean, not a float); ``bool``; ``str``; ``Literal[...]``: one
of the listed values; ``tuple[X, ...]`` / ``tuple[X, Y]``: an array (of any length / of that
length); a nested dataclass: a table (or, in :func:`check`, an instance); ``A | B``: the
member whose shape fits the value (array, table or scalar); ``X | None``: ``None`` means
"key absent" (TOML has no null).

Limits: ``min`` / ``max`` (inclusive unless ``min_exclusive`` / ``max_exclusive``) apply to
every number of the field, also the elements of a list; ``choices`` applies to strings.
A violation raises :class:`FieldError`, whose message names the key path, the expected and
the found value: ``faults.channel.dropout: expected a number in [0, 1], found 1.5``.

It imports only the standard library, so every package may use it (docs/architecture.md, "Layers").
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import types
import typing
from typing import Any, Literal

__all__ = ["declare", "FieldError", "build", "check", "convert", "describe", "show", "num", "unknown_key"]


def declare(default: Any = dataclasses.MISSING, doc: str = "", unit: str = "", *,
            factory: Any = dataclasses.MISSING, **limits: Any) -> Any:
    """A dataclass field with its documentation (``doc``, ``unit``) and limits (``min``,
    ``max``, ``min_exclusive``, ``max_exclusive``, ``choices``) in its metadata; ``factory``
    instead of ``default`` for a nested dataclass."""
    meta = {"doc": doc, "unit": unit, **limits}
    if factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


class FieldError(ValueError):
    """One bad value: ``"<key>: expected <expected>, found <found>"`` (the found value as
    TOML spells it, :func:`show`); ``message`` replaces the text when the problem is not a
    value (an unknown key). The parts are kept as attributes."""

    def __init__(self, key: str, expected: str, found: Any, *, message: str | None = None) -> None:
        self.key, self.expected, self.found = key, expected, found
        super().__init__(message if message is not None else f"{key}: expected {expected}, found {show(found)}")


# ----------------------------------------------------------------------------- words

def num(x: float | int) -> str:
    """A number as a person writes it: ``1500``, not ``1500.0``."""
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def show(value: Any, limit: int = 60, *, tables: bool = False) -> str:
    """A found value as the user wrote it (TOML spelling, strings quoted); a table is
    ``a table`` unless ``tables`` (then ``{k = v, ...}``); long lists are cut at ``limit``."""
    if value is None:
        return "nothing"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("nan" if math.isnan(value) else
                                                         ("inf" if value > 0 else "-inf"))
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, dict):
        if not tables:
            return "a table"
        text = "{" + ", ".join(f"{_key(k)} = {show(v, 10**9, tables=True)}" for k, v in value.items()) + "}"
        return text if len(text) <= limit else text[: limit - 4] + " ...}"
    if isinstance(value, (list, tuple)):
        text = "[" + ", ".join(show(v, tables=tables) for v in value) + "]"
        return text if len(text) <= limit else text[: limit - 4] + " ...]"
    return repr(value)


def _key(k: Any) -> str:
    k = str(k)
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def _range_text(meta: dict) -> str:
    lo, hi = meta.get("min"), meta.get("max")
    lo_x, hi_x = meta.get("min_exclusive", False), meta.get("max_exclusive", False)
    if lo is not None and hi is not None:
        return f" in {'(' if lo_x else '['}{num(lo)}, {num(hi)}{')' if hi_x else ']'}"
    if lo is not None:
        return f" {'>' if lo_x else '>='} {num(lo)}"
    if hi is not None:
        return f" {'<' if hi_x else '<='} {num(hi)}"
    return ""


_NOUNS = {float: ("number", "numbers"), int: ("integer", "integers"),
          bool: ("boolean", "booleans"), str: ("string", "strings")}


def describe(tp: Any, meta: dict, plural: bool = False) -> str:
    """The expected value of type ``tp`` with limits ``meta``, in words."""
    origin = typing.get_origin(tp)
    if tp is type(None):
        return "nothing"
    if origin in (typing.Union, types.UnionType):
        members = [m for m in typing.get_args(tp) if m is not type(None)]
        return " or ".join(describe(m, meta, plural) for m in members)
    if origin is Literal:
        return " or ".join(show(a) for a in typing.get_args(tp))
    if dataclasses.is_dataclass(tp):
        return "tables" if plural else "a table"
    if origin is tuple:
        args = typing.get_args(tp)
        var = len(args) == 2 and args[1] is Ellipsis  # tuple[X, ...]: any length
        inner = describe(args[0], meta, plural=True) if var or (args and all(a is args[0] for a in args)) else "values"
        count = "" if var else f"{len(args)} "
        return f"lists of {count}{inner}" if plural else f"a list of {count}{inner}"
    if tp in _NOUNS:
        one, many = _NOUNS[tp]
        if tp is str and meta.get("choices"):
            return "one of " + ", ".join(repr(c) for c in meta["choices"])
        if tp in (float, int):
            rng = _range_text(meta)
            finite = "finite " if tp is float and " in " not in rng else ""
            if plural:
                return f"{finite}{many}{rng}"
            return f"a {finite}number{rng}" if tp is float else f"an integer{rng}"
        return many if plural else f"a {one}"
    return getattr(tp, "__name__", str(tp))


def _fail(path: str, tp: Any, meta: dict, value: Any) -> FieldError:
    return FieldError(path, describe(tp, meta), value)


def join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def unknown_key(path: str, key: str, known: list[str]) -> FieldError:
    """``<path>.<key>: unknown key, did you mean ...?`` (or the known keys)."""
    full = join(path, key)
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}?" if close else "expected one of: " + ", ".join(known)
    return FieldError(full, hint, key, message=f"{full}: unknown key, {hint}")


# ----------------------------------------------------------------------------- the validator

@functools.cache
def hints(cls) -> dict[str, Any]:
    """The resolved type hints of dataclass ``cls`` (cached: they do not change)."""
    return typing.get_type_hints(cls)


def _in_range(x: float, meta: dict) -> bool:
    lo, hi = meta.get("min"), meta.get("max")
    return not ((lo is not None and (x < lo or (meta.get("min_exclusive") and x == lo)))
                or (hi is not None and (x > hi or (meta.get("max_exclusive") and x == hi))))


def _shape_of(value: Any) -> str:
    if isinstance(value, dict) or (dataclasses.is_dataclass(value) and not isinstance(value, type)):
        return "table"
    if isinstance(value, (list, tuple)):
        return "array"
    return "scalar"


def _shape_of_type(tp: Any) -> str:
    if dataclasses.is_dataclass(tp):
        return "table"
    if typing.get_origin(tp) is tuple:
        return "array"
    return "scalar"


def convert(tp: Any, value: Any, path: str, meta: dict) -> Any:
    """``value`` at key path ``path`` as type ``tp`` (the module docstring's rules), or a
    :class:`FieldError`."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [m for m in typing.get_args(tp) if m is not type(None)]
        if value is None and len(members) < len(typing.get_args(tp)):
            return None
        fitting = [m for m in members if _shape_of_type(m) == _shape_of(value)]
        if len(fitting) == 1:
            try:
                return convert(fitting[0], value, path, meta)
            except FieldError as err:
                if len(members) == 1 or err.key != path:
                    raise
                raise _fail(path, tp, meta, value) from None
        for m in fitting:
            try:
                return convert(m, value, path, meta)
            except FieldError:
                continue
        raise _fail(path, tp, meta, value)
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in typing.get_args(tp)):
            return value
        raise _fail(path, tp, meta, value)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            check(value, path)
            return value
        if not isinstance(value, dict):
            raise _fail(path, tp, meta, value)
        return build(tp, value, path)
    if origin is tuple:
        args = typing.get_args(tp)
        var = len(args) == 2 and args[1] is Ellipsis
        if not isinstance(value, (list, tuple)) or (not var and len(value) != len(args)):
            raise _fail(path, tp, meta, value)
        elems = [args[0]] * len(value) if var else list(args)
        return tuple(convert(et, v, f"{path}[{i}]", meta) for i, (et, v) in enumerate(zip(elems, value)))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _fail(path, tp, meta, value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int) or not _in_range(value, meta):
            raise _fail(path, tp, meta, value)
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(x := float(value)) \
                or not _in_range(x, meta):
            raise _fail(path, tp, meta, value)
        return x
    if tp is str:
        if not isinstance(value, str) or (meta.get("choices") and value not in meta["choices"]):
            raise _fail(path, tp, meta, value)
        return value
    raise TypeError(f"{path}: unsupported field type {tp!r}")  # a programming error, not input


def build(cls: type, mapping: dict, path: str = "") -> Any:
    """The dataclass ``cls`` from ``mapping`` (keys below ``path``): every key known, every
    value converted (:func:`convert`); a field left out keeps its default. A check of the
    class's own ``__post_init__`` (a ``TypeError`` or ``ValueError`` that is no
    :class:`FieldError`) is reported at ``path``."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    types_ = hints(cls)
    for key in mapping:
        if key not in fields:
            raise unknown_key(path, key, list(fields))
    kwargs = {}
    for name, f in fields.items():
        if name in mapping:
            kwargs[name] = convert(types_[name], mapping[name], join(path, name), dict(f.metadata))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise FieldError(join(path, name), describe(types_[name], dict(f.metadata)), None)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        if hasattr(err, "key"):  # a FieldError, or an error of a layer above that names its own key
            raise
        raise FieldError(path, "", None, message=f"{path or cls.__name__}: {err}") from err


def check(obj: Any, path: str) -> None:
    """Check every field of the dataclass instance ``obj`` against its declaration, with the
    rules of :func:`convert`; the first violation raises a :class:`FieldError` at
    ``<path>.<field>``."""
    types_ = hints(type(obj))
    for f in dataclasses.fields(obj):
        convert(types_[f.name], getattr(obj, f.name), join(path, f.name), f.metadata)
