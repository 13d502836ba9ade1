"""Reference implementation of agent.coverage's cell (tests only): the Python geometry and the
vectorised numpy quadrature that the numba kernel (agent/_coverage_kernel.py) replaced, kept
as the oracle that tests/agent/test_coverage_kernel.py checks the kernel against (to 1e-12
relative on random cells). It imports only public names of the package; the density's
derived parameters are recomputed here from ``GaussianMixture``'s public attributes.

:func:`reference_cell` takes validated input (arrays, a domain tuple, ((x, y), r) obstacles)
and returns a :class:`RefCell` with the fields of ``agent.coverage.LocalCell`` that the tests
compare (workload, area, centroid, boundary_force, neighbours, ignored, pieces).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.special import erf

from agent.coverage import COINCIDENT_M, STATIC, UNCOVERED, BoundaryPiece

_GL_N = 8
_GL_X, _GL_W = np.polynomial.legendre.leggauss(_GL_N)
_GL_T = (_GL_X + 1.0) * 0.5  # nodes on [0, 1]
_GL_W2 = _GL_W * 0.5  # weights on [0, 1]
_ARC_SUB_PER_RAD = 1.0 / 0.8
_TEST_EPS_M = 1e-6
_MIN_PIECE_M = 1e-9
_TWO_PI = 2.0 * math.pi
_OWN = -1
_VECTOR_NEIGHBOURS = 16


class _Density:
    """The derived parameters of a GaussianMixture, from its public attributes."""

    def __init__(self, phi):
        c, w, a = np.asarray(phi.centers), np.asarray(phi.weights), float(phi.alpha)
        sa = math.sqrt(a)
        self.alpha, self.floor, self.weights = a, float(phi.floor), w
        self._sqrt_a, self._half_sqrt_pi_a, self._piece_m = sa, 0.5 * math.sqrt(math.pi / a), min(1e4, 2.0 / sa)
        self._n_comp = len(c)
        self._scaled_cx, self._scaled_cy = (sa * c[:, 0]).tolist(), (sa * c[:, 1]).tolist()
        self._weights_l, self._centers_l = w.tolist(), c.tolist()


class RefCell(NamedTuple):
    position: np.ndarray
    radius_m: float
    mode: str
    workload: float
    area: float
    centroid: np.ndarray
    neighbours: tuple
    ignored: tuple
    boundary_force: np.ndarray
    segs: tuple
    arcs: tuple
    m: int

    @property
    def pieces(self) -> tuple:
        m = self.m

        def owner(slot):
            return slot if slot < m else (UNCOVERED if slot == m else STATIC)

        out = []
        for x0, y0, x1, y1, slot in self.segs:
            out.append(BoundaryPiece("segment", (x0, y0), (x1, y1), None, None, None, None, owner(slot), slot < m))
        for cx, cy, rho, t0, t1, slot in self.arcs:
            out.append(BoundaryPiece("arc", (cx + rho * math.cos(t0), cy + rho * math.sin(t0)),
                                     (cx + rho * math.cos(t1), cy + rho * math.sin(t1)),
                                     (cx, cy), rho, t0, t1, owner(slot), slot <= m))
        return tuple(out)


def reference_cell(p_i, r_i, neighbour_positions, neighbour_radii, density, domain, mode="sensing",
                   obstacles=()) -> RefCell:
    """Agent i's cell by the Python geometry and the numpy quadrature (validated input)."""
    p = np.asarray(p_i, dtype=float)
    pn = np.asarray(neighbour_positions, dtype=float).reshape(-1, 2)
    rn = np.asarray(neighbour_radii, dtype=float).reshape(-1)
    obs = np.array([(float(cx), float(cy), float(ro)) for (cx, cy), ro in obstacles]).reshape(-1, 3)
    dom = tuple(float(v) for v in domain)
    r = float(r_i)
    px, py, m, d2l, ignored, segs, arcs = _geometry(p, r, pn, rn, dom, mode, obs)
    c2 = COINCIDENT_M**2
    inv_d = [1.0 / math.sqrt(v) if v >= c2 else 0.0 for v in d2l]
    return _integrate(px, py, r, inv_d, m, _Density(density), segs, arcs, mode, ignored)


def _clip(poly, px, py, qx, qy, label):
    """Sutherland-Hodgman: clip polygon [(x, y, edge_label), ...] (CCW) to the half-plane
    closer to (px, py) than to (qx, qy); the new edge gets ``label``."""
    nx, ny = qx - px, qy - py
    mx, my = 0.5 * (px + qx), 0.5 * (py + qy)
    off = mx * nx + my * ny
    s = [x * nx + y * ny - off for (x, y, _) in poly]
    if max(s) <= 0.0:
        return poly
    out = []
    append = out.append
    for (ax, ay, la), sa, (bx, by, _), sb in zip(poly, s, poly[1:] + poly[:1], s[1:] + s[:1]):
        if sa <= 0.0:
            append((ax, ay, la))
            if sb > 0.0:
                t = sa / (sa - sb)
                append((ax + t * (bx - ax), ay + t * (by - ay), label))
        elif sb <= 0.0:
            t = sa / (sa - sb)
            append((ax + t * (bx - ax), ay + t * (by - ay), la))
    return out


def _poly_to_segments(poly):
    """Polygon [(x, y, label)] -> segment rows (ax, ay, ux, uy, 0, length, label)."""
    rows = []
    m = len(poly)
    for k in range(m):
        ax, ay, la = poly[k]
        bx, by, _ = poly[k + 1 if k + 1 < m else 0]
        dx, dy = bx - ax, by - ay
        ln = math.hypot(dx, dy)
        if ln > _MIN_PIECE_M:
            rows.append((ax, ay, dx / ln, dy / ln, 0.0, ln, la))
    return rows


class _Ctx(NamedTuple):
    dom: tuple
    px: float
    py: float
    r2: float  # own radius squared, inf in full mode
    nb: np.ndarray  # (J, 2) relevant neighbours
    nb_r2: np.ndarray  # (J,) their radii squared (inf in full mode)
    obs: np.ndarray  # (O, 3) relevant obstacles


def _member(X, ctx: _Ctx):
    """Membership of points X (P, 2) in Omega_i, straight from the definition (Eq. 14)."""
    x, y = X[:, 0], X[:, 1]
    dom = ctx.dom
    ok = (x >= dom[0]) & (x <= dom[2]) & (y >= dom[1]) & (y <= dom[3])
    di = (x - ctx.px) ** 2 + (y - ctx.py) ** 2
    if ctx.r2 != math.inf:
        ok &= di <= ctx.r2
    if len(ctx.nb):
        D = (x[:, None] - ctx.nb[:, 0]) ** 2 + (y[:, None] - ctx.nb[:, 1]) ** 2
        ok &= ((di[:, None] <= D) | (D > ctx.nb_r2)).all(1)
    if len(ctx.obs):
        o = ctx.obs
        Do = (x[:, None] - o[:, 0]) ** 2 + (y[:, None] - o[:, 1]) ** 2
        ok &= (Do >= o[:, 2] ** 2).all(1)
    return ok


def _split(segs, circles, ctx: _Ctx, own_breaks=None):
    """Split candidate curves at their mutual intersections and keep the sub-pieces with
    Omega_i on exactly one side, oriented counter-clockwise w.r.t. Omega_i.

    ``segs`` (S, 7) rows (ax, ay, ux, uy, t0, t1, label); ``circles`` (K, 4) rows
    (cx, cy, rho, label). Returns (seg pieces (P, 7), their labels, out points, arc pieces
    (Q, 6), their labels, out points), pieces as (..., s_start, s_end, label) with the
    parameter running in the CCW direction, and "out points": test points just outside.
    """
    S, K = len(segs), len(circles)
    A = segs[:, 0:2]
    U = segs[:, 2:4]
    T0, T1 = segs[:, 4], segs[:, 5]
    C = circles[:, 0:2]
    RH = circles[:, 2]
    cid_parts = [np.arange(S), np.arange(S), S + np.arange(K), S + np.arange(K)]
    par_parts = [T0, T1, np.zeros(K), np.full(K, _TWO_PI)]
    if S > 1:
        # seg-seg: A_s + t U_s = A_s' + t' U_s'
        cr = U[:, None, 0] * U[None, :, 1] - U[:, None, 1] * U[None, :, 0]
        dA = A[None, :, :] - A[:, None, :]
        num = dA[..., 0] * U[None, :, 1] - dA[..., 1] * U[None, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / cr
        ok = (np.abs(cr) > 1e-12) & (t > T0[:, None]) & (t < T1[:, None])
        si, _ = np.nonzero(ok)
        cid_parts.append(si)
        par_parts.append(t[ok])
    if S and K:
        # seg-circle: |A + t U - C|^2 = rho^2
        dAC = A[:, None, :] - C[None, :, :]
        b = (U[:, None, :] * dAC).sum(-1)
        c = (dAC**2).sum(-1) - RH**2
        disc = b * b - c
        # near-tangency (the line passes within the test offset of the circle) counts as a
        # tangency: split there, or a test point straddling the circle misclassifies the piece
        tang = 4.0 * _TEST_EPS_M * RH  # |disc| below this: the gap is below the test offset
        has = disc > -tang
        sq = np.where(disc > tang, np.sqrt(np.abs(disc)), 0.0)
        for sgn in (-1.0, 1.0):
            t = -b + sgn * sq
            ok = has & (t > T0[:, None]) & (t < T1[:, None])
            si, ki = np.nonzero(ok)
            cid_parts.append(si)
            par_parts.append(t[ok])
            # on the circle keep every crossing of the segment's line (extra breakpoints
            # are harmless; one at a segment end point must not be lost)
            si, ki = np.nonzero(has)
            tt = t[has]
            qx = A[si, 0] + tt * U[si, 0] - C[ki, 0]
            qy = A[si, 1] + tt * U[si, 1] - C[ki, 1]
            cid_parts.append(S + ki)
            par_parts.append(np.arctan2(qy, qx) % _TWO_PI)
    if K > 1:
        dC = C[None, :, :] - C[:, None, :]
        d = np.sqrt((dC**2).sum(-1))
        tol = 2.0 * _TEST_EPS_M  # near-tangency counts as tangency (see seg-circle)
        ok = (d < RH[:, None] + RH[None, :] + tol) & (d > np.abs(RH[:, None] - RH[None, :]) - tol) & (d > 0)
        ki, kj = np.nonzero(ok)
        if len(ki):
            dd = d[ki, kj]
            a = (dd * dd + RH[ki] ** 2 - RH[kj] ** 2) / (2.0 * dd * RH[ki])
            half = np.arccos(np.clip(a, -1.0, 1.0))
            rs = RH[ki] + RH[kj]
            rd = np.abs(RH[ki] - RH[kj])
            gap = np.minimum(np.abs(dd - rs), np.abs(dd - rd))
            half = np.where(gap < tol, np.where(a > 0, 0.0, math.pi), half)
            base = np.arctan2(dC[ki, kj, 1], dC[ki, kj, 0])
            cid_parts += [S + ki, S + ki]
            par_parts += [(base - half) % _TWO_PI, (base + half) % _TWO_PI]
    if own_breaks is not None and len(own_breaks):
        # extra breakpoints on circle 0 (the own circle): where the far side changes owner
        cid_parts.append(np.full(len(own_breaks), S))
        par_parts.append(own_breaks)
    cid = np.concatenate(cid_parts)
    par = np.concatenate(par_parts)
    order = np.lexsort((par, cid))
    cid = cid[order]
    par = par[order]
    same = cid[1:] == cid[:-1]
    lo = par[:-1][same]
    hi = par[1:][same]
    pc = cid[:-1][same]
    is_seg = pc < S
    # geometry of mid points
    mid = 0.5 * (lo + hi)
    si = pc[is_seg]
    ki = pc[~is_seg] - S
    sm = mid[is_seg]
    am = mid[~is_seg]
    seg_len = hi[is_seg] - lo[is_seg]
    arc_len = (hi[~is_seg] - lo[~is_seg]) * RH[ki]
    ca, sa = np.cos(am), np.sin(am)
    # points, tangents (direction of increasing parameter)
    mx = np.concatenate([A[si, 0] + sm * U[si, 0], C[ki, 0] + RH[ki] * ca])
    my = np.concatenate([A[si, 1] + sm * U[si, 1], C[ki, 1] + RH[ki] * sa])
    tx = np.concatenate([U[si, 0], -sa])
    ty = np.concatenate([U[si, 1], ca])
    X = np.empty((2 * len(mx), 2))
    X[0::2, 0] = mx - _TEST_EPS_M * ty  # left
    X[0::2, 1] = my + _TEST_EPS_M * tx
    X[1::2, 0] = mx + _TEST_EPS_M * ty  # right
    X[1::2, 1] = my - _TEST_EPS_M * tx
    inside = _member(X, ctx)
    left, right = inside[0::2], inside[1::2]
    keep = (left != right) & (np.concatenate([seg_len, arc_len]) > _MIN_PIECE_M)
    ns = len(si)
    out_pts = np.where(left[:, None], X[1::2], X[0::2])
    lo_s, hi_s = lo[is_seg], hi[is_seg]
    lo_a, hi_a = lo[~is_seg], hi[~is_seg]
    ks, ka = keep[:ns], keep[ns:]
    ls, la = left[:ns], left[ns:]
    seg_rows = np.column_stack(
        [A[si], U[si], np.where(ls, lo_s, hi_s), np.where(ls, hi_s, lo_s), segs[si, 6]]
    )[ks]
    arc_rows = np.column_stack(
        [C[ki], RH[ki], np.where(la, lo_a, hi_a), np.where(la, hi_a, lo_a), circles[ki, 3]]
    )[ka]
    return seg_rows, out_pts[:ns][ks], arc_rows, out_pts[ns:][ka]




def _geometry(p, r, pn, rn, dom, mode, obs, lists=None):
    """Geometry of Omega_i -> (px, py, m, squared neighbour distances, ignored, segment
    pieces, arc pieces) in the format of :func:`_integrate` (the one Python copy of the
    geometry; the kernel's convex cases are tested against it)."""
    # plain Python on the (few) neighbours: cheaper than numpy calls at this size
    if lists is None:
        px, py = float(p[0]), float(p[1])
        pnl = pn.tolist()
        rnl = rn.tolist()
    else:
        px, py, pnl, rnl = lists
    m = len(pnl)
    c2 = COINCIDENT_M**2
    if m > _VECTOR_NEIGHBOURS:
        # many neighbours (most of them far): one vectorised pass, so the per-agent cost
        # follows the relevant neighbours, not N
        d2 = (pn[:, 0] - px) ** 2 + (pn[:, 1] - py) ** 2
        d2l = d2.tolist()
        ignored = tuple(np.flatnonzero(d2 < c2).tolist())
        near_order = np.argsort(d2, kind="stable").tolist() if mode == "full" else None
    else:
        d2 = None
        d2l = [(qx - px) ** 2 + (qy - py) ** 2 for qx, qy in pnl]
        ignored = tuple(k for k in range(m) if d2l[k] < c2)
        near_order = sorted(range(m), key=d2l.__getitem__) if mode == "full" else None
    xmin, ymin, xmax, ymax = dom
    if mode == "full":
        st = m + 1  # label of static edges
        poly = [(xmin, ymin, st), (xmax, ymin, st), (xmax, ymax, st), (xmin, ymax, st)]
        rho2 = max([(x - px) ** 2 + (y - py) ** 2 for (x, y, _) in poly])
        used = []
        for k in near_order:
            if d2l[k] >= 4.0 * rho2:
                break  # this and every farther neighbour's bisector misses the cell
            if d2l[k] < c2:
                continue
            new = _clip(poly, px, py, pnl[k][0], pnl[k][1], k)
            if new is not poly:
                poly = new
                rho2 = max([(x - px) ** 2 + (y - py) ** 2 for (x, y, _) in poly])
            used.append(k)
        obs_rel = obs[np.hypot(obs[:, 0] - px, obs[:, 1] - py) < math.sqrt(rho2) + obs[:, 2]] if len(obs) else obs
        if len(obs_rel) == 0:
            segs, arcs = _poly_edges(poly), []
        else:
            used_a = np.array(used, dtype=int)
            ctx = _Ctx(dom, px, py, math.inf, pn[used_a], np.full(len(used_a), math.inf), obs_rel)
            circ = np.column_stack([obs_rel[:, :2], obs_rel[:, 2], np.full(len(obs_rel), STATIC)])
            segs, arcs = _general(_poly_to_segments(poly), circ, ctx, None, used_a, m)
    else:
        if d2 is not None:
            rel_l = np.flatnonzero((d2 >= c2) & (d2 < (r + rn) ** 2)).tolist()
        else:
            rel_l = [k for k in range(m) if c2 <= d2l[k] < (r + rnl[k]) ** 2]
        # start: domain ∩ (bounding box of C_i, 1 m margin)
        bx0, by0 = max(xmin, px - r - 1.0), max(ymin, py - r - 1.0)
        bx1, by1 = min(xmax, px + r + 1.0), min(ymax, py + r + 1.0)
        st = m + 1  # label of static edges
        poly = [(bx0, by0, st), (bx1, by0, st), (bx1, by1, st), (bx0, by1, st)]
        small, large = [], []
        for k in rel_l:
            if rnl[k] >= r:
                # r_j >= r_i: inside C_i the constraint H_ij ∪ C_j^c is just H_ij (convex)
                poly = _clip(poly, px, py, pnl[k][0], pnl[k][1], k)
                if rnl[k] > r:
                    # C_j splits own arcs where the far side becomes covered by j
                    large.append(k)
            else:
                small.append(k)
        obs_rel = obs[np.hypot(obs[:, 0] - px, obs[:, 1] - py) < r + obs[:, 2]] if len(obs) else obs
        ctx = rel_idx = None
        if small or len(obs_rel) or large:
            rel_idx = np.array(rel_l, dtype=np.intp)
            ctx = _Ctx(dom, px, py, r * r, pn[rel_idx], rn[rel_idx] ** 2, obs_rel)
        if not small and not len(obs_rel):
            # convex case: polygon ∩ disk, in plain Python
            segs, arcs = _poly_disk(poly, px, py, r, m)
            if large:
                arcs = _split_own_arcs(arcs, px, py, r, pn, rn, large, ctx, rel_idx, m)
        else:
            segs = _poly_to_segments(poly)
            circ = [(px, py, r, _OWN)]
            for k in small:
                qx, qy = float(pn[k, 0]), float(pn[k, 1])
                nx, ny = qx - px, qy - py
                dk = math.hypot(nx, ny)
                h2 = r * r - 0.25 * dk * dk
                if h2 > 0.0:
                    h = math.sqrt(h2)
                    segs.append((0.5 * (px + qx), 0.5 * (py + qy), -ny / dk, nx / dk, -h, h, k))
                circ.append((qx, qy, rnl[k], STATIC))
            for k in large:
                circ.append((float(pn[k, 0]), float(pn[k, 1]), rnl[k], STATIC))
            for cx, cy, ro in obs_rel.tolist():
                circ.append((cx, cy, ro, STATIC))
            own_breaks = _owner_switches(px, py, r, pn, rn, large) if len(large) > 1 else None
            segs, arcs = _general(segs, np.array(circ, dtype=float), ctx, own_breaks, rel_idx, m)
    return px, py, m, d2l, ignored, segs, arcs


def _poly_edges(poly):
    """Polygon [(x, y, label)] -> pieces (x0, y0, x1, y1, label)."""
    return [(ax, ay, bx, by, la) for (ax, ay, la), (bx, by, _) in zip(poly, poly[1:] + poly[:1])]


def _poly_disk(poly, px, py, r, m):
    """Convex polygon (CCW, containing p) ∩ disk(p, r) -> (segment pieces, own arcs), the
    arcs labelled ``m`` (uncovered far side). Events are driven by vertex insideness, so
    exits and entries alternate even for tangencies and vertices on the circle."""
    r2 = r * r
    nv = len(poly)
    ins = [(x - px) ** 2 + (y - py) ** 2 < r2 for (x, y, _) in poly]
    segs = []
    events = []  # (is_exit, angle)
    for k in range(nv):
        ax, ay, la = poly[k]
        kb = k + 1 if k + 1 < nv else 0
        bx, by, _ = poly[kb]
        ia, ib = ins[k], ins[kb]
        if ia and ib:
            segs.append((ax, ay, bx, by, la))
            continue
        dx, dy = bx - ax, by - ay
        fx, fy = ax - px, ay - py
        A = dx * dx + dy * dy
        if A == 0.0:
            continue
        B = fx * dx + fy * dy
        disc = B * B - A * (fx * fx + fy * fy - r2)
        if disc <= 0.0:
            continue
        sq = math.sqrt(disc)
        t0 = min(max((-B - sq) / A, 0.0), 1.0)
        t1 = min(max((-B + sq) / A, 0.0), 1.0)
        if ia:  # exit
            t0 = 0.0
        elif ib:  # entry
            t1 = 1.0
        elif not t1 > t0:
            continue
        x0, y0 = ax + t0 * dx, ay + t0 * dy
        x1, y1 = ax + t1 * dx, ay + t1 * dy
        if not ia:
            if events and events[-1][0] and events[-1][2] == x0 and events[-1][3] == y0:
                events.pop()  # exit and re-entry at a vertex on the circle: no arc
            else:
                events.append((False, math.atan2(y0 - py, x0 - px), x0, y0))
        if t1 > t0:
            segs.append((x0, y0, x1, y1, la))
        if not ib:
            events.append((True, math.atan2(y1 - py, x1 - px), x1, y1))
    if len(events) >= 2 and events[-1][0] and not events[0][0] and events[-1][2:] == events[0][2:]:
        events = events[1:-1]
    if not events:
        # no crossing: the polygon inside the closed disk (it kept edges; vertices may lie on
        # the circle, where an exit and a re-entry cancelled) or the disk inside the polygon
        if all(ins) or segs:
            return segs, []
        return [], [(px, py, r, 0.0, _TWO_PI, m)]
    arcs = []
    ne = len(events)
    # rotate so that events start with an exit; then (exit, entry) pairs follow
    k0 = next(k for k in range(ne) if events[k][0])
    ev = events[k0:] + events[:k0]
    for k in range(0, ne - 1, 2):
        a0, a1 = ev[k][1], ev[k + 1][1]
        while a1 < a0:
            a1 += _TWO_PI
        if a1 - a0 >= _TWO_PI:
            a1 -= _TWO_PI
        arcs.append((px, py, r, a0, a1, m))
    return segs, arcs


def _circle_angles(px, py, r, qx, qy, rq):
    """Angles (rad) on circle (p, r) where it crosses circle (q, rq); [] if it does not."""
    dx, dy = qx - px, qy - py
    d = math.hypot(dx, dy)
    if not (abs(r - rq) < d < r + rq):
        return []
    a = (d * d + r * r - rq * rq) / (2.0 * d * r)
    half = math.acos(min(1.0, max(-1.0, a)))
    base = math.atan2(dy, dx)
    return [base - half, base + half]


def _split_own_arcs(arcs, px, py, r, pn, rn, large, ctx, rel_idx, m):
    """Split own arcs where the owner of the far side can change (circles of neighbours
    with r_j > r_i and bisectors between them) and label each sub-arc with that owner."""
    cuts = []
    for k in large:
        cuts += _circle_angles(px, py, r, float(pn[k, 0]), float(pn[k, 1]), float(rn[k]))
    if len(large) > 1:
        cuts += _owner_switches(px, py, r, pn, rn, large).tolist()
    pieces = []
    for q, (cx, cy, rho, a0, a1, _) in enumerate(arcs):
        inner = sorted(a0 + ((c - a0) % _TWO_PI) for c in cuts)
        bounds = [a0] + [c for c in inner if a0 < c < a1] + [a1]
        for b0, b1 in zip(bounds[:-1], bounds[1:]):
            if b1 - b0 > 1e-15:
                pieces.append((q, b0, b1))
    if not pieces:
        return []
    mids = np.array([0.5 * (b0 + b1) for _, b0, b1 in pieces])
    rr = r + _TEST_EPS_M
    X = np.column_stack([px + rr * np.cos(mids), py + rr * np.sin(mids)])
    owner = _outside_owner(X, ctx, rel_idx).tolist()
    slot = [m if o == UNCOVERED else (m + 1 if o == STATIC else o) for o in owner]
    # sub-arcs of one arc (the arc's index stands for its curve) with the same owner: one arc
    rows = np.array([(q, 0.0, 0.0, b0, b1, 0.0) for q, b0, b1 in pieces])
    return [(px, py, r, b0, b1, int(k)) for _, _, _, b0, b1, k in _merge(rows, slot).tolist()]


def _general(segs, circ, ctx, own_breaks, rel_idx, m):
    """General (non-convex) cell: :func:`_split`, then pieces in the format of
    :func:`_integrate`; own arcs labelled with the owner of their far side."""
    seg_arr = np.array(segs, dtype=float).reshape(-1, 7)
    seg_rows, _, arc_rows, arc_out = _split(seg_arr, circ, ctx, own_breaks)
    lab = seg_rows[:, 6].astype(int)
    seg_rows = _merge(seg_rows, np.where(lab >= 0, lab, m + 1))
    a, u, s0, s1 = seg_rows[:, 0:2], seg_rows[:, 2:4], seg_rows[:, 4:5], seg_rows[:, 5:6]
    p0, p1 = a + s0 * u, a + s1 * u
    segs_out = [(x0, y0, x1, y1, int(k)) for (x0, y0), (x1, y1), k in zip(p0.tolist(), p1.tolist(), seg_rows[:, 6].tolist())]
    alab = arc_rows[:, 5].astype(int)
    slot = np.full(len(arc_rows), m + 1, dtype=int)
    own = alab == _OWN
    if own.any():
        o = _outside_owner(arc_out[own], ctx, rel_idx)
        slot[own] = np.where(o == UNCOVERED, m, np.where(o == STATIC, m + 1, o))
    arcs_out = [tuple(row[:5]) + (int(row[5]),) for row in _merge(arc_rows, slot).tolist()]
    return segs_out, arcs_out


def _merge(rows, slot):
    """Consecutive sub-pieces of one curve (rows (the curve's values, s_start, s_end, label) in
    the order of their parameter) that continue each other with the same owner ``slot`` on
    the far side are one piece; the label column becomes the slot."""
    w = rows.shape[1]
    out = []
    last = None  # (curve, upper parameter, orientation, slot) of the last piece
    for row, k in zip(rows.tolist(), np.asarray(slot).tolist()):
        curve, s0, s1 = tuple(row[: w - 3]), row[w - 3], row[w - 2]
        ccw = s0 <= s1
        lo, hi = (s0, s1) if ccw else (s1, s0)
        if last is not None and last[0] == curve and last[1] == lo and last[2] == ccw and last[3] == k:
            out[-1][w - 2 if ccw else w - 3] = s1 if ccw else s0
        else:
            out.append(list(curve) + [s0, s1, k])
        last = (curve, hi, ccw, k)
    return np.array(out, dtype=float).reshape(-1, w)


def _owner_switches(px, py, r, pn, rn, large):
    """Angles (rad) on the own circle where it crosses the bisector of two neighbours j, k
    with overlapping disks: there the owner of the far side of an own arc can change.
    Only neighbours with r_j > r_i can own the far side of an own arc."""
    out = []
    for a, j in enumerate(large):
        xj, yj, rj = float(pn[j, 0]), float(pn[j, 1]), float(rn[j])
        for k in large[a + 1 :]:
            xk, yk, rk = float(pn[k, 0]), float(pn[k, 1]), float(rn[k])
            nx, ny = xk - xj, yk - yj
            d = math.hypot(nx, ny)
            if d >= rj + rk or d < COINCIDENT_M:
                continue
            nx, ny = nx / d, ny / d
            s0 = (0.5 * (xj + xk) - px) * nx + (0.5 * (yj + yk) - py) * ny
            if abs(s0) >= r:
                continue
            half = math.sqrt(r * r - s0 * s0)
            fx, fy = s0 * nx, s0 * ny
            out.append(math.atan2(fy + half * nx, fx - half * ny) % _TWO_PI)
            out.append(math.atan2(fy - half * nx, fx + half * ny) % _TWO_PI)
    return np.array(out)


def _outside_owner(X, ctx: _Ctx, rel_idx):
    """Owner of points X just outside an own arc: the closest neighbour whose disk contains
    the point, UNCOVERED if none, STATIC if outside Q or inside an obstacle."""
    x, y = X[:, 0], X[:, 1]
    dom = ctx.dom
    out = np.full(len(X), UNCOVERED, dtype=int)
    if len(ctx.nb):
        D = (x[:, None] - ctx.nb[:, 0]) ** 2 + (y[:, None] - ctx.nb[:, 1]) ** 2
        D = np.where(D <= ctx.nb_r2, D, np.inf)
        k = np.argmin(D, axis=1)
        cov = np.isfinite(D[np.arange(len(X)), k])
        out[cov] = rel_idx[k[cov]]
    static = ~((x >= dom[0]) & (x <= dom[2]) & (y >= dom[1]) & (y <= dom[3]))
    if len(ctx.obs):
        o = ctx.obs
        Do = (x[:, None] - o[:, 0]) ** 2 + (y[:, None] - o[:, 1]) ** 2
        static |= (Do < o[:, 2] ** 2).any(1)
    out[static] = STATIC
    return out


# --------------------------------------------------------------------------------------
# quadrature




def _nodes(ns):
    """(node table (2, N): Gauss-Legendre nodes on [0, 1] and weights of every piece cut into
    ``ns`` equal sub-pieces, node counts per piece)."""
    tables = []
    for n in ns:
        tau = ((np.arange(n)[:, None] + _GL_T) / n).ravel()
        tables.append(np.stack((tau, np.tile(_GL_W2 / n, n))))
    return np.concatenate(tables, axis=1), np.array(ns) * _GL_N


def _integrate(px, py, r, inv_d, m, density, segs, arcs, mode, ignored) -> RefCell:
    """Workload, area, centroid and boundary forces of the cell bounded by the oriented
    pieces (Green's theorem, Eq. 15; F_Gamma of docs/design.md §4).

    ``segs``: (x0, y0, x1, y1, slot); ``arcs``: (cx, cy, rho, theta0, theta1, slot); slot
    j < m: the far side is neighbour j (moving piece), m: uncovered (own arcs), m + 1:
    static (domain, obstacle, a neighbour's circle; no gradient term).

    Every piece is cut into n sub-pieces of _GL_N Gauss-Legendre nodes; all nodes of all
    pieces are evaluated in one vectorised pass (local coordinates q - p_i, one exp call for
    all nodes x all Gaussian components, one erf call for the nodes of slanted segments and
    arcs; on an axis-parallel segment the needed erf is the same at every node and is taken
    once per piece). With e = e_x e_y one Gaussian term and hs = sqrt(pi / alpha) / 2:
    area = ∮ x dy; ∫∫ e = ∮ hs erf_x e_y dy;
    ∫∫ (x - p_x) e = ∮ e_y [(c_x - p_x) hs erf_x - e_x / (2 alpha)] dy and the same in y
    with dx (and the opposite sign); floor terms ∮ x^2 / 2 dy, -∮ y^2 / 2 dx.
    """
    L = density._piece_m
    K = density._n_comp
    sa = density._sqrt_a
    spx, spy = sa * px, sa * py
    # per piece: (ax, ay, bx, by, rho, theta0, dtheta) + one-hot force weight (width)
    rows, ns = [], []  # slanted segments and arcs
    arows, ans = [], []  # axis-parallel segments, + erf of their constant coordinate (2 K)
    nbrs = set()
    if m > _VECTOR_NEIGHBOURS:
        # many neighbours: one force column per slot that occurs, not per neighbour
        cols = sorted({sl_ for *_, sl_ in segs if sl_ < m} | {sl_ for *_, sl_ in arcs if sl_ <= m})
        col = {sl_: k for k, sl_ in enumerate(cols)}
    else:
        cols = col = None
    width = m + 1 if cols is None else len(cols)
    zeros = [0.0] * width
    zk = [0.0] * K
    for x0, y0, x1, y1, slot in segs:
        dx, dy = x1 - x0, y1 - y0
        ln = math.sqrt(dx * dx + dy * dy)
        oh = zeros.copy()
        if slot < m:
            nbrs.add(slot)
            oh[slot if col is None else col[slot]] = ln * inv_d[slot]
        if ln <= _MIN_PIECE_M:
            continue
        ax, ay = x0 - px, y0 - py
        if dx == 0.0:
            # x is the same at every node (bit for bit): erf_x once per piece; erf_y is
            # not needed (dx = 0)
            arows.append([ax, ay, dx, dy, 0.0, 0.0, 0.0] + oh + [math.erf(ax * sa + (spx - c)) for c in density._scaled_cx] + zk)
            ans.append(int(ln / L) + 1)
        elif dy == 0.0:
            arows.append([ax, ay, dx, dy, 0.0, 0.0, 0.0] + oh + zk + [math.erf(ay * sa + (spy - c)) for c in density._scaled_cy])
            ans.append(int(ln / L) + 1)
        else:
            rows.append([ax, ay, dx, dy, 0.0, 0.0, 0.0] + oh)
            ns.append(int(ln / L) + 1)
    n_slanted = len(rows)
    for cx, cy, rho, t0, t1, slot in arcs:
        dt = t1 - t0
        ln = rho * abs(dt)
        oh = zeros.copy()
        if slot <= m:
            if slot < m:
                nbrs.add(slot)
            oh[slot if col is None else col[slot]] = ln / r
        if ln <= _MIN_PIECE_M:
            continue
        rows.append([cx - px, cy - py, 0.0, 0.0, rho, t0, dt] + oh)
        ns.append(max(int(ln / L), int(abs(dt) * _ARC_SUB_PER_RAD)) + 1)
    has_arcs = len(rows) > n_slanted
    n_general = sum(ns) * _GL_N  # nodes of slanted segments and arcs (first), then axis-parallel
    if arows:
        pad = zk + zk
        rows = [row + pad for row in rows] + arows
        ns += ans
    if rows:
        (tau, wn), counts = _nodes(tuple(ns))
        nn = len(tau)
        R = np.repeat(np.array(rows).T, counts, axis=1)  # (7 + width [+ 2 K], N): each piece's row per node
        # integrands (rows): x, y, x^2, y^2, erf_x e_y (K), erf_y e_x (K), e_x e_y (K)
        RT = np.empty((4 + 3 * K, nn))
        XY = RT[0:2]  # node positions relative to p_i
        B = R[2:4]
        np.multiply(B, tau, out=XY)
        XY += R[0:2]
        if not has_arcs:
            LW = B * wn  # Green weights dx, dy of the nodes
        else:
            th = R[5] + R[6] * tau
            cs = np.empty((2, nn))
            np.cos(th, out=cs[1])
            np.sin(th, out=cs[0])
            cs[0] *= -1.0  # (-sin, cos): d/dtheta of (cos, sin)
            rc = R[4] * cs
            XY[0] += rc[1]
            XY[1] -= rc[0]
            LW = (B + R[6] * rc) * wn
        np.multiply(XY, XY, out=RT[2:4])
        off = np.array([[[spx - c] for c in density._scaled_cx], [[spy - c] for c in density._scaled_cy]])
        Z = XY[:, None, :] * density._sqrt_a + off  # (2, K, N): sqrt(alpha) (q - c_k)
        E = np.exp(Z * -Z)  # e_x, e_y of every component at every node
        if n_general == nn:
            ER = erf(Z)
        else:
            ER = np.empty((2, K, nn))
            if n_general:
                erf(Z[:, :, :n_general], out=ER[:, :, :n_general])
            ER[:, :, n_general:] = R[7 + width :, n_general:].reshape(2, K, nn - n_general)
        np.multiply(ER, E[::-1], out=RT[4 : 4 + 2 * K].reshape(2, K, nn))
        exy = RT[4 + 2 * K :]
        np.multiply(E[0], E[1], out=exy)
        sx, sy = (LW @ RT.T).tolist()  # every integrand against dx (sx) and dy (sy)
        # boundary forces F_Gamma = sum over nodes of phi (q - p_i) w, by the far side's owner
        g = density.weights @ exy
        g += density.floor
        g *= wn
        XY *= g
        force = R[7 : 7 + width] @ XY.T  # (m + 1, 2)
        if cols is not None:
            force_c = force
            force = np.zeros((m + 1, 2))
            if cols:
                force[cols] = force_c
        area = sy[0]
        fl = density.floor
        e_m = e_x = e_y = t_x = t_y = 0.0
        for k, (w, (cx, cy)) in enumerate(zip(density._weights_l, density._centers_l)):
            v = w * sy[4 + k]
            e_m += v
            e_x += v * (cx - px)
            u = w * sx[4 + K + k]
            e_y += u * (cy - py)
            t_y += w * sy[4 + 2 * K + k]
            t_x += w * sx[4 + 2 * K + k]
        hs = density._half_sqrt_pi_a
        inv2a = 0.5 / density.alpha
        mass = fl * area + hs * e_m
        mom_x = fl * 0.5 * sy[2] + hs * e_x - inv2a * t_y
        mom_y = -fl * 0.5 * sx[3] - hs * e_y + inv2a * t_x
    else:
        area = mass = mom_x = mom_y = 0.0
        force = np.zeros((m + 1, 2))
    if mass > 0.0 and area > 0.0:
        centroid = np.array([px + mom_x / mass, py + mom_y / mass])
    else:
        centroid = np.array([px, py])
        mass = max(mass, 0.0)
    return RefCell(np.array([px, py]), float(r), mode, float(mass), float(area), centroid,
                   tuple(sorted(nbrs)), ignored, force, tuple(segs), tuple(arcs), m)
