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
