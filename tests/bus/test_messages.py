import dataclasses

import pytest

from bus.messages import Decision, Diagnostics, Observation, Packet


def test_messages_are_frozen():
    pkt = Packet(sender=1, seq=0, t_sent=0.0, p=(1.0, 2.0), v=(0.0, 0.0),
                 capability=1.0, r_sense_m=600.0, workload=10.0, ratio=10.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        pkt.seq = 3  # type: ignore[misc]
    obs = Observation(k=0, t=0.0, agent=1, p=(0.0, 0.0), v=(0.0, 0.0), inbox=(pkt,))
    assert obs.inbox[0] is pkt
    dec = Decision(k=0, agent=1, u=(0.0, 0.0))
    assert dec.diagnostics == Diagnostics()


def test_inbox_rows_have_the_fields_of_their_dataclasses():
    """An Observation.inbox row (bus/SCHEMA.md, "The inbox") reads like the Packet it stands for."""
    from bus.inbox import Inbox
    from bus.messages import ROWS, InboxPacket, NeighbourState, StateRow

    assert InboxPacket._fields == tuple(f.name for f in dataclasses.fields(Packet))
    assert StateRow._fields == tuple(f.name for f in dataclasses.fields(NeighbourState))
    assert ROWS == {InboxPacket: "packet", StateRow: "state"}
    st = NeighbourState(sender=2, seq=1, t_sent=0.5, p=(3.0, 4.0), v=(0.0, 1.0), capability=2.0, r_sense_m=600.0,
                        workload=5.0, ratio=2.5, u_max_mps2=1.5)
    pkt = Packet(sender=1, seq=0, t_sent=0.0, p=(1.0, 2.0), v=(0.0, 0.0), capability=1.0, r_sense_m=600.0,
                 workload=10.0, ratio=10.0, relay=(st,))
    row = Inbox.of([pkt])[0]
    assert all(getattr(row, f) == getattr(pkt, f) for f in InboxPacket._fields if f != "relay")
    assert row.relay == (StateRow(*dataclasses.astuple(st)),) and row.relay[0].u_max_mps2 == 1.5
    assert Inbox.of([pkt, row]) == (row, row)
    with pytest.raises(AttributeError):
        row.seq = 3  # type: ignore[misc]
