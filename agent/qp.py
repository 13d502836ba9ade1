"""The slack QP of Eq. 50, solved exactly by DAQP, and the braking fallback.

    min_x ||u - û||^2 + p δ^2   s.t.   A_k u + w_k δ >= b_k (every row k),
                                       -u_max <= u_x, u_y <= u_max (Table 1, per axis),  δ >= 0,

with x = (u_x, u_y, δ), ``p = safety.slack_penalty``. The collision rows carry the slack with their
weight ``w_k`` (agent/safety.py, the conventions), the velocity row with w = 0 (hard); the
link stage (agent/safety.py, "Link rows") solves a QP of the same form with its own rows.

**Solver.** DAQP (Arnström, Bemporad and Axehill, IEEE TAC 2022), a dual active-set method for
small dense QPs, exact on its working set: the box and δ >= 0 its simple bounds, the rows its
general constraints; a pure function of its input (no warm start). Its tolerances, ``PRIMAL_TOL``
and ``SING_TOL``, are tightened from DAQP's defaults (docs/design.md §4, "Safety"). If it reports
anything but an optimum, ``solve`` says so and the filter commands the **fallback**, maximum
braking in the box (``braking_command``), which never increases the speed.
"""

from __future__ import annotations

from typing import NamedTuple

import daqp
import numpy as np

__all__ = ["QPSolution", "SlackQP", "braking_command", "NOMINAL", "SOLVED"]

NOMINAL = "nominal feasible"  # the nominal command meets every row and the box: it is the optimum, δ = 0
SOLVED = "solved"  # DAQP's optimum
PRIMAL_TOL = 1.0e-12  # DAQP's primal feasibility tolerance (its default 1e-6 leaves a row up to that violated)
SING_TOL = 1.0e-13  # DAQP's singularity tolerance of a working-set pivot (its default 3.7e-11)
_INF = 1.0e30  # DAQP's infinity (a bound at or beyond it is absent)
_EXIT = {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit", -5: "nonconvex",
         -6: "overdetermined initial active set", -7: "time limit"}


class QPSolution(NamedTuple):
    """``x = (u_x, u_y, δ)`` (None if DAQP found no optimum), ``status`` (``NOMINAL``, ``SOLVED`` or
    why DAQP stopped) and DAQP's ``iterations`` (0 for the nominal)."""

    x: tuple | None
    status: str
    iterations: int


class SlackQP:
    """Eq. 50 for one vehicle: the slack ``penalty`` p and the box bound ``u_max`` (m/s^2) fixed,
    the nominal and the rows given per ``solve``."""

    def __init__(self, penalty: float, u_max: float):
        self.penalty, self.u_max = float(penalty), float(u_max)
        self._H = np.diag([2.0, 2.0, 2.0 * self.penalty])
        self._bounds_lo = np.array((-self.u_max, -self.u_max, 0.0))
        self._uppers: dict[int, np.ndarray] = {}

    def _upper(self, n: int) -> np.ndarray:
        """The upper bounds of the bounds and ``n`` rows (the rows have none), kept per n (DAQP does
        not write them)."""
        hi = self._uppers.get(n)
        if hi is None:
            hi = self._uppers[n] = np.full(n + 3, _INF)
            hi[:2] = self.u_max
        return hi

    def solve(self, ux: float, uy: float, rows: list) -> QPSolution:
        """The optimum for the nominal û = (``ux``, ``uy``) and ``rows`` = [(A_x, A_y, w, b), ...]
        (``A_x u_x + A_y u_y + w δ >= b``). The nominal itself when it is
        inside the box and meets every row exactly (then δ = 0 is optimal too)."""
        um = self.u_max
        if -um <= ux <= um and -um <= uy <= um and all(r[0] * ux + r[1] * uy >= r[3] for r in rows):
            return QPSolution((ux, uy, 0.0), NOMINAL, 0)
        a = np.array(rows, dtype=np.float64)  # (n, 4)
        x, _, flag, info = daqp.solve(self._H, np.array((-2.0 * ux, -2.0 * uy, 0.0)), a[:, :3].copy(),
                                      self._upper(len(rows)), np.concatenate((self._bounds_lo, a[:, 3])),
                                      primal_tol=PRIMAL_TOL, sing_tol=SING_TOL)
        if flag != 1:
            return QPSolution(None, f"DAQP exit flag {flag} ({_EXIT.get(flag, 'unknown')})", int(info["iterations"]))
        x0, x1, x2 = x.tolist()
        return QPSolution((x0, x1, x2), SOLVED, int(info["iterations"]))


def braking_command(v_i, *, u_max: float, dt: float = 0.0) -> np.ndarray:
    """Maximum-braking command inside the box (m/s^2): ``clip(-v / dt, -u_max, u_max)`` per
    axis, or ``-u_max sgn(v)`` when ``dt = 0``. Never increases any velocity component's size."""
    v = np.asarray(v_i, dtype=float).reshape(2)
    if dt > 0.0:
        return np.clip(-v / dt, -u_max, u_max)
    return -u_max * np.sign(v)
