"""The generated parts of ``bus/SCHEMA.md``: the message-type table (``bus.messages.MESSAGES``)
under ``<!-- messages:types -->``, the field table of every struct (``bus.fields.STRUCTS``)
under its ``<!-- fields:NAME -->`` marker and the inbox record's words (``bus.inbox.PACKET_RECORD``)
under ``<!-- layout:inbox -->``; ``python -m bus.schemadoc --update bus/SCHEMA.md`` rewrites them
(tests/bus/test_contract.py holds the document to the code)."""

from __future__ import annotations

import dataclasses
import math
import re
import sys

from bus.fields import STRUCTS, Field
from bus.inbox import PACKET_RECORD
from bus.messages import MESSAGES

TABLE_HEADER = ("key", "field", "msgpack type", "unit", "range", "required", "default", "meaning")


def _default_text(f: Field) -> str:
    d = None if f.required else f.default()
    if f.required or dataclasses.is_dataclass(d):
        return "-" if f.required else "all defaults"
    if d is None or d == () or type(d) is bool:
        return {None: "nil", (): "[]", True: "true", False: "false"}[d]
    if d == math.inf:
        return "+inf"
    return f'"{d}"' if type(d) is str else repr(d)


def describe() -> dict[str, list[tuple[str, ...]]]:
    """The field tables: struct name -> rows of ``TABLE_HEADER`` strings (the source of the
    tables in ``bus/SCHEMA.md``)."""
    return {s.name: [(f.key, f.attr, f.msgpack_type(), f.unit or "-", f.range_text(), "yes" if f.required else "no",
                      _default_text(f), f.doc) for f in s.fields] for s in STRUCTS.values()}


def markdown_tables() -> dict[str, str]:
    """Markdown text of each field table, as it appears in ``bus/SCHEMA.md``."""
    out = {}
    for name, rows in describe().items():
        lines = ["| " + " | ".join(TABLE_HEADER) + " |", "|" + "|".join("---" for _ in TABLE_HEADER) + "|"]
        lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
        out[name] = "\n".join(lines)
    return out


def message_types_table() -> str:
    """Markdown text of the message-type table of ``bus/SCHEMA.md`` §6, one row per ``MESSAGES`` entry."""
    lines = ["| type | v | Python class | key | purpose |", "|---|---|---|---|---|"]
    lines += [f"| `{name}` | {m.version} | `{m.cls.__name__}` | `{m.key}` | {m.doc} |"
              for name, m in MESSAGES.items()]
    return "\n".join(lines)


def update_doc(text: str) -> str:
    """``text`` (``bus/SCHEMA.md``) with every table under a ``<!-- fields:NAME -->`` marker
    replaced by the current ``markdown_tables()[NAME]``, and the record's under
    ``<!-- layout:inbox -->`` by ``PACKET_RECORD.markdown()`` and the one under
    ``<!-- messages:types -->`` by ``message_types_table()``."""
    tables = {"fields": markdown_tables(), "layout": {"inbox": PACKET_RECORD.markdown()},
              "messages": {"types": message_types_table()}}
    out, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        out.append(lines[i])
        m = re.fullmatch(r"<!-- (fields|layout|messages):(\w+) -->", lines[i].strip())
        i += 1
        if m:
            out.extend(tables[m.group(1)][m.group(2)].splitlines())
            while i < len(lines) and lines[i].startswith("|"):
                i += 1
    return "\n".join(out) + "\n"


if __name__ == "__main__":  # python -m bus.schemadoc [--update bus/SCHEMA.md]
    if sys.argv[1:2] == ["--update"]:
        with open(sys.argv[2], "r+", encoding="utf-8") as fh:
            doc = update_doc(fh.read())
            fh.seek(0), fh.truncate(), fh.write(doc)
    else:
        for _name, _table in markdown_tables().items():
            print(f"<!-- fields:{_name} -->\n{_table}\n")
