"""The loader: a TOML file or mapping -> a validated :class:`Scenario`; the fields'
declarations (``bus.declare``) drive the validation (one-line errors, "did you mean"), and
the swarm's per-agent forms are resolved to their N values first."""

from __future__ import annotations

import functools
import tomllib
import typing
from pathlib import Path

import numpy as np

from bus.declare import FieldError, build, convert, describe, show
from world.errors import ScenarioError
from world.truth.scenario.presets import PRESETS, with_preset
from world.truth.scenario.model import PER_AGENT_KEYS, Scenario, Swarm
from world.truth.scenario.overrides import apply_override


def _as_scenario_error(fn):
    """``fn()``, a ``FieldError`` raised as the :class:`ScenarioError` of its key."""
    try:
        return fn()
    except FieldError as err:
        raise ScenarioError(str(err), key=err.key) from None


def _scenario_errors(fn):
    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        return _as_scenario_error(functools.partial(fn, *args, **kwargs))
    return wrapped


PER_AGENT_FORMS = ("pattern", "linspace", "uniform", "choice")
_FORMS_TEXT = "{pattern = [...]}, {linspace = [a, b]}, {uniform = [low, high]}, {choice = [...]}"
_PARAMS_STREAM = 4  # the root SeedSequence's child for the per-agent draws (the package docstring, "Seeds")


def per_agent_stream(seed: int, key: str) -> np.random.SeedSequence:
    """The seed stream of the per-agent draws of ``swarm.<key>`` (docs/scenarios.md "Seeds"): child
    ``[4]`` of ``SeedSequence(seed)``, then its child ``PER_AGENT_KEYS.index(key)``."""
    root = np.random.SeedSequence(seed, spawn_key=(_PARAMS_STREAM,))
    return root.spawn(len(PER_AGENT_KEYS))[PER_AGENT_KEYS.index(key)]


@_scenario_errors
def per_agent_values(spec: dict, n: int, seed: int, key: str) -> tuple[float, ...]:
    """The N values of the per-agent form ``spec`` for ``swarm.<key>`` (docs/scenarios.md "Per-agent
    lists"), every given number checked against the key's limits (those of ``VehicleParams``); the
    draws from :func:`per_agent_stream`."""
    path = f"swarm.{key}"
    meta = dict(Swarm.__dataclass_fields__[key].metadata)
    if len(spec) != 1 or next(iter(spec)) not in PER_AGENT_FORMS:
        raise ScenarioError(f"{path}: expected a list of {n} values or one table of {_FORMS_TEXT}, found "
                            f"{show(spec, tables=True)}", key=path)
    form, value = next(iter(spec.items()))
    where = f"{path}.{form}"
    if form in ("pattern", "choice"):
        values = convert(tuple[float, ...], value, where, meta)
        if not values:
            raise ScenarioError(f"{where}: expected a non-empty list of {describe(float, meta, plural=True)}, "
                                f"found []", key=where)
        if form == "pattern":
            return tuple(values[i % len(values)] for i in range(n))
        picks = np.random.default_rng(per_agent_stream(seed, key)).integers(0, len(values), size=n)
        return tuple(values[int(j)] for j in picks)
    lo, hi = convert(tuple[float, float], value, where, meta)
    if form == "linspace":
        return tuple(float(x) for x in np.linspace(lo, hi, n))
    if lo > hi:
        raise ScenarioError(f"{where}: expected [low, high] with low <= high, found {show(value)}", key=where)
    return tuple(float(x) for x in np.random.default_rng(per_agent_stream(seed, key)).uniform(lo, hi, size=n))


def _resolve_per_agent_forms(mapping: dict) -> dict:
    """``mapping`` with every per-agent form under ``swarm`` replaced by its N values (a copy;
    ``mapping`` itself if there is none). ``swarm.n`` and ``seed`` are read (and validated)
    first, as the parser would."""
    swarm = mapping.get("swarm")
    if not isinstance(swarm, dict) or not any(isinstance(swarm.get(k), dict) for k in PER_AGENT_KEYS):
        return mapping

    def scalar(fields: dict, table: dict, name: str, path: str) -> int:
        f = fields[name]
        return convert(int, table.get(name, f.default), path, dict(f.metadata))

    n = scalar(Swarm.__dataclass_fields__, swarm, "n", "swarm.n")
    seed = scalar(Scenario.__dataclass_fields__, mapping, "seed", "seed")
    out = dict(mapping)
    out["swarm"] = {k: (list(per_agent_values(v, n, seed, k)) if k in PER_AGENT_KEYS and isinstance(v, dict) else v)
                    for k, v in swarm.items()}
    return out


def parse_scenario(mapping: dict, *, source: str | None = None) -> Scenario:
    """Validate a TOML-like mapping into a :class:`Scenario`; :class:`ScenarioError` on the
    first problem."""
    if not isinstance(mapping, dict):
        raise ScenarioError(f"scenario: expected a table, found {show(mapping)}", source=source)
    preset = mapping.get("preset", "defaults")
    if not isinstance(preset, str) or preset not in PRESETS:  # checked before its values are merged in
        raise ScenarioError(f"preset: expected one of {', '.join(map(repr, PRESETS))}, found {show(preset)}",
                            key="preset", source=source)
    mapping = with_preset(mapping, preset)
    try:
        return _as_scenario_error(lambda: build(Scenario, _resolve_per_agent_forms(mapping), ""))
    except ScenarioError as err:
        err.source = source
        raise


def load_scenario(path: str | Path, overrides: typing.Sequence[str] = ()) -> Scenario:
    """Read the TOML file ``path``, apply ``--set KEY=VALUE`` ``overrides`` in order
    (see :func:`apply_override`) and validate."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            mapping = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path.name}: expected valid TOML, found a syntax error ({exc})",
                            source=str(path)) from exc
    except OSError as exc:  # missing, a directory, unreadable
        raise ScenarioError(f"{path}: expected a readable scenario file, found {(exc.strerror or str(exc)).lower()}",
                            source=str(path)) from None
    for text in overrides:
        try:
            mapping = apply_override(mapping, text)
        except ScenarioError as err:
            err.source = str(path)
            raise
    return parse_scenario(mapping, source=str(path))
