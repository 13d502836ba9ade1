"""Presets: a named set of scenario values under the file's own (top-level ``preset``).

``"defaults"`` is the scenario as declared, the best configuration measured (docs/design.md,
"The defaults"). ``"paper"`` gives the paper's laws exactly: the radial reading of Eq. 33 with
the paper's gains, the nominal PD law of Eq. 38 as printed, a collision row's demand clipped at
the box's corner, the paper's agent (the last packet trusted as current, extrapolated at most
``predict_horizon_s``), no relayed state and no connectivity rows. A key the file or ``--set``
gives wins over the preset's value.
"""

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
