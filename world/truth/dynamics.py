"""Exact zero-order-hold double integrator (Eq. 10) and the actuator box (Table 1).
p' = v, v' = u with u held over dt: p + v dt + u dt^2 / 2, v + u dt. Arrays (..., 2) in m, m/s,
m/s^2; pure functions."""

from __future__ import annotations

import numpy as np

__all__ = ["step", "clip_box"]


def step(p: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One exact ZOH step (Eq. 10) of ``p``, ``v`` under ``u`` (N, 2) over ``dt`` (s, > 0):
    new arrays ``(p', v')``."""
    dt = float(dt)
    if not (dt > 0.0 and np.isfinite(dt)):
        raise ValueError(f"dt: expected a finite number > 0, found {dt!r}")
    p = np.asarray(p, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if not (p.shape == v.shape == u.shape) or p.shape[-1:] != (2,):
        raise ValueError(f"p, v, u: expected equal shapes (..., 2), found {p.shape}, {v.shape}, {u.shape}")
    return p + v * dt + (0.5 * dt * dt) * u, v + u * dt


def clip_box(u: np.ndarray, u_max) -> np.ndarray:
    """The actuator box |u_x|, |u_y| <= ``u_max`` (Table 1; a scalar or one per agent) of
    ``u`` (N, 2) m/s^2 as a new array; non-finite commands become 0."""
    u = np.asarray(u, dtype=np.float64)
    lim = np.asarray(u_max, dtype=np.float64)
    if lim.ndim == 1:
        lim = lim[:, None]
    if np.any(~(lim > 0)):
        raise ValueError(f"u_max: expected values > 0, found {np.asarray(u_max).tolist()!r}")
    return np.clip(np.where(np.isnan(u), 0.0, u), -lim, lim)
