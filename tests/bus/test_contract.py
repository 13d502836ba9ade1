"""``bus/SCHEMA.md`` agrees with the code and the golden vectors."""

from __future__ import annotations

import pathlib
import re

import msgpack
import pytest

from bus import schema
from bus.keys import RunKeys
from bus.schema import MESSAGES, STRUCTS, TABLE_HEADER, SchemaError, decode, describe

DOC = (pathlib.Path(schema.__file__).with_name("SCHEMA.md")).read_text()
GOLDEN_DIR = pathlib.Path(__file__).with_name("golden")


def _split_row(line: str) -> tuple[str, ...]:
    cells = re.split(r"(?<!\\)\|", line.strip())[1:-1]
    return tuple(c.strip().replace("\\|", "|") for c in cells)


def doc_tables() -> dict[str, list[tuple[str, ...]]]:
    """Parse every ``<!-- fields:NAME -->`` table of SCHEMA.md into rows."""
    out = {}
    lines = DOC.splitlines()
    for i, line in enumerate(lines):
        m = re.fullmatch(r"<!-- fields:(\w+) -->", line.strip())
        if not m:
            continue
        header = _split_row(lines[i + 1])
        assert header == TABLE_HEADER, f"{m.group(1)}: header {header}"
        rows = []
        for row in lines[i + 3:]:
            if not row.startswith("|"):
                break
            rows.append(_split_row(row))
        out[m.group(1)] = rows
    return out


def test_document_has_a_table_for_every_struct():
    assert sorted(doc_tables()) == sorted(STRUCTS)


@pytest.mark.parametrize("name", sorted(STRUCTS))
def test_document_table_matches_code(name):
    assert doc_tables()[name] == describe()[name]


def test_document_message_type_table_matches_code():
    rows = re.findall(r"^\| `(\w+)` \| (\d+) \| `(\w+)` \| `([^`]+)` \|", DOC, re.M)
    assert [(t, int(v), c, k) for t, v, c, k in rows] == [
        (name, m.version, m.cls.__name__, m.key) for name, m in MESSAGES.items()]


def test_document_keys_match_bus_keys():
    k = RunKeys("RUN")
    expected = {k.obs(7), k.cmd(7), k.pkt(7), k.hello(7), k.bye(7), k.start, k.stop,
                k.config, k.alive(7), k.alive_world}
    documented = {m.replace("<run>", "RUN").replace("<id>", "7")
                  for m in re.findall(r"^\| `(auvswarm/v1/[^`]+)` \|", DOC, re.M)}
    assert documented == expected
    for m in MESSAGES.values():  # the message table's keys are bus.keys' keys
        assert m.key.replace("<run>", "RUN").replace("<id>", "7") in expected


def test_worked_example_hex_is_the_golden_packet():
    block = re.search(r"<!-- golden:packet -->\n```\n(.*?)```", DOC, re.S).group(1)
    assert bytes.fromhex(block) == (GOLDEN_DIR / "packet.msgpack").read_bytes()


def test_worked_example_annotation_covers_every_byte():
    block = re.search(r"Reading it:\n\n```\n(.*?)```", DOC, re.S).group(1)
    text = "".join(line.split("#")[0] for line in block.splitlines())
    assert bytes.fromhex(text) == (GOLDEN_DIR / "packet.msgpack").read_bytes()


def _doc_error_rows():
    section = DOC.split("## 4.")[1].split("## 5.")[0]
    return re.findall(r"^\| ([a-z -]+) \| `([^`]+)` \|$", section, re.M)


def _example_input(problem: str) -> bytes:
    obs = msgpack.unpackb((GOLDEN_DIR / "obs.msgpack").read_bytes())
    pk = lambda o: msgpack.packb(o, use_bin_type=True)  # noqa: E731
    if problem == "not msgpack":
        return b"\xc1"
    if problem == "truncated":
        return pk(obs)[:-1]
    if problem == "not a map":
        return pk([1, 2, 3])
    if problem == "unknown type":
        return pk({"type": "foo"})
    if problem == "version":
        return pk({**obs, "v": 2})
    if problem == "missing field":
        del obs["inbox"][1]["ts"]
    elif problem == "wrong type":
        obs["k"] = True
    elif problem == "non-finite":
        obs["pos"][0] = float("nan")
    elif problem == "out of range":
        obs["obst"][0]["r"] = -1.0
    elif problem == "oversize":
        return b"\x00" * 70000
    elif problem == "too many items":
        obs["inbox"] = obs["inbox"][:1] * 257
    else:
        raise KeyError(problem)
    return pk(obs)


def test_documented_error_texts_are_the_real_ones():
    rows = _doc_error_rows()
    assert len(rows) == 11
    for problem, text in rows:
        with pytest.raises(SchemaError) as info:
            decode(_example_input(problem))
        assert str(info.value) == text, problem


def test_documented_limits_are_the_code_limits():
    assert f"at most {schema.MAX_MESSAGE_BYTES} bytes" in DOC
    assert f"at most {schema.MAX_TREE_DEPTH} levels deep with at most {schema.MAX_TREE_NODES} values" in DOC
    assert schema.RUN_ID_PATTERN in DOC


def test_update_doc_is_a_fixed_point_of_the_committed_document():
    assert schema.update_doc(DOC) == DOC
