"""bench/results.py, the command that writes docs/results.md: its quick mode runs real sweeps
(in-process runs of 20 s) and writes a page whose tables hold what the runs' summaries say."""

from __future__ import annotations

import csv
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench import results  # noqa: E402

FULL = os.environ.get("AUVSWARM_FULL") == "1"


def test_every_section_has_studies_with_unique_names_and_known_columns():
    names = [st.name for s in results.SECTIONS for st in s.studies]
    assert len(names) == len(set(names))
    for s in results.SECTIONS:
        assert s.studies and s.title and s.intro
        assert all(c in results.COLUMNS for c in s.columns)


def test_the_page_holds_each_section_or_names_it_as_not_run():
    """docs/results.md is the command's output: its sections are the declared ones, in their
    order, and every declared section is either on the page or named as not run yet."""
    page = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert page.startswith("# Results")
    titles = [line[3:] for line in page.splitlines() if line.startswith("## ")]
    declared = [s.title for s in results.SECTIONS]
    assert titles == [t for t in declared if t in titles], titles
    for s in results.SECTIONS:
        assert s.title in titles or f"- {s.title}: `python -m bench.results --only {s.key}`" in page, s.key


@pytest.mark.parametrize("only", ["table2,exp1", "montecarlo"] + (["defaults,faults,range,process,larger"] if FULL else []))
def test_quick_mode_runs_the_sweeps_and_writes_their_figures(tmp_path, only):
    doc = tmp_path / "results.md"
    assert results.main(["--quick", "--only", only, "--out", str(tmp_path / "out"), "--doc", str(doc),
                         "--jobs", "2"]) == 0
    page = doc.read_text(encoding="utf-8")
    for key in only.split(","):
        section = next(s for s in results.SECTIONS if s.key == key)
        assert f"## {section.title}" in page
        for st in section.studies:
            rows = list(csv.DictReader((tmp_path / "out" / key / st.name / "sweep.csv").open()))
            assert rows and all(r["status"] in ("ran", "reused") for r in rows)
            assert all(float(r["duration_s"]) == pytest.approx(results.QUICK_DURATION_S) for r in rows)
            assert f"--out runs/results/{key}/{st.name}" in page
    if "table2" in only:  # the table holds the runs' own figures
        rows = list(csv.DictReader((tmp_path / "out" / "table2" / "table2-defaults" / "sweep.csv").open()))
        assert f"| | **defaults** | {results._num(float(rows[0]['ccost']), 2)} |" in page
        for fig in ("table2-fig10_trajectories_comparison.png", "table2-fig11_ratios_comparison.png"):
            assert (tmp_path / "out" / "figures" / fig).stat().st_size > 10_000 and f"(out/figures/{fig})" in page
    # a second call reuses every run (resumable) and writes the same page
    again = tmp_path / "again.md"
    assert results.main(["--quick", "--only", only, "--out", str(tmp_path / "out"), "--doc", str(again)]) == 0
    assert again.read_text(encoding="utf-8") == page


def test_an_unknown_section_is_one_line_and_exit_code_2(capsys):
    assert results.main(["--quick", "--only", "tabel2"]) == 2
    err = capsys.readouterr().err
    assert "--only: expected one of table2" in err and "found 'tabel2'" in err


def test_only_sections_the_command_wrote_are_kept_by_a_partial_run():
    title = results.SECTIONS[3].title
    hand = f"# Results\n\n## {title}\n\n| a hand-written table |\n"
    assert results._split(hand) == {}
    made = f"# Results\n\n## {title}\n{results.MARK.format(key=results.SECTIONS[3].key)}\n\n| made |\n"
    assert list(results._split(made)) == [title]
