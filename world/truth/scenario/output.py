"""The resolved scenario written out: a plain mapping, its digest and its TOML text (the run
directory's ``scenario.toml``, which :func:`~world.truth.scenario.load_scenario` reads back to
the same scenario)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

import tomli_w


def _to_plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _to_plain(v) for f in dataclasses.fields(x) if (v := getattr(x, f.name)) is not None}
    if isinstance(x, (tuple, list)):
        return [_to_plain(v) for v in x]
    return x


def scenario_to_dict(s) -> dict:
    """The scenario as a plain, TOML-safe mapping (tables, lists, numbers, strings,
    booleans; ``None`` fields omitted). ``parse_scenario(scenario_to_dict(s)) == s``."""
    return _to_plain(s)


def canonical_json(mapping: dict) -> str:
    """A plain mapping as compact JSON with sorted keys (what :func:`digest` hashes)."""
    return json.dumps(mapping, sort_keys=True, separators=(",", ":"), allow_nan=False)


def digest(s) -> str:
    """A stable SHA-256 hex digest of the resolved scenario ``s`` (or of its
    :func:`scenario_to_dict` mapping): of its :func:`canonical_json`."""
    return hashlib.sha256(canonical_json(s if isinstance(s, dict) else scenario_to_dict(s)).encode()).hexdigest()


def dumps_toml(mapping: dict, *, header: str = "") -> str:
    """A plain mapping (as :func:`scenario_to_dict` returns) as TOML text (``tomli_w``),
    after ``header`` as comment lines."""
    comment = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    return comment + tomli_w.dumps(mapping)
