"""The agent launcher ("zygote"): one process that imports the agent's heavy modules once and
forks one child per agent (docs/architecture.md, "Processes"; docs/zenoh.md, "Shutdown and processes").

``python -m agent.launcher --parent WORLD_PID --run RUN`` imports what every agent process imports
and loads the numba kernels (``preload``), freezes the collector's heap (``gc.freeze``) and forks
on request; a child runs ``agent.__main__.cli(argv)`` and leaves with ``os._exit``. It forks only
while single-threaded (no Zenoh session, no event loop, no thread: docs/zenoh.md).

Protocol (the world's side is :class:`Launcher`): on stdin one JSON object per line,
``{"argv": [...], "name": "agent-K"}`` (a credentials *file path*, never a password); on stdout
``ready PID SECONDS`` once the imports are done, ``spawned PID`` per request in order, ``exit PID
CODE`` when a child ended (CODE as ``subprocess.Popen.returncode``), ``error TEXT`` for a request
it could not serve. The children inherit the launcher's stderr (the world's) and are named
``agent-K`` (``/proc/PID/comm``).

Lifetime: the launcher dies with the world, every child with the launcher (``PR_SET_PDEATHSIG``,
``agent.cliargs.die_with_parent``, and a poll of the parent); at the end of its stdin it SIGKILLs
and reaps its children. It ignores SIGINT.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import time

from agent.cliargs import PR_SET_NAME, PR_SET_PDEATHSIG, ArgParser, integer, prctl

__all__ = ["Launcher", "LauncherError", "Child", "serve"]

PARENT_POLL_S = 0.2


class LauncherError(RuntimeError):
    """The launcher is gone or refused a request; the message says which and why."""


# --- the launcher process -----------------------------------------------------------------------


def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return 1  # no /proc: cannot tell; the launcher itself starts no thread


def preload() -> None:
    """Import what every agent process imports and load the coverage and neighbour kernels
    (compiled once per checkout, cached in agent/__pycache__)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy loads (world/tools/cli.py)
    import concurrent.futures.thread  # noqa: F401  (asyncio.to_thread's pool, agent.node)

    import agent.__main__  # noqa: F401  (agent.node, bus.session, zenoh)
    import agent.safety  # noqa: F401  (imported by the first Controller; agent.qp, daqp)
    from agent import controllers, coverage

    coverage.load_kernel()
    controllers.neighbour_kernel()


def _write(line: str) -> None:
    data = (line + "\n").encode()
    while data:
        data = data[os.write(1, data):]


def _child(argv: list[str], name: str, wake_fds: tuple[int, int]) -> None:
    """The forked child: an agent process running ``python -m agent ARGV``. Never returns."""
    code = 1
    try:
        prctl(PR_SET_NAME, name.encode()[:15])
        signal.set_wakeup_fd(-1)
        for sig in (signal.SIGCHLD, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for fd in wake_fds:
            os.close(fd)
        null = os.open(os.devnull, os.O_RDWR)
        os.dup2(null, 0)
        os.dup2(null, 1)  # the protocol stays the launcher's
        os.close(null)
        from agent.__main__ import cli

        code = cli(argv)
    except SystemExit as exc:  # argparse's usage errors (code 2), sys.exit
        code = exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 1
        if not isinstance(exc.code, int) and exc.code is not None:
            print(exc.code, file=sys.stderr)
    except KeyboardInterrupt:  # Ctrl-C before the agent's own handlers: quietly, as SIGINT
        code = 130
    except BaseException:  # a bug: the traceback, as python -m agent would print it
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stderr.flush()
        finally:
            os._exit(code if isinstance(code, int) and 0 <= code < 256 else 1)


def serve(parent_pid: int) -> int:
    """The launcher's main loop (module docstring); returns its exit code."""
    prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))
    if os.getppid() != parent_pid:
        print(f"agent launcher: --parent: expected the launching process {os.getppid()}, found {parent_pid}",
              file=sys.stderr, flush=True)
        return 1
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    t0 = time.perf_counter()
    preload()
    import gc

    gc.collect()
    gc.freeze()  # the children's collections leave the shared objects (and their pages) alone
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_r, False)
    os.set_blocking(wake_w, False)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.set_wakeup_fd(wake_w)
    children: set[int] = set()
    _write(f"ready {os.getpid()} {time.perf_counter() - t0:.3f}")
    buf = b""
    eof = False
    while not eof:
        if os.getppid() != parent_pid:
            break  # the world is gone (PR_SET_PDEATHSIG covers Linux at once)
        try:
            ready, _, _ = select.select([0, wake_r], [], [], PARENT_POLL_S)
        except InterruptedError:
            ready = []
        if wake_r in ready:
            with contextlib.suppress(BlockingIOError):
                while os.read(wake_r, 512):
                    pass
        _reap(children)
        if 0 not in ready:
            continue
        chunk = os.read(0, 65536)
        if not chunk:
            eof = True
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            if line.strip():
                _spawn(line, children, (wake_r, wake_w))
    for pid in children:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 5.0
    while children and time.monotonic() < deadline:
        _reap(children)
        time.sleep(0.01)
    return 0


def _spawn(line: bytes, children: set[int], wake_fds: tuple[int, int]) -> None:
    try:
        req = json.loads(line)
        argv, name = req["argv"], str(req.get("name", "agent"))
        if not (isinstance(argv, list) and all(isinstance(a, str) for a in argv)):
            raise ValueError(f"argv: expected a list of strings, found {argv!r}")
    except (ValueError, KeyError, TypeError) as exc:
        _write(f"error request: {exc}".replace("\n", " "))
        return
    n = _threads()
    if n != 1:
        _write(f"error fork: expected a single-threaded launcher, found {n} threads")
        return
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:
        _child(argv, name, wake_fds)
    children.add(pid)
    _write(f"spawned {pid}")


def _reap(children: set[int]) -> None:
    while children:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        children.discard(pid)
        _write(f"exit {pid} {os.waitstatus_to_exitcode(status)}")


# --- the world's side ---------------------------------------------------------------------------


class Child:
    """A forked agent as the world sees it; the subset of ``subprocess.Popen`` the engines
    use (``pid``, ``poll``, ``wait``, ``send_signal``, ``returncode``). Signals go through a
    pidfd where the platform has one (no pid reuse can redirect them)."""

    def __init__(self, launcher: "Launcher", pid: int):
        self.launcher = launcher
        self.pid = pid
        self.returncode: int | None = None
        self._pidfd: int | None = None
        if hasattr(os, "pidfd_open"):
            with contextlib.suppress(OSError):  # already gone: its exit line is on the way
                self._pidfd = os.pidfd_open(pid)

    def poll(self) -> int | None:
        if self.returncode is None:
            self.launcher.pump(0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.returncode is None:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired(f"agent pid {self.pid}", timeout)
            self.launcher.pump(0.2 if left is None else min(left, 0.2))
            if self.launcher.gone is not None and self.returncode is None:
                self._ended(-int(signal.SIGKILL))  # PR_SET_PDEATHSIG: killed with the launcher
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is not None:
            return
        if self._pidfd is not None:
            signal.pidfd_send_signal(self._pidfd, sig)
        else:
            os.kill(self.pid, sig)

    def _ended(self, code: int) -> None:
        self.returncode = code
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None


class Launcher:
    """Start the launcher process (``python -m agent.launcher``) and spawn agents through it.

    ``spawn(argv)`` returns a :class:`Child` once the launcher reports its pid (the first
    spawn waits for the launcher's imports: up to ``ready_timeout_s``). ``check()`` raises
    :class:`LauncherError` when the launcher has exited."""

    def __init__(self, run_id: str, *, ready_timeout_s: float):
        self.ready_timeout_s = ready_timeout_s
        # OPENBLAS_NUM_THREADS: set by preload before numpy loads, for the launcher and its children
        self.proc = subprocess.Popen([sys.executable, "-m", "agent.launcher", "--parent", str(os.getpid()),
                                      "--run", run_id], stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True)
        self.pid = self.proc.pid
        os.set_blocking(self.proc.stdout.fileno(), False)
        self.children: dict[int, Child] = {}
        self.early_exits: dict[int, int] = {}  # exit lines before their spawned line was read
        self.spawned: list[int] = []
        self.errors: list[str] = []
        self.ready_s: float | None = None  # the launcher's own import time
        self.gone: int | None = None
        self._buf = b""

    def pump(self, timeout: float = 0.0) -> None:
        """Read the launcher's replies, waiting up to ``timeout`` s for the first."""
        fd = self.proc.stdout.fileno()
        if self.gone is not None:
            return
        if timeout > 0:
            select.select([fd], [], [], timeout)
        while True:
            try:
                chunk = os.read(fd, 65536)
            except BlockingIOError:
                return
            if not chunk:
                self.gone = self.proc.wait()
                for c in self.children.values():
                    if c.returncode is None:
                        c._ended(-int(signal.SIGKILL))
                return
            self._buf += chunk
            *lines, self._buf = self._buf.split(b"\n")
            for line in lines:
                self._line(line.decode(errors="replace"))

    def _line(self, line: str) -> None:
        word, _, rest = line.partition(" ")
        if word == "ready":
            self.ready_s = float(rest.split()[1])
        elif word == "spawned":
            self.spawned.append(int(rest))
        elif word == "exit":
            pid, code = (int(x) for x in rest.split())
            c = self.children.get(pid)
            if c is None:
                self.early_exits[pid] = code
            else:
                c._ended(code)
        elif word == "error":
            self.errors.append(rest)

    def check(self) -> None:
        self.pump(0.0)
        if self.gone is not None:
            raise LauncherError(f"agent launcher: expected the launcher process {self.pid} to run until the end, "
                                f"found it exited with code {self.gone}; its agents are gone with it")

    def spawn_many(self, requests: list[tuple[list[str], str]]) -> list[Child]:
        """One child per ``(argv, name)``, in order."""
        self.check()
        data = "".join(json.dumps({"argv": argv, "name": name}) + "\n" for argv, name in requests).encode()
        try:
            self.proc.stdin.write(data)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            self.pump(1.0)
            self.check()
            raise LauncherError(f"agent launcher: cannot send to launcher process {self.pid}") from None
        out: list[Child] = []
        deadline = time.monotonic() + (self.ready_timeout_s if self.ready_s is None else 30.0)
        while len(out) < len(requests):
            if self.errors:
                raise LauncherError(f"agent launcher: {self.errors.pop(0)}")
            if self.spawned:
                pid = self.spawned.pop(0)
                c = self.children[pid] = Child(self, pid)
                if pid in self.early_exits:
                    c._ended(self.early_exits.pop(pid))
                out.append(c)
                continue
            self.check()
            left = deadline - time.monotonic()
            if left <= 0:
                raise LauncherError(f"agent launcher: expected {len(requests)} agents started within "
                                    f"{self.ready_timeout_s:g} s, found {len(out)} (launcher pid {self.pid})")
            self.pump(min(left, 0.2))
        return out

    def close(self, timeout_s: float = 5.0) -> None:
        """End the launcher (it SIGKILLs children still running) and reap it."""
        with contextlib.suppress(OSError):
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.pump(0.0)
        self.proc.stdout.close()


def main(argv: list[str] | None = None) -> int:
    p = ArgParser(prog="python -m agent.launcher",
                  description="Fork agent processes for a world (started by the world; reads requests on stdin).")
    p.add_argument("--parent", dest="parent_pid", type=integer(1), required=True, metavar="PID")
    p.add_argument("--run", default=None, metavar="RUN", help="the run it serves (names the process)")
    args = p.parse_args(argv)
    return serve(args.parent_pid)


if __name__ == "__main__":
    sys.exit(main())
