"""What the world serves an agent (``world.truth.sim.agent_setups``, ``agent.setup``): the agent
process rebuilds exactly the controllers ``inproc`` steps, and refuses a bad config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.setup import SetupError, from_served, served_tree, step_timed, tree_digest
from bus import schema
from bus.messages import Config
from world.truth.scenario import load_scenario, seed_streams
from world.truth.sim import World, agent_setups


def _scenario(*overrides: str):
    return load_scenario("scenarios/paper_obstacles.toml", ["duration_s=3.0", *overrides])


def _over_the_wire(setups):
    tree = served_tree(setups)
    msg = schema.decode(schema.encode(Config(run="r", digest=tree_digest(tree), setup=tree)))
    assert tree_digest(msg.setup) == msg.digest
    return msg.setup


@pytest.mark.parametrize("overrides", [(), ("swarm.v_max_mps=[4.0, 5.0, 5.0, 6.0, 5.0]", "seed=12345678901234567890123")])
def test_served_setups_build_the_same_controllers_as_inproc(overrides):
    s = _scenario(*overrides)
    setups = agent_setups(s, "lockstep")
    served = _over_the_wire(setups)
    world = World(s)
    for inc in (0, 1, 2):
        here = [a.make_controller(inc) for a in setups]
        there = [from_served(served, i).make_controller(inc) for i in range(s.swarm.n)]
        for _ in range(5):
            obs = world.observe()
            a = {i: step_timed(c, o) for i, (c, o) in enumerate(zip(here, obs))}
            b = {i: step_timed(c, o) for i, (c, o) in enumerate(zip(there, obs))}
            strip = {i: dataclasses.replace(d, diagnostics=dataclasses.replace(d.diagnostics, compute_ms=0.0))
                     for i, d in a.items()}
            assert strip == {i: dataclasses.replace(d, diagnostics=dataclasses.replace(d.diagnostics, compute_ms=0.0))
                             for i, d in b.items()}
            assert all(d.diagnostics.compute_ms > 0 for d in a.values())
            world.apply(a)
    assert [from_served(served, i).to_tree() for i in range(s.swarm.n)] == [a.to_tree() for a in setups]


def test_seed_streams_of_incarnations_are_the_fresh_spawns():
    s = _scenario()
    a = agent_setups(s)[3]
    for inc in (0, 1, 2, 3):
        seq = seed_streams(s).agents[3]
        want = np.random.default_rng(seq.spawn(inc)[-1] if inc else seq).random(4)
        assert (a.rng(inc).random(4) == want).all()


def test_realtime_inflates_the_filter_margin_by_two_v_max_lag():
    s = _scenario("run.realtime_lag_s=0.5", "swarm.v_max_mps=[4.0, 5.0, 5.0, 6.0, 5.0]")
    lock, rt = agent_setups(s, "lockstep"), agent_setups(s, "realtime", 2.0)
    for i, v in enumerate([4.0, 5.0, 5.0, 6.0, 5.0]):
        assert rt[i].controller.safety.margin_m == pytest.approx(lock[i].controller.safety.margin_m + 2 * v * 0.5)
        assert (rt[i].engine, rt[i].realtime_speed, lock[i].engine) == ("realtime", 2.0, "lockstep")
    assert from_served(_over_the_wire(rt), 3).controller.safety.margin_m == rt[3].controller.safety.margin_m


def _mutated(path, value):
    tree = served_tree(agent_setups(_scenario()))
    node = tree
    for k in path[:-1]:
        node = node[k]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return tree


@pytest.mark.parametrize("path,value,message", [
    (["common", "safety", "d_safe_m"], "50", "config.setup.agents[1].safety.d_safe_m: expected a number, found '50'"),
    (["common", "agent", "robust"], 1, "config.setup.agents[1].agent.robust: expected bool, found 1"),
    (["common", "dt_s"], KeyError, "config.setup.agents[1].dt_s: expected a value, found none"),
    (["agents", 1, "vehicle", "extra"], 1.0,
     "config.setup.agents[1].vehicle: expected only the keys capability, r_sense_m, v_max_mps, u_max_mps2, "
     "found 'extra'"),
    (["common", "domain"], [0.0, 0.0, 1.0], "config.setup.agents[1].domain: expected 4 numbers, found 3"),
    (["agents", 1, "seed_spawn_key"], [3, -1], "config.setup.agents[1].seed_spawn_key: expected ints >= 0, found [3, -1]"),
    (["agents"], [], "config.setup.agents: expected a setup for agent 1, found 0 setups"),
])
def test_a_bad_setup_names_the_key(path, value, message):
    with pytest.raises(SetupError) as e:
        from_served(_mutated(path, value), 1)
    assert str(e.value) == message
