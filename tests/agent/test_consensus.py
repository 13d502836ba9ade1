"""Tests of agent.consensus: the readings of the bisector velocity in Eq. 33-38.

The radial force is checked against its definition, 1/2 (∫ phi ds) n_ij, integrated here
with an independent Gauss-Legendre rule over the cell's boundary pieces; its component along
each pair's axis against central finite differences of J (the exact directional derivative);
and the rotation term it drops against a case where that term vanishes by symmetry. The
capped force against its formula, and the three readings' linearisations about a balanced
configuration (the radial one has a divergent mode there, the exact and capped ones none).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from agent.consensus import consensus_gradient, stiffness
from agent.coverage import GaussianMixture, local_cell, partition
from agent.errors import CoverageError
from agent.params import BISECTOR_FORCES, PAPER_LAWS, AgentParams

DOMAIN = (0.0, 0.0, 5000.0, 5000.0)
PHI = GaussianMixture.paper()
E = np.array([1.0, 1.5, 2.0, 2.5, 3.0])
CLUSTER = np.array([[2450.0, 2255.0], [2632.0, 2312.0], [2200.0, 2407.0], [2381.0, 2438.0], [2288.0, 2523.0]])
RAD = np.full(5, 600.0)
XG, WG = np.polynomial.legendre.leggauss(40)


def _line_mass(a, b):
    """∫ phi ds along the segment a -> b (independent Gauss-Legendre, 40 nodes)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    q = a + (b - a) * (0.5 * (XG[:, None] + 1.0))
    phi = 0.3 + sum(np.exp(-1e-5 * ((q - c) ** 2).sum(1)) for c in ((2500, 4000), (1200, 1200), (3800, 1200)))
    return 0.5 * np.linalg.norm(b - a) * float(WG @ phi)


def _grad(*args, **kw):
    """consensus_gradient's (gx, gy) as an array."""
    return np.array(consensus_gradient(*args, **kw))


def _rows(cell, bisector):
    """The force rows the gradient uses, read back through it: R_i = 1, R_j = 0 for one j and 1
    for the others, c = 1 gives 2 F_j; all ratios 1 and c = 0 gives 2 F_M (own arcs)."""
    m = len(cell.boundary_force) - 1
    rows = []
    for j in range(m):
        r = np.ones(m)
        r[j] = 0.0
        rows.append(_grad(cell, 1.0, r, 1.0, bisector=bisector) / 2.0)
    rows.append(_grad(cell, 1.0, np.ones(m), 0.0, bisector=bisector) / 2.0)
    return np.array(rows)


def _cost_J(pos, mode="full"):
    T = partition(pos, RAD, PHI, DOMAIN, mode).workloads
    return float((T**2 / E).sum())


@pytest.mark.parametrize("mode", ["full", "sensing"])
def test_radial_rows_are_half_the_bisector_mass_along_the_axis(mode):
    i = 3
    others = [0, 1, 2, 4]
    cell = local_cell(CLUSTER[i], 600.0, CLUSTER[others], RAD[others], PHI, DOMAIN, mode=mode)
    f = _rows(cell, "radial")
    expect = np.zeros_like(f)
    for pc in cell.pieces:
        if pc.kind == "segment" and pc.owner >= 0:
            n = CLUSTER[others[pc.owner]] - CLUSTER[i]
            expect[pc.owner] += 0.5 * _line_mass(pc.start, pc.end) * n / np.linalg.norm(n)
    assert np.abs(expect[:-1]).sum() > 0.0
    np.testing.assert_allclose(f[:-1], expect[:-1], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(f[-1], cell.boundary_force[-1])  # own arcs: unchanged


def test_radial_and_exact_agree_along_every_pair_axis_and_with_finite_differences():
    """Moving p_i along n_ij translates the bisector with j: both readings give the exact
    directional derivative of J there; they differ only across the axes (the rotation)."""
    part = partition(CLUSTER, RAD, PHI, DOMAIN, "full")
    R = part.workloads / E
    i = 1
    o = list(part.others[i])
    cell = part.cells[i]
    g_ex = _grad(cell, R[i], R[o], bisector="exact")
    g_rad = _grad(cell, R[i], R[o], bisector="radial")
    assert np.linalg.norm(g_ex - g_rad) > 0.1 * np.linalg.norm(g_ex)  # the rotation term matters here
    # pair by pair: a two-agent system has one bisector, so one axis to compare along
    pos2 = CLUSTER[[0, 1]]
    E2 = E[[0, 1]]
    p2 = partition(pos2, RAD[:2], PHI, DOMAIN, "full")
    R2 = p2.workloads / E2
    n = (pos2[1] - pos2[0]) / np.linalg.norm(pos2[1] - pos2[0])
    g2_ex = _grad(p2.cells[0], R2[0], R2[[1]], bisector="exact")
    g2_rad = _grad(p2.cells[0], R2[0], R2[[1]], bisector="radial")
    h = 0.25

    def J2(p):
        T = partition(p, RAD[:2], PHI, DOMAIN, "full").workloads
        return float((T**2 / E2).sum())

    fd = (J2(pos2 + np.array([h * n, [0, 0]])) - J2(pos2 - np.array([h * n, [0, 0]]))) / (2 * h)
    assert g2_ex @ n == pytest.approx(fd, rel=1e-4)
    assert g2_rad @ n == pytest.approx(fd, rel=1e-4)
    t = np.array([-n[1], n[0]])
    assert abs(g2_rad @ t) <= 1e-9 * np.linalg.norm(g2_rad)
    assert abs(g2_ex @ t) > 1e-3 * np.linalg.norm(g2_ex)


def test_readings_coincide_when_the_bisector_mass_is_symmetric_about_the_axis():
    """Uniform density and a pair on the domain's horizontal midline: ∫ phi s ds = 0."""
    flat = GaussianMixture([[2500.0, 2500.0]], weights=[0.0], floor=1.0)
    pos = np.array([[2000.0, 2500.0], [3200.0, 2500.0]])
    part = partition(pos, RAD[:2], flat, DOMAIN, "full")
    R = part.workloads / E[:2]
    g_ex = _grad(part.cells[0], R[0], R[[1]], bisector="exact")
    g_rad = _grad(part.cells[0], R[0], R[[1]], bisector="radial")
    assert np.linalg.norm(g_ex) > 0.0
    np.testing.assert_allclose(g_rad, g_ex, rtol=1e-9, atol=1e-9 * np.linalg.norm(g_ex))


def test_radial_step_reduces_a_two_agent_imbalance():
    """A small step of both agents along -grad (radial) moves their ratios together."""
    pos = CLUSTER[[0, 1]].copy()
    E2 = E[[0, 1]]
    p = partition(pos, RAD[:2], PHI, DOMAIN, "full")
    R = p.workloads / E2
    g = np.array([_grad(p.cells[k], R[k], R[[1 - k]], bisector="radial")
                  for k in (0, 1)])
    step = 1.0 * g / np.abs(g).max()
    R_next = partition(pos - step, RAD[:2], PHI, DOMAIN, "full").workloads / E2
    assert abs(R_next[0] - R_next[1]) < abs(R[0] - R[1])


def test_bad_reading_and_bad_neighbour_rows_are_named():
    cell = local_cell(CLUSTER[0], 600.0, CLUSTER[1:], RAD[1:], PHI, DOMAIN, mode="full")
    with pytest.raises(CoverageError, match=re.escape(
            "bisector: expected one of ('exact', 'radial', 'capped'), found 'radail'")):
        _grad(cell, 1.0, np.ones(4), bisector="radail")


def test_parameter_choices_and_default():
    assert BISECTOR_FORCES == ("exact", "radial", "capped")
    assert AgentParams().bisector_force == "capped" and PAPER_LAWS["agent"]["bisector_force"] == "radial"


@pytest.mark.parametrize("seed", range(10))
def test_radial_gradient_is_the_projected_boundary_forces(seed):
    """The radial reading against its formula written here with numpy:
    2 (sum_j (R_i - R_j) (F_j . n_ij) n_ij + (R_i - c) F_M); the exact one without the projection."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(500.0, 4500.0, (6, 2))
    radii = np.full(6, 600.0)
    mode = ("full", "sensing")[seed % 2]
    i, o = 0, [1, 2, 3, 4, 5]
    cell = local_cell(pos[i], 600.0, pos[o], radii[o], PHI, DOMAIN, mode=mode)
    ratios = rng.uniform(0.0, 2000.0, 6)
    c = 908.0 if mode == "sensing" else 0.0
    f = cell.boundary_force
    n = (pos[o] - pos[i]) / np.linalg.norm(pos[o] - pos[i], axis=1)[:, None]
    w = ratios[i] - ratios[o]
    ref = 2.0 * (((f[:-1] * n).sum(1) * w) @ n + (ratios[i] - c) * f[-1])
    got = _grad(cell, ratios[i], ratios[o], c, bisector="radial")
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    ref_exact = 2.0 * (w @ f[:-1] + (ratios[i] - c) * f[-1])
    got_exact = _grad(cell, ratios[i], ratios[o], c, bisector="exact")
    np.testing.assert_allclose(got_exact, ref_exact, rtol=1e-12, atol=1e-12 * np.abs(ref_exact).max())
    # capped: the rotation term F - (F . n) n cut to at most |F . n| in length
    fn = (f[:-1] * n).sum(1)
    ft = f[:-1] - fn[:, None] * n
    tn = np.linalg.norm(ft, axis=1)
    scale = np.where(tn > np.abs(fn), np.abs(fn) / np.where(tn > 0.0, tn, 1.0), 1.0)
    f_cap = fn[:, None] * n + scale[:, None] * ft
    ref_cap = 2.0 * (w @ f_cap + (ratios[i] - c) * f[-1])
    got_cap = _grad(cell, ratios[i], ratios[o], c, bisector="capped")
    np.testing.assert_allclose(got_cap, ref_cap, rtol=1e-12, atol=1e-12 * np.abs(ref_cap).max())


# Five AUVs of Experiment 1 (E = 1 ... 3, the paper's phi, full partition) at a balanced
# configuration (all R_i equal, ccost_cv 1e-10), found by Gauss-Newton on R(P) from a random
# start; its closest pair is 294 m apart.
BALANCED = np.array([[4411.947949736857, 2821.1008118090845], [3846.930419435456, 1087.7114159473808],
                     [3041.108703638609, 1779.0810824990413], [2993.3606991214965, 1489.3865383136763],
                     [3751.6357208408267, 2856.5827562090676]])


def _linearised(pos, bisector, h=0.05):
    """The nominal field's linearisation about a balanced configuration as (d g / d R, d R / d P)
    ((2N, N), (N, 2N); g vanishes wherever all R are equal, so its geometric derivative does
    there; agent/consensus.py): d R / d P by central differences of the exact workloads,
    d g / d R read through consensus_gradient (linear in the ratios). Ratios in m^2 (unit 1)."""
    n = len(pos)

    def ratios(p):
        return partition(p, RAD[:n], PHI, DOMAIN, "full").workloads / E[:n]

    G = np.empty((n, 2 * n))
    for a in range(2 * n):
        d = np.zeros(2 * n)
        d[a] = h
        G[:, a] = (ratios(pos + d.reshape(n, 2)) - ratios(pos - d.reshape(n, 2))) / (2.0 * h)
    part = partition(pos, RAD[:n], PHI, DOMAIN, "full")
    D = np.zeros((2 * n, n))
    for i in range(n):
        o = list(part.others[i])
        for k in range(n):
            e = np.zeros(n)
            e[k] = 1.0
            D[2 * i:2 * i + 2, k] = _grad(part.cells[i], e[i], e[o], bisector=bisector)
    return D, G


def _equilibrium_modes(pos, bisector):
    """Eigenvalues of d g / d P about a balanced configuration (``_linearised``)."""
    D, G = _linearised(pos, bisector)
    return np.linalg.eigvals(D @ G)


def test_radial_field_diverges_from_a_balanced_configuration_the_capped_one_does_not():
    """Each eigenvalue mu of the linearised field is a mode x'' = -k_p mu x - k_d x' of the
    nominal law (Eq. 38): a real mu < 0 diverges whatever the gains. The radial reading has
    one at BALANCED (docs: agent/consensus.py, README "Larger swarms"); the exact field is a
    gradient (G^T G: none); the capped one keeps the exact rows where the rotation term is the
    smaller and has none either."""
    assert np.std(ratios := partition(BALANCED, RAD, PHI, DOMAIN, "full").workloads / E) < 1e-8 * ratios.mean()
    mu = {b: _equilibrium_modes(BALANCED, b) for b in BISECTOR_FORCES}
    assert mu["radial"].real.min() < -0.1 * np.abs(mu["radial"]).max()  # a divergent mode
    for b in ("exact", "capped"):
        scale = np.abs(mu[b]).max()
        assert mu[b].real.min() > -1e-6 * scale, b
        assert np.abs(mu[b].imag).max() < 1e-6 * scale, b  # real: no oscillatory mode either


def test_non_finite_ratio_is_named_on_the_radial_path():
    cell = local_cell(CLUSTER[0], 600.0, CLUSTER[1:], RAD[1:], PHI, DOMAIN, mode="full")
    with pytest.raises(CoverageError, match="ratios: expected finite values"):
        _grad(cell, 1.0, [1.0, np.nan, 1.0, 1.0], bisector="radial")
    with pytest.raises(CoverageError, match=re.escape("neighbour_ratios: expected shape (4,)")):
        _grad(cell, 1.0, [1.0, 1.0], bisector="radial")


def _sampled_radius(mu, kd=1.0, dt=0.1):
    """Spectral radius of the mode x'' = -mu x - kd x' under the zero-order hold of dt."""
    m = np.array([[1.0 - 0.5 * dt * dt * mu, dt - 0.5 * dt * dt * kd], [-dt * mu, 1.0 - dt * kd]], dtype=complex)
    return float(np.abs(np.linalg.eigvals(m)).max())


@pytest.mark.parametrize("bisector", BISECTOR_FORCES)
def test_stiffness_bounds_each_agents_own_block_of_the_linearised_field(bisector):
    """|| d g_i / d p_i || <= 2 S_i (unit 1) about BALANCED, and S_i is no loose bound (within 10x)."""
    D, G = _linearised(BALANCED, bisector)
    part = partition(BALANCED, RAD, PHI, DOMAIN, "full")
    for i in range(5):
        o = list(part.others[i])
        block = D[2 * i:2 * i + 2] @ G[:, 2 * i:2 * i + 2]
        s_i = stiffness(part.cells[i], E[i], E[o], bisector=bisector)
        assert np.linalg.norm(block, 2) <= 2.0 * s_i * (1.0 + 1e-6)
        assert np.linalg.norm(block, 2) >= 0.1 * 2.0 * s_i


def test_stiffness_cap_makes_the_sampled_loop_hold_the_exact_and_capped_fields():
    """With the paper's gains (k_p 0.5, k_d 1, Delta t 0.1 s, unit 929.79 m^2) the exact field's
    fastest mode at BALANCED is beyond what the sampled PD loop holds (spectral radius > 1);
    scaling each agent's rows to a stiffness of 5 s^-2 (``agent.stiffness_cap``) makes every mode
    stable, and a per-agent gain keeps the exact field's modes real and non-negative."""
    kp, unit, cap = 0.5, 929.79, 5.0
    part = partition(BALANCED, RAD, PHI, DOMAIN, "full")
    for bisector in ("exact", "capped"):
        D, G = _linearised(BALANCED, bisector)
        mu = kp / unit**2 * np.linalg.eigvals(D @ G)
        scale = np.ones(10)
        for i in range(5):
            o = list(part.others[i])
            sig = 2.0 * kp * stiffness(part.cells[i], E[i], E[o], bisector=bisector) / unit**2
            scale[2 * i:2 * i + 2] = min(1.0, cap / sig)
        mu_cap = kp / unit**2 * np.linalg.eigvals((scale[:, None] * D) @ G)
        if bisector == "exact":
            assert max(_sampled_radius(m) for m in mu) > 1.01
            assert mu_cap.real.min() > -1e-9 and np.abs(mu_cap.imag).max() < 1e-9
        assert max(_sampled_radius(m) for m in mu_cap) <= 1.0 + 1e-9, bisector
        assert np.abs(mu_cap).max() < 4.0 * cap


def test_stiffness_names_bad_input():
    cell = local_cell(CLUSTER[0], 600.0, CLUSTER[1:], RAD[1:], PHI, DOMAIN, mode="full")
    with pytest.raises(CoverageError, match=re.escape("neighbour_capabilities: expected 4 values, found 2")):
        stiffness(cell, 1.0, [1.0, 2.0])
    with pytest.raises(CoverageError, match="capabilities: expected positive values"):
        stiffness(cell, 1.0, [1.0, 2.0, 0.0, 1.0])
    with pytest.raises(CoverageError, match="bisector: expected one of"):
        stiffness(cell, 1.0, [1.0] * 4, bisector="radail")
