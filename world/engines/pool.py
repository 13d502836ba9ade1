"""What the two Zenoh engines' ``AgentPool``s share (docs/architecture.md "Processes"): the
hand-off from the Zenoh threads, presence from liveliness, the process-fault executor and the
checks of every command.

Hand-off. ``send`` publishes tick k's observations and ``collect`` waits in one place for
everything the Zenoh threads hand over (commands and liveliness changes, in arrival order,
through a ``bus.session.Mailbox``; no event loop: one thread hop per message) until the tick's
commands are in.

Process faults. A scheduled ``faults.process`` entry is executed on the real process
(``execute``): kill -> SIGKILL, freeze -> SIGSTOP, thaw -> SIGCONT, restart -> SIGKILL (if
running) and a new agent process with ``--incarnation``. An unscheduled loss (the token
disappears: a crash, ``kill -9``) -> ``World.process(i, "dead")`` (failsafe braking, the
channel stops delivering to and from it, neighbours time it out); a token that appears for a
dead agent (``auvswarm agent --id K --join RUN --connect EP``) -> ``process(i, "alive")``,
incarnation + 1 (``apply_live``; the state machine: ``faults.process``).

Command checks (README *Security*). A command whose ``id`` or packet ``sender`` is not its
key's agent, for a tick that is not current, a second one for the same tick, is rejected and
counted by reason (``rejected_by_reason``), never applied. A flood on one key is bounded
twice: at most ``MAX_PENDING_PER_KEY`` messages of a key wait in the mailbox (more are dropped
by the Zenoh thread), and at most ``MAX_MESSAGES_PER_TICK`` of an agent are decoded per tick;
the rest is dropped unread, counted as ``flood``, and lockstep does not wait for that agent in
that tick (failsafe unless its command was already in).
"""

from __future__ import annotations

import collections
import signal
import sys
import time

from bus import schema
from bus.keys import RunKeys, parse_id
from bus.messages import Decision
from bus.session import Mailbox, Received
from world.engines.supervision import AgentProcesses
from world.errors import EngineError
from world.truth.loop import ExchangePool
from world.truth.scenario import Scenario
from world.truth.sim import World

MAX_REJECT_EXAMPLES = 5
# Flood bounds (module docstring): an honest agent sends one command per tick (a late one
# now and then after a stall).
MAX_PENDING_PER_KEY = 64
MAX_MESSAGES_PER_TICK = 16
#: Why a command was rejected (``rejected_by_reason`` in the summary).
REJECT_REASONS = ("undecodable", "not_a_cmd", "unknown_agent", "id_mismatch", "packet_sender", "stale_tick",
                  "future_tick", "duplicate_tick", "unsolicited", "flood")


class ZenohPool(ExchangePool):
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
