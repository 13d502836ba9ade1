"""Long time series thinned for drawing where the picture does not change
(docs/recording.md "Figures"): window minima for distances, min/max envelopes for the rest."""

from __future__ import annotations

import math

import numpy as np

MAX_POINTS = 3000
"""Points per drawn time series (after decimation); runs shorter than this are drawn as is."""


def _windows(t, y, max_points: int, per_window: int = 1):
    """Checked float copies of ``t``, ``y`` and ``y`` cut into NaN-padded windows (None when
    no decimation is needed: at most ``max_points`` samples)."""
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if t.shape != y.shape or t.ndim != 1:
        raise ValueError(f"t, y: expected equal 1-D shapes, found {t.shape}, {y.shape}")
    n = t.size
    if n <= max_points:
        return t.copy(), y.copy(), None
    w = max(1, math.ceil(n / max(1, max_points // per_window)))  # samples per window
    m = math.ceil(n / w)
    ypad = np.full(m * w, np.nan)
    ypad[:n] = y
    return t, y, ypad.reshape(m, w)


def decimate_min(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Window minima for drawing: ``t``, ``y`` (K,) unchanged (copies) when K <= ``max_points``,
    else per window of ceil(K / max_points) samples the smallest (at its own time), so every dip
    survives; NaN ignored, an all-NaN window one NaN (a gap)."""
    t, y, blocks = _windows(t, y, max_points)
    if blocks is None:
        return t, y
    n, (m, w) = t.size, blocks.shape
    nan = np.isnan(blocks)
    idx = np.argmin(np.where(nan, np.inf, blocks), axis=1) + np.arange(m) * w
    idx = np.minimum(idx, n - 1)
    all_nan = nan.all(axis=1)
    return t[idx], np.where(all_nan, np.nan, y[idx])


def decimate_envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Min/max envelope of a time series for drawing: per window, its minimum and maximum
    samples in time order (at most ``max_points`` points). Unchanged when K <=
    ``max_points``. Keeps saturation at the actuator box and chattering visible."""
    t, y, blocks = _windows(t, y, max_points, per_window=2)
    if blocks is None:
        return t, y
    n, (m, w) = t.size, blocks.shape
    nan = np.isnan(blocks)
    base = np.arange(m) * w
    i_lo = np.argmin(np.where(nan, np.inf, blocks), axis=1) + base
    i_hi = np.argmax(np.where(nan, -np.inf, blocks), axis=1) + base
    i_lo, i_hi = np.minimum(i_lo, n - 1), np.minimum(i_hi, n - 1)
    first, second = np.minimum(i_lo, i_hi), np.maximum(i_lo, i_hi)
    idx = np.stack([first, second], axis=1).reshape(-1)
    yy = y[idx]
    yy[np.repeat(nan.all(axis=1), 2)] = np.nan
    return t[idx], yy
