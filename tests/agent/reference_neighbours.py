"""The scalar reference of the controller's neighbour table and beliefs (agent/controllers.py
``NeighbourTable`` and ``Controller._neighbour_columns``, whose merge and beliefs run in the numba
kernel agent/_neighbour_kernel.py): the same rules one packet at a time, in plain Python floats.
tests/agent/test_columns.py holds the kernel to it, bit for bit."""

from __future__ import annotations

import math

from bus.messages import InboxPacket, NeighbourState


class ReferenceTable:
    """Latest state per agent, with the tick time it was received.

    The paper's agent (``robust = false``) trusts the last packet as if it were current.
    The robust agent (``robust = true``) dead-reckons each neighbour from its packet,
    ``p_j(t) = p_j + v_j (t - t_sent)``; ``age`` feeds the staleness margin of the barrier;
    a neighbour silent for longer than ``neighbour_timeout_s`` becomes a static obstacle, its
    failsafe envelope (``failsafe_envelope``, from the packet and its receipt time).

    Relay (``agent.relay``): the entries of a packet's ``relay`` digest compete with direct
    packets on the same terms. Per agent the table keeps the freshest state, by the subject's
    own (send time, seq), whether heard directly or relayed; a relayed entry is aged from its
    original send time like any other, so relaying never makes a state look younger, and it
    never replaces a fresher state (a direct one included). The own id is never accepted,
    nor a relayed state sent after the observation time (no one can have heard it yet).
    """

    def __init__(self) -> None:
        self._latest: dict[int, NeighbourState] = {}
        self._received: dict[int, float] = {}

    def update(self, inbox: tuple[InboxPacket, ...], own_id: int, t: float, relay: bool = False) -> None:
        """Keep each agent's newest state and the observation time ``t`` it came with;
        ``relay``: the packets' relayed entries too."""
        latest = self._latest
        for pkt in inbox:
            if pkt.sender == own_id:
                continue
            old = latest.get(pkt.sender)
            if old is None or (pkt.t_sent, pkt.seq) > (old.t_sent, old.seq):
                latest[pkt.sender] = pkt
                self._received[pkt.sender] = t
        if relay:
            for pkt in inbox:
                for st in pkt.relay:
                    j = st.sender
                    if j == own_id or st.t_sent > t:
                        continue
                    old = latest.get(j)
                    if old is None or (st.t_sent, st.seq) > (old.t_sent, old.seq):
                        latest[j] = st
                        # the relay held it at its own send time, so it first arrived by then
                        # (the failsafe bound of silent_envelope; our t is later still)
                        self._received[j] = pkt.t_sent

    def received(self, sender: int) -> float:
        """The observation time the sender's latest state arrived with (a relayed state: the
        relaying packet's send time, when the relay already held it)."""
        return self._received[sender]

    def packets(self) -> list[NeighbourState]:
        return [self._latest[s] for s in sorted(self._latest)]

    def digest(self, n_max: int, t: float, max_age: float) -> tuple[NeighbourState, ...]:
        """The relay digest of this table at time ``t``: at most ``n_max`` of the states at most
        ``max_age`` s old, each as its subject sent it (no nested relay), the freshest first
        (latest send time, then lowest id), in id order.

        Why an age limit: a state relayed on and on would circulate long after its subject went
        out of reach (the graph of acoustic links split), each receiver taking it for news; its
        staleness margin and, once timed out, its failsafe envelope (which grows with the time
        between its send time and its receipt) would then block the receivers' QPs for nothing.

        Why the freshest: the staleness margin a receiver adds grows with the square of the
        age (``Controller.staleness_margin``), so a fresh state is the one it can use with the
        least inflation, and the freshest states are also those that carry news (an old one has
        most likely reached the receiver already on another path)."""
        oldest = t - max_age
        states = [s for s in self._latest.values() if s.t_sent >= oldest]
        if len(states) > n_max:
            states.sort(key=lambda s: (-s.t_sent, s.sender))
            states = states[:n_max]
        out = []
        for s in sorted(states, key=lambda s: s.sender):
            if type(s) is not NeighbourState:
                s = NeighbourState(sender=s.sender, seq=s.seq, t_sent=s.t_sent, p=s.p, v=s.v,
                                   capability=s.capability, r_sense_m=s.r_sense_m, workload=s.workload,
                                   ratio=s.ratio, ratio_rate=s.ratio_rate, u_max_mps2=s.u_max_mps2)
            out.append(s)
        return tuple(out)


def reference_beliefs(ctl, t: float) -> tuple[list, list]:
    """(packet, believed position (m), believed ratio, staleness margin (m), age (s)) for
    each known neighbour at observation time ``t``.

    A packet of age tau = t - t_sent describes the neighbour tau ago; with the paper's
    perfect channel tau is one control step (docs/design.md §3). ``predict`` extrapolates it to
    ``t`` (first-order hold): p_j + v_j h and R_j + (dR_j/dt) h with h = min(tau,
    ``predict_horizon_s``); without it the last packet is used as is (the discrete
    consensus term then mixes R_i(t) with R_j(t - tau) and limit-cycles, see README).
    The robust agent dead-reckons the position over the whole age and returns a staleness
    margin; a neighbour silent for longer than ``neighbour_timeout_s`` leaves this list (the
    partition and the consensus go on without it) for ``stopped``: (sender, centre,
    radius) of its failsafe envelope, a static obstacle of the safety filter until it is
    heard again (``silent_envelope``).
    """
    a = ctl.config.agent
    predict = a.predict or a.robust
    robust = a.robust
    timeout = a.neighbour_timeout_s
    horizon = a.predict_horizon_s
    out = []
    stopped = []
    for pkt in ctl._table.packets():
        age = t - pkt.t_sent
        age = age if age > 0.0 else 0.0  # max(0.0, age) without the call (this loop runs N - 1 times a step)
        if robust and age > timeout:
            stopped.append((pkt.sender, *ctl.silent_envelope(pkt)))
            continue
        h_ratio = (horizon if horizon < age else age) if predict else 0.0
        h_pos = age if robust else h_ratio
        (px, py), (vx, vy) = pkt.p, pkt.v
        p = (px + vx * h_pos, py + vy * h_pos)
        ratio = pkt.ratio + pkt.ratio_rate * h_ratio
        ratio = ratio if ratio > 0.0 else 0.0
        out.append((pkt, p, ratio, staleness_margin(ctl.config, age) if robust else 0.0, age))
    return out, stopped


def staleness_margin(config, age: float) -> float:
    """Robust agent: distance by which the inter-AUV barrier is inflated for a neighbour
    whose information is ``age`` s old (0 for the paper's agent).

    The dead-reckoned position p_j + v_j tau is off by at most e_p = min(0.5 a tau^2,
    2 v_max tau) and the velocity by e_v = min(a tau, 2 v_max), a = sqrt(2) u_max the
    largest acceleration inside the box (docs/channel.md, "Staleness margin"). A velocity
    error e_v is absorbed by the braking barrier (Eq. 39) with e_v^2 / (4 u_max) of extra
    distance. Both agents reason about each other with equally old information, so the
    pair's margin is twice one agent's bound.
    """
    if not config.agent.robust or age <= 0.0:
        return 0.0
    veh = config.vehicle
    acc = math.sqrt(2.0) * veh.u_max_mps2
    e_p = min(0.5 * acc * age * age, 2.0 * veh.v_max_mps * age)
    e_v = min(acc * age, 2.0 * veh.v_max_mps)
    return 2.0 * (e_p + e_v * e_v / (4.0 * veh.u_max_mps2))
