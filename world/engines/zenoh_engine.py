"""The Zenoh engines (docs/design.md §3): ``lockstep`` and ``realtime``, and the launcher.

Process layout. ``auvswarm run --engine lockstep|realtime`` (``run``) *is* the world
process: it makes the run's identities (``bus.credentials``: one per agent, the world's, a
read-only observer's) in a private temporary directory (0700, files 0600), spawns the N
agent processes (each runs ``python -m agent --id K --run RUN --connect EP --credentials FILE
--parent PID``, forked by one launcher process, ``agent.launcher``, that this process starts
with ``subprocess.Popen`` before its own session opens and that serves the later spawns of
scheduled restarts too: the world itself never forks), then opens the
router-mode session the agents connect to, serves the run's ``config`` (a queryable: every
agent's ``world.truth.sim.agent_setups``, as ``inproc`` builds its controllers from), holds
the world's liveliness token, and waits until it has seen all N agent tokens. ``python -m
world`` is the same function with ``--agents external`` for agents started elsewhere.

The world's loop is ``world.truth.loop.run_loop`` (recording and summary are shared with
``inproc``); the engines are ``AgentPool``s: ``send`` publishes tick k's observations and
``collect`` waits in one place for everything the Zenoh threads hand over (commands and
liveliness changes, in arrival order, through a ``bus.session.Mailbox``; no event loop: one
thread hop per message) until the tick's commands are in. The loop records tick k - 1
between the two, while the agents compute. The agents this process spawns connect over a
Unix-domain socket beside the TCP listener (``local_link="tcp"``: over ``listen``):

* ``LockstepPool``: publish every live agent's observation, wait for every one of their
  commands for tick k (wall-clock deadline ``run.reply_timeout_s``; a late or missing agent
  is unresponsive for the tick: the world's failsafe, counted in ``unresponsive_ticks``).
  No wall clock enters any decision otherwise, so a run equals ``inproc`` with the same seed.
* ``RealtimePool``: tick k at wall time ``k dt / speed``; publish the observations (latest-only
  streams), apply the latest command of each agent (zero-order hold: a command is used
  until the next one arrives, for at most ``run.failsafe_hold_s`` of simulated time from
  the tick it first applies, then the world's failsafe; its packet is sent once), never wait.

Process faults. A scheduled ``faults.process`` entry is executed on the real process: kill ->
SIGKILL, freeze -> SIGSTOP, thaw -> SIGCONT, restart -> SIGKILL (if running) and a new agent
process with ``--incarnation``; lockstep waits for a restarted or thawed agent's token before
it sends the next observation, so schedules stay deterministic. An unscheduled loss (the
token disappears: a crash, ``kill -9``) -> ``World.process(i, "dead")`` (failsafe braking,
the channel stops delivering to and from it, neighbours time it out); a token that appears
for a dead agent (``auvswarm agent --id K --join RUN --connect EP``) -> ``process(i,
"alive")``, incarnation + 1 (the state machine: ``faults.process``).

Security (README *Security*). The router admits only the run's identities (user and
password; ``tls``: mutual TLS on the ``tls/`` listener too) and lets each do only what
``bus.session.run_access_control`` allows. ``credentials_dir`` also writes the join files for
remote agents and observers. Behind that, the world checks every command against its key and
the tick (``_ZenohPool.decode_cmd``, ``on_cmd``): a command whose ``id`` or packet ``sender`` is
not its key's agent, for a tick that is not current, a second one for the same tick, are
rejected and counted by reason (``rejected_by_reason``), never applied. A flood on one key is
bounded twice: at most ``MAX_PENDING_PER_KEY`` messages of a key wait in the mailbox (more are
dropped by the Zenoh thread), and at most ``MAX_MESSAGES_PER_TICK`` of an agent are decoded per
tick; the rest is dropped unread, counted as ``flood``, and lockstep does not wait for that
agent in that tick (failsafe unless its command was already in).

No orphans: agents exit when the world's token disappears or their parent changes.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from agent.launcher import Child, Launcher, LauncherError
from agent.setup import served_tree, tree_digest
from bus import schema
from bus.credentials import CredentialsError, RunCredentials, user_name, write_private
from bus.keys import RunKeys, check_run_id, parse_id
from bus.messages import Config, Decision, Start, Stop
from bus.session import (
    ConfigServer,
    Mailbox,
    Received,
    RouterAuth,
    SessionError,
    command_publisher,
    declare_alive,
    free_port,
    loopback_endpoint,
    check_endpoint,
    open_session,
    router_config,
    run_access_control,
    state_publisher,
    subscribe_into,
    unix_endpoint,
    watch_liveliness_into,
)
from world.truth.loop import ExchangePool, InprocAgents, run_loop
from world.errors import EngineError
from world.truth.recording import RecordingSink, check_new_run_dir, write_summary
from world.truth.scenario import ENGINES as RUN_ENGINES, Scenario
from world.truth.sim import World, agent_setups, failsafe_hold_steps

__all__ = ["EngineError", "run", "new_run_id", "agent_endpoint", "AgentProcesses",
           "LockstepPool", "RealtimePool", "ENGINES", "DEFAULT_STARTUP_TIMEOUT_S", "startup_timeout", "reply_timeout"]

ENGINES = tuple(e for e in RUN_ENGINES if e != InprocAgents.name)  # the engines of this module
LOCAL_LINKS = ("unix", "tcp")
# How long the world waits for every agent to declare itself alive. On a fresh checkout the
# launcher (agent.launcher) compiles the coverage kernel first (about 20 s of CPU, once; later it
# loads numba's cache in about 1 s); a spawned agent that exits is reported at once.
DEFAULT_STARTUP_TIMEOUT_S = 120.0
# ...plus this much per agent: the launcher forks them one after the other and each then opens
# its session, fetches its config and builds its controller on the same cores (README
# "Scaling": about 0.1 s of start-up per agent at N = 100 on 2 cores; 5x that as margin).
STARTUP_TIMEOUT_PER_AGENT_S = 0.5


def startup_timeout(n: int) -> float:
    """The default start-up timeout of an N-agent run (s)."""
    return DEFAULT_STARTUP_TIMEOUT_S + STARTUP_TIMEOUT_PER_AGENT_S * n


# Lockstep's reply deadline when run.reply_timeout_s is not given: a tick's CPU grows faster
# than N on a fixed machine (README "Scaling": 0.5 s round trip p99 at N = 100 on a quiet
# 2-core machine, and a loaded one missed 5 s twice), so the default grows with N.
REPLY_TIMEOUT_MIN_S = 5.0
REPLY_TIMEOUT_PER_AGENT_S = 0.1


def reply_timeout(scenario: Scenario) -> float:
    """Lockstep's wall-clock deadline for a command (s): ``run.reply_timeout_s``, or
    max(5, 0.1 N) s when it is not given."""
    given = scenario.run.reply_timeout_s
    return float(given) if given is not None else max(REPLY_TIMEOUT_MIN_S, REPLY_TIMEOUT_PER_AGENT_S * scenario.swarm.n)


STOP_GRACE_S = 3.0
MAX_REJECT_EXAMPLES = 5
# Flood bounds (module docstring): an honest agent sends one command per tick (a late one
# now and then after a stall).
MAX_PENDING_PER_KEY = 64
MAX_MESSAGES_PER_TICK = 16
#: Why a command was rejected (``rejected_by_reason`` in the summary).
REJECT_REASONS = ("undecodable", "not_a_cmd", "unknown_agent", "id_mismatch", "packet_sender", "stale_tick",
                  "future_tick", "duplicate_tick", "unsolicited", "flood")


def new_run_id(scenario: Scenario) -> str:
    """``<scenario name>-<8 hex>``, cut to a valid run id (the random part only names the run)."""
    base = re.sub(r"[^A-Za-z0-9_.-]", "-", scenario.name).strip("-._")[:40] or "run"
    if not base[0].isalnum():
        base = "r" + base
    return check_run_id(f"{base}-{secrets.token_hex(4)}")


def default_listen(tls: bool) -> str:
    """``tcp/127.0.0.1:<free port>`` (``tls/...`` with ``tls``)."""
    ep = loopback_endpoint(free_port())
    return "tls/" + ep.partition("/")[2] if tls else ep


def agent_endpoint(listen: str) -> str:
    """Where local agents connect for a world listening on ``listen``: a wildcard host
    (``0.0.0.0``, ``[::]``) becomes loopback."""
    check_endpoint(listen)
    proto, _, addr = listen.partition("/")
    host, sep, port = addr.rpartition(":")
    if sep and host in ("0.0.0.0", "", "*"):
        return f"{proto}/127.0.0.1:{port}"
    if sep and host in ("[::]", "::"):
        return f"{proto}/[::1]:{port}"
    return listen


# --- agent processes ----------------------------------------------------------------------------


class AgentProcesses:
    """The agent processes this world started: spawn, signal, reap. They are forked by one
    launcher process (``agent.launcher``: the agent's modules imported once, no Zenoh
    session in it; ``start_launcher`` before the world's own session opens, ``start`` once
    the world's router listens),
    share its process group (Ctrl-C reaches them too) and are told its pid (``--parent``):
    they exit when it does, and it exits with the world. A launcher that dies fails the run
    (``check``: ``EngineError``)."""

    def __init__(self, run_id: str, endpoint: str, n: int, *, join_timeout_s: float,
                 credentials: dict[int, Path] | None):
        self.run_id = run_id
        self.endpoint = endpoint
        self.n = n
        self.credentials = credentials  # agent id -> its identity file (private directory); None: benchmark
        self.join_timeout_s = join_timeout_s
        self.procs: dict[int, Child] = {}
        self.old: list[Child] = []
        self.launcher: Launcher | None = None

    def command(self, i: int, incarnation: int = 0) -> list[str]:
        """Agent ``i``'s arguments of ``python -m agent`` (a file path, never a password)."""
        cmd = ["--id", str(i), "--run", self.run_id, "--connect", self.endpoint,
               *(["--credentials", str(self.credentials[i])] if self.credentials is not None else
                 ["--no-credentials-for-benchmark"]),
               "--parent", str(self.launcher.pid), "--join-timeout", f"{self.join_timeout_s:g}"]
        if incarnation:
            cmd += ["--incarnation", str(incarnation)]
        return cmd

    def start_launcher(self) -> None:
        """Start the launcher process (``subprocess``: fork+exec in C); it imports while the
        world opens its session."""
        if self.launcher is None:
            self.launcher = Launcher(self.run_id, ready_timeout_s=self.join_timeout_s)

    def start(self, ids: list[int]) -> None:
        """Agents ``ids`` (incarnation 0), once the launcher is ready."""
        self.start_launcher()
        for i, c in zip(ids, self._launch([(self.command(i), f"agent-{i}") for i in ids])):
            self.procs[i] = c

    def _launch(self, requests):
        try:
            return self.launcher.spawn_many(requests)
        except LauncherError as exc:
            raise EngineError(str(exc)) from None

    def spawn(self, i: int, incarnation: int = 0) -> Child:
        old = self.procs.get(i)
        if old is not None:
            self.old.append(old)
        self.start_launcher()
        p = self.procs[i] = self._launch([(self.command(i, incarnation), f"agent-{i}")])[0]
        return p

    def check(self) -> None:
        """``EngineError`` when the launcher is gone (its agents went with it)."""
        if self.launcher is not None:
            try:
                self.launcher.check()
            except LauncherError as exc:
                raise EngineError(str(exc)) from None

    def running(self, i: int) -> bool:
        p = self.procs.get(i)
        return p is not None and p.poll() is None

    def exit_code(self, i: int) -> int | None:
        p = self.procs.get(i)
        return None if p is None else p.poll()

    def signal(self, i: int, sig: int) -> bool:
        """Send ``sig`` to agent ``i``'s process; False when there is none running."""
        p = self.procs.get(i)
        if p is None or p.poll() is not None:
            return False
        try:
            p.send_signal(sig)
        except ProcessLookupError:
            return False
        return True

    def stop_all(self, grace_s: float = STOP_GRACE_S) -> None:
        """Wait up to ``grace_s`` for every agent to exit (they got ``stop`` or lost the
        world), then SIGTERM, then SIGKILL; reap all."""
        procs = list(self.procs.values()) + self.old
        for p in procs:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGCONT)  # a frozen agent cannot exit
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + grace_s
        for sig in (None, signal.SIGTERM, signal.SIGKILL):
            for p in procs:
                if p.poll() is None and sig is not None:
                    try:
                        p.send_signal(sig)
                    except ProcessLookupError:
                        pass
            for p in procs:
                try:
                    p.wait(timeout=max(0.05, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
            if all(p.poll() is not None for p in procs):
                break
            deadline = time.monotonic() + 1.0
        if self.launcher is not None:
            self.launcher.close()
            self.launcher = None  # a second stop_all (the run's last finally) only reaps


# --- the pools ----------------------------------------------------------------------------------


class _ZenohPool(ExchangePool):
    """What both engines share: the Zenoh threads -> this thread hand-off (``mail``: commands
    and liveliness events), presence from liveliness, the process-fault executor, command
    decoding with rejection counts."""

    name = "zenoh"

    def __init__(self, scenario: Scenario, session, keys: RunKeys, mail: Mailbox,
                 procs: AgentProcesses | None, *, startup_timeout_s: float, obs_publisher):
        self.s = scenario
        self.n = scenario.swarm.n
        self.session = session
        self.keys = keys
        self.mail = mail
        self.procs = procs
        self.startup_timeout_s = startup_timeout_s
        self.obs_pub = [obs_publisher(session, keys.obs(i)) for i in range(self.n)]
        self.present = [False] * self.n
        self.expect_gone = [False] * self.n
        self.frozen = [False] * self.n  # SIGSTOPped by us: its token may expire with the lease
        self.pending_live: list[tuple[int, bool]] = []
        self.abort: str | None = None
        self.rejected: collections.Counter[str] = collections.Counter()
        self.reject_examples: list[str] = []
        self.unresponsive = [0] * self.n
        self.commands = 0
        self.joins: list[tuple[float, int]] = []
        self.tick_messages = [0] * self.n  # messages of each agent this tick (MAX_MESSAGES_PER_TICK)
        self.flooded: set[int] = set()  # agents past the bound this tick
        self.flood_ticks = [0] * self.n
        self._dropped_seen: dict[str, int] = {}

    # -- the hand-off --------------------------------------------------------------------------

    def new_tick(self) -> None:
        """Reset the per-tick message counts (``MAX_MESSAGES_PER_TICK``)."""
        self.tick_messages = [0] * self.n
        self.flooded = set()

    def pump(self, timeout: float | None = 0.0) -> None:
        """Handle everything the Zenoh threads queued, waiting up to ``timeout`` s for the
        first item (0: do not wait). Commands are decoded here, not on Zenoh's threads; past
        ``MAX_MESSAGES_PER_TICK`` an agent's messages are dropped unread."""
        items = self.mail.get(timeout)
        if self.mail.dropped_total != sum(self._dropped_seen.values()):
            self._count_mailbox_drops()
        counts, n = self.tick_messages, self.n
        for item in items:
            if type(item) is Received:
                i = parse_id(item.key)
                if i is not None and i < n:
                    if counts[i] >= MAX_MESSAGES_PER_TICK:
                        self.rejected["flood"] += 1
                        self.mark_flooded(i)
                        continue
                    counts[i] += 1
                d = self.decode_cmd(item.key, item.payload)
                if d is not None:
                    self.commands += 1
                    self.on_cmd(d)
            else:  # LivelinessEvent
                self.on_live(item.key, item.alive)

    def _count_mailbox_drops(self) -> None:
        for key, count in list(self.mail.dropped.items()):
            new = count - self._dropped_seen.get(key, 0)
            if new:
                self._dropped_seen[key] = count
                self.rejected["flood"] += new
                i = parse_id(key)
                if i is not None and i < self.n:
                    self.mark_flooded(i)

    def mark_flooded(self, i: int) -> None:
        """Agent ``i`` sent more than the bounds allow this tick: not waited for any more."""
        if i in self.flooded:
            return
        self.flooded.add(i)
        self.flood_ticks[i] += 1
        if self.flood_ticks[i] <= 3:
            print(f"world: agent {i} flooded {self.keys.cmd(i)} (more than {MAX_MESSAGES_PER_TICK} messages in a "
                  f"tick): the rest of the tick's messages dropped unread", file=sys.stderr, flush=True)

    def wait(self, deadline: float) -> bool:
        """``pump`` once, waiting until ``deadline`` (``time.monotonic()``) at most; False
        when the deadline has passed."""
        remaining = deadline - time.monotonic()
        self.pump(remaining if remaining > 0 else 0.0)
        return remaining > 0

    def reject(self, reason: str, what: str) -> None:
        """Count a rejected message under ``reason`` (``REJECT_REASONS``); the first few are
        printed and kept in ``rejected_examples``."""
        self.rejected[reason] += 1
        if len(self.reject_examples) < MAX_REJECT_EXAMPLES:
            self.reject_examples.append(f"{reason}: {what}")
            print(f"world: command rejected ({reason}): {what}", file=sys.stderr, flush=True)

    def decode_cmd(self, key: str, payload: bytes) -> Decision | None:
        """The command on ``key`` if its body agrees with the key: a ``cmd`` message whose
        ``id``, and whose packet's ``sender``, are the key's agent; else rejected (None)."""
        i = parse_id(key)
        if i is None or i >= self.n:
            self.reject("unknown_agent", f"key: expected {self.keys.prefix}/cmd/<id in 0 .. {self.n - 1}>, "
                                         f"found {key!r}")
            return None
        try:
            d = schema.decode(payload)
        except schema.SchemaError as exc:
            self.reject("undecodable", f"{key}: {exc}")
            return None
        if not isinstance(d, Decision):
            self.reject("not_a_cmd", f"{key}: expected a cmd message, found {type(d).__name__}")
            return None
        if d.agent != i:
            self.reject("id_mismatch", f"{key}: cmd.id: expected {i} (the key's id), found {d.agent}")
            return None
        if d.packet is not None and d.packet.sender != i:
            self.reject("packet_sender", f"{key}: cmd.pkt.id: expected {i} (the key's id), found {d.packet.sender}")
            return None
        return d

    def on_live(self, key: str, alive: bool) -> None:
        i = parse_id(key)
        if i is None or i >= self.n:
            return
        self.present[i] = alive
        self.pending_live.append((i, alive))

    def on_cmd(self, d: Decision) -> None:
        raise NotImplementedError

    # -- startup ------------------------------------------------------------------------------

    def wait_for_agents(self) -> None:
        """Until all N agent tokens were seen; ``EngineError`` naming the missing agents (and
        any spawned process that already exited) after ``startup_timeout_s``."""
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            self.pending_live.clear()
            missing = [i for i in range(self.n) if not self.present[i]]
            if not missing:
                return
            if self.procs is not None:
                self.procs.check()
                dead = [(i, self.procs.exit_code(i)) for i in missing if self.procs.exit_code(i) is not None]
                if dead:
                    raise EngineError("startup: agent process " + ", ".join(
                        f"{i} exited with code {c}" for i, c in dead) + " before joining (see its stderr above)")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise EngineError(f"startup: expected all {self.n} agents to join run {self.keys.run!r} within "
                                  f"{self.startup_timeout_s:g} s, missing: {', '.join(map(str, missing))}")
            self.check_abort()
            self.pump(min(remaining, 0.1))

    def check_abort(self) -> None:
        if self.abort is not None:
            raise KeyboardInterrupt(f"aborted by {self.abort}")

    # -- world state ----------------------------------------------------------------------------

    def execute(self, world: World, *, wait: bool) -> None:
        """Execute on the real processes the effects of the world's process transitions
        (``faults.process.RULES``)."""
        if self.procs is not None:
            self.procs.check()  # a dead launcher fails the run (its agents died with it)
        for tr in world.take_transitions():
            i = tr.agent
            if self.procs is None or not tr.effect:
                continue
            if tr.effect == "kill":
                self.expect_gone[i] = self.present[i]
                self.procs.signal(i, signal.SIGKILL)
            elif tr.effect == "suspend":
                self.frozen[i] = True
                self.procs.signal(i, signal.SIGSTOP)
            elif tr.effect == "resume":
                self.procs.signal(i, signal.SIGCONT)
                if self.present[i] and not any(j == i for j, _ in self.pending_live):
                    self.frozen[i] = False  # thawed within the lease: it never left
            elif tr.effect == "respawn":
                if self.procs.running(i):
                    self.expect_gone[i] = self.present[i]
                    self.procs.signal(i, signal.SIGKILL)
                    self.procs.procs[i].wait()  # SIGKILL: at once (the Zenoh threads keep queueing meanwhile)
                    if wait:
                        deadline = time.monotonic() + 2.0
                        while self.present[i] and self.wait(min(deadline, time.monotonic() + 0.05)):
                            pass
                self.present[i] = False
                self.procs.spawn(i, tr.incarnation)
            else:
                raise ValueError(f"effect: expected 'kill', 'suspend', 'resume' or 'respawn', found {tr.effect!r}")

    def apply_live(self, world: World) -> None:
        """Liveliness changes -> world reports: an unexpected loss of a live agent is
        ``"dead"``, a token of a dead agent ``"alive"`` (a join: a new incarnation). A frozen
        agent's token expires with its lease: ignored (it comes back on thaw)."""
        events, self.pending_live = self.pending_live, []
        for i, alive in events:
            if not alive:
                if self.expect_gone[i]:
                    self.expect_gone[i] = False
                elif not (self.frozen[i] or self.present[i]) and world.processes.can_apply(i, "dead"):
                    # (a frozen agent's lease expiry, or a stale event, is not a loss)
                    print(f"world: agent {i} lost at t = {world.t:.1f} s (liveliness token gone)",
                          file=sys.stderr, flush=True)
                    world.process(i, "dead")
            elif world.processes.can_apply(i, "alive"):
                tr = world.process(i, "alive")
                self.joins.append((world.t, i))
                print(f"world: agent {i} rejoined at t = {world.t:.1f} s (incarnation {tr.incarnation})",
                      file=sys.stderr, flush=True)
            elif world.status[i] == "alive":
                self.frozen[i] = False

    def await_present(self, i: int, world: World) -> bool:
        """Lockstep: wait for a restarted or thawed agent's token (deterministic: the
        observation goes out only once it can be received); mark it dead on timeout."""
        deadline = time.monotonic() + self.startup_timeout_s
        while not self.present[i]:
            self.check_abort()
            if self.procs is not None and i in self.procs.procs and not self.procs.running(i):
                break
            if not self.wait(min(deadline, time.monotonic() + 0.1)):
                break  # the deadline passed
        if self.present[i]:
            # a token may be re-announced before the subscriptions of a reconnected client
            end = time.monotonic() + 0.05
            while self.wait(end):
                pass
            return True
        code = self.procs.exit_code(i) if self.procs is not None else None
        why = f"its process exited with code {code}" if code is not None else \
            f"no token within {self.startup_timeout_s:g} s"
        print(f"world: agent {i} did not (re)join at t = {world.t:.1f} s ({why}); marked dead",
              file=sys.stderr, flush=True)
        world.process(i, "dead")
        return False

    # -- the run loop's side ---------------------------------------------------------------------

    def close(self) -> None:
        pass

    def stats(self) -> dict:
        return {
            "run_id": self.keys.run,
            "commands_received": self.commands,
            "rejected_messages": sum(self.rejected.values()),
            "rejected_by_reason": {r: self.rejected[r] for r in REJECT_REASONS if self.rejected[r]},
            "rejected_examples": list(self.reject_examples),
            "flood_ticks": {str(i): c for i, c in enumerate(self.flood_ticks) if c},
            "unresponsive_ticks": {str(i): c for i, c in enumerate(self.unresponsive) if c},
            "joins": [[t, i] for t, i in self.joins],
        }


def _percentiles_ms(samples: list[float]) -> dict:
    if not samples:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(samples) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": int(a.size)}


class LockstepPool(_ZenohPool):
    """Deterministic: every live agent's command for tick k before the world steps."""

    name = "lockstep"

    def __init__(self, *args, **kw):
        super().__init__(*args, obs_publisher=command_publisher, **kw)
        self.k = -1
        self.expected: set[int] = set()
        self.got: dict[int, Decision] = {}
        self.rtt_s: list[float] = []
        self.overhead_s: list[float] = []
        self.timeout_s = reply_timeout(self.s)
        self.t_sent = 0.0
        self.deadline = 0.0

    def on_cmd(self, d: Decision) -> None:
        """Keep agent i's first command for the current tick k; anything else is rejected."""
        i = d.agent
        if d.k == self.k:
            if i in self.got:
                self.reject("duplicate_tick", f"cmd/{i}: a second cmd for tick {d.k}")
            elif i in self.expected:
                self.got[i] = d
            else:
                self.reject("unsolicited", f"cmd/{i}: no observation of tick {d.k} was sent to agent {i}")
        elif d.k < self.k:
            self.reject("stale_tick", f"cmd/{i}: cmd.k: expected {self.k} (the current tick), found {d.k}")
        else:
            self.reject("future_tick", f"cmd/{i}: cmd.k: expected {self.k} (the current tick), found {d.k}")

    def on_live(self, key: str, alive: bool) -> None:
        super().on_live(key, alive)
        i = parse_id(key)
        if not alive and i is not None and i in self.expected:
            self.expected.discard(i)  # it will not answer; apply_live marks it dead

    def send(self, world: World, observations) -> None:
        """Tick k's observations out to every live, present agent (in id order); the
        replies are ``collect``'s."""
        self.pump()
        self.check_abort()
        self.execute(world, wait=True)
        self.apply_live(world)
        need = [i for i, o in enumerate(observations) if o is not None and world.status[i] == "alive"]
        for i in need:
            if not self.present[i]:
                self.await_present(i, world)
        self.k = world.k
        self.new_tick()
        self.got = {}
        expected = self.expected = {i for i in need if self.present[i] and world.status[i] == "alive"}
        self.t_sent = time.perf_counter()
        order = sorted(expected)
        for i, data in zip(order, [schema.encode(observations[i]) for i in order]):
            self.obs_pub[i].put_bytes(data)
        self.deadline = time.monotonic() + self.timeout_s

    def collect(self, world: World) -> dict[int, Decision]:
        """Every expected command of tick k, or what came within ``reply_timeout_s``
        (the others are counted unresponsive: the world brakes them)."""
        got, expected, deadline, flooded = self.got, self.expected, self.deadline, self.flooded
        # on_live may shrink self.expected (an agent that left will not answer); a flooding
        # agent is not waited for (it loses the tick)
        while not (expected - flooded) <= got.keys() and self.abort is None and self.wait(deadline):
            pass
        self.check_abort()
        if expected and expected <= got.keys():
            rtt = time.perf_counter() - self.t_sent
            self.rtt_s.append(rtt)
            ms = [d.diagnostics.compute_ms for d in got.values()]
            if all(math.isfinite(m) for m in ms):
                # the round trip without the slowest agent's controller step: transport,
                # encode/decode, wake-ups, waiting for a core
                self.overhead_s.append(max(0.0, rtt - max(ms) * 1e-3))
        for i in sorted(self.expected - self.got.keys()):
            self.unresponsive[i] += 1
            if self.unresponsive[i] <= 3 and i not in self.flooded:
                print(f"world: agent {i} unresponsive at tick {self.k} (no command within "
                      f"{self.timeout_s:g} s): failsafe", file=sys.stderr, flush=True)
        got = {i: d for i, d in self.got.items() if i in self.expected}
        self.expected = set()
        self.apply_live(world)
        return got

    def stats(self) -> dict:
        out = super().stats()
        out["reply_timeout_s"] = self.timeout_s
        out["tick_rtt_ms"] = _percentiles_ms(self.rtt_s)
        out["tick_overhead_ms"] = _percentiles_ms(self.overhead_s)
        return out


class RealtimePool(_ZenohPool):
    """The world on the wall clock; commands held until the next one arrives."""

    name = "realtime"

    def __init__(self, *args, speed: float, **kw):
        super().__init__(*args, obs_publisher=state_publisher, **kw)
        self.speed = float(speed)
        self.period_s = self.s.dt_s / self.speed
        self.hold_ticks = failsafe_hold_steps(self.s)  # the failsafe contract (README "The failsafe")
        self.first_k = [0] * self.n  # the tick each agent's held command first applied
        self.wall0: float | None = None
        self.held: list[tuple[Decision, float, int] | None] = [None] * self.n  # (cmd, arrival, incarnation)
        self.fresh = [False] * self.n
        self.late_ticks = 0
        self.max_lag_s = 0.0
        self.held_ticks = 0
        self.stale_ticks = 0
        self.lag_ticks: list[int] = []
        self._current_inc = [0] * self.n
        self.sent_k = -1  # the last tick whose observations went out

    def on_cmd(self, d: Decision) -> None:
        """Hold agent i's newest command; one for a tick not yet observed, an older or a
        second one for the held tick is rejected."""
        i = d.agent
        if d.k > self.sent_k:
            self.reject("future_tick", f"cmd/{i}: cmd.k: expected at most {self.sent_k} (the last observed tick), "
                                       f"found {d.k}")
            return
        h = self.held[i]
        if h is not None and h[2] == self._current_inc[i] and d.k <= h[0].k:
            if d.k == h[0].k:
                self.reject("duplicate_tick", f"cmd/{i}: a second cmd for tick {d.k}")
            else:
                self.reject("stale_tick", f"cmd/{i}: cmd.k: expected more than {h[0].k} (the held command's), "
                                          f"found {d.k}")
            return
        self.held[i] = (d, time.perf_counter(), self._current_inc[i])
        self.fresh[i] = True

    def _pace(self, k: int) -> None:
        """Wait for tick k's wall time, handling commands as they arrive."""
        now = time.monotonic()
        if self.wall0 is None:
            self.wall0 = now
        target = self.wall0 + k * self.period_s
        if target > now:
            while self.wait(target) and self.abort is None:
                pass
        else:
            self.pump()
            lag = now - target
            self.max_lag_s = max(self.max_lag_s, lag)
            if lag > self.period_s:
                self.late_ticks += 1

    def exchange(self, world: World, observations) -> dict[int, Decision]:
        self._pace(world.k)
        self.new_tick()
        self.check_abort()
        self.execute(world, wait=False)
        self.apply_live(world)
        for i in range(self.n):
            if world.incarnation[i] != self._current_inc[i] or world.status[i] == "dead":
                self._current_inc[i] = world.incarnation[i]
                self.held[i] = None  # an old process's command dies with it
        order = [i for i, o in enumerate(observations) if o is not None and world.status[i] == "alive"
                 and self.present[i]]
        for i, data in zip(order, [schema.encode(observations[i]) for i in order]):
            self.obs_pub[i].put_bytes(data)
        self.sent_k = world.k
        out: dict[int, Decision] = {}
        for i in range(self.n):
            h = self.held[i]
            if h is None or world.status[i] != "alive" or h[2] != world.incarnation[i]:
                continue
            d = h[0]
            if self.fresh[i]:
                self.fresh[i] = False
                self.first_k[i] = world.k
                self.lag_ticks.append(world.k - d.k)
                out[i] = dataclasses.replace(d, k=world.k)
            elif world.k - self.first_k[i] >= self.hold_ticks:
                self.stale_ticks += 1  # held for the contract's hold: World.apply's failsafe
                self.unresponsive[i] += 1
            else:
                self.held_ticks += 1
                out[i] = dataclasses.replace(d, k=world.k, packet=None)  # the packet went out once
        return out

    def stats(self) -> dict:
        out = super().stats()
        lag = np.asarray(self.lag_ticks, dtype=float)
        out.update({
            "speed": self.speed,
            "late_ticks": self.late_ticks,
            "max_world_lag_ms": self.max_lag_s * 1e3,
            "held_ticks": self.held_ticks,
            "stale_ticks": self.stale_ticks,
            "command_lag_ticks_mean": float(lag.mean()) if lag.size else None,
            "command_lag_ticks_max": int(lag.max()) if lag.size else None,
            "command_lag_ticks_p99": float(np.percentile(lag, 99)) if lag.size else None,
        })
        return out


# --- CPU accounting (bench/engines.py) ------------------------------------------------------------


def _proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` (all its threads), from /proc; None
    where there is no /proc or no such process."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _pss_kb(pid: int) -> dict[str, int] | None:
    """Proportional set size (a page shared by k processes counts 1/k in each) and the
    private (unshared) part of process ``pid``, in kB, from /proc/PID/smaps_rollup; None
    where there is none."""
    try:
        with open(f"/proc/{pid}/smaps_rollup", "rb") as f:
            rows = dict(line.split(b":", 1) for line in f.read().splitlines()[1:] if b":" in line)
        kb = {k.decode(): int(v.split()[0]) for k, v in rows.items()}
        return {"pss": kb["Pss"], "private": kb["Private_Clean"] + kb["Private_Dirty"], "rss": kb["Rss"]}
    except (OSError, KeyError, ValueError, IndexError):
        return None


def _memory_mb(procs: AgentProcesses | None) -> dict | None:
    """The run's memory now: PSS of this (the world) process, of the launcher and of the
    running agents (sum and mean), the agents' private memory (mean) and the total PSS (MB)."""
    world = _pss_kb(os.getpid())
    if world is None:
        return None
    launcher = _pss_kb(procs.launcher.pid) if procs is not None and procs.launcher is not None else None
    agents = [m for p in (procs.procs.values() if procs is not None else ()) if p.poll() is None
              and (m := _pss_kb(p.pid)) is not None]
    mb = 1.0 / 1024
    out = {"world_pss": world["pss"] * mb, "launcher_pss": launcher["pss"] * mb if launcher else None,
           "agents_pss": sum(a["pss"] for a in agents) * mb, "n_agents": len(agents),
           "agent_pss_mean": sum(a["pss"] for a in agents) * mb / len(agents) if agents else None,
           "agent_private_mean": sum(a["private"] for a in agents) * mb / len(agents) if agents else None,
           "agent_rss_mean": sum(a["rss"] for a in agents) * mb / len(agents) if agents else None}
    out["total_pss"] = out["world_pss"] + (out["launcher_pss"] or 0.0) + out["agents_pss"]
    return out


def _cpu_now(procs: AgentProcesses | None) -> tuple[float, dict[int, float]]:
    agents: dict[int, float] = {}
    if procs is not None:
        for p in [*procs.procs.values(), *procs.old]:
            c = _proc_cpu_s(p.pid)
            if c is not None:
                agents[p.pid] = c
    return time.process_time(), agents


def _cpu_per_tick(a, b, ticks: int) -> dict:
    """CPU ms per tick of this process (``world``: the run loop, the Zenoh threads) and
    of the agent processes this world started (``agents``: their sum, processes that
    ran from start to end only)."""
    if not ticks:
        return {"world": None, "agents": None, "n_agents": 0}
    both = [pid for pid in b[1] if pid in a[1]]
    return {"world": (b[0] - a[0]) / ticks * 1e3,
            "agents": (sum(b[1][pid] - a[1][pid] for pid in both) / ticks * 1e3) if both else None,
            "n_agents": len(both)}


# --- the world process --------------------------------------------------------------------------


def run(scenario: Scenario, out_dir: str | Path, *, engine: str, progress: bool | None = None,
        listen: str | None = None, overwrite: bool = False, speed: float | None = None, run_id: str | None = None,
        spawn_agents: bool = True, startup_timeout_s: float | None = None,
        local_link: str = "unix", tls: bool = False, credentials_dir: str | Path | None = None,
        insecure_for_benchmark: bool = False, view=None) -> dict:
    """Run ``scenario`` on a Zenoh engine with this process as the world (and launcher,
    with ``spawn_agents``; module docstring); write the run directory; return the summary
    (summary.json plus the engine's counters: ``rejected_messages``, ``unresponsive_ticks``,
    ``tick_rtt_ms``...).

    ``local_link``: how the agents this process spawns connect, ``"unix"`` (a Unix-domain
    socket in a fresh temporary directory, the default) or ``"tcp"`` (``listen``).

    Security (module docstring): the router always authenticates and authorises; ``tls``:
    mutual TLS with run CAs on ``listen`` (a ``tls/HOST:PORT`` endpoint; default
    ``tls/127.0.0.1:<free port>``); ``credentials_dir``: also write the join files for remote
    agents and observers there (``agent-<k>.json``, ``observer.json``; a 0700 directory).
    ``insecure_for_benchmark``: no authentication and no access control, only for measuring
    what they cost (``bench/engines.py``).

    Everything runs on this (the main) thread: the run loop, and in each ``collect`` the
    wait for what the Zenoh threads queue into the pool's ``Mailbox``. SIGINT/SIGTERM set
    the pool's ``abort`` and wake that wait; the run stops at the next check (the tick in
    progress is not applied) and ``KeyboardInterrupt`` is raised."""
    t_start = time.perf_counter()  # summary["startup_s"]: to the first tick
    if threading.current_thread() is not threading.main_thread():
        raise EngineError("the Zenoh engines install signal handlers: call run() from the main thread")
    if engine not in ENGINES:
        raise ValueError(f"engine: expected one of {', '.join(ENGINES)}, found {engine!r}")
    speed = float(scenario.run.realtime_speed if speed is None else speed)
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed: expected a finite number > 0, found {speed!r}")
    run_id = check_run_id(run_id) if run_id is not None else new_run_id(scenario)
    listen = check_endpoint(listen) if listen is not None else default_listen(tls)
    if insecure_for_benchmark and (tls or credentials_dir is not None):
        raise ValueError("insecure_for_benchmark: expected no tls and no credentials_dir with it, found them")
    if tls != listen.startswith("tls/"):
        raise EngineError(f"--listen: expected a tls/HOST:PORT endpoint with --tls, found {listen!r}" if tls else
                          f"--listen: expected --tls with a tls/ endpoint, found {listen!r} without it")
    keys = RunKeys(run_id)
    if startup_timeout_s is None:
        startup_timeout_s = startup_timeout(scenario.swarm.n)
    check_new_run_dir(out_dir, overwrite=overwrite)  # the Recorder's check, before any process starts
    n = scenario.swarm.n
    setup = served_tree(agent_setups(scenario, engine, speed))
    setup_digest = tree_digest(setup)
    config = schema.encode(Config(run=run_id, digest=setup_digest, setup=setup))
    if local_link not in LOCAL_LINKS:
        raise ValueError(f"local_link: expected one of {', '.join(LOCAL_LINKS)}, found {local_link!r}")
    listen_on = [listen]
    # the run's private directory (mkdtemp: mode 0700): the identities of the agents we
    # spawn, the router's password dictionary and the agents' socket; removed at the end
    private = tempfile.mkdtemp(prefix="auvswarm-")
    try:
        creds = RunCredentials.make(run_id, n, tls=tls)
        files = creds.write_join_files(private)
        agent_files = {k: files[user_name("agent", k)] for k in range(n)}
        dictionary = write_private(os.path.join(private, "users.txt"), creds.dictionary())
        if credentials_dir is not None:
            written = creds.write_join_files(credentials_dir)
            print(f"world: join files for run {run_id} in {credentials_dir}: "
                  f"{', '.join(p.name for p in written.values())}", file=sys.stderr, flush=True)
    except CredentialsError as exc:
        shutil.rmtree(private, ignore_errors=True)
        raise EngineError(f"--{exc}") from None
    auth = None if insecure_for_benchmark else \
        RouterAuth(world=creds.world, dictionary_file=str(dictionary),
                   access_control=run_access_control(run_id, n, tls=tls))
    unix = spawn_agents and local_link == "unix"
    if unix:
        # the agents we start connect over a Unix-domain socket beside the TCP listener (no
        # port to expose; ``bench/engines.py --local-link`` compares the two); tools and
        # remote agents use ``listen``, and the router forwards between the two
        listen_on.append(unix_endpoint(os.path.join(private, "world.sock")))
    procs = AgentProcesses(run_id, listen_on[-1] if unix else agent_endpoint(listen), n,
                           join_timeout_s=startup_timeout_s, credentials=None if auth is None else agent_files) \
        if spawn_agents else None

    abort: list[str] = []
    pool_ref: list[_ZenohPool] = []
    mail = Mailbox(max_pending_per_key=MAX_PENDING_PER_KEY)

    def on_signal(signum: int, frame) -> None:  # main thread, between two bytecodes
        name = signal.Signals(signum).name
        abort.append(name)
        for p in pool_ref:
            p.abort = name
        mail.wake()  # reentrant: safe in a signal handler

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    mode = "NO authentication (benchmark)" if auth is None else "mutual TLS + passwords" if tls else "passwords"
    print(f"world: run {run_id} ({engine}, {n} agents) listening on {listen} ({mode}, access control "
          f"{'off' if auth is None else 'on'})", file=sys.stderr, flush=True)
    try:
        if procs is not None:
            procs.start_launcher()  # it imports the agent's modules while our session opens
        try:
            # lockstep: the low-latency transport (a put writes to the link in this thread);
            # realtime keeps the pipeline, whose DROP congestion control sheds stale state
            with open_session(router_config(listen=listen_on, auth=auth, low_latency=engine == "lockstep")) as session:
                try:
                    return _serve_session(session, scenario, out_dir, keys, mail, procs, config, pool_ref, abort,
                                          engine=engine, speed=speed, startup_timeout_s=startup_timeout_s,
                                          progress=progress, overwrite=overwrite, digest_=setup_digest, view=view,
                                          t_start=t_start,
                                          link=(local_link if unix else "tcp") if procs is not None else None,
                                          security="none" if auth is None else "tls" if tls else "usrpwd")
                finally:
                    if procs is not None:  # while the router still routes: the agents' bye reaches observers
                        procs.stop_all()
        except SessionError as exc:
            raise EngineError(f"--listen: cannot open a router session on {' and '.join(listen_on)} "
                              f"({exc})") from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if procs is not None:
            procs.stop_all()
        shutil.rmtree(private, ignore_errors=True)


def _serve_session(session, scenario, out_dir, keys, mail, procs, config, pool_ref, abort, *, engine,
                   speed, startup_timeout_s, progress, overwrite, digest_, link, security, view=None,
                   t_start: float | None = None) -> dict:
    cls = LockstepPool if engine == "lockstep" else RealtimePool
    extra = {"speed": speed} if engine == "realtime" else {}
    # the config first: the router listens from its open on, so a tool connecting at once
    # finds the queryable as soon as possible (it still queries until answered: README *Security*)
    config_server = ConfigServer(session, keys.config, config)
    live_sub = watch_liveliness_into(session, keys.alive_all, mail)
    cmd_sub = subscribe_into(session, keys.cmd_all, mail, remote_only=True)
    stop_pub = command_publisher(session, keys.stop)
    start_pub = command_publisher(session, keys.start)
    pool = cls(scenario, session, keys, mail, procs, startup_timeout_s=startup_timeout_s, **extra)
    pool_ref.append(pool)
    if abort:
        pool.abort = abort[0]
    stopped = False
    with config_server, live_sub, cmd_sub:
        with declare_alive(session, keys.alive_world):
            try:
                if procs is not None:
                    # the router listens and serves the config: every agent's first connection
                    # attempt and config query are answered (the launcher forks; we never do)
                    procs.start(list(range(scenario.swarm.n)))
                pool.wait_for_agents()
                startup_s = None if t_start is None else time.perf_counter() - t_start
                start_pub.put(Start(run=keys.run, digest=digest_, t0=0.0))
                cpu0 = _cpu_now(procs)
                sinks = [RecordingSink(scenario, out_dir, engine=pool.name, overwrite=overwrite)]
                summary = run_loop(scenario, pool, sinks + ([view] if view is not None else []), progress=progress)
                cpu = _cpu_per_tick(cpu0, _cpu_now(procs), summary["ticks"])
                memory = _memory_mb(procs)  # the agents still run: before stop
                stop_pub.put(Stop(reason="done"))
                stopped = True
            finally:
                if not stopped:
                    stop_pub.put(Stop(reason="aborted"))
    summary.update(pool.stats())
    summary["cpu_ms_per_tick"] = cpu
    summary["startup_s"] = startup_s  # run() to all agents joined (launcher, imports, sessions, configs)
    summary["launcher_ready_s"] = procs.launcher.ready_s if procs is not None and procs.launcher else None
    summary["memory_mb"] = memory
    summary["agents_link"] = link  # how the spawned agents connected: "unix", "tcp"; None: external
    summary["security"] = security  # "usrpwd", "tls"; "none" only in the benchmark's comparison
    summary["agents_lost"] = sorted(set(summary.get("agents_lost", [])))
    write_summary(out_dir, summary)
    return summary

