"""A reference for ``world.truth.metrics.compute_metrics``: the same metrics from running
sums, one tick at a time, written without the batch code's arrays over the run."""

from __future__ import annotations

import math

import numpy as np

from world.truth.metrics import (
    CTIME_CV_THRESHOLD, REVERSAL_FRACTION, Metrics, _none_if_nan, _reversing, obstacle_distance,
    pair_distance_min, ratio_spread,
)


class OnlineMetrics:
    """The metrics accumulated one tick at a time: ``update(...)`` per tick, the current
    ratio spread in :attr:`cv`, and :meth:`result`, which tests/world/test_metrics.py holds
    equal to ``compute_metrics`` over the ticks seen."""

    def __init__(self, *, obstacle_centers=None, obstacle_radii=None,
                 d_safe_m: float, ctime_threshold: float = CTIME_CV_THRESHOLD, dt_s: float | None = None,
                 u_max=None):
        self._c = np.asarray([] if obstacle_centers is None else obstacle_centers, dtype=np.float64).reshape(-1, 2)
        self._r = np.asarray([] if obstacle_radii is None else obstacle_radii, dtype=np.float64).reshape(-1)
        self._d = float(d_safe_m)
        self._thr = float(ctime_threshold)
        self._first_ok_t: float | None = None  # start of the current run of ok ticks
        self.std = math.nan
        self.cv = math.nan
        self._pair = math.inf
        self._obs = math.inf
        self._v = self._va = self._vo = 0
        self._rt_sum = 0.0
        self._rt_n = 0
        self.ticks = 0
        self._dt, self._u_max = dt_s, u_max
        self._u_prev: np.ndarray | None = None
        self._tv_sum = self._energy_sum = 0.0
        self._reversals = 0
        self._u_ticks = 0

    def update(self, t: float, p: np.ndarray, ratios: np.ndarray, *,
               compute_ms: np.ndarray | None = None, alive: np.ndarray | None = None,
               u: np.ndarray | None = None) -> None:
        """Add one tick: time ``t`` (s), positions (N, 2), ratios (N,), compute (N,) ms,
        alive (N,) bool, applied commands ``u`` (N, 2) m/s^2 (every tick or none)."""
        if u is not None:
            u = np.asarray(u, dtype=np.float64)
            n = u.shape[0]
            self._energy_sum += float(np.einsum("nc,nc->", u, u)) / n
            if self._u_prev is not None:
                du = u - self._u_prev
                self._tv_sum += float(np.sqrt(np.einsum("nc,nc->n", du, du)).mean()) / self._dt
                lim = REVERSAL_FRACTION * np.broadcast_to(np.asarray(self._u_max, dtype=np.float64), (n,))[:, None]
                self._reversals += bool(_reversing(self._u_prev, u, lim))
            self._u_prev = u
            self._u_ticks += 1
        p = np.asarray(p, dtype=np.float64)[None]
        std, cv = ratio_spread(np.asarray(ratios, dtype=np.float64)[None],
                               None if alive is None else np.asarray(alive, dtype=bool)[None])
        self.std, self.cv = float(std[0]), float(cv[0])
        if self.cv <= self._thr:
            if self._first_ok_t is None:
                self._first_ok_t = float(t)
        else:
            self._first_ok_t = None
        pair = float(pair_distance_min(p)[0])
        obs = float(obstacle_distance(p, self._c, self._r).min()) if p.shape[1] else math.inf
        self._pair = min(self._pair, pair)
        self._obs = min(self._obs, obs)
        ba, bo = pair < self._d, obs < self._d
        self._va += ba
        self._vo += bo
        self._v += ba or bo
        if compute_ms is not None:
            c = np.asarray(compute_ms, dtype=np.float64)
            mask = np.isfinite(c) if alive is None else (np.isfinite(c) & np.asarray(alive, dtype=bool))
            self._rt_sum += float(c[mask].sum())
            self._rt_n += int(mask.sum())
        self.ticks += 1

    def result(self) -> Metrics:
        """The metrics of the ticks seen so far."""
        if self.ticks == 0:
            raise ValueError("OnlineMetrics: expected at least one tick, found 0")
        return Metrics(
            ccost=_none_if_nan(self.std), ccost_cv=_none_if_nan(self.cv), ctime_s=self._first_ok_t,
            mod_m=None if not math.isfinite(self._obs) else max(0.0, self._obs),
            mod_signed_m=_none_if_nan(self._obs), mad_m=_none_if_nan(self._pair),
            violations=int(self._v), violations_auv=int(self._va), violations_obstacle=int(self._vo),
            runtime_ms=(self._rt_sum / self._rt_n) if self._rt_n else None,
            **({} if not self._u_ticks else {
                "input_tv_mps3": self._tv_sum / (self._u_ticks - 1) if self._u_ticks > 1 else None,
                "input_reversals": self._reversals, "input_energy": self._energy_sum / self._u_ticks}),
        )
