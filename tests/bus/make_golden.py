"""Write ``tests/bus/golden/<type>.json`` (the wire bytes as hex, the value as JSON) from ``golden_values``.

Run only for a deliberate schema change: ``python -m tests.bus.make_golden``.
"""

from __future__ import annotations

import json

from bus.schema import MESSAGES, encode
from tests.bus.golden_values import GOLDEN, GOLDEN_DIR, GOLDEN_EXTRA, to_plain


def schema_name(value) -> str:
    return next(name for name, m in MESSAGES.items() if m.cls is type(value))


def main() -> None:
    GOLDEN_DIR.mkdir(exist_ok=True)
    for name, value in {**GOLDEN, **GOLDEN_EXTRA}.items():
        data = encode(value)
        doc = {"type": schema_name(value), "class": type(value).__name__, "hex": data.hex(),
               "value": to_plain(value)}
        (GOLDEN_DIR / f"{name}.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        print(f"{name}: {len(data)} bytes")


if __name__ == "__main__":
    main()
