"""The agent processes a Zenoh world starts, through one launcher process: spawn, signal (the
process faults of ``faults.process``), reap (docs/architecture.md "Processes")."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import time
from pathlib import Path

from agent.launcher import Child, Launcher, LauncherError
from world.errors import EngineError

STOP_GRACE_S = 3.0


class AgentProcesses:
    """The agent processes this world started, forked by one launcher (``agent.launcher``;
    docs/architecture.md "Processes"): spawn, signal, reap; a dead launcher fails the run (``check``)."""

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
        deadline = time.monotonic() + grace_s
        for sig in (signal.SIGCONT, signal.SIGTERM, signal.SIGKILL):  # SIGCONT: a frozen agent cannot exit
            for p in procs:
                if p.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        p.send_signal(sig)
            for p in procs:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=max(0.05, deadline - time.monotonic()))
            if all(p.poll() is not None for p in procs):
                break
            deadline = time.monotonic() + 1.0
        if self.launcher is not None:
            self.launcher.close()
            self.launcher = None  # a second stop_all (the run's last finally) only reaps
