"""Tests of faults.channel and faults.acoustics.

Statistical tests use fixed seeds and 4-sigma bounds, so they are deterministic; the
bound is stated next to each one. The exact draws are pinned by the histories' digests
(``PINNED_HISTORIES``) and, end to end, by tests/world/test_pinned.py.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from collections import Counter
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus.messages import Packet
from faults import acoustics
from faults.channel import DRAWS_PER_RECEIVER, AcousticChannel, ChannelParams, PartitionWindow
from faults.history import ChannelEvent, ChannelTally, Delivery, corrupt_bytes
from bus.declare import FieldError
from tests.faults.history_check import history_violations


def in_flight(ch) -> int:
    """Scheduled copies not yet delivered (the history's open operations): the reference counts
    them, the channel holds them in its heap of batches (``AcousticChannel._push``)."""
    return ch.in_flight if hasattr(ch, "in_flight") else sum(len(item[4]) for item in ch._pending)


DT = 0.1
#: packets of the rate tests: 25,000 (their 4-sigma bounds widen by 2); 100,000 with AUVSWARM_FULL=1
PACKETS = 100_000 if os.environ.get("AUVSWARM_FULL") == "1" else 25_000


def pkt(sender: int, seq: int, t: float) -> Packet:
    return Packet(sender=sender, seq=seq, t_sent=t, p=(0.0, 0.0), v=(0.0, 0.0), capability=1.0,
                  r_sense_m=600.0, workload=1.0, ratio=1.0)


def ring(n: int, radius: float = 500.0) -> np.ndarray:
    a = np.arange(n) * 2 * np.pi / n
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)


def run_world(params: ChannelParams, n: int, ticks: int, seed, *, size: int = 64, kill=None, history: bool = True):
    """A minimal world loop following the timing convention (``seed``: an int or a
    Generator); returns the channel, the full history and the inboxes."""
    ch = AcousticChannel(params, n, np.random.default_rng(seed), step_s=DT, history=history)
    history: list[ChannelEvent] = []
    inboxes: list[list[Delivery]] = []
    for k in range(ticks):
        t = k * DT
        if kill and k in kill:
            agent, alive = kill[k]
            ch.set_alive(agent, alive)
        deliveries, events = ch.deliver(t)
        history += events
        inboxes.append(deliveries)
        pos = ring(n) + 3.0 * k * DT
        for i in range(n):
            if ch.may_transmit(i, t):
                history += ch.send(pkt(i, k, t), size, t, pos)
    return ch, history, inboxes


FAULTY = ChannelParams(propagation=True, bitrate_bps=4800.0, preamble_s=0.05, latency_s=0.3, jitter_s=0.2,
                       dropout=0.2, burst_len=3.0, range_model="snr", range_m=900.0, duplicate=0.1,
                       reorder=0.1, corrupt=0.05,
                       partitions=(PartitionWindow(t_start_s=2.0, t_end_s=4.0, groups=((0, 1),)),))


# ---- determinism ---------------------------------------------------------------------

def first_difference(a: list, b: list) -> str:
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return f"event {i} differs:\n  {x}\n  {y}"
    return f"histories have different lengths {len(a)} and {len(b)}"


def test_same_seed_same_history_and_first_difference_is_reported():
    _, h1, _ = run_world(FAULTY, 5, 80, seed=7, kill={30: (3, False), 50: (3, True)})
    _, h2, _ = run_world(FAULTY, 5, 80, seed=7, kill={30: (3, False), 50: (3, True)})
    assert h1 == h2, first_difference(h1, h2)
    kinds = {e.kind for e in h1}
    reasons = {e.reason for e in h1 if e.kind == "drop"}
    assert kinds == {"send", "deliver", "drop"}
    assert {"burst", "snr", "partition", "dead_receiver"} <= reasons
    _, h3, _ = run_world(FAULTY, 5, 80, seed=8)
    assert h1 != h3


def history_sha256(params: ChannelParams, n: int, ticks: int, seed: int, kill=None) -> str:
    """sha256 of every event and every delivery (values, float reprs) of a ``run_world``."""
    _, history, inboxes = run_world(params, n, ticks, seed, kill=kill)
    rows = [tuple(e) for e in history]
    rows += [(d.receiver, d.sender, d.seq, d.t_sent, d.t_deliver, d.age, d.corrupt, d.copy, d.reordered,
              d.corrupt_seed) for box in inboxes for d in box]
    return hashlib.sha256(repr(rows).encode()).hexdigest()


CLIFF_TDMA = ChannelParams(range_model="logistic", range_m=600.0, cliff_width_m=80.0, dropout=0.1, latency_s=0.15,
                           jitter_s=0.1, duplicate=0.3, reorder=0.3, corrupt=0.2, schedule="tdma", slot_s=0.1)
# Every random draw in the order of the module docstring: a change of either digest means
# the channel's behaviour changed (a refactor keeps them; the implementation before the
# rewrite for readability gave the same values)
PINNED_HISTORIES = {
    "faulty": (FAULTY, 5, "4127eab02fd71320589523bb6f07c6c01797a7517a05390b7795f9d77e1aa412"),
    "cliff+tdma": (CLIFF_TDMA, 5, "ec8a2c7fe6431f9051bd443266bce4dde6444a27dcdf861b25118870dd787f55"),
}


@pytest.mark.parametrize("name", sorted(PINNED_HISTORIES))
def test_history_is_pinned(name):
    params, n, digest = PINNED_HISTORIES[name]
    assert history_sha256(params, n, 120, seed=11, kill={30: (3, False), 50: (3, True), 70: (0, False)}) == digest


def test_fixed_number_of_draws_per_send_whatever_the_outcome():
    rngs = []
    for params in (ChannelParams(), ChannelParams(dropout=1.0), ChannelParams(range_model="hard", range_m=1.0),
                   ChannelParams(duplicate=1.0, reorder=1.0, corrupt=1.0, jitter_s=1.0)):
        rng = np.random.default_rng(3)
        ch = AcousticChannel(params, 4, rng)
        for k in range(10):
            ch.send(pkt(k % 4, k, k * DT), 50, k * DT, ring(4))
        rngs.append(rng.bit_generator.state)
    assert all(s == rngs[0] for s in rngs)
    ref = np.random.default_rng(3)
    ref.random((10, 4, DRAWS_PER_RECEIVER))
    assert ref.bit_generator.state == rngs[0]


# ---- the paper's perfect channel and the timing convention ---------------------------

def test_perfect_channel_delivers_everything_at_the_next_tick():
    n, ticks = 5, 30
    _, history, inboxes = run_world(ChannelParams(), n, ticks, seed=0)
    assert not [e for e in history if e.kind == "drop"]
    assert inboxes[0] == []
    for k in range(1, ticks):
        got = inboxes[k]
        assert len(got) == n * (n - 1)
        assert {(d.sender, d.receiver) for d in got} == {(i, j) for i in range(n) for j in range(n) if i != j}
        assert all(d.seq == k - 1 for d in got)  # sent at tick k-1, seen at tick k, not later
        assert all(d.age == pytest.approx(DT) and not d.corrupt and d.copy == 0 for d in got)


def test_packet_sent_at_tick_k_is_not_in_tick_k_inbox():
    ch = AcousticChannel(ChannelParams(), 3, np.random.default_rng(0))
    assert ch.deliver(0.0) == ([], [])
    ch.send(pkt(0, 0, 0.0), 10, 0.0, ring(3))
    got, _ = ch.deliver(DT)
    assert [(d.receiver, d.t_deliver, d.age) for d in got] == [(1, 0.0, DT), (2, 0.0, DT)]


def test_delay_of_exactly_one_step_lands_on_the_next_tick_despite_rounding():
    ch = AcousticChannel(ChannelParams(latency_s=0.1), 2, np.random.default_rng(0))
    t_send = 0.2  # 0.2 + 0.1 = 0.30000000000000004 > 3 * 0.1
    ch.send(pkt(0, 0, t_send), 10, t_send, ring(2))
    got, _ = ch.deliver(3 * 0.1)
    assert len(got) == 1


# ---- loss ---------------------------------------------------------------------------

def test_independent_loss_rate_matches_dropout():
    n_pkt, p = PACKETS, 0.3
    ch = AcousticChannel(ChannelParams(dropout=p), 2, np.random.default_rng(11))
    pos = ring(2)
    drops = 0
    for k in range(n_pkt):
        ev = ch.send(pkt(0, k, 0.0), 10, 0.0, pos)
        drops += len(ev) - 1
        assert all(e.reason == "loss" for e in ev[1:])
    sigma = math.sqrt(p * (1 - p) / n_pkt)
    assert abs(drops / n_pkt - p) < 4 * sigma  # 4-sigma: 0.0058 at 100,000 packets, 0.012 at 25,000


def _loss_sequence(params: ChannelParams, n_pkt: int, seed: int) -> np.ndarray:
    ch = AcousticChannel(params, 2, np.random.default_rng(seed))
    pos = ring(2)
    lost = np.zeros(n_pkt, dtype=bool)
    for k in range(n_pkt):
        ev = ch.send(pkt(0, k, 0.0), 10, 0.0, pos)
        lost[k] = len(ev) > 1
    return lost


def test_gilbert_elliott_mean_burst_length_and_stationary_loss():
    n_pkt, d, b = PACKETS, 0.2, 4.0
    lost = _loss_sequence(ChannelParams(dropout=d, burst_len=b), n_pkt, seed=5)
    # Stationary loss: the Markov chain has lag-1 correlation rho = 1 - p - r, which
    # inflates the variance of the mean by (1 + rho) / (1 - rho).
    r = 1 / b
    p = d * r / (1 - d)
    rho = 1 - p - r
    sigma = math.sqrt(d * (1 - d) / n_pkt * (1 + rho) / (1 - rho))
    assert abs(lost.mean() - d) < 4 * sigma  # 4-sigma: 0.0118 at 100,000 packets
    # Burst (loss run) lengths are geometric with mean 1/r = b and sd sqrt(1-r)/r.
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    sigma_b = math.sqrt(1 - r) / r / math.sqrt(len(runs))
    assert abs(runs.mean() - b) < 4 * sigma_b  # 4-sigma: about 0.2 packets
    # Independent loss with the same rate has mean run 1 / (1 - d) = 1.25.
    runs_iid = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], _loss_sequence(
        ChannelParams(dropout=d), 20_000, 6).astype(int), [0]])) != 0))[::2]
    assert runs_iid.mean() < 1.5


def test_gilbert_elliott_infeasible_dropout_is_rejected():
    with pytest.raises(FieldError) as err:
        AcousticChannel(ChannelParams(dropout=0.9, burst_len=2.0), 3, np.random.default_rng(0))
    assert str(err.value) == ("faults.channel.dropout: expected <= burst_len / (1 + burst_len) = 0.666667 for "
                              "Gilbert-Elliott bursts with burst_len = 2 (a good run lasts at least one packet), "
                              "or 1, found 0.9")
    lost = _loss_sequence(ChannelParams(dropout=1.0, burst_len=2.0), 100, 0)
    assert lost.all()


def test_hard_range_cutoff_is_exact_at_the_boundary():
    ch = AcousticChannel(ChannelParams(range_model="hard", range_m=1000.0), 4, np.random.default_rng(0))
    pos = np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, -1000.0], [1000.0 + 1e-9, 0.0]])
    ev = ch.send(pkt(0, 0, 0.0), 10, 0.0, pos)
    assert [(e.receiver, e.reason) for e in ev if e.kind == "drop"] == [(3, "range")]
    got, _ = ch.deliver(DT)
    assert [d.receiver for d in got] == [1, 2]


def test_range_zero_with_hard_model_is_unlimited():
    ch = AcousticChannel(ChannelParams(range_model="hard", range_m=0.0), 2, np.random.default_rng(0))
    assert len(ch.send(pkt(0, 0, 0.0), 10, 0.0, np.array([[0.0, 0.0], [1e7, 0.0]]))) == 1


SNR_KW = dict(f_khz=25.0, source_level_db=170.0, bandwidth_hz=5000.0)


def test_snr_model_is_calibrated_to_half_per_at_range_and_is_a_monotone_cliff():
    bits = 8 * 64
    pen = acoustics.snr_penalty_db(2000.0, bits, **SNR_KW)
    d = np.linspace(0.0, 4000.0, 401)
    per = acoustics.per_at_snr_db(acoustics.snr_db(d, penalty_db=pen, **SNR_KW), bits)
    assert float(acoustics.per_at_snr_db(acoustics.snr_db(2000.0, penalty_db=pen, **SNR_KW), bits)) == \
        pytest.approx(0.5, abs=1e-9)
    assert np.all(np.diff(per) >= 0)
    assert per[d <= 1500].max() < 1e-3 and per[d >= 2500].min() > 0.999  # a cliff, not a line


def test_snr_and_logistic_channel_lose_half_at_range_m():
    n_pkt = PACKETS // 5
    for params in (ChannelParams(range_model="snr", range_m=1500.0, snr_ref_bytes=40),
                   ChannelParams(range_model="logistic", range_m=1500.0, cliff_width_m=30.0)):
        ch = AcousticChannel(params, 3, np.random.default_rng(2))
        pos = np.array([[0.0, 0.0], [1500.0, 0.0], [0.0, 500.0]])
        drops = {1: 0, 2: 0}
        for k in range(n_pkt):
            for e in ch.send(pkt(0, k, 0.0), 40, 0.0, pos)[1:]:
                assert e.reason == "snr"
                drops[e.receiver] += 1
        assert abs(drops[1] / n_pkt - 0.5) < 4 * math.sqrt(0.25 / n_pkt)  # 4-sigma: 0.014 at 20,000 packets
        assert drops[2] == 0  # well inside the range: PER ~ 0


def test_logistic_per_is_half_at_range():
    assert float(acoustics.logistic_per(800.0, 800.0, 20.0)) == 0.5
    assert float(acoustics.logistic_per(820.0, 800.0, 20.0)) == pytest.approx(1 / (1 + math.exp(-1)))


# ---- delay ---------------------------------------------------------------------------

def test_delay_is_latency_plus_distance_over_1500_plus_air_time():
    params = ChannelParams(propagation=True, bitrate_bps=4800.0, preamble_s=0.2, latency_s=1.5)
    ch = AcousticChannel(params, 3, np.random.default_rng(0))
    pos = np.array([[100.0, 100.0], [1600.0, 100.0], [100.0, 3100.0]])
    t_send = 12.3
    ch.send(pkt(0, 0, t_send), 64, t_send, pos)
    got, _ = ch.deliver(100.0)
    air = 0.2 + 8 * 64 / 4800.0
    assert [d.receiver for d in got] == [1, 2]
    assert got[0].t_deliver - t_send == pytest.approx(1.5 + 1500.0 / 1500.0 + air, abs=1e-12)
    assert got[1].t_deliver - t_send == pytest.approx(1.5 + 3000.0 / 1500.0 + air, abs=1e-12)
    assert got[0].age == pytest.approx(100.0 - t_send)


def test_copies_are_not_released_before_t_deliver():
    ch = AcousticChannel(ChannelParams(latency_s=0.35), 2, np.random.default_rng(0))
    ch.send(pkt(0, 0, 0.0), 10, 0.0, ring(2))
    assert ch.deliver(0.3)[0] == [] and in_flight(ch) == 1
    assert len(ch.deliver(0.4)[0]) == 1 and in_flight(ch) == 0


# ---- schedules -----------------------------------------------------------------------

def transmit_ticks(params: ChannelParams, n: int, ticks: int) -> dict[int, list[int]]:
    ch = AcousticChannel(params, n, np.random.default_rng(0), step_s=DT)
    return {i: [k for k in range(ticks) if ch.may_transmit(i, k * DT)] for i in range(n)}


def test_tdma_gives_each_agent_its_slot_once_per_cycle():
    n, slot = 5, 1.0
    got = transmit_ticks(ChannelParams(schedule="tdma", slot_s=slot), n, 200)  # 20 s = 4 cycles
    for i in range(n):
        assert got[i] == [round((m * n * slot + i * slot) / DT) for m in range(4)]


def test_period_schedule_gives_each_opportunity_to_exactly_one_tick():
    got = transmit_ticks(ChannelParams(schedule="period", period_s=0.5), 2, 100)
    assert got[0] == got[1] == list(range(0, 100, 5))
    got = transmit_ticks(ChannelParams(schedule="period", period_s=0.25), 1, 100)
    # opportunities 0, 0.25, ..., 9.75 -> ticks ceil(m * 2.5)
    assert got[0] == [math.ceil(m * 2.5 - 1e-9) for m in range(40)]


def test_every_step_schedule_always_transmits():
    assert all(len(v) == 30 for v in transmit_ticks(ChannelParams(), 3, 30).values())


# ---- duplicates, reordering, corruption ------------------------------------------------

def test_duplicate_reorder_corrupt_rates():
    n_pkt, dup, reo, cor = 20_000, 0.1, 0.2, 0.05
    params = ChannelParams(duplicate=dup, reorder=reo, corrupt=cor, reorder_hold_s=1.0, duplicate_delay_s=0.5)
    ch = AcousticChannel(params, 2, np.random.default_rng(9))
    pos = ring(2)
    for k in range(n_pkt):
        ch.send(pkt(0, k, k * DT), 10, k * DT, pos)
    got, _ = ch.deliver(1e9)
    originals = [d for d in got if d.copy == 0]
    copies = [d for d in got if d.copy == 1]
    assert len(originals) == n_pkt

    def close(count, n, p):
        return abs(count / n - p) < 4 * math.sqrt(p * (1 - p) / n)  # 4-sigma

    assert close(len(copies), n_pkt, dup)
    assert close(sum(d.reordered for d in originals), n_pkt, reo)
    assert close(sum(d.corrupt for d in got), len(got), cor)
    # held copies arrive after later packets: reordering is observable in arrival order
    arrival_seqs = [d.seq for d in originals]
    assert sum(a > b for a, b in zip(arrival_seqs, arrival_seqs[1:])) > 0.5 * reo * n_pkt
    first = {d.seq: d.t_deliver for d in originals}
    assert all(0.0 <= d.t_deliver - first[d.seq] <= 0.5 + 1e-12 for d in copies)


def test_corrupt_bytes_always_changes_the_data_and_is_reproducible():
    rng = np.random.default_rng(0)
    for size in (1, 2, 5, 64, 300):
        data = bytes(range(256))[:size] if size <= 256 else bytes(size)
        for _ in range(200):
            out = corrupt_bytes(data, rng)
            assert len(out) == len(data) and out != data
            assert sum(a != b for a, b in zip(out, data)) <= 4
    assert corrupt_bytes(b"", rng) == b""
    d = Delivery(1, 0, 0, None, 0.0, 0.0, 0.0, corrupt=True, corrupt_seed=42)
    assert d.corrupted(b"hello world") == d.corrupted(b"hello world") != b"hello world"
    assert dataclasses.replace(d, corrupt=False).corrupted(b"abc") == b"abc"


# ---- partitions ------------------------------------------------------------------------

def test_partition_cuts_exactly_the_cross_group_pairs_inside_the_window():
    n = 5
    params = ChannelParams(partitions=(PartitionWindow(t_start_s=1.0, t_end_s=2.0, groups=((0, 1),)),
                                       PartitionWindow(t_start_s=3.0, t_end_s=4.0, groups=((0,), (1, 2)))))
    ch = AcousticChannel(params, n, np.random.default_rng(0))
    side = {0: 0, 1: 0, 2: 1, 3: 1, 4: 1}
    side2 = {0: 0, 1: 1, 2: 1, 3: 2, 4: 2}
    for t in (0.0, 0.9, 1.0, 1.5, 1.999, 2.0, 2.5, 3.0, 3.5, 4.0):
        for s in range(n):
            drops = {e.receiver for e in ch.send(pkt(s, 0, t), 10, t, ring(n)) if e.kind == "drop"}
            if 1.0 <= t < 2.0:
                expect = {r for r in range(n) if side[r] != side[s]}
            elif 3.0 <= t < 4.0:
                expect = {r for r in range(n) if side2[r] != side2[s]}
            else:
                expect = set()
            assert drops == expect, (t, s)


@pytest.mark.parametrize("window, message", [
    (PartitionWindow(t_start_s=1.0, t_end_s=1.0, groups=((0,),)),
     "faults.channel.partitions[0].t_end_s: expected > t_start_s = 1, found 1.0"),
    (PartitionWindow(t_start_s=0.0, t_end_s=1.0, groups=((0, 1), (1, 2))),
     "faults.channel.partitions[0].groups[1][0]: expected each agent in one group only (already in groups[0]), "
     "found 1"),
    (PartitionWindow(t_start_s=0.0, t_end_s=1.0, groups=((0, 5),)),
     "faults.channel.partitions[0].groups[0][1]: expected an agent index in [0, 4], found 5"),
    (PartitionWindow(t_start_s=0.0, t_end_s=1.0, groups=[[0]]),
     "faults.channel.partitions[0].groups: expected a tuple of tuples of agent indices, found [[0]]"),
])
def test_partition_validation(window, message):
    with pytest.raises(FieldError) as err:
        AcousticChannel(ChannelParams(partitions=(window,)), 5, np.random.default_rng(0))
    assert str(err.value) == message


# ---- dead agents ------------------------------------------------------------------------

def test_dead_receiver_gets_nothing_and_in_flight_copies_are_dropped():
    ch = AcousticChannel(ChannelParams(latency_s=1.0), 3, np.random.default_rng(0))
    ch.set_alive(2, False)
    ev = ch.send(pkt(0, 0, 0.0), 10, 0.0, ring(3))
    assert [(e.kind, e.receiver, e.reason) for e in ev] == [("send", -1, ""), ("drop", 2, "dead_receiver")]
    ch.set_alive(2, True)
    ch.send(pkt(0, 1, 0.5), 10, 0.5, ring(3))
    ch.set_alive(1, False)  # dies with copies in flight
    got, events = ch.deliver(2.0)
    assert [(d.receiver, d.seq) for d in got] == [(2, 1)]
    assert [(e.kind, e.receiver, e.seq, e.reason) for e in events] == [
        ("drop", 1, 0, "dead_receiver"), ("drop", 1, 1, "dead_receiver"), ("deliver", 2, 1, "")]
    assert events[0].age == 2.0 and events[0].t_deliver == 1.0


def test_dead_sender_reaches_nobody():
    ch = AcousticChannel(ChannelParams(), 3, np.random.default_rng(0))
    ch.set_alive(0, False)
    assert [e.reason for e in ch.send(pkt(0, 0, 0.0), 10, 0.0, ring(3))] == ["", "dead_sender", "dead_sender"]


# ---- ordering and argument errors --------------------------------------------------------

def test_deliveries_are_sorted_by_t_deliver_sender_seq():
    params = ChannelParams(jitter_s=0.7, propagation=True, reorder=0.3, duplicate=0.3)
    _, _, inboxes = run_world(params, 6, 60, seed=4)
    for got in inboxes:
        keys = [(d.t_deliver, d.sender, d.seq, d.receiver, d.copy) for d in got]
        assert keys == sorted(keys)


def test_bad_arguments_are_rejected_with_named_fields():
    ch = AcousticChannel(ChannelParams(), 3, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"^packet.sender: expected an agent index in \[0, 2\], found 3$"):
        ch.send(pkt(3, 0, 0.0), 10, 0.0, ring(3))
    with pytest.raises(ValueError, match=r"^positions: expected shape \(3, 2\), found \(2, 2\)$"):
        ch.send(pkt(0, 0, 0.0), 10, 0.0, ring(2))
    with pytest.raises(ValueError, match=r"^size_bytes: expected an integer >= 0, found -1$"):
        ch.send(pkt(0, 0, 0.0), -1, 0.0, ring(3))
    for sender in (True, -1):
        with pytest.raises(ValueError, match=rf"^packet.sender: expected an agent index in \[0, 2\], found {sender}$"):
            ch.send(pkt(sender, 0, 0.0), 10, 0.0, ring(3))
    with pytest.raises(ValueError, match=r"^size_bytes: expected an integer >= 0, found 1.0$"):
        ch.send(pkt(0, 0, 0.0), 1.0, 0.0, ring(3))
    with pytest.raises(ValueError, match=r"^t_send: expected a finite time in s, found nan$"):
        ch.send(pkt(0, 0, 0.0), 10, math.nan, ring(3))
    with pytest.raises(ValueError, match=r"^agent: expected an agent index in \[0, 2\], found 3$"):
        ch.may_transmit(3, 0.0)
    assert in_flight(ch) == 0  # nothing was scheduled by a rejected call
    ch.send(pkt(np.int64(1), 0, 0.0), np.int32(10), 0.0, ring(3).tolist())  # numpy integers, nested lists
    assert in_flight(ch) == 2
    with pytest.raises(TypeError):
        ChannelParams(dropuot=0.1)  # misspelt keys are not ignored
    with pytest.raises(TypeError, match="rng: expected a numpy.random.Generator"):
        AcousticChannel(ChannelParams(), 3, np.random.SeedSequence(0))


@pytest.mark.parametrize("params, message", [
    (ChannelParams(dropout=1.5), "faults.channel.dropout: expected a number in [0, 1], found 1.5"),
    (ChannelParams(dropout=math.nan), "faults.channel.dropout: expected a number in [0, 1], found nan"),
    (ChannelParams(range_model="sonar"),
     "faults.channel.range_model: expected one of 'none', 'hard', 'snr', 'logistic', found 'sonar'"),
    (ChannelParams(schedule="tdma"), "faults.channel.slot_s: expected > 0 with schedule = 'tdma', found 0.0"),
    (ChannelParams(schedule="period"), "faults.channel.period_s: expected > 0 with schedule = 'period', found 0.0"),
    (ChannelParams(range_model="snr"), "faults.channel.range_m: expected > 0 with range_model = 'snr', found 0.0"),
    (ChannelParams(propagation=1), "faults.channel.propagation: expected a boolean, found 1"),
    (ChannelParams(sound_speed_mps=0.0), "faults.channel.sound_speed_mps: expected a finite number > 0, found 0.0"),
])
def test_channel_params_validation_messages(params, message):
    with pytest.raises(FieldError) as err:
        AcousticChannel(params, 3, np.random.default_rng(0))
    assert str(err.value) == message


# ---- physics helpers ------------------------------------------------------------------

def test_thorp_path_loss_and_noise_match_hand_values():
    f = 10.0
    thorp = 0.11 * f**2 / (1 + f**2) + 44 * f**2 / (4100 + f**2) + 2.75e-4 * f**2 + 0.003
    assert float(acoustics.thorp_absorption_db_per_km(f)) == pytest.approx(thorp, rel=1e-12)
    assert thorp == pytest.approx(1.187, abs=1e-3)
    assert float(acoustics.path_loss_db(2000.0, f)) == pytest.approx(15 * math.log10(2000) + 2 * thorp)
    comps = [17 - 30 * 1, 40 + 26 * 1 - 60 * math.log10(10.03), 50 + 20 * 1 - 40 * math.log10(10.4), -15 + 20]
    expect = 10 * math.log10(sum(10 ** (c / 10) for c in comps))
    assert float(acoustics.noise_psd_db(f, 0.5, 0.0)) == pytest.approx(expect, rel=1e-12)
    # The notes' ~12 dB SNR drop from 1 km to 2 km at typical frequencies (here 25 kHz):
    drop = float(acoustics.snr_db(1000.0, **SNR_KW) - acoustics.snr_db(2000.0, **SNR_KW))
    assert 10.0 < drop < 12.0


def test_ber_per_and_inverse():
    assert float(acoustics.bpsk_ber(0.0)) == 0.5
    assert float(acoustics.packet_error_rate(1e-12, 1000)) == pytest.approx(1e-9, rel=1e-6)
    for per in (0.01, 0.5, 0.9):
        assert float(acoustics.per_at_snr_db(acoustics.snr_for_per_db(per, 512), 512)) == pytest.approx(per)


# ---- properties ------------------------------------------------------------------------

coord = st.floats(-3000.0, 3000.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(latency=st.floats(0.0, 5.0), jitter=st.floats(0.0, 2.0), prop=st.booleans(),
       bitrate=st.sampled_from([0.0, 80.0, 4800.0]), size=st.integers(0, 300),
       dropout=st.floats(0.0, 0.5), dup=st.floats(0.0, 0.5), reo=st.floats(0.0, 0.5),
       n=st.integers(2, 6), sends=st.lists(st.tuples(st.integers(0, 5), st.floats(0.0, 20.0)), min_size=1,
                                           max_size=12),
       xy=st.lists(st.tuples(coord, coord), min_size=6, max_size=6), seed=st.integers(0, 2**32 - 1))
def test_delay_and_ordering_invariants(latency, jitter, prop, bitrate, size, dropout, dup, reo, n, sends, xy, seed):
    params = ChannelParams(latency_s=latency, jitter_s=jitter, propagation=prop, bitrate_bps=bitrate,
                           dropout=dropout, duplicate=dup, reorder=reo, reorder_hold_s=1.0)
    ch = AcousticChannel(params, n, np.random.default_rng(seed))
    pos = np.array(xy[:n])
    outcome: dict[tuple[int, int, int], str] = {}
    sent_at = {}
    for seq, (s, t) in enumerate(sorted(sends, key=lambda x: x[1])):
        s %= n
        sent_at[seq] = (s, t)
        ev = ch.send(pkt(s, seq, t), size, t, pos)
        assert ev[0].kind == "send" and ev[0].receiver == -1
        for e in ev[1:]:
            outcome[(s, seq, e.receiver)] = "drop"
    delivered: list[Delivery] = []
    for t in np.arange(0.0, 80.0, 0.5):  # longest flight: 30 s air + 20 s + 15 s
        got, events = ch.deliver(float(t))
        assert [(e.kind, e.receiver, e.seq, e.copy) for e in events] == \
            [("deliver", d.receiver, d.seq, d.copy) for d in got]
        keys = [(d.t_deliver, d.sender, d.seq, d.receiver, d.copy) for d in got]
        assert keys == sorted(keys)
        for d in got:
            # age >= -1e-9: deliver(t) releases up to t + 1e-9, and this loop may call deliver
            # before a (tiny) send time, which a world never does
            assert d.t_deliver <= t + 1e-9 and d.age == pytest.approx(t - d.t_sent) and d.age >= -1e-9
        delivered += got
    assert in_flight(ch) == 0
    air = (8 * size / bitrate) if bitrate > 0 else 0.0
    seen = set()
    for d in delivered:
        key = (d.sender, d.seq, d.receiver, d.copy)
        assert key not in seen and (d.sender, d.seq, d.receiver) not in outcome
        seen.add(key)
        s, t = sent_at[d.seq]
        dist = float(np.hypot(*(pos[d.receiver] - pos[s])))
        lo = t + latency + (dist / 1500.0 if prop else 0.0) + air
        hi = lo + jitter + (1.0 if d.reordered else 0.0) + (0.5 if d.copy else 0.0)
        assert lo - 1e-9 <= d.t_deliver <= hi + 1e-9
    # every receiver copy accounted for exactly once: dropped, or delivered as copy 0
    for seq, (s, _) in sent_at.items():
        for r in range(n):
            if r != s:
                assert ((s, seq, r) in outcome) != ((s, seq, r, 0) in seen)


@settings(max_examples=40, deadline=None)
@given(latency=st.floats(0.0, 0.5), jitter=st.floats(0.0, 0.5), prop=st.booleans(), dropout=st.floats(0.0, 0.4),
       burst=st.sampled_from([1.0, 1.5, 4.0]), dup=st.floats(0.0, 1.0), reo=st.floats(0.0, 1.0),
       corrupt=st.floats(0.0, 1.0), model=st.sampled_from(["none", "hard", "snr", "logistic"]),
       cut=st.booleans(), n=st.integers(1, 6), seed=st.integers(0, 2**32 - 1))
def test_random_faults_give_a_valid_history_with_only_the_configured_drop_reasons(
        latency, jitter, prop, dropout, burst, dup, reo, corrupt, model, cut, n, seed):
    if burst > 1.0:
        dropout = min(dropout, burst / (1.0 + burst))
    params = ChannelParams(latency_s=latency, jitter_s=jitter, propagation=prop, dropout=dropout, burst_len=burst,
                           duplicate=dup, reorder=reo, corrupt=corrupt, range_model=model,
                           range_m=0.0 if model == "none" else 800.0,
                           partitions=(PartitionWindow(1.0, 2.0, ((0,),)),) if cut else ())
    rng = np.random.default_rng(seed)
    _, history, inboxes = run_world(params, n, 40, rng, kill={15: (n - 1, False), 25: (n - 1, True)})
    assert history_violations(history) == []
    delivered = [e for e in history if e.kind == "deliver"]
    assert [(e.sender, e.seq, e.receiver, e.copy) for e in delivered] == \
        [(d.sender, d.seq, d.receiver, d.copy) for box in inboxes for d in box]
    bursty = burst > 1.0 and dropout > 0.0
    allowed = {"dead_sender", "dead_receiver"}
    allowed |= {"partition"} if cut and n > 1 else set()
    allowed |= {"none": set(), "hard": {"range"}, "snr": {"snr"}, "logistic": {"snr"}}[model]
    allowed |= ({"burst"} if bursty else {"loss"}) if dropout > 0.0 else set()
    assert {e.reason for e in history if e.kind == "drop"} <= allowed
    if not corrupt:
        assert not any(d.corrupt for box in inboxes for d in box)
    if not dup:
        assert not any(d.copy for box in inboxes for d in box)
    # the stream advanced by the fixed draws: the GE start, then n x 11 per send
    ref = np.random.default_rng(seed)
    if bursty:
        ref.random((n, n))
    ref.random((sum(e.kind == "send" for e in history), n, DRAWS_PER_RECEIVER))
    assert rng.bit_generator.state == ref.bit_generator.state


# ---- history checker -------------------------------------------------------------------

def test_recorded_history_satisfies_the_model():
    _, history, _ = run_world(FAULTY, 5, 80, seed=3, kill={20: (1, False), 40: (1, True)})
    assert history_violations(history) == []


def test_history_checker_reports_tampering():
    _, history, _ = run_world(ChannelParams(latency_s=0.25), 3, 10, seed=0)
    deliver = next(i for i, e in enumerate(history) if e.kind == "deliver")
    e = history[deliver]
    n = len(history)
    assert f"event {n}.kind: expected no second outcome for copy {(e.sender, e.seq, e.t_sent, e.receiver, 0)} " \
        "(first: deliver), found 'deliver'" in history_violations(history + [e])
    early = e._replace(t=e.t_deliver - 0.1, age=e.t_deliver - 0.1 - e.t_sent)
    assert f"event {deliver}.t: expected >= t_deliver = {e.t_deliver} (not delivered before t_deliver), " \
        f"found {early.t!r}" in history_violations(history[:deliver] + [early])
    orphan = e._replace(seq=999)
    assert f"event {n}.seq: expected a packet that was sent (never sent: {(e.sender, 999, e.t_sent)}), found 999" \
        in history_violations(history + [orphan])
    backwards = history[0]._replace(t=-1.0, t_sent=-1.0)
    assert history_violations(history + [backwards]) == [
        f"event {n}.t: expected >= {history[-1].t} (the time of an earlier event), found -1.0"]
    assert history_violations([e._replace(kind="lost")]) == [
        "event 0.kind: expected one of 'send', 'deliver', 'drop', found 'lost'"]


# ---- the vectorised channel equals the one-receiver-at-a-time reference -------------------

def _replay(ch, script) -> list[tuple[list, list, int]]:
    """Run ``script`` ((kind, args) steps) on ``ch``; per step its events, its deliveries (as
    tuples) and the copies in flight after it."""
    out = []
    for kind, args in script:
        events, got = [], []
        if kind == "alive":
            ch.set_alive(*args)
        elif kind == "send":
            sender, seq, t, size, pos = args
            events = ch.send(pkt(sender, seq, t), size, t, pos)
        elif kind == "send_many":  # the reference has no send_many: one send after another
            sends, t, pos = args
            many = getattr(ch, "send_many", None)
            if many is not None:
                events = many([pkt(s, q, t) for s, q, _ in sends], [z for _, _, z in sends], t, pos)
            else:
                events = [e for s, q, z in sends for e in ch.send(pkt(s, q, t), z, t, pos)]
        else:
            delivered, events = ch.deliver(args)
            got = [(d.receiver, d.sender, d.seq, d.t_sent, d.t_deliver, d.age, d.corrupt, d.copy, d.reordered,
                    d.corrupt_seed, d.packet.seq) for d in delivered]
        out.append((list(events), got, in_flight(ch)))
    return out


def _trace(ch, script, n: int) -> list:
    """Run ``script`` on ``ch``; every event and delivery as reprs, in order."""
    out = []
    for events, got, n_open in _replay(ch, script):
        out += [repr(tuple(e)) for e in events]
        out += [repr(d) for d in got]
        out.append(n_open)
    return out


SCRIPTED = dict(
    latency=st.sampled_from([0.0, 0.1, 0.35]), jitter=st.sampled_from([0.0, 0.3]), prop=st.booleans(),
    bitrate=st.sampled_from([0.0, 4800.0]), dropout=st.sampled_from([0.0, 0.2, 1.0]),
    burst=st.sampled_from([1.0, 3.0]), dup=st.sampled_from([0.0, 0.5, 1.0]),
    dup_delay=st.sampled_from([0.0, 0.5]), reo=st.sampled_from([0.0, 0.4]), corrupt=st.sampled_from([0.0, 0.3]),
    model=st.sampled_from(["none", "hard", "snr", "logistic"]), cut=st.booleans(), n=st.integers(1, 7),
    steps=st.lists(st.tuples(st.sampled_from(["send", "send", "send_many", "deliver", "alive"]), st.integers(0, 6),
                             st.integers(0, 3), st.integers(0, 200)), max_size=40),
    seed=st.integers(0, 2**32 - 1))


def _scripted(latency, jitter, prop, bitrate, dropout, burst, dup, dup_delay, reo, corrupt, model, cut, n, steps):
    """The channel parameters and the script of ``SCRIPTED``'s draws."""
    if burst > 1.0 and dropout < 1.0:
        dropout = min(dropout, burst / (1.0 + burst))
    params = ChannelParams(latency_s=latency, jitter_s=jitter, propagation=prop, bitrate_bps=bitrate, dropout=dropout,
                           burst_len=burst, duplicate=dup, duplicate_delay_s=dup_delay, reorder=reo, corrupt=corrupt,
                           range_model=model, range_m=0.0 if model == "none" else 500.0,
                           partitions=(PartitionWindow(0.5, 2.0, ((0, n - 1),)),) if cut and n > 1 else ())
    pos = ring(n)  # radius 500: the receiver opposite agent 0 is at 1000 m, on the ring's chord lengths
    pos[n // 2] = pos[0] + (500.0, 0.0)  # one receiver exactly on the 500 m cutoff of agent 0
    script, t = [], 0.0
    for kind, a, b, c in steps:
        if kind == "send":
            script.append(("send", (a % n, b, t, c, pos + 0.01 * c)))  # seq b: reused by design
        elif kind == "send_many":  # a tick's packets at once; a sender twice when a > 3
            sends = [(s, b, c + s) for s in range(n) if (s + c) % 3] + ([(0, b + 1, c)] if a > 3 else [])
            script.append(("send_many", (sends, t, pos + 0.01 * c)))
        elif kind == "deliver":
            t += 0.05 * (b + 1)
            script.append(("deliver", t))
        else:
            script.append(("alive", (a % n, bool(b % 2))))
    script.append(("deliver", t + 100.0))
    return params, script


@settings(max_examples=150, deadline=None)
@given(**SCRIPTED)
def test_vectorised_channel_equals_the_reference_event_for_event(seed, **kw):
    """Every event, every delivery and the random stream of ``AcousticChannel`` against the
    scalar ``tests/faults/reference_channel.py``: ties in t_deliver (zero delays, a zero
    duplicate delay, a sender reusing a seq), receivers exactly on the hard cutoff, kills."""
    from tests.faults.reference_channel import ReferenceChannel

    params, script = _scripted(**kw)
    n = kw["n"]
    rng_new, rng_ref = np.random.default_rng(seed), np.random.default_rng(seed)
    new = _trace(AcousticChannel(params, n, rng_new, step_s=DT), script, n)
    ref = _trace(ReferenceChannel(params, n, rng_ref, step_s=DT), script, n)
    assert new == ref, first_difference(new, ref)
    assert rng_new.bit_generator.state == rng_ref.bit_generator.state


@pytest.mark.parametrize("params", [ChannelParams(), ChannelParams(duplicate=1.0, duplicate_delay_s=0.0, corrupt=0.5),
                                    ChannelParams(latency_s=0.2, reorder=0.5, reorder_hold_s=0.0)])
def test_ties_in_t_deliver_come_out_in_receiver_copy_send_order_as_the_reference(params):
    """Two sends of one (sender, seq) at one time, and duplicates with no extra delay: copies
    with equal (t_deliver, sender, seq) interleave by receiver, then copy, then send."""
    from tests.faults.reference_channel import ReferenceChannel

    n = 5
    script = [("send", (1, 0, 0.0, 10, ring(n))), ("send", (1, 0, 0.0, 10, ring(n))),
              ("send", (2, 0, 0.0, 10, ring(n))), ("alive", (3, False)), ("send", (1, 0, 0.0, 10, ring(n))),
              ("send_many", ([(1, 0, 10), (0, 0, 10), (1, 0, 10), (4, 2, 30)], 0.0, ring(n))), ("deliver", 1.0)]
    new = _trace(AcousticChannel(params, n, np.random.default_rng(5)), script, n)
    ref = _trace(ReferenceChannel(params, n, np.random.default_rng(5)), script, n)
    assert new == ref, first_difference(new, ref)


# ---- the tally: the history's counts without its events -----------------------------------

def _counted(history) -> dict:
    """What the tally must hold, counted from a history one event at a time."""
    kinds = Counter(e.kind for e in history)
    ages = [e.age for e in history if e.kind == "deliver"]
    return {"counts": {k: kinds[k] for k in ("send", "deliver", "drop")},
            "dropped": dict(Counter(e.reason for e in history if e.kind == "drop")),
            "ages": dict(Counter(ages)),
            "age_mean": float(sum(map(Fraction, ages), Fraction(0)) / len(ages)) if ages else None,
            "age_max": max(ages) if ages else None}


def _tallied(tally: ChannelTally) -> dict:
    return {"counts": tally.counts(), "dropped": {r: c for r, c in tally.dropped.items() if c},
            "ages": tally.ages, "age_mean": tally.age_mean(), "age_max": tally.age_max()}


def test_the_tally_counts_the_history_and_is_the_same_without_it():
    """Every fault at once (bursty loss, snr range, a partition, delays with jitter,
    duplicates, reordering, corruption, a receiver dead with copies in flight): the tally equals
    the counts of the history; a channel without history returns no events and ends with the
    same tally, the same deliveries, the same copies in flight and the same random stream."""
    kill = {30: (3, False), 50: (3, True)}
    rng_on, rng_off = np.random.default_rng(11), np.random.default_rng(11)
    on, history, inboxes_on = run_world(FAULTY, 5, 80, rng_on, kill=kill)
    off, nothing, inboxes_off = run_world(FAULTY, 5, 80, rng_off, kill=kill, history=False)
    want = _counted(history)
    assert _tallied(on.tally) == want
    assert nothing == [] and off.tally == on.tally
    assert inboxes_off == inboxes_on and in_flight(off) == in_flight(on) > 0
    assert rng_off.bit_generator.state == rng_on.bit_generator.state
    # the faults did act: every drop reason of the scenario, dead receivers at delivery time too
    assert set(want["dropped"]) == {"burst", "snr", "partition", "dead_receiver", "dead_sender"}
    assert any(e.reason == "dead_receiver" and not math.isnan(e.t_deliver) for e in history)
    assert any(d.copy for box in inboxes_on for d in box) and any(d.corrupt for box in inboxes_on for d in box)
    assert any(d.reordered for box in inboxes_on for d in box) and len(want["ages"]) > 10


@settings(max_examples=60, deadline=None)
@given(**SCRIPTED)
def test_the_tally_counts_every_scripted_history(seed, **kw):
    """The scripts of the reference test (ties, reused seqs, hard cutoffs, kills, one sender
    twice in a ``send_many``): tally = the history's counts, with and without history."""
    params, script = _scripted(**kw)
    on = AcousticChannel(params, kw["n"], np.random.default_rng(seed), step_s=DT)
    off = AcousticChannel(params, kw["n"], np.random.default_rng(seed), step_s=DT, history=False)
    steps_on, steps_off = _replay(on, script), _replay(off, script)
    assert _tallied(on.tally) == _counted([e for events, _, _ in steps_on for e in events])
    assert off.tally == on.tally
    assert all(events == [] for events, _, _ in steps_off)
    assert [step[1:] for step in steps_off] == [step[1:] for step in steps_on]


@settings(max_examples=200, deadline=None)
@given(ages=st.dictionaries(st.floats(0.0, 1e4, allow_subnormal=True), st.integers(1, 10**7), max_size=30))
def test_the_tally_mean_age_is_the_exact_mean_rounded_once(ages):
    """``age_mean`` is the exact mean of the copies' ages rounded once (a float sum of ten
    copies of 0.1 divided by ten is 0.09999999999999999; the mean is 0.1)."""
    t = ChannelTally(ages=dict(ages))
    total = sum((Fraction(a) * k for a, k in ages.items()), Fraction(0))
    assert t.age_mean() == (float(total / sum(ages.values())) if ages else None)
    assert t.age_max() == (max(ages) if ages else None)
    assert ChannelTally(ages={0.1: 10}).age_mean() == 0.1 != sum([0.1] * 10) / 10


def test_hard_cutoff_near_the_boundary_is_decided_by_hypot():
    """The squared-distance test of the hard cutoff defers to ``math.hypot`` (what the
    reference and the delays use) near range_m: points within a few ulps of the circle."""
    rng = np.random.default_rng(1)
    r_m = 1000.0
    a = rng.uniform(0.0, 2.0 * np.pi, 400)
    rad = r_m * (1.0 + rng.integers(-4, 5, 400) * 2.0**-52)
    pos = np.concatenate([[[0.0, 0.0]], np.stack([rad * np.cos(a), rad * np.sin(a)], axis=1)])
    ch = AcousticChannel(ChannelParams(range_model="hard", range_m=r_m), len(pos), np.random.default_rng(0))
    want = np.array([math.hypot(x, y) > r_m for x, y in pos.tolist()])
    assert want.any() and not want.all()
    assert (ch._beyond(pos, np.array([0])) == want).all()
