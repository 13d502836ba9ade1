"""Errors of the ``faults`` package."""

from __future__ import annotations


class FaultConfigError(ValueError):
    """A fault configuration value is invalid (a ``ValueError``, so callers that catch
    those keep working). ``str(err)`` is ``"<path>: expected <expected>, found <found!r>"``,
    e.g. ``"faults.process[2].agent: expected an agent index in [0, 4], found 7"``, with
    the path as the scenario file spells it; the parts are kept as attributes."""

    def __init__(self, path: str, expected: str, found: object) -> None:
        self.path = path
        self.expected = expected
        self.found = found
        super().__init__(f"{path}: expected {expected}, found {found!r}")
