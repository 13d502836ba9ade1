"""Validation of frozen parameter dataclasses from their field metadata.

The metadata convention is shared with ``agent.params`` / ``world.truth.scenario``: ``min`` /
``max`` (inclusive unless ``min_exclusive`` / ``max_exclusive``), ``choices``. Types are
taken from the (string) annotations ``float``, ``int``, ``bool`` and ``str``; other
annotations are checked by the owning module.
"""

from __future__ import annotations

import dataclasses
import math

from faults.errors import FaultConfigError

_TYPE_NAMES = {"float": "a number", "int": "an integer", "bool": "a boolean", "str": "a string"}
_TYPES = {"float": (int, float), "int": int, "bool": bool, "str": str}


def _type_ok(annotation: str, value: object) -> bool:
    """``value`` fits ``annotation`` (a bool is not a number); other annotations: True."""
    kind = _TYPES.get(annotation)
    return kind is None or (isinstance(value, kind) and (annotation == "bool") == isinstance(value, bool))


def validate_fields(obj: object, path: str) -> None:
    """Check every field of dataclass ``obj`` against its metadata.

    Raises ``FaultConfigError`` naming ``<path>.<field>`` on the first violation.
    Numbers must be finite.
    """
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        value = getattr(obj, f.name)
        where = f"{path}.{f.name}"
        annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        if not _type_ok(annotation, value):
            raise FaultConfigError(where, _TYPE_NAMES[annotation], value)
        meta = f.metadata
        if "choices" in meta and value not in meta["choices"]:
            raise FaultConfigError(where, "one of " + ", ".join(repr(c) for c in meta["choices"]), value)
        if annotation in ("float", "int"):
            if not math.isfinite(value):
                raise FaultConfigError(where, "a finite number", value)
            lo, lo_x = meta.get("min", -math.inf), meta.get("min_exclusive", False)
            hi, hi_x = meta.get("max", math.inf), meta.get("max_exclusive", False)
            if value < lo or (lo_x and value == lo):
                raise FaultConfigError(where, f"{'>' if lo_x else '>='} {lo}", value)
            if value > hi or (hi_x and value == hi):
                raise FaultConfigError(where, f"{'<' if hi_x else '<='} {hi}", value)
