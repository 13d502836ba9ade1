"""Error classes of the ``agent`` package.

Every class subclasses a builtin so callers can catch the builtin; messages name the
argument, the expected value and the value found ("<arg>: expected X, found Y").
"""

from __future__ import annotations


class CoverageError(ValueError):
    """Bad input to ``agent.coverage`` (shape, NaN/inf, radius, domain, mode, coincident agents)."""


class SafetyError(ValueError):
    """Bad input to the safety layer (``agent.safety.SafetyFilter``, the row functions of ``agent.cbf``)."""
