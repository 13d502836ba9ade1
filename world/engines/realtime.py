"""The ``realtime`` engine's pool (docs/design.md §3): the world on the wall clock.

Tick k at wall time ``k dt / speed``; publish the observations (latest-only streams), apply
the latest command of each agent (zero-order hold: a command is used until the next one
arrives, for at most ``run.failsafe_hold_s`` of simulated time from the tick it first
applies, then the world's failsafe; its packet is sent once), never wait."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from bus import schema
from bus.messages import Decision
from bus.session import state_publisher
from world.engines.pool import ZenohPool
from world.truth.sim import World, failsafe_hold_steps


class RealtimePool(ZenohPool):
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
        for i, data in zip(order, schema.encode_many([observations[i] for i in order])):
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
