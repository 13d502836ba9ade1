"""Nominal commands a thruster can follow: ``agent.nominal = "smooth"`` against the paper's
Eq. 38 and the alternatives a control engineer would consider, on one scenario (default the
paper's Experiment 3, the full run, in-process).

Every variant but ``smooth-ray`` changes only u_nom, the command the CBF-QP of Eq. 50 starts from;
the safety rows are the same (agent/safety.py). The variants not selected by keys are substituted
for ``agent.controllers.nominal_command`` (same signature, its ``reference`` slot carries the
variant's state) in the worker process:

- ``paper``: Eq. 38, u = -k_p grad J - k_d v (``agent.nominal = "paper"``);
- ``smooth``: the shipped velocity-reference PD (``agent.nominal = "smooth"``, desired speed
  0.95 v_max, inside the stopping bound at 0.5 u_max, reference rate-limited to 3 u_max and
  taking up the filter's override; agent/controllers.py);
- ``smooth-no-stop``: the same without the stopping bound (``agent.smooth_stop_fraction = 0``);
- ``smooth-no-antiwindup``: the same with the reference ignoring the filter's override
  (``agent.smooth_antiwindup = false``);
- ``smooth-ray``: the same with the safety filter's ray limit on unattainable rows
  (``safety.push_limit = "ray"``; the one variant that changes the QP's rows, only where the
  velocity row cuts off the box corner a row asks for);
- ``smooth-0.9``, ``smooth-1.0``: the same with the desired speed at 0.9 v_max and at v_max
  (``agent.smooth_speed_fraction``);
- the substituted variants below take no stopping bound (their ``limits`` argument is ignored);
- ``vref-no-rate``: the bounded velocity reference (0.95 v_max) without the rate limit, v_r = w;
- ``smooth-rate-1``: the smooth law with the reference rate-limited at u_max (not 3 u_max);
- ``normalised``: the gradient normalised and saturated, u = -u_max g/||g|| min(1, k_p ||g|| /
  u_max) - k_d v;
- ``lowpass``: Eq. 38 through a first-order low-pass, time constant 1 s;
- ``rate-penalty``: Eq. 38 with a rate penalty in the QP, min ||u - u_nom||^2 + rho ||u - u_prev||^2
  + p delta^2 with rho = 9. Completing the square, that QP is (1 + rho) (||u - u'||^2 +
  p/(1 + rho) delta^2) + const with u' = (u_nom + rho u_prev) / (1 + rho): the same rows, the
  nominal u' and the slack penalty p / (1 + rho), which is how it is run here (u_prev: the
  agent's last command).

Run: ``python -m bench.nominal [SCENARIO] [--variants a,b,...] [--duration S] [--jobs J] [--json FILE]``;
prints one row per variant: the input metrics of world.truth.metrics, CTime, ccost_cv, violations,
MAD, MOD, the largest slack.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "paper_obstacles.toml"
RHO = 9.0
LOWPASS_TAU_S = 1.0
COLUMNS = ("input_tv_mps3", "input_reversals", "input_energy", "ctime_s", "ccost_cv", "violations", "mad_m",
           "mod_m", "slack_max", "wall_s")

# variant -> (scenario overrides, nominal substitute or None)
VARIANTS = {
    "paper": ((), None),
    "smooth": (("agent.nominal=smooth",), None),
    "smooth-no-stop": (("agent.nominal=smooth", "agent.smooth_stop_fraction=0"), None),
    "smooth-no-antiwindup": (("agent.nominal=smooth", "agent.smooth_antiwindup=false"), None),
    "smooth-ray": (("agent.nominal=smooth", "safety.push_limit=ray"), None),
    "smooth-0.9": (("agent.nominal=smooth", "agent.smooth_speed_fraction=0.9"), None),
    "smooth-1.0": (("agent.nominal=smooth", "agent.smooth_speed_fraction=1.0"), None),
    "vref-no-rate": ((), "vref_no_rate"),
    "smooth-rate-1": ((), "smooth_rate_1"),
    "normalised": ((), "normalised"),
    "lowpass": ((), "lowpass"),
    "rate-penalty": ((f"safety.slack_penalty={1e4 / (1 + RHO)!r}",), "rate_penalty"),
}


def vref_no_rate(gx, gy, vx, vy, a, veh, reference=None, dt=0.0, limits=()):
    wx, wy = -(a.kp / a.kd) * gx, -(a.kp / a.kd) * gy
    w, v_ref = math.hypot(wx, wy), a.smooth_speed_fraction * veh.v_max_mps
    if w > v_ref:
        wx, wy = wx * v_ref / w, wy * v_ref / w
    ux, uy = a.kd * (wx - vx), a.kd * (wy - vy)
    big = max(abs(ux), abs(uy))
    if big > veh.u_max_mps2:
        ux, uy = ux * veh.u_max_mps2 / big, uy * veh.u_max_mps2 / big
    return ux, uy, None


def smooth_rate_1(gx, gy, vx, vy, a, veh, reference=None, dt=0.0, limits=()):
    """The smooth law with its reference rate-limited at u_max instead of REFERENCE_RATE u_max."""
    wx, wy = -(a.kp / a.kd) * gx, -(a.kp / a.kd) * gy
    w, v_ref = math.hypot(wx, wy), a.smooth_speed_fraction * veh.v_max_mps
    if w > v_ref:
        wx, wy = wx * v_ref / w, wy * v_ref / w
    rx, ry = (vx, vy) if reference is None else reference
    step, dx, dy = veh.u_max_mps2 * dt, wx - rx, wy - ry
    dn = math.hypot(dx, dy)
    rx, ry = (rx + dx * step / dn, ry + dy * step / dn) if dn > step else (wx, wy)
    ux, uy = a.kd * (rx - vx), a.kd * (ry - vy)
    big = max(abs(ux), abs(uy))
    if big > veh.u_max_mps2:
        ux, uy = ux * veh.u_max_mps2 / big, uy * veh.u_max_mps2 / big
    return ux, uy, (rx, ry)


def normalised(gx, gy, vx, vy, a, veh, reference=None, dt=0.0, limits=()):
    g = math.hypot(gx, gy)
    scale = 0.0 if g == 0.0 else min(1.0, a.kp * g / veh.u_max_mps2) * veh.u_max_mps2 / g
    return -scale * gx - a.kd * vx, -scale * gy - a.kd * vy, None


def lowpass(gx, gy, vx, vy, a, veh, reference=None, dt=0.0, limits=()):
    ux, uy = -a.kp * gx - a.kd * vx, -a.kp * gy - a.kd * vy
    if reference is not None:
        alpha = min(1.0, dt / LOWPASS_TAU_S)
        ux, uy = reference[0] + alpha * (ux - reference[0]), reference[1] + alpha * (uy - reference[1])
    return ux, uy, (ux, uy)


def _install(name: str | None) -> None:
    """In the worker: substitute the variant's nominal (and, for the rate penalty, the blend
    with the agent's last command in front of the filter)."""
    if name is None:
        return
    from agent import controllers

    if name == "rate_penalty":
        from agent.safety import SafetyFilter

        plain = SafetyFilter.filter

        def blended(self, u_nom, p, v, neighbours=(), obstacles=()):
            last = getattr(self, "_bench_last", None)
            if last is not None:
                u_nom = ((u_nom[0] + RHO * last[0]) / (1 + RHO), (u_nom[1] + RHO * last[1]) / (1 + RHO))
            res = plain(self, u_nom, p, v, neighbours, obstacles)
            self._bench_last = res.command
            return res

        SafetyFilter.filter = blended
        return
    controllers.nominal_command = globals()[name]


def run_variant(args: tuple[str, str, tuple[str, ...], float | None]) -> dict:
    variant, scenario, overrides, duration = args
    sets, substitute = VARIANTS[variant]
    _install(substitute)
    from world.truth.loop import run_inproc
    from world.truth.scenario import load_scenario

    extra = [*overrides, *sets, "run.record_packets=false"] + ([] if duration is None else [f"duration_s={duration!r}"])
    s = load_scenario(scenario, extra)
    with tempfile.TemporaryDirectory(prefix="auvswarm-nominal-") as out:
        r = run_inproc(s, out, progress=False)
    return {"variant": variant, **{c: r[c] for c in COLUMNS}}


def _fmt(x) -> str:
    if x is None:
        return "N/A"
    if isinstance(x, int):
        return str(x)
    return f"{x:.3g}" if abs(x) < 1e-2 or abs(x) >= 1e4 else f"{x:.3f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.nominal", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", nargs="?", default=str(SCENARIO))
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, of: " + ", ".join(VARIANTS))
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", default=None, metavar="FILE")
    args = p.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        p.error(f"--variants: expected names of {', '.join(VARIANTS)}, found {', '.join(unknown)}")
    jobs = [(v, args.scenario, tuple(args.overrides), args.duration) for v in names]
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=ctx, max_tasks_per_child=1) as pool:
        # one fresh process per variant: a substitute never leaks into the next run
        rows = list(pool.map(run_variant, jobs))
    paper = next((r for r in rows if r["variant"] == "paper"), None)
    print("| variant | " + " | ".join(COLUMNS) + (" | tv / paper | CTime / paper |" if paper else " |"))
    print("|---" * (len(COLUMNS) + 1 + (2 if paper else 0)) + "|")
    for r in rows:
        line = f"| {r['variant']} | " + " | ".join(_fmt(r[c]) for c in COLUMNS)
        if paper:
            tv = r["input_tv_mps3"] / paper["input_tv_mps3"] if paper["input_tv_mps3"] else None
            ct = r["ctime_s"] / paper["ctime_s"] if r["ctime_s"] and paper["ctime_s"] else None
            line += f" | {_fmt(tv)} | {_fmt(ct)}"
        print(line + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
