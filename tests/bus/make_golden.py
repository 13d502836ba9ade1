"""Write ``tests/bus/golden/<type>.msgpack`` and ``<type>.json`` from ``golden_values``.

Run only for a deliberate schema change: ``python -m tests.bus.make_golden``.
"""

from __future__ import annotations

import json
import pathlib

from bus.schema import MESSAGES, encode
from tests.bus.golden_values import GOLDEN, GOLDEN_EXTRA, to_plain

GOLDEN_DIR = pathlib.Path(__file__).with_name("golden")


def schema_name(value) -> str:
    return next(name for name, m in MESSAGES.items() if m.cls is type(value))


def main() -> None:
    GOLDEN_DIR.mkdir(exist_ok=True)
    for name, value in {**GOLDEN, **GOLDEN_EXTRA}.items():
        data = encode(value)
        (GOLDEN_DIR / f"{name}.msgpack").write_bytes(data)
        doc = {"type": schema_name(value), "class": type(value).__name__, "hex": data.hex(),
               "value": to_plain(value)}
        (GOLDEN_DIR / f"{name}.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        print(f"{name}: {len(data)} bytes")


if __name__ == "__main__":
    main()
