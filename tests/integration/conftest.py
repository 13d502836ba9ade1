"""Helpers for the multi-process engine tests: real processes, real Zenoh on loopback.

Every launcher is started in its own session (process group) and killed with its whole
group at teardown, so a failing test leaves no agent behind."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
OBSTACLES = str(REPO / "scenarios" / "paper_obstacles.toml")


def pid_running(pid: int) -> bool:
    """``os.kill(pid, 0)`` succeeds and the process is not a zombie (re-parented orphans
    may be reaped late by a container's init)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def agent_pids(run_id: str, *, launcher: bool = False) -> dict:
    """{agent id: pid} of the running agent processes of run ``run_id``: the children named
    ``agent-K`` of its launcher (``python -m agent.launcher ... --run RUN_ID``), and any
    ``python -m agent ... --run RUN_ID`` started by hand; ``launcher``: the launcher's own
    pid as well, under the key ``"launcher"``."""
    out: dict = {}
    launchers: set[int] = set()
    procs: list[tuple[int, list[str], int, str]] = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            stat = (d / "stat").read_text()
            comm = (d / "comm").read_text().strip()
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv if a]
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        procs.append((int(d.name), args, ppid, comm))
        if "-m" in args and "agent.launcher" in args and run_id in args:
            launchers.add(int(d.name))
    for pid, args, ppid, comm in procs:
        if not pid_running(pid):
            continue
        if ppid in launchers and comm.startswith("agent-") and comm[6:].isdigit():
            out[int(comm[6:])] = pid
        elif "-m" in args and "agent" in args and run_id in args and "--id" in args:
            out[int(args[args.index("--id") + 1])] = pid
    if launcher:
        out.update(("launcher", pid) for pid in launchers if pid_running(pid))
    return out


def wait_for(pred, timeout_s: float, what: str, interval_s: float = 0.05):
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


class Launcher:
    """``python -m world.tools.cli run ...`` (the ``auvswarm run`` launcher) as a subprocess; with
    ``port`` it listens on loopback TCP (``tls/`` with ``--tls`` among the args) and writes the
    run's join files to ``credentials`` (``identity(name)`` reads one once it is there)."""

    def __init__(self, args: list[str], out: Path, run_id: str, port: int | None):
        self.out = out
        self.run_id = run_id
        proto = "tls" if "--tls" in args else "tcp"
        self.endpoint = f"{proto}/127.0.0.1:{port}" if port else None
        self.credentials = out.parent / f"{out.name}-credentials"
        cmd = [sys.executable, "-m", "world.tools.cli", "run", *args, "--out", str(out), "--no-figures",
               "--run-id", run_id]
        if port:
            cmd += ["--listen", self.endpoint, "--credentials", str(self.credentials)]
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     stdin=subprocess.DEVNULL, start_new_session=True, text=True)
        self.stdout = self.stderr = ""

    def wait(self, timeout_s: float) -> int:
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            self.stdout, self.stderr = self.proc.communicate()
            raise AssertionError(f"launcher did not finish within {timeout_s} s; stderr:\n{self.stderr}")
        return self.proc.returncode

    def identity_file(self, name: str, timeout_s: float = 30.0) -> Path:
        """The join file ``name`` (``agent-1``, ``observer``) once the world has written it."""
        path = self.credentials / f"{name}.json"
        wait_for(lambda: path.exists() or self.proc.poll() is not None, timeout_s, f"{path.name}")
        assert path.exists(), f"launcher exited before writing {path}"
        return path

    def identity(self, name: str):
        from bus.credentials import load_identity

        return load_identity(self.identity_file(name))

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


@pytest.fixture
def launch(tmp_path):
    """``launch(name, *args, port=False)`` starts a launcher writing to tmp_path/name."""
    from bus.zconfig import free_port

    started: list[Launcher] = []

    def _launch(name: str, *args: str, port: bool = False) -> Launcher:
        run_id = f"t-{name}-{os.getpid()}-{len(started)}"
        lx = Launcher(list(args), tmp_path / name, run_id, free_port() if port else None)
        started.append(lx)
        return lx

    yield _launch
    for lx in started:
        run_id = lx.run_id
        lx.kill()
        try:
            lx.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        for pid in agent_pids(run_id).values():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
