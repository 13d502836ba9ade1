"""Experiment-scale checks of the paper's Experiment 3 (Sec. 5.3, Table 2).

Each runs under the paper preset (``preset = "paper"``: the paper's laws), with the keys it
varies set by name, so that it holds the phenomenon it was written for whatever the defaults.
Marked ``slow``: CI runs a bounded version (the first 150 s, which hold the transit past the
obstacles where Lloyd collides); ``AUVSWARM_FULL=1`` runs the full 1500 s.
"""

from __future__ import annotations

import os

import pytest

from world.truth.loop import run_inproc
from world.truth.scenario import load_scenario

FULL = os.environ.get("AUVSWARM_FULL") == "1"
DURATION_S = 1500.0 if FULL else 150.0


def _run(tmp_path, controller: str) -> dict:
    s = load_scenario("scenarios/paper_obstacles.toml", ["preset=paper", 
        f'agent.controller="{controller}"', f"duration_s={DURATION_S}", "run.record_packets=false"])
    return run_inproc(s, tmp_path / controller, progress=False)


@pytest.mark.slow
@pytest.mark.timeout(1800 if FULL else 300)
def test_experiment3_safety_of_the_four_methods(tmp_path):
    res = {c: _run(tmp_path, c) for c in ("proposed", "cbf_only", "lloyd", "apf")}
    for c in ("proposed", "cbf_only"):
        assert res[c]["violations"] == 0, (c, res[c]["violations"])
        assert res[c]["mod_m"] >= 50.0 and res[c]["mad_m"] >= 50.0, c
    # the baseline without the safety QP is honest: it drives through an obstacle
    assert res["lloyd"]["violations_obstacle"] > 0
    assert res["lloyd"]["mod_signed_m"] < 0.0
    for c, r in res.items():
        assert r["ticks"] == int(round(DURATION_S / 0.1)), c
    if FULL:
        # CBF-only keeps Lloyd's unbalanced ratios (Table 2: 396.41 on R = 908)
        assert res["cbf_only"]["ccost_cv"] > 0.3


@pytest.mark.slow
@pytest.mark.timeout(1800 if FULL else 300)
def test_smooth_nominal_converges_without_chatter(tmp_path):
    """``agent.nominal = "smooth"`` (agent/controllers.py) in the closed loop of the world:
    Experiment 1 from the paper's start balances the ratios (CTime 390 s against the paper
    nominal's 357 s, README) with no full-box reversal and no violation; the paper nominal's
    mean |du|/dt is 6.9 m/s^3 over 1500 s of the same run (the smooth one's 0.012). The full version runs Experiment 3 to
    1500 s for both nominals and checks the README's targets."""
    s = load_scenario("scenarios/paper_free.toml", ["preset=paper", "agent.nominal=smooth", "duration_s=500",
                                                    "run.record_packets=false"])
    r = run_inproc(s, tmp_path / "exp1", progress=False)
    assert r["ccost_cv"] < 1e-6 and r["ctime_s"] is not None and r["ctime_s"] < 460.0, (r["ccost_cv"], r["ctime_s"])
    assert r["violations"] == 0 and r["input_reversals"] == 0
    assert r["input_tv_mps3"] < 0.1, r["input_tv_mps3"]
    if FULL:
        runs = {}
        for nominal in ("paper", "smooth"):
            s = load_scenario("scenarios/paper_obstacles.toml", ["preset=paper", f"agent.nominal={nominal}", "run.record_packets=false"])
            runs[nominal] = run_inproc(s, tmp_path / nominal, progress=False)
        paper, smooth = runs["paper"], runs["smooth"]
        assert smooth["input_tv_mps3"] <= 0.1 * paper["input_tv_mps3"]
        assert smooth["input_reversals"] == 0 and smooth["violations"] == 0
        assert smooth["ctime_s"] <= 1.2 * paper["ctime_s"] and smooth["ccost_cv"] <= 1e-2


@pytest.mark.timeout(300)
def test_smooth_nominal_stops_short_of_a_squeeze(tmp_path):
    """Monte-Carlo seed 266 of Experiment 3 with the smooth nominal (README, "Monte Carlo"): AUVs
    0 and 2 cruise in convoy at the reference speed, 52 m apart (their barrier at h ~ 1), toward
    AUV 1 held on an obstacle's safety surface; AUV 2 cannot brake without closing on AUV 0 and
    AUV 1 cannot give way, so the slack relaxes the inter-AUV rows. Without the stopping bound
    (``smooth_stop_fraction = 0``) AUVs 1 and 2 come to 49.1 m at t ~ 101-104 s; with it
    (the default) every pair keeps d_safe and the slack stays below 0.2 m/s^2 (0.17 at its
    largest), against more than 1.6 without it."""
    out = {}
    for frac in (0.0, 0.5):
        s = load_scenario("scenarios/paper_obstacles.toml", ["preset=paper", 
            "seed=266", "agent.nominal=smooth", f"agent.smooth_stop_fraction={frac}", "duration_s=110",
            "run.record_packets=false"])
        out[frac] = run_inproc(s, tmp_path / str(frac), progress=False)
    assert out[0.0]["violations"] > 0 and out[0.0]["mad_m"] < 50.0, out[0.0]["mad_m"]
    assert out[0.5]["violations"] == 0 and out[0.5]["mad_m"] >= 50.0, out[0.5]["mad_m"]
    assert out[0.5]["slack_max"] < 0.2 and out[0.0]["slack_max"] > 1.0, (out[0.5]["slack_max"], out[0.0]["slack_max"])


def test_antiwindup_and_ray_limit_remove_the_robust_agents_reversals(tmp_path):
    """Experiment 3, smooth nominal, robust agent, 80 % dropout, first 330 s (README, "Commands a
    thruster can follow", faults). Two causes of reversals, one remedy each: at t ~ 101-103 s
    stale neighbours' rows let go after a run of losses while the reference sits on the other
    side of the box (anti-windup, ``agent.smooth_antiwindup``, removes them); at t ~ 328 s AUV 0
    moves away from a stale neighbour near its speed bound, the inflated row is unattainable and
    the command flips between box corners (the ray limit, ``safety.push_limit = "ray"``, removes
    them). Only with both does no command reverse; no pair comes inside d_safe in any."""
    out = {}
    for aw in (False, True):
        for limit in ("corner", "ray"):
            s = load_scenario("scenarios/paper_obstacles.toml", ["preset=paper", 
                "agent.nominal=smooth", "agent.robust=true", "faults.channel.dropout=0.8", "duration_s=330",
                "run.record_packets=false", f"agent.smooth_antiwindup={str(aw).lower()}",
                f"safety.push_limit={limit}"])
            out[aw, limit] = run_inproc(s, tmp_path / f"{aw}-{limit}", progress=False)
    rev = {key: r["input_reversals"] for key, r in out.items()}
    assert rev[False, "corner"] > 0 and rev[False, "ray"] > 0 and rev[True, "corner"] > 0, rev
    assert rev[True, "ray"] == 0, rev
    assert all(r["violations"] == 0 and r["mad_m"] >= 50.0 for r in out.values())
