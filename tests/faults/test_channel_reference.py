"""``AcousticChannel`` against the reference ``send`` / ``deliver`` it replaced
(``tests/faults/reference_channel.py``): same seed and calls => the same events, the same
deliveries (values and types), the same random stream position, for every kind of fault.
Also ``acoustics.SnrPer`` against the composition of the acoustics functions, bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.messages import Packet
from faults import acoustics
from faults.channel import AcousticChannel, ChannelEvent, ChannelParams, Delivery, PartitionWindow, _new_delivery, \
    _new_event
from tests.faults.reference_channel import ReferenceChannel

DT = 0.1

CASES = {
    "perfect": ChannelParams(),
    "lossy": ChannelParams(propagation=True, bitrate_bps=4800.0, latency_s=0.5, jitter_s=0.2, dropout=0.3,
                           duplicate=0.2, reorder=0.2, corrupt=0.1, range_model="hard", range_m=900.0),
    "snr+GE": ChannelParams(propagation=True, range_model="snr", range_m=700.0, dropout=0.2, burst_len=3.0,
                            preamble_s=0.05, jitter_s=0.05),
    "logistic": ChannelParams(range_model="logistic", range_m=600.0, cliff_width_m=80.0, dropout=0.1,
                              latency_s=0.15, duplicate=0.3, duplicate_delay_s=0.3),
    "all lost": ChannelParams(dropout=1.0, burst_len=2.0),
    "partition+tdma": ChannelParams(schedule="tdma", slot_s=0.1, latency_s=0.25, reorder=0.5, reorder_hold_s=0.4,
                                    partitions=(PartitionWindow(1.0, 3.0, ((0, 1), (3,))),
                                                PartitionWindow(4.0, 5.0, ((2,),)))),
    "period": ChannelParams(schedule="period", period_s=0.3, bitrate_bps=80.0, corrupt=0.5, duplicate=0.5),
}


def run(cls, params: ChannelParams, n: int, ticks: int, seed: int):
    """A world-like loop with moving agents, kills and restarts; everything it observed."""
    rng = np.random.default_rng(seed)
    ch = cls(params, n, rng, step_s=DT)
    pos = np.random.default_rng(seed + 1).uniform(0, 1200, (n, 2))
    vel = np.random.default_rng(seed + 2).uniform(-5, 5, (n, 2))
    seen = []
    for k in range(ticks):
        t = k * DT
        if k % 37 == 11:
            ch.set_alive(k % n, False)
        if k % 37 == 25:
            ch.set_alive((k - 14) % n, True)
        deliveries, events = ch.deliver(t)
        seen.append(("deliver", k, deliveries, events, ch.in_flight))
        for i in range(n):
            if ch.may_transmit(i, t):
                pk = Packet(i, k, t, (float(pos[i, 0]), float(pos[i, 1])), (0.0, 0.0), 1.0, 600.0, 1.0, 1.0)
                size = 40 + (k * 7 + i) % 200
                seen.append(("send", k, i, ch.send(pk, size, t, pos), ch.in_flight))
        pos = pos + DT * vel
    seen.append(("rng", rng.bit_generator.state["state"]))
    return seen


def same(a, b) -> bool:
    """Equal, with identical types all the way down (floats by repr, so nan == nan)."""
    if type(a) is not type(b):
        return False
    if dataclasses.is_dataclass(a):
        return all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if type(a) in (list, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if type(a) is dict:
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if type(a) is float:
        return repr(a) == repr(b)
    return a == b


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("n", [1, 2, 5, 9])
def test_same_events_and_deliveries_as_the_reference(name, n):
    if name == "partition+tdma" and n < 4:
        pytest.skip("the windows name agents 0..3")
    a = run(AcousticChannel, CASES[name], n, 120, seed=n * 13)
    b = run(ReferenceChannel, CASES[name], n, 120, seed=n * 13)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert same(x, y), (x, y)
    assert a == b  # also as plain equality (events with the default nan compare equal)
    if n > 1 and name != "all lost":
        assert any(x[0] == "deliver" and x[2] for x in a)


@settings(max_examples=40, deadline=None)
@given(latency=st.floats(0.0, 0.5), jitter=st.floats(0.0, 0.5), prop=st.booleans(), dropout=st.floats(0.0, 0.4),
       burst=st.sampled_from([1.0, 1.5, 4.0]), dup=st.floats(0.0, 1.0), reo=st.floats(0.0, 1.0),
       corrupt=st.floats(0.0, 1.0), model=st.sampled_from(["none", "hard", "snr", "logistic"]),
       n=st.integers(1, 6), seed=st.integers(0, 2**32 - 1))
def test_random_parameters_match_the_reference(latency, jitter, prop, dropout, burst, dup, reo, corrupt, model,
                                               n, seed):
    if burst > 1.0:
        dropout = min(dropout, burst / (1.0 + burst))
    params = ChannelParams(latency_s=latency, jitter_s=jitter, propagation=prop, dropout=dropout, burst_len=burst,
                           duplicate=dup, reorder=reo, corrupt=corrupt, range_model=model,
                           range_m=0.0 if model == "none" else 800.0)
    assert run(AcousticChannel, params, n, 40, seed) == run(ReferenceChannel, params, n, 40, seed)


def test_argument_errors_are_those_of_the_reference():
    pk = Packet(1, 0, 0.0, (0.0, 0.0), (0.0, 0.0), 1.0, 600.0, 1.0, 1.0)
    pos = np.zeros((3, 2))
    bad_calls = [
        (dataclasses.replace(pk, sender=3), 10, 0.0, pos),
        (dataclasses.replace(pk, sender=True), 10, 0.0, pos),
        (dataclasses.replace(pk, sender=-1), 10, 0.0, pos),
        (pk, -1, 0.0, pos), (pk, True, 0.0, pos), (pk, 1.0, 0.0, pos),
        (pk, 10, math.nan, pos), (pk, 10, math.inf, pos), (pk, 10, 0.0, np.zeros((2, 2))),
    ]
    for args in bad_calls:
        errors = []
        for cls in (AcousticChannel, ReferenceChannel):
            ch = cls(ChannelParams(), 3, np.random.default_rng(0))
            with pytest.raises(ValueError) as info:
                ch.send(*args)
            errors.append(str(info.value))
        assert errors[0] == errors[1]
    for cls in (AcousticChannel, ReferenceChannel):  # numpy integers are accepted
        ch = cls(ChannelParams(), 3, np.random.default_rng(0))
        ch.send(dataclasses.replace(pk, sender=np.int64(1)), np.int32(10), 0.0, pos.tolist())
        assert ch.in_flight == 2


def test_fast_builders_make_ordinary_frozen_instances():
    args = ("drop", 1.5, 2, 3, 4, 1.0, "loss", 0.5, 2.0, 1, True, False)
    e = _new_event(*args)
    assert type(e) is ChannelEvent and e == ChannelEvent(*args) and hash(e) == hash(ChannelEvent(*args))
    assert repr(e) == repr(ChannelEvent(*args)) and pickle.loads(pickle.dumps(e)) == e
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.kind = "send"
    d = _new_delivery(1, 2, 3, "pkt", 0.5, 0.7, 0.2, True, 1, False, 99)
    assert type(d) is Delivery and d == Delivery(1, 2, 3, "pkt", 0.5, 0.7, 0.2, True, 1, False, 99)
    assert d.corrupted(b"abcdef") == Delivery(1, 2, 3, "pkt", 0.5, 0.7, 0.2, True, 1, False, 99).corrupted(b"abcdef")


@pytest.mark.parametrize("bits", [8, 512, 1112, 8 * 4096])
def test_snr_per_is_bit_identical_to_the_functions(bits):
    kw = dict(f_khz=25.0, source_level_db=170.0, bandwidth_hz=5000.0, shipping=0.5, wind_mps=3.0, k=1.5)
    pen = acoustics.snr_penalty_db(900.0, 512, **kw)
    model = acoustics.SnrPer(penalty_db=pen, **kw)
    d = np.concatenate([[0.0, 0.5, 1.0, 899.999, 900.0, 1e6, math.inf, math.nan],
                        np.random.default_rng(bits).uniform(0, 3000, 2000)])
    want = acoustics.per_at_snr_db(acoustics.snr_db(d, penalty_db=pen, **kw), bits)
    got = model.per(d.tolist(), bits)
    assert np.array_equal(want, got, equal_nan=True)
    assert want.tobytes() == got.tobytes()
    assert np.array_equal(model.snr_db(d), acoustics.snr_db(d, penalty_db=pen, **kw), equal_nan=True)
