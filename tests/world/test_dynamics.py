import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from world.truth.dynamics import clip_box, step

finite = st.floats(-100, 100, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.lists(finite, min_size=6, max_size=6), st.floats(0.01, 1.0), st.integers(1, 40))
def test_constant_u_matches_analytic_solution(vals, dt, n):
    p0, v0, u = np.array(vals[:2]), np.array(vals[2:4]), np.array(vals[4:6])
    p, v = p0[None], v0[None]
    for _ in range(n):
        p, v = step(p, v, u[None], dt)
    t = n * dt
    np.testing.assert_allclose(p[0], p0 + v0 * t + 0.5 * u * t * t, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(v[0], v0 + u * t, rtol=1e-12, atol=1e-9)


def test_one_step_exact_and_pure():
    p = np.array([[1.0, 2.0], [3.0, 4.0]])
    v = np.array([[0.5, -1.0], [0.0, 0.0]])
    u = np.array([[1.5, -1.5], [0.2, 0.0]])
    p_copy = p.copy()
    p1, v1 = step(p, v, u, 0.1)
    np.testing.assert_array_equal(p1, p + v * 0.1 + 0.5 * 0.01 * u)
    np.testing.assert_array_equal(v1, v + u * 0.1)
    np.testing.assert_array_equal(p, p_copy)


def test_step_rejects_bad_input():
    z = np.zeros((2, 2))
    with pytest.raises(ValueError, match=r"^dt: expected a finite number > 0, found 0.0$"):
        step(z, z, z, 0.0)
    with pytest.raises(ValueError, match=r"^p, v, u: expected equal shapes"):
        step(z, z, np.zeros((3, 2)), 0.1)


def test_clip_box_per_axis_and_per_agent():
    u = np.array([[3.0, -0.5], [-4.0, 2.0], [np.nan, 1.0]])
    np.testing.assert_array_equal(clip_box(u, 1.5), [[1.5, -0.5], [-1.5, 1.5], [0.0, 1.0]])
    np.testing.assert_array_equal(clip_box(u, np.array([1.0, 2.0, 0.5])), [[1.0, -0.5], [-2.0, 2.0], [0.0, 0.5]])
    with pytest.raises(ValueError, match=r"^u_max: expected values > 0"):
        clip_box(u, 0.0)
