"""Tests of faults.current.

Statistical tests use fixed seeds and bounds of at least 4 standard errors (stated next to each),
so they are deterministic.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus.declare import FieldError
from faults.current import LAMB_OSEEN_PEAK, LAMB_OSEEN_PEAK_X, Current, CurrentParams, validate_current_params

DOMAIN = (-500.0, -300.0, 700.0, 900.0)


def series(params: CurrentParams, seed: int, ticks: int, step_s: float = 1.0) -> np.ndarray:
    cur = Current(params, np.random.default_rng(seed), step_s)
    out = np.empty((ticks, 2))
    for k in range(ticks):
        out[k] = cur.uniform
        cur.advance()
    return out


# ---- the Gauss-Markov uniform part ---------------------------------------------------

def test_ou_stationary_mean_std_and_autocorrelation():
    tau, dt, sigma, mean = 20.0, 1.0, 0.1, (0.3, -0.2)
    prm = CurrentParams(model="gauss_markov", mean_mps=mean, sigma_mps=sigma, tau_s=tau,
                        min_mps=(-5.0, -5.0), max_mps=(5.0, 5.0))
    x = series(prm, 7, 200_000 + 400, dt)[400:]  # burn-in 20 tau from the mean
    # about T dt / (2 tau) = 5000 independent samples per component: the sample mean's standard
    # error is sigma / sqrt(5000) = 0.0014, the std's 1 %, a lag's autocorrelation's < 0.01
    assert np.allclose(x.mean(axis=0), mean, atol=0.006)
    assert np.allclose(x.std(axis=0), sigma, rtol=0.04)
    d = x - x.mean(axis=0)
    for lag in (1, 5, 20):
        rho = (d[:-lag] * d[lag:]).mean(axis=0) / d.var(axis=0)
        assert np.allclose(rho, math.exp(-lag * dt / tau), atol=0.03), (lag, rho)


def test_ou_statistics_do_not_depend_on_the_tick():
    """The exact discretisation: the same tau and sigma at dt = 0.1 s and at dt = 2 s."""
    prm = CurrentParams(model="gauss_markov", sigma_mps=0.2, tau_s=5.0, min_mps=(-9.0, -9.0), max_mps=(9.0, 9.0))
    fine = series(prm, 1, 100_000, 0.1)[::20]  # every 2 s
    coarse = series(prm, 2, 5_000, 2.0)
    for x in (fine, coarse):  # 5000 samples, e^{-2/5} = 0.67 apart: standard errors 1.5 %, 0.011
        assert np.allclose(x.std(axis=0), 0.2, rtol=0.08)
        d = x - x.mean(axis=0)
        rho = (d[:-1] * d[1:]).mean(axis=0) / d.var(axis=0)
        assert np.allclose(rho, math.exp(-0.4), atol=0.05)


def test_clamping():
    prm = CurrentParams(model="gauss_markov", mean_mps=(0.1, 0.0), sigma_mps=1.0, tau_s=3.0,
                        min_mps=(-0.2, -0.5), max_mps=(0.4, 0.3))
    x = series(prm, 3, 5_000)
    assert (x >= [-0.2, -0.5]).all() and (x <= [0.4, 0.3]).all()
    for col, lo, hi in ((0, -0.2, 0.4), (1, -0.5, 0.3)):  # sigma far wider than the box: it sticks to both
        assert (x[:, col] == lo).mean() > 0.2 and (x[:, col] == hi).mean() > 0.2


def test_same_seed_same_series_and_two_normals_per_tick():
    prm = CurrentParams(model="gauss_markov", sigma_mps=0.1, tau_s=30.0)
    a, b, c = series(prm, 11, 300), series(prm, 11, 300), series(prm, 12, 300)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    rng = np.random.default_rng(5)
    cur = Current(prm, rng, 0.5)
    cur.advance()
    cur.advance()
    ref = np.random.default_rng(5)
    ref.standard_normal(4)
    assert rng.bit_generator.state == ref.bit_generator.state


def test_model_none_draws_nothing_and_returns_zeros():
    rng = np.random.default_rng(0)
    before = rng.bit_generator.state
    cur = Current(CurrentParams(), rng, 0.1)
    p = np.random.default_rng(1).uniform(-1e3, 1e3, (50, 2))
    for _ in range(10):
        assert np.array_equal(cur.velocity_at(p), np.zeros((50, 2)))
        cur.advance()
    assert rng.bit_generator.state == before
    assert cur.speed_bound(DOMAIN) == 0.0 and cur.shear_bound() == 0.0


# ---- the spatial field ----------------------------------------------------------------

def test_shear_formula():
    prm = CurrentParams(model="gauss_markov", mean_mps=(0.2, 0.1), field="shear", shear_per_s=0.002,
                        shear_origin_m=100.0)
    cur = Current(prm, np.random.default_rng(0))
    p = np.array([[0.0, 100.0], [50.0, 600.0], [-3.0, -400.0]])
    assert np.allclose(cur.field_at(p), [[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0]])
    assert np.allclose(cur.velocity_at(p), [[0.2, 0.1], [1.2, 0.1], [-0.8, 0.1]])
    assert cur.shear_bound() == 0.002
    assert cur.speed_bound(DOMAIN) == pytest.approx(math.hypot(1.0, 1.0) + 0.002 * 800.0)


def test_vortex_formula():
    gamma, rc, c = 600.0, 80.0, np.array([100.0, 200.0])
    cur = Current(CurrentParams(field="vortex", vortex_center_m=tuple(c), vortex_circulation_m2ps=gamma,
                                vortex_core_m=rc), np.random.default_rng(0))
    p = c + np.array([[0.0, 0.0], [rc, 0.0], [0.0, 3 * rc], [LAMB_OSEEN_PEAK_X * rc, 0.0], [1e4, 0.0], [1e-9, 0.0]])
    u = cur.velocity_at(p)
    k = gamma / (2 * math.pi)
    assert np.allclose(u[0], 0.0)
    assert np.allclose(u[1], [0.0, k / rc * (1 - math.exp(-1))])  # counter-clockwise for gamma > 0
    assert np.allclose(u[2], [-k / (3 * rc) * (1 - math.exp(-9)), 0.0])
    assert np.allclose(u[3], [0.0, k / rc * LAMB_OSEEN_PEAK])
    assert np.allclose(u[4], [0.0, k / 1e4])  # far field: a point vortex
    assert np.allclose(u[5], [0.0, k / rc**2 * 1e-9], rtol=1e-4, atol=0)  # solid rotation (1e-9 m: rounded)
    x = np.linspace(0.01, 5, 100_001)
    assert np.max(-np.expm1(-x * x) / x) == pytest.approx(LAMB_OSEEN_PEAK, rel=1e-9)
    cw = Current(CurrentParams(field="vortex", vortex_center_m=tuple(c), vortex_circulation_m2ps=-gamma,
                               vortex_core_m=rc), np.random.default_rng(0))
    assert np.allclose(cw.velocity_at(p), -u)


FIELDS = [CurrentParams(field="shear", shear_per_s=-0.003, shear_origin_m=250.0),
          CurrentParams(field="vortex", vortex_center_m=(100.0, 300.0), vortex_circulation_m2ps=900.0,
                        vortex_core_m=60.0),
          CurrentParams(model="gauss_markov", mean_mps=(0.3, 0.0), sigma_mps=0.2, min_mps=(-0.1, -0.4),
                        max_mps=(0.6, 0.2), field="vortex", vortex_center_m=(-900.0, 300.0),
                        vortex_circulation_m2ps=-2000.0, vortex_core_m=150.0)]


@pytest.mark.parametrize("prm", FIELDS, ids=["shear", "vortex", "gm+outside-vortex"])
def test_lipschitz_bound_on_random_pairs(prm):
    cur = Current(prm, np.random.default_rng(0))
    L = cur.shear_bound()
    rng = np.random.default_rng(42)
    c = np.array(prm.vortex_center_m)
    p = np.concatenate([rng.uniform(-1500, 1500, (20_000, 2)), c + rng.normal(0, prm.vortex_core_m, (20_000, 2))])
    q = np.concatenate([rng.uniform(-1500, 1500, (20_000, 2)), p[20_000:] + rng.normal(0, 5.0, (20_000, 2))])
    ratio = np.linalg.norm(cur.field_at(p) - cur.field_at(q), axis=1) / np.linalg.norm(p - q, axis=1)
    assert ratio.max() <= L * (1 + 1e-9)
    assert ratio.max() >= 0.95 * L  # the bound is tight: reached near the centre / everywhere for the shear


@pytest.mark.parametrize("prm", FIELDS, ids=["shear", "vortex", "gm+outside-vortex"])
def test_speed_bound_holds_on_a_grid(prm):
    cur = Current(prm, np.random.default_rng(3), 1.0)
    x0, y0, x1, y1 = DOMAIN
    g = np.stack(np.meshgrid(np.linspace(x0, x1, 241), np.linspace(y0, y1, 241)), -1).reshape(-1, 2)
    w = cur.speed_bound(DOMAIN)
    top = 0.0
    for _ in range(100 if prm.model == "gauss_markov" else 1):
        top = max(top, np.linalg.norm(cur.velocity_at(g), axis=1).max())
        cur.advance()
    assert top <= w * (1 + 1e-12)
    field_top = np.linalg.norm(cur.field_at(g), axis=1).max()
    uniform_w = 0.0 if prm.model == "none" else math.hypot(0.6, 0.4)
    assert field_top >= 0.99 * (w - uniform_w)  # the field's part is tight on a fine grid


def test_speed_bound_vortex_outside_the_domain_uses_the_nearest_point():
    prm = CurrentParams(field="vortex", vortex_center_m=(0.0, 0.0), vortex_circulation_m2ps=1000.0,
                        vortex_core_m=10.0)
    w = Current(prm, np.random.default_rng(0)).speed_bound((100.0, -50.0, 300.0, 50.0))
    assert w == pytest.approx(1000.0 / (2 * math.pi * 100.0) * -math.expm1(-100.0))


# ---- validation -----------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, message", [
    (dict(model="drift"), "current.model: expected one of 'none', 'gauss_markov', found 'drift'"),
    (dict(model="gauss_markov", tau_s=0.0), "current.tau_s: expected a finite number > 0, found 0.0"),
    (dict(model="gauss_markov", sigma_mps=-0.1), "current.sigma_mps: expected a finite number >= 0, found -0.1"),
    (dict(mean_mps=(0.2, 0.0)), "current.mean_mps: expected [0, 0] with model = 'none' (set model = "
                                "'gauss_markov'), found [0.2, 0.0]"),
    (dict(sigma_mps=0.1), "current.sigma_mps: expected 0 with model = 'none' (set model = 'gauss_markov'), found 0.1"),
    (dict(model="gauss_markov", mean_mps=(0.0, 1.5)),
     "current.mean_mps[1]: expected in [min_mps[1], max_mps[1]] = [-1, 1] (y component), found 1.5"),
    (dict(model="gauss_markov", min_mps=(0.5, -1.0), max_mps=(0.2, 1.0)),
     "current.max_mps[0]: expected >= min_mps[0] = 0.5 (x component), found 0.2"),
    (dict(shear_per_s=0.01), "current.shear_per_s: expected 0 with field = 'uniform' (set field = 'shear'), found 0.01"),
    (dict(field="shear", vortex_circulation_m2ps=5.0),
     "current.vortex_circulation_m2ps: expected 0 with field = 'shear' (set field = 'vortex'), found 5.0"),
    (dict(field="vortex", vortex_core_m=0.0), "current.vortex_core_m: expected a finite number > 0, found 0.0"),
    (dict(field="swirl"), "current.field: expected one of 'uniform', 'shear', 'vortex', found 'swirl'"),
])
def test_validation_messages(kwargs, message):
    with pytest.raises(FieldError) as err:
        validate_current_params(CurrentParams(**kwargs))
    assert str(err.value) == message
    with pytest.raises(FieldError):
        Current(CurrentParams(**kwargs), np.random.default_rng(0))


def test_constructor_and_argument_checks():
    validate_current_params(CurrentParams())  # the defaults: no current
    with pytest.raises(TypeError, match="rng: expected a numpy.random.Generator, found int"):
        Current(CurrentParams(), 3)
    with pytest.raises(FieldError, match=r"^step_s: expected a finite number > 0, found 0$"):
        Current(CurrentParams(), np.random.default_rng(0), 0)
    cur = Current(CurrentParams(), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"^p: expected shape \(N, 2\), found \(3,\)$"):
        cur.velocity_at(np.zeros(3))
    with pytest.raises(FieldError, match=r"^bounds_m: expected x_min < x_max and y_min < y_max"):
        cur.speed_bound((0.0, 0.0, -1.0, 5.0))
