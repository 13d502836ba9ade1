"""Where a sweep's runs execute (docs/sweeps.md): a spawn-context process pool, or a Dask
cluster (a scheduler address, or ``"local"``: a LocalCluster on 127.0.0.1 with temporary mutual
TLS). Both pools are context managers giving ``(executor, stalled, stop)``: ``stalled()`` says
why waiting runs can never run (or None), ``stop()`` stops the workers on an interrupt. Light at
import time (no numpy), as ``world.tools.sweep``."""

from __future__ import annotations

import os
import re
import time

from world.errors import EngineError

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
DASK_NO_WORKER_S = 300.0  # a Dask sweep with pending runs and no worker for this long fails them
WATCH_S = 2.0  # how often a Dask sweep looks at its cluster while it waits
DASK_CONNECT_S = 30.0  # how long a Dask sweep tries to reach its scheduler


def _init_worker() -> None:
    """Spawn-worker initializer: one BLAS/OpenMP thread per worker (the pool already
    uses every core), unless the user set the variables."""
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")


def run_point(scenario_path: str, overrides: tuple[str, ...], run_dir: str) -> dict:
    """Worker: load the grid point and run it on the in-process engine (no progress
    bar, no figures)."""
    from world.truth.loop import run_inproc
    from world.truth.scenario import load_scenario

    return run_inproc(load_scenario(scenario_path, overrides), run_dir, progress=False, overwrite=True)


def outcome(fut) -> tuple[dict | None, str | None]:
    """(summary, None) of a finished run, or (None, the row's error)."""
    from concurrent.futures.process import BrokenProcessPool

    try:
        return fut.result(), None
    except BrokenProcessPool as exc:
        return None, f"BrokenProcessPool: a worker process died ({exc})"
    except Exception as exc:  # the worker's exception (or KilledWorker, CancelledError), the row's error
        return None, f"{type(exc).__name__}: {exc}"


class local_pool:
    """The spawn process pool as ``(executor, stalled, stop)``: never stalled (a dead
    worker breaks the pool, whose futures then fail)."""

    def __init__(self, n_jobs: int):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.pool = ProcessPoolExecutor(max_workers=n_jobs, mp_context=multiprocessing.get_context("spawn"),
                                        initializer=_init_worker)

    def __enter__(self):
        return self.pool, lambda: None, self._stop

    def _stop(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
        _terminate_workers(self.pool)

    def __exit__(self, *exc) -> None:
        self.pool.shutdown(wait=True)


def check_dask_address(address: str) -> str:
    """``address`` if it is ``"local"`` or a scheduler address ``tls://HOST:PORT`` /
    ``tcp://HOST:PORT``; else a ``ValueError`` worded ``--dask: expected X, found Y``."""
    if not isinstance(address, str) or not (address == "local" or re.fullmatch(r"(tcp|tls)://\S+:\d+", address)):
        raise ValueError(f"--dask: expected 'local' or a scheduler address tls://HOST:PORT (or tcp://), "
                         f"found {address!r}")
    return address


class dask_pool:
    """A Dask client as ``(executor, stalled, stop)``, on ``address`` or on a LocalCluster it
    starts (``"local"``: docs/sweeps.md)."""

    def __init__(self, address: str, n_jobs: int, say):
        try:
            import dask
            from distributed import Client, LocalCluster, Security
        except ImportError:
            raise EngineError("--dask: expected the 'distributed' package (pip install 'auvswarm[cluster]'), "
                              "found it missing") from None
        self.cluster = None
        if address == "local":
            # the scheduler and each worker also listen for HTTP (on 127.0.0.1, without TLS): only
            # the health route there (no pages of tasks, workers or logs, no metrics)
            with dask.config.set({"distributed.scheduler.http.routes": ["distributed.http.health"],
                                  "distributed.worker.http.routes": ["distributed.http.health"]}):
                self.cluster = LocalCluster(n_workers=n_jobs, threads_per_worker=1, processes=True,
                                            host="127.0.0.1", dashboard_address=None,
                                            security=Security.temporary())
            self.client = Client(self.cluster, security=self.cluster.security)
            say(f"sweep: Dask LocalCluster at {self.cluster.scheduler_address} ({n_jobs} worker processes)")
        else:
            if address.startswith("tcp://") and not re.match(r"tcp://(127\.|localhost:|\[::1\])", address):
                say(f"sweep: {address} is plain TCP (no encryption, no authentication); use tls:// "
                    f"(README \"Sweeps on a cluster\")")
            try:
                self.client = Client(address, timeout=f"{DASK_CONNECT_S:g}s")
            except OSError as exc:
                raise EngineError(f"--dask: expected a Dask scheduler at {address}, found none ({exc})") from None
            say(f"sweep: on the Dask cluster at {address} "
                f"({len(self.client.scheduler_info().get('workers', {}))} workers now)")
        self.executor = self.client.get_executor(pure=False)
        self._no_worker_since: float | None = None

    def __enter__(self):
        return self.executor, self._stalled, self._stop

    def _stalled(self) -> str | None:
        """Why the waiting runs cannot run (the client lost its scheduler, or no worker for
        DASK_NO_WORKER_S), or None."""
        if self.client.status == "connecting":  # reconnecting (bounded by the client's timeout, then "closed")
            return None
        if self.client.status != "running":
            return f"DaskError: the client lost the scheduler (status {self.client.status!r})"
        n = len(self.client.scheduler_info().get("workers", {}))
        now = time.monotonic()
        if n:
            self._no_worker_since = None
            return None
        if self._no_worker_since is None:
            self._no_worker_since = now
        if now - self._no_worker_since >= DASK_NO_WORKER_S:
            return f"DaskError: no worker on the cluster for {DASK_NO_WORKER_S:g} s"
        return None

    def _stop(self) -> None:
        self.executor.shutdown(wait=False)

    def __exit__(self, *exc) -> None:
        try:
            self.executor.shutdown(wait=exc[0] is None)
        finally:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()


def _terminate_workers(pool) -> None:
    """Terminate a process pool's workers (``terminate_workers`` from Python 3.14,
    the pool's process table before)."""
    stop = getattr(pool, "terminate_workers", None)
    if stop is not None:
        stop()
        return
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()
