"""Tests of faults.navigation.

Statistical tests use fixed seeds and bounds of at least 4 standard errors (stated next to each),
so they are deterministic.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from bus.declare import FieldError
from faults.navigation import Navigation, NavigationParams, chi2_2_quantile, validate_navigation_params

DR = dict(model="dead_reckoning")


def rotation(a):
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def run(params: NavigationParams, n: int, ticks: int, step_s: float, seed, *, speed: float = 2.0,
        turn_rad_s: float = 0.0, fix_delivered=None, nees: bool = False):
    """Vehicles from random starts (vehicle i's the same whatever n) at constant speed, headings
    turning at ``turn_rad_s``; returns the navigation and per tick the true positions and
    velocities, the estimates, radii and (``nees``) the normalised estimation errors squared."""
    nav = Navigation(params, n, np.random.default_rng(seed) if isinstance(seed, int) else seed, step_s)
    start = np.random.default_rng(12345).uniform(0, 1, (1000, 3))[:n]
    head = 2 * np.pi * start[:, 0]
    p = 600 * start[:, 1:] - 300
    v = speed * np.stack([np.cos(head), np.sin(head)], 1)
    nav.reset(p, v)
    out = {k: [] for k in ("p", "v", "est", "v_est", "radius", "nees")}
    start = {"p0": p.copy(), "est0": nav.estimate()[0]}
    for k in range(1, ticks + 1):
        head = head + turn_rad_s * step_s
        vn = speed * np.stack([np.cos(head), np.sin(head)], 1)
        p = p + 0.5 * (v + vn) * step_s
        v = vn
        est, v_est, radius = nav.step(k * step_s, p, v, fix_delivered=fix_delivered)
        e = est - p
        out["p"].append(p)
        out["v"].append(v)
        out["est"].append(est)
        out["v_est"].append(v_est)
        out["radius"].append(radius)
        if nees:
            out["nees"].append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(nav.covariance()), e))
    return nav, {**{k: np.array(v) for k, v in out.items()}, **start}


def test_model_none_is_exact_and_draws_nothing():
    rng = np.random.default_rng(3)
    before = rng.bit_generator.state
    nav, out = run(NavigationParams(), 4, 30, 0.1, rng)
    assert np.array_equal(out["est"], out["p"]) and not out["radius"].any()
    assert np.array_equal(nav.errors(out["p"][-1]), np.zeros(4))
    assert rng.bit_generator.state == before
    assert not nav.covariance().any()


def test_chi2_quantile():
    from scipy.stats import chi2

    for c in (0.5, 0.9, 0.99, 0.999):
        assert chi2_2_quantile(c) == pytest.approx(chi2.ppf(c, 2), rel=1e-12)


# ---- dead reckoning without fixes --------------------------------------------------------

@pytest.mark.parametrize("f, heading_deg", [(0.005, 0.0), (0.015, 0.0), (0.002, 0.5)])
def test_drift_rms_without_fixes(f, heading_deg):
    """After D = 500 m straight: RMS = sqrt(f^2 D (D + D_ref) / 2 + (sigma_psi D)^2) (the module
    docstring), about f D. 400 vehicles: the mean square's standard error is at most 7 %, the RMS's
    3.5 %; the bound is 15 %."""
    prm = NavigationParams(**DR, drift_fraction=f, heading_error_deg=heading_deg)
    D = 500.0
    nav, out = run(prm, 400, 250, 1.0, 1)
    err = nav.errors(out["p"][-1])
    rms = math.sqrt(np.mean(err ** 2))
    expected = math.sqrt(f * f * D * (D + prm.drift_ref_m) / 2 + (math.radians(heading_deg) * D) ** 2)
    assert rms == pytest.approx(expected, rel=0.15)
    if heading_deg == 0.0:
        assert 0.5 * f * D <= rms <= 2.0 * f * D
    # the filter predicts the same spread (its P alone, no truth)
    assert math.sqrt(np.trace(nav.covariance(), axis1=1, axis2=2).mean()) == pytest.approx(expected, rel=0.02)


def test_heading_bias_rotates_the_track():
    prm = NavigationParams(**DR, drift_fraction=0.0, heading_error_deg=5.0, confidence=0.95)
    nav, out = run(prm, 6, 200, 0.5, 9, turn_rad_s=0.01)
    psi = nav.heading_bias_rad
    assert np.abs(psi).max() > math.radians(1.0)  # the draw rotates visibly
    travelled = out["est"][-1] - out["est0"]
    true = out["p"][-1] - out["p0"]
    assert np.allclose(travelled, np.einsum("nij,nj->ni", rotation(psi), true), atol=1e-9)
    # the filter's uncertainty is the heading's, across the travelled chord
    chord = np.linalg.norm(travelled, axis=1)
    assert np.allclose(out["radius"][-1], math.sqrt(chi2_2_quantile(0.95)) * math.radians(5.0) * chord, rtol=1e-9)


# ---- fixes ---------------------------------------------------------------------------------

FIXED = NavigationParams(**DR, drift_fraction=0.01, heading_error_deg=1.0, initial_sigma_m=1.0, fix_period_s=10.0,
                         fix_station_m=(0.0, 0.0), fix_depth_m=50.0, fix_accuracy_fraction=0.005, confidence=0.9)


def test_fixes_bound_the_error_and_the_filter_is_consistent():
    """50 vehicles on 300 s circles for 600 s, a fix every 10 s. About 50 x 55 independent fix
    intervals: the NEES mean's standard error is about 0.04, the exceedance fraction's 0.006; the
    bounds are 5 of them (the exceedance is at most 1 - confidence: lambda_max is conservative)."""
    nav, out = run(FIXED, 50, 600, 1.0, 2, speed=1.5, turn_rad_s=2 * np.pi / 300, nees=True)
    err = np.linalg.norm(out["est"] - out["p"], axis=2)[50:]
    assert 1.8 <= out["nees"][50:].mean() <= 2.2
    exceed = (err > out["radius"][50:]).mean()
    assert 0.07 <= exceed <= 0.13
    assert np.array_equal(nav.fix_count, np.full(50, 60)) and not nav.fix_lost.any()
    # bounded: no worse in the last 100 s than in the first 100 s after the start transient
    assert err[-100:].max() < 1.2 * err[:100].max() and out["radius"][-100:].max() < 5.0
    dr, dr_out = run(dataclasses.replace(FIXED, fix_period_s=0.0), 50, 600, 1.0, 2, speed=1.5,
                     turn_rad_s=2 * np.pi / 300)
    assert np.sqrt(np.mean(dr.errors(dr_out["p"][-1]) ** 2)) > 4 * np.sqrt(np.mean(err[-1] ** 2))


def test_a_lost_fix_does_not_update():
    lost, lost_out = run(dataclasses.replace(FIXED, fix_loss=1.0), 5, 100, 1.0, 4)
    assert not lost.fix_count.any() and np.array_equal(lost.fix_lost, np.full(5, 10))
    assert (np.diff(lost_out["radius"], axis=0) >= -1e-12).all()  # no fix: the uncertainty only grows
    kept, kept_out = run(FIXED, 5, 100, 1.0, 4)
    assert (kept_out["radius"][10] < kept_out["radius"][8]).all()  # the fix at t = 10 s (tick index 9)
    # the loss draw is taken either way: the delivered mask picks vehicle 0's fixes, nobody else's
    mask = np.array([True, False, False, False, False])
    one, one_out = run(FIXED, 5, 100, 1.0, 4, fix_delivered=mask)
    assert np.array_equal(one_out["est"][:, 1:], lost_out["est"][:, 1:])
    assert np.array_equal(one_out["est"][:, 0], kept_out["est"][:, 0])
    assert np.array_equal(one.fix_count, [10, 0, 0, 0, 0])


def test_fix_schedule_and_draws_per_stream():
    """4 normals at reset, 2 per tick, 2 normals + 1 uniform more on a fix tick (t >= k period)."""
    prm = dataclasses.replace(FIXED, fix_period_s=0.3)
    streams = [np.random.default_rng(s) for s in (10, 11)]
    ref = [np.random.default_rng(s) for s in (10, 11)]
    nav = Navigation(prm, 2, streams, 0.1)
    nav.reset(np.zeros((2, 2)), np.zeros((2, 2)))
    for g in ref:
        g.standard_normal(4)
    fixes = []
    for k in range(1, 8):
        nav.step(k * 0.1, np.full((2, 2), 0.1 * k), np.ones((2, 2)))
        fix = k in (3, 6)
        fixes.append(int(nav.fix_count[0]))
        for g in ref:
            g.standard_normal(2)
            if fix:
                g.standard_normal(2)
                g.random()
        assert all(a.bit_generator.state == b.bit_generator.state for a, b in zip(streams, ref)), k
    assert fixes == [0, 0, 1, 1, 1, 2, 2]


def test_same_seed_same_result_and_streams_per_vehicle():
    a = run(FIXED, 5, 60, 1.0, 21)[1]["est"]
    b = run(FIXED, 5, 60, 1.0, 21)[1]["est"]
    c = run(FIXED, 5, 60, 1.0, 22)[1]["est"]
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # a vehicle's errors do not depend on the swarm's size
    a3 = run(FIXED, 3, 60, 1.0, 21)
    a5 = run(FIXED, 5, 60, 1.0, 21)
    e3 = a3[1]["est"] - a3[1]["p"]
    e5 = a5[1]["est"] - a5[1]["p"]
    assert np.array_equal(a3[0].heading_bias_rad, a5[0].heading_bias_rad[:3])
    assert np.allclose(e3, e5[:, :3], atol=1e-12)


def test_velocity_estimate_removes_the_learnt_bias():
    nav, out = run(FIXED, 20, 600, 1.0, 5, speed=1.5, turn_rad_s=2 * np.pi / 300)
    # the measured velocity is off by |(1 + s) R(psi) - I| |v|, the corrected one by much less
    raw = np.hypot(nav.scale_bias, nav.heading_bias_rad) * 1.5
    v_err = np.linalg.norm(out["v_est"][-1] - out["v"][-1], axis=1)
    assert np.median(v_err) < 0.3 * np.median(raw)


def test_step_cost_for_100_vehicles():
    """The brief: well under 1 ms per vehicle per 0.1 s tick (measured about 13 us, 55 us on a fix tick)."""
    nav = Navigation(dataclasses.replace(FIXED, fix_period_s=1.0), 100, np.random.default_rng(0), 0.1)
    p, v = np.zeros((100, 2)), np.ones((100, 2))
    nav.reset(p, v)
    t0 = time.perf_counter()
    for k in range(1, 21):
        nav.step(0.1 * k, p + 0.1 * k * v, v)
    assert (time.perf_counter() - t0) / 20 < 100 * 1e-3 / 2


# ---- validation ---------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, message", [
    (dict(model="gps"), "navigation.model: expected one of 'none', 'dead_reckoning', found 'gps'"),
    (dict(drift_fraction=1.5), "navigation.drift_fraction: expected a number in [0, 1], found 1.5"),
    (dict(drift_ref_m=0.0), "navigation.drift_ref_m: expected a finite number > 0, found 0.0"),
    (dict(heading_error_deg=45.0), "navigation.heading_error_deg: expected a number in [0, 30], found 45.0"),
    (dict(confidence=1.0), "navigation.confidence: expected a number in (0, 1), found 1.0"),
    (dict(fix_loss=-0.1), "navigation.fix_loss: expected a number in [0, 1], found -0.1"),
    (dict(fix_min_sigma_m=0.0), "navigation.fix_min_sigma_m: expected a finite number > 0, found 0.0"),
    (dict(fix_station_m=(1.0,)), "navigation.fix_station_m: expected a list of 2 finite numbers, found [1.0]"),
    (dict(fix_period_s=0.05), "navigation.fix_period_s: expected 0 or >= the step 0.1 s (one fix per tick at "
                              "most), found 0.05"),
])
def test_validation_messages(kwargs, message):
    with pytest.raises(FieldError) as err:
        validate_navigation_params(NavigationParams(**kwargs), step_s=0.1)
    assert str(err.value) == message
    with pytest.raises(FieldError):
        Navigation(NavigationParams(**kwargs), 3, np.random.default_rng(0), 0.1)


def test_argument_checks():
    validate_navigation_params(NavigationParams())
    with pytest.raises(TypeError, match=r"^rng: expected a numpy.random.Generator or a list of 3, found list$"):
        Navigation(NavigationParams(), 3, [np.random.default_rng(0)], 0.1)
    with pytest.raises(FieldError, match=r"^n: expected an integer >= 1, found 0$"):
        Navigation(NavigationParams(), 0, np.random.default_rng(0), 0.1)
    nav = Navigation(NavigationParams(**DR), 3, np.random.default_rng(0), 0.1)
    with pytest.raises(RuntimeError, match="before reset"):
        nav.step(0.1, np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"^p0: expected shape \(3, 2\), found \(2, 2\)$"):
        nav.reset(np.zeros((2, 2)), np.zeros((3, 2)))
    nav.reset(np.zeros((3, 2)), np.zeros((3, 2)))
    nav.step(0.1, np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"^t: expected a finite time after the previous tick 0.1, found 0.1$"):
        nav.step(0.1, np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"^v_true: expected finite values, found nan$"):
        nav.step(0.2, np.zeros((3, 2)), np.full((3, 2), np.nan))
