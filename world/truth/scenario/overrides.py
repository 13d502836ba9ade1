"""Overrides: ``--set KEY=VALUE`` entries applied to a scenario mapping before it is
validated, and the command line's shorthands (``--controller``, ``--seed``, ``--duration``)
as the entries they stand for. A key is checked against the model (so a key the file leaves
at its default can be set); its value is validated with the rest by the loader."""

from __future__ import annotations

import copy
import dataclasses
import json
import tomllib
import types
import typing
from typing import Any

from bus.declare import hints, join, show, unknown_key
from world.errors import ScenarioError
from world.truth.scenario.model import Scenario


def shorthand_overrides(overrides: typing.Sequence[str] = (), *, controller: str | None = None,
                        seed: int | None = None, duration_s: float | None = None) -> list[str]:
    """``overrides`` plus the command line's shorthands (``--controller``, ``--seed``,
    ``--duration``) as the ``--set`` entries they stand for."""
    extra = list(overrides)
    if controller is not None:
        extra.append(f"agent.controller={json.dumps(controller)}")
    if seed is not None:
        extra.append(f"seed={int(seed)}")
    if duration_s is not None:
        extra.append(f"duration_s={float(duration_s)!r}")
    return extra


def parse_value(text: str) -> Any:
    """A ``--set`` / ``--vary`` value: a TOML value (``0.3``, ``true``, ``[1, 2]``,
    ``"lloyd"``), falling back to the bare string (``lloyd``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _check_path(parts: list[str]) -> None:
    """Check the key path ``parts`` against the schema (not the file, so keys the
    file leaves at their defaults can be overridden)."""
    tp: Any = Scenario
    done: list[str] = []
    for part in parts:
        where = ".".join(done)
        if typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            if not part.isdigit():
                raise ScenarioError(f"{join(where, part)}: unknown key, expected an array index for {where}",
                                    key=join(where, part))
            tp = args[0]
        elif dataclasses.is_dataclass(tp):
            names = [f.name for f in dataclasses.fields(tp)]
            if part not in names:
                raise ScenarioError(str(err := unknown_key(where, part, names)), key=err.key)
            tp = hints(tp)[part]
            if typing.get_origin(tp) in (typing.Union, types.UnionType):
                members = [m for m in typing.get_args(tp) if m is not type(None)]
                tp = members[0] if len(members) == 1 else tp
        else:
            raise ScenarioError(f"{join(where, part)}: unknown key, {where} is not a table",
                                key=join(where, part))
        done.append(part)


def apply_override(mapping: dict, text: str) -> dict:
    """A copy of ``mapping`` with one ``KEY=VALUE`` override applied: ``KEY`` a dotted path in
    the schema (an integer part indexes an array of tables, ``obstacles.0.radius_m``), ``VALUE`` a
    TOML value or a bare string, validated later by :func:`parse_scenario`."""
    if "=" not in text:
        raise ScenarioError(f"--set: expected KEY=VALUE, found {text!r}", key=None)
    key, raw = text.split("=", 1)
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ScenarioError(f"--set: expected KEY=VALUE with a dotted KEY, found {text!r}")
    _check_path(parts)
    value = parse_value(raw.strip())
    out = copy.deepcopy(mapping)
    node: Any = out
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if isinstance(node, list):
            idx = int(part)
            if idx > len(node):
                raise ScenarioError(f"{key}: expected an index in [0, {len(node)}] of {'.'.join(parts[:i])} "
                                    f"({len(node)} appends an entry), found {idx}", key=key)
            if idx == len(node):
                node.append({})
            if last:
                node[idx] = value
            node = node[idx]
            continue
        if last:
            node[part] = value
            break
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = [] if parts[i + 1].isdigit() else {}
        elif not isinstance(nxt, (dict, list)):
            raise ScenarioError(f"{'.'.join(parts[: i + 1])}: expected a table, found {show(nxt)}",
                                key=".".join(parts[: i + 1]))
        node = nxt
    return out
