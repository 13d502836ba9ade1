"""What a Zenoh run's processes cost, sampled by the world for its summary
(``cpu_ms_per_tick``, ``memory_mb``; bench/engines.py, bench/scale.py): CPU time and
proportional set size (PSS: a page shared by k processes counts 1/k in each) of the world,
the launcher and the agents, read with ``psutil``."""

from __future__ import annotations

import os
import time

import psutil

from world.engines.supervision import AgentProcesses


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` (all its threads); None when it is gone."""
    try:
        t = psutil.Process(pid).cpu_times()
    except psutil.Error:
        return None
    return t.user + t.system


def _memory_kb(pid: int) -> dict[str, float] | None:
    """PSS, the private (unshared) part and RSS of process ``pid`` (kB); None when unknown."""
    try:
        m = psutil.Process(pid).memory_full_info()
        return {"pss": m.pss / 1024, "private": m.uss / 1024, "rss": m.rss / 1024}
    except (psutil.Error, AttributeError):  # AttributeError: a platform without PSS
        return None


def memory_mb(procs: AgentProcesses | None) -> dict | None:
    """The run's memory now: PSS of this (the world) process, of the launcher and of the
    running agents (sum and mean), the agents' private memory and RSS (means) and the total
    PSS (MB)."""
    world = _memory_kb(os.getpid())
    if world is None:
        return None
    launcher = _memory_kb(procs.launcher.pid) if procs is not None and procs.launcher is not None else None
    agents = [m for p in (procs.procs.values() if procs is not None else ()) if p.poll() is None
              and (m := _memory_kb(p.pid)) is not None]

    def mean(key: str) -> float | None:
        return sum(a[key] for a in agents) / 1024 / len(agents) if agents else None

    out = {"world_pss": world["pss"] / 1024, "launcher_pss": launcher["pss"] / 1024 if launcher else None,
           "agents_pss": sum(a["pss"] for a in agents) / 1024, "n_agents": len(agents),
           "agent_pss_mean": mean("pss"), "agent_private_mean": mean("private"), "agent_rss_mean": mean("rss")}
    out["total_pss"] = out["world_pss"] + (out["launcher_pss"] or 0.0) + out["agents_pss"]
    return out


def cpu_now(procs: AgentProcesses | None) -> tuple[float, dict[int, float]]:
    """CPU seconds so far of this process and of every agent process it started (by pid)."""
    agents: dict[int, float] = {}
    for p in ([*procs.procs.values(), *procs.old] if procs is not None else ()):
        if (c := _cpu_s(p.pid)) is not None:
            agents[p.pid] = c
    return time.process_time(), agents


def cpu_per_tick(a, b, ticks: int) -> dict:
    """CPU ms per tick between samples ``a`` and ``b`` of ``cpu_now``: of this process
    (``world``: the run loop, the Zenoh threads) and of the agent processes this world
    started (``agents``: their sum, processes that ran from start to end only)."""
    if not ticks:
        return {"world": None, "agents": None, "n_agents": 0}
    both = [pid for pid in b[1] if pid in a[1]]
    return {"world": (b[0] - a[0]) / ticks * 1e3,
            "agents": (sum(b[1][pid] - a[1][pid] for pid in both) / ticks * 1e3) if both else None,
            "n_agents": len(both)}
