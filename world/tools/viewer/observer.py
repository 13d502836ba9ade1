"""``auvswarm watch``: a Zenoh observer of a run, its frames rebuilt from the run's ``obs`` and
``cmd`` traffic and served on a Foxglove WebSocket server (README *Viewing a run*)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Sequence

import numpy as np

from world.tools.viewer.frames import Frame, ViewSpec, diag_columns
from world.tools.viewer.live import LiveView
from world.truth.dynamics import clip_box


def check_credentials(path: str):
    """``--credentials FILE``: the run's observer identity (``bus.credentials``: the
    ``join/observer.json`` of ``auvswarm run --credentials join/``); ``ValueError`` naming
    what is wrong. Returns the identity."""
    from bus.credentials import load_identity

    ident = load_identity(path)
    if ident.role != "observer":
        raise ValueError(f"--credentials: expected the observer's identity, found {ident.describe()}")
    return ident


class _Assembler:
    """Frames from a run's ``obs/<i>`` and ``cmd/<i>`` traffic (docs/viewer.md "Watch"): the
    two take different routes through the router, so frame k is complete once every agent observed
    at tick k has answered and tick k + 1 was observed, or ``hold_s`` of wall time after its first
    observation; incomplete ticks before the first complete one are dropped."""

    def __init__(self, n: int, u_max: np.ndarray, obstacles: Sequence = (), hold_s: float = 1.0):
        self.n = n
        self.hold_s = float(hold_s)
        self.u_max = u_max
        self.ticks: dict[int, dict] = {}
        self.p = np.full((n, 2), np.nan)  # last known states, for agents without an observation
        self.v = np.zeros((n, 2))
        self.gone: set[int] = set()
        self.events: list = []
        self.t = 0.0
        self.done = -1  # the last tick shown
        self.observed = -1  # the newest tick observed
        self.shown = False
        self.obstacles: dict = {(tuple(c), float(r)): True for c, r in obstacles}

    def _tick(self, k: int) -> dict:
        return self.ticks.setdefault(k, {"t": None, "p": {}, "v": {}, "u": {}, "diag": {}, "packets": [],
                                         "wall": time.monotonic()})

    def on_obs(self, o) -> None:
        if o.k <= self.done:
            return
        tk = self._tick(o.k)
        tk["t"] = o.t
        self.observed = max(self.observed, o.k)
        i = o.agent
        tk["p"][i], tk["v"][i] = o.p, o.v
        self.gone.discard(i)
        for pk in o.inbox:
            tk["packets"].append(("deliver", o.t, pk.sender, i, pk.seq, "", o.t - pk.t_sent))
        for ob in o.obstacles:
            self.obstacles[(tuple(ob.center), float(ob.radius_m))] = True

    def on_cmd(self, d) -> None:
        if d.k > self.done and 0 <= d.agent < self.n:
            tk = self._tick(d.k)
            tk["u"][d.agent] = clip_box(np.array([d.u]), self.u_max[d.agent])[0]  # the world's actuator box
            tk["diag"][d.agent] = d.diagnostics

    def ready(self, flush: bool = False) -> list[Frame]:
        """The frames now complete (call it after handling everything that has arrived)."""
        out = []
        while self.ticks:
            k = min(self.ticks)
            tk = self.ticks[k]
            answered = bool(tk["p"]) and tk["p"].keys() <= tk["u"].keys()
            late = time.monotonic() - tk["wall"] > self.hold_s
            if not (flush or (self.observed >= k + 1 and (answered or late))):
                break
            self.done = k
            tk = self.ticks.pop(k)
            if tk["t"] is not None and (answered or self.shown):  # (commands only: its observations came first)
                self.shown = True
                out.append(self._frame(k, tk))
        return out

    def _frame(self, k: int, tk: dict) -> Frame:
        n = self.n
        alive = np.zeros(n, dtype=bool)
        u = np.zeros((n, 2))
        for i in range(n):
            if i in tk["p"]:
                self.p[i], self.v[i] = tk["p"][i], tk["v"][i]
                alive[i] = i not in self.gone
            if i in tk["u"]:
                u[i] = tk["u"][i]
        self.t = tk["t"]
        f = Frame(k, tk["t"], self.p.copy(), self.v.copy(), u, alive,
                  diag_columns([tk["diag"].get(i) for i in range(n)]), tk["packets"], self.events)
        self.events = []
        return f


def watch(connect: str, hostport: tuple[str, int], *, run: str | None = None, credentials=None,
          timeout_s: float = 30.0, on_ready=None) -> dict:
    """Observe a run over Zenoh, publishing nothing, and serve its live view on ``hostport`` until the
    run stops (docs/viewer.md "Watch"); ``run``: default the identity's, else the first live world's.
    Returns the run id and the number of ticks shown."""
    import asyncio

    from agent.setup import from_served
    from bus import schema
    from bus.keys import ROOT, LAYOUT_VERSION, RunKeys
    from bus.messages import Config, Decision, Observation, Stop
    from bus.zconfig import client_config
    from bus.session import (LivelinessEvent, Mailbox, SessionError, open_session, query_bytes,
                             subscribe_into, watch_liveliness_into)
    from world.errors import EngineError

    identity = check_credentials(credentials) if isinstance(credentials, (str, Path)) else credentials
    if identity is not None:
        if run is not None and run != identity.run:
            raise ValueError(f"--run: expected the run of the credentials, {identity.run!r}, found {run!r}")
        run = identity.run
    cfg = client_config(connect=[connect], identity=identity)  # no identity: refused by an auvswarm world
    mail = Mailbox()
    try:
        session_cm = open_session(cfg, retry_s=timeout_s)
        session = session_cm.__enter__()
    except SessionError as exc:
        hint = "" if identity is not None else "; an auvswarm run admits the observer with --credentials FILE"
        raise EngineError(f"--connect: cannot open a Zenoh session to {connect} ({exc}{hint})") from None
    subs = []
    view = None
    try:
        tokens = RunKeys(run).alive_all if run else f"{ROOT}/{LAYOUT_VERSION}/*/alive/*"
        subs.append(watch_liveliness_into(session, tokens, mail))
        deadline = time.monotonic() + timeout_s
        pending: list = []
        while run is None or not pending:
            items = mail.get(0.1)
            for it in items:
                if isinstance(it, LivelinessEvent) and it.alive and it.key.endswith("/alive/world"):
                    run = run or it.key.split("/")[2]
                pending.append(it)
            if run is not None and any(isinstance(it, LivelinessEvent) and it.key == RunKeys(run).alive_world
                                       and it.alive for it in pending):
                break
            if time.monotonic() > deadline:
                raise EngineError(f"--connect: expected a running world{f' of run {run!r}' if run else ''} at "
                                  f"{connect} within {timeout_s:g} s, found none")
        keys = RunKeys(run)
        for k in (keys.obs_all, keys.cmd_all, keys.stop):
            subs.append(subscribe_into(session, k, mail))
        payload = asyncio.run(query_bytes(session, keys.config, timeout_s=min(10.0, timeout_s)))
        if payload is None:
            raise EngineError(f"--connect: expected the config of run {run!r} from its world, found no reply")
        conf = schema.decode(payload)
        if not isinstance(conf, Config):
            raise EngineError(f"{keys.config}: expected a config message, found {type(conf).__name__}")
        n = len(conf.setup["agents"])
        setups = [from_served(conf.setup, i) for i in range(n)]
        spec = ViewSpec.from_configs([a.controller for a in setups], setups[0].dt_s)
        view = LiveView(spec, *hostport, name=f"auvswarm watch {run}")
        asm = _Assembler(n, np.array([a.controller.vehicle.u_max_mps2 for a in setups], dtype=float),
                         spec.obstacles)
        if on_ready is not None:
            on_ready(view)
        frames = 0
        last = time.monotonic()
        done = False
        # liveliness items seen before the run was chosen are handled like any other
        items = [it for it in pending if it.key.startswith(keys.prefix + "/")]
        while not done:
            for it in items:
                if isinstance(it, LivelinessEvent):
                    who = it.key.rsplit("/", 1)[-1]
                    if who == "world":
                        done = done or not it.alive
                    elif who.isdigit() and int(who) < n:
                        asm.events.append((asm.t, int(who), "joined" if it.alive else "left"))
                        if not it.alive:
                            asm.gone.add(int(who))
                    continue
                try:
                    msg = schema.decode(it.payload)
                except schema.SchemaError:
                    continue
                if isinstance(msg, Observation):
                    asm.on_obs(msg)
                elif isinstance(msg, Decision):
                    asm.on_cmd(msg)
                elif isinstance(msg, Stop):
                    done = True
            frames += _show(view, asm, asm.ready())  # after all that has arrived (_Assembler)
            if done:
                break
            items = mail.get(0.2)
            if items:
                last = time.monotonic()
            elif time.monotonic() - last > timeout_s:
                raise EngineError(f"--connect: expected the traffic of run {run!r}, found none for {timeout_s:g} s")
        frames += _show(view, asm, asm.ready(flush=True))
        return {"run": run, "frames": frames}
    finally:
        if view is not None:
            view.close()
        for s in subs:
            s.close()
        session_cm.__exit__(None, None, None)


def _show(view: LiveView, asm: _Assembler, frames: list[Frame]) -> int:
    if len(asm.obstacles) != len(view.view.spec.obstacles):
        view.view.set_obstacles([(tuple(c), r) for c, r in asm.obstacles])
        view.listener.static_due = True
    for f in frames:
        view.view.track(f.t, f.p)
        if view.listener.count:
            view.show(f)
    return len(frames)
