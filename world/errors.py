"""Errors of the ``world`` package; every message names the key path, the expected and the
found value (``faults.channel.dropout: expected a number in [0, 1], found 1.5``)."""

from __future__ import annotations


class ScenarioError(ValueError):
    """An invalid scenario or ``--set`` override; ``key`` (dotted path or ``None``) and
    ``source`` (file name, kept out of the message so messages are stable)."""

    def __init__(self, message: str, *, key: str | None = None, source: str | None = None):
        super().__init__(message)
        self.key = key
        self.source = source


class RecordingError(RuntimeError):
    """A run directory that cannot be written or read (e.g. a recording that already
    exists, or a file that is not an auvswarm recording)."""


class EngineError(RuntimeError):
    """A Zenoh run that cannot proceed (agents missing at startup, a dead process, a bad
    endpoint), or a sweep whose Dask cluster cannot be reached; the message says what was
    expected and what was found."""
