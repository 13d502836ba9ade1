"""Process faults (kill, freeze, thaw, restart: Jepsen's SIGKILL / SIGSTOP / SIGCONT,
docs/channel.md "Process faults") and the one state machine every engine follows.

``ProcessFault`` (scenario entries ``faults.process[i]``) -> ``ProcessSchedule`` (validated,
sorted) -> ``ProcessState.apply``: pure transitions by ``RULES`` (the statuses an action applies
in, the status after, whether it makes a new process, its effect); engines execute the effects
(docs/architecture.md "Add a process fault kind"). No randomness, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from bus.declare import FieldError, check, declare
from faults.history import TIME_EPS_S

STATUSES = ("alive", "frozen", "dead")


@dataclass(frozen=True, slots=True)
class Rule:
    """One action of the state machine (module docstring)."""

    before: tuple[str, ...]
    after: str
    new_process: bool
    effect: str
    scheduled: bool = True


RULES = {
    "kill": Rule(("alive", "frozen"), "dead", False, "kill"),  # SIGKILL
    "freeze": Rule(("alive",), "frozen", False, "suspend"),  # SIGSTOP
    "thaw": Rule(("frozen",), "alive", False, "resume"),  # SIGCONT
    "restart": Rule(STATUSES, "alive", True, "respawn"),  # SIGKILL if running, then a new process
    # reports: the liveliness token went without a scheduled kill (a crash, kill -9); a new
    # process of a dead agent joined
    "dead": Rule(("alive",), "dead", False, "", scheduled=False),
    "alive": Rule(("dead",), "alive", True, "", scheduled=False),
}
PROCESS_ACTIONS = tuple(a for a, rule in RULES.items() if rule.scheduled)


@dataclass(frozen=True, slots=True)
class ProcessFault:
    """At simulated time ``t_s`` apply ``action`` to agent ``agent``."""

    t_s: float = declare(0.0, "when", "s", min=0.0)
    agent: int = declare(0, "agent index", min=0)
    action: str = declare("kill", "what", choices=PROCESS_ACTIONS)
    for_s: float = declare(0.0, "freeze only: thaw this long after t_s (0: until a thaw entry), so that one entry "
                           "is one fault", "s", min=0.0)


@dataclass(frozen=True, slots=True)
class Transition:
    """An applied action: the agent's status and incarnation after it, and the effect
    (``Rule.effect``, ``""`` for none) the engine executes on the agent's process."""

    agent: int
    action: str
    status: str
    incarnation: int
    effect: str


@dataclass(frozen=True, slots=True)
class ProcessState:
    """Status of every agent (``"alive"``, ``"frozen"`` or ``"dead"``) and its
    incarnation (0 at start, + 1 per new process)."""

    status: tuple[str, ...]
    incarnation: tuple[int, ...]

    @classmethod
    def initial(cls, n_agents: int) -> "ProcessState":
        """Every agent alive, incarnation 0."""
        return cls(("alive",) * n_agents, (0,) * n_agents)

    def allowed(self, agent: int, *, scheduled_only: bool = False) -> tuple[str, ...]:
        """The actions that are valid transitions for ``agent`` now, in ``RULES`` order."""
        return tuple(a for a, rule in RULES.items()
                     if self.status[agent] in rule.before and (rule.scheduled or not scheduled_only))

    def can_apply(self, agent: int, action: str) -> bool:
        return action in RULES and self.status[agent] in RULES[action].before

    def apply(self, agent: int, action: str) -> tuple["ProcessState", Transition]:
        """The state after ``action`` on ``agent`` and the ``Transition`` (pure). Raises
        ``ValueError`` for an invalid transition (``ProcessSchedule`` rules those out for
        scheduled faults; engines ask ``can_apply`` before reporting)."""
        if not self.can_apply(agent, action):
            raise ValueError(f"action: expected one of {', '.join(map(repr, self.allowed(agent)))} for agent "
                             f"{agent}, which is {self.status[agent]!r}, found {action!r}")
        rule = RULES[action]
        status, inc = list(self.status), list(self.incarnation)
        status[agent] = rule.after
        if rule.new_process:
            inc[agent] += 1
        return (ProcessState(tuple(status), tuple(inc)),
                Transition(agent, action, rule.after, inc[agent], rule.effect))


class ProcessSchedule:
    """A validated, time-sorted schedule of process faults for ``n_agents`` agents.

    Validation (``FieldError`` naming ``<path>[i].<field>``, expected and found):
    each entry a ``ProcessFault`` with finite ``t_s >= 0``, ``agent`` in [0, n_agents),
    ``action`` in ``PROCESS_ACTIONS``, ``for_s`` 0 unless the action is a freeze; times
    non-decreasing (faults at equal times apply in the given order); every action a valid
    transition from the state the earlier faults lead to (e.g. no thaw of an agent that is
    not frozen). A freeze with ``for_s > 0`` is the freeze and a thaw at ``t_s + for_s``
    (``faults``: the expanded schedule, sorted by time, stable).
    """

    def __init__(self, faults: Sequence[ProcessFault], n_agents: int, *, path: str = "faults.process") -> None:
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise FieldError("n_agents", "an integer >= 1", n_agents)
        self.n_agents = n_agents
        state = ProcessState.initial(n_agents)
        prev_t = -math.inf
        expanded: list[tuple[float, int, ProcessFault, str, str]] = []  # (t, order, fault, where, key)
        for i, fault in enumerate(faults):
            where = f"{path}[{i}]"
            if not isinstance(fault, ProcessFault):
                raise FieldError(where, "a ProcessFault", fault)
            check(fault, where)
            if fault.for_s and fault.action != "freeze":
                raise FieldError(f"{where}.for_s", f"0 for action {fault.action!r} (a duration is a freeze's)",
                                       fault.for_s)
            if fault.t_s < prev_t:
                raise FieldError(f"{where}.t_s", f"faults sorted by time (>= {prev_t:g}, the previous t_s)",
                                       fault.t_s)
            prev_t = fault.t_s
            expanded.append((fault.t_s, len(expanded), fault, where, f"{where}.action"))
            if fault.for_s:
                thaw = ProcessFault(t_s=fault.t_s + fault.for_s, agent=fault.agent, action="thaw")
                expanded.append((thaw.t_s, len(expanded), thaw, where, f"{where}.for_s (its thaw)"))
        expanded.sort(key=lambda e: (e[0], e[1]))
        for _, _, fault, where, action_key in expanded:
            if fault.agent >= n_agents:
                raise FieldError(f"{where}.agent", f"an agent index in [0, {n_agents - 1}]", fault.agent)
            if not state.can_apply(fault.agent, fault.action):
                valid = ", ".join(map(repr, state.allowed(fault.agent, scheduled_only=True)))
                raise FieldError(action_key, f"one of {valid} for agent {fault.agent}, which is "
                                       f"{state.status[fault.agent]!r} at t = {fault.t_s:g} s", fault.action)
            state = state.apply(fault.agent, fault.action)[0]
        self.faults: tuple[ProcessFault, ...] = tuple(e[2] for e in expanded)

    def due(self, t_prev: float | None, t_now: float) -> list[ProcessFault]:
        """Faults with t_prev < t_s <= t_now (s, 1e-9 s rounding slack), in schedule order.

        Engines call ``due(t_{k-1}, t_k)`` before building tick k's observations, with
        ``t_prev = None`` (minus infinity) at the first tick, so a fault at t_s = 0
        applies before tick 0 and every fault is returned exactly once.
        """
        lo = -math.inf if t_prev is None else t_prev + TIME_EPS_S
        hi = t_now + TIME_EPS_S
        return [f for f in self.faults if lo < f.t_s <= hi]
