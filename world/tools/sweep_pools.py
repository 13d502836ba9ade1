"""Where a sweep's runs execute (docs/sweeps.md): a spawn-context process pool, or a Dask cluster.
Both pools are context managers giving ``(executor, stalled, stop)``: ``stalled()`` says why waiting
runs can never run (or None), ``stop()`` stops the workers on an interrupt. Light at import time
(no numpy), as ``world.tools.sweep``."""

from __future__ import annotations

import contextlib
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


@contextlib.contextmanager
def local_pool(n_jobs: int):
    """The spawn process pool as ``(executor, stalled, stop)``: never stalled (a dead
    worker breaks the pool, whose futures then fail)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    pool = ProcessPoolExecutor(max_workers=n_jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker)

    def stop() -> None:
        pool.shutdown(wait=False, cancel_futures=True)
        _terminate_workers(pool)

    try:
        yield pool, lambda: None, stop
    finally:
        pool.shutdown(wait=True)


def check_dask_address(address: str) -> str:
    """``address`` if it is ``"local"`` or a scheduler address ``tls://HOST:PORT`` /
    ``tcp://HOST:PORT``; else a ``ValueError`` worded ``--dask: expected X, found Y``."""
    if not isinstance(address, str) or not (address == "local" or re.fullmatch(r"(tcp|tls)://\S+:\d+", address)):
        raise ValueError(f"--dask: expected 'local' or a scheduler address tls://HOST:PORT (or tcp://), "
                         f"found {address!r}")
    return address


@contextlib.contextmanager
def dask_pool(address: str, n_jobs: int, say):
    """A Dask client as ``(executor, stalled, stop)``, on ``address`` or on a LocalCluster it
    starts (``"local"``: docs/sweeps.md)."""
    try:
        import dask
        from distributed import Client, LocalCluster, Security
    except ImportError:
        raise EngineError("--dask: expected the 'distributed' package (pip install 'auvswarm[cluster]'), "
                          "found it missing") from None
    cluster = None
    if address == "local":
        # the scheduler and each worker also listen for HTTP (on 127.0.0.1, without TLS): only
        # the health route there (no pages of tasks, workers or logs, no metrics)
        with dask.config.set({"distributed.scheduler.http.routes": ["distributed.http.health"],
                              "distributed.worker.http.routes": ["distributed.http.health"]}):
            cluster = LocalCluster(n_workers=n_jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=None, security=Security.temporary())
        client = Client(cluster, security=cluster.security)
        say(f"sweep: Dask LocalCluster at {cluster.scheduler_address} ({n_jobs} worker processes)")
    else:
        if address.startswith("tcp://") and not re.match(r"tcp://(127\.|localhost:|\[::1\])", address):
            say(f"sweep: {address} is plain TCP (no encryption, no authentication); use tls:// "
                f"(docs/sweeps.md)")
        try:
            client = Client(address, timeout=f"{DASK_CONNECT_S:g}s")
        except OSError as exc:
            raise EngineError(f"--dask: expected a Dask scheduler at {address}, found none ({exc})") from None
        say(f"sweep: on the Dask cluster at {address} ({len(client.scheduler_info().get('workers', {}))} workers now)")
    executor = client.get_executor(pure=False)
    no_worker_since: float | None = None

    def stalled() -> str | None:
        """Why the waiting runs cannot run (the client lost its scheduler, or no worker for
        DASK_NO_WORKER_S), or None."""
        nonlocal no_worker_since
        if client.status == "connecting":  # reconnecting (bounded by the client's timeout, then "closed")
            return None
        if client.status != "running":
            return f"DaskError: the client lost the scheduler (status {client.status!r})"
        now = time.monotonic()
        if client.scheduler_info().get("workers", {}):
            no_worker_since = None
            return None
        if no_worker_since is None:
            no_worker_since = now
        if now - no_worker_since >= DASK_NO_WORKER_S:
            return f"DaskError: no worker on the cluster for {DASK_NO_WORKER_S:g} s"
        return None

    ok = False
    try:
        yield executor, stalled, lambda: executor.shutdown(wait=False)
        ok = True
    finally:
        try:
            executor.shutdown(wait=ok)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()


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
