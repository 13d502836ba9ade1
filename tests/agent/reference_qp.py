"""The hand-written exact active-set solver of Eq. 50 that agent/qp.py's DAQP call replaced, kept as
a reference: an independent exact solver for the tests and the baseline of ``python -m bench.qp``.

Eq. 50 has three variables x = (u_x, u_y, δ) and a strictly convex objective, so its optimum is the
unique KKT point: the equality-constrained minimiser on its active set, at most three independent
rows. ``solve_qp`` tries the nominal command, the sets of ``first``, the sets of a greedy walk from
the nominal (add the most violated row, drop negative multipliers), then every set of at most three
rows; each candidate's (3 + k) KKT system is solved in closed form (``_kkt_point``; ``_vertex`` for
three rows nearly dependent in its elimination) and accepted only if every KKT condition holds to
1e-10 relative (``_kkt_exact``). Rows are ``(g0, g1, g2, g, s)``, ``g0 u_x + g1 u_y + g2 δ >= g``,
``s = max(1, |g|)``; the box and ``δ >= 0`` are rows too (``eq50_rows``).
"""

from __future__ import annotations

import itertools
import math

import numpy as np

_KKT_TOL = 1.0e-10  # KKT check of a candidate: multipliers and row residuals (relative)
_DEP_TOL = 1.0e-10  # a candidate active set is (nearly) dependent below this det / prod(diag)


def eq50_rows(rows, u_max: float) -> list:
    """``solve_qp``'s rows from agent.qp's: each ``(A_x, A_y, w, b, ...)`` as ``(A_x, A_y, w, b, max(1, |b|))``,
    then the box ``-u_max <= u_x, u_y <= u_max`` and ``δ >= 0``."""
    s = max(1.0, u_max)
    return [(r[0], r[1], r[2], r[3], max(1.0, abs(r[3]))) for r in rows] + [
        (1.0, 0.0, 0.0, -u_max, s), (-1.0, 0.0, 0.0, -u_max, s), (0.0, 1.0, 0.0, -u_max, s),
        (0.0, -1.0, 0.0, -u_max, s), (0.0, 0.0, 1.0, 0.0, 1.0)]


def _kkt_point(ux: float, uy: float, ip: float, rows: list, S) -> tuple | None:
    """Equality-constrained minimiser of Eq. 50 with the rows ``S`` binding, and their multipliers:
    ``(x0, x1, x2, lam)``, or None if those rows are (nearly) dependent. ``rows`` as in ``solve_qp``;
    Hessian H = diag(2, 2, 2p), ``ip = 1 / p``. Stationarity ``H x + f = G_Sᵀ λ`` gives
    ``x = (û + G_S[:, :2]ᵀ λ / 2, ip G_S[:, 2]ᵀ λ / 2)`` and ``M λ = g_S - G_S (û, 0)``,
    ``M = G_S H⁻¹ G_Sᵀ`` (k x k, k <= 3, inverted by cofactors): the (3 + k) KKT system eliminated
    by hand, plus one step of iterative refinement on ``G_S x = g_S`` (for large ``û``)."""
    k = len(S)
    if k == 0:
        return ux, uy, 0.0, ()
    if k == 1:
        a0, a1, a2, ga, _ = rows[S[0]]
        m00 = 0.5 * (a0 * a0 + a1 * a1 + ip * a2 * a2)
        if not m00 > 0.0:
            return None
        x0, x1, x2, l0 = ux, uy, 0.0, 0.0
        for _ in (0, 1):  # solve, then one refinement step
            d0 = (ga - a0 * x0 - a1 * x1 - a2 * x2) / m00
            x0 += 0.5 * d0 * a0
            x1 += 0.5 * d0 * a1
            x2 += 0.5 * ip * d0 * a2
            l0 += d0
        return x0, x1, x2, (l0,)
    if k == 2:
        a0, a1, a2, ga, _ = rows[S[0]]
        b0, b1, b2, gb, _ = rows[S[1]]
        m00 = 0.5 * (a0 * a0 + a1 * a1 + ip * a2 * a2)
        m01 = 0.5 * (a0 * b0 + a1 * b1 + ip * a2 * b2)
        m11 = 0.5 * (b0 * b0 + b1 * b1 + ip * b2 * b2)
        det = m00 * m11 - m01 * m01
        if not det > _DEP_TOL * m00 * m11:
            return None
        i00, i01, i11 = m11 / det, -m01 / det, m00 / det
        x0, x1, x2, l0, l1 = ux, uy, 0.0, 0.0, 0.0
        for _ in (0, 1):
            e0 = ga - a0 * x0 - a1 * x1 - a2 * x2
            e1 = gb - b0 * x0 - b1 * x1 - b2 * x2
            d0 = i00 * e0 + i01 * e1
            d1 = i01 * e0 + i11 * e1
            x0 += 0.5 * (d0 * a0 + d1 * b0)
            x1 += 0.5 * (d0 * a1 + d1 * b1)
            x2 += 0.5 * ip * (d0 * a2 + d1 * b2)
            l0 += d0
            l1 += d1
        return x0, x1, x2, (l0, l1)
    if k == 3:
        a0, a1, a2, ga, _ = rows[S[0]]
        b0, b1, b2, gb, _ = rows[S[1]]
        c0, c1, c2, gc, _ = rows[S[2]]
        m00 = 0.5 * (a0 * a0 + a1 * a1 + ip * a2 * a2)
        m01 = 0.5 * (a0 * b0 + a1 * b1 + ip * a2 * b2)
        m02 = 0.5 * (a0 * c0 + a1 * c1 + ip * a2 * c2)
        m11 = 0.5 * (b0 * b0 + b1 * b1 + ip * b2 * b2)
        m12 = 0.5 * (b0 * c0 + b1 * c1 + ip * b2 * c2)
        m22 = 0.5 * (c0 * c0 + c1 * c1 + ip * c2 * c2)
        i00 = m11 * m22 - m12 * m12  # cofactors of the symmetric 3x3 matrix
        i01 = m02 * m12 - m01 * m22
        i02 = m01 * m12 - m02 * m11
        det = m00 * i00 + m01 * i01 + m02 * i02
        if not det > _DEP_TOL * m00 * m11 * m22:
            return _vertex(ux, uy, ip, rows, S)
        i11 = (m00 * m22 - m02 * m02) / det
        i12 = (m01 * m02 - m00 * m12) / det
        i22 = (m00 * m11 - m01 * m01) / det
        i00, i01, i02 = i00 / det, i01 / det, i02 / det
        x0, x1, x2, l0, l1, l2 = ux, uy, 0.0, 0.0, 0.0, 0.0
        for _ in (0, 1):
            e0 = ga - a0 * x0 - a1 * x1 - a2 * x2
            e1 = gb - b0 * x0 - b1 * x1 - b2 * x2
            e2 = gc - c0 * x0 - c1 * x1 - c2 * x2
            d0 = i00 * e0 + i01 * e1 + i02 * e2
            d1 = i01 * e0 + i11 * e1 + i12 * e2
            d2 = i02 * e0 + i12 * e1 + i22 * e2
            x0 += 0.5 * (d0 * a0 + d1 * b0 + d2 * c0)
            x1 += 0.5 * (d0 * a1 + d1 * b1 + d2 * c1)
            x2 += 0.5 * ip * (d0 * a2 + d1 * b2 + d2 * c2)
            l0 += d0
            l1 += d1
            l2 += d2
        return x0, x1, x2, (l0, l1, l2)
    return None


def _vertex(ux: float, uy: float, ip: float, rows: list, S) -> tuple | None:
    """``_kkt_point`` for three rows nearly dependent in M but not in x (a static row's δ coefficient w
    shows in M only as ip w^2): the vertex ``G_S x = g_S``, ``G_Sᵀ λ = H x + f`` by LU, None if singular."""
    G = np.array([rows[i][:3] for i in S])
    g = np.array([rows[i][3] for i in S])
    if not np.linalg.cond(G) < 1.0e12:
        return None
    x = np.linalg.solve(G, g)
    x += np.linalg.solve(G, g - G @ x)
    lam = np.linalg.solve(G.T, [2.0 * (x[0] - ux), 2.0 * (x[1] - uy), 2.0 * x[2] / ip])
    return float(x[0]), float(x[1]), float(x[2]), tuple(lam.tolist())


def _worst_row(rows: list, x0: float, x1: float, x2: float):
    """Index of the row ``x`` violates most (relative residual) beyond the KKT tolerance, or None. A
    static row (slack weight w < 1) is checked to w times it: its slack (residual / w) as accurate."""
    worst, worst_r = None, 0.0
    for i, (g0, g1, g2, g, s) in enumerate(rows):
        r = g0 * x0 + g1 * x1 + g2 * x2 - g
        if r < -_KKT_TOL * (s * g2 if 0.0 < g2 < 1.0 else s) and r / s < worst_r:
            worst, worst_r = i, r / s
    return worst


def _kkt_exact(ux: float, uy: float, ip: float, rows: list, S) -> tuple | None:
    """The KKT point of Eq. 50 with exactly the rows ``S`` binding, ``(x0, x1, x2)``, if it
    satisfies every KKT condition (multipliers >= 0, every row feasible, to ~1e-10 relative);
    else None. The QP is strictly convex, so such a point is its unique optimum."""
    out = _kkt_point(ux, uy, ip, rows, S)
    if out is None:
        return None
    x0, x1, x2, lam = out
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
        return None
    if lam and min(lam) < -_KKT_TOL * max(1.0, max(map(abs, lam))):
        return None
    return None if _worst_row(rows, x0, x1, x2) is not None else (x0, x1, x2)


def _search(ux, uy, ip, rows):
    """Candidate active sets of Eq. 50 when no recent set fits (module docstring, "Solver")."""
    S, x = [], (ux, uy, 0.0)
    for _ in range(len(rows)):  # greedy walk: add the most violated row, drop negative multipliers
        worst = _worst_row(rows, *x)
        if worst is None or worst in S:
            break
        S.append(worst)
        out = _kkt_point(ux, uy, ip, rows, S)
        while out is not None and out[3] and min(out[3]) < 0.0:
            del S[out[3].index(min(out[3]))]
            out = _kkt_point(ux, uy, ip, rows, S)
        if out is None:
            break
        x = out[:3]
        yield tuple(S)
    r = [(g0 * ux + g1 * uy - g) / s for g0, g1, _, g, s in rows]
    order = sorted(range(len(rows)), key=r.__getitem__)  # most violated at the nominal first
    for k in (1, 2, 3):  # every set of at most three rows: the search is finite
        yield from itertools.combinations(order, k)


def solve_qp(ux: float, uy: float, penalty: float, rows: list, first=()) -> tuple:
    """The optimum of Eq. 50, ``min ||u - û||^2 + p δ^2`` s.t. ``g0 u_x + g1 u_y + g2 δ >= g`` for
    every ``(g0, g1, g2, g, s)`` of ``rows`` (``s = max(1, |g|)`` scales the tolerances; the box
    and ``δ >= 0`` are rows too), exact to rounding.

    Returns ``(x, S, how, tried)``: ``x = (u_x, u_y, δ)``, the indices ``S`` of the rows binding
    in its KKT system, ``how`` one of "nominal feasible", "active set reused" (a set of
    ``first``, the recent binding sets, tried before the search) and "active-set search", and
    the number of KKT systems solved; ``x`` and ``S`` are None if no candidate set passes the
    KKT check (``how`` then says so)."""
    if all(g0 * ux + g1 * uy >= g for g0, g1, _, g, _ in rows):  # the nominal is feasible (exactly)
        return (ux, uy, 0.0), (), "nominal feasible", 0
    ip, tried = 1.0 / penalty, set()
    for S in first:  # distinct sets
        S = tuple(sorted(S))
        tried.add(S)
        x = _kkt_exact(ux, uy, ip, rows, S)
        if x is not None:
            return x, S, "active set reused", len(tried)
    for S in _search(ux, uy, ip, rows):
        S = tuple(sorted(S))
        if S not in tried:
            tried.add(S)
            x = _kkt_exact(ux, uy, ip, rows, S)
            if x is not None:
                return x, S, "active-set search", len(tried)
    return None, None, f"no active set passed the KKT check ({len(tried)} tried)", len(tried)
