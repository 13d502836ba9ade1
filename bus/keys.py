"""Zenoh key expressions of one run: ``auvswarm/v1/<run>/...`` (``bus/SCHEMA.md``, "Keys").

``v1`` is the version of this key layout (independent of the message versions). Every
key of a run sits under its run id, so two runs on one router never hear each other.

=========================================  ==========================  ======================
key                                        message                     direction
=========================================  ==========================  ======================
``auvswarm/v1/<run>/obs/<id>``             ``obs``                     world -> agent <id>
``auvswarm/v1/<run>/cmd/<id>``             ``cmd``                     agent <id> -> world
``auvswarm/v1/<run>/pkt/<id>``             ``packet``                  tools / channel taps
``auvswarm/v1/<run>/ctl/hello/<id>``       ``hello``                   agent -> world
``auvswarm/v1/<run>/ctl/bye/<id>``         ``bye``                     agent -> world
``auvswarm/v1/<run>/ctl/start``            ``start``                   world -> agents
``auvswarm/v1/<run>/ctl/stop``             ``stop``                    world -> agents
``auvswarm/v1/<run>/config``               ``config``                  world -> agents, query
``auvswarm/v1/<run>/alive/<id>``           liveliness token            agent <id>
``auvswarm/v1/<run>/alive/world``          liveliness token            world
=========================================  ==========================  ======================
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from bus.messages import MAX_ID, RUN_ID_PATTERN

ROOT = "auvswarm"
LAYOUT_VERSION = "v1"
_RUN_RE = re.compile(RUN_ID_PATTERN)

__all__ = ["ROOT", "LAYOUT_VERSION", "RunKeys", "check_run_id", "check_agent_id", "parse_id"]


def check_run_id(run: object) -> str:
    """Return ``run`` if it is a valid run id (``RUN_ID_PATTERN``: 1-64 chars of letters,
    digits, ``_ . -``, starting with a letter or digit), else raise ``ValueError``."""
    if not isinstance(run, str) or _RUN_RE.fullmatch(run) is None:
        raise ValueError(f"run id: expected 1-64 chars matching {RUN_ID_PATTERN}, found {run!r}")
    return run


def check_agent_id(agent: object) -> int:
    """Return ``agent`` if it is an int in 0..65535 (not a bool), else raise ``ValueError``."""
    if type(agent) is not int or not 0 <= agent <= MAX_ID:
        raise ValueError(f"agent id: expected int in 0 .. {MAX_ID}, found {agent!r}")
    return agent


@dataclass(frozen=True, slots=True)
class RunKeys:
    """The key expressions of run ``run``. ``RunKeys("r1").obs(3)`` ->
    ``"auvswarm/v1/r1/obs/3"``; the ``*_all`` members are wildcard subscriptions."""

    run: str

    def __post_init__(self) -> None:
        check_run_id(self.run)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{LAYOUT_VERSION}/{self.run}"

    def obs(self, agent: int) -> str:
        return f"{self.prefix}/obs/{check_agent_id(agent)}"

    def cmd(self, agent: int) -> str:
        return f"{self.prefix}/cmd/{check_agent_id(agent)}"

    def pkt(self, agent: int) -> str:
        return f"{self.prefix}/pkt/{check_agent_id(agent)}"

    def hello(self, agent: int) -> str:
        return f"{self.prefix}/ctl/hello/{check_agent_id(agent)}"

    def bye(self, agent: int) -> str:
        return f"{self.prefix}/ctl/bye/{check_agent_id(agent)}"

    def alive(self, agent: int) -> str:
        return f"{self.prefix}/alive/{check_agent_id(agent)}"

    @property
    def alive_world(self) -> str:
        return f"{self.prefix}/alive/world"

    @property
    def start(self) -> str:
        return f"{self.prefix}/ctl/start"

    @property
    def stop(self) -> str:
        return f"{self.prefix}/ctl/stop"

    @property
    def config(self) -> str:
        return f"{self.prefix}/config"

    # wildcard subscriptions
    @property
    def all(self) -> str:
        return f"{self.prefix}/**"

    @property
    def obs_all(self) -> str:
        return f"{self.prefix}/obs/*"

    @property
    def cmd_all(self) -> str:
        return f"{self.prefix}/cmd/*"

    @property
    def pkt_all(self) -> str:
        return f"{self.prefix}/pkt/*"

    @property
    def ctl_all(self) -> str:
        return f"{self.prefix}/ctl/**"

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/*"


def parse_id(key: str) -> int | None:
    """The agent id at the end of a per-agent key (``.../cmd/3`` -> 3); ``None`` when
    the last chunk is not a decimal agent id (e.g. ``.../alive/world``)."""
    last = str(key).rsplit("/", 1)[-1]
    if not last.isascii() or not last.isdigit() or (len(last) > 1 and last[0] == "0"):
        return None
    n = int(last)
    return n if n <= MAX_ID else None
