"""Scenarios: TOML -> frozen, validated dataclasses.

One generic mechanism validates everything: :func:`parse_scenario` walks the
dataclass tree below :class:`Scenario` using the fields' type hints and metadata.

Type rules (TOML value -> Python):

- ``float``: a TOML integer or float (not a boolean), finite; ``int``: a TOML
  integer (not a boolean, not a float); ``bool``: ``true``/``false``; ``str``;
  ``Literal[...]``: one of the listed values.
- ``tuple[X, ...]`` / ``tuple[X, Y]``: a TOML array (of any length / of that length).
- a nested dataclass: a TOML table; ``tuple[D, ...]`` of a dataclass: an array of
  tables (``[[obstacles]]``).
- ``A | B``: the member whose shape fits the value (array, table or scalar);
  ``X | None``: ``None`` means "key absent" (TOML has no null).

Field metadata (see ``agent/params.py``): ``min`` / ``max`` (inclusive unless
``min_exclusive`` / ``max_exclusive``) apply to every number of the field, also the
elements of a list; ``choices`` applies to strings; ``unit`` and ``doc`` document.
An unknown key, a wrong type, an out-of-range value or a NaN raises
:class:`~world.errors.ScenarioError` naming the key path, the expected and the found
value; unknown keys get a "did you mean" suggestion.

Seeds: :func:`seed_streams` spawns the run's ``numpy.random.SeedSequence(seed)``
into 4 children, in this order: ``[0]`` start positions, ``[1]`` acoustic channel,
``[2]`` process faults, ``[3]`` agents; child ``[3]`` is spawned again into N
children, one per agent (agent i gets ``agents[i]``). A fifth child ``[4]`` (spawn key
``(4,)``, so the first four are the same with or without it) draws the per-agent swarm
lists given as a seeded distribution (:func:`per_agent_values`), one grandchild per key in
the order of ``PER_AGENT_KEYS``.

Per-agent lists (``swarm.capability``, ``r_sense_m``, ``v_max_mps``, ``u_max_mps2``):
besides a number (not ``capability``) or a list of N, a one-key table resolved to N values
before validation (:func:`per_agent_values`): ``{pattern = [...]}`` cycled to N,
``{linspace = [a, b]}`` N evenly spaced values, ``{uniform = [low, high]}`` and
``{choice = [...]}`` N seeded draws. The resolved scenario holds the N values.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from agent.params import AgentParams, SafetyParams, VehicleParams
from faults.channel import ChannelParams, validate_channel_params
from faults.errors import FaultConfigError
from faults.process import ProcessFault, ProcessSchedule
from world.errors import ScenarioError

__all__ = [
    "Scenario", "Domain", "Density", "Partition", "ObstacleSpec", "Swarm", "Faults", "RunOptions",
    "load_scenario", "parse_scenario", "apply_override", "scenario_to_dict", "dumps_toml",
    "digest", "vehicle_params", "initial_state", "seed_streams", "SeedStreams", "ENGINES",
    "obstacle_arrays", "density_mass_m2", "target_ratio", "per_agent_values", "PER_AGENT_KEYS",
    "PER_AGENT_FORMS", "start_capacity",
]


def _f(default=dataclasses.MISSING, doc: str = "", unit: str = "", *, factory=dataclasses.MISSING, **limits):
    if factory is not dataclasses.MISSING:
        return field(default_factory=factory, metadata={"doc": doc, "unit": unit, **limits})
    return field(default=default, metadata={"doc": doc, "unit": unit, **limits})


def _vehicle_meta(name: str) -> dict:
    """The metadata of ``VehicleParams.<name>``: the swarm's per-agent lists reuse the
    vehicle's limits, so they are written down once."""
    return dict(VehicleParams.__dataclass_fields__[name].metadata)


def _per_agent(name: str, default):
    meta = _vehicle_meta(name)
    meta["doc"] = meta.get("doc", "") + " (a number for all agents, a list of N or a per-agent form)"
    return field(default=default, metadata=meta)


PAPER_CENTERS = ((2500.0, 4000.0), (1200.0, 1200.0), (3800.0, 1200.0))
ENGINES = ("inproc", "lockstep", "realtime")
PARTITION_MODES = ("full", "sensing")


@dataclass(frozen=True, slots=True)
class Domain:
    """The mission region Q, an axis-aligned rectangle (Sec. 5)."""

    bounds_m: tuple[float, float, float, float] = _f(
        (0.0, 0.0, 5000.0, 5000.0), "x_min, y_min, x_max, y_max", "m")

    @property
    def area_m2(self) -> float:
        x0, y0, x1, y1 = self.bounds_m
        return (x1 - x0) * (y1 - y0)


@dataclass(frozen=True, slots=True)
class Density:
    """Density phi(q) = sum_k w_k exp(-alpha ||q - c_k||^2) + floor (Sec. 5, the
    equation after Sec. 5's opening; dimensionless)."""

    centers_m: tuple[tuple[float, float], ...] = _f(PAPER_CENTERS, "Gaussian centres c_k", "m")
    alpha: float = _f(1.0e-5, "Gaussian decay alpha", "1/m^2", min=0.0, min_exclusive=True)
    floor: float = _f(0.3, "constant floor added to phi", "", min=0.0)
    weights: tuple[float, ...] = _f((1.0, 1.0, 1.0), "peak weights w_k, one per centre", "", min=0.0)


@dataclass(frozen=True, slots=True)
class Partition:
    """Partition model (Eq. 12-14, docs/design.md §4).

    ``mode = "full"``: plain Voronoi partition of Q (what the paper's figures show);
    ``"sensing"``: cells limited to each agent's sensing disk. ``target_ratio`` is c of
    J = sum T^2/E - 2 c sum T: ``"auto"`` = integral(phi over Q) / sum(E), in workload
    units; it only changes anything in ``sensing`` mode. ``obstacles_in_workload``
    (default true, the paper's reading: its 1 m grid Voronoi mass runs over all of Q
    and its R* = 908 equals integral(phi over Q) / (sum E * unit)): whether obstacle
    interiors count as workload.
    """

    mode: str = _f("full", "partition mode", "", choices=PARTITION_MODES)
    target_ratio: Literal["auto"] | float = _f(
        "auto", "target ratio c ('auto' = integral(phi) / sum(E))", "workload units", min=0.0)
    obstacles_in_workload: bool = _f(True, "obstacle interiors count as workload")


@dataclass(frozen=True, slots=True)
class ObstacleSpec:
    """A static circular obstacle (Sec. 5.2)."""

    center_m: tuple[float, float] = _f((0.0, 0.0), "centre p_o", "m")
    radius_m: float = _f(1.0, "radius r_o", "m", min=0.0, min_exclusive=True)


@dataclass(frozen=True, slots=True)
class Swarm:
    """The AUVs: number, heterogeneous parameters and start (Sec. 5, Table 1).

    Start: if ``positions_m`` is given, those; otherwise uniform in the square
    ``start_center_m`` +- ``start_half_width_m`` (default centre: the domain centre),
    drawn from the start-position seed stream, each agent redrawn until it is in the
    safe set the safety layer assumes (``initial_state``: d_safe + margin from the agents
    placed before it and from every obstacle surface, margin inside Q); explicit
    positions are checked against the same set. Initial velocities are zero.
    """

    n: int = _f(5, "number of AUVs N", "", min=1)
    capability: tuple[float, ...] = field(
        default=(1.0, 1.5, 2.0, 2.5, 3.0),
        metadata={**_vehicle_meta("capability"), "doc": "capabilities E_i, one per agent (a list of N or a per-agent form)"})
    r_sense_m: float | tuple[float, ...] = _per_agent("r_sense_m", 600.0)
    v_max_mps: float | tuple[float, ...] = _per_agent("v_max_mps", 5.0)
    u_max_mps2: float | tuple[float, ...] = _per_agent("u_max_mps2", 1.5)
    start_center_m: tuple[float, float] | None = _f(None, "centre of the start square (default: domain centre)", "m")
    start_half_width_m: float = _f(300.0, "half width of the start square", "m", min=0.0)
    start_min_separation_m: float | None = _f(None, "least distance between drawn start positions (default: safety.d_safe_m)", "m", min=0.0)
    positions_m: tuple[tuple[float, float], ...] | None = _f(None, "explicit start positions, one per agent", "m")


@dataclass(frozen=True, slots=True)
class Faults:
    """The imperfect sea (``channel``) and the imperfect processes (``process``)."""

    channel: ChannelParams = _f(factory=ChannelParams, doc="acoustic channel")
    process: tuple[ProcessFault, ...] = _f((), "scheduled process faults")


@dataclass(frozen=True, slots=True)
class RunOptions:
    """Engine and recording options."""

    engine: str = _f("inproc", "default engine", "", choices=ENGINES)
    flush_every_s: float = _f(1.0, "recording commit period (simulated)", "s",
                              min=0.0, min_exclusive=True, max=1.0)
    record_packets: bool = _f(True, "record every packet event")
    realtime_speed: float = _f(1.0, "realtime engine: simulated seconds per wall second", "",
                               min=0.0, min_exclusive=True)
    reply_timeout_s: float | None = _f(None, "lockstep engine: wall-clock deadline for a reply (default: "
                                       "max(5, 0.1 swarm.n) s, world.engines.zenoh_engine.reply_timeout)", "s",
                                       min=0.0, min_exclusive=True)
    failsafe_hold_s: float = _f(0.2, "realtime engine: longest a command is flown (simulated, whole control "
                                "steps, at least one) from the tick it first applies; then the failsafe brakes the "
                                "vehicle until a new command arrives (README \"The failsafe\")", "s",
                                min=0.0, min_exclusive=True)
    realtime_lag_s: float = _f(0.5, "realtime engine: command latency (simulated) the agents budget for; "
                               "d_safe is inflated by 2 v_max times this (Sec. 2.3.3: d_safe > ... + v_max tau_delay)",
                               "s", min=0.0)


@dataclass(frozen=True, slots=True)
class Scenario:
    """A complete, validated run description. Build it with :func:`load_scenario` or
    :func:`parse_scenario`; direct construction checks only the cross-field rules."""

    name: str = _f("scenario", "scenario name")
    description: str = _f("", "free text")
    seed: int = _f(1, "run seed (numpy SeedSequence entropy)", "", min=0)
    duration_s: float = _f(1500.0, "simulated duration", "s", min=0.0, min_exclusive=True)
    dt_s: float = _f(0.1, "control / integration step", "s", min=0.0, min_exclusive=True)
    domain: Domain = _f(factory=Domain)
    density: Density = _f(factory=Density)
    partition: Partition = _f(factory=Partition)
    obstacles: tuple[ObstacleSpec, ...] = _f((), "static circular obstacles")
    swarm: Swarm = _f(factory=Swarm)
    agent: AgentParams = _f(factory=AgentParams)
    safety: SafetyParams = _f(factory=SafetyParams)
    faults: Faults = _f(factory=Faults)
    run: RunOptions = _f(factory=RunOptions)

    def __post_init__(self) -> None:
        _check_cross(self)

    @property
    def n_ticks(self) -> int:
        """Number of steps: round(duration_s / dt_s)."""
        return int(round(self.duration_s / self.dt_s))

    @property
    def capability(self) -> np.ndarray:
        """E_i as an (N,) array."""
        return np.asarray(self.swarm.capability, dtype=np.float64)

    def per_agent(self, name: str) -> np.ndarray:
        """A per-agent swarm field (``r_sense_m``, ``v_max_mps``, ``u_max_mps2``,
        ``capability``) broadcast to an (N,) array."""
        value = getattr(self.swarm, name)
        arr = np.asarray(value, dtype=np.float64)
        return np.full(self.swarm.n, float(arr)) if arr.ndim == 0 else arr.copy()


# ----------------------------------------------------------------------------- formatting

def _num(x: float | int) -> str:
    if isinstance(x, float) and x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _show(value: Any, limit: int = 60) -> str:
    """A found value as the user wrote it (TOML spelling)."""
    if value is None:
        return "nothing"
    if isinstance(value, (bool, int, float)):
        return _toml_scalar(value)
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, (list, tuple)):
        text = "[" + ", ".join(_show(v) for v in value) + "]"
        return text if len(text) <= limit else text[: limit - 4] + " ...]"
    return repr(value)


def _range_text(meta: dict) -> str:
    lo, hi = meta.get("min"), meta.get("max")
    lo_x, hi_x = meta.get("min_exclusive", False), meta.get("max_exclusive", False)
    if lo is not None and hi is not None:
        return f" in {'(' if lo_x else '['}{_num(lo)}, {_num(hi)}{')' if hi_x else ']'}"
    if lo is not None:
        return f" {'>' if lo_x else '>='} {_num(lo)}"
    if hi is not None:
        return f" {'<' if hi_x else '<='} {_num(hi)}"
    return ""


_NOUNS = {float: ("number", "numbers"), int: ("integer", "integers"),
          bool: ("boolean", "booleans"), str: ("string", "strings")}


def _describe(tp: Any, meta: dict, plural: bool = False) -> str:
    """The expected value of type ``tp`` with limits ``meta``, in words."""
    origin = typing.get_origin(tp)
    if tp is type(None):
        return "nothing"
    if origin in (typing.Union, types.UnionType):
        members = [m for m in typing.get_args(tp) if m is not type(None)]
        return " or ".join(_describe(m, meta, plural) for m in members)
    if origin is Literal:
        return " or ".join(_show(a) for a in typing.get_args(tp))
    if dataclasses.is_dataclass(tp):
        return "tables" if plural else "a table"
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            inner = _describe(args[0], meta, plural=True)
            return f"lists of {inner}" if plural else f"a list of {inner}"
        same = bool(args) and all(a is args[0] for a in args)
        inner = _describe(args[0], meta, plural=True) if same else "values"
        return f"lists of {len(args)} {inner}" if plural else f"a list of {len(args)} {inner}"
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


def _fail(path: str, tp: Any, meta: dict, value: Any) -> ScenarioError:
    return ScenarioError(f"{path}: expected {_describe(tp, meta)}, found {_show(value)}", key=path)


# ----------------------------------------------------------------------------- parsing

def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _suggest(key: str, known: list[str]) -> str:
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    if close:
        return f"did you mean {close[0]!r}?"
    return "expected one of: " + ", ".join(known)


def _unknown(path: str, key: str, known: list[str]) -> ScenarioError:
    full = _join(path, key)
    return ScenarioError(f"{full}: unknown key, {_suggest(key, known)}", key=full)


def _in_range(x: float, meta: dict) -> bool:
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and (x < lo or (meta.get("min_exclusive") and x == lo)):
        return False
    if hi is not None and (x > hi or (meta.get("max_exclusive") and x == hi)):
        return False
    return True


def _shape_of(value: Any) -> str:
    if isinstance(value, dict):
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


def _parse(tp: Any, value: Any, path: str, meta: dict) -> Any:
    """Convert the TOML value ``value`` at key path ``path`` to type ``tp``."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [m for m in typing.get_args(tp) if m is not type(None)]
        if value is None and len(members) < len(typing.get_args(tp)):
            return None
        fitting = [m for m in members if _shape_of_type(m) == _shape_of(value)]
        if len(fitting) == 1:
            try:
                return _parse(fitting[0], value, path, meta)
            except ScenarioError as err:
                if len(members) == 1 or err.key != path:
                    raise
                raise _fail(path, tp, meta, value) from None
        for m in fitting:
            try:
                return _parse(m, value, path, meta)
            except ScenarioError:
                continue
        raise _fail(path, tp, meta, value)
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in typing.get_args(tp)):
            return value
        raise _fail(path, tp, meta, value)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise _fail(path, tp, meta, value)
        return _parse_dataclass(tp, value, path)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise _fail(path, tp, meta, value)
        if len(args) == 2 and args[1] is Ellipsis:
            elems = [args[0]] * len(value)
        else:
            if len(value) != len(args):
                raise _fail(path, tp, meta, value)
            elems = list(args)
        return tuple(_parse(et, v, f"{path}[{i}]", meta) for i, (et, v) in enumerate(zip(elems, value)))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _fail(path, tp, meta, value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int) or not _in_range(value, meta):
            raise _fail(path, tp, meta, value)
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _fail(path, tp, meta, value)
        x = float(value)
        if not math.isfinite(x) or not _in_range(x, meta):
            raise _fail(path, tp, meta, value)
        return x
    if tp is str:
        if not isinstance(value, str):
            raise _fail(path, tp, meta, value)
        choices = meta.get("choices")
        if choices and value not in choices:
            raise _fail(path, tp, meta, value)
        return value
    raise TypeError(f"{path}: unsupported field type {tp!r}")  # a programming error, not input


def _parse_dataclass(cls, mapping: dict, path: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _hints(cls)
    for key in mapping:
        if key not in fields:
            raise _unknown(path, key, list(fields))
    kwargs = {}
    for name, f in fields.items():
        if name in mapping:
            kwargs[name] = _parse(hints[name], mapping[name], _join(path, name), dict(f.metadata))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(
                f"{_join(path, name)}: expected {_describe(hints[name], dict(f.metadata))}, found nothing",
                key=_join(path, name))
    try:
        return cls(**kwargs)
    except ScenarioError:
        raise
    except (TypeError, ValueError) as err:  # a parameter class's own __post_init__ check
        raise ScenarioError(f"{path or cls.__name__}: {err}", key=path) from err


def _check_cross(s: Scenario) -> None:
    """Cross-field rules of a scenario, with key paths."""
    def err(key: str, expected: str, found: Any) -> ScenarioError:
        return ScenarioError(f"{key}: expected {expected}, found {found if isinstance(found, str) else _show(found)}",
                             key=key)

    x0, y0, x1, y1 = s.domain.bounds_m
    if not (x0 < x1 and y0 < y1):
        raise err("domain.bounds_m", "x_min < x_max and y_min < y_max", list(s.domain.bounds_m))

    def inside(p) -> bool:
        return x0 <= p[0] <= x1 and y0 <= p[1] <= y1

    dom = f"a point inside the domain [{_num(x0)}, {_num(x1)}] x [{_num(y0)}, {_num(y1)}]"
    d = s.density
    if len(d.weights) != len(d.centers_m):
        raise err("density.weights", f"{len(d.centers_m)} values (one per density.centers_m entry)",
                  f"{len(d.weights)}")
    for i, o in enumerate(s.obstacles):
        if not inside(o.center_m):
            raise err(f"obstacles[{i}].center_m", dom, list(o.center_m))
    if s.dt_s > s.duration_s:
        raise err("dt_s", f"a step no longer than duration_s = {_num(s.duration_s)}", s.dt_s)
    if s.safety.dt_s != 0.0 and abs(s.safety.dt_s - s.dt_s) > 1e-12:
        raise err("safety.dt_s", f"0 (continuous-time velocity row) or the control step dt_s = {_num(s.dt_s)}",
                  s.safety.dt_s)
    if s.agent.nominal == "smooth" and s.agent.kd <= 0.0:
        raise err("agent.kd", "a number > 0 with agent.nominal = 'smooth' (its velocity reference is -(kp/kd) grad J)",
                  s.agent.kd)
    if s.agent.relay:  # an observation carries up to n - 1 relaying packets and must fit one message
        from bus.schema import MAX_MESSAGE_BYTES, MAX_STATE_BYTES
        fit = (MAX_MESSAGE_BYTES - 1024) // (max(s.swarm.n - 1, 1) * MAX_STATE_BYTES) - 1
        if s.agent.relay_max_entries > fit:
            raise err("agent.relay_max_entries", f"at most {fit} with swarm.n = {s.swarm.n} (an observation of "
                      f"n - 1 packets of 1 + relay_max_entries states of <= {MAX_STATE_BYTES} bytes must fit "
                      f"{MAX_MESSAGE_BYTES} bytes)", s.agent.relay_max_entries)
    link = s.safety.link_range_m  # connectivity maintenance: a link longer than the collision threshold
    if link != 0.0 and link <= s.safety.d_safe_m + s.safety.margin_m:
        raise err("safety.link_range_m", f"0 (off) or a range > safety.d_safe_m + safety.margin_m = "
                  f"{_num(s.safety.d_safe_m + s.safety.margin_m)} m", link)
    if link != 0.0 and s.agent.controller not in ("proposed", "cbf_only"):
        raise err("safety.link_range_m", f"0 with agent.controller = {s.agent.controller!r} (only proposed and "
                  "cbf_only have neighbour rows)", link)
    if s.run.failsafe_hold_s < s.dt_s - 1e-12:
        raise err("run.failsafe_hold_s", f"at least one control step, dt_s = {_num(s.dt_s)}", s.run.failsafe_hold_s)
    w = s.swarm
    n = w.n
    if len(w.capability) != n:
        raise err("swarm.capability", f"{n} values (one per agent, swarm.n = {n})", f"{len(w.capability)}")
    for name in ("r_sense_m", "v_max_mps", "u_max_mps2"):
        value = getattr(w, name)
        if isinstance(value, tuple) and len(value) != n:
            raise err(f"swarm.{name}", f"a number or {n} values (one per agent, swarm.n = {n})", f"{len(value)}")
    if w.positions_m is not None:
        if w.start_center_m is not None:
            raise err("swarm.positions_m", "either swarm.positions_m or swarm.start_center_m", "both")
        if len(w.positions_m) != n:
            raise err("swarm.positions_m", f"{n} positions (one per agent, swarm.n = {n})", f"{len(w.positions_m)}")
        for i, p in enumerate(w.positions_m):
            if not inside(p):
                raise err(f"swarm.positions_m[{i}]", dom, list(p))
        pos = np.asarray(w.positions_m, dtype=np.float64)
        for i in range(n):  # the start in the safe set (the CBF guarantee assumes it)
            conflict = _start_conflict(s, pos, i)
            if conflict is not None:
                raise err(f"swarm.positions_m[{i}]", *conflict)
    else:
        c = w.start_center_m if w.start_center_m is not None else (0.5 * (x0 + x1), 0.5 * (y0 + y1))
        h = w.start_half_width_m
        if not (inside((c[0] - h, c[1] - h)) and inside((c[0] + h, c[1] + h))):
            raise err("swarm.start_center_m", f"a start square (centre +- swarm.start_half_width_m = {_num(h)}) inside the domain "
                           f"[{_num(x0)}, {_num(x1)}] x [{_num(y0)}, {_num(y1)}]", list(c))
        initial_state(s)  # a random start that cannot be drawn in the safe set is an error here, not at run time
    for i, pf in enumerate(s.faults.process):
        if pf.agent >= n:
            raise err(f"faults.process[{i}].agent", f"an agent index in [0, {n - 1}]", pf.agent)
    # the fault models' own semantic rules (schedules, bursts, partitions, transitions)
    try:
        validate_channel_params(s.faults.channel, n_agents=n, path="faults.channel")
        ProcessSchedule(s.faults.process, n, path="faults.process")
    except FaultConfigError as exc:
        raise ScenarioError(str(exc), key=exc.path) from exc


# ----------------------------------------------------------------------------- per-agent forms

PER_AGENT_KEYS = ("capability", "r_sense_m", "v_max_mps", "u_max_mps2")  # also the order of their seed streams
PER_AGENT_FORMS = ("pattern", "linspace", "uniform", "choice")
_FORMS_TEXT = "{pattern = [...]}, {linspace = [a, b]}, {uniform = [low, high]}, {choice = [...]}"
_PARAMS_STREAM = 4  # the root SeedSequence's child for the per-agent draws (module docstring)


def per_agent_stream(seed: int, key: str) -> np.random.SeedSequence:
    """The seed stream of the per-agent draws of ``swarm.<key>``: child ``[4]`` of
    ``SeedSequence(seed)``, then its child ``PER_AGENT_KEYS.index(key)`` (one per key, so a
    draw of one key never moves another's)."""
    root = np.random.SeedSequence(seed, spawn_key=(_PARAMS_STREAM,))
    return root.spawn(len(PER_AGENT_KEYS))[PER_AGENT_KEYS.index(key)]


def per_agent_values(spec: dict, n: int, seed: int, key: str) -> tuple[float, ...]:
    """The N values of the per-agent form ``spec`` for ``swarm.<key>``: ``{pattern = [v, ...]}``
    cycled to N (agent i gets v[i mod len]); ``{linspace = [a, b]}`` N evenly spaced values
    from a to b (both included; N = 1: a); ``{uniform = [low, high]}`` N draws uniform in
    [low, high); ``{choice = [v, ...]}`` N draws from the list with replacement. The draws
    come from :func:`per_agent_stream`. Every given number is checked against the key's
    limits (those of ``VehicleParams``), so every resolved value is inside them."""
    path = f"swarm.{key}"
    meta = dict(Swarm.__dataclass_fields__[key].metadata)
    if len(spec) != 1 or next(iter(spec)) not in PER_AGENT_FORMS:
        try:
            found = _toml_scalar(spec)
        except TypeError:  # a TOML date or time inside
            found = _show(spec)
        raise ScenarioError(f"{path}: expected a list of {n} values or one table of {_FORMS_TEXT}, found "
                            f"{found if len(found) <= 60 else found[:56] + ' ...}'}", key=path)
    form, value = next(iter(spec.items()))
    where = f"{path}.{form}"
    if form in ("pattern", "choice"):
        values = _parse(tuple[float, ...], value, where, meta)
        if not values:
            raise ScenarioError(f"{where}: expected a non-empty list of {_describe(float, meta, plural=True)}, "
                                f"found []", key=where)
        if form == "pattern":
            return tuple(values[i % len(values)] for i in range(n))
        picks = np.random.default_rng(per_agent_stream(seed, key)).integers(0, len(values), size=n)
        return tuple(values[int(j)] for j in picks)
    lo, hi = _parse(tuple[float, float], value, where, meta)
    if form == "linspace":
        return tuple(float(x) for x in np.linspace(lo, hi, n))
    if lo > hi:
        raise ScenarioError(f"{where}: expected [low, high] with low <= high, found {_show(value)}", key=where)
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
        return _parse(int, table.get(name, f.default), path, dict(f.metadata))

    n = scalar(Swarm.__dataclass_fields__, swarm, "n", "swarm.n")
    seed = scalar(Scenario.__dataclass_fields__, mapping, "seed", "seed")
    out = dict(mapping)
    out["swarm"] = {k: (list(per_agent_values(v, n, seed, k)) if k in PER_AGENT_KEYS and isinstance(v, dict) else v)
                    for k, v in swarm.items()}
    return out


def parse_scenario(mapping: dict, *, source: str | None = None) -> Scenario:
    """Validate a TOML-like mapping into a :class:`Scenario`.

    Raises :class:`ScenarioError` (with ``.key`` and ``.source``) on the first
    problem found.
    """
    if not isinstance(mapping, dict):
        raise ScenarioError(f"scenario: expected a table, found {_show(mapping)}", source=source)
    try:
        return _parse_dataclass(Scenario, _resolve_per_agent_forms(mapping), "")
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


# ----------------------------------------------------------------------------- overrides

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


def _parse_value(text: str) -> Any:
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
                raise ScenarioError(f"{_join(where, part)}: unknown key, expected an array index for {where}",
                                    key=_join(where, part))
            tp = args[0]
        elif dataclasses.is_dataclass(tp):
            names = [f.name for f in dataclasses.fields(tp)]
            if part not in names:
                raise _unknown(where, part, names)
            tp = _hints(tp)[part]
            if typing.get_origin(tp) in (typing.Union, types.UnionType):
                members = [m for m in typing.get_args(tp) if m is not type(None)]
                tp = members[0] if len(members) == 1 else tp
        else:
            raise ScenarioError(f"{_join(where, part)}: unknown key, {where} is not a table",
                                key=_join(where, part))
        done.append(part)


def apply_override(mapping: dict, text: str) -> dict:
    """Return a copy of ``mapping`` with one ``KEY=VALUE`` override applied.

    ``KEY`` is a dotted path (``faults.channel.dropout``; an integer part indexes an
    array of tables: ``obstacles.0.radius_m``); it must exist in the schema.
    ``VALUE`` is parsed as a TOML value (``0.1``, ``true``, ``[1, 2]``,
    ``{dropout = 0.1}``), falling back to a bare string (``lloyd``). The value itself
    is validated later, by :func:`parse_scenario`.
    """
    if "=" not in text:
        raise ScenarioError(f"--set: expected KEY=VALUE, found {text!r}", key=None)
    key, raw = text.split("=", 1)
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ScenarioError(f"--set: expected KEY=VALUE with a dotted KEY, found {text!r}")
    _check_path(parts)
    value = _parse_value(raw.strip())
    out = _deepcopy(mapping)
    node: Any = out
    for i, part in enumerate(parts[:-1]):
        if isinstance(node, list):
            idx = int(part)
            if idx > len(node):
                where = ".".join(parts[:i])
                raise ScenarioError(f"{key}: expected an index in [0, {len(node)}] of {where} "
                                    f"({len(node)} appends an entry), found {idx}", key=key)
            if idx == len(node):
                node.append({})
            node = node[idx]
            continue
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = [] if parts[i + 1].isdigit() else {}
        elif not isinstance(nxt, (dict, list)):
            raise ScenarioError(f"{'.'.join(parts[: i + 1])}: expected a table, found {_show(nxt)}",
                                key=".".join(parts[: i + 1]))
        node = nxt
    last = parts[-1]
    if isinstance(node, list):
        idx = int(last)
        if idx > len(node):
            where = ".".join(parts[:-1])
            raise ScenarioError(f"{key}: expected an index in [0, {len(node)}] of {where} "
                                f"({len(node)} appends an entry), found {idx}", key=key)
        if idx == len(node):
            node.append(value)
        else:
            node[idx] = value
    else:
        node[last] = value
    return out


def _deepcopy(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _deepcopy(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_deepcopy(v) for v in x]
    return x


# ----------------------------------------------------------------------------- output

def _to_plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        out = {}
        for f in dataclasses.fields(x):
            v = getattr(x, f.name)
            if v is not None:
                out[f.name] = _to_plain(v)
        return out
    if isinstance(x, (tuple, list)):
        return [_to_plain(v) for v in x]
    return x


def scenario_to_dict(s: Scenario) -> dict:
    """The scenario as a plain, TOML-safe mapping (tables, lists, numbers, strings,
    booleans; ``None`` fields omitted). ``parse_scenario(scenario_to_dict(s)) == s``."""
    return _to_plain(s)


def digest(s: Scenario) -> str:
    """A stable SHA-256 hex digest of the resolved scenario (canonical JSON of
    :func:`scenario_to_dict`, sorted keys)."""
    text = json.dumps(scenario_to_dict(s), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _toml_scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_scalar(e) for e in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_scalar(e)}" for k, e in v.items()) + "}"
    raise TypeError(f"value: expected a TOML value, found {type(v).__name__}")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(e, dict) for e in v)


def dumps_toml(mapping: dict, *, header: str = "") -> str:
    """Serialise a plain mapping (as :func:`scenario_to_dict` returns) to TOML:
    scalars first, then ``[tables]`` and ``[[arrays of tables]]``."""
    lines: list[str] = [f"# {line}" if line else "#" for line in header.splitlines()]

    def emit(table: dict, prefix: str) -> None:
        scalars = [(k, v) for k, v in table.items() if not isinstance(v, dict) and not _is_table_array(v)]
        for k, v in scalars:
            lines.append(f"{_toml_key(k)} = {_toml_scalar(v)}")
        for k, v in table.items():
            name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
            if isinstance(v, dict):
                lines.append("")
                lines.append(f"[{name}]")
                emit(v, name)
            elif _is_table_array(v):
                for e in v:
                    lines.append("")
                    lines.append(f"[[{name}]]")
                    emit(e, name)

    emit(mapping, "")
    return "\n".join(lines).lstrip("\n") + "\n"


# ----------------------------------------------------------------------------- derived values

def vehicle_params(s: Scenario, i: int) -> VehicleParams:
    """Agent ``i``'s :class:`VehicleParams` (capability E_i, r_i, v_max, u_max)."""
    if not (0 <= i < s.swarm.n):
        raise IndexError(f"i: expected an agent index in [0, {s.swarm.n - 1}], found {i}")
    return VehicleParams(
        capability=float(s.swarm.capability[i]),
        r_sense_m=float(s.per_agent("r_sense_m")[i]),
        v_max_mps=float(s.per_agent("v_max_mps")[i]),
        u_max_mps2=float(s.per_agent("u_max_mps2")[i]),
    )


@dataclass(frozen=True)
class SeedStreams:
    """The run's seed tree (see the module docstring): ``start``, ``channel``,
    ``process``, and ``agents[i]`` for agent i."""

    start: np.random.SeedSequence
    channel: np.random.SeedSequence
    process: np.random.SeedSequence
    agents: tuple[np.random.SeedSequence, ...]


def seed_streams(s: Scenario) -> SeedStreams:
    """Spawn ``SeedSequence(s.seed)`` into (start, channel, process, agents) and the
    agents child into N per-agent children. Fresh on every call (deterministic)."""
    root = np.random.SeedSequence(s.seed)
    start, channel, process, agents = root.spawn(4)
    return SeedStreams(start=start, channel=channel, process=process, agents=tuple(agents.spawn(s.swarm.n)))


MAX_START_DRAWS = 10_000


def start_clearance(s: Scenario) -> float:
    """The least distance (m) between two AUVs, and between an AUV and an obstacle surface, in
    the safe set the safety layer assumes at t = 0: ``safety.d_safe_m + safety.margin_m``, the
    threshold of the filter's inter-AUV ZCBF (Eq. 39, h_ij >= 0 at zero relative velocity) and of
    its obstacle HOCBF (Eq. 44-46, h_io >= 0 and, with zero velocity, psi_1 = L_f h_io + k1 h_io
    >= 0); docs/design.md §4. The CBF guarantee (forward invariance) holds from a start inside it."""
    return s.safety.d_safe_m + s.safety.margin_m


def _start_conflict(s: Scenario, p: np.ndarray, i: int) -> tuple[str, str] | None:
    """Why start position ``p[i]`` is outside the safe set, as (expected, found),
    given ``p[:i]`` placed before it; ``None`` if it is inside. The rules, with zero initial
    velocity (the velocity ZCBF of Eq. 47-49 then holds, h_v = v_max^2 > 0): at least
    :func:`start_clearance` from every AUV placed before it and from every obstacle surface, and,
    with ``safety.keep_in_domain``, at least ``safety.margin_m`` inside every edge of Q (the edge
    HOCBF's h_e >= 0)."""
    need = start_clearance(s)
    what = f"at least safety.d_safe_m + safety.margin_m = {_num(need)} m"
    q = p[i]
    for j in range(i):
        d = float(np.hypot(*(q - p[j])))
        if d < need:
            return f"{what} from swarm.positions_m[{j}]", f"{d:.4g} m"
    for k, o in enumerate(s.obstacles):
        d = float(np.hypot(q[0] - o.center_m[0], q[1] - o.center_m[1])) - o.radius_m
        if d < need:
            inside = " (inside it)" if d < 0 else ""
            return f"{what} from the surface of obstacles[{k}]", f"{d:.4g} m{inside}"
    if s.safety.keep_in_domain:
        x0, y0, x1, y1 = s.domain.bounds_m
        for name, d in (("x_min", q[0] - x0), ("x_max", x1 - q[0]), ("y_min", q[1] - y0), ("y_max", y1 - q[1])):
            if d < s.safety.margin_m:
                return (f"at least safety.margin_m = {_num(s.safety.margin_m)} m inside the domain edge {name} "
                        f"(safety.keep_in_domain = true)", f"{d:.4g} m")
    return None


def initial_state(s: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Initial positions (N, 2) in m and velocities (N, 2) in m/s (zero), in the safe set
    of the safety layer (:func:`_start_conflict`).

    Explicit ``swarm.positions_m`` are used as given (the scenario's validation has checked
    them). Otherwise agent i (in index order) is drawn uniformly from the start square with
    the generator of the ``start`` seed stream (x then y), and redrawn until it is at least
    ``swarm.start_min_separation_m`` from every agent placed before it and inside the safe
    set; at most ``MAX_START_DRAWS`` draws per agent, then a :class:`ScenarioError`.
    """
    n = s.swarm.n
    v = np.zeros((n, 2))
    if s.swarm.positions_m is not None:
        return np.asarray(s.swarm.positions_m, dtype=np.float64).reshape(n, 2), v
    x0, y0, x1, y1 = s.domain.bounds_m
    c = np.asarray(s.swarm.start_center_m if s.swarm.start_center_m is not None
                   else (0.5 * (x0 + x1), 0.5 * (y0 + y1)), dtype=np.float64)
    h = s.swarm.start_half_width_m
    sep = s.safety.d_safe_m if s.swarm.start_min_separation_m is None else s.swarm.start_min_separation_m
    apart = max(sep, start_clearance(s))
    if n > start_capacity(2.0 * h, apart):
        raise ScenarioError(
            f"swarm.start_half_width_m: expected a start square that can hold swarm.n = {n} agents "
            f"{_num(apart)} m apart (half width >= {_start_half_width(n, apart, RSA_FILL):.0f} m for a random start; "
            f"no placement fits below {_start_half_width(n, apart, None):.0f} m), found {_num(h)}",
            key="swarm.start_half_width_m")
    rng = np.random.default_rng(seed_streams(s).start)
    p = np.zeros((n, 2))
    for i in range(n):
        for _ in range(MAX_START_DRAWS):
            p[i] = c + rng.uniform(-h, h, size=2)
            if (i == 0 or bool(np.all(np.hypot(*(p[:i] - p[i]).T) > sep))) and _start_conflict(s, p, i) is None:
                break
        else:
            raise ScenarioError(
                f"swarm.start_half_width_m: expected a start square with room for {n} agents "
                f"{_num(apart)} m apart and {_num(start_clearance(s))} m clear of the "
                f"obstacles (safety.d_safe_m + safety.margin_m; a random start of {n} agents wants a half width "
                f">= {_start_half_width(n, apart, RSA_FILL):.0f} m without obstacles), found none after "
                f"{MAX_START_DRAWS} draws for agent {i}", key="swarm.start_half_width_m")
    return p, v


# The largest share of a square that disks of diameter ``apart`` around randomly drawn, redrawn
# centres fill before the draws stall: random sequential adsorption jams at about 0.547 of
# the area; the start's rule of MAX_START_DRAWS draws per agent fails a little below it.
RSA_FILL = 0.45


def start_capacity(side_m: float, apart_m: float) -> float:
    """An upper bound on how many points at least ``apart_m`` apart fit in a square of side
    ``side_m`` (Oler's inequality for a convex region of area A and perimeter P:
    N <= 2/sqrt(3) A/d^2 + P/(2d) + 1). A start square below it cannot hold N agents."""
    if apart_m <= 0.0:
        return math.inf
    x = side_m / apart_m
    return 2.0 / math.sqrt(3.0) * x * x + 2.0 * x + 1.0


def _start_half_width(n: int, apart_m: float, fill: float | None) -> float:
    """The least half width of a start square for ``n`` agents ``apart_m`` apart: ``fill``
    None: where :func:`start_capacity` reaches n; else where the disks of diameter apart_m
    cover ``fill`` of the square grown by apart_m (a random start's practical limit)."""
    if fill is None:
        a = 2.0 / math.sqrt(3.0)
        x = (-2.0 + math.sqrt(4.0 - 4.0 * a * (1.0 - n))) / (2.0 * a)
        return 0.5 * x * apart_m
    side = math.sqrt(n * math.pi * apart_m ** 2 / 4.0 / fill) - apart_m
    return max(0.0, 0.5 * side)


def obstacle_arrays(s: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle centres (M, 2) in m and radii (M,) in m."""
    oc = np.asarray([o.center_m for o in s.obstacles], dtype=np.float64).reshape(-1, 2)
    return oc, np.asarray([o.radius_m for o in s.obstacles], dtype=np.float64)


def _disk_mass(s: Scenario, center, radius: float, n: int = 96) -> float:
    """Integral of phi over a disk (polar Gauss-Legendre, n x 2n nodes; phi is smooth,
    so this is exact to ~1e-12 relative for the paper's radii)."""
    xr, wr = np.polynomial.legendre.leggauss(n)
    r = 0.5 * radius * (xr + 1.0)
    wr = 0.5 * radius * wr
    th = np.linspace(0.0, 2.0 * np.pi, 2 * n, endpoint=False)  # periodic: trapezoid is spectral
    x = center[0] + r[:, None] * np.cos(th)[None, :]
    y = center[1] + r[:, None] * np.sin(th)[None, :]
    d = s.density
    phi = np.full(x.shape, d.floor)
    for (cx, cy), w in zip(d.centers_m, d.weights):
        phi += w * np.exp(-d.alpha * ((x - cx) ** 2 + (y - cy) ** 2))
    return float(np.sum(phi * (r * wr)[:, None]) * (2.0 * np.pi / th.size))


def density_mass_m2(s: Scenario) -> float:
    """Total workload integral(phi) over the region that counts (m^2, phi-weighted):
    all of Q in closed form (erf; the paper's phi gives 8,442,476.53 m^2), minus the
    obstacle disks when ``partition.obstacles_in_workload`` is false (then the disks
    must lie inside Q and not overlap each other)."""
    from agent.coverage import GaussianMixture

    d = s.density
    x0, y0, x1, y1 = s.domain.bounds_m
    total = GaussianMixture(np.asarray(d.centers_m, dtype=float), alpha=d.alpha, floor=d.floor,
                            weights=np.asarray(d.weights, dtype=float)).total_mass((x0, y0, x1, y1))
    if not s.partition.obstacles_in_workload:
        for i, o in enumerate(s.obstacles):
            (cx, cy), r = o.center_m, o.radius_m
            if not (x0 <= cx - r and cx + r <= x1 and y0 <= cy - r and cy + r <= y1):
                raise ScenarioError(
                    f"obstacles[{i}]: expected a disk inside the domain when partition.obstacles_in_workload "
                    f"= false, found centre {_show(list(o.center_m))} radius {_num(r)}", key=f"obstacles[{i}]")
            for j in range(i):
                q = s.obstacles[j]
                if math.dist(o.center_m, q.center_m) < r + q.radius_m:
                    raise ScenarioError(
                        f"obstacles[{i}]: expected disjoint obstacles when partition.obstacles_in_workload "
                        f"= false, found an overlap with obstacles[{j}]", key=f"obstacles[{i}]")
            total -= _disk_mass(s, o.center_m, r)
    return total


def target_ratio(s: Scenario) -> float:
    """The target ratio c of J = sum T^2/E - 2 c sum T (docs/design.md §4), in workload
    units: ``partition.target_ratio`` if a number, else ("auto")
    density_mass_m2(s) / (sum E_i * agent.workload_unit_m2). With the paper's values
    this is R* = 908 (Fig. 3a)."""
    if s.partition.target_ratio != "auto":
        return float(s.partition.target_ratio)
    return density_mass_m2(s) / (float(np.sum(s.swarm.capability)) * s.agent.workload_unit_m2)
