"""The ``lockstep`` engine's pool (docs/design.md §3): deterministic over Zenoh.

Publish every live agent's observation, wait for every one of their commands for tick k
(wall-clock deadline ``reply_timeout``; a late or missing agent is unresponsive for the tick:
the world's failsafe, counted in ``unresponsive_ticks``). A restarted or thawed agent's token
is awaited before its next observation goes out, so fault schedules stay deterministic. No
wall clock enters any decision otherwise, so a run equals ``inproc`` with the same seed."""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from bus import schema
from bus.keys import parse_id
from bus.messages import Decision
from bus.session import command_publisher
from world.engines.pool import ZenohPool
from world.truth.scenario import Scenario
from world.truth.sim import World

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


def _percentiles_ms(samples: list[float]) -> dict:
    if not samples:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(samples) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": int(a.size)}


class LockstepPool(ZenohPool):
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
        for i, data in zip(order, schema.encode_many([observations[i] for i in order])):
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
