"""Scheduled process faults: kill, freeze, thaw, restart (filled in by the faults issue)."""

from __future__ import annotations

from dataclasses import dataclass, field

PROCESS_ACTIONS = ("kill", "freeze", "thaw", "restart")


@dataclass(frozen=True, slots=True)
class ProcessFault:
    """At simulated time ``t_s`` apply ``action`` to agent ``agent``."""

    t_s: float = field(default=0.0, metadata={"doc": "when", "unit": "s", "min": 0.0})
    agent: int = field(default=0, metadata={"doc": "agent index", "min": 0})
    action: str = field(default="kill", metadata={"doc": "what", "choices": PROCESS_ACTIONS})
