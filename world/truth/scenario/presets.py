"""Presets: a named set of scenario values under the file's own (top-level ``preset``; a key the
file or ``--set`` gives wins). ``"defaults"``: the scenario as declared, the best configuration
measured (docs/design.md, "The defaults"); ``"paper"``: the paper's laws exactly
(``agent.params.PAPER_LAWS``, the ``preset`` key of docs/scenarios.md)."""

from __future__ import annotations

from agent.params import PAPER_LAWS

PRESETS: dict[str, dict] = {"defaults": {}, "paper": PAPER_LAWS}


def with_preset(mapping: dict, name: str) -> dict:
    """``mapping`` over the values of preset ``name`` (a table in both: merged key by key)."""
    def merge(base: dict, top: dict) -> dict:
        out = dict(base)
        for k, v in top.items():
            out[k] = merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
        return out

    return merge(PRESETS[name], mapping)
