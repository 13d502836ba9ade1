"""Exact zero-order-hold double integrator (Eq. 10) and the actuator box (Table 1).

Continuous model per agent: p' = v, v' = u. With u held constant over a step of
length dt (zero-order hold) the exact discrete transition is

    p(t + dt) = p + v dt + 1/2 u dt^2,
    v(t + dt) = v + u dt.

Arrays are (N, 2) in metres, m/s and m/s^2 (one row per agent, columns x, y); the
functions also accept any leading shape (..., 2). Pure functions: no state, no RNG.
"""

from __future__ import annotations

import numpy as np

__all__ = ["step", "clip_box"]


def step(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One exact ZOH step of the double integrator (Eq. 10).

    ``p`` positions (m), ``v`` velocities (m/s), ``u`` accelerations (m/s^2), all of
    shape (N, 2); ``dt`` the step length (s, > 0). Returns new arrays ``(p', v')``
    with p' = p + v dt + u dt^2 / 2 and v' = v + u dt. The inputs are not modified.
    """
    dt = float(dt)
    if not (dt > 0.0 and np.isfinite(dt)):
        raise ValueError(f"dt: expected a finite number > 0, found {dt!r}")
    p = np.asarray(p, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if not (p.shape == v.shape == u.shape) or p.shape[-1:] != (2,):
        raise ValueError(
            f"p, v, u: expected equal shapes (..., 2), found {p.shape}, {v.shape}, {u.shape}"
        )
    p_next = p + v * dt + (0.5 * dt * dt) * u
    v_next = v + u * dt
    return p_next, v_next


def clip_box(u: np.ndarray, u_max) -> np.ndarray:
    """Apply the actuator box |u_x| <= u_max, |u_y| <= u_max per axis (Table 1:
    "maximum acceleration limit in X/Y direction").

    ``u`` (N, 2) in m/s^2; ``u_max`` a scalar or one limit per agent, shape (N,), in
    m/s^2 (> 0). Non-finite commands (NaN) become 0, so a broken controller cannot
    inject NaN into the truth. Returns a new array.
    """
    u = np.asarray(u, dtype=np.float64)
    lim = np.asarray(u_max, dtype=np.float64)
    if lim.ndim == 1:
        lim = lim[:, None]
    if np.any(~(lim > 0)):
        raise ValueError(f"u_max: expected values > 0, found {np.asarray(u_max).tolist()!r}")
    out = np.where(np.isnan(u), 0.0, u)
    return np.clip(out, -lim, lim)
