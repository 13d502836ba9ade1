"""Command-line parsing shared by the entry points (``python -m agent``, ``auvswarm``, ``python -m
world``): bad input is one line and exit code 2 (docs/cli.md). And ``die_with_parent``, the
``--parent`` option's kernel side.

``ArgParser`` is ``argparse.ArgumentParser`` with that ``error``; its subparsers inherit it.
The value types (``integer``, ``number``, ``checked``) word their failures
``expected X, found Y`` (argparse keeps an ``ArgumentTypeError``'s text and prefixes the
argument's name).
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import math
import os
import re
import signal
import sys
from collections.abc import Callable
from typing import Any, NoReturn

__all__ = ["ArgParser", "integer", "number", "checked", "die_with_parent", "EXIT_USAGE"]

EXIT_USAGE = 2  # bad input: the command cannot start as given

_CHOICE = re.compile(r"^argument (?P<arg>.+?): invalid choice: (?P<found>.+?) \(choose from (?P<choices>.+)\)$")
_REQUIRED = re.compile(r"^the following arguments are required: (?P<args>.+)$")
_UNKNOWN = re.compile(r"^unrecognized arguments: (?P<args>.+)$")
_BAD_TYPE = re.compile(r"^argument (?P<arg>.+?): invalid (?P<type>\w+) value: (?P<found>.+)$")
_NOUN = {"int": "an integer", "float": "a number"}
_ONE = re.compile(r"^argument (?P<arg>.+?): expected (?P<what>one argument|at least one argument)$")


def _reword(message: str, prog: str) -> str:
    """argparse's own messages in the ``<field>: expected X, found Y`` form."""
    if m := _CHOICE.match(message):
        choices = [c.strip().strip("'") for c in m["choices"].split(",")]
        found = m["found"].strip("'")
        close = difflib.get_close_matches(found, choices, n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        return f"{m['arg']}: expected one of {', '.join(choices)}, found {found!r}{hint}"
    if m := _REQUIRED.match(message):
        return f"{m['args']}: expected a value (required), found nothing"
    if m := _UNKNOWN.match(message):
        return f"{m['args']}: expected an argument of {prog} (see {prog} --help), found an unknown one"
    if m := _BAD_TYPE.match(message):
        return f"{m['arg']}: expected {_NOUN.get(m['type'], m['type'])}, found {m['found']}"
    if m := _ONE.match(message):
        return f"{m['arg']}: expected a value, found nothing"
    return message.removeprefix("argument ")


class ArgParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr and exit code 2."""

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: {_reword(message, self.prog)}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _typed(name: str, convert: Callable, want: str, ok: Callable, shown: Callable) -> Callable[[str], Any]:
    """An argparse type named ``name``: ``convert(text)`` where that works and is ``ok``, else
    ``expected <want>, found <the text quoted, or shown(value, text)>``."""

    def parse(text: str):
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {want}, found {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {want}, found {shown(v, text)}")
        return v

    parse.__name__ = name
    return parse


def integer(lo: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer (>= ``lo``)."""
    return _typed("integer", int, "an integer" if lo is None else f"an integer >= {lo}",
                  lambda v: lo is None or v >= lo, lambda v, text: v)


def number(lo: float | None = None, *, exclusive: bool = True) -> Callable[[str], float]:
    """An argparse type: a finite number (> ``lo``, or >= with ``exclusive=False``)."""
    return _typed("number", float, "a finite number" + ("" if lo is None else f" {'>' if exclusive else '>='} {lo:g}"),
                  lambda v: math.isfinite(v) and not (lo is not None and (v < lo or (exclusive and v == lo))),
                  lambda v, text: text)


def checked(check: Callable[[str], str]) -> Callable[[str], str]:
    """An argparse type from a validator that raises ``ValueError`` worded ``<what>: expected
    X, found Y`` (``bus.keys.check_endpoint``, ``check_run_id``): its ``expected ...`` part."""

    def parse(text: str) -> str:
        try:
            return check(text)
        except ValueError as exc:
            msg = str(exc)
            raise argparse.ArgumentTypeError(msg[msg.find("expected"):] if "expected" in msg else msg) from None

    parse.__name__ = getattr(check, "__name__", "value")
    return parse


PR_SET_PDEATHSIG, PR_SET_NAME = 1, 15


def prctl(option: int, arg) -> None:
    """Linux ``prctl(option, arg)``; nothing elsewhere or where it fails."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(option, arg, 0, 0, 0)


def die_with_parent(parent_pid: int) -> None:
    """Linux: the kernel SIGKILLs this process as soon as its parent exits (``PR_SET_PDEATHSIG``),
    even in a long import or step where no poll runs; only if ``parent_pid`` is the parent."""
    if os.getppid() == parent_pid:
        prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL))
