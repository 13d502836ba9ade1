"""The controller's neighbour table on columns (``NeighbourTable``, its merge in the numba
kernel) and its beliefs (``Controller._neighbour_columns``) against the scalar reference
(tests/agent/reference_neighbours.py: ``ReferenceTable``, ``reference_beliefs``): the same states held and received, the same digests, and
bit for bit the same beliefs (positions, ratios with -0.0 kept, margins, ages), on random
inboxes with duplicates, equal keys, the own id and relayed entries, given as rows, as
``Packet`` objects and as a decoded inbox (bus/SCHEMA.md, "The inbox")."""

from __future__ import annotations

import random

import numpy as np
import pytest

from agent.controllers import Controller, NeighbourTable
from bus import schema
from bus.inbox import Inbox
from bus.messages import NeighbourState, Observation, Packet
from world.truth.scenario import load_scenario
from world.truth.sim import controller_config
from tests.agent.reference_neighbours import ReferenceTable, neighbour_rows, reference_beliefs


def _state(rng: random.Random, j: int, t: float) -> NeighbourState:
    ts = round(max(0.0, t - rng.choice([0.0, 0.1, 0.1, 0.5, 3.0, 12.0])), 1)
    return NeighbourState(sender=j, seq=rng.randint(0, 3), t_sent=ts,
                          p=(rng.uniform(0, 5000), rng.uniform(0, 5000)), v=(rng.uniform(-5, 5), rng.uniform(-5, 5)),
                          capability=rng.choice([1.0, 2.5]), r_sense_m=600.0, workload=rng.uniform(0, 10),
                          ratio=rng.choice([0.0, -0.0, 1e-3, rng.uniform(0, 10)]), ratio_rate=rng.choice([-50.0, 0.0, 2.0]),
                          u_max_mps2=rng.choice([0.0, 1.5]))


def _inbox(rng: random.Random, t: float, relay: bool) -> list[Packet]:
    out = []
    for _ in range(rng.randint(0, 12)):
        st = _state(rng, rng.randint(0, 9), t)
        rl = tuple(_state(rng, rng.randint(0, 9), t + rng.choice([0.0, 0.0, 1.0])) for _ in range(rng.randint(0, 3))) \
            if relay else ()
        out.append(Packet(**{f: getattr(st, f) for f in NeighbourState.__slots__}, relay=rl))
    return out


def _form(inbox: list[Packet], k: int):
    """The inbox as the engines hand it: Packet objects, rows, or decoded from the wire."""
    if k == 0:
        return tuple(inbox)
    if k == 1:
        return Inbox.of(inbox)
    obs = Observation(k=0, t=0.0, agent=0, p=(0.0, 0.0), v=(0.0, 0.0), inbox=Inbox.of(inbox))
    return schema.decode(schema.encode(obs)).inbox


def _plain(s) -> tuple:
    return tuple(getattr(s, f) for f in NeighbourState.__slots__)


@pytest.mark.parametrize("relay", [False, True])
def test_columns_hold_what_the_scalar_table_holds(relay):
    rng = random.Random(11)
    for trial in range(20):
        ref, col = ReferenceTable(), NeighbourTable()
        t = 0.0
        for k in range(25):
            t = round(t + 0.1, 1)
            inbox = _inbox(rng, t, relay)
            ref.update(Inbox.of(inbox), 0, t, relay)
            col.update(_form(inbox, (trial + k) % 3), 0, t, relay)
            got, want = col.packets(), ref.packets()
            assert [_plain(s) for s in got] == [_plain(s) for s in want]
            assert [col.received(s.sender) for s in got] == [ref.received(s.sender) for s in want]
            n_max = rng.randint(1, 6)
            assert col.digest(n_max, t, 2.0) == ref.digest(n_max, t, 2.0)


@pytest.mark.parametrize("sets", [[], ["agent.predict=true"], ["agent.robust=true", "agent.neighbour_timeout_s=5"],
                                  ["agent.robust=true", "agent.relay=true"]])
def test_vectorised_beliefs_are_bit_for_bit_the_scalar_ones(sets):
    s = load_scenario("scenarios/paper_obstacles.toml", sets)
    ctl = Controller(controller_config(s, 0), np.random.default_rng(0))
    rng = random.Random(5)
    t = 0.0
    for k in range(40):
        t = round(t + 0.1, 1)
        ctl._table.update(_form(_inbox(rng, t, s.agent.relay), k % 3), 0, t, s.agent.relay)
        got = neighbour_rows(ctl, t)
        stopped = ctl.stopped
        want, want_stopped = reference_beliefs(ctl, t)
        assert stopped == want_stopped
        # floats compared by their bits: -0.0 != 0.0 here
        assert [(_plain(a), *np.array([*q, r, m, g]).tobytes().hex().split()) for a, q, r, m, g in got] == \
               [(_plain(a), *np.array([*q, r, m, g]).tobytes().hex().split()) for a, q, r, m, g in want]


def test_the_table_grows_for_large_ids_and_keeps_what_it_held():
    """Ids beyond the table's rows (16 at first) grow it (the kernel asks for the size, changing
    nothing, and the merge is called again); the states held before stay."""
    rng = random.Random(3)
    ref, col = ReferenceTable(), NeighbourTable()
    t = 0.0
    for k, ids in enumerate([(1, 5), (3, 40), (300, 2, 40), (1000, 7), (5, 65535)]):
        t = round(t + 0.1, 1)
        inbox = [Packet(**{f: getattr(st, f) for f in NeighbourState.__slots__})
                 for st in (_state(rng, j, t) for j in ids)]
        ref.update(Inbox.of(inbox), 0, t)
        col.update(_form(inbox, k % 3), 0, t)
        assert [_plain(s) for s in col.packets()] == [_plain(s) for s in ref.packets()]
        assert [col.received(s.sender) for s in col.packets()] == [ref.received(s.sender) for s in ref.packets()]
    assert len(col.w) > 65535


def test_the_table_takes_each_column_from_the_record_word_of_its_attribute():
    """The table's own layout (agent/_neighbour_kernel.py ``COLUMNS``) is filled from the inbox's
    records by attribute name (``record_source``, from ``bus.inbox.PACKET_RECORD``)."""
    from agent import _neighbour_kernel as k
    from agent.controllers import record_source
    from bus.inbox import PACKET_RECORD

    src = record_source(k.COLUMNS).tolist()
    assert src == [PACKET_RECORD.word[a] + (1 if a in k.COLUMNS[:c] else 0) for c, a in enumerate(k.COLUMNS)]
    assert sorted(src) == list(range(PACKET_RECORD.words))
    assert src[k.TS] == PACKET_RECORD.word["t_sent"] and src[k.VEL + 1] == PACKET_RECORD.word["v"] + 1
