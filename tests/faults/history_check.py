"""The Jepsen-style check of a channel history (docs/channel.md "Fault testing"): the tests'
oracle for ``faults.history.ChannelEvent`` sequences."""

from __future__ import annotations

import math

from faults.history import TIME_EPS_S

EVENT_KINDS = ("send", "deliver", "drop")


def history_violations(events) -> list[str]:
    """Check a channel history (``ChannelEvent``s in recorded order) against the model,
    Jepsen style (docs/channel.md "Fault testing"); returns the violations, each worded
    ``"event <i>.<field>: expected X, found Y"`` (empty when the history is valid).

    Invariants: times never go backwards; every deliver/drop follows the send of its
    packet (keyed by sender, seq, t_sent) and names another agent; each receiver copy
    has at most one outcome (copy 0: dropped at send time, or later delivered / dropped);
    a duplicate (copy 1) only exists for a copy 0 that was not dropped at send time; a
    delivery happens at or after its t_deliver, which is not before t_sent;
    ``age = t - t_sent``. Copies still in flight at the end have no outcome yet.
    """
    out: list[str] = []
    sent: set[tuple] = set()
    outcome: dict[tuple, str] = {}
    t_last = -math.inf

    def bad(i: int, name: str, expected: str, found) -> None:
        out.append(f"event {i}.{name}: expected {expected}, found {found!r}")

    for i, e in enumerate(events):
        if e.kind not in EVENT_KINDS:
            bad(i, "kind", "one of " + ", ".join(map(repr, EVENT_KINDS)), e.kind)
            continue
        if e.t < t_last - TIME_EPS_S:
            bad(i, "t", f">= {t_last} (the time of an earlier event)", e.t)
        t_last = max(t_last, e.t)
        pkt = (e.sender, e.seq, e.t_sent)
        if e.kind == "send":
            if pkt in sent:
                bad(i, "seq", f"a packet not sent before (sender, seq, t_sent) = {pkt}", e.seq)
            sent.add(pkt)
            continue
        if pkt not in sent:
            bad(i, "seq", f"a packet that was sent (never sent: {pkt})", e.seq)
        if e.receiver == e.sender:
            bad(i, "receiver", "an agent other than the sender", e.receiver)
        if abs(e.age - (e.t - e.t_sent)) > TIME_EPS_S:
            bad(i, "age", f"t - t_sent = {e.t - e.t_sent}", e.age)
        key = pkt + (e.receiver, e.copy)
        if key in outcome:
            bad(i, "kind", f"no second outcome for copy {key} (first: {outcome[key]})", e.kind)
        outcome[key] = "drop at send" if e.kind == "drop" and math.isnan(e.t_deliver) else e.kind
        if e.copy == 1 and outcome.get(pkt + (e.receiver, 0)) in (None, "drop at send"):
            bad(i, "copy", f"a duplicate of a scheduled copy 0 ({pkt + (e.receiver, 0)} was not)", e.copy)
        if e.kind == "deliver" and e.t < e.t_deliver - TIME_EPS_S:
            bad(i, "t", f">= t_deliver = {e.t_deliver} (not delivered before t_deliver)", e.t)
        if e.kind == "deliver" and e.t_deliver < e.t_sent - TIME_EPS_S:
            bad(i, "t_deliver", f">= t_sent = {e.t_sent}", e.t_deliver)
    return out
