"""``auvswarm chaos``: the generator (valid, deterministic, within its bounds), the invariants on
real and doctored runs, the shrinker on its planted failure, and a bounded chaos run (20 seeds on
2 spawn workers, inproc) with 0 failures, its CSV and its resume. ``AUVSWARM_FULL=1``: a bigger
run with lockstep and realtime samples."""

from __future__ import annotations

import csv
import dataclasses
import os
import tomllib
from pathlib import Path

import numpy as np
import pytest

from world.tools import chaos as C
from world.tools.chaos import FAIL, NA, PASS, EngineRun
from world.tools.cli import main as cli_main
from world.truth.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
FULL = os.environ.get("AUVSWARM_FULL") == "1"
PLANTED_SEED = 570  # a drawn scenario of 20 agents, 2 kills, 2 freezes, 3 restarts, 9 obstacles and a faulty channel


# ----------------------------------------------------------------------------- the generator

def test_draws_are_deterministic_valid_and_within_bounds():
    from faults.process import ProcessSchedule

    for seed in range(1, 151):
        m = C.draw_scenario(seed)
        assert m == C.draw_scenario(seed)
        sc = parse_scenario(m)  # valid by construction
        n = sc.swarm.n
        band = next(b for b in C.N_BANDS if b[1] <= n <= b[2])
        assert band[3] <= sc.duration_s <= band[4], (seed, n, sc.duration_s)
        assert 2 <= n <= 40 and len(sc.obstacles) <= C.OBSTACLES[1]
        kinds = [f.action for f in sc.faults.process]
        assert all(kinds.count(k) <= C.FAULTS_PER_KIND[1] for k in C.FAULT_KINDS), kinds
        assert set(kinds) <= set(C.FAULT_KINDS)
        assert all(f.t_s < sc.duration_s for f in sc.faults.process)
        assert all(C.FREEZE_FOR_S[0] <= f.for_s <= C.FREEZE_FOR_S[1] for f in sc.faults.process if f.action == "freeze")
        ProcessSchedule(sc.faults.process, n)
        blind = C.blind_time_s(m.get("faults", {}).get("channel", {}))
        closing = min(sc.per_agent("u_max_mps2").max() * blind ** 2, 2 * sc.per_agent("v_max_mps").max() * blind)
        assert sc.swarm.start_min_separation_m >= 51.0 + closing + C.START_GAP_M - 0.1, seed
        windows = sc.faults.channel.partitions
        assert all(w.t_start_s >= max(C.PARTITION_START_S, blind) for w in windows), seed
        assert len(windows) <= 2
        assert all(C.PARTITION_LEN_S[0] - 0.02 <= w.t_end_s - w.t_start_s <= C.PARTITION_LEN_S[1] + 0.02
                   for w in windows)
        ch = sc.faults.channel
        for key, (_, lo, hi) in C.CHANNEL_DRAWS.items():
            assert lo <= getattr(ch, key) <= max(hi, 1.0 if key == "burst_len" else hi), (seed, key)
        for key, (lo, hi) in C.PER_AGENT_RANGES.items():
            v = sc.per_agent(key)
            assert np.all((v >= lo - 1e-9) & (v <= hi + 1e-9)), (seed, key, v)
        nav = sc.navigation
        if nav.model != "none":
            assert C.NAV_DRIFT[0] <= nav.drift_fraction <= C.NAV_DRIFT[1] and nav.initial_sigma_m <= C.NAV_INITIAL_SIGMA_M[1]
            assert nav.fix_period_s == 0.0 or C.NAV_FIX_PERIOD_S[0] <= nav.fix_period_s <= C.NAV_FIX_PERIOD_S[1]
        if sc.current.model != "none":  # within the generator's share of the slowest vehicle's speed
            v_min = sc.per_agent("v_max_mps").min()
            assert np.hypot(*sc.current.mean_mps) <= C.CURRENT_MEAN_SHARE * v_min + 1e-3, seed
            assert C._field_peak_mps(sc) <= C.CURRENT_FIELD_SHARE * v_min * 1.01 + 1e-9, seed
        assert C.outside_bounds(sc) == [], seed  # no premise of the guarantee broken
    assert C.draw_scenario(1) != C.draw_scenario(2)


def test_the_draws_cover_every_kind():
    seen = {"n_small": False, "n_large": False, "sensing": False, "obstacles": False, "partitions": False,
            "forms": False, "range": False, "navigation": False, "no_fix": False, "shear": False, "vortex": False}
    kinds = set()
    for seed in range(1, 201):
        m = C.draw_scenario(seed)
        p = C.summarise_case(m)
        seen["n_small"] |= p["n"] <= 3
        seen["n_large"] |= p["n"] >= 30
        seen["sensing"] |= p["partition_mode"] == "sensing"
        seen["obstacles"] |= p["obstacles"] >= 8
        seen["partitions"] |= p["partitions"] == 2
        seen["forms"] |= any(isinstance(v, dict) for v in m["swarm"].values())
        seen["range"] |= p["range"].startswith("snr")
        seen["navigation"] |= p["nav_drift"] > 0.01
        seen["no_fix"] |= m.get("navigation", {}).get("fix_period_s") == 0.0
        seen["shear"] |= p["current_field"] == "shear"
        seen["vortex"] |= p["current_field"] == "vortex"
        kinds |= {f["action"] for f in m.get("faults", {}).get("process", [])}
    assert all(seen.values()), seen
    assert kinds == set(C.FAULT_KINDS)


def test_outside_bounds_names_each_broken_premise():
    base = {"seed": 3, "duration_s": 30.0, "swarm": {"n": 3, "capability": [1.0, 1.0, 1.0],
                                                     "start_min_separation_m": 60.0, "start_half_width_m": 300.0}}
    assert C.outside_bounds(parse_scenario(base)) == []
    close = dict(base, swarm=dict(base["swarm"], positions_m=[[1000.0, 1000.0], [1052.0, 1000.0], [2000.0, 2000.0]]),
                 faults={"channel": {"latency_s": 1.0}})
    assert [x.split(":")[0] for x in C.outside_bounds(parse_scenario(close))] == ["start separation"]
    early = dict(base, faults={"channel": {"partitions": [{"t_start_s": 2.0, "t_end_s": 5.0, "groups": [[0]]}]}})
    assert [x.split(":")[0] for x in C.outside_bounds(parse_scenario(early))] == ["partition window"]
    restart = dict(base, faults={"process": [{"t_s": 5.0, "agent": 0, "action": "kill"},
                                             {"t_s": 9.0, "agent": 1, "action": "restart"}]})
    assert [x.split(":")[0] for x in C.outside_bounds(parse_scenario(restart))] == ["restart"]
    later = dict(base, faults={"process": [{"t_s": 5.0, "agent": 1, "action": "restart"},
                                           {"t_s": 9.0, "agent": 0, "action": "kill"}]})
    assert [x.split(":")[0] for x in C.outside_bounds(parse_scenario(later))] == ["restart"]
    ok = dict(base, faults={"process": [{"t_s": 5.0, "agent": 1, "action": "restart"},
                                        {"t_s": 9.0, "agent": 1, "action": "kill"}]})
    assert C.outside_bounds(parse_scenario(ok)) == []


def test_the_blind_time_of_a_channel():
    assert C.blind_time_s({}) == pytest.approx(0.1)  # the perfect channel: the next step
    assert C.blind_time_s({"latency_s": 1.0, "jitter_s": 0.5}) == pytest.approx(1.6)
    iid = C.blind_time_s({"dropout": 0.5})
    assert iid == pytest.approx(0.1 + 0.1 * np.log(1e-6) / np.log(0.5))  # 0.5^k = 1e-6: k = 20 steps
    assert C.blind_time_s({"dropout": 0.5, "burst_len": 10.0}) > C.blind_time_s({"dropout": 0.5})
    assert C.blind_time_s({"corrupt": 0.5}) == pytest.approx(iid)
    assert C.blind_time_s({"reorder": 0.1, "propagation": True}) == pytest.approx(2.1)


def test_engines_are_sampled_from_the_seed():
    plans = {s: C.engines_for(s, C.draw_scenario(s)) for s in range(1, 401)}
    assert all(p[0] == "inproc" for p in plans.values())
    n_lock = sum("lockstep" in p for p in plans.values())
    assert 1 <= n_lock <= 20, n_lock  # 2 % of 400
    assert all(C.draw_scenario(s)["swarm"]["n"] <= C.REALTIME_MAX_N for s, p in plans.items() if "realtime" in p)
    assert C.engines_for(5, C.draw_scenario(5), lockstep_rate=1.0, realtime_rate=0.0) == ("inproc", "lockstep")


def test_the_bounds_table_is_in_the_docs():
    assert C.bounds_table() in (ROOT / "docs" / "chaos.md").read_text(encoding="utf-8"), \
        "docs/chaos.md: paste world.tools.chaos.bounds_table() into 'The generator's bounds'"


# ----------------------------------------------------------------------------- the shrinker

def _planted_fails(mapping: dict) -> bool:
    return C.planted_kill(parse_scenario(mapping)).status == FAIL


def test_the_planted_failure_shrinks_to_three_agents_and_one_kill():
    """The planted invariant fails whenever N >= 3 and a kill happens: from a drawn scenario of 38
    agents and seven process faults the shrinker finds N = 3 with exactly one kill, and nothing else
    the failure does not need (no other fault, obstacle, partition window or channel fault, the
    per-agent keys equal), without one simulation (the fake run evaluates the scenario)."""
    big = C.draw_scenario(PLANTED_SEED)
    p = C.summarise_case(big)
    assert p["n"] >= 20 and p["kills"] >= 2 and p["freezes"] >= 2 and p["restarts"] >= 2 and p["obstacles"] >= 5
    assert _planted_fails(big)
    res = C.shrink(big, _planted_fails, budget=200)
    assert not res.exhausted
    small = parse_scenario(res.mapping)
    assert small.swarm.n == 3
    assert [f.action for f in small.faults.process] == ["kill"]
    assert small.faults.process[0].t_s < small.duration_s
    assert small.obstacles == () and small.faults.channel == type(small.faults.channel)()
    for key in C.PER_AGENT_RANGES:
        assert len(set(small.per_agent(key).tolist())) == 1, key
    assert set(res.mapping) <= {"name", "description", "seed", "duration_s", "domain", "swarm", "faults"}
    assert set(res.mapping["swarm"]) <= {"n", "capability", "r_sense_m", "v_max_mps", "u_max_mps2"}
    # one reduction at a time, each one kept only while the planted invariant still failed
    assert res.kept and all(_planted_fails(m) for m in [res.mapping])
    # N = 2 passes, and so does the scenario without its kill: it is minimal
    assert not any(_planted_fails(m) for name, m in C.reductions(res.mapping)
                   if name.startswith(("drop agent", "drop process fault")) and C._valid(m))


def test_the_committed_planted_regression_is_the_shrinkers_output():
    path = ROOT / "tests" / "regressions" / "planted_kill-seed-000570.toml"
    text = path.read_text(encoding="utf-8")
    assert C.parse_regression(text) == ("planted_kill", "planted")
    res = C.shrink(C.draw_scenario(PLANTED_SEED), _planted_fails, budget=200)
    assert tomllib.loads(text) == tomllib.loads(C.regression_text(res.mapping, "planted_kill", seed=PLANTED_SEED,
                                                                   kept=res.kept, status="planted"))


def test_the_budget_bounds_the_runs():
    calls = []
    res = C.shrink(C.draw_scenario(PLANTED_SEED), lambda m: calls.append(1) or _planted_fails(m), budget=5)
    assert res.runs == len(calls) == 5 and res.exhausted


def test_dropping_agents_reindexes_faults_and_partition_groups():
    m = {"seed": 3, "duration_s": 10.0, "swarm": {"n": 5, "capability": [1.0, 2.0, 3.0, 2.0, 1.0],
                                                 "r_sense_m": [400.0, 500.0, 600.0, 700.0, 800.0]},
         "faults": {"process": [{"t_s": 1.0, "agent": 1, "action": "kill"},
                                {"t_s": 2.0, "agent": 4, "action": "freeze", "for_s": 1.0}],
                    "channel": {"partitions": [{"t_start_s": 0.0, "t_end_s": 5.0, "groups": [[1, 4], [2]]},
                                               {"t_start_s": 6.0, "t_end_s": 7.0, "groups": [[1]]}]}}}
    out = C._drop_agents(m, {1})
    assert out["swarm"]["n"] == 4 and out["swarm"]["capability"] == [1.0, 3.0, 2.0, 1.0]
    assert out["swarm"]["r_sense_m"] == [400.0, 600.0, 700.0, 800.0]
    assert out["faults"]["process"] == [{"t_s": 2.0, "agent": 3, "action": "freeze", "for_s": 1.0}]
    assert out["faults"]["channel"]["partitions"] == [{"t_start_s": 0.0, "t_end_s": 5.0, "groups": [[3], [1]]}]
    assert m["swarm"]["n"] == 5  # the input is not changed
    parse_scenario(out)


def test_a_regression_file_loads_and_names_its_invariant(tmp_path):
    from world.truth.scenario import load_scenario

    m = C.draw_scenario(12)
    path = tmp_path / "r.toml"
    path.write_text(C.regression_text(m, "no_violation", seed=12, detail="inproc: x", kept=["no obstacles"]),
                    encoding="utf-8")
    assert C.parse_regression(path.read_text(encoding="utf-8")) == ("no_violation", "open")
    assert load_scenario(path) == parse_scenario(m)


# ----------------------------------------------------------------------------- the invariants

@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A real inproc run of 3 agents, 4 s, with a freeze, a kill and a restart."""
    m = {"seed": 5, "duration_s": 4.0, "swarm": {"n": 3, "capability": [1.0, 2.0, 3.0]},
         "faults": {"process": [{"t_s": 0.5, "agent": 0, "action": "freeze", "for_s": 1.0},
                                {"t_s": 2.0, "agent": 1, "action": "kill"},
                                {"t_s": 3.0, "agent": 1, "action": "restart"}],
                    "channel": {"dropout": 0.3}}}
    runs = C.run_case(m, tmp_path_factory.mktemp("small"), ("inproc",))
    return parse_scenario(m), runs


def test_a_real_run_passes_every_invariant_that_applies(small_run):
    sc, runs = small_run
    v = C.check_invariants(sc, runs)
    assert {k: x.status for k, x in v.items()} == {
        "no_violation": PASS, "no_exception": PASS, "no_hang": PASS, "recording_agrees": PASS,
        "failsafe_only_on_faults": PASS, "lockstep_equals_inproc": NA, "rejections_counted": NA}
    r = runs["inproc"].recording()
    assert not r.alive[25, 1] and r.alive[35, 1]  # dead after the kill, back after the restart


def _doctored(er: EngineRun, **diag) -> EngineRun:
    r = er.recording()
    new = dataclasses.replace(r, diag={**r.diag, **diag}) if diag else r
    return dataclasses.replace(er, _run=new)


def test_failsafe_only_on_faults_finds_an_agent_that_did_not_decide(small_run):
    sc, runs = small_run
    er = runs["inproc"]
    r = er.recording()
    status = r.diag["qp_status"].copy()
    ms = r.diag["compute_ms"].copy()
    status[12, 2], ms[12, 2] = "", np.nan  # agent 2, alive and not frozen, without a decision
    v = C.INVARIANTS["failsafe_only_on_faults"](sc, {"inproc": _doctored(er, qp_status=status, compute_ms=ms)})
    assert v.status == FAIL and "agent 2 alive without a decision at tick 12" in v.detail and v.engines == ("inproc",)
    status, ms = r.diag["qp_status"].copy(), r.diag["compute_ms"].copy()
    status[8, 0], ms[8, 0] = "solved", 0.1  # agent 0 is frozen at t = 0.8 s
    v = C.INVARIANTS["failsafe_only_on_faults"](sc, {"inproc": _doctored(er, qp_status=status, compute_ms=ms)})
    assert v.status == FAIL and "agent 0 frozen but decided at tick 8" in v.detail


def test_recording_agrees_finds_a_summary_that_does_not(small_run):
    sc, runs = small_run
    er = runs["inproc"]
    for change, why in (({"trajectory_sha256": "0" * 64}, "trajectory_sha256"), ({"ticks": 39}, "ticks 40"),
                        ({"agents_lost": []}, "agents lost [1]")):
        v = C.INVARIANTS["recording_agrees"](sc, {"inproc": dataclasses.replace(er, summary={**er.summary, **change})})
        assert v.status == FAIL and why in v.detail, (change, v)


def test_no_violation_tells_a_true_violation_from_a_relaxed_one(small_run):
    sc, runs = small_run
    er = runs["inproc"]
    r = er.recording()
    p = r.p.copy()
    p[30:, 2] = p[30:, 0] + [30.0, 0.0]  # agent 2 30 m from agent 0 from tick 30 on
    crash = dataclasses.replace(er, summary={**er.summary, "violations": 10}, _run=dataclasses.replace(r, p=p))
    v = C.INVARIANTS["no_violation"](sc, {"inproc": crash})
    assert v.status == FAIL and "AUVs 0-2 at 30.0 m" in v.detail
    slack = r.diag["slack"].copy()
    slack[20, 2] = 0.5  # a relaxed row of an agent involved, 1 s before
    relaxed = dataclasses.replace(crash, _run=dataclasses.replace(r, p=p, diag={**r.diag, "slack": slack}))
    assert C.INVARIANTS["no_violation"](sc, {"inproc": relaxed}).status == NA
    lloyd = dataclasses.replace(sc, agent=dataclasses.replace(sc.agent, robust=False))
    assert C.INVARIANTS["no_violation"](lloyd, {"inproc": crash}).status == NA  # the paper's agent: not checked


def test_the_engine_invariants_on_summaries():
    def er(engine, **summary):
        return EngineRun(engine, Path("."), {"trajectory_sha256": "a", **summary}, None, False, 1.0, 10.0)

    inv = C.INVARIANTS
    same = {"inproc": er("inproc"), "lockstep": er("lockstep", rejected_messages=2,
                                                   rejected_by_reason={"stale_tick": 1, "flood": 1})}
    assert inv["lockstep_equals_inproc"](None, same).status == PASS
    assert inv["rejections_counted"](None, same).status == PASS
    other = {"inproc": er("inproc"), "lockstep": er("lockstep", trajectory_sha256="b", rejected_messages=3,
                                                    rejected_by_reason={"flood": 1})}
    assert inv["lockstep_equals_inproc"](None, other).status == FAIL
    assert inv["rejections_counted"](None, other) == C.Verdict(FAIL, "lockstep: rejected_messages 3 != sum by "
                                                                     "reason 1", ("lockstep",))
    alone = {"inproc": er("inproc")}
    assert inv["lockstep_equals_inproc"](None, alone).status == NA
    assert inv["rejections_counted"](None, alone).status == NA
    hung = EngineRun("inproc", Path("."), None, "no result within 10 s", True, 10.0, 10.0)
    assert inv["no_hang"](None, {"inproc": hung}).status == FAIL
    assert inv["no_exception"](None, {"inproc": hung}).status == NA
    assert inv["recording_agrees"](None, {"inproc": hung}).status == NA
    boom = EngineRun("inproc", Path("."), None, "ValueError: x", False, 1.0, 10.0)
    assert inv["no_exception"](None, {"inproc": boom}) == C.Verdict(FAIL, "inproc: ValueError: x", ("inproc",))


def test_an_inproc_run_past_its_bound_is_stopped(tmp_path, monkeypatch):
    monkeypatch.setattr(C, "hang_bound_s", lambda *a, **k: 0.3)
    m = {"seed": 1, "duration_s": 600.0, "swarm": {"n": 3, "capability": [1.0, 2.0, 3.0]}}
    runs = C.run_case(m, tmp_path, ("inproc",))
    assert runs["inproc"].timed_out and runs["inproc"].cpu_s < 3.0
    v = C.check_invariants(parse_scenario(m), runs)
    assert v["no_hang"].status == FAIL and v["no_exception"].status == NA


@pytest.mark.zenoh
def test_a_sampled_seed_on_lockstep_equals_inproc(tmp_path):
    m = dict(C.draw_scenario(14), duration_s=4.0)  # N = 2 with its faults
    m["faults"]["process"] = [f for f in m["faults"].get("process", []) if f["t_s"] < 4.0]
    runs = C.run_case(m, tmp_path, ("inproc", "lockstep"))
    v = C.check_invariants(parse_scenario(m), runs)
    assert {k: x.status for k, x in v.items()} == dict.fromkeys(C.INVARIANTS, PASS), v


# ----------------------------------------------------------------------------- a bounded chaos run

def _read(path: Path) -> list[dict]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_a_bounded_chaos_run_has_no_failures_and_resumes(tmp_path, capsys):
    out = tmp_path / "chaos"
    code = cli_main(["chaos", "--seeds", "20", "--seed-base", "1", "--jobs", "2", "--out", str(out),
                     "--lockstep-rate", "0", "--realtime-rate", "0", "--shrink-max", "0"])
    text = capsys.readouterr().out
    rows = _read(out / C.CSV_FILE)
    assert code == 0, text + "\n" + "\n".join(r["detail"] for r in rows if r["failed"])
    assert [int(r["seed"]) for r in rows] == list(range(1, 21))
    assert all(r[k] in (PASS, NA) for r in rows for k in C.INVARIANTS)
    assert all(r["no_exception"] == PASS and r["recording_agrees"] == PASS for r in rows)
    assert set(rows[0]) >= {"n", "kills", "dropout", "nav_drift", "current_field", "wall_s", *C.INVARIANTS}
    assert any(float(r["nav_drift"]) > 0 for r in rows) and any(r["current_field"] != "none" for r in rows)
    assert "no_violation" in text and "20 seeds (20 ran, 0 reused" in text
    assert len(list((out / C.SCENARIOS_DIR).glob("*.toml"))) == 20
    assert not list((out / C.RUNS_DIR).glob("*"))  # passing seeds keep no run directory
    doc = tmp_path / "doc.md"
    doc.write_text(f"# Chaos\n\n{C.REPORT_BEGIN}\nold\n{C.REPORT_END}\n\nafter\n", encoding="utf-8")
    code = cli_main(["chaos", "--seeds", "20", "--jobs", "1", "--out", str(out), "--lockstep-rate", "0",
                     "--realtime-rate", "0", "--report", str(doc)])
    assert code == 0 and "20 seeds (0 ran, 20 reused" in capsys.readouterr().out
    assert _read(out / C.CSV_FILE) == rows
    # the report replaces what stood between the markers, from the same rows
    text = doc.read_text(encoding="utf-8")
    assert text.startswith("# Chaos\n") and text.endswith("after\n") and "\nold\n" not in text
    assert "`auvswarm chaos --seeds 20 --lockstep-rate 0 --realtime-rate 0`" in text
    passed = sum(r["no_violation"] == PASS for r in rows)
    assert f"| `no_violation` | {passed} | 0 | {20 - passed} |" in text and "failed an invariant: 0." in text


def test_chaos_checks_its_arguments(tmp_path):
    with pytest.raises(ValueError, match=r"^lockstep_rate: expected a number in \[0, 1\], found 2$"):
        C.chaos(seeds=1, out_dir=tmp_path, lockstep_rate=2)
    with pytest.raises(ValueError, match=r"^seeds: expected an integer >= 1, found 0$"):
        C.chaos(seeds=0, out_dir=tmp_path)
    with pytest.raises(SystemExit) as exc:
        cli_main(["chaos", "--seeds", "1", "--out", str(tmp_path), "--realtime-rate", "1.5"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:  # refused before any seed runs
        cli_main(["chaos", "--seeds", "1", "--out", str(tmp_path / "c"), "--report", str(tmp_path / "no" / "f.md")])
    assert exc.value.code == 2 and not (tmp_path / "c").exists()


@pytest.mark.slow
@pytest.mark.timeout(3600)  # 330 s on 2 cores
@pytest.mark.skipif(not FULL, reason="300 seeds with lockstep and realtime samples: AUVSWARM_FULL=1")
def test_a_full_chaos_run_has_no_failures(tmp_path):
    res = C.chaos(seeds=300, seed_base=1000, out_dir=tmp_path, lockstep_rate=0.05, realtime_rate=0.05,
                  shrink_max=0, progress=False, log=lambda m: None)
    assert res.failures == 0, [r["detail"] for r in res.rows if r["failed"]]
    assert any("lockstep" in r["engines"] for r in res.rows)
