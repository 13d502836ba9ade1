"""Test helpers: read and rewrite the columnar ``obs.inbox`` of a plain msgpack map
(bus/SCHEMA.md, "The inbox") with ``struct``, to build the wire form's bad cases.

A column is a bin of little-endian int64 (int fields) or float64 (float fields; a vec2
field holds x then y per row). These helpers know the layout from the document's rules and
the field kinds of ``bus.schema.STRUCTS``, not from the codec's code.
"""

from __future__ import annotations

import pathlib
import re
import struct

from bus.schema import STRUCTS

SCHEMA_MD = pathlib.Path(__file__).resolve().parents[2] / "bus" / "SCHEMA.md"

#: struct code of each column of a packet (and of a relayed state): int64 or float64
CODE = {f.key: "q" if f.kind == "int" else "d" for f in STRUCTS["packet"].fields if f.kind != "list"}
CODE["of"] = "q"
VEC2 = {f.key for f in STRUCTS["packet"].fields if f.kind == "vec2"}


def values(cols: dict, key: str) -> list:
    """The values of column ``key`` of columns map ``cols``, flat (a vec2 column: x0, y0, x1, ...)."""
    data = cols[key]
    return list(struct.unpack(f"<{len(data) // 8}{CODE[key]}", data))


def pack_values(key: str, vals: list, code: str | None = None) -> bytes:
    return struct.pack(f"<{len(vals)}{code or CODE[key]}", *vals)


def set_value(cols: dict, key: str, row: int, value, axis: int | None = None) -> dict:
    """Column ``key``'s value of row ``row`` (a vec2 column: component ``axis``) set to ``value``,
    in place; returns ``cols``."""
    vals = values(cols, key)
    vals[2 * row + axis if key in VEC2 else row] = value
    cols[key] = pack_values(key, vals)
    return cols


def rows(cols: dict) -> list[dict]:
    """The rows of columns map ``cols`` as dicts of their keys (vec2 values as [x, y]), without ``rl``."""
    n = cols["n"]
    out = [{} for _ in range(n)]
    for key in CODE:
        if key not in cols or key == "of":
            continue
        vals = values(cols, key)
        for i in range(n):
            out[i][key] = vals[2 * i:2 * i + 2] if key in VEC2 else vals[i]
    return out


def replicate(cols: dict, n: int) -> dict:
    """Columns map ``cols`` (without ``rl``) with its row 0 repeated to ``n`` rows."""
    out = {"n": n}
    for key in CODE:
        if key in cols and key != "of":
            width = 16 if key in VEC2 else 8
            out[key] = cols[key][:width] * n
    return out


def render(cols: dict, indent: str = "") -> str:
    """Columns map ``cols`` as msgpack-JSON text, a bin shown as ``bin int64 [...]`` or
    ``bin float64 [...]`` (its values; vec2 columns x then y per row): the rendering of
    bus/SCHEMA.md's example of the relay columns."""
    lines = ["{"]
    for key, x in cols.items():
        if type(x) is bytes:
            text = f"bin {'int64' if CODE.get(key) == 'q' else 'float64'} {values(cols, key)}"
        elif type(x) is dict:
            text = render(x, indent + "  ")
        else:
            text = repr(x)
        lines.append(f'{indent}  "{key}": {text},')
    lines[-1] = lines[-1].rstrip(",")
    return "\n".join(lines + [indent + "}"])


def doc_decoder(doc: str | None = None) -> dict:
    """The namespace of bus/SCHEMA.md's plain-msgpack inbox decoder (the Python block after
    ``<!-- decoder:inbox -->``; ``doc``: the document's text, default the file), executed on
    its own: the third party's decoder, as documented (``inbox_packets(obs_map)``)."""
    doc = SCHEMA_MD.read_text() if doc is None else doc
    block = re.search(r"<!-- decoder:inbox -->\n```python\n(.*?)```", doc, re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "bus/SCHEMA.md (decoder:inbox)", "exec"), namespace)
    return namespace
