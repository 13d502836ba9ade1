"""The run directory (docs/recording.md): ``scenario.toml``, ``recording.sqlite`` (append-only,
one transaction per flush: a killed run keeps everything up to its last commit) and
``summary.json``. Floats are stored bit exact (NaN as NULL, loaded back as NaN)."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import operator
import os
import sqlite3
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from bus.messages import Diagnostics
from faults.history import ChannelEvent
from world.errors import RecordingError
from world.truth.scenario import canonical_json, digest, dumps_toml, scenario_to_dict

__all__ = [
    "Recorder", "RecordingSink", "check_new_run_dir", "Run", "load_run", "trajectory_sha256", "write_summary", "read_summary",
    "DIAG_FIELDS", "PACKET_FIELDS", "RECORDING_FILE", "SCENARIO_FILE", "SUMMARY_FILE",
]

FORMAT = "auvswarm-recording"
VERSION = 2  # 2: the agents table has nav_error_m, nav_bound_m
RECORDING_FILE = "recording.sqlite"
SCENARIO_FILE = "scenario.toml"
SUMMARY_FILE = "summary.json"

_SQL_TYPES = {float: "REAL", int: "INTEGER", bool: "INTEGER", str: "TEXT"}
_DIAG_HINTS = typing.get_type_hints(Diagnostics)
DIAG_FIELDS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(Diagnostics))
STATE_FIELDS = ("x", "y", "vx", "vy", "ux", "uy")
NAV_FIELDS = ("nav_error_m", "nav_bound_m")  # |estimate - truth| and the bound the agent was given (NULL: no navigation)
_EVENT_HINTS = typing.get_type_hints(ChannelEvent)
PACKET_FIELDS: tuple[str, ...] = ChannelEvent._fields
_PACKET_TYPES = {name: _EVENT_HINTS[name] for name in PACKET_FIELDS}
# the agents table's columns in order, by Python type (NULL and a missing row load as _FILL)
_AGENT_TYPES = {"k": int, "agent": int, **dict.fromkeys(STATE_FIELDS + NAV_FIELDS, float), "alive": bool, **_DIAG_HINTS}
_FILL = {float: (np.nan, np.float64), bool: (False, bool), int: (-1, np.int64), str: ("", object)}
_DIAG_GET = operator.attrgetter(*DIAG_FIELDS)
_DIAG_NONE = (None,) * len(DIAG_FIELDS)
# a column's SELECT expression and dtype by Python type (str: its width, _select_structured)
_SELECT = {float: ("{}", "f8"), bool: ("IFNULL({}, 0) != 0", "?"), int: ("IFNULL({}, -1)", "i8")}


def _schema() -> list[str]:
    diag_cols = ", ".join(f"{n} {_SQL_TYPES[_DIAG_HINTS[n]]}" for n in DIAG_FIELDS)
    state_cols = ", ".join(f"{n} REAL" for n in STATE_FIELDS + NAV_FIELDS)
    pkt_cols = ", ".join(f"{n} {_SQL_TYPES[_PACKET_TYPES[n]]}" for n in PACKET_FIELDS)
    return [
        "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT)",
        "CREATE TABLE ticks (k INTEGER PRIMARY KEY, t REAL NOT NULL)",
        f"CREATE TABLE agents (k INTEGER NOT NULL, agent INTEGER NOT NULL, {state_cols}, "
        f"alive INTEGER NOT NULL, {diag_cols}, PRIMARY KEY (k, agent)) WITHOUT ROWID",
        f"CREATE TABLE packets ({pkt_cols})",
        "CREATE TABLE events (t REAL, kind TEXT NOT NULL, agent INTEGER, detail TEXT)",
    ]


def _py(x: Any) -> Any:
    """numpy scalars -> Python scalars (what sqlite3 can bind)."""
    return x.item() if isinstance(x, np.generic) else x


def _json_safe(x: Any) -> Any:
    """``x`` with Python containers and scalars only; non-finite floats -> None (JSON null)."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _json_safe(dataclasses.asdict(x))
    x = _py(x)
    return None if isinstance(x, float) and not math.isfinite(x) else x


def check_new_run_dir(run_dir: str | Path, *, overwrite: bool = False, name: str = "run_dir") -> None:
    """Raise :class:`RecordingError` (naming the argument ``name``) unless ``run_dir`` can take a
    new recording: it holds none (or ``overwrite``) and is not a file. The one check of the
    recorder, run before it by the launchers (before any process starts) and the CLI (``--out``)."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RecordingError(f"{name}: expected a directory, found a file {run_dir}")
    if (run_dir / RECORDING_FILE).exists() and not overwrite:
        raise RecordingError(f"{name}: expected a directory without a recording, found {RECORDING_FILE} in {run_dir}")


class Recorder(contextlib.AbstractContextManager):
    """Append-only writer of one run directory (module docstring): creates it, writes
    ``scenario.toml``, buffers rows and writes them in one transaction per :meth:`flush`
    (by itself once ``flush_every_s`` simulated seconds have passed). A context manager."""

    def __init__(self, run_dir: str | Path, scenario_dict: dict, n_agents: int, *,
                 flush_every_s: float = 1.0, overwrite: bool = False, record_packets: bool = True):
        if not (isinstance(n_agents, int) and n_agents >= 1):
            raise ValueError(f"n_agents: expected an integer >= 1, found {n_agents!r}")
        if not (flush_every_s > 0):
            raise ValueError(f"flush_every_s: expected a number > 0, found {flush_every_s!r}")
        self.run_dir = Path(run_dir)
        self.n_agents = n_agents
        self.flush_every_s = float(flush_every_s)
        self.record_packets = bool(record_packets)
        check_new_run_dir(self.run_dir, overwrite=overwrite)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        db = self.run_dir / RECORDING_FILE
        if db.exists():
            for suffix in ("", "-wal", "-shm"):
                Path(str(db) + suffix).unlink(missing_ok=True)
            (self.run_dir / SUMMARY_FILE).unlink(missing_ok=True)
        scenario_json = canonical_json(scenario_dict)
        (self.run_dir / SCENARIO_FILE).write_text(
            dumps_toml(scenario_dict, header="Resolved scenario of this run (all keys, defaults filled in)."),
            encoding="utf-8")
        self._con = sqlite3.connect(db, isolation_level=None)
        self._con.execute("PRAGMA journal_mode=WAL")
        self._con.execute("PRAGMA synchronous=NORMAL")
        self._con.execute("BEGIN")
        for stmt in _schema():
            self._con.execute(stmt)
        self._con.executemany("INSERT INTO meta VALUES (?, ?)", [
            ("format", FORMAT), ("version", str(VERSION)), ("n_agents", str(n_agents)),
            ("scenario_json", scenario_json), ("scenario_sha256", digest(scenario_dict)), ("closed", "0")])
        self._con.execute("COMMIT")
        self._agent_sql = f"INSERT INTO agents VALUES ({', '.join('?' * len(_AGENT_TYPES))})"
        self._packet_sql = f"INSERT INTO packets VALUES ({', '.join('?' * len(PACKET_FIELDS))})"
        self._ticks: list[tuple[int, float]] = []
        self._states: list[np.ndarray] = []
        self._alive: list[np.ndarray] = []
        self._diags: list[tuple] = []
        self._packets: list[tuple] = []
        self._events: list[tuple] = []
        self._meta: list[tuple[str, str]] = []
        self._last_commit_t: float | None = None
        self._closed = False

    # -- writing ---------------------------------------------------------------------

    def record_tick(self, k: int, t: float, p: np.ndarray, v: np.ndarray, u: np.ndarray,
                    diag_rows: Sequence[Diagnostics | dict | None] | None = None, *,
                    alive: np.ndarray | Sequence[bool] | None = None,
                    nav_error: np.ndarray | None = None, nav_bound: np.ndarray | None = None) -> None:
        """Buffer tick ``k`` at ``t`` (s): true ``p``, ``v``, applied ``u`` (N, 2), one
        diagnostics row per agent (a :class:`Diagnostics`, a mapping or ``None``), ``alive``
        (default all) and, with navigation, each vehicle's position error and the bound its agent
        was given (N,) (default NULL). Flushes when due."""
        self._check_open()
        n = self.n_agents
        nav = [np.full((n, 1), np.nan) if x is None else np.asarray(x, dtype=np.float64).reshape(n, 1)
               for x in (nav_error, nav_bound)]
        state = np.concatenate([np.asarray(x, dtype=np.float64).reshape(n, 2) for x in (p, v, u)] + nav, axis=1)
        self._ticks.append((int(k), float(t)))
        self._states.append(state)
        self._alive.append(np.ones(n, dtype=bool) if alive is None else np.asarray(alive, dtype=bool).reshape(n))
        if diag_rows is None:
            self._diags.extend([_DIAG_NONE] * n)
        else:
            if len(diag_rows) != n:
                raise ValueError(f"diag_rows: expected {n} rows, found {len(diag_rows)}")
            self._diags.extend([_DIAG_NONE if d is None else tuple(d.get(name) for name in DIAG_FIELDS)
                                if isinstance(d, dict) else _DIAG_GET(d) for d in diag_rows])
        if self._last_commit_t is None:
            self._last_commit_t = float(t)
        if float(t) - self._last_commit_t >= self.flush_every_s - 1e-9 or len(self._diags) >= 200_000:
            self.flush()
            self._last_commit_t = float(t)

    def record_packet_events(self, events: Iterable[Any]) -> None:
        """Buffer channel events: :class:`faults.channel.ChannelEvent` objects, or any
        objects / mappings with (a subset of) its fields (missing -> NULL).
        No-op when the recorder was created with ``record_packets=False``."""
        self._check_open()
        if not self.record_packets:
            return
        if type(events) is list and all([type(e) is ChannelEvent for e in events]):
            self._packets.extend(events)  # the run loop's case: each event is its row already
            return
        # a ChannelEvent is its row (plain Python values by construction)
        self._packets.extend([e if type(e) is ChannelEvent else tuple(_py(e.get(name)) for name in PACKET_FIELDS)
                              if isinstance(e, dict) else tuple(_py(getattr(e, name, None)) for name in PACKET_FIELDS)
                              for e in events])

    def record_event(self, t: float, kind: str, agent: int | None = None, detail: Any = None) -> None:
        """Buffer a free-form run event at time ``t`` (s); ``detail`` is stored as text
        (JSON for anything but a string)."""
        self._check_open()
        if detail is not None and not isinstance(detail, str):
            detail = json.dumps(_json_safe(detail), sort_keys=True)
        self._events.append((float(t), str(kind), None if agent is None else int(agent), detail))

    def set_meta(self, key: str, value: Any) -> None:
        """Set a ``meta`` entry (written at the next flush; JSON for non-strings)."""
        self._check_open()
        self._meta.append((str(key), value if isinstance(value, str) else json.dumps(_json_safe(value))))

    def flush(self) -> None:
        """Write all buffered rows in one transaction and commit."""
        self._check_open()
        con = self._con
        con.execute("BEGIN")
        try:
            if self._ticks:
                n = self.n_agents
                ks = np.repeat(np.asarray([k for k, _ in self._ticks], dtype=np.int64), n)
                agent = np.tile(np.arange(n, dtype=np.int64), len(self._ticks))
                state = np.concatenate(self._states, axis=0).tolist()
                alive = np.concatenate(self._alive).astype(np.int64).tolist()
                rows = [(kk, a, *s, al, *d) for kk, a, s, al, d in
                        zip(ks.tolist(), agent.tolist(), state, alive, self._diags)]
                con.executemany("INSERT INTO ticks VALUES (?, ?)", self._ticks)
                try:
                    con.executemany(self._agent_sql, rows)
                except (sqlite3.InterfaceError, sqlite3.ProgrammingError):
                    # numpy scalars in diagnostics: convert (slow path) and retry
                    con.executemany(self._agent_sql, [tuple(_py(x) for x in r) for r in rows])
            if self._packets:
                con.executemany(self._packet_sql, self._packets)
            if self._events:
                con.executemany("INSERT INTO events VALUES (?, ?, ?, ?)", self._events)
            if self._meta:
                con.executemany("INSERT OR REPLACE INTO meta VALUES (?, ?)", self._meta)
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
        self._ticks, self._states, self._alive, self._diags = [], [], [], []
        self._packets, self._events, self._meta = [], [], []

    def close(self) -> None:
        """Flush, mark the recording closed and close the database (idempotent)."""
        if self._closed:
            return
        self._meta.append(("closed", "1"))
        try:
            self.flush()
            self._con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            self._con.close()
            self._closed = True

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f"recorder: expected an open recording, found it closed ({self.run_dir})")

    def __exit__(self, *exc) -> None:
        self.close()


class RecordingSink:
    """The run directory as a run loop sink: a :class:`Recorder` (meta ``engine``,
    ``controller``) of every tick and, with ``run.record_packets``, its packet events; at the end
    the process events, the summary, and the recording closed (also after an abort)."""

    def __init__(self, scenario, run_dir: str | Path, *, engine: str, overwrite: bool = False):
        s = scenario
        self.run_dir = Path(run_dir)
        self.events = s.run.record_packets
        self.rec = Recorder(run_dir, scenario_to_dict(s), s.swarm.n, flush_every_s=s.run.flush_every_s,
                            overwrite=overwrite, record_packets=s.run.record_packets)
        self.rec.set_meta("engine", engine)
        self.rec.set_meta("controller", s.agent.controller)

    def on_tick(self, world, res) -> None:
        diags = [None if d is None else d.diagnostics for d in res.decisions]
        self.rec.record_tick(res.k, res.t, res.p, res.v, res.u, diags, alive=res.alive,
                             nav_error=res.nav_error, nav_bound=res.nav_radius)
        if res.events:
            self.rec.record_packet_events(res.events)

    def on_close(self, world, summary: dict | None) -> None:
        try:
            if summary is not None:
                for t_ev, agent, action in world.process_events:
                    self.rec.record_event(t_ev, action, agent)
                self.rec.set_meta("summary", summary)
        finally:
            self.rec.close()
        if summary is not None:
            write_summary(self.run_dir, summary)


# ----------------------------------------------------------------------------- reading

@dataclass(frozen=True)
class Run:
    """A loaded recording: ``k``, ``t`` (K,), ``p``/``v``/``u`` (K, N, 2), ``alive`` and
    ``nav_error``/``nav_bound`` (K, N; NaN without navigation);
    ``diag[name]`` (K, N) per Diagnostics field (also ``run.ratio``), missing as NaN, -1, False,
    ""; ``packets``, ``events`` structured arrays; ``closed`` False for a killed writer."""

    run_dir: Path
    meta: dict
    scenario: dict
    summary: dict | None
    k: np.ndarray
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    u: np.ndarray
    nav_error: np.ndarray  # (K, N) m, NaN without navigation
    nav_bound: np.ndarray
    alive: np.ndarray
    diag: dict
    packets: np.ndarray
    events: np.ndarray
    closed: bool

    @property
    def n_agents(self) -> int:
        return int(self.meta["n_agents"])

    @property
    def n_ticks(self) -> int:
        return int(self.k.shape[0])

    def __getattr__(self, name: str):
        diag = object.__getattribute__(self, "diag")
        if name in diag:
            return diag[name]
        raise AttributeError(f"Run has no attribute {name!r}")


def _select_structured(con: sqlite3.Connection, table: str, kinds: dict[str, type], order: str = "rowid") -> np.ndarray:
    """All rows of ``table`` (by ``order``, default insertion) as a structured array; NULLs become
    NaN (float), -1 (int), False (bool) or "" (str), filled in by SQLite."""
    exprs, dtype = [], []
    for name, kind in kinds.items():
        if kind is str:
            width = con.execute(f"SELECT max(length({name})) FROM {table}").fetchone()[0] or 1
            expr, code = "IFNULL({}, '')", f"U{width}"
        else:
            expr, code = _SELECT.get(kind, _SELECT[int])
        exprs.append(expr.format(name))
        dtype.append((name, code))
    rows = con.execute(f"SELECT {', '.join(exprs)} FROM {table} ORDER BY {order}").fetchall()
    out = np.empty(len(rows), dtype=dtype)
    if rows:
        for (name, _), col in zip(dtype, zip(*rows)):
            out[name] = np.array(col, dtype=np.float64) if kinds[name] is float else col  # None -> NaN
    return out


def load_run(run_dir: str | Path) -> Run:
    """Load a run directory (also one whose writer was killed: everything up to the
    last commit)."""
    run_dir = Path(run_dir)
    db = run_dir / RECORDING_FILE
    if not db.exists():
        raise RecordingError(f"run_dir: expected a directory with {RECORDING_FILE}, found none in {run_dir}")
    con = sqlite3.connect(db)
    try:
        try:
            meta = dict(con.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.DatabaseError as exc:
            raise RecordingError(f"{db}: expected an auvswarm recording, found {exc}") from exc
        if meta.get("format") != FORMAT:
            raise RecordingError(f"{db}: expected format {FORMAT!r}, found {meta.get('format')!r}")
        n = int(meta["n_agents"])
        con.execute("BEGIN")  # one snapshot for all tables
        ticks = con.execute("SELECT k, t FROM ticks ORDER BY k").fetchall()
        k = np.array([r[0] for r in ticks], dtype=np.int64)
        t = np.array([r[1] for r in ticks], dtype=np.float64)
        kinds = _AGENT_TYPES if int(meta.get("version", 1)) >= 2 else \
            {name: kind for name, kind in _AGENT_TYPES.items() if name not in NAV_FIELDS}
        agents = _select_structured(con, "agents", kinds, order="k, agent")
        packets = _select_structured(con, "packets", _PACKET_TYPES)
        events = _select_structured(con, "events", {"t": float, "kind": str, "agent": int, "detail": str})
        con.execute("COMMIT")
    finally:
        con.close()
    ki, ai = np.searchsorted(k, agents["k"]), agents["agent"]

    def grid(name: str) -> np.ndarray:  # (K, N) of one column, _FILL where an agent has no row (or column)
        fill, dtype = _FILL[_AGENT_TYPES[name]]
        g = np.full((k.size, n), fill, dtype=dtype)
        if name in kinds:
            g[ki, ai] = agents[name]
        return g

    state = np.stack([grid(name) for name in STATE_FIELDS], axis=-1)
    alive = grid("alive")
    diag = {name: grid(name) for name in DIAG_FIELDS}
    summary = read_summary(run_dir)
    return Run(run_dir=run_dir, meta=meta, scenario=json.loads(meta["scenario_json"]), summary=summary, k=k, t=t,
               p=state[..., 0:2].copy(), v=state[..., 2:4].copy(), u=state[..., 4:6].copy(),
               nav_error=grid("nav_error_m"), nav_bound=grid("nav_bound_m"), alive=alive, diag=diag,
               packets=packets, events=events, closed=meta.get("closed") == "1")


# ----------------------------------------------------------------------------- hashes, summary

def trajectory_sha256(p: np.ndarray, v: np.ndarray) -> str:
    """SHA-256 (hex) of the true positions and velocities ``p``, ``v`` (K, N, 2) as docs/recording.md
    defines it (little-endian float64, (tick, agent, x, y, vx, vy) order): runs compared across engines."""
    p = np.asarray(p, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    if p.shape != v.shape or p.ndim != 3 or p.shape[-1] != 2:
        raise ValueError(f"p, v: expected equal shapes (K, N, 2), found {p.shape}, {v.shape}")
    data = np.ascontiguousarray(np.concatenate([p, v], axis=-1), dtype="<f8")
    return hashlib.sha256(data.tobytes()).hexdigest()


def write_summary(run_dir: str | Path, summary: dict) -> Path:
    """Write ``summary.json`` atomically (temp file + rename). numpy values become
    Python values, non-finite floats become null."""
    path = Path(run_dir) / SUMMARY_FILE
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_json_safe(summary), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def read_summary(run_dir: str | Path) -> dict | None:
    """``summary.json`` of a run directory, or ``None`` if it has none (yet)."""
    path = Path(run_dir) / SUMMARY_FILE
    if not path.exists():
        return None
    return json.loads(path.read_text(encoding="utf-8"))
