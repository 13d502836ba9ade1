"""Density, modified Voronoi partition, exact workloads and the cost gradient (Sec. 2.3, 3.1).

Layers (top to bottom):

* public API: :class:`GaussianMixture` (the density phi), :func:`partition` (all agents),
  :func:`cost_gradient` (one agent, from everybody's ratios) and :func:`local_cell` (one agent
  from its own and its neighbours' positions only: what a distributed AUV knows);
* geometry: the cell Omega_i of one agent as a list of oriented boundary pieces (segments
  and circular arcs), each tagged with who owns the other side;
* quadrature: Green's theorem on the pieces with Gauss-Legendre nodes; the Gaussian terms
  use closed-form antiderivatives (erf), so the only approximation is 1-D quadrature of
  smooth integrands (relative error below 1e-9 in practice).

``partition`` and ``cost_gradient`` are loops over :func:`local_cell`: there is one copy of
the geometry.

Speed: the quadrature, and the geometry of the convex cells (full mode without obstacles
near the cell; sensing mode with equal radii and no obstacle near), run in one numba kernel
(agent/_coverage_kernel.py, compiled once per checkout and cached in agent/__pycache__,
loaded when a controller is built, :func:`load_kernel`, or else by the first cell).
Validation, the other cells' geometry and the results stay here; the numpy implementation
is kept as the reference path (``_KERNEL = False`` or ``AUVSWARM_COVERAGE_KERNEL=0``), and
tests/agent/test_coverage_kernel.py compares the two on random cells to 1e-12.

Partition (Eq. 12-14, DESIGN section 4), ``mode="sensing"``::

    Omega_i = Q ∩ C_i ∩ ⋂_j (H_ij ∪ C_j^c)

i.e. the points of Q inside i's sensing disk C_i for which i is the closest agent among
those whose disk contains the point (H_ij is the half-plane closer to i than to j). With
equal radii this is V_i ∩ C_i (Eq. 13). Only neighbours with ||p_i - p_j|| < r_i + r_j
matter. ``mode="full"`` is the plain Voronoi partition of the domain rectangle Q.

Optionally, obstacle discs are removed from every cell (``obstacles=``; default: none).
Their arcs are static boundary pieces (no gradient term).

Cost (DESIGN section 4, generalising Eq. 30-37)::

    J = sum_k T_k^2 / E_k - 2 c sum_k T_k
    grad_{p_i} J = sum over pieces Gamma of dOmega_i moving with p_i of 2 (R_i - R_o(Gamma)) F_Gamma

o(Gamma) owns the other side (neighbour j, or "uncovered" with ratio c); the moving pieces
are bisectors with neighbours, F = ∫ phi (q - p_i) / ||p_j - p_i|| ds, and arcs of i's own
sensing circle, F = ∫ phi (q - p_i) / r_i ds. With equal radii and c = 0 this is Eq. 37.

Units: positions, radii in m; workloads and areas in m^2 (phi is dimensionless); ratios
in whatever unit the caller uses (the gradient is linear in them).

Degenerate input:

* coincident agents (distance < ``COINCIDENT_M``): :func:`partition` and
  :func:`cost_gradient` raise :class:`~agent.errors.CoverageError`; :func:`local_cell`
  ignores such a neighbour (listed in ``LocalCell.ignored``) so a controller keeps running.
* empty cell or zero workload (only possible when an obstacle covers the agent): workload 0
  and the centroid is the agent's own position.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from agent.errors import CoverageError

__all__ = [
    "COINCIDENT_M",
    "MODES",
    "BoundaryPiece",
    "GaussianMixture",
    "LocalCell",
    "Partition",
    "cost_gradient",
    "local_cell",
    "local_cell_floats",
    "partition",
]

MODES = ("sensing", "full")
COINCIDENT_M = 1e-9
"""Two agents closer than this (m) are coincident (see module docstring)."""

# Quadrature: every piece is cut into sub-pieces of at most _PIECE_M metres, each integrated
# with _GL_N Gauss-Legendre nodes. The Gaussians of the paper have width 1/sqrt(alpha) = 316 m;
# the sub-piece length is scaled with that width (see GaussianMixture._piece_m).
_GL_N = 8
_GL_X, _GL_W = np.polynomial.legendre.leggauss(_GL_N)
_GL_T = (_GL_X + 1.0) * 0.5  # nodes on [0, 1]
_GL_W2 = _GL_W * 0.5  # weights on [0, 1]
_ARC_SUB_PER_RAD = 1.0 / 0.8  # arcs are also cut into sub-arcs of at most 0.8 rad
_ARC_TANGENT = np.stack((-_GL_W2, _GL_W2))  # (2, G): d/dtheta (cos, sin) = (-sin, cos)
_TEST_EPS_M = 1e-6  # offset of the membership test points either side of a piece
_MIN_PIECE_M = 1e-9  # pieces shorter than this are dropped
_TWO_PI = 2.0 * math.pi

# Owner codes of the other side of a boundary piece (>= 0: neighbour index).
UNCOVERED = -1
STATIC = -2
# Curve labels inside the geometry engine (>= 0: bisector with neighbour index).
_OWN = -1


def _fail(arg: str, expected: str, found) -> CoverageError:
    return CoverageError(f"{arg}: expected {expected} but found {found}")


# --------------------------------------------------------------------------------------
# density


class GaussianMixture:
    """Density phi(q) = sum_k w_k exp(-alpha ||q - c_k||^2) + floor (Sec. 5), dimensionless.

    ``centers`` (K, 2) in m, ``alpha`` in 1/m^2, ``floor`` >= 0, ``weights`` (K,) >= 0
    (default all 1). Immutable; ``__call__`` is vectorised over (..., 2) arrays.
    """

    __slots__ = (
        "centers", "alpha", "floor", "weights", "_half_sqrt_pi_a", "_sqrt_a", "_piece_m", "_n_comp",
        "_scaled_cx", "_scaled_cy", "_weights_l", "_centers_l", "_kparams",
    )

    def __init__(self, centers, alpha: float = 1e-5, floor: float = 0.3, weights=None):
        c = np.array(centers, dtype=float)
        if c.ndim != 2 or c.shape[1] != 2:
            raise _fail("centers", "shape (K, 2)", f"shape {c.shape}")
        if not np.isfinite(c).all():
            raise _fail("centers", "finite values", c.tolist())
        if not (isinstance(alpha, (int, float, np.floating)) and math.isfinite(alpha) and alpha > 0):
            raise _fail("alpha", "a finite number > 0", alpha)
        if not (isinstance(floor, (int, float, np.floating)) and math.isfinite(floor) and floor >= 0):
            raise _fail("floor", "a finite number >= 0", floor)
        if weights is None:
            w = np.ones(len(c))
        else:
            w = np.array(weights, dtype=float)
            if w.shape != (len(c),):
                raise _fail("weights", f"shape ({len(c)},)", f"shape {w.shape}")
            if not (np.isfinite(w).all() and (w >= 0).all()):
                raise _fail("weights", "finite values >= 0", w.tolist())
        c.setflags(write=False)
        w.setflags(write=False)
        sa = math.sqrt(alpha)
        for name, value in (
            ("centers", c),
            ("alpha", float(alpha)),
            ("floor", float(floor)),
            ("weights", w),
            ("_sqrt_a", sa),
            ("_half_sqrt_pi_a", 0.5 * math.sqrt(math.pi / alpha)),
            ("_piece_m", min(1e4, 2.0 / sa)),
            ("_n_comp", len(c)),
            ("_scaled_cx", (sa * c[:, 0]).tolist()),
            ("_scaled_cy", (sa * c[:, 1]).tolist()),
            ("_weights_l", w.tolist()),
            ("_centers_l", c.tolist()),
            # the kernel's view (agent/_coverage_kernel.py: cell): K, sqrt(alpha), floor, alpha,
            # piece length, sqrt(pi / alpha) / 2, 1 / (2 alpha), sqrt(alpha) c_x, sqrt(alpha) c_y,
            # w, c_x, c_y (a private writable copy: numba types read-only arrays apart)
            ("_kparams", np.concatenate((
                [len(c), sa, float(floor), float(alpha), min(1e4, 2.0 / sa),
                 0.5 * math.sqrt(math.pi / alpha), 0.5 / float(alpha)],
                sa * c[:, 0], sa * c[:, 1], w, c[:, 0], c[:, 1],
            ))),
        ):
            object.__setattr__(self, name, value)

    def __setattr__(self, name, value):
        raise AttributeError(f"GaussianMixture is immutable (tried to set {name!r})")

    @classmethod
    def paper(cls) -> "GaussianMixture":
        """The paper's phi (Sec. 5): centres (2500, 4000), (1200, 1200), (3800, 1200) m,
        alpha = 1e-5 1/m^2, floor 0.3."""
        return cls([(2500.0, 4000.0), (1200.0, 1200.0), (3800.0, 1200.0)], alpha=1e-5, floor=0.3)

    def __call__(self, q) -> np.ndarray:
        """phi at points ``q`` of shape (..., 2) (m); returns shape (...)."""
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (2,):
            raise _fail("q", "shape (..., 2)", f"shape {q.shape}")
        d2 = ((q[..., None, :] - self.centers) ** 2).sum(-1)
        return np.exp(-self.alpha * d2) @ self.weights + self.floor

    def total_mass(self, domain) -> float:
        """∫_Q phi dq over the rectangle ``domain`` = (xmin, ymin, xmax, ymax), in m^2 (closed form).

        The paper's phi over (0, 0, 5000, 5000) gives 8,442,476.53 m^2.
        """
        from scipy.special import erf  # not at import: the world process needs no scipy.special

        xmin, ymin, xmax, ymax = _check_domain(domain)
        sa = self._sqrt_a
        cx, cy = self.centers[:, 0], self.centers[:, 1]
        ix = erf(sa * (xmax - cx)) - erf(sa * (xmin - cx))
        iy = erf(sa * (ymax - cy)) - erf(sa * (ymin - cy))
        gauss = float(self.weights @ (ix * iy)) * math.pi / (4.0 * self.alpha)
        return gauss + self.floor * (xmax - xmin) * (ymax - ymin)

    def __repr__(self) -> str:
        return (
            f"GaussianMixture(centers={self.centers.tolist()}, alpha={self.alpha}, "
            f"floor={self.floor}, weights={self.weights.tolist()})"
        )

    def __eq__(self, other) -> bool:
        if not isinstance(other, GaussianMixture):
            return NotImplemented
        return (
            self.alpha == other.alpha
            and self.floor == other.floor
            and np.array_equal(self.centers, other.centers)
            and np.array_equal(self.weights, other.weights)
        )

    __hash__ = None  # type: ignore[assignment]


# --------------------------------------------------------------------------------------
# results


class BoundaryPiece(NamedTuple):
    """One oriented piece of dOmega_i (counter-clockwise w.r.t. Omega_i).

    ``kind`` is "segment" (from ``start`` to ``end``) or "arc" (of the circle ``center``,
    ``radius``, angles ``theta0`` -> ``theta1`` rad, increasing = counter-clockwise).
    ``owner``: neighbour index owning the other side, ``UNCOVERED`` (-1) or ``STATIC`` (-2,
    domain edge, obstacle or a neighbour's sensing circle: no gradient term).
    ``moving``: the piece moves with p_i (bisector or own sensing arc).
    """

    kind: str
    start: tuple
    end: tuple
    center: tuple | None
    radius: float | None
    theta0: float | None
    theta1: float | None
    owner: int
    moving: bool


@dataclass(frozen=True, slots=True, eq=False)
class LocalCell:
    """Agent i's cell Omega_i from its own and its neighbours' positions (Eq. 14-16).

    ``workload`` T_i = ∫_{Omega_i} phi (m^2, Eq. 15), ``area`` (m^2), ``centroid`` (2,) the
    phi-weighted centroid (m; the agent's own position when the workload is 0).
    ``neighbours``: indices (into the neighbour arrays passed in) of the neighbours sharing
    a moving boundary piece. ``ignored``: neighbour indices ignored as coincident.
    ``boundary_force`` (M + 1, 2), m: row j = sum of F_Gamma over the moving pieces whose
    other side neighbour j owns, row M = over own arcs bordering uncovered space (DESIGN §4).
    """

    position: np.ndarray
    radius_m: float
    mode: str
    workload: float
    area: float
    centroid: np.ndarray
    neighbours: tuple
    ignored: tuple
    boundary_force: np.ndarray
    _raw: tuple = field(repr=False)  # (segment pieces, arc pieces, m), see _integrate; (vector, None, m): _from_kernel

    def gradient(self, own_ratio: float, neighbour_ratios, target_ratio: float = 0.0) -> np.ndarray:
        """grad_{p_i} J (2,) = sum_Gamma 2 (R_i - R_o(Gamma)) F_Gamma (DESIGN §4; Eq. 37 for c = 0).

        ``own_ratio`` R_i, ``neighbour_ratios`` (M,) R_j aligned with the neighbour arrays,
        ``target_ratio`` c (the ratio of uncovered space). Units: ratio unit x m.
        """
        f = self.boundary_force
        m = len(f) - 1
        rn = np.asarray(neighbour_ratios, dtype=float)
        if rn.shape != (m,):
            raise _fail("neighbour_ratios", f"shape ({m},)", f"shape {rn.shape}")
        own = float(own_ratio)
        c = float(target_ratio)
        if m > _VECTOR_NEIGHBOURS:
            if not (math.isfinite(own) and math.isfinite(c) and np.isfinite(rn).all()):
                raise _fail("ratios", "finite values", (own, rn.tolist(), c))
            return 2.0 * ((own - rn) @ f[:m] + (own - c) * f[m])
        rl = rn.tolist()
        # inf/nan propagate into the sum (an overflow of finite values only costs the full check)
        if not (math.isfinite(own) and math.isfinite(c) and math.isfinite(sum(rl))):
            if not (math.isfinite(own) and math.isfinite(c) and np.isfinite(rn).all()):
                raise _fail("ratios", "finite values", (own, rl, c))
        # plain floats: (own - R_j) F_j summed in order, then the uncovered row
        *fj, fu = f.tolist()
        gx = gy = 0.0
        for rj, (fx, fy) in zip(rl, fj):
            d = own - rj
            gx += d * fx
            gy += d * fy
        d = own - c
        return np.array([2.0 * (gx + d * fu[0]), 2.0 * (gy + d * fu[1])])

    @property
    def pieces(self) -> tuple:
        """The boundary as a tuple of :class:`BoundaryPiece` (for plots and tests)."""
        segs, arcs, m = self._raw
        if arcs is None:  # the kernel's output vector (see _from_kernel)
            v = segs.tolist()
            ns, na = int(v[7]), int(v[8])
            o = 11 + 2 * (m + 1)
            segs = [(*v[k : k + 4], int(v[k + 4])) for k in range(o, o + 5 * ns, 5)]
            o += 5 * ns
            arcs = [(*v[k : k + 5], int(v[k + 5])) for k in range(o, o + 6 * na, 6)]

        def owner(slot):
            return slot if slot < m else (UNCOVERED if slot == m else STATIC)

        out = []
        for x0, y0, x1, y1, slot in segs:
            out.append(BoundaryPiece("segment", (x0, y0), (x1, y1), None, None, None, None, owner(slot), slot < m))
        for cx, cy, rho, t0, t1, slot in arcs:
            out.append(
                BoundaryPiece(
                    "arc", (cx + rho * math.cos(t0), cy + rho * math.sin(t0)),
                    (cx + rho * math.cos(t1), cy + rho * math.sin(t1)),
                    (cx, cy), rho, t0, t1, owner(slot), slot <= m,
                )
            )
        return tuple(out)


@dataclass(frozen=True, slots=True, eq=False)
class Partition:
    """Result of :func:`partition` (Eq. 14-15): per-agent ``workloads`` (N,) m^2, ``areas``
    (N,) m^2, phi-weighted ``centroids`` (N, 2) m, ``neighbours`` (tuple of tuples of agent
    indices sharing a moving boundary piece), ``cells`` (the :class:`LocalCell` of each agent,
    neighbour indices local to that cell: ``others[i]``)."""

    mode: str
    workloads: np.ndarray
    areas: np.ndarray
    centroids: np.ndarray
    neighbours: tuple
    cells: tuple
    others: tuple

    @property
    def covered_area(self) -> float:
        """Sum of the cell areas, m^2."""
        return float(self.areas.sum())


# --------------------------------------------------------------------------------------
# validation


def _check_domain(domain):
    try:
        d = tuple(float(v) for v in domain)
    except (TypeError, ValueError):
        raise _fail("domain", "(xmin, ymin, xmax, ymax)", repr(domain)) from None
    if len(d) != 4:
        raise _fail("domain", "(xmin, ymin, xmax, ymax)", repr(domain))
    if not all(math.isfinite(v) for v in d):
        raise _fail("domain", "finite values", d)
    if not (d[0] < d[2] and d[1] < d[3]):
        raise _fail("domain", "xmin < xmax and ymin < ymax", d)
    return d


def _check_mode(mode):
    if mode not in MODES:
        raise _fail("mode", "one of 'sensing', 'full'", repr(mode))


def _check_density(density):
    if not isinstance(density, GaussianMixture):
        raise _fail("density", "a GaussianMixture", type(density).__name__)


def _check_points(arg, value, n=None):
    a = np.asarray(value, dtype=float)
    if a.ndim != 2 or a.shape[1] != 2 or (n is not None and len(a) != n):
        exp = "shape (N, 2)" if n is None else f"shape ({n}, 2)"
        raise _fail(arg, exp, f"shape {a.shape}")
    if not np.isfinite(a).all():
        raise _fail(arg, "finite values", a.tolist())
    return a


def _check_radii(arg, value, n):
    a = np.asarray(value, dtype=float)
    if a.shape != (n,):
        raise _fail(arg, f"shape ({n},)", f"shape {a.shape}")
    if not np.isfinite(a).all():
        raise _fail(arg, "finite values", a.tolist())
    if (a <= 0).any():
        raise _fail(arg, "radii > 0 m", a.tolist())
    return a


def _check_inside(arg, pts, dom):
    bad = (pts[:, 0] < dom[0]) | (pts[:, 0] > dom[2]) | (pts[:, 1] < dom[1]) | (pts[:, 1] > dom[3])
    if bad.any():
        k = int(np.argmax(bad))
        raise _fail(arg, f"points inside the domain {dom}", f"{pts[k].tolist()} at index {k}")


def _check_obstacles(obstacles):
    if obstacles is None:
        return np.zeros((0, 3))
    out = []
    try:
        items = list(obstacles)
    except TypeError:
        raise _fail("obstacles", "a sequence of ((x, y), radius)", repr(obstacles)) from None
    for k, ob in enumerate(items):
        try:
            (cx, cy), rad = ob
            row = (float(cx), float(cy), float(rad))
        except (TypeError, ValueError):
            raise _fail("obstacles", "items ((x, y), radius)", f"{ob!r} at index {k}") from None
        if not all(math.isfinite(v) for v in row):
            raise _fail("obstacles", "finite values", f"{ob!r} at index {k}")
        if row[2] <= 0:
            raise _fail("obstacles", "radius > 0 m", f"{ob!r} at index {k}")
        out.append(row)
    return np.array(out, dtype=float).reshape(-1, 3)


def _check_coincident(pos):
    n = len(pos)
    if n < 2:
        return
    d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    d2[np.diag_indices(n)] = np.inf
    k = int(np.argmin(d2))
    i, j = divmod(k, n)
    if d2[i, j] < COINCIDENT_M**2:
        raise _fail(
            "positions",
            f"distinct agents (pairwise distance >= {COINCIDENT_M} m)",
            f"agents {min(i, j)} and {max(i, j)} at distance {math.sqrt(d2[i, j]):.3g} m",
        )


# --------------------------------------------------------------------------------------
# public API


def local_cell(
    p_i,
    r_i: float,
    neighbour_positions,
    neighbour_radii,
    density: GaussianMixture,
    domain,
    mode: str = "sensing",
    *,
    obstacles: Sequence = (),
) -> LocalCell:
    """Agent i's cell, workload, area, centroid and boundary forces from local knowledge.

    ``p_i`` (2,) m, ``r_i`` sensing radius m (unused in ``full`` mode but validated),
    ``neighbour_positions`` (M, 2) m and ``neighbour_radii`` (M,) m of the neighbours i knows
    (any superset of the relevant ones; others are pruned), ``density`` phi, ``domain``
    (xmin, ymin, xmax, ymax) m, ``mode`` "sensing" (Eq. 12-14) or "full" (plain Voronoi),
    ``obstacles``: ((x, y), radius) discs excluded from the cell (default none).

    A neighbour closer than ``COINCIDENT_M`` to p_i is ignored (``.ignored``) so a controller
    keeps running. Use ``.gradient(own_ratio, neighbour_ratios, target_ratio)`` for
    grad_{p_i} J (DESIGN §4, Eq. 30-37).
    """
    # validation: plain-float fast paths; the _check_* helpers produce the error messages
    _check_mode(mode)
    _check_density(density)
    dom = _DOMAINS.get(domain) if type(domain) is tuple else None
    if dom is None:
        dom = _check_domain(domain)
        if type(domain) is tuple:
            if len(_DOMAINS) >= 64:
                _DOMAINS.clear()
            _DOMAINS[domain] = dom
    p = np.asarray(p_i, dtype=float)
    if p.shape != (2,):
        raise _fail("p_i", "shape (2,)", f"shape {p.shape}")
    px, py = p.tolist()
    if not (math.isfinite(px) and math.isfinite(py)):
        raise _fail("p_i", "finite values", [px, py])
    if not (dom[0] <= px <= dom[2] and dom[1] <= py <= dom[3]):
        _check_inside("p_i", p[None, :], dom)
    try:
        r = float(r_i)
    except (TypeError, ValueError):
        raise _fail("r_i", "a number > 0 (m)", repr(r_i)) from None
    if not (math.isfinite(r) and r > 0):
        raise _fail("r_i", "a finite number > 0 (m)", r_i)
    pn = np.asarray(neighbour_positions, dtype=float)
    if pn.size == 0:
        pn = pn.reshape(0, 2)
    if pn.ndim != 2 or pn.shape[1] != 2:
        _check_points("neighbour_positions", pn)
    pnl = pn.tolist()
    rn = np.asarray(neighbour_radii, dtype=float)
    if len(pnl) > _VECTOR_NEIGHBOURS:
        _check_points("neighbour_positions", pn)
        _check_radii("neighbour_radii", rn, len(pnl))
        rnl = rn.tolist()
    else:
        # inf/nan propagate into the sums (an overflow of finite values only costs the full check)
        if not math.isfinite(sum(map(sum, pnl))):
            _check_points("neighbour_positions", pn)
        if rn.shape != (len(pnl),):
            _check_radii("neighbour_radii", rn, len(pnl))
        rnl = rn.tolist()
        if rnl and not (math.isfinite(sum(rnl)) and min(rnl) > 0.0):
            _check_radii("neighbour_radii", rn, len(pnl))
    if type(obstacles) is tuple and not obstacles:
        obs = _NO_OBSTACLES
    else:
        obs = _check_obstacles(obstacles)
    return _local_cell(p, r, pn, rn, density, dom, mode, obs, (px, py, pnl, rnl))


_DOMAINS: dict = {}  # validated domain tuples
_NO_OBSTACLES = np.zeros((0, 3))
_NO_OBSTACLES.setflags(write=False)


def local_cell_floats(
    px: float,
    py: float,
    r_i: float,
    neighbour_positions: list,
    neighbour_radii: list,
    density: GaussianMixture,
    domain: tuple,
    mode: str = "sensing",
    *,
    obstacles: Sequence = (),
) -> LocalCell:
    """:func:`local_cell` for a caller that holds its input as plain floats (the controller):
    ``p_i`` as ``px``, ``py`` (m), ``neighbour_positions`` a list of (x, y) float pairs (m),
    ``neighbour_radii`` a list of floats (m), ``domain`` a tuple. The same cell as
    ``local_cell`` on the same values, without its conversions between arrays and floats;
    anything else (invalid input, obstacles, more than ``_VECTOR_NEIGHBOURS`` neighbours, a
    domain not validated yet) goes through ``local_cell``, which raises ``CoverageError``
    naming the offending argument."""
    dom = _DOMAINS.get(domain) if type(domain) is tuple else None
    try:
        px, py, r = float(px), float(py), float(r_i)
        m = len(neighbour_positions)
        same_len = len(neighbour_radii) == m
    except (TypeError, ValueError):
        dom = None
    if (
        dom is not None
        and mode in MODES
        and isinstance(density, GaussianMixture)
        and dom[0] <= px <= dom[2]
        and dom[1] <= py <= dom[3]
        and math.isfinite(r)
        and r > 0
        and m <= _VECTOR_NEIGHBOURS
        and same_len
        and type(obstacles) is tuple
        and not obstacles
    ):
        if not m:
            return _local_cell(None, r, _NO_POINTS, _NO_RADII, density, dom, mode, _NO_OBSTACLES,
                               (px, py, [], []))
        try:
            # inf/nan propagate into the sums (an overflow of finite values only costs the checked path)
            ok = math.isfinite(sum(map(sum, neighbour_positions)) + sum(neighbour_radii)) and min(neighbour_radii) > 0.0
            pn = np.array(neighbour_positions, dtype=float)
            rn = np.array(neighbour_radii, dtype=float)
        except (TypeError, ValueError):
            ok = False
        if ok and pn.shape == (m, 2) and rn.shape == (m,):
            return _local_cell(None, r, pn, rn, density, dom, mode, _NO_OBSTACLES,
                               (px, py, neighbour_positions, neighbour_radii))
    return local_cell([px, py], r_i, neighbour_positions, neighbour_radii, density, domain, mode, obstacles=obstacles)


_NO_POINTS = np.zeros((0, 2))  # (writable: the kernel's argument type)
_NO_RADII = np.zeros(0)


def partition(
    positions,
    radii,
    density: GaussianMixture,
    domain,
    mode: str = "sensing",
    *,
    obstacles: Sequence = (),
) -> Partition:
    """Modified Voronoi partition of all agents (Eq. 12-14; ``full``: plain Voronoi of Q).

    ``positions`` (N, 2) m inside ``domain`` = (xmin, ymin, xmax, ymax) m, ``radii`` (N,)
    sensing radii m, ``density`` phi, ``obstacles`` ((x, y), radius) discs excluded from the
    cells (default none). Returns workloads T_i (Eq. 15, m^2), areas (m^2) and phi-weighted
    centroids (m). Coincident agents raise :class:`CoverageError`.
    """
    pos, rad, dom, obs = _check_all(positions, radii, density, domain, mode, obstacles)
    return _partition(pos, rad, density, dom, mode, obs)


def cost_gradient(
    i: int,
    positions,
    radii,
    ratios,
    density: GaussianMixture,
    domain,
    mode: str = "sensing",
    target_ratio: float = 0.0,
    *,
    obstacles: Sequence = (),
) -> np.ndarray:
    """grad_{p_i} J (2,) of J = sum_k T_k^2/E_k - 2c sum_k T_k (DESIGN §4; Eq. 37 when c = 0).

    ``ratios`` (N,) R_k = T_k / E_k as agent i knows them (any unit; the result is in that
    unit x m), ``target_ratio`` c: the ratio assigned to uncovered space.
    """
    pos, rad, dom, obs = _check_all(positions, radii, density, domain, mode, obstacles)
    n = len(pos)
    if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not (0 <= i < n):
        raise _fail("i", f"an agent index in [0, {n})", repr(i))
    rat = np.asarray(ratios, dtype=float)
    if rat.shape != (n,):
        raise _fail("ratios", f"shape ({n},)", f"shape {rat.shape}")
    if not np.isfinite(rat).all():
        raise _fail("ratios", "finite values", rat.tolist())
    try:
        c = float(target_ratio)
    except (TypeError, ValueError):
        raise _fail("target_ratio", "a finite number", repr(target_ratio)) from None
    if not math.isfinite(c):
        raise _fail("target_ratio", "a finite number", target_ratio)
    others = np.delete(np.arange(n), i)
    cell = _local_cell(pos[i], float(rad[i]), pos[others], rad[others], density, dom, mode, obs)
    return cell.gradient(rat[i], rat[others], c)


def _check_all(positions, radii, density, domain, mode, obstacles):
    _check_mode(mode)
    _check_density(density)
    dom = _check_domain(domain)
    pos = _check_points("positions", positions)
    if len(pos) == 0:
        raise _fail("positions", "at least one agent", "shape (0, 2)")
    rad = _check_radii("radii", radii, len(pos))
    _check_inside("positions", pos, dom)
    _check_coincident(pos)
    obs = _check_obstacles(obstacles)
    return pos, rad, dom, obs


def _partition(pos, rad, density, dom, mode, obs) -> Partition:
    n = len(pos)
    cells, others_all, nbrs = [], [], []
    idx = np.arange(n)
    for i in range(n):
        others = np.delete(idx, i)
        cell = _local_cell(pos[i], float(rad[i]), pos[others], rad[others], density, dom, mode, obs)
        cells.append(cell)
        others_all.append(tuple(int(k) for k in others))
        nbrs.append(tuple(int(others[k]) for k in cell.neighbours))
    workloads = np.array([c.workload for c in cells])
    areas = np.array([c.area for c in cells])
    centroids = np.array([c.centroid for c in cells]).reshape(n, 2)
    for a in (workloads, areas, centroids):
        a.setflags(write=False)
    return Partition(mode, workloads, areas, centroids, tuple(nbrs), tuple(cells), tuple(others_all))


# --------------------------------------------------------------------------------------
# geometry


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


_VECTOR_NEIGHBOURS = 16  # above this many neighbours, prune them with numpy first


_KERNEL = os.environ.get("AUVSWARM_COVERAGE_KERNEL", "1") != "0"
"""Use the numba kernel (agent/_coverage_kernel.py); False (or the environment variable
``AUVSWARM_COVERAGE_KERNEL=0``): the numpy reference path (:func:`_local_cell_ref`), which
tests/agent/test_coverage_kernel.py compares the kernel with."""
_kernel_fn = None
_EMPTY_SEGS = np.zeros((0, 5))
_EMPTY_ARCS = np.zeros((0, 6))
_EMPTY_OBS = np.zeros((0, 3))


def _kernel():
    """The compiled kernel, loaded by one call on a lone agent's cell: from numba's cache in
    agent/__pycache__ (~0.3 s with numba's start-up), or compiled and cached there once per
    checkout (~7 s of CPU). Processes starting together (a swarm of agents) take turns under
    a file lock, so one compiles and the others load its cache instead of all compiling."""
    global _kernel_fn
    if _kernel_fn is None:
        from agent import _coverage_kernel

        cell = _coverage_kernel.cell
        with _compile_lock(os.path.dirname(_coverage_kernel.__file__)):
            cell(0, 0.5, 0.5, 1.0, 0.0, 0.0, 1.0, 1.0, np.zeros((0, 2)), np.zeros(0), _EMPTY_OBS,
                 GaussianMixture([(0.5, 0.5)])._kparams, _EMPTY_SEGS, _EMPTY_ARCS)
        _kernel_fn = cell
    return _kernel_fn


def load_kernel() -> None:
    """Load the numba kernel now, unless the numpy reference path is selected (``_KERNEL``).
    Every controller does, when it is built (``agent.controllers.Controller``), so that no
    control step compiles or loads it (a compile there would miss the lockstep reply
    deadline: agents build their controller before they declare themselves alive); other
    users load it with their first cell. A process that computes no cell (the world of the
    Zenoh engines) does not import numba at all."""
    if _KERNEL:
        _kernel()


class _compile_lock:
    """Exclusive flock on __pycache__/_coverage_kernel.lock next to the kernel (no lock where
    that is not possible: the compile is still safe, numba writes its cache atomically)."""

    def __init__(self, directory):
        self.path = os.path.join(directory, "__pycache__", "_coverage_kernel.lock")
        self.fd = None

    def __enter__(self):
        try:
            import fcntl

            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            fcntl.flock(self.fd, fcntl.LOCK_EX)
        except (ImportError, OSError):
            if self.fd is not None:
                os.close(self.fd)
            self.fd = None
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)  # releases the lock
            self.fd = None
        return False


def _kernel_array(a):
    """``a`` (float64) as the one array type the kernel is compiled for (C order, writable)."""
    f = a.flags
    if not (f.c_contiguous and f.writeable):
        a = np.array(a, dtype=np.float64, order="C")
    return a


def _local_cell(p, r, pn, rn, density, dom, mode, obs, lists=None) -> LocalCell:
    """Oriented pieces of Omega_i, workload, area, centroid and forces (the one entry used by
    ``local_cell``, ``local_cell_floats``, ``partition`` and ``cost_gradient``): the numba
    kernel, with the Python geometry (:func:`_geometry`) for the cells the kernel does not
    build itself; or, with ``_KERNEL`` False, :func:`_local_cell_ref`. ``lists``: (px, py,
    pn.tolist(), rn.tolist()) if the caller has them (pairs may be tuples); ``p`` is then not
    read (None)."""
    if not _KERNEL:
        return _local_cell_ref(p, r, pn, rn, density, dom, mode, obs, lists)
    if lists is None:
        px, py = float(p[0]), float(p[1])
    else:
        px, py = lists[0], lists[1]
    pn = _kernel_array(pn)
    rn = _kernel_array(rn)
    obs_k = _kernel_array(obs) if len(obs) else _EMPTY_OBS
    cell = _kernel_fn or _kernel()
    xmin, ymin, xmax, ymax = dom
    dens = density._kparams
    out = cell(0 if mode == "full" else 1, px, py, r, xmin, ymin, xmax, ymax, pn, rn, obs_k, dens,
               _EMPTY_SEGS, _EMPTY_ARCS)
    if len(out) == 1:
        # a cell the kernel does not build (obstacles near, r_j != r_i in sensing mode)
        _, _, m, _, _, segs, arcs = _geometry(p, r, pn, rn, dom, mode, obs, lists)
        sa = np.array(segs, dtype=np.float64).reshape(-1, 5)
        aa = np.array(arcs, dtype=np.float64).reshape(-1, 6)
        out = cell(2, px, py, r, xmin, ymin, xmax, ymax, pn, rn, obs_k, dens, sa, aa)
    return _from_kernel(out, r, len(pn), mode)


def _from_kernel(out, r, m, mode) -> LocalCell:
    """LocalCell from the kernel's output vector (agent/_coverage_kernel.py: cell): header
    (status, workload, area, centroid, p_i, #segments, #arcs, #ignored, #neighbours), force
    (m + 1, 2), pieces (kept there: ``LocalCell.pieces`` reads them), ignored and neighbours.
    position, centroid and force are read-only views of the (read-only) vector."""
    out.setflags(write=False)
    _, mass, area, _, _, _, _, ns, na, ni, nn = out[:11].tolist()
    o = 11 + 2 * (m + 1) + 5 * int(ns) + 6 * int(na)
    if ni or nn:
        idx = list(map(int, out[o:].tolist()))
        ni = int(ni)
        ignored, nbrs = tuple(idx[:ni]), tuple(idx[ni:])
    else:
        ignored = nbrs = ()
    return LocalCell(out[5:7], r, mode, mass, area, out[3:5], nbrs, ignored,
                     out[11 : 13 + 2 * m].reshape(m + 1, 2), (out, None, m))


def _local_cell_ref(p, r, pn, rn, density, dom, mode, obs, lists=None) -> LocalCell:
    """The numpy reference path: :func:`_geometry`, then :func:`_integrate`."""
    px, py, m, d2l, ignored, segs, arcs = _geometry(p, r, pn, rn, dom, mode, obs, lists)
    c2 = COINCIDENT_M**2
    inv_d = [1.0 / math.sqrt(v) if v >= c2 else 0.0 for v in d2l]
    return _integrate(px, py, r, inv_d, m, density, segs, arcs, mode, ignored)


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
        if all(ins):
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
    for cx, cy, rho, a0, a1, _ in arcs:
        inner = sorted(a0 + ((c - a0) % _TWO_PI) for c in cuts)
        bounds = [a0] + [c for c in inner if a0 < c < a1] + [a1]
        for b0, b1 in zip(bounds[:-1], bounds[1:]):
            if b1 - b0 > 1e-15:
                pieces.append((b0, b1))
    if not pieces:
        return []
    mids = np.array([0.5 * (b0 + b1) for b0, b1 in pieces])
    rr = r + _TEST_EPS_M
    X = np.column_stack([px + rr * np.cos(mids), py + rr * np.sin(mids)])
    owner = _outside_owner(X, ctx, rel_idx).tolist()
    return [(px, py, r, b0, b1, m if o == UNCOVERED else (m + 1 if o == STATIC else o)) for (b0, b1), o in zip(pieces, owner)]


def _general(segs, circ, ctx, own_breaks, rel_idx, m):
    """General (non-convex) cell: :func:`_split`, then pieces in the format of
    :func:`_integrate`; own arcs labelled with the owner of their far side."""
    seg_arr = np.array(segs, dtype=float).reshape(-1, 7)
    seg_rows, _, arc_rows, arc_out = _split(seg_arr, circ, ctx, own_breaks)
    a, u, s0, s1 = seg_rows[:, 0:2], seg_rows[:, 2:4], seg_rows[:, 4:5], seg_rows[:, 5:6]
    p0, p1 = a + s0 * u, a + s1 * u
    lab = seg_rows[:, 6].astype(int)
    lab = np.where(lab >= 0, lab, m + 1)
    segs_out = [(x0, y0, x1, y1, int(k)) for (x0, y0), (x1, y1), k in zip(p0.tolist(), p1.tolist(), lab.tolist())]
    alab = arc_rows[:, 5].astype(int)
    slot = np.full(len(arc_rows), m + 1, dtype=int)
    own = alab == _OWN
    if own.any():
        o = _outside_owner(arc_out[own], ctx, rel_idx)
        slot[own] = np.where(o == UNCOVERED, m, np.where(o == STATIC, m + 1, o))
    arcs_out = [tuple(row[:5]) + (k,) for row, k in zip(arc_rows.tolist(), slot.tolist())]
    return segs_out, arcs_out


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


def _node_table(n):
    """(2, n G) table of one piece cut into n equal sub-pieces: row 0 the Gauss-Legendre
    nodes on [0, 1] of every sub-piece (in order), row 1 their weights (each sub-piece's
    weights sum to 1/n)."""
    tbl = _NODE_TABLES.get(n)
    if tbl is None:
        tau = ((np.arange(n)[:, None] + _GL_T) / n).ravel()
        tbl = np.stack((tau, np.tile(_GL_W2 / n, n)))
        tbl.setflags(write=False)
        if n <= 256:
            _NODE_TABLES[n] = tbl
    return tbl


def _nodes(ns):
    """(node table (2, N) of all pieces cut into ``ns`` sub-pieces, node counts per piece),
    cached by ``ns`` (the cuts change rarely from one control step to the next)."""
    hit = _NODES_CACHE.get(ns)
    if hit is None:
        tables = [_node_table(n) for n in ns]
        tbl = tables[0] if len(tables) == 1 else np.concatenate(tables, axis=1)
        hit = (tbl, np.array(ns) * _GL_N)
        if len(_NODES_CACHE) >= 1024:
            _NODES_CACHE.clear()
        _NODES_CACHE[ns] = hit
    return hit


_NODE_TABLES: dict = {}
_NODES_CACHE: dict = {}


def _integrate(px, py, r, inv_d, m, density, segs, arcs, mode, ignored) -> LocalCell:
    """Workload, area, centroid and boundary forces of the cell bounded by the oriented
    pieces (Green's theorem, Eq. 15; F_Gamma of DESIGN §4).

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
    from scipy.special import erf  # the reference path only (the kernel uses math.erf)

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
    position = np.array([px, py])
    position.setflags(write=False)
    centroid.setflags(write=False)
    force.setflags(write=False)
    return LocalCell(
        position=position,
        radius_m=float(r),
        mode=mode,
        workload=float(mass),
        area=float(area),
        centroid=centroid,
        neighbours=tuple(sorted(nbrs)),
        ignored=ignored,
        boundary_force=force,
        _raw=(tuple(segs), tuple(arcs), m),
    )
