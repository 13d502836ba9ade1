"""Tests of faults.process: validation, due(), the state machine and its transitions."""

from __future__ import annotations

import math

import pytest

from bus.declare import FieldError
from faults.history import TIME_EPS_S
from faults.process import PROCESS_ACTIONS, RULES, ProcessFault, ProcessSchedule, ProcessState, Transition

F = ProcessFault
DT = 0.1


def state_at(sched: ProcessSchedule, t: float) -> ProcessState:
    """The state after every fault of ``sched`` with t_s <= t (s): a pure function of time."""
    state = ProcessState.initial(sched.n_agents)
    for f in sched.faults:
        if f.t_s > t + TIME_EPS_S:
            break
        state = state.apply(f.agent, f.action)[0]
    return state


def test_due_returns_every_fault_exactly_once_over_a_tick_loop():
    faults = [F(0.0, 1, "freeze"), F(0.3, 1, "thaw"), F(0.3, 2, "kill"), F(1.05, 2, "restart"), F(2.0, 0, "kill")]
    sched = ProcessSchedule(faults, 3)
    seen = []
    t_prev = None
    for k in range(31):
        t = k * DT
        for f in sched.due(t_prev, t):
            seen.append((k, f))
        t_prev = t
    assert seen == [(0, faults[0]), (3, faults[1]), (3, faults[2]), (11, faults[3]), (20, faults[4])]


def test_due_is_half_open_and_tolerates_float_rounding():
    sched = ProcessSchedule([F(0.3, 0, "kill")], 1)
    assert sched.due(0.1, 0.2) == []
    assert sched.due(0.2, 3 * 0.1) == [sched.faults[0]]  # 3 * 0.1 = 0.30000000000000004
    assert sched.due(0.1 + 0.2, 0.4) == []  # not returned twice


def test_states_implied_by_the_actions():
    sched = ProcessSchedule([F(1.0, 0, "freeze"), F(2.0, 0, "thaw"), F(3.0, 1, "kill"), F(4.0, 1, "restart"),
                             F(5.0, 2, "freeze"), F(6.0, 2, "kill"), F(7.0, 0, "restart")], 3)
    assert state_at(sched, 0.0) == ProcessState.initial(3)
    s = state_at(sched, 1.5)
    assert s.status[0] == "frozen"
    assert state_at(sched, 2.0).status[0] == "alive"
    s = state_at(sched, 3.0)
    assert s.status[1] == "dead" and s.incarnation == (0, 0, 0)
    s = state_at(sched, 4.0)
    assert s.status[1] == "alive" and s.incarnation == (0, 1, 0)  # a fresh process rejoins
    assert state_at(sched, 5.5).status[2] == "frozen" and state_at(sched, 6.0).status[2] == "dead"
    end = state_at(sched, math.inf)
    assert end.status == ("alive", "alive", "dead") and end.incarnation == (1, 1, 0)


def test_state_machine_replays_due_faults():
    sched = ProcessSchedule([F(0.5, 0, "kill"), F(0.5, 0, "restart"), F(0.8, 1, "freeze")], 2)
    state = ProcessState.initial(2)
    t_prev = None
    for k in range(10):
        for f in sched.due(t_prev, k * DT):
            state = state.apply(f.agent, f.action)[0]
        assert state == state_at(sched, k * DT)
        t_prev = k * DT


@pytest.mark.parametrize("faults, message", [
    ([F(2.0, 0, "kill"), F(1.0, 1, "kill")],
     "faults.process[1].t_s: expected faults sorted by time (>= 2, the previous t_s), found 1.0"),
    ([F(1.0, 5, "kill")], "faults.process[0].agent: expected an agent index in [0, 2], found 5"),
    ([F(1.0, -1, "kill")], "faults.process[0].agent: expected an integer >= 0, found -1"),
    ([F(1.0, 0, "pause")],
     "faults.process[0].action: expected one of 'kill', 'freeze', 'thaw', 'restart', found 'pause'"),
    ([F(-1.0, 0, "kill")], "faults.process[0].t_s: expected a finite number >= 0, found -1.0"),
    ([F(math.inf, 0, "kill")], "faults.process[0].t_s: expected a finite number >= 0, found inf"),
    ([F(1.0, 0, "thaw")],
     "faults.process[0].action: expected one of 'kill', 'freeze', 'restart' for agent 0, which is 'alive' "
     "at t = 1 s, found 'thaw'"),
    ([F(1.0, 0, "kill"), F(2.0, 0, "freeze")],
     "faults.process[1].action: expected one of 'restart' for agent 0, which is 'dead' at t = 2 s, found 'freeze'"),
    ([F(1.0, 0.5, "kill")], "faults.process[0].agent: expected an integer >= 0, found 0.5"),
    ([(1.0, 0, "kill")], "faults.process[0]: expected a ProcessFault, found [1.0, 0, 'kill']"),
])
def test_validation_names_the_field_the_expected_and_the_found_value(faults, message):
    with pytest.raises(FieldError) as err:
        ProcessSchedule(faults, 3)
    assert str(err.value) == message
    assert isinstance(err.value, ValueError)


def test_invalid_transition_in_apply_raises():
    with pytest.raises(ValueError) as err:
        ProcessState.initial(1).apply(0, "thaw")
    assert str(err.value) == "action: expected one of 'kill', 'freeze', 'restart', 'dead' for agent 0, which is " \
                             "'alive', found 'thaw'"
    with pytest.raises(ValueError, match=r"^action: expected one of 'restart', 'alive' for agent 0, which is 'dead', "
                                         r"found 'pause'$"):
        ProcessState(("dead",), (0,)).apply(0, "pause")


def test_transitions_name_the_status_the_incarnation_and_the_effect():
    state = ProcessState.initial(2)
    seen = []
    for agent, action in [(0, "freeze"), (0, "thaw"), (0, "kill"), (0, "restart"), (1, "dead"), (1, "alive"),
                          (1, "restart"), (1, "freeze"), (1, "restart")]:
        state, tr = state.apply(agent, action)
        assert isinstance(tr, Transition) and (tr.agent, tr.action) == (agent, action)
        assert (tr.status, tr.incarnation) == (state.status[agent], state.incarnation[agent])
        seen.append((tr.status, tr.incarnation, tr.effect))
    assert seen == [("frozen", 0, "suspend"), ("alive", 0, "resume"), ("dead", 0, "kill"), ("alive", 1, "respawn"),
                    ("dead", 0, ""), ("alive", 1, ""), ("alive", 2, "respawn"), ("frozen", 2, "suspend"),
                    ("alive", 3, "respawn")]
    assert state == ProcessState(("alive", "alive"), (1, 3))


def test_allowed_lists_exactly_the_applicable_actions_and_restart_is_always_one():
    for status in ("alive", "frozen", "dead"):
        state = ProcessState((status,), (0,))
        assert state.allowed(0) == tuple(a for a in RULES if state.can_apply(0, a))
        assert "restart" in state.allowed(0, scheduled_only=True)
        assert all(state.apply(0, a)[0].status[0] in ("alive", "frozen", "dead") for a in state.allowed(0))


def test_reports_are_not_schedulable():
    assert PROCESS_ACTIONS == ("kill", "freeze", "thaw", "restart")
    with pytest.raises(FieldError, match=r"^faults.process\[0\].action: expected one of 'kill', 'freeze', "
                                               r"'thaw', 'restart', found 'dead'$"):
        ProcessSchedule([F(1.0, 0, "dead")], 1)


def test_custom_path_prefix():
    with pytest.raises(FieldError, match=r"^scenario.process\[0\].agent"):
        ProcessSchedule([F(0.0, 9, "kill")], 2, path="scenario.process")


def test_the_world_applies_faults_and_reports_through_the_state_machine_and_queues_the_effects():
    from world.truth.loop import InprocAgents
    from world.truth.scenario import load_scenario
    from world.truth.sim import World

    faults = ('faults.process=[{t_s=0.0, agent=1, action="kill"}, {t_s=0.1, agent=1, action="restart"}, '
              '{t_s=0.1, agent=2, action="freeze"}]')
    s = load_scenario("scenarios/paper_free.toml", ["duration_s=1", faults])
    w, pool = World(s), InprocAgents(s)
    obs = w.observe()
    assert obs[1] is None and w.status[1] == "dead"
    assert [(tr.agent, tr.effect) for tr in w.take_transitions()] == [(1, "kill")] and w.take_transitions() == []
    w.apply(pool.exchange(w, obs))
    obs = w.observe()
    assert obs[1] is not None and obs[2] is None and w.incarnation == (0, 1, 0, 0, 0)
    before = pool._controllers[1]
    decisions = pool.exchange(w, obs)  # executes the respawn: agent 1 gets a fresh controller
    assert pool._controllers[1] is not before and sorted(decisions) == [0, 1, 3, 4]
    with pytest.raises(ValueError, match=r"^action: expected one of 'kill', 'freeze', 'restart', 'dead' for agent 0, "
                                         r"which is 'alive', found 'alive'$"):
        w.process(0, "alive")
    w.process(0, "dead")
    assert w.process(0, "alive") == Transition(0, "alive", "alive", 1, "")  # a join: a new process, no effect
    assert w.process_events == [(0.0, 1, "kill"), (0.1, 1, "restart"), (0.1, 2, "freeze"), (0.1, 0, "dead"),
                                (0.1, 0, "alive")]


def test_a_freeze_for_a_duration_is_a_freeze_and_a_thaw():
    sched = ProcessSchedule([F(5.0, 1, "freeze", for_s=20.0), F(10.0, 0, "kill")], 3)
    assert sched.faults == (F(5.0, 1, "freeze", for_s=20.0), F(10.0, 0, "kill"), F(25.0, 1, "thaw"))
    assert state_at(sched, 24.9).status == ("dead", "frozen", "alive")
    assert state_at(sched, 25.0).status == ("dead", "alive", "alive")


@pytest.mark.parametrize("faults, message", [
    ([F(1.0, 0, "kill", for_s=5.0)], "faults.process[0].for_s: expected 0 for action 'kill' (a duration is a "
                                     "freeze's), found 5.0"),
    ([F(1.0, 0, "freeze", for_s=-1.0)], "faults.process[0].for_s: expected a finite number >= 0, found -1.0"),
    ([F(1.0, 0, "freeze", for_s=5.0), F(2.0, 0, "kill")],
     "faults.process[0].for_s (its thaw): expected one of 'restart' for agent 0, which is 'dead' at t = 6 s, "
     "found 'thaw'"),
])
def test_a_freeze_duration_is_validated(faults, message):
    with pytest.raises(FieldError) as err:
        ProcessSchedule(faults, 3)
    assert str(err.value) == message
