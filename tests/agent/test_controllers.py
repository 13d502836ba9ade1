"""The four control laws behind ``Controller.step(obs) -> Decision``.

Interface and purity for every kind, the semantics of each nominal law (Eq. 38 against the
coverage core's gradient, Lloyd's centroid, APF repulsion, Remark 2's perturbation), and
closed loops on the exact zero-order-hold double integrator of ``world.truth.dynamics`` at
dt = 0.1 s. Only the behaviour named in the module docstring of ``agent.controllers`` and in
docs/design.md §4 is tested, not the internals.
"""

from __future__ import annotations

import builtins
import math
import random
import socket
import time
from dataclasses import replace

import numpy as np
import pytest

from agent import coverage
from agent.consensus import consensus_gradient, stiffness
from agent.controllers import REFERENCE_RATE, Controller, ControllerConfig, nominal_command, stopping_limits
from agent.params import BISECTOR_FORCES, CONTROLLER_KINDS, PAPER_LAWS, AgentParams, SafetyParams, VehicleParams
from bus.messages import Decision, Observation, Obstacle, Packet
from world.truth import dynamics
from tests.agent.reference_gradient import cost_gradient

DT = 0.1
D_SAFE = 50.0
DOM = (0.0, 0.0, 3000.0, 3000.0)
DENS = coverage.GaussianMixture(np.array([[2200.0, 2000.0], [900.0, 1100.0]]), alpha=1e-5, floor=0.3)
KINDS = CONTROLLER_KINDS
U_MAX = VehicleParams().u_max_mps2
V_MAX = VehicleParams().v_max_mps
PAPER_UNIT = AgentParams().workload_unit_m2


def paper(**kw) -> AgentParams:
    """The paper's agent and laws (agent.params.PAPER_LAWS), with ``kw``: what these tests hold
    the controller to, unless a test asks for one of the defaults' departures by name."""
    return AgentParams(**{**PAPER_LAWS["agent"], **kw})


def config(kind="proposed", *, i=0, mode="full", c=0.0, E=1.0, r=600.0, density=DENS, domain=DOM,
           **agent_kw) -> ControllerConfig:
    return ControllerConfig(
        agent_id=i, vehicle=VehicleParams(capability=E, r_sense_m=r),
        agent=paper(controller=kind, **agent_kw), safety=SafetyParams(**{**PAPER_LAWS["safety"], "dt_s": DT}),
        density=density, domain=domain, mode=mode, target_ratio=c,
    )


def packet(sender, p, v=(0.0, 0.0), *, E=1.0, r=600.0, workload=0.0, seq=0, t=0.0) -> Packet:
    return Packet(sender=sender, seq=seq, t_sent=t, p=tuple(map(float, p)), v=tuple(map(float, v)),
                  capability=E, r_sense_m=r, workload=workload, ratio=workload / E)


def obs(k, p, v=(0.0, 0.0), *, agent=0, obstacles=(), inbox=()) -> Observation:
    return Observation(k=k, t=k * DT, agent=agent, p=tuple(map(float, p)), v=tuple(map(float, v)),
                       obstacles=tuple(obstacles), inbox=tuple(inbox))


def nominal_grad(i, pos, ratios, mode, c, bisector):
    """grad_{p_i} J from the coverage core (exact reading) or through agent.consensus (radial)."""
    rad = np.full(len(pos), 600.0)
    if bisector == "exact":
        return cost_gradient(i, pos, rad, ratios, DENS, DOM, mode, c)
    part = coverage.partition(pos, rad, DENS, DOM, mode)
    o = list(part.others[i])
    return np.array(consensus_gradient(part.cells[i], ratios[i], np.asarray(ratios)[o], c, bisector=bisector))


def ctl(cfg, seed=0):
    return Controller(cfg, np.random.default_rng(seed))


def in_box(u, u_max=U_MAX):
    return abs(u[0]) <= u_max + 1e-12 and abs(u[1]) <= u_max + 1e-12


# three agents of the swarm, far enough apart that no collision row is active (> R_s)
POS = np.array([[1500.0, 1500.0], [2300.0, 1900.0], [700.0, 1000.0]])
CAP = np.array([1.0, 2.0, 1.5])


def swarm_packets(unit, mode="full", r=600.0):
    """Neighbour packets of agents 1, 2 with their true workloads (in ``unit``) from the partition."""
    part = coverage.partition(POS, np.full(3, r), DENS, DOM, mode)
    T = part.workloads / unit
    return part, [packet(j, POS[j], E=CAP[j], r=r, workload=T[j]) for j in (1, 2)]


# ----------------------------------------------------------------------------- interface


@pytest.mark.parametrize("kind", KINDS)
def test_step_echoes_tick_and_agent_and_packet_matches_diagnostics(kind):
    cfg = config(kind, i=0, E=CAP[0])
    c = ctl(cfg)
    part, inbox = swarm_packets(PAPER_UNIT)
    v = (0.4, -0.3)
    prev = None
    for k in range(5):
        p = POS[0] + k * DT * np.array(v)  # moving: the ratio changes
        d = c.step(obs(k + 7, p, v, inbox=inbox if k == 0 else ()))
        assert isinstance(d, Decision)
        assert (d.k, d.agent) == (k + 7, 0)
        assert in_box(d.u)
        pk, dg = d.packet, d.diagnostics
        assert (pk.sender, pk.seq, pk.t_sent) == (0, k, (k + 7) * DT)
        assert pk.p == tuple(p) and pk.v == v
        assert (pk.capability, pk.r_sense_m) == (CAP[0], 600.0)
        assert pk.workload == dg.workload and pk.ratio == dg.ratio
        assert pk.ratio == pytest.approx(pk.workload / CAP[0], rel=1e-15)
        # T in the documented workload unit: the partition's m^2 divided by the unit
        cell = coverage.partition(np.vstack([p, POS[1:]]), np.full(3, 600.0), DENS, DOM, "full")
        assert dg.workload == pytest.approx(cell.workloads[0] / PAPER_UNIT, rel=1e-9)
        assert dg.area_m2 == pytest.approx(cell.areas[0], rel=1e-9)
        assert dg.n_neighbours == 2  # the table keeps the last packet per sender
        # dR/dt over the sender's last control step (0 for its first packet)
        if prev is None:
            assert pk.ratio_rate == 0.0
        else:
            assert pk.ratio_rate == pytest.approx((pk.ratio - prev.ratio) / DT, rel=1e-9)
            assert pk.ratio_rate != 0.0
        prev = pk


@pytest.mark.parametrize("kind", KINDS)
def test_commands_inside_box_and_speed_limit_on_random_observations(kind):
    rng = np.random.default_rng(11)
    obstacles = [Obstacle((1500.0, 2300.0), 300.0), Obstacle((900.0, 1500.0), 200.0)]
    c = ctl(config(kind, mode="sensing", c=300.0))
    for k in range(60):
        p = rng.uniform(1200.0, 1800.0, 2)
        ang = rng.uniform(0, 2 * math.pi)
        v = rng.uniform(0, V_MAX) * np.array([math.cos(ang), math.sin(ang)])
        nb = [packet(j, p + rng.uniform(-300, 300, 2), rng.uniform(-3, 3, 2), workload=rng.uniform(0, 500),
                     seq=k, t=k * DT) for j in (1, 2, 3)]
        d = c.step(obs(k, p, v, obstacles=obstacles, inbox=nb))
        assert in_box(d.u), (k, d.u)
        assert math.isfinite(d.u[0]) and math.isfinite(d.u[1])
        assert np.hypot(*(v + DT * np.array(d.u))) <= V_MAX + 1e-6
        assert d.diagnostics.qp_status in ("solved", "solved inaccurate")
        assert d.diagnostics.fallbacks == 0


def _sequence():
    """An observation sequence with neighbours, obstacles, and rest states (Remark 2 triggers)."""
    rng = np.random.default_rng(5)
    out = []
    for k in range(25):
        p = 1500.0 + rng.uniform(-200, 200, 2)
        v = (0.0, 0.0) if k % 3 == 0 else tuple(rng.uniform(-4, 4, 2))
        inbox = [packet(j, p + rng.uniform(-400, 400, 2), rng.uniform(-2, 2, 2), workload=rng.uniform(50, 400),
                        seq=k, t=k * DT) for j in (1, 2)]
        out.append(obs(k, p, v, obstacles=[Obstacle((1500.0, 2000.0), 150.0)], inbox=inbox))
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_same_seed_same_observations_same_decisions(kind):
    a, b = ctl(config(kind), seed=3), ctl(config(kind), seed=3)
    for k, o in enumerate(_sequence()):
        da, db = a.step(o), b.step(o)
        assert da == db, f"first differing step: {k}"


@pytest.mark.parametrize("kind", KINDS)
def test_step_does_no_io_reads_no_clock_and_leaves_global_rngs_alone(kind, monkeypatch):
    c = ctl(config(kind))
    seq = _sequence()
    c.step(seq[0])  # warm up (lazy imports) outside the trap
    np_state, py_state = np.random.get_state(), random.getstate()

    def trap(*args, **kwargs):
        raise AssertionError("a control step used a clock, a file or a socket")

    monkeypatch.setattr(builtins, "open", trap)
    monkeypatch.setattr(socket, "socket", trap)
    for name in ("time", "time_ns", "monotonic", "sleep"):
        monkeypatch.setattr(time, name, trap)
    for o in seq[1:]:
        c.step(o)
    monkeypatch.undo()
    a, b = np.random.get_state(), np_state
    assert a[0] == b[0] and (a[1] == b[1]).all() and a[2:] == b[2:]
    assert random.getstate() == py_state


def test_unknown_controller_kind_raises_naming_the_field():
    cfg = config("proposed")
    bad = replace(cfg, agent=replace(cfg.agent, controller="voronoi"))
    with pytest.raises(ValueError) as exc:
        Controller(bad, np.random.default_rng(0))
    assert str(exc.value) == "agent.controller: expected one of proposed, lloyd, apf, cbf_only, found 'voronoi'"


@pytest.mark.parametrize("mode", ["full", "sensing"])
@pytest.mark.parametrize("kind", KINDS)
def test_neighbour_packet_at_own_position_does_not_crash(kind, mode):
    c = ctl(config(kind, mode=mode, c=100.0))
    p = (1500.0, 1500.0)
    inbox = [packet(1, p, (1.0, 0.0), workload=200.0), packet(2, (1700.0, 1500.0), workload=100.0)]
    for k, v in enumerate([(0.0, 0.0), (2.0, -1.0)]):
        d = c.step(obs(k, p, v, inbox=inbox if k == 0 else ()))
        assert in_box(d.u) and all(math.isfinite(x) for x in d.u)
        assert d.diagnostics.n_neighbours == 2
        assert math.isfinite(d.diagnostics.workload)


@pytest.mark.parametrize("mode", ["full", "sensing"])
@pytest.mark.parametrize("kind", KINDS)
def test_auv_outside_the_domain_gets_a_command_not_an_exception(kind, mode):
    """Nothing confines an AUV to Q (a CBF can push it across the edge): the step must not raise."""
    c = ctl(config(kind, mode=mode, c=100.0))
    for k, p in enumerate([(3000.5, 1500.0), (-20.0, -3.0), (3000.0, 3000.0)]):
        d = c.step(obs(k, p, (1.0, 0.0), inbox=[packet(1, (2500.0, 1500.0), workload=100.0)] if k == 0 else ()))
        assert in_box(d.u) and all(math.isfinite(x) for x in d.u)
    if kind in ("lloyd", "cbf_only"):
        # Lloyd's centroid is a point of Q: the nominal pulls the AUV back in
        d = ctl(config(kind, mode=mode)).step(obs(0, (3050.0, 1500.0)))
        assert d.u[0] < 0.0


# ----------------------------------------------------------------------------- semantics


@pytest.mark.parametrize("bisector", BISECTOR_FORCES)
@pytest.mark.parametrize("predict, age, held", [(True, 0.5, 0.5), (True, 3.0, 1.0), (False, 0.5, 0.0)])
def test_neighbour_packets_are_extrapolated_to_the_observation_time(predict, age, held, bisector):
    """``predict``: a packet of age tau stands for the neighbour at p_j + v_j h, R_j + dR_j/dt h,
    h = min(tau, predict_horizon_s) (controllers docstring); without it, as sent."""
    unit = 4.0e4
    part, inbox = swarm_packets(unit)
    vj = np.array([[30.0, -20.0], [-25.0, 10.0]])  # fast, so the shift is visible
    rate = np.array([3.0, -2.0])
    inbox = [replace(pk, v=tuple(vj[n]), ratio_rate=float(rate[n]), t_sent=1.0) for n, pk in enumerate(inbox)]
    cfg = config("proposed", E=CAP[0], workload_unit_m2=unit, predict=predict, bisector_force=bisector)
    assert cfg.agent.predict_horizon_s == 1.0
    v = np.array([0.3, -0.2])
    d = ctl(cfg).step(Observation(k=0, t=1.0 + age, agent=0, p=tuple(POS[0]), v=tuple(v), inbox=tuple(inbox)))
    pos = POS.copy()
    pos[1:] += vj * held
    ratios = np.concatenate([[0.0], [pk.ratio for pk in inbox] + rate * held])
    part = coverage.partition(pos, np.full(3, 600.0), DENS, DOM, "full")
    ratios[0] = part.workloads[0] / unit / CAP[0]
    assert d.diagnostics.workload == pytest.approx(part.workloads[0] / unit, rel=1e-9)
    grad = nominal_grad(0, pos, ratios, "full", 0.0, bisector) / unit
    np.testing.assert_allclose(d.u, np.clip(-cfg.agent.kp * grad - cfg.agent.kd * v, -U_MAX, U_MAX), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("bisector", BISECTOR_FORCES)
@pytest.mark.parametrize(
    "mode, c, unit",
    [("full", 0.0, PAPER_UNIT), ("full", 0.0, 4.0e4), ("sensing", 150.0, 1.0e4), ("sensing", 0.0, 2.0e4)],
)
def test_proposed_nominal_is_eq38_from_the_coverage_gradient(mode, c, unit, bisector):
    """û = -k_p ∇J - k_d v (Eq. 38), ∇J = the coverage core's gradient (ratios in workload
    units) divided by the unit; with no active collision row and the velocity row slack the
    QP returns û clipped to the box. The paper's unit saturates (bang-bang transit), the
    larger units give an unclipped check."""
    part, inbox = swarm_packets(unit, mode)
    ratios = part.workloads / unit / CAP
    v = np.array([0.3, -0.2])  # > eps_v: no perturbation
    cfg = config("proposed", i=0, mode=mode, c=c, E=CAP[0], workload_unit_m2=unit, bisector_force=bisector)
    d = ctl(cfg).step(obs(0, POS[0], v, inbox=inbox))
    grad = nominal_grad(0, POS, ratios, mode, c, bisector) / unit
    u_nom = -cfg.agent.kp * grad - cfg.agent.kd * v
    assert np.linalg.norm(u_nom) > 0.1  # a non-trivial nominal
    if unit != PAPER_UNIT:
        assert np.abs(u_nom).max() < 0.9 * U_MAX  # the unclipped case really is unclipped
    else:
        assert np.abs(u_nom).max() > U_MAX  # the paper's unit saturates
    assert d.diagnostics.n_active == 0 and not d.diagnostics.perturbed
    assert d.diagnostics.grad_norm == pytest.approx(np.linalg.norm(grad), rel=1e-9)
    np.testing.assert_allclose(d.u, np.clip(u_nom, -U_MAX, U_MAX), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("bisector", BISECTOR_FORCES)
def test_stiffness_cap_scales_the_gradient_of_a_stiff_agent_to_the_cap(bisector):
    """``agent.stiffness_cap``: an agent whose own stiffness 2 k_p S_i / unit^2
    (agent.consensus.stiffness) exceeds the cap flies Eq. 38 with its gradient scaled by
    cap / stiffness; below the cap (or with the cap off) the gradient is unchanged."""
    unit = 4.0e4
    part, inbox = swarm_packets(unit)
    ratios = part.workloads / unit / CAP
    v = np.array([0.3, -0.2])
    grad = nominal_grad(0, POS, ratios, "full", 0.0, bisector) / unit
    sig = 2.0 * 0.5 * stiffness(part.cells[0], CAP[0], CAP[[1, 2]], bisector=bisector) / unit**2
    assert sig > 0.0
    for cap, scale in ((0.0, 1.0), (2.0 * sig, 1.0), (0.25 * sig, 0.25)):
        cfg = config("proposed", E=CAP[0], workload_unit_m2=unit, bisector_force=bisector, stiffness_cap=cap)
        d = ctl(cfg).step(obs(0, POS[0], v, inbox=inbox))
        u_nom = -cfg.agent.kp * scale * grad - cfg.agent.kd * v
        np.testing.assert_allclose(d.u, np.clip(u_nom, -U_MAX, U_MAX), rtol=1e-9, atol=1e-12)
        assert d.diagnostics.grad_norm == pytest.approx(np.linalg.norm(grad), rel=1e-9)  # the gradient itself


def test_workload_unit_scales_the_gradient_by_one_over_unit_squared():
    """R is in units (1/unit) and ∇J is divided by the unit once more: ∇J ∝ unit^-2."""
    norms = []
    for unit in (1.0e4, 2.0e4):
        _, inbox = swarm_packets(unit)
        cfg = config("proposed", E=CAP[0], workload_unit_m2=unit)
        norms.append(ctl(cfg).step(obs(0, POS[0], (0.3, 0.0), inbox=inbox)).diagnostics.grad_norm)
    assert norms[0] / norms[1] == pytest.approx(4.0, rel=1e-9)


@pytest.mark.parametrize("mode", ["full", "sensing"])
def test_lloyd_nominal_points_to_the_phi_weighted_centroid(mode):
    part, inbox = swarm_packets(PAPER_UNIT, mode)
    centroid = part.centroids[0]
    # the phi-weighted centroid, not the area centroid (the density is far from uniform)
    assert np.linalg.norm(centroid - POS[0]) > 20.0
    kp = 1.0e-3  # small gain: no box clipping, the direction is visible
    d = ctl(config("lloyd", mode=mode, lloyd_kp=kp)).step(obs(0, POS[0], inbox=inbox))
    np.testing.assert_allclose(d.u, kp * (centroid - POS[0]), rtol=1e-9, atol=1e-12)
    cosang = np.dot(d.u, centroid - POS[0]) / (np.linalg.norm(d.u) * np.linalg.norm(centroid - POS[0]))
    assert cosang == pytest.approx(1.0, abs=1e-12)
    # the default gain with a velocity: PD, clipped to the box
    v = np.array([0.5, 0.2])
    cfg = config("lloyd", mode=mode)
    d = ctl(cfg).step(obs(0, POS[0], v, inbox=inbox))
    u_nom = cfg.agent.lloyd_kp * (centroid - POS[0]) - cfg.agent.kd * v
    np.testing.assert_allclose(d.u, np.clip(u_nom, -U_MAX, U_MAX), rtol=1e-9, atol=1e-12)
    # CBF-only has Lloyd's nominal: with no active row the commands agree
    d_cbf = ctl(replace(cfg, agent=replace(cfg.agent, controller="cbf_only"))).step(obs(0, POS[0], v, inbox=inbox))
    np.testing.assert_allclose(d_cbf.u, d.u, rtol=1e-9, atol=1e-12)


def test_apf_repulsion_grows_as_an_obstacle_gets_closer():
    """APF = the proposed nominal + repulsion (no CBF): the difference from the same step
    without the obstacle points away from it and grows as the clearance shrinks."""
    unit = 2.0e5  # tiny coverage gradient, so nothing is clipped
    cfg = config("apf", E=CAP[0], workload_unit_m2=unit)
    _, inbox = swarm_packets(unit)
    p, v = POS[0], (0.3, 0.0)
    base = np.array(ctl(cfg).step(obs(0, p, v, inbox=inbox)).u)
    assert np.abs(base).max() < 0.5  # -k_d v plus a tiny gradient: nothing clipped
    a = cfg.agent
    mags = []
    for rho in (a.apf_range_m + 10.0, 140.0, 120.0, 100.0, 80.0, 60.0, 52.0):
        r_o = 200.0
        centre = (p[0], p[1] - (r_o + D_SAFE + rho))  # obstacle straight below
        d = ctl(cfg).step(obs(0, p, v, obstacles=[Obstacle(centre, r_o)], inbox=inbox))
        assert d.diagnostics.qp_status == "solved" and d.diagnostics.n_active == 0  # no CBF rows
        rep = np.array(d.u) - base
        assert abs(rep[0]) < 1e-9  # straight away from the obstacle (+y)
        mags.append(rep[1])
    assert mags[0] == pytest.approx(0.0, abs=1e-12)  # beyond the influence distance
    assert all(m2 > m1 for m1, m2 in zip(mags, mags[1:])), mags
    assert mags[-1] > 0.5


def _rest_case(**agent_kw):
    """Proposed at rest with a non-zero coverage gradient (unclipped: large unit)."""
    unit = 2.0e4
    _, inbox = swarm_packets(unit)
    return config("proposed", E=CAP[0], workload_unit_m2=unit, **agent_kw), inbox


def test_deadlock_perturbation_triggers_only_at_low_speed_and_large_gradient():
    cfg0, inbox = _rest_case()
    probe = ctl(cfg0).step(obs(0, POS[0], (0.0, 0.0), inbox=inbox)).diagnostics.grad_norm
    assert probe > 0.0
    a = cfg0.agent
    ref_cfg = replace(cfg0, agent=replace(a, perturb_mps2=0.0))
    for speed, eps_g, expect in [
        (0.0, 0.5 * probe, True),
        (0.9 * a.eps_v_mps, 0.5 * probe, True),
        (1.1 * a.eps_v_mps, 0.5 * probe, False),  # moving: no deadlock
        (0.0, 2.0 * probe, False),  # gradient too small: at the optimum, not deadlocked
    ]:
        v = (speed, 0.0)
        cfg = replace(cfg0, agent=replace(a, eps_g=eps_g))
        d = ctl(cfg).step(obs(0, POS[0], v, inbox=inbox))
        ref = ctl(replace(ref_cfg, agent=replace(ref_cfg.agent, eps_g=eps_g))).step(obs(0, POS[0], v, inbox=inbox))
        assert d.diagnostics.perturbed is expect, (speed, eps_g)
        kick = np.array(d.u) - np.array(ref.u)
        if expect:
            assert np.linalg.norm(kick) == pytest.approx(a.perturb_mps2, rel=1e-9)
        else:
            assert np.linalg.norm(kick) == 0.0


def test_deadlock_perturbation_never_fires_without_a_gradient_or_for_other_kinds():
    # a lone agent in "full" mode owns all of Q: the gradient is exactly zero
    d = ctl(config("proposed", eps_g=0.0)).step(obs(0, (1500.0, 1500.0)))
    assert d.diagnostics.grad_norm == 0.0 and not d.diagnostics.perturbed
    cfg, inbox = _rest_case(eps_g=0.0)
    for kind in ("lloyd", "apf", "cbf_only"):
        k_cfg = replace(cfg, agent=replace(cfg.agent, controller=kind))
        assert not ctl(k_cfg).step(obs(0, POS[0], inbox=inbox)).diagnostics.perturbed


def test_deadlock_perturbation_is_seeded():
    cfg, inbox = _rest_case(eps_g=0.0)

    def kicks(seed, warmup):
        c = ctl(cfg, seed)
        for k in range(warmup):  # moving: no draw
            assert not c.step(obs(k, POS[0], (1.0, 0.0), inbox=inbox)).diagnostics.perturbed
        out = []
        for k in range(warmup, warmup + 3):
            d = c.step(obs(k, POS[0], inbox=inbox))
            assert d.diagnostics.perturbed
            out.append(d.u)
        return out

    assert kicks(7, 0) == kicks(7, 0)
    assert kicks(7, 0) == kicks(7, 4)  # the generator is drawn only when the perturbation fires
    assert kicks(7, 0) != kicks(8, 0)
    assert len({u for u in kicks(7, 0)}) == 3  # fresh direction each step


# ----------------------------------------------------------------------------- the smooth nominal

SMOOTH = paper(nominal="smooth")
V_REF = SMOOTH.smooth_speed_fraction * V_MAX
STEP_BOUND = 2.0 * math.sqrt(2.0) * SMOOTH.kd * (REFERENCE_RATE + math.sqrt(2.0)) * U_MAX * DT  # its docstring


@pytest.mark.parametrize("seed", range(5))
def test_smooth_nominal_is_bounded_by_the_box_and_the_speed_limit(seed):
    """Adversarial gradients (10^5 times the box, the direction redrawn every step, or flipped,
    or small): the smooth nominal stays in the box, its reference within the speed bound, the
    vehicle driven by it alone (exact ZOH) within that bound, and one step changes it by at most
    the docstring's bound, less than a full-box reversal (2 m/s^2)."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-1.0, 1.0, 2) * V_REF / math.sqrt(2.0)
    ref, prev = None, None
    for k in range(3000):
        mode = (k // 300) % 3
        if mode == 0:
            g = rng.normal(size=2) * 1e5
        elif mode == 1:
            g = np.array([1e5, -2e5]) * (1 if k % 2 else -1)
        else:
            g = rng.normal(size=2) * 1e-2
        ux, uy, ref = nominal_command(g[0], g[1], v[0], v[1], SMOOTH, VehicleParams(), ref, DT)
        assert max(abs(ux), abs(uy)) <= U_MAX * (1 + 1e-12)
        assert math.hypot(*ref) <= V_REF * (1 + 1e-12)
        if prev is not None:
            assert math.hypot(ux - prev[0], uy - prev[1]) <= STEP_BOUND * (1 + 1e-9)
        prev = (ux, uy)
        v = v + DT * np.array([ux, uy])
        assert np.linalg.norm(v) <= V_REF * (1 + 1e-9)
    assert STEP_BOUND < 2.0 * (2.0 / 3.0) * U_MAX


def test_smooth_nominal_is_eq38_near_the_balanced_state():
    """Where the PD's own reference -(k_p/k_d) grad J is below the speed bound and moves slowly,
    and the command is inside the box, the smooth nominal is Eq. 38."""
    g, v = (0.8, -0.5), (0.3, 0.2)
    w = (-SMOOTH.kp / SMOOTH.kd * g[0], -SMOOTH.kp / SMOOTH.kd * g[1])
    ux, uy, ref = nominal_command(*g, *v, SMOOTH, VehicleParams(), w, DT)
    assert (ux, uy) == pytest.approx((-SMOOTH.kp * g[0] - SMOOTH.kd * v[0], -SMOOTH.kp * g[1] - SMOOTH.kd * v[1]),
                                     abs=1e-15)
    assert ref == pytest.approx(w)
    eq38 = nominal_command(*g, *v, paper(), None, DT)
    assert eq38 == (-0.5 * g[0] - 1.0 * v[0], -0.5 * g[1] - 1.0 * v[1], None)


def test_smooth_nominal_through_the_controller_keeps_d_safe_without_reversals():
    """The crowding pair below with the smooth nominal: the same safety rows keep d_safe, and
    no command reverses across the box (world.truth.metrics's definition) in the closed loop."""
    from world.truth.metrics import input_metrics

    d, V, U = _crowd("proposed", nominal="smooth")
    assert d.min() >= D_SAFE
    assert_kinematics(V, U)
    m = input_metrics(U, DT, U_MAX)
    assert m["input_reversals"] == 0
    d_paper, _, U_paper = _crowd("proposed")
    assert m["input_tv_mps3"] < input_metrics(U_paper, DT, U_MAX)["input_tv_mps3"]


# ----------------------------------------------------------------------------- closed loop


def closed_loop(cfgs, p0, v0=None, obstacles=(), ticks=1000, seed=0):
    """Real controllers on the exact ZOH double integrator (world.truth.dynamics), the paper's
    perfect channel (every packet delivered at the next tick). Returns the trajectory
    P (ticks+1, N, 2), V, and the commands U (ticks, N, 2)."""
    n = len(cfgs)
    ctls = [ctl(c, seed + i) for i, c in enumerate(cfgs)]
    p = np.array(p0, dtype=float)
    v = np.zeros((n, 2)) if v0 is None else np.array(v0, dtype=float)
    inbox = [()] * n
    P, V, U = [p], [v], []
    for k in range(ticks):
        ds = [ctls[i].step(obs(k, p[i], v[i], agent=i, obstacles=obstacles, inbox=inbox[i])) for i in range(n)]
        u = np.array([d.u for d in ds])
        assert all(d.diagnostics.fallbacks == 0 for d in ds)
        inbox = [tuple(d.packet for j, d in enumerate(ds) if j != i) for i in range(n)]
        U.append(u)
        p, v = dynamics.step(p, v, dynamics.clip_box(u, U_MAX), DT)
        P.append(p)
        V.append(v)
    return np.array(P), np.array(V), np.array(U)


def assert_kinematics(V, U):
    assert np.abs(U).max() <= U_MAX + 1e-12
    assert np.linalg.norm(V, axis=-1).max() <= V_MAX + 1e-6


# A density peak behind an obstacle: in "sensing" mode with a target ratio c above the
# agent's ratio, the coverage objective pulls the agent toward the dense arcs, straight at
# the obstacle (docs/design.md §4); Lloyd's centroid pulls the same way.
PEAK_BEHIND = coverage.GaussianMixture(np.array([[2000.0, 1520.0]]), alpha=1e-5, floor=0.05)
OBSTACLE = Obstacle((1400.0, 1500.0), 200.0)


def _clearance(P):
    c = np.array(OBSTACLE.center)
    return np.linalg.norm(P[:, 0] - c, axis=-1) - OBSTACLE.radius_m


@pytest.mark.parametrize("kind", ["proposed", "cbf_only"])
def test_closed_loop_objective_behind_an_obstacle_keeps_clear(kind):
    P, V, U = closed_loop([config(kind, mode="sensing", c=2000.0, density=PEAK_BEHIND)], [[700.0, 1500.0]],
                          obstacles=(OBSTACLE,), ticks=1500)
    assert _clearance(P).min() >= D_SAFE
    assert _clearance(P).min() < D_SAFE + 25.0  # it really was pushed against the obstacle
    assert_kinematics(V, U)


def test_closed_loop_lloyd_runs_into_the_obstacle():
    P, V, U = closed_loop([config("lloyd", mode="sensing", c=2000.0, density=PEAK_BEHIND)], [[700.0, 1500.0]],
                          obstacles=(OBSTACLE,), ticks=1500)
    assert _clearance(P).min() < 0.0  # the baseline is honest: it enters the obstacle
    assert_kinematics(V, U)


# Two AUVs with the paper's V_c (c = 0) on sensing-limited cells: the objective shrinks the
# uncovered-arc term by overlapping, so the AUVs crowd (docs/design.md §4, "a sign correction") and are
# pulled into each other. The proposed nominal without the CBF (APF with zero repulsion)
# shows that; the proposed controller keeps d_safe.
CROWD = coverage.GaussianMixture(np.array([[1500.0, 1500.0]]), alpha=1e-5, floor=0.3)


def _crowd(kind, **agent_kw):
    cfgs = [config(kind, i=i, mode="sensing", c=0.0, E=E, density=CROWD, **agent_kw) for i, E in enumerate((1.0, 2.0))]
    P, V, U = closed_loop(cfgs, [[1100.0, 1502.0], [1900.0, 1498.0]], ticks=800)
    return np.linalg.norm(P[:, 0] - P[:, 1], axis=-1), V, U


def test_closed_loop_two_auvs_pulled_into_each_other_keep_d_safe():
    d_nominal, _, _ = _crowd("apf", apf_gain=0.0)
    assert d_nominal.min() < D_SAFE  # the objective alone brings them closer than d_safe
    d, V, U = _crowd("proposed")
    assert d.min() >= D_SAFE
    assert d.min() < D_SAFE + 10.0
    assert_kinematics(V, U)


# ----------------------------------------------------------------------------- the smooth nominal's stopping bound

@pytest.mark.parametrize("seed", range(5))
def test_governed_reference_meets_every_limit_and_never_grows(seed):
    """``_govern`` on random desired velocities and random sets of half-planes w . n <= c (c >= 0):
    the result is inside every half-plane, no longer than the input, and unchanged where the input
    already was inside them all."""
    from agent.controllers import _govern

    rng = np.random.default_rng(seed)
    for _ in range(500):
        w = rng.normal(size=2) * 5.0
        lims = []
        for _ in range(rng.integers(1, 6)):
            ang = rng.uniform(0.0, 2.0 * math.pi)
            lims.append((math.cos(ang), math.sin(ang), float(rng.choice([0.0, rng.uniform(0.0, 6.0)]))))
        gx, gy = _govern(float(w[0]), float(w[1]), lims)
        for nx, ny, c in lims:
            assert gx * nx + gy * ny <= c + 1e-9
        assert math.hypot(gx, gy) <= math.hypot(*w) * (1 + 1e-12)
        if all(w[0] * nx + w[1] * ny <= c for nx, ny, c in lims):
            assert (gx, gy) == (w[0], w[1])


def test_governed_reference_slides_along_a_neighbour():
    """One neighbour straight east at a gap of 4 m: the desired velocity's eastward component is
    cut to sqrt(2 a gap) and the northward one kept; at a gap of 0 only moving away or along is
    left; a neighbour behind changes nothing."""
    a = paper(nominal="smooth")
    decel = a.smooth_stop_fraction * U_MAX
    lims = stopping_limits(0.0, 0.0, [((55.0, 0.0), 51.0)], [], (), decel)
    assert lims == [pytest.approx((1.0, 0.0, math.sqrt(2.0 * decel * 4.0)))]
    ux, uy, ref = nominal_command(-1e5, -1e5, 0.0, 0.0, a, VehicleParams(), (0.0, 0.0), 10.0, lims)
    v_ref = a.smooth_speed_fraction * V_MAX
    assert math.sqrt(2.0 * decel * 4.0) < v_ref / math.sqrt(2.0)  # the bound cuts the eastward component
    assert ref == pytest.approx((math.sqrt(2.0 * decel * 4.0), v_ref / math.sqrt(2.0)))
    lims0 = stopping_limits(0.0, 0.0, [((51.0, 0.0), 51.0)], [], (), decel)
    _, _, ref = nominal_command(-1e5, -1e5, 0.0, 0.0, a, VehicleParams(), (0.0, 0.0), 10.0, lims0)
    assert ref == pytest.approx((0.0, v_ref / math.sqrt(2.0)))
    behind = stopping_limits(0.0, 0.0, [((-60.0, 0.0), 51.0)], [], (), decel)
    assert nominal_command(-1e5, 0.0, 0.0, 0.0, a, VehicleParams(), (0.0, 0.0), 10.0, behind)[2] == \
        pytest.approx((v_ref, 0.0))


def test_smooth_nominal_alone_arrives_slowly_at_a_static_neighbour():
    """A gradient pulling straight into a static neighbour, the vehicle at the reference speed and
    driven by the smooth nominal alone (no QP, exact ZOH): with the stopping bound it reaches the
    clearance at under half the reference speed (1.6 against 4.75 m/s) and stops within a few metres of it; without it (fraction 0) it
    drives through at the reference speed. The safety rows keep the rest (they are unchanged)."""
    veh = VehicleParams()
    out = {}
    for frac in (0.0, 0.5):
        a = paper(nominal="smooth", smooth_stop_fraction=frac)
        p, v = np.zeros(2), np.array([4.75, 0.0])
        ref = (4.75, 0.0)
        q, clear = np.array([500.0, 0.0]), 51.0
        worst, speed_in = math.inf, 0.0
        for _ in range(3000):
            lims = stopping_limits(p[0], p[1], [(tuple(q), clear)], [], (), frac * U_MAX) if frac > 0 else ()
            ux, uy, ref = nominal_command(-1e5, 0.0, v[0], v[1], a, veh, ref, DT, lims)
            u = np.array([ux, uy])
            p, v = p + v * DT + 0.5 * u * DT * DT, v + u * DT
            gap = float(np.linalg.norm(q - p)) - clear
            worst = min(worst, gap)
            if gap <= 0.0:
                speed_in = max(speed_in, float(v[0]))
        out[frac] = (worst, speed_in)
    assert out[0.0][0] < -50.0 and out[0.0][1] > 4.0  # straight through the neighbour
    assert -5.0 < out[0.5][0] and out[0.5][1] < 2.0, out[0.5]
