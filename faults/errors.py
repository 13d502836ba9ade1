"""Errors of the ``faults`` package.

One error type for configuration problems, subclassing ``ValueError`` so callers that
already catch ``ValueError`` keep working. Messages name the field path (as the scenario
file spells it), what was expected and what was found.
"""

from __future__ import annotations


class FaultConfigError(ValueError):
    """A fault configuration value is invalid.

    ``str(err)`` is ``"<path>: expected <expected>, found <found!r>"``, for example
    ``"faults.process[2].agent: expected an agent index in [0, 4], found 7"``.
    The parts are kept as attributes for programmatic use.
    """

    def __init__(self, path: str, expected: str, found: object) -> None:
        self.path = path
        self.expected = expected
        self.found = found
        super().__init__(f"{path}: expected {expected}, found {found!r}")
