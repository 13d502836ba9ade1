"""The documentation stays true: the generated references are current and complete, every
relative link and anchor resolves, no page names a commit, the README stays short.

The references (docs/scenarios.md, docs/cli.md) are written by docs/generate.py. The keys
and flags they must hold are derived here independently of its walk: the scenario keys
from the loader itself (the keys it accepts, as its "unknown key" error lists them, and a
scenario TOML with every key set), the flags from the parser's own help text.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]
BOGUS = "zzqxjv"  # a key no scenario table has, and close to none (no "did you mean")


def _generator():
    spec = importlib.util.spec_from_file_location("docs_generate", ROOT / "docs" / "generate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rel(p: Path) -> str:
    return p.relative_to(ROOT).as_posix()


# --------------------------------------------------------------------------- markdown helpers

_FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)


def _fenced_blocks(text: str) -> list[str]:
    return [m.group(0) for m in _FENCE.finditer(text)]


def _prose(text: str) -> str:
    """The text without fenced code blocks and inline code spans."""
    text = _FENCE.sub("", text)
    return re.sub(r"`+[^`\n]*`+", "", text)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: markup dropped, lowercase, punctuation but '-' and '_'
    dropped, spaces to '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link: its text
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    text = "".join(c for c in text if c.isalnum() or c in " -_")
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = _FENCE.sub("", path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for m in re.finditer(r"^#{1,6}\s+(.+?)\s*#*\s*$", text, re.M):
        slug = _slug(m.group(1))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    for m in re.finditer(r'<a\s+(?:name|id)="([^"]+)"', text):
        out.add(m.group(1))
    return out


_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def links(path: Path) -> list[str]:
    return [m.group(1) for m in _LINK.finditer(_prose(path.read_text(encoding="utf-8")))]


# --------------------------------------------------------------------------- scenarios


def _loader_error(mapping: dict) -> str:
    from world.truth.scenario import parse_scenario

    try:
        parse_scenario(mapping)
    except Exception as exc:  # noqa: BLE001 - the message is what is tested
        return str(exc)
    return ""


def _nest(path: tuple, leaf) -> dict:
    """{path[0]: {path[1]: ... leaf}}; an int in the path is an array of tables' index 0."""
    value = leaf
    for part in reversed(path):
        value = [value] if isinstance(part, int) else {part: value}
    return value


def _name(path: tuple) -> str:
    out = ""
    for part in path:
        out += "[0]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def loader_keys(path: tuple = ()) -> list[str]:
    """Every key path the scenario loader accepts below ``path``, from its own errors: a bogus
    key in a table is refused with the list of the keys it takes; a key that takes a table
    (or an array of tables) refuses a bogus key inside it the same way."""
    msg = _loader_error(_nest(path, {BOGUS: 1}))
    where = _name(path + (BOGUS,))
    m = re.fullmatch(rf"{re.escape(where)}: unknown key, expected one of: (.+)", msg)
    assert m, f"the loader's answer to an unknown key {where!r}: {msg!r}"
    out = []
    for key in m.group(1).split(", "):
        sub = path + (key,)
        probe = _loader_error(_nest(sub, {BOGUS: 1}))
        if probe.startswith(f"{_name(sub + (BOGUS,))}: unknown key"):
            out += loader_keys(sub)
            continue
        probe = _loader_error(_nest(sub + (0,), {BOGUS: 1}))
        if probe.startswith(f"{_name(sub + (0, BOGUS))}: unknown key"):
            out += loader_keys(sub + (0,))
            continue
        out.append(_name(sub).replace("[0]", "[]"))
    return out


def _generated(text: str) -> str:
    """The generated region of a page (between docs/generate.py's markers)."""
    start = text.index("<!-- BEGIN GENERATED")
    return text[start: text.index("<!-- END GENERATED -->", start)]


def _page_keys(text: str) -> set[str]:
    return set(re.findall(r"^\| `([^`]+)` \|", _generated(text), re.M))


def test_every_key_the_loader_accepts_is_in_the_scenario_reference():
    keys = loader_keys()
    assert len(keys) > 50 and "faults.channel.dropout" in keys and "obstacles[].radius_m" in keys
    documented = _page_keys((ROOT / "docs" / "scenarios.md").read_text(encoding="utf-8"))
    missing = [k for k in keys if k not in documented]
    assert not missing, f"docs/scenarios.md lacks {missing}: run python docs/generate.py"
    extra = sorted(documented - set(keys))
    assert not extra, f"docs/scenarios.md documents keys the loader refuses: {extra}"


# an entry of all defaults is refused by a cross-field rule in these arrays of tables
ENTRY_WHERE_DEFAULTS_FAIL = {"faults.channel.partitions": {"t_start_s": 0.0, "t_end_s": 1.0}}


def test_a_scenario_with_every_key_set_loads_and_each_key_is_documented(tmp_path):
    """The default scenario with one entry in every array of tables, written out as TOML with
    every key that has a value and loaded back: each key in it is in the reference, and the
    keys left out are exactly those unset by default."""
    from world.truth.scenario import dumps_toml, load_scenario, parse_scenario, scenario_to_dict

    keys = loader_keys()
    arrays = sorted({k.split("[]")[0] for k in keys if "[]" in k}, key=len)
    mapping: dict = {}
    for arr in arrays:  # an outer array first, so an inner one finds its element
        parts = arr.split(".")
        node = mapping
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if isinstance(node, list):
                node = node[0]
        node[parts[-1]] = [dict(ENTRY_WHERE_DEFAULTS_FAIL.get(arr, {}))]
    full = scenario_to_dict(parse_scenario(mapping))
    path = tmp_path / "every_key.toml"
    path.write_text(dumps_toml(full), encoding="utf-8")
    load_scenario(path)

    def leaves(value, prefix=""):
        if isinstance(value, dict):
            for k, v in value.items():
                yield from leaves(v, f"{prefix}.{k}" if prefix else k)
        elif isinstance(value, list) and value and all(isinstance(x, dict) for x in value):
            yield from leaves(value[0], f"{prefix}[]")
        else:
            yield prefix

    written = set(leaves(full))
    documented = _page_keys((ROOT / "docs" / "scenarios.md").read_text(encoding="utf-8"))
    assert written <= documented, f"not in docs/scenarios.md: {sorted(written - documented)}"
    text = (ROOT / "docs" / "scenarios.md").read_text(encoding="utf-8")
    for key in sorted(set(keys) - written):
        row = re.search(rf"^\| `{re.escape(key)}` \|.*$", text, re.M).group(0)
        assert "`unset`" in row, f"{key}: not written by the every-key scenario, yet documented with a default: {row}"


# --------------------------------------------------------------------------- the CLI


def _help(parser, argv: list[str]) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        parser.parse_args(argv)
    return out.getvalue()


def _section(text: str, heading: str) -> str:
    start = text.index(heading)
    nxt = text.find("\n### ", start + len(heading))
    return text[start: nxt if nxt >= 0 else len(text)]


def test_every_flag_of_every_subcommand_is_in_the_cli_reference(monkeypatch):
    from world.tools.cli import build_parser

    monkeypatch.setenv("COLUMNS", "200")
    parser = build_parser()
    top = _help(parser, ["--help"])
    commands = re.findall(r"^ {4}(\w+)\s{2,}\S", top, re.M)
    assert {"run", "sweep", "agent", "table2"} <= set(commands), top
    page = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    for name in commands:
        section = _section(_generated(page), f"### `auvswarm {name}`")
        flags = set()
        for line in _help(parser, [name, "--help"]).splitlines():  # an option's line: "  -x, --flag VALUE  help"
            m = re.match(r"^ {2}(-\S.*?)(?: {2,}|$)", line)
            if m:
                flags |= set(re.findall(r"(?<![\w-])(--?[A-Za-z][\w-]*)", m.group(1)))
        flags -= {"-h", "--help"}
        assert flags, name
        for flag in sorted(flags):
            assert re.search(rf"`[^`\n]*(?<![\w-]){re.escape(flag)}(?![\w-])[^`\n]*`", section), \
                f"docs/cli.md, auvswarm {name}: {flag} is missing; run python docs/generate.py"


# --------------------------------------------------------------------------- generated pages


@pytest.mark.parametrize("page", ["docs/scenarios.md", "docs/cli.md"])
def test_generated_page_is_current(page):
    gen = _generator()
    text = (ROOT / page).read_text(encoding="utf-8")
    assert gen.render(page, text) == text, f"{page} is stale: run python docs/generate.py"


def test_generate_check_exits_1_naming_a_stale_page(tmp_path):
    import os
    import shutil

    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    ok = subprocess.run([sys.executable, str(ROOT / "docs" / "generate.py"), "--check"],
                        capture_output=True, text=True, cwd=ROOT, env=env)
    assert ok.returncode == 0, ok.stderr
    (tmp_path / "docs").mkdir()
    shutil.copy(ROOT / "docs" / "generate.py", tmp_path / "docs" / "generate.py")
    shutil.copy(ROOT / "docs" / "scenarios.md", tmp_path / "docs" / "scenarios.md")
    text = (ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    (tmp_path / "docs" / "cli.md").write_text(text.replace("| `--seed` |", "| `--seeed` |", 1), encoding="utf-8")
    stale = subprocess.run([sys.executable, str(tmp_path / "docs" / "generate.py"), "--check"],
                           capture_output=True, text=True, cwd=tmp_path, env=env)
    assert stale.returncode == 1 and "docs/cli.md" in stale.stderr and "scenarios" not in stale.stderr, stale
    assert (tmp_path / "docs" / "cli.md").read_text(encoding="utf-8") != text  # --check writes nothing


# --------------------------------------------------------------------------- links


@pytest.mark.parametrize("page", PAGES, ids=_rel)
def test_relative_links_and_anchors_resolve(page):
    bad = []
    for target in links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (page.parent / file_part).resolve() if file_part else page
        if not dest.exists():
            bad.append(f"{target}: no such file")
            continue
        if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {_rel(dest)}")
    assert not bad, f"{_rel(page)}: " + "; ".join(bad)


def test_slug_rules():
    assert _slug("Experiment 3 (Table 2) from the paper's start") == "experiment-3-table-2-from-the-papers-start"
    assert _slug("`auvswarm run`") == "auvswarm-run"
    assert _slug("[[faults.channel.partitions]]") == "faultschannelpartitions"
    assert _slug("Scaling: N = 5 ... 100 agent_processes") == "scaling-n--5--100-agent_processes"


# --------------------------------------------------------------------------- no commit ids

_HEX_WORD = re.compile(r"(?<![0-9A-Za-z_])[0-9a-f]{7,40}(?![0-9A-Za-z_])")
_HEX_DUMP_LINE = re.compile(r"^\s*(#.*)?$|^\s*[0-9a-f]{2,}(\s+[0-9a-f]{2,})*\s*(#.*)?$")


def commit_ids(text: str) -> list[str]:
    """Words of 7-40 lowercase hex digits with at least one digit and one letter a-f. The
    annotated hex dumps of byte examples (fenced blocks of hex words and # comments only)
    are bytes, not commits."""
    for block in _fenced_blocks(text):
        body = block.split("\n")[1:-1]
        if body and all(_HEX_DUMP_LINE.match(line) for line in body):
            text = text.replace(block, "")
    return [w for w in _HEX_WORD.findall(text) if re.search(r"[0-9]", w) and re.search(r"[a-f]", w)]


def test_commit_id_rule():
    assert commit_ids("measured against 2c9ec1f and 6861bae") == ["2c9ec1f", "6861bae"]
    assert commit_ids("a decade of facade, 1500000 ticks, 1e-10, sha256 " + "ab12" * 16) == []
    assert commit_ids("```\na4 74797065  a6 7061636b6574   # \"type\"\n```\n") == []


@pytest.mark.parametrize("page", [
    *PAGES,
    ROOT / "bus" / "SCHEMA.md",
], ids=_rel)
def test_no_commit_ids(page):
    found = commit_ids(page.read_text(encoding="utf-8"))
    assert not found, f"{_rel(page)} names commits {found}: say what the code does now, not against which commit"


# --------------------------------------------------------------------------- the README


def test_readme_is_at_most_400_lines():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= 400, f"README.md has {n} lines; the depth belongs in docs/"


def test_readme_keeps_the_ci_test_command():
    """.ci/run runs the README's test command: the README must still give it."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert "python3 -m pytest -q" in ci
    assert "python3 -m pytest -q" in README.read_text(encoding="utf-8")
    assert "python3 -m pip install -e '.[test]'" in README.read_text(encoding="utf-8")


@pytest.mark.parametrize("section", ["current", "navigation"])
def test_every_sea_key_is_documented_in_sea_md(section):
    """docs/sea.md's key tables name every field of [current] and [navigation] with its default."""
    import dataclasses

    from bus.declare import num
    from faults.current import CurrentParams
    from faults.navigation import NavigationParams

    def spelt(v):  # as the page spells a default
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return f'"{v}"'
        if isinstance(v, tuple):
            return "[" + ", ".join(num(x) for x in v) + "]"
        return num(v)

    text = (ROOT / "docs" / "sea.md").read_text(encoding="utf-8")
    for f in dataclasses.fields({"current": CurrentParams, "navigation": NavigationParams}[section]):
        assert f"| `{f.name}` | `{spelt(f.default)}` |" in text, f"{section}.{f.name}"
