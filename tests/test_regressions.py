"""The chaos regressions (tests/regressions/*.toml, written by ``auvswarm chaos``'s shrinker,
docs/chaos.md "Regressions"): each file is replayed on the in-process engine and its invariant
checked. Its header says what it is: ``status = "fixed"``, a failure that was fixed, whose invariant
must hold now (and every other invariant with it); ``"open"``, a failure described but not fixed
(it must still fail, reported as an xfail, so that a fix is noticed); ``"bounded"``, a failure
outside a premise of the guarantee (``chaos.outside_bounds`` names it, the generator draws no such
scenario, docs/chaos.md "Failures and their bounds"): it must still fail, so the bound is needed; ``"planted"``, the shrinker's planted
case (the planted invariant still fails on it, and every real invariant holds). The planted case is
also shrunk and replayed here from scratch, so this module asserts something with no file at all."""

from __future__ import annotations

from pathlib import Path

import pytest

from world.tools import chaos as C
from world.truth.scenario import load_scenario, parse_scenario

HERE = Path(__file__).resolve().parent / "regressions"
FILES = sorted(HERE.glob("*.toml"))


def _replay(sc, path: Path, tmp_path: Path) -> dict:
    runs = C.run_case(_mapping(path), tmp_path / path.stem, ("inproc",))
    return C.check_invariants(sc, runs)


def _mapping(path: Path) -> dict:
    import tomllib

    return tomllib.loads(path.read_text(encoding="utf-8"))


def _params():
    out = []
    for path in FILES:
        invariant, status = C.parse_regression(path.read_text(encoding="utf-8"))
        out.append(pytest.param(path, invariant, status, id=path.stem))
    return out


@pytest.mark.parametrize(("path", "invariant", "status"), _params())
def test_regression_holds(path: Path, invariant: str, status: str, tmp_path):
    sc = load_scenario(path)
    assert status in ("fixed", "open", "bounded", "planted"), f"{path.name}: status {status!r}"
    assert sc == parse_scenario(_mapping(path))
    verdicts = _replay(sc, path, tmp_path)
    if status == "planted":
        assert C.PLANTED[invariant](sc).status == C.FAIL
        assert all(v.status != C.FAIL for v in verdicts.values()), verdicts
        return
    assert invariant in C.INVARIANTS, f"{path.name}: unknown invariant {invariant!r}"
    if status == "open":  # still failing, as described; once it holds, the file's status becomes fixed
        assert verdicts[invariant].status == C.FAIL, \
            f"{path.name}: {invariant} holds now ({verdicts[invariant]}): set its status to fixed"
        pytest.xfail(f"open: {invariant} still fails ({verdicts[invariant].detail[:120]})")
    if status == "bounded":  # outside a documented premise, and the premise is needed: it fails there
        assert C.outside_bounds(sc), f"{path.name}: within every generator bound, yet marked bounded"
        assert verdicts[invariant].status == C.FAIL, \
            f"{path.name}: {invariant} holds now ({verdicts[invariant]}): the bound may be relaxed"
        return
    assert verdicts[invariant].status == C.PASS, f"{path.name}: {invariant} {verdicts[invariant]}"
    assert all(v.status != C.FAIL for v in verdicts.values()), verdicts


def test_no_regression_is_open():
    """Every failure the search found is fixed or bounded (docs/chaos.md)."""
    assert [p.name for p in FILES if C.parse_regression(p.read_text(encoding="utf-8"))[1] == "open"] == []


def test_there_is_a_planted_regression():
    assert any(C.parse_regression(p.read_text(encoding="utf-8"))[1] == "planted" for p in FILES)


def test_the_planted_case_shrinks_and_replays(tmp_path):
    """Without any file: the planted failure shrunk from a drawn scenario, written as a regression
    file, loaded back and replayed (every real invariant holds on it, the planted one fails)."""
    seed = 570
    res = C.shrink(C.draw_scenario(seed), lambda m: C.planted_kill(parse_scenario(m)).status == C.FAIL, budget=200)
    path = tmp_path / "planted.toml"
    path.write_text(C.regression_text(res.mapping, "planted_kill", seed=seed, kept=res.kept, status="planted"),
                    encoding="utf-8")
    assert C.parse_regression(path.read_text(encoding="utf-8")) == ("planted_kill", "planted")
    sc = load_scenario(path)
    assert sc.swarm.n == 3 and [f.action for f in sc.faults.process] == ["kill"]
    assert C.planted_kill(sc).status == C.FAIL
    verdicts = _replay(sc, path, tmp_path)
    assert all(v.status != C.FAIL for v in verdicts.values()), verdicts
    assert verdicts["failsafe_only_on_faults"].status == C.PASS
