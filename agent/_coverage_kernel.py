"""The implementation of :mod:`agent.coverage`'s cell (numba; imported lazily by ``coverage.load_kernel``).

One entry point, :func:`cell`, compiled once per checkout (``cache=True``: stored in
``__pycache__``, written atomically). Two stages:

* geometry (:func:`_geometry`), the cell Omega_i of Eq. 12-14 as oriented pieces (segments,
  arcs) labelled with the owner of their far side. Convex cells: the domain rectangle (full
  mode) or the bounding box of C_i (sensing mode) clipped by the bisectors
  (Sutherland-Hodgman, :func:`_clip`), intersected with the own disk in sensing mode
  (:func:`_poly_disk`); neighbours with r_j > r_i split own arcs where they cover the far side
  (:func:`_split_own_arcs`). Neighbours with r_j < r_i (their chord and circle bound the
  cell: not convex) and obstacles near the cell go through :func:`_split`: every candidate
  curve is cut at its intersections and the sub-pieces with Omega_i on exactly one side are
  kept (membership straight from Eq. 14);
* quadrature: Green's theorem over the pieces (Gauss-Legendre, the Gaussian terms by erf
  antiderivatives): workload, area, centroid (Eq. 15-16) and the boundary forces (Eq. 30-37).

The paper's scenarios take the convex paths only, whose floating-point operations the pinned
trajectories depend on. Tested against tests/agent/reference_coverage.py (to 1e-12).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba.core.registry import cpu_target

# numba's one-time set-up of its CPU target, at import: before agent.coverage takes its compile
# lock, so agents starting together queue there only for the load or a compile
cpu_target.target_context.refresh()

# the reference's constants (tests/agent/test_coverage_kernel.py checks them)
GL_N = 8
_X, _W = np.polynomial.legendre.leggauss(GL_N)
GL_T = (_X + 1.0) * 0.5
GL_W2 = _W * 0.5
ARC_SUB_PER_RAD = 1.0 / 0.8
MIN_PIECE_M = 1e-9
COINCIDENT_M = 1e-9
TEST_EPS_M = 1e-6  # offset of the membership test points either side of a piece
TWO_PI = 2.0 * math.pi
HEADER = 11  # status, workload, area, centroid x, y, p_i x, y, #segments, #arcs, #ignored, #neighbours


@numba.njit(cache=True, inline="always")
def _erf(z):
    """math.erf(z), which is exactly +-1.0 for |z| >= 6 (libm: 1 - tiny; tested)."""
    if z >= 6.0:
        return 1.0
    if z <= -6.0:
        return -1.0
    return math.erf(z)


@numba.njit(cache=True)
def _clip(vx, vy, vl, n, px, py, qx, qy, label):
    """Sutherland-Hodgman: the polygon (vx, vy, vl)[:n] (CCW, edge labels vl) clipped to the
    half-plane closer to p than to q, the new edge labelled ``label``; returns (count, x, y,
    labels), count -1 when the polygon is unchanged (no vertex on the far side)."""
    nx, ny = qx - px, qy - py
    mx, my = 0.5 * (px + qx), 0.5 * (py + qy)
    off = mx * nx + my * ny
    s = np.empty(n)
    smax = -np.inf
    for k in range(n):
        s[k] = vx[k] * nx + vy[k] * ny - off
        if s[k] > smax:
            smax = s[k]
    ox = np.empty(2 * n)
    oy = np.empty(2 * n)
    ol = np.empty(2 * n)
    if smax <= 0.0:
        return -1, ox, oy, ol
    c = 0
    for k in range(n):
        kb = k + 1 if k + 1 < n else 0
        sa, sb = s[k], s[kb]
        ax, ay, bx, by = vx[k], vy[k], vx[kb], vy[kb]
        if sa <= 0.0:
            ox[c], oy[c], ol[c] = ax, ay, vl[k]
            c += 1
            if sb > 0.0:
                t = sa / (sa - sb)
                ox[c], oy[c], ol[c] = ax + t * (bx - ax), ay + t * (by - ay), label
                c += 1
        elif sb <= 0.0:
            t = sa / (sa - sb)
            ox[c], oy[c], ol[c] = ax + t * (bx - ax), ay + t * (by - ay), vl[k]
            c += 1
    return c, ox, oy, ol


@numba.njit(cache=True)
def _poly_disk(vx, vy, vl, nv, px, py, r, m):
    """Convex polygon (CCW, containing p) ∩ disk(p, r) -> (segments (S, 5), own arcs (A, 6)
    labelled m: uncovered far side). Events are driven by vertex insideness, so exits and
    entries alternate even for tangencies and vertices on the circle."""
    r2 = r * r
    ins = np.empty(nv, dtype=np.bool_)
    all_in = True
    for k in range(nv):
        ins[k] = (vx[k] - px) ** 2 + (vy[k] - py) ** 2 < r2
        all_in = all_in and ins[k]
    segs = np.empty((nv, 5))
    ns = 0
    ev_exit = np.empty(2 * nv, dtype=np.bool_)
    ev_a = np.empty(2 * nv)
    ev_x = np.empty(2 * nv)
    ev_y = np.empty(2 * nv)
    ne = 0
    for k in range(nv):
        ax, ay, la = vx[k], vy[k], vl[k]
        kb = k + 1 if k + 1 < nv else 0
        bx, by = vx[kb], vy[kb]
        ia, ib = ins[k], ins[kb]
        if ia and ib:
            segs[ns, 0], segs[ns, 1], segs[ns, 2], segs[ns, 3], segs[ns, 4] = ax, ay, bx, by, la
            ns += 1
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
        # min(max(t, 0.0), 1.0) as Python evaluates it (explicit: faster to compile)
        t0 = (-B - sq) / A
        if 0.0 > t0:
            t0 = 0.0
        if 1.0 < t0:
            t0 = 1.0
        t1 = (-B + sq) / A
        if 0.0 > t1:
            t1 = 0.0
        if 1.0 < t1:
            t1 = 1.0
        if ia:
            t0 = 0.0
        elif ib:
            t1 = 1.0
        elif not t1 > t0:
            continue
        x0, y0 = ax + t0 * dx, ay + t0 * dy
        x1, y1 = ax + t1 * dx, ay + t1 * dy
        if not ia:
            if ne > 0 and ev_exit[ne - 1] and ev_x[ne - 1] == x0 and ev_y[ne - 1] == y0:
                ne -= 1  # exit and re-entry at a vertex on the circle: no arc
            else:
                ev_exit[ne], ev_a[ne], ev_x[ne], ev_y[ne] = False, math.atan2(y0 - py, x0 - px), x0, y0
                ne += 1
        if t1 > t0:
            segs[ns, 0], segs[ns, 1], segs[ns, 2], segs[ns, 3], segs[ns, 4] = x0, y0, x1, y1, la
            ns += 1
        if not ib:
            ev_exit[ne], ev_a[ne], ev_x[ne], ev_y[ne] = True, math.atan2(y1 - py, x1 - px), x1, y1
            ne += 1
    lo, hi = 0, ne
    if ne >= 2 and ev_exit[ne - 1] and not ev_exit[0] and ev_x[ne - 1] == ev_x[0] and ev_y[ne - 1] == ev_y[0]:
        lo, hi = 1, ne - 1
    n_ev = hi - lo
    if n_ev == 0:
        # no crossing: the polygon inside the closed disk (it kept edges; vertices may lie on
        # the circle, where an exit and a re-entry cancelled) or the disk inside the polygon
        if all_in or ns > 0:
            return segs[:ns], np.empty((0, 6))
        arcs = np.empty((1, 6))
        arcs[0, 0], arcs[0, 1], arcs[0, 2], arcs[0, 3], arcs[0, 4], arcs[0, 5] = px, py, r, 0.0, TWO_PI, m
        return segs[:0], arcs
    k0 = 0
    while not ev_exit[lo + k0]:
        k0 += 1
    arcs = np.empty((n_ev // 2, 6))
    na = 0
    for k in range(0, n_ev - 1, 2):
        a0 = ev_a[lo + (k0 + k) % n_ev]
        a1 = ev_a[lo + (k0 + k + 1) % n_ev]
        while a1 < a0:
            a1 += TWO_PI
        if a1 - a0 >= TWO_PI:
            a1 -= TWO_PI
        arcs[na, 0], arcs[na, 1], arcs[na, 2], arcs[na, 3], arcs[na, 4], arcs[na, 5] = px, py, r, a0, a1, m
        na += 1
    return segs[:ns], arcs[:na]


@numba.njit(cache=True)
def _argsort(v):
    """Stable argsort (bottom-up merge sort; np.argsort(kind="mergesort") compiles slowly)."""
    n = v.shape[0]
    a = np.arange(n)
    b = np.empty(n, dtype=np.int64)
    w = 1
    while w < n:
        for lo in range(0, n, 2 * w):
            mid = lo + w if lo + w < n else n
            hi = lo + 2 * w if lo + 2 * w < n else n
            i, j = lo, mid
            for k in range(lo, hi):
                if i < mid and (j >= hi or v[a[i]] <= v[a[j]]):
                    b[k] = a[i]
                    i += 1
                else:
                    b[k] = a[j]
                    j += 1
        a, b = b, a
        w *= 2
    return a


@numba.njit(cache=True)
def _poly_edges(vx, vy, vl, n):
    segs = np.empty((n, 5))
    for k in range(n):
        kb = k + 1 if k + 1 < n else 0
        segs[k, 0], segs[k, 1], segs[k, 2], segs[k, 3], segs[k, 4] = vx[k], vy[k], vx[kb], vy[kb], vl[k]
    return segs


@numba.njit(cache=True)
def _poly_segments(vx, vy, vl, n, px, py, reach):
    """Polygon edges as curve rows (ax, ay, ux, uy, 0, length, label), unit direction u;
    only those that pass within ``reach`` of p."""
    rows = np.empty((n, 7))
    c = 0
    for k in range(n):
        kb = k + 1 if k + 1 < n else 0
        dx, dy = vx[kb] - vx[k], vy[kb] - vy[k]
        ln = math.hypot(dx, dy)
        if ln > MIN_PIECE_M and _segment_distance(vx[k], vy[k], dx, dy, ln, px, py) < reach:
            rows[c, 0], rows[c, 1], rows[c, 2], rows[c, 3] = vx[k], vy[k], dx / ln, dy / ln
            rows[c, 4], rows[c, 5], rows[c, 6] = 0.0, ln, vl[k]
            c += 1
    return rows[:c]


@numba.njit(cache=True)
def _segment_distance(ax, ay, dx, dy, ln, px, py):
    """Distance from p to the segment from a along (dx, dy) of length ln > 0."""
    t = ((px - ax) * dx + (py - ay) * dy) / (ln * ln)
    if t < 0.0:
        t = 0.0
    if t > 1.0:
        t = 1.0
    return math.hypot(ax + t * dx - px, ay + t * dy - py)


@numba.njit(cache=True)
def _member(x, y, dom, px, py, r2, nb, nb_r2, obs):
    """Is (x, y) in Omega_i? Straight from the definition (Eq. 14); r2 = inf in full mode."""
    if not (x >= dom[0] and x <= dom[2] and y >= dom[1] and y <= dom[3]):
        return False
    di = (x - px) ** 2 + (y - py) ** 2
    if di > r2:
        return False
    for j in range(nb.shape[0]):
        dj = (x - nb[j, 0]) ** 2 + (y - nb[j, 1]) ** 2
        if not (di <= dj or dj > nb_r2[j]):
            return False
    for j in range(obs.shape[0]):
        if (x - obs[j, 0]) ** 2 + (y - obs[j, 1]) ** 2 < obs[j, 2] ** 2:
            return False
    return True


@numba.njit(cache=True)
def _outside_slot(x, y, dom, nb, nb_r2, rel, obs, m):
    """Slot of the owner of a point just outside an own arc: the closest neighbour whose disk
    contains it, m (uncovered) if none, m + 1 (static) outside Q or inside an obstacle."""
    if not (x >= dom[0] and x <= dom[2] and y >= dom[1] and y <= dom[3]):
        return m + 1
    for j in range(obs.shape[0]):
        if (x - obs[j, 0]) ** 2 + (y - obs[j, 1]) ** 2 < obs[j, 2] ** 2:
            return m + 1
    best = np.inf
    k = -1
    for j in range(nb.shape[0]):
        dj = (x - nb[j, 0]) ** 2 + (y - nb[j, 1]) ** 2
        if dj <= nb_r2[j] and dj < best:
            best, k = dj, j
    return m if k < 0 else rel[k]


@numba.njit(cache=True)
def _split(segs, circ, brk, dom, px, py, r2, nb, nb_r2, rel, obs, m):
    """General (non-convex) cell: split the candidate curves (``segs`` rows (ax, ay, ux, uy,
    t0, t1, label), ``circ`` rows (cx, cy, rho, label), own circle first with label -1) at
    their mutual intersections (and at the angles ``brk`` on the own circle, where the far
    side changes owner), keep the sub-pieces with Omega_i on exactly one side (tested just
    left and right of their midpoints), oriented counter-clockwise. Returns segment pieces
    (x0, y0, x1, y1, slot) and arc pieces (cx, cy, rho, theta0, theta1, slot); slot: label
    >= 0 a neighbour, m uncovered (own arcs), m + 1 static."""
    S, K = segs.shape[0], circ.shape[0]
    par = np.empty((S + K, 2 + 2 * S + 2 * K + brk.shape[0]))
    cnt = np.full(S + K, 2)
    for s in range(S):
        par[s, 0], par[s, 1] = segs[s, 4], segs[s, 5]
    for k in range(K):
        par[S + k, 0], par[S + k, 1] = 0.0, TWO_PI
    # Membership changes across a curve only on the curve itself (a chord is its bisector
    # within C_i, a polygon edge its half-plane's boundary within the convex polygon), so a
    # crossing of the line beyond the segment's ends (by more than the test offset) splits
    # nothing: only crossings within the segments are breakpoints.
    tol_t = 4.0 * TEST_EPS_M
    for s in range(S):  # seg-seg: A_s + t U_s = A_s' + t' U_s'
        for q in range(S):
            cr = segs[s, 2] * segs[q, 3] - segs[s, 3] * segs[q, 2]
            if not abs(cr) > 1e-12:
                continue
            dx, dy = segs[q, 0] - segs[s, 0], segs[q, 1] - segs[s, 1]
            t = (dx * segs[q, 3] - dy * segs[q, 2]) / cr
            tq = (dx * segs[s, 3] - dy * segs[s, 2]) / cr
            if segs[s, 4] < t < segs[s, 5] and segs[q, 4] - tol_t < tq < segs[q, 5] + tol_t:
                par[s, cnt[s]] = t
                cnt[s] += 1
    for s in range(S):  # seg-circle: |A + t U - C|^2 = rho^2
        for k in range(K):
            dx, dy = segs[s, 0] - circ[k, 0], segs[s, 1] - circ[k, 1]
            b = segs[s, 2] * dx + segs[s, 3] * dy
            disc = b * b - ((dx * dx + dy * dy) - circ[k, 2] ** 2)
            # near-tangency (within the test offset) counts as a tangency: split there, or a
            # test point straddling the circle misclassifies the piece
            tang = tol_t * circ[k, 2]
            if not disc > -tang:
                continue
            sq = math.sqrt(abs(disc)) if disc > tang else 0.0
            for sgn in (-1.0, 1.0):
                t = -b + sgn * sq
                if segs[s, 4] < t < segs[s, 5]:
                    par[s, cnt[s]] = t
                    cnt[s] += 1
                if not segs[s, 4] - tol_t < t < segs[s, 5] + tol_t:
                    continue  # on the circle: the crossings within the segment (and at its ends)
                qx = segs[s, 0] + t * segs[s, 2] - circ[k, 0]
                qy = segs[s, 1] + t * segs[s, 3] - circ[k, 1]
                par[S + k, cnt[S + k]] = math.atan2(qy, qx) % TWO_PI
                cnt[S + k] += 1
    tol = 2.0 * TEST_EPS_M
    for i in range(K):  # circle-circle
        for j in range(K):
            dx, dy = circ[j, 0] - circ[i, 0], circ[j, 1] - circ[i, 1]
            d = math.sqrt(dx * dx + dy * dy)
            ri, rj = circ[i, 2], circ[j, 2]
            if not (d < ri + rj + tol and d > abs(ri - rj) - tol and d > 0):
                continue
            a = (d * d + ri**2 - rj**2) / (2.0 * d * ri)
            if abs(d - (ri + rj)) < tol or abs(d - abs(ri - rj)) < tol:
                half = 0.0 if a > 0 else math.pi
            else:
                half = math.acos(min(max(a, -1.0), 1.0))
            base = math.atan2(dy, dx)
            par[S + i, cnt[S + i]] = (base - half) % TWO_PI
            par[S + i, cnt[S + i] + 1] = (base + half) % TWO_PI
            cnt[S + i] += 2
    for k in range(brk.shape[0]):
        par[S, cnt[S]] = brk[k]
        cnt[S] += 1
    reach2 = (math.sqrt(r2) + 4.0 * TEST_EPS_M) ** 2  # inf in full mode
    so = np.empty((par.shape[1] * S, 5))
    ao = np.empty((par.shape[1] * K, 6))
    ns = na = 0
    for c in range(S + K):
        v = np.sort(par[c, : cnt[c]])
        last_hi, last_left, last_slot = np.nan, False, -1.0  # the curve's last kept piece
        so_s0 = so_s1 = 0.0
        for q in range(cnt[c] - 1):
            lo, hi = v[q], v[q + 1]
            mid = 0.5 * (lo + hi)
            if c < S:
                ln = hi - lo
                tx, ty = segs[c, 2], segs[c, 3]
                mx, my = segs[c, 0] + mid * tx, segs[c, 1] + mid * ty
            else:
                k = c - S
                ln = (hi - lo) * circ[k, 2]
                cs, sn = math.cos(mid), math.sin(mid)
                tx, ty = -sn, cs
                mx, my = circ[k, 0] + circ[k, 2] * cs, circ[k, 1] + circ[k, 2] * sn
            if (mx - px) ** 2 + (my - py) ** 2 > reach2:
                continue  # both test points outside the own disk: not a boundary piece
            lx, ly = mx - TEST_EPS_M * ty, my + TEST_EPS_M * tx
            rx, ry = mx + TEST_EPS_M * ty, my - TEST_EPS_M * tx
            left = _member(lx, ly, dom, px, py, r2, nb, nb_r2, obs)
            if left == _member(rx, ry, dom, px, py, r2, nb, nb_r2, obs) or not ln > MIN_PIECE_M:
                continue
            if c < S:
                lab = segs[c, 6]
                slot = lab if lab >= 0 else m + 1
            elif circ[k, 3] == -1.0:  # own arc: the owner of the far side (the out point)
                ox, oy = (rx, ry) if left else (lx, ly)
                slot = float(_outside_slot(ox, oy, dom, nb, nb_r2, rel, obs, m))
            else:
                slot = m + 1
            # continues the curve's last kept piece (same side, same owner): one piece
            merge = lo == last_hi and left == last_left and slot == last_slot
            last_hi, last_left, last_slot = hi, left, slot
            s0, s1 = (lo, hi) if left else (hi, lo)
            if c < S:
                if merge:
                    ns -= 1
                    if left:
                        s0 = so_s0
                    else:
                        s1 = so_s1
                so_s0, so_s1 = s0, s1
                so[ns, 0], so[ns, 1] = segs[c, 0] + s0 * tx, segs[c, 1] + s0 * ty
                so[ns, 2], so[ns, 3] = segs[c, 0] + s1 * tx, segs[c, 1] + s1 * ty
                so[ns, 4] = slot
                ns += 1
            else:
                if merge:
                    na -= 1
                    if left:
                        s0 = ao[na, 3]
                    else:
                        s1 = ao[na, 4]
                ao[na, 0], ao[na, 1], ao[na, 2], ao[na, 3], ao[na, 4] = circ[k, 0], circ[k, 1], circ[k, 2], s0, s1
                ao[na, 5] = slot
                na += 1
    return so[:ns], ao[:na]


@numba.njit(cache=True)
def _owner_switches(px, py, r, pn, rn, large):
    """Angles (rad) on the own circle where it crosses the bisector of two neighbours j, k of
    ``large`` (r > r_i) with overlapping disks: there the owner of an own arc's far side can
    change."""
    out = np.empty(max(len(large) * (len(large) - 1), 0))
    c = 0
    for a in range(len(large)):
        j = large[a]
        for k in large[a + 1 :]:
            nx, ny = pn[k, 0] - pn[j, 0], pn[k, 1] - pn[j, 1]
            d = math.hypot(nx, ny)
            if d >= rn[j] + rn[k] or d < COINCIDENT_M:
                continue
            nx, ny = nx / d, ny / d
            s0 = (0.5 * (pn[j, 0] + pn[k, 0]) - px) * nx + (0.5 * (pn[j, 1] + pn[k, 1]) - py) * ny
            if abs(s0) >= r:
                continue
            half = math.sqrt(r * r - s0 * s0)
            fx, fy = s0 * nx, s0 * ny
            out[c] = math.atan2(fy + half * nx, fx - half * ny) % TWO_PI
            out[c + 1] = math.atan2(fy - half * nx, fx + half * ny) % TWO_PI
            c += 2
    return out[:c]


@numba.njit(cache=True)
def _split_own_arcs(arcs, px, py, r, pn, rn, large, dom, nb, nb_r2, rel, obs, m):
    """Own arcs of a convex cell split where the owner of the far side can change (the circles
    of neighbours with r_j > r_i, their bisectors), each labelled with that owner."""
    cuts = []
    for k in large:
        dx, dy = pn[k, 0] - px, pn[k, 1] - py
        d = math.hypot(dx, dy)
        if abs(r - rn[k]) < d < r + rn[k]:
            half = math.acos(min(1.0, max(-1.0, (d * d + r * r - rn[k] * rn[k]) / (2.0 * d * r))))
            base = math.atan2(dy, dx)
            cuts.append(base - half)
            cuts.append(base + half)
    if len(large) > 1:
        for a in _owner_switches(px, py, r, pn, rn, large):
            cuts.append(a)
    out = np.empty((arcs.shape[0] * (len(cuts) + 1), 6))
    n = 0
    rr = r + TEST_EPS_M
    for q in range(arcs.shape[0]):
        a0, a1 = arcs[q, 3], arcs[q, 4]
        inner = np.empty(len(cuts))
        for j in range(len(cuts)):
            inner[j] = a0 + ((cuts[j] - a0) % TWO_PI)
        bounds = [a0]
        for c in np.sort(inner):
            if a0 < c < a1:
                bounds.append(c)
        bounds.append(a1)
        for j in range(len(bounds) - 1):
            b0, b1 = bounds[j], bounds[j + 1]
            if b1 - b0 > 1e-15:
                mid = 0.5 * (b0 + b1)
                slot = _outside_slot(px + rr * math.cos(mid), py + rr * math.sin(mid), dom, nb, nb_r2, rel, obs, m)
                if j > 0 and n > 0 and out[n - 1, 4] == b0 and out[n - 1, 5] == slot:
                    out[n - 1, 4] = b1  # the same owner as the last sub-arc: one arc
                    continue
                out[n, 0], out[n, 1], out[n, 2], out[n, 3], out[n, 4], out[n, 5] = px, py, r, b0, b1, slot
                n += 1
    return out[:n]


@numba.njit(cache=True)
def _geometry(full, px, py, r, dom, pn, rn, obs, d2):
    """Omega_i as pieces: segments (S, 5) (x0, y0, x1, y1, slot), arcs (A, 6) (cx, cy, rho,
    theta0, theta1, slot), by the module docstring's geometry stage."""
    m = pn.shape[0]
    c2 = COINCIDENT_M**2
    st = float(m + 1)  # label of static edges
    xmin, ymin, xmax, ymax = dom[0], dom[1], dom[2], dom[3]
    vx = np.empty(4)
    vy = np.empty(4)
    vl = np.full(4, st)
    near = np.zeros(m, dtype=np.bool_)  # the neighbours the membership test needs
    if full:
        vx[0], vy[0], vx[1], vy[1], vx[2], vy[2], vx[3], vy[3] = xmin, ymin, xmax, ymin, xmax, ymax, xmin, ymax
        n = 4
        rho2 = 0.0
        for k in range(n):
            v = (vx[k] - px) ** 2 + (vy[k] - py) ** 2
            if v > rho2:
                rho2 = v
        for k in _argsort(d2):
            if d2[k] >= 4.0 * rho2:
                break  # this and every farther neighbour's bisector misses the cell
            if d2[k] < c2:
                continue
            near[k] = True
            c, ox, oy, ol = _clip(vx, vy, vl, n, px, py, pn[k, 0], pn[k, 1], float(k))
            if c >= 0:
                vx, vy, vl, n = ox, oy, ol, c
                rho2 = 0.0
                for j in range(n):
                    v = (vx[j] - px) ** 2 + (vy[j] - py) ** 2
                    if v > rho2:
                        rho2 = v
        reach = math.sqrt(rho2)
        small = [0][:0]
        large = [0][:0]
    else:
        # start: domain ∩ (bounding box of C_i, 1 m margin); max/min as Python evaluates them
        v = px - r - 1.0
        bx0 = v if v > xmin else xmin
        v = py - r - 1.0
        by0 = v if v > ymin else ymin
        v = px + r + 1.0
        bx1 = v if v < xmax else xmax
        v = py + r + 1.0
        by1 = v if v < ymax else ymax
        vx[0], vy[0], vx[1], vy[1], vx[2], vy[2], vx[3], vy[3] = bx0, by0, bx1, by0, bx1, by1, bx0, by1
        n = 4
        small = [0][:0]
        large = [0][:0]
        for k in range(m):
            if not (c2 <= d2[k] < (r + rn[k]) ** 2):
                continue
            near[k] = True
            if rn[k] >= r:
                # r_j >= r_i: inside C_i the constraint H_ij ∪ C_j^c is just H_ij (convex)
                c, ox, oy, ol = _clip(vx, vy, vl, n, px, py, pn[k, 0], pn[k, 1], float(k))
                if c >= 0:
                    vx, vy, vl, n = ox, oy, ol, c
                if rn[k] > r:
                    large.append(k)  # C_j splits own arcs where j covers their far side
            else:
                small.append(k)
        reach = r
    nobs = 0
    for k in range(obs.shape[0]):
        if math.hypot(obs[k, 0] - px, obs[k, 1] - py) < reach + obs[k, 2]:
            nobs += 1
    if full and nobs == 0:
        return _poly_edges(vx, vy, vl, n), np.empty((0, 6))
    rel = np.flatnonzero(near)
    nb = np.empty((len(rel), 2))
    nb_r2 = np.empty(len(rel))
    for j in range(len(rel)):
        nb[j, 0], nb[j, 1] = pn[rel[j], 0], pn[rel[j], 1]
        nb_r2[j] = np.inf if full else rn[rel[j]] ** 2
    ob = np.empty((nobs, 3))
    j = 0
    for k in range(obs.shape[0]):
        if math.hypot(obs[k, 0] - px, obs[k, 1] - py) < reach + obs[k, 2]:
            ob[j] = obs[k]
            j += 1
    r2 = np.inf if full else r * r
    if not full and nobs == 0 and len(small) == 0:
        segs, arcs = _poly_disk(vx, vy, vl, n, px, py, r, m)
        if len(large):
            arcs = _split_own_arcs(arcs, px, py, r, pn, rn, np.array(large), dom, nb, nb_r2, rel, ob, m)
        return segs, arcs
    # in sensing mode an edge farther than r from p_i (the box's margin edges) bounds nothing
    poly = _poly_segments(vx, vy, vl, n, px, py, np.inf if full else r + 4.0 * TEST_EPS_M)
    segs = np.empty((poly.shape[0] + len(small), 7))
    segs[: poly.shape[0]] = poly
    ns = poly.shape[0]
    circ = np.empty((1 + len(small) + len(large) + nobs, 4))
    nc = 0
    if full:
        circ = circ[1:]
    else:
        circ[0, 0], circ[0, 1], circ[0, 2], circ[0, 3] = px, py, r, -1.0
        nc = 1
    for k in small:  # the chord of the bisector inside C_i, and C_j
        qx, qy = pn[k, 0], pn[k, 1]
        nx, ny = qx - px, qy - py
        dk = math.hypot(nx, ny)
        h2 = r * r - 0.25 * dk * dk
        if h2 > 0.0:
            h = math.sqrt(h2)
            segs[ns, 0], segs[ns, 1], segs[ns, 2], segs[ns, 3] = 0.5 * (px + qx), 0.5 * (py + qy), -ny / dk, nx / dk
            segs[ns, 4], segs[ns, 5], segs[ns, 6] = -h, h, k
            ns += 1
        circ[nc, 0], circ[nc, 1], circ[nc, 2], circ[nc, 3] = qx, qy, rn[k], -2.0
        nc += 1
    for k in large:
        circ[nc, 0], circ[nc, 1], circ[nc, 2], circ[nc, 3] = pn[k, 0], pn[k, 1], rn[k], -2.0
        nc += 1
    for j in range(nobs):
        circ[nc, 0], circ[nc, 1], circ[nc, 2], circ[nc, 3] = ob[j, 0], ob[j, 1], ob[j, 2], -2.0
        nc += 1
    brk = _owner_switches(px, py, r, pn, rn, np.array(large)) if len(large) > 1 else np.empty(0)
    return _split(segs[:ns], circ, brk, dom, px, py, r2, nb, nb_r2, rel, ob, m)


@numba.njit(cache=True)
def cell(full, px, py, r, dom, pn, rn, obs, dens):
    """Agent i's cell: ``full`` (plain Voronoi) or sensing mode (Eq. 12-14), ``dom`` the domain
    (xmin, ymin, xmax, ymax), ``pn`` (M, 2), ``rn`` (M,) neighbours, ``obs`` (O, 3) obstacles, ``dens`` the
    density's parameter vector (GaussianMixture._kparams). Returns one vector: HEADER values,
    force (M + 1, 2), segments (S, 5), arcs (A, 6), ignored and neighbour indices (read by
    ``coverage._cell``); status 1 (header[0]) with header[1] = k: neighbour k is invalid."""
    m = pn.shape[0]
    for k in range(m):  # the neighbours' values (their shapes are checked by the caller)
        if not (math.isfinite(pn[k, 0]) and math.isfinite(pn[k, 1]) and rn[k] > 0.0 and rn[k] < np.inf):
            bad = np.zeros(HEADER)
            bad[0], bad[1] = 1.0, k  # status 1: neighbour k has a non-finite position or radius <= 0
            return bad
    c2 = COINCIDENT_M**2
    d2 = np.empty(m)
    n_ign = 0
    for k in range(m):
        d2[k] = (pn[k, 0] - px) ** 2 + (pn[k, 1] - py) ** 2
        if d2[k] < c2:
            n_ign += 1
    segs, arcs = _geometry(full, px, py, r, dom, pn, rn, obs, d2)
    # ---- quadrature
    K = int(dens[0])
    sa, fl, L = dens[1], dens[2], dens[4]
    hs, inv2a = dens[5], dens[6]
    scx = dens[7 : 7 + K]
    scy = dens[7 + K : 7 + 2 * K]
    wk = dens[7 + 2 * K : 7 + 3 * K]
    ccx = dens[7 + 3 * K : 7 + 4 * K]
    ccy = dens[7 + 4 * K : 7 + 5 * K]
    spx, spy = sa * px, sa * py
    scratch = np.zeros((10, K))
    offx, offy = scratch[0], scratch[1]
    for k in range(K):
        offx[k] = spx - scx[k]
        offy[k] = spy - scy[k]
    S, A = segs.shape[0], arcs.shape[0]
    nb = np.zeros(m, dtype=np.bool_)
    force = np.zeros((m + 1, 2))
    # sums: area (x dy), x^2 dy, y^2 dx; per component erf_x e_y dy, erf_y e_x dx, e dy, e dx
    s_area = s_x2 = s_y2 = 0.0
    s_exy, s_eyx, s_ty, s_tx = scratch[2], scratch[3], scratch[4], scratch[5]
    ex, ey, erx, ery = scratch[6], scratch[7], scratch[8], scratch[9]
    for q in range(S + A):
        is_arc = q >= S
        if not is_arc:
            x0, y0, x1, y1 = segs[q, 0], segs[q, 1], segs[q, 2], segs[q, 3]
            slot = int(segs[q, 4])
            dx, dy = x1 - x0, y1 - y0
            ln = math.sqrt(dx * dx + dy * dy)
            ohw = 0.0
            if slot < m:
                nb[slot] = True
                ohw = ln * (1.0 / math.sqrt(d2[slot]) if d2[slot] >= c2 else 0.0)
            if ln <= MIN_PIECE_M:
                continue
            ax, ay = x0 - px, y0 - py
            nsub = int(ln / L) + 1
            rho = t0 = dt = 0.0
            axis = 1 if dx == 0.0 else (2 if dy == 0.0 else 0)
            # on an axis-parallel piece the constant coordinate's erf and exp are the same at
            # every node (bit for bit: the node is 0 * tau + a = a); the other erf is not needed
            if axis == 1:
                for k in range(K):
                    zx = ax * sa + offx[k]
                    erx[k] = _erf(zx)
                    ex[k] = math.exp(zx * -zx)
                    ery[k] = 0.0
            elif axis == 2:
                for k in range(K):
                    zy = ay * sa + offy[k]
                    erx[k] = 0.0
                    ery[k] = _erf(zy)
                    ey[k] = math.exp(zy * -zy)
        else:
            a = q - S
            cx, cy, rho, t0, t1 = arcs[a, 0], arcs[a, 1], arcs[a, 2], arcs[a, 3], arcs[a, 4]
            slot = int(arcs[a, 5])
            dt = t1 - t0
            ln = rho * abs(dt)
            ohw = 0.0
            if slot <= m:
                if slot < m:
                    nb[slot] = True
                ohw = ln / r
            if ln <= MIN_PIECE_M:
                continue
            ax, ay = cx - px, cy - py
            n_len, n_ang = int(ln / L), int(abs(dt) * ARC_SUB_PER_RAD)
            nsub = (n_ang if n_ang > n_len else n_len) + 1
            dx = dy = 0.0
            axis = 0
        fx = fy = 0.0
        for j in range(nsub):
            for g in range(GL_N):
                tau = (j + GL_T[g]) / nsub
                wn = GL_W2[g] / nsub
                if is_arc:
                    th = t0 + dt * tau
                    cs, sn = math.cos(th), math.sin(th)
                    x = ax + rho * cs
                    y = ay + rho * sn
                    lwx = (dt * (rho * -sn)) * wn
                    lwy = (dt * (rho * cs)) * wn
                else:
                    x = dx * tau + ax
                    y = dy * tau + ay
                    lwx = dx * wn
                    lwy = dy * wn
                s_area += lwy * x
                s_x2 += lwy * (x * x)
                s_y2 += lwx * (y * y)
                gs = 0.0
                for k in range(K):
                    zx = x * sa + offx[k]
                    zy = y * sa + offy[k]
                    if axis != 1:
                        ex[k] = math.exp(zx * -zx)
                    if axis != 2:
                        ey[k] = math.exp(zy * -zy)
                    if axis == 0:
                        erx[k] = _erf(zx)
                        ery[k] = _erf(zy)
                    e = ex[k] * ey[k]
                    s_exy[k] += lwy * (erx[k] * ey[k])
                    s_eyx[k] += lwx * (ery[k] * ex[k])
                    s_ty[k] += lwy * e
                    s_tx[k] += lwx * e
                    gs += wk[k] * e
                gw = (gs + fl) * wn
                fx += x * gw
                fy += y * gw
        if ohw != 0.0:
            force[slot, 0] += ohw * fx
            force[slot, 1] += ohw * fy
    e_m = e_x = e_y = t_x = t_y = 0.0
    for k in range(K):
        v = wk[k] * s_exy[k]
        e_m += v
        e_x += v * (ccx[k] - px)
        u = wk[k] * s_eyx[k]
        e_y += u * (ccy[k] - py)
        t_y += wk[k] * s_ty[k]
        t_x += wk[k] * s_tx[k]
    area = s_area
    mass = fl * area + hs * e_m
    mom_x = fl * 0.5 * s_x2 + hs * e_x - inv2a * t_y
    mom_y = -fl * 0.5 * s_y2 - hs * e_y + inv2a * t_x
    if mass > 0.0 and area > 0.0:
        gx, gy = px + mom_x / mass, py + mom_y / mass
    else:
        gx, gy = px, py
        if 0.0 > mass:
            mass = 0.0
    n_nb = 0
    for k in range(m):
        if nb[k]:
            n_nb += 1
    out = np.empty(HEADER + 2 * (m + 1) + 5 * S + 6 * A + n_ign + n_nb)
    out[0], out[1], out[2], out[3], out[4], out[5], out[6] = 0.0, mass, area, gx, gy, px, py
    out[7], out[8], out[9], out[10] = S, A, n_ign, n_nb
    o = HEADER
    for k in range(m + 1):
        out[o], out[o + 1] = force[k, 0], force[k, 1]
        o += 2
    for q in range(S):
        for c in range(5):
            out[o] = segs[q, c]
            o += 1
    for q in range(A):
        for c in range(6):
            out[o] = arcs[q, c]
            o += 1
    for k in range(m):
        if d2[k] < c2:
            out[o] = k
            o += 1
    for k in range(m):
        if nb[k]:
            out[o] = k
            o += 1
    return out
