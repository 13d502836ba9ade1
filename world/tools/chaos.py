"""``auvswarm chaos``: deterministic simulation testing of the swarm (docs/chaos.md).

One seed draws a whole scenario (swarm, vehicles, obstacles, start, channel, partitions, process
faults) from the seed alone, within the bounds of :data:`BOUNDS`, as a mapping the scenario loader
accepts; the run is checked against the named invariants of :data:`INVARIANTS` on the in-process
engine and, for a sampled share of the seeds, on ``lockstep`` and ``realtime``; a failing seed is
shrunk (:func:`shrink`, greedy, one reduction at a time, while the same invariant still fails) to a
small scenario written as a regression file (``tests/regressions/``, replayed by
tests/test_regressions.py). The seeds run in the sweep's pools (``world.tools.sweep_pools``).
Light at import time (no numpy), as ``world.tools.sweep``."""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from world.tools import sweep_pools as pools
from world.tools.sweep_pools import check_dask_address

__all__ = ["BOUNDS", "INVARIANTS", "ChaosResult", "EngineRun", "ShrinkResult", "bounds_table", "chaos",
           "Verdict", "check_dask_address", "check_invariants", "draw_scenario", "engines_for", "parse_regression",
           "PLANTED", "planted_kill", "reductions", "regression_text", "run_case", "shrink", "summarise_case"]

ROOT = Path(__file__).resolve().parents[2]
CSV_FILE = "chaos.csv"
RESULTS_DIR = "results"
SCENARIOS_DIR = "scenarios"
RUNS_DIR = "runs"
REGRESSIONS_DIR = "regressions"
SHRINK_DIR = "shrink"
#: Bumped whenever the generator draws differently: a result of another version is rerun.
GENERATOR_VERSION = 5
#: The chaos draws' own seed stream: child ``(CHAOS_KEY,)`` of ``SeedSequence(seed)`` (the run's
#: own streams are its children 0-4, docs/scenarios.md "Seeds"), one grandchild per aspect.
CHAOS_KEY = 0xC4A05
STREAMS = ("size", "domain", "vehicles", "start", "obstacles", "channel", "partitions", "process", "engines",
           "navigation", "current")

PASS, FAIL, NA = "pass", "fail", "n/a"

# ----------------------------------------------------------------------------- the bounds

#: (probability, N low, N high, duration low, duration high): fewer simulated seconds for large N.
N_BANDS = ((0.6, 2, 8, 15.0, 40.0), (0.3, 9, 20, 8.0, 20.0), (0.1, 21, 40, 5.0, 10.0))
DOMAIN_SIDE_M = (2000.0, 8000.0)
DOMAIN_ASPECT = (1.0, 2.0)
P_EQUAL = 0.5  # each per-agent key: one value for all agents with this probability
PER_AGENT_RANGES = {"capability": (1.0, 3.0), "r_sense_m": (300.0, 1000.0), "v_max_mps": (2.0, 6.0),
                    "u_max_mps2": (0.5, 2.0)}
UNEQUAL_FORMS = ("list", "uniform", "linspace", "choice", "pattern")
OBSTACLES = (0, 10)
OBSTACLE_RADIUS_M = (50.0, 400.0)
OBSTACLE_START_GAP_M = 10.0  # beyond the start clearance: obstacles leave the start square free
START_FILL = (0.05, 0.35)  # share of the start square the agents' separation disks fill (the loader draws to ~0.45)
START_HALF_WIDTH_MIN_M = 60.0  # and at least the separation: two agents that far apart in a smaller square take long
# An agent has no constraint for a neighbour it has not heard yet (docs/chaos.md "Failures found"):
# at t = 0 nobody has heard anybody until the first packets arrive (latency_s, losses). The start
# separation is the clearance plus what two vehicles can close from rest in the channel's blind time
# (``blind_time_s``: the delays, and the losses until a pair has heard each other but for BLIND_P).
BLIND_P = 1.0e-6
START_GAP_M = 5.0  # on top of the clearance and the closing distance
P_START_OFF_CENTRE = 0.5
P_SENSING = 0.5
P_NO_PACKETS = 0.5  # run.record_packets = false (a recording option: the packet table is a third of a run's cost)
# (probability the key is set, low, high); otherwise its default (the perfect channel's value)
CHANNEL_DRAWS = {"latency_s": (0.6, 0.0, 2.0), "jitter_s": (0.3, 0.0, 0.5), "dropout": (0.7, 0.0, 0.9),
                 "burst_len": (0.5, 1.0, 20.0), "corrupt": (0.4, 0.0, 0.3), "duplicate": (0.2, 0.0, 0.2),
                 "reorder": (0.2, 0.0, 0.2)}
P_PROPAGATION = 0.3
RANGE_MODELS = (("none", 0.4), ("hard", 0.2), ("snr", 0.2), ("logistic", 0.2))
RANGE_M = (500.0, 3000.0)
PARTITION_WINDOWS = ((0, 0.6), (1, 0.25), (2, 0.15))
PARTITION_LEN_S = (2.0, 20.0)  # below agent.neighbour_timeout_s (30 s): docs/failsafe.md
PARTITION_START_S = 10.0  # windows open after this and the blind time: a pair cut off first may never have heard each other
FAULTS_PER_KIND = (0, 3)
FAULT_KINDS = ("kill", "freeze", "restart")
FREEZE_FOR_S = (0.5, 15.0)
P_NAVIGATION = 0.4  # [navigation] dead reckoning with fixes, else perfect navigation
NAV_DRIFT = (0.0, 0.02)  # drift_fraction: a good DVL 0.2-0.5 %, a low-grade unit 1-2 % (docs/sea.md)
NAV_HEADING_DEG = (0.0, 1.0)
NAV_INITIAL_SIGMA_M = (0.0, 5.0)
NAV_FIX_PERIOD_S = (5.0, 120.0)  # or no fixes (P_NAV_NO_FIX)
P_NAV_NO_FIX = 0.1
NAV_FIX_DEPTH_M = (0.0, 500.0)
NAV_FIX_ACCURACY = (0.001, 0.01)
NAV_FIX_LOSS = (0.0, 0.5)
NAV_CONFIDENCE = (0.95, 0.999)  # drawn with 50 %, else the default 0.99
P_CURRENT = 0.4  # [current] a Gauss-Markov uniform part and a field, else no current
CURRENT_MEAN_SHARE = 0.2  # the uniform part's mean speed: up to this share of the slowest v_max
CURRENT_SIGMA_MPS = (0.0, 0.05)
CURRENT_TAU_S = (60.0, 1200.0)
CURRENT_FIELD_SHARE = 0.1  # the field's largest speed over the domain: up to this share of the slowest v_max
CURRENT_FIELDS = (("uniform", 0.5), ("shear", 0.25), ("vortex", 0.25))
CURRENT_CORE_M = (100.0, 1000.0)
LOCKSTEP_RATE = 0.02
REALTIME_RATE = 0.01
REALTIME_MAX_N = 10  # realtime runs N + 1 processes on the wall clock: more than the shared cores keep up with

#: The table of docs/chaos.md "The generator's bounds" (:func:`bounds_table`; the test keeps them equal).
BOUNDS: tuple[tuple[str, str, str], ...] = (
    ("swarm.n", "2-40", "a band, then uniform in it: " + "; ".join(
        f"{p:.0%} {lo}-{hi}" for p, lo, hi, _, _ in N_BANDS)),
    ("duration_s", "5-40 s", "uniform in the band's range: " + "; ".join(
        f"N {lo}-{hi}: {dlo:g}-{dhi:g} s" for _, lo, hi, dlo, dhi in N_BANDS)),
    ("domain.bounds_m", f"sides {DOMAIN_SIDE_M[0]:g}-{DOMAIN_SIDE_M[1] * DOMAIN_ASPECT[1]:g} m",
     f"a side uniform in {DOMAIN_SIDE_M[0]:g}-{DOMAIN_SIDE_M[1]:g} m, the other that times an aspect uniform "
     f"in {DOMAIN_ASPECT[0]:g}-{DOMAIN_ASPECT[1]:g}; the density's centres and decay scaled with it"),
    *((f"swarm.{k}", f"{lo:g}-{hi:g}", f"one value for all ({P_EQUAL:.0%}) or unequal: an explicit list or a form "
       f"({', '.join(f for f in UNEQUAL_FORMS if f != 'list')})") for k, (lo, hi) in PER_AGENT_RANGES.items()),
    ("obstacles", f"{OBSTACLES[0]}-{OBSTACLES[1]}, radius {OBSTACLE_RADIUS_M[0]:g}-{OBSTACLE_RADIUS_M[1]:g} m",
     f"centre uniform in the domain, redrawn until the surface is {OBSTACLE_START_GAP_M:g} m beyond the start "
     "clearance from the start square (else left out)"),
    ("swarm.start_min_separation_m", "clearance + closing in the blind time",
     "from the channel: an agent has no constraint for a neighbour it has not heard, and at t = 0 it has heard "
     "none; the blind time T is the channel's delays (latency, jitter, reorder hold, propagation, one step) "
     f"plus the losses' time until a pair has heard each other but for a chance of {BLIND_P:g} (iid: "
     "ln P / ln p steps, bursts: ln P / ln(1 - 1/burst_len)); the separation is d_safe + margin + "
     f"min(u_max T^2, 2 v_max T) + {START_GAP_M:g} m with the swarm's largest u_max and v_max (56 m on a "
     "perfect channel)"),
    ("swarm.start_half_width_m", f"fill {START_FILL[0]:g}-{START_FILL[1]:g}, >= {START_HALF_WIDTH_MIN_M:g} m",
     "the half width at which disks of the separation fill that share of the square (the loader's random start "
     "draws up to ~0.45), at least the separation and at most the domain's; centred "
     f"({1 - P_START_OFF_CENTRE:.0%}) or anywhere inside the domain"),
    ("partition.mode", "full, sensing", f"sensing with {P_SENSING:.0%}"),
    ("run.record_packets", "true, false", f"false with {P_NO_PACKETS:.0%} (the packet table costs a third of a run)"),
    *((f"faults.channel.{k}", f"{lo:g}-{hi:g}", f"uniform with {p:.0%}, else the default")
      for k, (p, lo, hi) in CHANNEL_DRAWS.items()),
    ("faults.channel.dropout with bursts", "<= burst_len / (1 + burst_len)", "capped to the loader's bound"),
    ("faults.channel.propagation", "true, false", f"true with {P_PROPAGATION:.0%}"),
    ("faults.channel.range_model", ", ".join(m for m, _ in RANGE_MODELS),
     ", ".join(f"{m} {p:.0%}" for m, p in RANGE_MODELS) + f"; range_m uniform {RANGE_M[0]:g}-{RANGE_M[1]:g} m"),
    ("faults.channel.partitions", f"0-{PARTITION_WINDOWS[-1][0]} windows of {PARTITION_LEN_S[0]:g}-"
     f"{PARTITION_LEN_S[1]:g} s", ", ".join(f"{k}: {p:.0%}" for k, p in PARTITION_WINDOWS) +
     f"; start uniform from max({PARTITION_START_S:g} s, the blind time) to the end (none in a shorter run: a "
     "pair cut off first may never have heard each other), one or two random groups (the rest one more); shorter than "
     "agent.neighbour_timeout_s (a longer silence breaks the failsafe envelope's premise)"),
    ("faults.process", f"{FAULTS_PER_KIND[0]}-{FAULTS_PER_KIND[1]} of each of " + ", ".join(FAULT_KINDS),
     f"times uniform in the run; each on a random agent it is a valid transition for (a frozen agent is left "
     f"alone until its thaw); freeze for_s uniform {FREEZE_FOR_S[0]:g}-{FREEZE_FOR_S[1]:g} s; a restart only "
     "while every other agent is alive and unfrozen, and after a restart no kill or freeze of an agent not "
     "restarted (a restarted controller knows no neighbour: a silent one it never learns of)"),
    ("navigation.model", "none, dead_reckoning", f"dead_reckoning with {P_NAVIGATION:.0%}: drift_fraction "
     f"{NAV_DRIFT[0]:g}-{NAV_DRIFT[1]:g}, heading_error_deg {NAV_HEADING_DEG[0]:g}-{NAV_HEADING_DEG[1]:g} and "
     f"initial_sigma_m {NAV_INITIAL_SIGMA_M[0]:g}-{NAV_INITIAL_SIGMA_M[1]:g} (each with 50%, else 0), a fix every "
     f"{NAV_FIX_PERIOD_S[0]:g}-{NAV_FIX_PERIOD_S[1]:g} s (none with {P_NAV_NO_FIX:.0%}) from a station anywhere in "
     f"the domain at depth {NAV_FIX_DEPTH_M[0]:g}-{NAV_FIX_DEPTH_M[1]:g} m, accuracy {NAV_FIX_ACCURACY[0]:g}-"
     f"{NAV_FIX_ACCURACY[1]:g} of the slant range, fix_loss {NAV_FIX_LOSS[0]:g}-{NAV_FIX_LOSS[1]:g}, confidence "
     f"{NAV_CONFIDENCE[0]:g}-{NAV_CONFIDENCE[1]:g} with 50%; the start separation and the obstacles' gap grow by "
     "the initial error bounds (a start feasible for the robust rows)"),
    ("current.model", "none, gauss_markov", f"gauss_markov with {P_CURRENT:.0%}: mean speed up to "
     f"{CURRENT_MEAN_SHARE:g} of the slowest v_max in a uniform direction, sigma_mps {CURRENT_SIGMA_MPS[0]:g}-"
     f"{CURRENT_SIGMA_MPS[1]:g}, tau_s {CURRENT_TAU_S[0]:g}-{CURRENT_TAU_S[1]:g}, clamps the mean +- (3 sigma + "
     "0.02 m/s); the field " + ", ".join(f"{m} {p:.0%}" for m, p in CURRENT_FIELDS) + f", its largest speed over "
     f"the domain up to {CURRENT_FIELD_SHARE:g} of the slowest v_max (vortex core {CURRENT_CORE_M[0]:g}-"
     f"{CURRENT_CORE_M[1]:g} m, centre in the domain); the start separation grows by what the field can close in "
     "the blind time (a uniform current moves every vehicle alike)"),
    ("engines", f"inproc; lockstep {LOCKSTEP_RATE:.0%}; realtime {REALTIME_RATE:.1%} with N <= {REALTIME_MAX_N}",
     "--lockstep-rate, --realtime-rate (a uniform of the seed below the rate)"),
)


def bounds_table() -> str:
    """The generator's bounds as the markdown table of docs/chaos.md."""
    lines = ["| parameter | bound | how it is drawn |", "|---|---|---|"]
    lines += [f"| `{k}` | {b} | {how} |" for k, b, how in BOUNDS]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- the generator

def _streams(seed: int) -> dict:
    import numpy as np

    root = np.random.SeedSequence(int(seed), spawn_key=(CHAOS_KEY,))
    return {name: np.random.default_rng(ss) for name, ss in zip(STREAMS, root.spawn(len(STREAMS)))}


def _r(x: float, digits: int = 4) -> float:
    """``x`` to ``digits`` significant digits (readable TOML)."""
    return float(f"{float(x):.{digits}g}")


def _apart_m() -> float:
    """The start's clearance with the default safety keys (d_safe + margin)."""
    from agent.params import SafetyParams

    s = SafetyParams()
    return s.d_safe_m + s.margin_m


def _per_agent(g, key: str, n: int):
    lo, hi = PER_AGENT_RANGES[key]
    if g.random() < P_EQUAL:
        v = _r(g.uniform(lo, hi), 3)
        return [v] * n if key == "capability" else v
    form = UNEQUAL_FORMS[int(g.integers(len(UNEQUAL_FORMS)))]
    if form == "list":
        return [_r(x, 3) for x in g.uniform(lo, hi, size=n)]
    if form in ("uniform", "linspace"):
        a, b = sorted(_r(x, 3) for x in g.uniform(lo, hi, size=2))
        return {form: [a, b]}
    return {form: [_r(x, 3) for x in g.uniform(lo, hi, size=int(g.integers(2, 5)))]}


def _fault_schedule(g, n: int, duration: float) -> list[dict]:
    """Process faults valid by construction: times first, then each on an agent the action is a
    valid transition for (``faults.process.RULES``), a frozen agent untouched until its thaw."""
    from faults.process import RULES

    counts = {k: int(g.integers(FAULTS_PER_KIND[0], FAULTS_PER_KIND[1] + 1)) for k in FAULT_KINDS}
    slots = sorted((round(float(g.uniform(0.0, duration - 0.01)), 2), kind) for kind in FAULT_KINDS
                   for _ in range(counts[kind]))
    status = ["alive"] * n
    thaw_at = [-1.0] * n  # a frozen agent's thaw time
    restarted: set[int] = set()
    out = []
    for t, kind in slots:
        for i in range(n):
            if status[i] == "frozen" and thaw_at[i] < t:
                status[i] = "alive"
        ok = [i for i in range(n) if status[i] in RULES[kind].before and status[i] != "frozen"]
        if kind == "restart":  # the others all alive and unfrozen: a fresh controller hears each of them
            ok = [i for i in ok if all(status[j] == "alive" for j in range(n) if j != i)]
        elif restarted:  # no silent agent a restarted controller has never heard
            ok = [i for i in ok if i in restarted]
        pick = int(g.integers(len(ok))) if ok else None
        if pick is None:
            continue
        i = ok[pick]
        if kind == "restart":
            restarted.add(i)
        entry = {"t_s": t, "agent": i, "action": kind}
        if kind == "freeze":
            entry["for_s"] = round(float(g.uniform(*FREEZE_FOR_S)), 2)
            thaw_at[i] = t + entry["for_s"]
        status[i] = RULES[kind].after
        out.append(entry)
    return out


def blind_time_s(ch: dict, dt_s: float = 0.1, p_blind: float = BLIND_P) -> float:
    """How long two agents may go without hearing each other on the channel ``ch`` (a
    ``faults.channel`` mapping) at the start, but for a chance of ``p_blind``: the delays (latency,
    jitter, the reorder hold, 1 s of propagation, one step), plus the losses' time: iid loss
    (dropout, and corruption, the decoders' rejections) ln p_blind / ln p steps; Gilbert-Elliott bursts
    ln p_blind / ln(1 - 1 / burst_len) steps (a link stays in its bad state that long)."""
    from faults.channel import ChannelParams

    d = ChannelParams()
    get = lambda k: float(ch.get(k, getattr(d, k)))  # noqa: E731
    delay = get("latency_s") + get("jitter_s") + dt_s
    delay += get("reorder_hold_s") if get("reorder") > 0.0 else 0.0
    delay += 1.0 if ch.get("propagation") else 0.0
    loss = 1.0 - (1.0 - get("dropout")) * (1.0 - get("corrupt"))
    steps = 0.0
    if 0.0 < loss < 1.0:
        steps = math.log(p_blind) / math.log(loss)
    if get("burst_len") > 1.0 and get("dropout") > 0.0:
        steps = max(steps, math.log(p_blind) / math.log(1.0 - 1.0 / get("burst_len")))
    return delay + steps * dt_s


def _values(v) -> list[float]:
    """Every value a per-agent key names: a number, a list, or a form's numbers."""
    if isinstance(v, dict):
        return [float(x) for x in next(iter(v.values()))]
    if isinstance(v, list):
        return [float(x) for x in v]
    return [float(v)]


def _navigation(g, w: float, h: float) -> tuple[dict | None, float]:
    """The ``[navigation]`` section (or None) and each vehicle's initial error bound (m)."""
    from faults.navigation import NavigationParams

    if g.random() >= P_NAVIGATION:
        return None, 0.0
    nav: dict[str, Any] = {"model": "dead_reckoning", "drift_fraction": _r(g.uniform(*NAV_DRIFT), 3)}
    for key, lo_hi in (("heading_error_deg", NAV_HEADING_DEG), ("initial_sigma_m", NAV_INITIAL_SIGMA_M)):
        u, x = g.random(), float(g.uniform(*lo_hi))
        if u < 0.5:
            nav[key] = _r(x, 3)
    u, period = g.random(), round(float(g.uniform(*NAV_FIX_PERIOD_S)), 1)
    nav["fix_period_s"] = 0.0 if u < P_NAV_NO_FIX else period
    nav["fix_station_m"] = [round(float(g.uniform(0.0, w)), 1), round(float(g.uniform(0.0, h)), 1)]
    nav["fix_depth_m"] = round(float(g.uniform(*NAV_FIX_DEPTH_M)), 1)
    nav["fix_accuracy_fraction"] = _r(g.uniform(*NAV_FIX_ACCURACY), 3)
    nav["fix_loss"] = _r(g.uniform(*NAV_FIX_LOSS), 3)
    u, conf = g.random(), round(float(g.uniform(*NAV_CONFIDENCE)), 4)
    if u < 0.5:
        nav["confidence"] = conf
    confidence = nav.get("confidence", NavigationParams().confidence)
    e0 = _initial_bound_m(nav.get("initial_sigma_m", 0.0), confidence)
    return nav, e0


def _current(g, w: float, h: float, v_min: float) -> tuple[dict | None, float]:
    """The ``[current]`` section (or None) and the largest speed of its field over the domain (m/s)."""
    if g.random() >= P_CURRENT:
        return None, 0.0
    speed, heading = float(g.uniform(0.0, CURRENT_MEAN_SHARE * v_min)), float(g.uniform(0.0, 2.0 * math.pi))
    sigma = _r(g.uniform(*CURRENT_SIGMA_MPS), 3)
    mean = [_r(speed * math.cos(heading), 3), _r(speed * math.sin(heading), 3)]
    pad = 3.0 * sigma + 0.02
    cur: dict[str, Any] = {"model": "gauss_markov", "mean_mps": mean, "sigma_mps": sigma,
                           "tau_s": round(float(g.uniform(*CURRENT_TAU_S)), 1),
                           "min_mps": [_r(m - pad, 3) for m in mean], "max_mps": [_r(m + pad, 3) for m in mean]}
    field = CURRENT_FIELDS[int(g.choice(len(CURRENT_FIELDS), p=[p for _, p in CURRENT_FIELDS]))][0]
    peak = float(g.uniform(0.0, CURRENT_FIELD_SHARE * v_min))
    sign = 1.0 if g.random() < 0.5 else -1.0
    centre = [round(float(g.uniform(0.0, w)), 1), round(float(g.uniform(0.0, h)), 1)]
    core = round(float(g.uniform(*CURRENT_CORE_M)), 1)
    if field == "shear":  # |k| max |y - y0| = peak with the origin at a random y
        cur.update(field="shear", shear_origin_m=centre[1],
                   shear_per_s=_r(sign * peak / max(centre[1], h - centre[1]), 3))
    elif field == "vortex":  # the Lamb-Oseen profile's peak, Gamma / (2 pi r_c) x 0.638
        from faults.current import LAMB_OSEEN_PEAK

        cur.update(field="vortex", vortex_center_m=centre, vortex_core_m=core,
                   vortex_circulation_m2ps=_r(sign * peak * 2.0 * math.pi * core / LAMB_OSEEN_PEAK, 3))
    else:
        peak = 0.0
    return cur, peak


def _closing_m(swarm: dict, t_s: float) -> float:
    """What two vehicles of ``swarm`` can close from rest in ``t_s``: each accelerating at most its
    u_max up to its v_max, min(u T^2, 2 v T) with the largest u_max and v_max."""
    u, v = max(_values(swarm["u_max_mps2"])), max(_values(swarm["v_max_mps"]))
    return min(u * t_s * t_s, 2.0 * v * t_s)


def _field_peak_mps(sc) -> float:
    """The largest speed of the current's spatial field over the domain (the uniform part, the same
    for every vehicle, left out)."""
    import dataclasses

    import numpy as np

    from faults.current import Current

    calm = dataclasses.replace(sc.current, model="none", mean_mps=(0.0, 0.0), sigma_mps=0.0,
                               min_mps=(-1.0, -1.0), max_mps=(1.0, 1.0))
    return Current(calm, np.random.default_rng(0), sc.dt_s).speed_bound(sc.domain.bounds_m)


def _initial_bound_m(sigma_m: float, confidence: float) -> float:
    """A vehicle's navigation error bound at t = 0 (docs/sea.md): the confidence radius of an
    isotropic initial error of ``sigma_m`` per axis, sigma sqrt(chi2_2(confidence))."""
    from faults.navigation import chi2_2_quantile

    return sigma_m * math.sqrt(chi2_2_quantile(confidence))


def outside_bounds(sc) -> list[str]:
    """The premises of the safety guarantee that scenario ``sc`` breaks, as the generator's bounds
    state them (docs/chaos.md "Failures and their bounds"); the generator draws none of them:

    - ``start separation``: two agents start closer than the clearance, the robust rows' initial
      navigation bounds and what they can close while neither has heard the other (the blind time);
    - ``partition window``: a window that opens before max(PARTITION_START_S, the blind time) or
      lasts agent.neighbour_timeout_s or longer;
    - ``restart``: a restart while another agent is dead or frozen, or a kill or freeze of an agent
      not restarted after a restart (a restarted controller knows no neighbour)."""
    import dataclasses

    import numpy as np

    from world.truth.scenario.start import initial_state

    out = []
    ch = dataclasses.asdict(sc.faults.channel)
    blind = blind_time_s(ch, sc.dt_s)
    p, _ = initial_state(sc)
    if sc.swarm.n >= 2:
        d = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
        d[np.diag_indices(sc.swarm.n)] = np.inf
        swarm = {"u_max_mps2": sc.per_agent("u_max_mps2").tolist(), "v_max_mps": sc.per_agent("v_max_mps").tolist()}
        nav = sc.navigation
        e0 = _initial_bound_m(nav.initial_sigma_m, nav.confidence) if nav.model != "none" else 0.0
        need = (sc.safety.d_safe_m + sc.safety.margin_m + 2.0 * e0 + _closing_m(swarm, blind)
                + 2.0 * _field_peak_mps(sc) * blind)
        if d.min() < need:
            out.append(f"start separation: {d.min():.1f} m < {need:.1f} m (blind time {blind:.2f} s)")
    first = max(PARTITION_START_S, blind)
    for w_ in sc.faults.channel.partitions:
        if w_.t_start_s < first or w_.t_end_s - w_.t_start_s >= sc.agent.neighbour_timeout_s:
            out.append(f"partition window: {w_.t_start_s:g}-{w_.t_end_s:g} s (from {first:g} s, "
                       f"shorter than {sc.agent.neighbour_timeout_s:g} s)")
    status, thaw, restarted = ["alive"] * sc.swarm.n, [0.0] * sc.swarm.n, set()
    for f_ in sorted(sc.faults.process, key=lambda f_: f_.t_s):
        for i in range(sc.swarm.n):
            if status[i] == "frozen" and thaw[i] < f_.t_s:
                status[i] = "alive"
        i = f_.agent
        if f_.action == "restart":
            if any(status[j] != "alive" for j in range(sc.swarm.n) if j != i):
                out.append(f"restart: agent {i} at {f_.t_s:g} s while another agent is dead or frozen")
            restarted.add(i)
            status[i] = "alive"
        elif f_.action in ("kill", "freeze"):
            if restarted and i not in restarted:
                out.append(f"restart: {f_.action} of agent {i} at {f_.t_s:g} s after a restart of another")
            status[i] = "dead" if f_.action == "kill" else "frozen"
            thaw[i] = f_.t_s + (f_.for_s or 0.0)
    return out


def draw_scenario(seed: int) -> dict:
    """The scenario of chaos seed ``seed`` as a mapping for ``parse_scenario`` (the run's own
    ``seed`` is the same number); every draw from the seed's chaos streams, within :data:`BOUNDS`."""
    from world.truth.scenario.model import PAPER_CENTERS, PER_AGENT_KEYS
    from world.truth.scenario.start import _start_half_width

    r = _streams(seed)
    g = r["size"]
    band = N_BANDS[int(g.choice(len(N_BANDS), p=[b[0] for b in N_BANDS]))]
    n = int(g.integers(band[1], band[2] + 1))
    duration = round(float(g.uniform(band[3], band[4])), 1)

    g = r["domain"]
    side, aspect = float(g.uniform(*DOMAIN_SIDE_M)), float(g.uniform(*DOMAIN_ASPECT))
    w, h = (side * aspect, side) if g.random() < 0.5 else (side, side * aspect)
    w, h = float(round(w)), float(round(h))
    scale2 = w * h / 5000.0 ** 2
    mapping: dict[str, Any] = {
        "name": f"chaos-{seed}",
        "description": f"auvswarm chaos seed {seed} (generator version {GENERATOR_VERSION})",
        "seed": int(seed),
        "duration_s": duration,
        "domain": {"bounds_m": [0.0, 0.0, w, h]},
        "density": {"centers_m": [[_r(cx * w / 5000.0, 5), _r(cy * h / 5000.0, 5)] for cx, cy in PAPER_CENTERS],
                    "alpha": _r(1.0e-5 / scale2)},
    }
    if g.random() < P_SENSING:
        mapping["partition"] = {"mode": "sensing"}
    if g.random() < P_NO_PACKETS:
        mapping["run"] = {"record_packets": False}

    g = r["vehicles"]
    swarm: dict[str, Any] = {"n": n}
    for key in PER_AGENT_KEYS:
        swarm[key] = _per_agent(g, key, n)

    g = r["channel"]
    ch: dict[str, Any] = {}
    for key, (p, lo, hi) in CHANNEL_DRAWS.items():
        u, x = g.random(), float(g.uniform(lo, hi))
        if u < p:
            ch[key] = _r(x, 3)
    if "burst_len" in ch and ch["burst_len"] > 1.0 and "dropout" in ch:
        limit = ch["burst_len"] / (1.0 + ch["burst_len"])
        ch["dropout"] = min(ch["dropout"], math.floor(limit * 1000.0) / 1000.0)
    if g.random() < P_PROPAGATION:
        ch["propagation"] = True
    model = RANGE_MODELS[int(g.choice(len(RANGE_MODELS), p=[p for _, p in RANGE_MODELS]))][0]
    rng_m = round(float(g.uniform(*RANGE_M)), 0)
    if model != "none":
        ch["range_model"], ch["range_m"] = model, rng_m

    nav, e0 = _navigation(r["navigation"], w, h)
    cur, field_peak = _current(r["current"], w, h, min(_values(swarm["v_max_mps"])))
    for key, section in (("navigation", nav), ("current", cur)):
        if section is not None:
            mapping[key] = section

    g = r["start"]
    apart = _apart_m() + 2.0 * e0  # the robust inter-AUV rows' threshold at t = 0 (docs/sea.md)
    blind = blind_time_s(ch, mapping.get("dt_s", 0.1))
    sep = round(apart + _closing_m(swarm, blind) + 2.0 * field_peak * blind + START_GAP_M, 1)
    swarm["start_min_separation_m"] = sep
    half = max(START_HALF_WIDTH_MIN_M, sep, round(_start_half_width(n, sep, float(g.uniform(*START_FILL))), 1))
    half = min(half, 0.5 * min(w, h) - 10.0)
    swarm["start_half_width_m"] = half
    cx, cy = 0.5 * w, 0.5 * h
    if g.random() < P_START_OFF_CENTRE:
        cx = round(float(g.uniform(half + 5.0, w - half - 5.0)), 1)
        cy = round(float(g.uniform(half + 5.0, h - half - 5.0)), 1)
        swarm["start_center_m"] = [cx, cy]
    mapping["swarm"] = swarm

    g = r["obstacles"]
    obstacles = []
    for _ in range(int(g.integers(OBSTACLES[0], OBSTACLES[1] + 1))):
        for _try in range(50):
            ox, oy = round(float(g.uniform(0.0, w)), 1), round(float(g.uniform(0.0, h)), 1)
            rad = round(float(g.uniform(*OBSTACLE_RADIUS_M)), 1)
            dx, dy = max(abs(ox - cx) - half, 0.0), max(abs(oy - cy) - half, 0.0)
            if math.hypot(dx, dy) - rad >= apart + OBSTACLE_START_GAP_M:
                obstacles.append({"center_m": [ox, oy], "radius_m": rad})
                break
    if obstacles:
        mapping["obstacles"] = obstacles

    g = r["partitions"]
    windows = []
    count = PARTITION_WINDOWS[int(g.choice(len(PARTITION_WINDOWS), p=[p for _, p in PARTITION_WINDOWS]))][0]
    first = max(PARTITION_START_S, blind)
    for _ in range(count if duration > first + 1.0 else 0):
        t0 = round(float(g.uniform(first, duration - 0.01)), 2)
        length = round(float(g.uniform(*PARTITION_LEN_S)), 2)
        order = [int(i) for i in g.permutation(n)]
        k = int(g.integers(1, n)) if n > 1 else 1  # agents in the listed groups (the rest: one more group)
        listed = sorted(order[:k])
        if int(g.integers(1, 3)) == 2 and k >= 2:
            cut = int(g.integers(1, k))
            groups = [sorted(order[:cut]), sorted(order[cut:k])]
        else:
            groups = [listed]
        windows.append({"t_start_s": t0, "t_end_s": round(t0 + length, 2), "groups": groups})
    if windows:
        ch["partitions"] = windows
    faults: dict[str, Any] = {}
    if ch:
        faults["channel"] = ch
    process = _fault_schedule(r["process"], n, duration)
    if process:
        faults["process"] = process
    if faults:
        mapping["faults"] = faults
    return mapping


def engine_draws(seed: int) -> tuple[float, float]:
    """The seed's two uniforms that pick lockstep and realtime (``engines_for``)."""
    u = _streams(seed)["engines"].random(2)
    return float(u[0]), float(u[1])


def engines_for(seed: int, mapping: dict, *, lockstep_rate: float = LOCKSTEP_RATE,
                realtime_rate: float = REALTIME_RATE) -> tuple[str, ...]:
    """The engines seed ``seed`` runs on: inproc always, lockstep and realtime for the sampled share."""
    u_lock, u_rt = engine_draws(seed)
    n = int(mapping.get("swarm", {}).get("n", 5))
    out = ["inproc"]
    if u_lock < lockstep_rate:
        out.append("lockstep")
    if u_rt < realtime_rate and n <= REALTIME_MAX_N:
        out.append("realtime")
    return tuple(out)


def _faults(mapping: dict) -> list[dict]:
    return list(mapping.get("faults", {}).get("process", []))


def _channel(mapping: dict) -> dict:
    return dict(mapping.get("faults", {}).get("channel", {}))


def summarise_case(mapping: dict) -> dict:
    """The drawn parameters in a few CSV columns."""
    sw = mapping.get("swarm", {})
    ch = _channel(mapping)
    b = mapping.get("domain", {}).get("bounds_m", [0, 0, 5000, 5000])
    unequal = [k for k in ("capability", "r_sense_m", "v_max_mps", "u_max_mps2")
               if isinstance(sw.get(k), dict) or (isinstance(sw.get(k), list) and len(set(sw[k])) > 1)]
    kinds = [f["action"] for f in _faults(mapping)]
    return {
        "n": sw.get("n", 5),
        "duration_s": mapping.get("duration_s"),
        "domain_m": f"{b[2] - b[0]:g}x{b[3] - b[1]:g}",
        "unequal": "+".join(unequal),
        "obstacles": len(mapping.get("obstacles", [])),
        "start_half_width_m": sw.get("start_half_width_m"),
        "partition_mode": mapping.get("partition", {}).get("mode", "full"),
        "latency_s": ch.get("latency_s", 0.0),
        "dropout": ch.get("dropout", 0.0),
        "burst_len": ch.get("burst_len", 1.0),
        "range": f"{ch['range_model']}:{ch.get('range_m', 0.0):g}" if "range_model" in ch else "none",
        "corrupt": ch.get("corrupt", 0.0),
        "partitions": len(ch.get("partitions", [])),
        "kills": kinds.count("kill"),
        "freezes": kinds.count("freeze"),
        "restarts": kinds.count("restart"),
        "nav_drift": mapping.get("navigation", {}).get("drift_fraction", 0.0),
        "current_mps": _r(math.hypot(*mapping.get("current", {}).get("mean_mps", [0.0, 0.0])), 3),
        "current_field": mapping["current"].get("field", "uniform") if "current" in mapping else "none",
    }


# ----------------------------------------------------------------------------- running a case

INPROC_WALL_FACTOR = 20.0  # no_hang, inproc: a wall time this many times the bound is a hang however loaded the machine
HANG_FIXED_S = 60.0  # no_hang: a run's time is at most this ...
HANG_S_PER_AGENT_SIM_S = 0.1  # ... plus this per agent and simulated second (inproc measures ~0.01 at N = 40)
ZENOH_HANG_S_PER_AGENT_SIM_S = 0.5  # lockstep / realtime: on top of their start-up timeout and, realtime, the run's length


def hang_bound_s(engine: str, n: int, duration_s: float, realtime_speed: float = 1.0) -> float:
    """The wall-time bound of ``no_hang`` for a run of ``n`` agents and ``duration_s`` on ``engine``."""
    if engine == "inproc":
        return HANG_FIXED_S + HANG_S_PER_AGENT_SIM_S * n * duration_s
    from world.engines.zenoh_engine import startup_timeout  # light: no Zenoh session at import

    extra = duration_s / realtime_speed if engine == "realtime" else 0.0
    return HANG_FIXED_S + startup_timeout(n) + extra + ZENOH_HANG_S_PER_AGENT_SIM_S * n * duration_s


@dataclasses.dataclass
class EngineRun:
    """One engine's run of a case: its run directory, summary (None if it produced none), the
    error that ended it (None: finished), whether it hit the hang bound, wall time and bound."""

    engine: str
    run_dir: Path
    summary: dict | None
    error: str | None
    timed_out: bool
    wall_s: float
    bound_s: float
    cpu_s: float | None = None  # inproc: the run's CPU time (what no_hang bounds)
    _run: Any = None

    def recording(self):
        """``load_run`` of the run directory (cached); raises what ``load_run`` raises."""
        if self._run is None:
            from world.truth.recording import load_run

            self._run = load_run(self.run_dir)
        return self._run


class RunTimeout(BaseException):
    """The in-process run passed its hang bound (a BaseException: nothing on the way catches it)."""


@contextlib.contextmanager
def _deadline(cpu_s: float, wall_s: float) -> Iterator[None]:
    """Raise :class:`RunTimeout` in this thread after ``cpu_s`` of this process's CPU time or
    ``wall_s`` of wall time, whichever comes first (the main thread of a POSIX process only:
    elsewhere, a Dask worker's thread, the bounds are only measured). An outer wall-clock timer
    (pytest-timeout's) is put back afterwards with what is left of it."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
        yield
        return

    def on_timer(signum, frame):
        what = "CPU" if signum == signal.SIGPROF else "wall"
        raise RunTimeout(f"no result within {cpu_s if what == 'CPU' else wall_s:.0f} s of {what} time")

    t0 = time.monotonic()
    old = {sig: signal.signal(sig, on_timer) for sig in (signal.SIGALRM, signal.SIGPROF)}
    outer = signal.setitimer(signal.ITIMER_REAL, wall_s)[0]
    signal.setitimer(signal.ITIMER_PROF, cpu_s)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_PROF, 0.0)
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if outer > 0.0:
            signal.setitimer(signal.ITIMER_REAL, max(outer - (time.monotonic() - t0), 1e-3))


def _oneline(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}"[:500]


def _run_inproc(mapping: dict, run_dir: Path, bound_s: float) -> EngineRun:
    """The in-process run, stopped past ``bound_s`` of CPU time (or ``INPROC_WALL_FACTOR`` times
    it of wall time: a worker starved by the scheduler is slow, not hung)."""
    from world.truth.loop import run_inproc
    from world.truth.scenario import parse_scenario

    t0, c0 = time.perf_counter(), time.process_time()
    summary, error, timed_out = None, None, False
    try:
        with _deadline(bound_s, INPROC_WALL_FACTOR * bound_s):
            summary = run_inproc(parse_scenario(mapping), run_dir, progress=False, overwrite=True)
    except RunTimeout as exc:
        error, timed_out = str(exc), True
    except Exception as exc:  # the invariant no_exception reports it
        error = _oneline(exc)
    return EngineRun("inproc", run_dir, summary, error, timed_out, time.perf_counter() - t0, bound_s,
                     cpu_s=time.process_time() - c0)


def _run_zenoh(engine: str, mapping: dict, run_dir: Path, bound_s: float) -> EngineRun:
    """``python -m world.tools.cli run SCENARIO --engine ENGINE`` in its own session (killed with its
    group past ``bound_s``), this checkout first on the path."""
    from world.truth.recording import read_summary
    from world.truth.scenario import dumps_toml

    run_dir.mkdir(parents=True, exist_ok=True)
    toml = run_dir.parent / f"{engine}-scenario.toml"
    toml.write_text(dumps_toml(mapping), encoding="utf-8")
    cmd = [sys.executable, "-m", "world.tools.cli", "run", str(toml), "--engine", engine, "--out", str(run_dir),
           "--no-figures", "--overwrite"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
           "AUVSWARM_TRACEBACK": ""}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                            start_new_session=True, text=True, env=env)
    timed_out = False
    try:
        _, err = proc.communicate(timeout=bound_s)
    except subprocess.TimeoutExpired:
        timed_out = True
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
    except BaseException:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        raise
    wall = time.perf_counter() - t0
    (run_dir.parent / f"{engine}-stderr.txt").write_text(err or "", encoding="utf-8")
    error = None
    if timed_out:
        error = f"no result within {bound_s:.0f} s"
    elif proc.returncode != 0:
        last = [ln for ln in (err or "").splitlines() if ln.strip()][-1:] or [""]
        error = f"exit code {proc.returncode}: {last[0][:400]}"
    try:
        summary = read_summary(run_dir)
    except (OSError, ValueError):
        summary = None
    return EngineRun(engine, run_dir, summary, error, timed_out, wall, bound_s)


def run_case(mapping: dict, run_root: str | Path, engines: Sequence[str] = ("inproc",)) -> dict[str, EngineRun]:
    """Run the case ``mapping`` on each of ``engines`` into ``run_root/ENGINE``."""
    from world.truth.scenario import parse_scenario

    sc = parse_scenario(mapping)
    root = Path(run_root)
    out = {}
    for engine in engines:
        bound = hang_bound_s(engine, sc.swarm.n, sc.duration_s, sc.run.realtime_speed)
        if engine == "inproc":
            out[engine] = _run_inproc(mapping, root / engine, bound)
        else:
            out[engine] = _run_zenoh(engine, mapping, root / engine, bound)
    return out


# ----------------------------------------------------------------------------- the invariants

SLACK_TOL = 1.0e-2  # m/s^2: a slack above it is a relaxed row (the finite penalty leaves ~1e-4 on a binding one)
SLACK_WINDOW_S = 20.0  # a violation is excused by a relaxed row of an agent involved within this long before it


class Verdict(NamedTuple):
    """An invariant on one case: pass / fail / n/a, why, and the engine runs it failed on."""

    status: str
    detail: str = ""
    engines: tuple[str, ...] = ()


def _status(statuses: Sequence[str]) -> str:
    """Fail if any, else pass if any, else n/a."""
    return FAIL if FAIL in statuses else PASS if PASS in statuses else NA


def _per_run(check: Callable[[Any, EngineRun], tuple[str, str]], engines: Sequence[str] | None = None):
    """An invariant checked on each engine run (``engines``: those it applies to)."""
    def invariant(sc, runs: dict[str, EngineRun]) -> Verdict:
        results = []
        for name, er in runs.items():
            if engines is not None and name not in engines:
                continue
            try:
                st, why = check(sc, er)
            except Exception as exc:  # a recording that cannot be read: that is what fails
                st, why = FAIL, _oneline(exc)
            results.append((name, st, why))
        st = _status([s for _, s, _ in results])
        details = [f"{name}: {why}" for name, s, why in results if s == st and why]
        return Verdict(st, "; ".join(details), tuple(name for name, s, _ in results if s == FAIL))

    invariant.__doc__ = check.__doc__
    return invariant


def _no_exception(sc, er: EngineRun) -> tuple[str, str]:
    """The run ended without an exception (a hang is no_hang's) and no controller raised
    (``agent_errors`` of the summary empty)."""
    if er.timed_out:
        return NA, ""
    if er.error is not None:
        return FAIL, er.error
    if er.summary is None:
        return FAIL, "no summary.json"
    if er.summary.get("agent_errors"):
        return FAIL, f"agent_errors {er.summary['agent_errors'][:3]}"
    return PASS, ""


def _no_hang(sc, er: EngineRun) -> tuple[str, str]:
    """The run within ``hang_bound_s``: inproc its CPU time (and its wall time within
    INPROC_WALL_FACTOR times the bound), lockstep and realtime their wall time, start-up included."""
    if er.timed_out:
        return FAIL, er.error or "stopped at its bound"
    used, what = (er.cpu_s, "CPU") if er.cpu_s is not None else (er.wall_s, "wall")
    if used > er.bound_s:
        return FAIL, f"{what} {used:.1f} s > bound {er.bound_s:.0f} s"
    return PASS, ""


def _recording_agrees(sc, er: EngineRun) -> tuple[str, str]:
    """The recording loads, is closed and agrees with summary.json: ticks, the scenario digest,
    trajectory_sha256 recomputed from its p and v, the process events and the agents lost."""
    from world.truth.recording import trajectory_sha256

    s = er.summary
    if s is None:
        return NA, ""
    r = er.recording()
    bad = []
    if not r.closed:
        bad.append("recording not closed")
    if r.n_ticks != s["ticks"]:
        bad.append(f"ticks {r.n_ticks} != summary {s['ticks']}")
    if r.meta.get("scenario_sha256") != s.get("scenario_digest"):
        bad.append("scenario digest differs")
    sha = trajectory_sha256(r.p, r.v)
    if sha != s["trajectory_sha256"]:
        bad.append(f"trajectory_sha256 {sha[:12]} != summary {s['trajectory_sha256'][:12]}")
    events = [[float(e["t"]), int(e["agent"]), str(e["kind"])] for e in r.events]
    if events != [[float(t), int(a), str(k)] for t, a, k in s.get("process_events", [])]:
        bad.append("process events differ")
    lost = sorted({a for _, a, k in events if k in ("kill", "dead")})
    if lost != list(s.get("agents_lost", [])):
        bad.append(f"agents lost {lost} != summary {s.get('agents_lost')}")
    return (FAIL, "; ".join(bad)) if bad else (PASS, "")


def _process_status(r, n: int, dt: float):
    """(status (K, N) of "alive" / "frozen" / "dead" from the recording's process events,
    the set of (tick, agent) with a non-finite command)."""
    import numpy as np

    K = r.n_ticks
    status = np.full((K, n), "alive", dtype=object)
    nonfinite = set()
    for e in r.events:
        k, a, kind = int(round(float(e["t"]) / dt)), int(e["agent"]), str(e["kind"])
        if kind == "nonfinite_command":
            nonfinite.add((k, a))
            continue
        after = {"kill": "dead", "dead": "dead", "freeze": "frozen", "thaw": "alive", "restart": "alive",
                 "alive": "alive"}.get(kind)
        if after is not None and k < K:
            status[k:, a] = after
    return status, nonfinite


def _failsafe_only_on_faults(sc, er: EngineRun) -> tuple[str, str]:
    """Every alive, unfrozen agent decides every tick, but for a non-finite command (inproc; lockstep
    also up to its ``unresponsive_ticks``, whose runs then differ from inproc); no frozen or dead agent
    decides. Realtime: n/a (its held commands and failsafe ticks follow the wall clock)."""
    import numpy as np

    if er.summary is None:
        return NA, ""
    r = er.recording()
    n = r.n_agents
    status, nonfinite = _process_status(r, n, sc.dt_s)
    decided = (r.diag["qp_status"] != "") | np.isfinite(r.diag["compute_ms"])
    free = {int(i): int(c) for i, c in (er.summary.get("unresponsive_ticks") or {}).items()}
    bad = []
    ks, ais = np.nonzero((status == "alive") & ~decided)
    for k, a in zip(ks.tolist(), ais.tolist()):
        if (k, a) in nonfinite:
            continue
        if free.get(a, 0) > 0:
            free[a] -= 1
            continue
        bad.append(f"agent {a} alive without a decision at tick {k} (t = {k * sc.dt_s:.1f} s)")
    ks, ais = np.nonzero((status != "alive") & decided)
    bad += [f"agent {a} {status[k, a]} but decided at tick {k}" for k, a in zip(ks.tolist(), ais.tolist())]
    if not np.array_equal(r.alive, status != "dead"):
        k, a = (int(x[0]) for x in np.nonzero(r.alive != (status != "dead")))
        bad.append(f"recorded alive {bool(r.alive[k, a])} of agent {a} at tick {k} against its process events")
    if bad:
        return FAIL, f"{len(bad)} ticks: " + "; ".join(bad[:3])
    return PASS, ""


def _violations(sc, r):
    """Per violating tick k: (k, involved agents, what) from the recording's positions."""
    import numpy as np

    from world.truth.scenario import obstacle_arrays

    p = r.p
    d_safe = sc.safety.d_safe_m
    diff = p[:, :, None, :] - p[:, None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    n = p.shape[1]
    dist[:, np.arange(n), np.arange(n)] = np.inf
    oc, orad = obstacle_arrays(sc)
    clear = (np.hypot(p[:, :, None, 0] - oc[None, None, :, 0], p[:, :, None, 1] - oc[None, None, :, 1])
             - orad[None, None, :]) if len(orad) else np.full(p.shape[:2] + (0,), np.inf)
    out = []
    for k in np.nonzero((dist < d_safe).any(axis=(1, 2)) | (clear < d_safe).any(axis=(1, 2)))[0].tolist():
        pairs = [(int(i), int(j)) for i, j in zip(*np.nonzero(np.triu(dist[k] < d_safe, 1)))]
        obs = [(int(i), int(o)) for i, o in zip(*np.nonzero(clear[k] < d_safe))]
        agents = sorted({a for pr in pairs for a in pr} | {i for i, _ in obs})
        what = ", ".join([f"AUVs {i}-{j} at {dist[k, i, j]:.1f} m" for i, j in pairs] +
                         [f"AUV {i} {clear[k, i, o]:.1f} m from obstacle {o}" for i, o in obs])
        out.append((k, agents, what))
    return out


def _no_violation(sc, er: EngineRun) -> tuple[str, str]:
    """No true violation (an AUV pair closer than d_safe, or an AUV closer than d_safe to an obstacle
    surface) where the safety layer's assumptions hold: the start is feasible (the loader), the agent
    is the robust one with the full QP, no agent involved relaxed a row (recorded slack above
    SLACK_TOL) and, with navigation, no agent involved had its true position outside the error bound
    it was given (the robust rows' premise, docs/sea.md), within SLACK_WINDOW_S before the tick.
    Violations all so excused: n/a."""
    import numpy as np

    s = er.summary
    if s is None:
        return NA, ""
    if not (sc.agent.robust and sc.agent.controller in ("proposed", "cbf_only")):
        return NA, ""
    if s["violations"] == 0:
        return PASS, ""
    r = er.recording()
    slack = np.nan_to_num(r.diag["slack"], nan=0.0)
    with np.errstate(invalid="ignore"):
        outside = r.nav_error > r.nav_bound  # False where there is no navigation (NaN)
    w = int(round(SLACK_WINDOW_S / sc.dt_s))
    true, by_slack, by_nav = [], 0, 0
    for k, agents, what in _violations(sc, r):
        relaxed = slack[max(0, k - w):k + 1][:, agents].max() if agents else 0.0
        if relaxed > SLACK_TOL:
            by_slack += 1
        elif agents and outside[max(0, k - w):k + 1][:, agents].any():
            by_nav += 1
        else:
            true.append(f"tick {k} (t = {k * sc.dt_s:.1f} s): {what}, slack <= {relaxed:.2g}")
    if true:
        return FAIL, f"{len(true)} violation ticks without slack (first {true[0]})"
    return NA, (f"{by_slack + by_nav} violation ticks, each after slack > {SLACK_TOL:g} ({by_slack}) or a "
                f"position outside its navigation bound ({by_nav})")


def _lockstep_equals_inproc(sc, runs: dict[str, EngineRun]) -> Verdict:
    """Sampled runs: the lockstep run's trajectory_sha256 equals the inproc run's."""
    a, b = runs.get("inproc"), runs.get("lockstep")
    if a is None or b is None or a.summary is None or b.summary is None or b.error is not None:
        return Verdict(NA)
    if a.summary["trajectory_sha256"] != b.summary["trajectory_sha256"]:
        return Verdict(FAIL, f"lockstep {b.summary['trajectory_sha256'][:12]} != inproc "
                       f"{a.summary['trajectory_sha256'][:12]} (unresponsive {b.summary.get('unresponsive_ticks')})",
                       ("inproc", "lockstep"))
    return Verdict(PASS)


def _rejections_counted(sc, er: EngineRun) -> tuple[str, str]:
    """Zenoh runs: rejected_messages == sum(rejected_by_reason.values())."""
    s = er.summary
    if s is None or "rejected_messages" not in s:
        return NA, ""
    total = sum(s.get("rejected_by_reason", {}).values())
    if s["rejected_messages"] != total:
        return FAIL, f"rejected_messages {s['rejected_messages']} != sum by reason {total}"
    return PASS, ""


#: name -> invariant(scenario, {engine: EngineRun}) -> Verdict; docs/chaos.md "The invariants".
INVARIANTS: dict[str, Callable] = {
    "no_violation": _per_run(_no_violation),
    "no_exception": _per_run(_no_exception),
    "no_hang": _per_run(_no_hang),
    "recording_agrees": _per_run(_recording_agrees),
    "failsafe_only_on_faults": _per_run(_failsafe_only_on_faults, engines=("inproc", "lockstep")),
    "lockstep_equals_inproc": _lockstep_equals_inproc,
    "rejections_counted": _per_run(_rejections_counted, engines=("lockstep", "realtime")),
}


def planted_kill(sc, runs: dict[str, EngineRun] | None = None) -> Verdict:
    """The shrinker's planted failure (tests/world/test_chaos.py, tests/regressions/): fails whenever
    N >= 3 and a kill happens (a kill entry before the end), whatever the runs say."""
    kills = [f for f in sc.faults.process if f.action == "kill" and f.t_s < sc.duration_s]
    if sc.swarm.n >= 3 and kills:
        return Verdict(FAIL, f"N = {sc.swarm.n} with {len(kills)} kill(s)")
    return Verdict(PASS)


#: Invariants that are not properties of the swarm: the shrinker's own tests.
PLANTED: dict[str, Callable] = {"planted_kill": planted_kill}


def check_invariants(scenario, runs: dict[str, EngineRun],
                     invariants: dict[str, Callable] | None = None) -> dict[str, Verdict]:
    """Every invariant on the runs of one case: name -> :class:`Verdict`."""
    return {name: fn(scenario, runs) for name, fn in (invariants or INVARIANTS).items()}


# ----------------------------------------------------------------------------- shrinking

@dataclasses.dataclass(frozen=True)
class ShrinkResult:
    """The smallest failing mapping found, the reductions kept, how many runs were made and whether
    the budget ran out."""

    mapping: dict
    kept: list[str]
    runs: int
    exhausted: bool


def _resolved_forms(mapping: dict) -> dict:
    """``mapping`` with the swarm's per-agent forms resolved to their N values (the same scenario)."""
    from world.truth.scenario import PER_AGENT_KEYS, per_agent_values

    sw = mapping.get("swarm", {})
    if not any(isinstance(sw.get(k), dict) for k in PER_AGENT_KEYS):
        return mapping
    out = copy.deepcopy(mapping)
    n, seed = int(sw.get("n", 5)), int(mapping.get("seed", 1))
    for k in PER_AGENT_KEYS:
        if isinstance(sw.get(k), dict):
            out["swarm"][k] = list(per_agent_values(sw[k], n, seed, k))
    return out


def _set_faults(m: dict, *, process: list | None = None, channel: dict | None = None) -> dict:
    out = copy.deepcopy(m)
    faults = out.setdefault("faults", {})
    if process is not None:
        if process:
            faults["process"] = process
        else:
            faults.pop("process", None)
    if channel is not None:
        if channel:
            faults["channel"] = channel
        else:
            faults.pop("channel", None)
    if not faults:
        out.pop("faults")
    return out


def _drop_agents(m: dict, drop: set[int]) -> dict:
    """``m`` without the agents ``drop``: per-agent lists, faults and partition groups re-indexed."""
    sw = m["swarm"]
    n = int(sw.get("n", 5))
    keep = [i for i in range(n) if i not in drop]
    new = {old: k for k, old in enumerate(keep)}
    out = copy.deepcopy(m)
    out["swarm"]["n"] = len(keep)
    for k, v in sw.items():
        if k in ("capability", "r_sense_m", "v_max_mps", "u_max_mps2", "positions_m") and isinstance(v, list):
            out["swarm"][k] = [v[i] for i in keep]
    process = [dict(f, agent=new[f["agent"]]) for f in _faults(m) if f.get("agent", 0) in new]
    ch = _channel(m)
    if "partitions" in ch:
        windows = []
        for wdw in ch["partitions"]:
            groups = [[new[a] for a in g if a in new] for g in wdw.get("groups", [])]
            groups = [g for g in groups if g]
            if groups:
                windows.append(dict(wdw, groups=groups))
        if windows:
            ch["partitions"] = windows
        else:
            ch.pop("partitions")
    return _set_faults(out, process=process, channel=ch)


def _chunks(n: int, smallest: int = 1, largest: int | None = None) -> Iterator[set[int]]:
    """Sets of agents to drop, largest first (half, quarter, ... down to ``smallest``, none above
    ``largest``), from the end, while two agents stay."""
    size = n // 2
    while size >= max(smallest, 1):
        if largest is None or size <= largest:
            for start in range(n - size, -1, -size):
                if n - size >= 2:
                    yield set(range(start, start + size))
        size //= 2


def reductions(mapping: dict) -> Iterator[tuple[str, dict]]:
    """Every one-step simplification of ``mapping`` (a name and the new mapping), in the order the
    shrinker tries them, the big steps first: half or a quarter of the agents fewer, no process
    faults, no obstacles, a perfect channel, shorter; then one fault, obstacle, partition window or
    channel key at a time, smaller groups of agents down to one; then the per-agent keys equal and
    the rest back to the defaults; navigation and the current go whole, then one key at a time. Some may be invalid (the shrinker skips them)."""
    m = _resolved_forms(mapping)
    if m is not mapping:
        yield "per-agent forms resolved", m
    sw = m.get("swarm", {})
    n = int(sw.get("n", 5))
    big = max(2, n // 4)
    for drop in _chunks(n, smallest=big):
        yield f"drop agents {min(drop)}-{max(drop)}", _drop_agents(m, drop)
    faults = _faults(m)
    obstacles = m.get("obstacles", [])
    ch = _channel(m)
    windows = ch.get("partitions", [])
    if len(faults) > 1:
        yield "no process faults", _set_faults(m, process=[])
    if obstacles:
        yield "no obstacles", {k: v for k, v in m.items() if k != "obstacles"}
    if len(ch) > 1:
        yield "perfect channel", _set_faults(m, channel={})
    for section, what in (("navigation", "perfect navigation"), ("current", "no current")):
        if section in m:
            yield what, {k: v for k, v in m.items() if k != section}
    duration = float(m.get("duration_s", 1500.0))
    ends = [float(f["t_s"]) + float(f.get("for_s", 0.0)) for f in faults]
    ends += [float(w_["t_end_s"]) for w_ in windows]
    if ends:
        cut = round(max(ends) + 2.0, 1)
        if cut < duration:
            yield f"duration {cut:g} s (2 s past the last fault)", dict(m, duration_s=cut)
    half = round(duration / 2.0, 1)
    if half >= 1.0:
        yield f"duration {half:g} s", _cut(m, half)
    for i in reversed(range(len(faults))):
        yield f"drop process fault {i} ({faults[i]['action']})", _set_faults(m, process=faults[:i] + faults[i + 1:])
    for i in reversed(range(len(obstacles)) if len(obstacles) > 1 else ()):
        yield f"drop obstacle {i}", dict(m, obstacles=obstacles[:i] + obstacles[i + 1:])
    for i in reversed(range(len(windows)) if len(windows) > 1 else ()):
        yield f"drop partition window {i}", _set_faults(m, channel=dict(ch, partitions=windows[:i] + windows[i + 1:]))
    for key in list(ch):
        less = {k: v for k, v in ch.items() if k != key and not (key == "range_model" and k == "range_m")}
        yield f"channel {key} default", _set_faults(m, channel=less)
    for section in ("navigation", "current"):
        for key in [k for k in m.get(section, {}) if k != "model"]:
            yield f"{section}.{key} default", dict(m, **{section: {k: v for k, v in m[section].items() if k != key}})
    for drop in _chunks(n, largest=big - 1):
        yield f"drop agent{'s' if len(drop) > 1 else ''} {min(drop)}" + (f"-{max(drop)}" if len(drop) > 1 else ""), \
            _drop_agents(m, drop)
    for key in ("capability", "r_sense_m", "v_max_mps", "u_max_mps2"):
        v = sw.get(key)
        if isinstance(v, list) and len(set(v)) > 1:
            yield f"swarm.{key} equal", dict(m, swarm=dict(sw, **{key: [v[0]] * n if key == "capability" else v[0]}))
    for key in ("start_center_m", "start_half_width_m", "start_min_separation_m"):
        if key in sw:
            yield f"swarm.{key} default", dict(m, swarm={k: v for k, v in sw.items() if k != key})
    for key in ("partition", "density", "run"):
        if key in m:
            yield f"{key} default", {k: v for k, v in m.items() if k != key}


def _cut(m: dict, duration: float) -> dict:
    """``m`` at ``duration`` s, without the faults and partition windows that start after it."""
    out = dict(m, duration_s=duration)
    process = [f for f in _faults(m) if float(f["t_s"]) < duration]
    ch = _channel(m)
    if "partitions" in ch:
        kept = [w for w in ch["partitions"] if float(w["t_start_s"]) < duration]
        if kept:
            ch["partitions"] = kept
        else:
            ch.pop("partitions")
    return _set_faults(out, process=process, channel=ch)


def _valid(mapping: dict) -> bool:
    from world.errors import ScenarioError
    from world.truth.scenario import parse_scenario

    try:
        parse_scenario(mapping)
    except ScenarioError:
        return False
    return True


def shrink(mapping: dict, still_fails: Callable[[dict], bool], *, budget: int = 60,
           valid: Callable[[dict], bool] = _valid, log: Callable[[str], None] | None = None) -> ShrinkResult:
    """Greedy shrinking: try :func:`reductions` of the current mapping in order; keep the first that is
    valid and for which ``still_fails`` (the same invariant fails) and start over; stop when none is
    kept or after ``budget`` calls of ``still_fails``."""
    cur = mapping
    kept: list[str] = []
    runs = 0
    seen: set[str] = set()
    while True:
        for name, cand in reductions(cur):
            key = json.dumps(cand, sort_keys=True)
            if key in seen or not valid(cand):
                continue
            seen.add(key)
            if name == "per-agent forms resolved":  # the same scenario: no run needed
                cur = cand
                break
            if runs >= budget:
                return ShrinkResult(cur, kept, runs, True)
            runs += 1
            if still_fails(cand):
                cur = cand
                kept.append(name)
                if log is not None:
                    log(f"shrink: kept {name}")
                break
        else:
            return ShrinkResult(cur, kept, runs, False)


REGRESSION_RE = re.compile(r"^# invariant = \"(?P<name>[a-z_]+)\"$", re.M)
STATUS_RE = re.compile(r"^# status = \"(?P<status>[a-z]+)\"$", re.M)


def regression_text(mapping: dict, invariant: str, *, seed: int, detail: str = "", kept: Sequence[str] = (),
                    status: str = "open") -> str:
    """A regression file: the header comments (``# invariant = "NAME"`` and ``# status = "..."`` are
    what tests/test_regressions.py reads: ``open`` a failure not fixed yet, ``fixed`` one that must
    hold now, ``planted`` the shrinker's planted case) and the mapping as TOML."""
    from world.truth.scenario import dumps_toml

    header = "\n".join([
        f"auvswarm chaos regression: seed {seed} broke the invariant below; shrunk by",
        *(f"  {k}" for k in kept),
        f"failure: {detail[:300]}" if detail else "",
        "tests/test_regressions.py replays it on inproc; status fixed: the invariant must hold,",
        "open: a known failure (expected to fail), bounded: outside a premise the generator respects",
        "(chaos.outside_bounds; it must still fail), planted: the shrinker's planted case",
        f'invariant = "{invariant}"',
        f'status = "{status}"',
    ])
    return dumps_toml(mapping, header="\n".join(line for line in header.splitlines() if line))


def parse_regression(text: str) -> tuple[str, str]:
    """(invariant, status) of a regression file's header."""
    m = REGRESSION_RE.search(text)
    if m is None:
        raise ValueError('regression file: expected a header line # invariant = "NAME", found none')
    st = STATUS_RE.search(text)
    return m["name"], st["status"] if st else "open"


# ----------------------------------------------------------------------------- one seed (a worker)

def _seed_name(seed: int) -> str:
    return f"seed-{seed:06d}"


def chaos_seed(seed: int, out_dir: str, engines: tuple[str, ...], keep_runs: bool = False) -> dict:
    """Worker: draw seed ``seed``, run it on ``engines``, check the invariants, write
    ``OUT/results/seed-NNNNNN.json`` (the resume marker) and return it."""
    from world.truth.scenario import digest, dumps_toml, parse_scenario

    out = Path(out_dir)
    name = _seed_name(seed)
    t0 = time.perf_counter()
    mapping = draw_scenario(seed)
    (out / SCENARIOS_DIR).mkdir(parents=True, exist_ok=True)
    (out / SCENARIOS_DIR / f"{name}.toml").write_text(
        dumps_toml(mapping, header=f"auvswarm chaos seed {seed}: auvswarm run THIS --engine inproc replays it"),
        encoding="utf-8")
    sc = parse_scenario(mapping)
    run_root = out / RUNS_DIR / name
    runs = run_case(mapping, run_root, engines)
    checks = check_invariants(sc, runs)
    failed = [k for k, v in checks.items() if v.status == FAIL]
    result = {
        "seed": seed,
        "generator": GENERATOR_VERSION,
        "digest": digest(sc),
        "engines": list(engines),
        "params": summarise_case(mapping),
        "invariants": {k: {"status": v.status, "detail": v.detail, "engines": list(v.engines)}
                       for k, v in checks.items()},
        "failed": failed,
        "metrics": _metrics(runs.get("inproc")),
        "wall_s": {e: round(r.wall_s, 3) for e, r in runs.items()},
        "cpu_s": {e: round(r.cpu_s, 3) for e, r in runs.items() if r.cpu_s is not None},
        "total_wall_s": round(time.perf_counter() - t0, 3),
    }
    if not failed and not keep_runs:
        shutil.rmtree(run_root, ignore_errors=True)
    path = out / RESULTS_DIR / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return result


METRIC_COLUMNS = ("violations", "mad_m", "mod_signed_m", "slack_max", "agents_lost")


def _metrics(er: EngineRun | None) -> dict:
    """A few figures of the inproc run for the CSV: how close the run came (violation ticks, the least
    AUV distance and obstacle clearance), the largest slack, how many agents it lost."""
    s = er.summary if er is not None else None
    if s is None:
        return dict.fromkeys(METRIC_COLUMNS)
    out = {k: s.get(k) for k in METRIC_COLUMNS[:-1]}
    out["agents_lost"] = len(s.get("agents_lost", []))
    return out


def _still_fails(invariant: str, engines: tuple[str, ...], work: Path) -> Callable[[dict], bool]:
    from world.truth.scenario import parse_scenario

    counter = [0]

    def run(mapping: dict) -> bool:
        counter[0] += 1
        root = work / f"step-{counter[0]:03d}"
        try:
            runs = run_case(mapping, root, engines)
            verdict = INVARIANTS[invariant](parse_scenario(mapping), runs)
        finally:
            shutil.rmtree(root, ignore_errors=True)
        return verdict.status == FAIL

    return run


def shrink_seed(seed: int, invariant: str, engines: tuple[str, ...], out_dir: str, regressions_dir: str,
                budget: int, detail: str = "") -> dict:
    """Worker: shrink seed ``seed``'s failure of ``invariant`` (rerun on ``engines``, those it failed
    on) and write the regression
    file ``REGRESSIONS/INVARIANT-seed-NNNNNN.toml``; returns what was done."""
    work = Path(out_dir) / SHRINK_DIR / f"{_seed_name(seed)}-{invariant}"
    res = shrink(draw_scenario(seed), _still_fails(invariant, tuple(engines), work), budget=budget)
    shutil.rmtree(work, ignore_errors=True)
    path = Path(regressions_dir) / f"{invariant}-{_seed_name(seed)}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(regression_text(res.mapping, invariant, seed=seed, detail=detail, kept=res.kept),
                    encoding="utf-8")
    return {"seed": seed, "invariant": invariant, "path": str(path), "runs": res.runs, "exhausted": res.exhausted,
            "kept": res.kept, "params": summarise_case(res.mapping)}


# ----------------------------------------------------------------------------- the driver

@dataclasses.dataclass(frozen=True, slots=True)
class ChaosResult:
    """What :func:`chaos` did: one row per seed (sorted), the tallies per invariant
    ({status: count}), how many seeds ran and were reused, the shrinks, the files."""

    out_dir: Path
    rows: list[dict]
    tallies: dict[str, dict[str, int]]
    ran: int
    reused: int
    errors: int
    shrinks: list[dict]
    csv_path: Path
    wall_s: float

    @property
    def failures(self) -> int:
        """Seeds with at least one failed invariant (or whose task failed)."""
        return sum(1 for r in self.rows if r["failed"]) + self.errors


PARAM_COLUMNS = ("n", "duration_s", "domain_m", "unequal", "obstacles", "start_half_width_m", "partition_mode",
                 "latency_s", "dropout", "burst_len", "range", "corrupt", "partitions", "kills", "freezes", "restarts",
                 "nav_drift", "current_mps", "current_field")


def _row(result: dict) -> dict:
    row = {"seed": result["seed"], "engines": "+".join(result["engines"]), **result["params"]}
    row.update({k: v["status"] for k, v in result["invariants"].items()})
    row.update({k: _short(v) for k, v in result.get("metrics", {}).items()})
    row["failed"] = "+".join(result["failed"])
    row["wall_s"] = result["total_wall_s"]
    first = result["failed"][0] if result["failed"] else None
    row["detail"] = f"{first}: {result['invariants'][first]['detail']}" if first else ""
    return row


def _short(v):
    return round(v, 6) if isinstance(v, float) else v


def _columns() -> list[str]:
    return ["seed", "engines", *PARAM_COLUMNS, *INVARIANTS, "failed", *METRIC_COLUMNS, "wall_s", "detail"]


def _reusable(out: Path, seed: int, engines: tuple[str, ...]) -> dict | None:
    path = out / RESULTS_DIR / f"{_seed_name(seed)}.json"
    try:
        result = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    ok = (isinstance(result, dict) and result.get("generator") == GENERATOR_VERSION and result.get("seed") == seed
          and tuple(result.get("engines", ())) == engines and set(result.get("invariants", {})) == set(INVARIANTS))
    return result if ok else None


def tally(rows: Sequence[dict]) -> dict[str, dict[str, int]]:
    """{invariant: {pass, fail, n/a: count}} over ``rows``."""
    out = {k: {PASS: 0, FAIL: 0, NA: 0} for k in INVARIANTS}
    for r in rows:
        for k in INVARIANTS:
            out[k][r[k]] += 1
    return out


def format_tallies(tallies: dict[str, dict[str, int]]) -> str:
    lines = [f"{'invariant':<26}{'pass':>7}{'fail':>7}{'n/a':>7}"]
    lines += [f"{k:<26}{t[PASS]:>7}{t[FAIL]:>7}{t[NA]:>7}" for k, t in tallies.items()]
    return "\n".join(lines)


REPORT_BEGIN, REPORT_END = "<!-- BEGIN CHAOS RESULTS -->", "<!-- END CHAOS RESULTS -->"


def report_markdown(res: "ChaosResult", command: str) -> str:
    """The run's tallies as markdown for docs/chaos.md (``auvswarm chaos --report FILE``): the
    command, the seeds and engines, the invariants' pass / fail / n/a, the failing seeds, and how
    close the runs came (violation ticks excused, the least distances)."""
    rows = res.rows
    engines = {e: sum(1 for r in rows if e in r["engines"].split("+")) for e in ("inproc", "lockstep", "realtime")}
    lines = [f"`{command}` (generator version {GENERATOR_VERSION}): {len(rows)} seeds "
             f"({', '.join(f'{e} {c}' for e, c in engines.items())}), {res.errors} failed to run; "
             f"{sum(float(r['wall_s'] or 0.0) for r in rows) / 60.0:.0f} min of worker time.", "",
             "| invariant | pass | fail | n/a |", "|---|---|---|---|"]
    lines += [f"| `{k}` | {t[PASS]} | {t[FAIL]} | {t[NA]} |" for k, t in res.tallies.items()]
    failing = [r for r in rows if r["failed"]]
    lines += ["", f"Seeds that failed an invariant: {len(failing)}" + (":" if failing else ".")]
    lines += [f"- seed {r['seed']}: {r['detail'][:200]}" for r in failing]

    def num(r, k):
        try:
            return float(r[k])
        except (TypeError, ValueError, KeyError):
            return None

    vio = [r for r in rows if (num(r, "violations") or 0.0) > 0]
    sea = [r for r in rows if float(r.get("nav_drift") or 0.0) > 0.0 or r.get("current_field", "none") != "none"]
    mad = [x for x in (num(r, "mad_m") for r in rows) if x is not None]
    mod = [x for x in (num(r, "mod_signed_m") for r in rows) if x is not None]
    lines += ["", f"Seeds with navigation error or a current: {len(sea)}. Seeds with violation ticks, each "
              f"excused (a relaxed row or a position outside its navigation bound, `no_violation` n/a): {len(vio)}"
              + (f"; the least AUV-AUV distance of any run {min(mad):.1f} m, the least obstacle clearance "
                 f"{min(mod):.1f} m (d_safe 50 m)." if mad and mod else ".")]
    for r in rows:
        if r["no_violation"] == NA and (num(r, "violations") or 0.0) > 0:
            try:
                detail = json.loads((res.out_dir / RESULTS_DIR / f"{_seed_name(int(r['seed']))}.json").read_text(
                    encoding="utf-8"))["invariants"]["no_violation"]["detail"]
            except (OSError, ValueError, KeyError):
                detail = ""
            lines.append(f"- seed {r['seed']} (N = {r['n']}, {r['kills']} kills, {r['freezes']} freezes, MAD "
                         f"{num(r, 'mad_m') or float('nan'):.1f} m): {detail}")
    return "\n".join(lines) + "\n"


def write_report(path: str | Path, text: str) -> None:
    """Put ``text`` between REPORT_BEGIN and REPORT_END in ``path`` (appended if the markers are missing)."""
    path = Path(path)
    doc = path.read_text(encoding="utf-8") if path.exists() else ""
    block = f"{REPORT_BEGIN}\n{text}{REPORT_END}"
    if REPORT_BEGIN in doc and REPORT_END in doc:
        a, b = doc.index(REPORT_BEGIN), doc.index(REPORT_END) + len(REPORT_END)
        doc = doc[:a] + block + doc[b:]
    else:
        doc = doc.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(doc, encoding="utf-8")


def _write_csv(path: Path, rows: Sequence[dict]) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, _columns(), extrasaction="ignore")
        w.writeheader()
        for r in sorted(rows, key=lambda r: r["seed"]):
            w.writerow(r)
    os.replace(tmp, path)


def chaos(*, seeds: int, out_dir: str | Path, seed_base: int = 1, jobs: int | None = None, dask: str | None = None,
          lockstep_rate: float = LOCKSTEP_RATE, realtime_rate: float = REALTIME_RATE, shrink_failures: bool = True,
          shrink_budget: int = 60, shrink_max: int = 2, regressions_dir: str | Path | None = None,
          keep_runs: bool = False, progress: bool | None = None,
          log: Callable[[str], None] | None = None) -> ChaosResult:
    """Run chaos seeds ``seed_base .. seed_base + seeds - 1`` (docs/chaos.md; the flags: docs/cli.md):
    each drawn, run and checked in a worker; ``OUT/chaos.csv`` one row per seed; then up to
    ``shrink_max`` failing seeds per invariant shrunk (``shrink_budget`` runs each) into regression
    files in ``regressions_dir`` (default ``OUT/regressions``)."""
    t0 = time.perf_counter()
    for name, v, lo in (("seeds", seeds, 1), ("seed_base", seed_base, 0), ("shrink_budget", shrink_budget, 0),
                        ("shrink_max", shrink_max, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name}: expected an integer >= {lo}, found {v!r}")
    if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
        raise ValueError(f"jobs: expected an integer >= 1 or None, found {jobs!r}")
    for name, v in (("lockstep_rate", lockstep_rate), ("realtime_rate", realtime_rate)):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v <= 1.0):
            raise ValueError(f"{name}: expected a number in [0, 1], found {v!r}")
    if dask is not None:
        check_dask_address(dask)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    regressions = Path(regressions_dir) if regressions_dir is not None else out / REGRESSIONS_DIR
    seed_list = list(range(seed_base, seed_base + seeds))
    plan = {s: engines_for(s, draw_scenario(s), lockstep_rate=lockstep_rate, realtime_rate=realtime_rate)
            for s in seed_list}
    results: dict[int, dict] = {}
    for s in seed_list:
        r = _reusable(out, s, plan[s])
        if r is not None:
            results[s] = r
    reused = len(results)
    todo = [s for s in seed_list if s not in results]

    from world.truth.loop import progress_bar

    bar = progress_bar(progress, total=len(seed_list), initial=reused, unit="seed", dynamic_ncols=True)
    say = log or (lambda m: (print if bar is None else bar.write)(m, file=sys.stderr))
    if reused:
        say(f"chaos: {reused} of {len(seed_list)} seeds already done (a result file), not rerun")
    if jobs is None:
        jobs = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    n_jobs = max(1, min(jobs, len(todo) or 1))
    errors = 0
    shrinks: list[dict] = []
    csv_path = out / CSV_FILE
    base = str(out.resolve())
    previous = None
    if threading.current_thread() is threading.main_thread():  # SIGTERM as Ctrl-C: the workers are stopped
        previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        with (pools.local_pool(n_jobs) if dask is None else pools.dask_pool(dask, n_jobs, say)) as (pool, stalled, stop):
            try:
                errors = _gather(pool, stalled, dask is not None,
                                 {pool.submit(chaos_seed, s, base, plan[s], keep_runs): s for s in todo},
                                 results, bar, say, csv_path)
                rows = [_row(results[s]) for s in seed_list if s in results]
                _write_csv(csv_path, rows)
                if shrink_failures and shrink_max:
                    jobs_ = _shrink_plan(rows, results, shrink_max)
                    if jobs_:
                        say(f"chaos: shrinking {len(jobs_)} failing seed(s), at most {shrink_budget} runs each")
                        futs = {pool.submit(shrink_seed, s, inv, tuple(results[s]["invariants"][inv]["engines"]),
                                            base, str(regressions.resolve()), shrink_budget,
                                            results[s]["invariants"][inv]["detail"]): (s, inv)
                                for s, inv in jobs_}
                        for fut in futs:
                            res, err = pools.outcome(fut)
                            if err is not None:
                                say(f"chaos: shrinking seed {futs[fut][0]} failed: {err}")
                                continue
                            shrinks.append(res)
                            say(f"chaos: seed {res['seed']} ({res['invariant']}) shrunk in {res['runs']} runs to "
                                f"N = {res['params']['n']}, {res['params']['duration_s']} s: {res['path']}")
            except BaseException:
                stop()
                raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if bar is not None:
            bar.close()
    rows = [_row(results[s]) for s in seed_list if s in results]
    _write_csv(csv_path, rows)
    return ChaosResult(out_dir=out, rows=rows, tallies=tally(rows), ran=len(todo) - errors, reused=reused,
                       errors=errors, shrinks=shrinks, csv_path=csv_path, wall_s=time.perf_counter() - t0)


def _gather(pool, stalled, watch: bool, futures: dict, results: dict, bar, say, csv_path: Path) -> int:
    """Collect the seeds' results as they complete (rows appended to the CSV); return the tasks that failed."""
    from concurrent.futures import FIRST_COMPLETED, wait

    errors = 0
    pending = set(futures)
    with csv_path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, _columns(), extrasaction="ignore")
        w.writeheader()
        for s in sorted(results):
            w.writerow(_row(results[s]))
        while pending:
            done, pending = wait(pending, timeout=pools.WATCH_S if watch else None, return_when=FIRST_COMPLETED)
            reason = stalled() if not done else None
            if reason is not None:
                done, pending = pending, set()
            for fut in sorted(done, key=lambda f: futures[f]):
                seed = futures[fut]
                result, error = (None, reason) if reason is not None else pools.outcome(fut)
                if error is not None:
                    errors += 1
                    say(f"chaos: seed {seed} failed to run: {error}")
                else:
                    results[seed] = result
                    w.writerow(_row(result))
                    fh.flush()
                    if result["failed"]:
                        say(f"chaos: seed {seed} fails {', '.join(result['failed'])}: "
                            f"{_row(result)['detail'][:300]}")
                if bar is not None:
                    bar.update(1)
    return errors


def _shrink_plan(rows: Sequence[dict], results: dict[int, dict], shrink_max: int) -> list[tuple[int, str]]:
    """Up to ``shrink_max`` failing seeds per invariant, the cheapest first (N x duration)."""
    out: list[tuple[int, str]] = []
    for inv in INVARIANTS:
        failing = sorted((r for r in rows if r[inv] == FAIL), key=lambda r: (r["n"] * r["duration_s"], r["seed"]))
        out += [(r["seed"], inv) for r in failing[:shrink_max]]
    return out
