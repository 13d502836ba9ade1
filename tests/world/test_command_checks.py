"""The world's checks of what arrives on ``cmd/<id>`` (world.engines.pools, README *Security*),
without a network: the pools' decode, tick and flood rules fed through a real
``bus.session.Mailbox``, their publishers replaced by a recorder."""

from __future__ import annotations

from pathlib import Path

import pytest

from bus import schema
from bus.keys import RunKeys
from bus.messages import Decision, Packet
from bus.session import Mailbox, Received
from world.engines import pools as P
from world.engines.pools import LockstepPool, RealtimePool, reply_timeout
from world.truth.scenario import load_scenario

KEYS = RunKeys("checks")
OBSTACLES = str(Path(__file__).resolve().parents[2] / "scenarios" / "paper_obstacles.toml")


class _Sent:
    def __init__(self, *_):
        self.sent = 0

    def put_bytes(self, data: bytes) -> None:
        self.sent += 1


@pytest.fixture
def pools(monkeypatch):
    monkeypatch.setattr(P, "command_publisher", _Sent)
    monkeypatch.setattr(P, "state_publisher", _Sent)
    sc = load_scenario(OBSTACLES, ["duration_s=1"])

    def make(cls, **kw):
        mail = Mailbox(max_pending_per_key=P.MAX_PENDING_PER_KEY)
        return cls(sc, None, KEYS, mail, None, startup_timeout_s=1.0, **kw), mail

    return make


def cmd(i: int, k: int, *, agent: int | None = None, sender: int | None = None) -> Received:
    pkt = None if sender is None else Packet(sender=sender, seq=k, t_sent=0.1 * k, p=(1.0, 2.0), v=(0.0, 0.0),
                                             capability=1.0, r_sense_m=600.0, workload=1.0, ratio=1.0)
    d = Decision(k=k, agent=i if agent is None else agent, u=(0.1, 0.2), packet=pkt)
    return Received(KEYS.cmd(i), schema.encode(d))


def test_lockstep_keeps_one_command_per_agent_for_the_current_tick_and_rejects_the_rest(pools):
    pool, mail = pools(LockstepPool)
    pool.k, pool.expected = 7, {0, 1, 2}
    pool.new_tick()
    for item in [cmd(0, 7), cmd(0, 7), cmd(1, 6), cmd(1, 8), cmd(2, 7, sender=0), cmd(3, 7), cmd(2, 7, agent=1),
                 Received(KEYS.cmd(2), b"\xc1"), Received(KEYS.prefix + "/cmd/77", b"x"), cmd(1, 7, sender=1)]:
        mail.put(item)
    pool.pump()
    assert sorted(pool.got) == [0, 1] and pool.got[1].packet.sender == 1
    assert dict(pool.rejected) == {"duplicate_tick": 1, "stale_tick": 1, "future_tick": 1, "packet_sender": 1,
                                   "unsolicited": 1, "id_mismatch": 1, "undecodable": 1, "unknown_agent": 1}
    stats = pool.stats()
    assert stats["rejected_messages"] == 8 and list(stats["rejected_by_reason"]) == [
        "undecodable", "unknown_agent", "id_mismatch", "packet_sender", "stale_tick", "future_tick",
        "duplicate_tick", "unsolicited"]


def test_lockstep_drops_a_flood_unread_and_stops_waiting_for_the_flooder(pools):
    pool, mail = pools(LockstepPool)
    pool.k, pool.expected = 3, {0, 1}
    pool.new_tick()
    for _ in range(P.MAX_PENDING_PER_KEY + 50):  # more than may wait: the mailbox drops 50 at once
        mail.put(cmd(1, 2))
    mail.put(cmd(0, 3))
    pool.pump()
    assert pool.got.keys() == {0}
    assert pool.rejected["stale_tick"] == P.MAX_MESSAGES_PER_TICK  # decoded, then unread
    assert pool.rejected["flood"] == 50 + P.MAX_PENDING_PER_KEY - P.MAX_MESSAGES_PER_TICK
    assert pool.flooded == {1} and pool.flood_ticks == [0, 1, 0, 0, 0]
    # the next tick starts afresh
    pool.k += 1
    pool.new_tick()
    mail.put(cmd(1, 4))
    pool.pump()
    assert pool.flooded == set() and 1 in pool.got


def test_realtime_holds_the_newest_command_and_rejects_older_repeated_and_future_ones(pools):
    pool, mail = pools(RealtimePool, speed=10.0)
    pool.sent_k = 5
    pool.new_tick()
    for item in [cmd(0, 4), cmd(0, 3), cmd(0, 4), cmd(0, 6), cmd(0, 5)]:
        mail.put(item)
    pool.pump()
    assert pool.held[0][0].k == 5
    assert dict(pool.rejected) == {"stale_tick": 1, "duplicate_tick": 1, "future_tick": 1}


def test_lockstep_reply_deadline_defaults_to_grow_with_n_and_an_explicit_value_wins(pools):
    """``run.reply_timeout_s`` absent: max(5, 0.1 N) s (5 s up to N = 50, 10 s at N = 100); given:
    that value; zero is a scenario error naming the key."""
    from world.errors import ScenarioError

    assert reply_timeout(load_scenario(OBSTACLES, ["duration_s=1"])) == 5.0
    big = load_scenario(str(Path(OBSTACLES).parent / "swarm_100.toml"), ["duration_s=1"])
    assert reply_timeout(big) == pytest.approx(10.0)
    assert reply_timeout(load_scenario(OBSTACLES, ["duration_s=1", "run.reply_timeout_s=2.5"])) == 2.5
    pool, _ = pools(LockstepPool)
    assert pool.timeout_s == 5.0 and pool.stats()["reply_timeout_s"] == 5.0
    with pytest.raises(ScenarioError, match=r"^run\.reply_timeout_s: expected .*> 0.*, found 0"):
        load_scenario(OBSTACLES, ["duration_s=1", "run.reply_timeout_s=0"])
