"""Density, modified Voronoi partition, exact workloads and the boundary forces of the cost
gradient (Sec. 2.3, 3.1; Eq. 12-16, 30-37; docs/design.md §4).

:class:`GaussianMixture` is the density phi; :func:`local_cell` one agent's cell from its own and
its neighbours' positions (what a distributed AUV knows; validated here, once); :func:`partition`
all agents' cells. Both go through the numba kernel agent/_coverage_kernel.py (Green's theorem on
the cell's boundary pieces, the Gaussian terms in closed form), compiled once per checkout
(:func:`load_kernel`) and tested against tests/agent/reference_coverage.py.

Partition, ``mode="sensing"``: Omega_i = Q ∩ C_i ∩ ⋂_j (H_ij ∪ C_j^c) (Eq. 12-14); ``mode="full"``:
the plain Voronoi partition of the rectangle Q; obstacle discs may be removed from every cell
(``obstacles=``: static arcs, no gradient term). Boundary forces (``LocalCell.boundary_force``, by
owner; agent/consensus.py reads them): the F_Gamma of grad_{p_i} J = sum 2 (R_i - R_o) F_Gamma over
the pieces moving with p_i, on a bisector and on an own arc as docs/design.md §4 defines them.

Units: m and m^2 (phi dimensionless). Coincident agents (closer than ``COINCIDENT_M``):
:func:`partition` raises :class:`~agent.errors.CoverageError`, :func:`local_cell` ignores the
neighbour (``LocalCell.ignored``). An empty cell (an obstacle covering the agent): workload 0, the
centroid the agent's position.
"""

from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import numpy as np

from agent.errors import CoverageError

__all__ = ["COINCIDENT_M", "MODES", "STATIC", "UNCOVERED", "BoundaryPiece", "GaussianMixture", "LocalCell",
           "Partition", "load_kernel", "local_cell", "partition"]

MODES = ("sensing", "full")
COINCIDENT_M = 1e-9
"""Two agents closer than this (m) are coincident (see module docstring)."""

# Owner codes of the other side of a boundary piece (>= 0: neighbour index).
UNCOVERED = -1
STATIC = -2


def _fail(arg: str, expected: str, found) -> CoverageError:
    return CoverageError(f"{arg}: expected {expected}, found {found}")


# --- density ----------------------------------------------------------------------------


class GaussianMixture:
    """Density phi(q) = sum_k w_k exp(-alpha ||q - c_k||^2) + floor (Sec. 5), dimensionless.

    ``centers`` (K, 2) in m, ``alpha`` in 1/m^2, ``floor`` >= 0, ``weights`` (K,) >= 0
    (default all 1). Immutable; ``__call__`` is vectorised over (..., 2) arrays.
    """

    __slots__ = ("centers", "alpha", "floor", "weights", "_kparams")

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
        # the kernel's view (agent/_coverage_kernel.py: cell): K, sqrt(alpha), floor, alpha,
        # piece length, sqrt(pi / alpha) / 2, 1 / (2 alpha), sqrt(alpha) c_x, sqrt(alpha) c_y,
        # w, c_x, c_y (a private writable copy: numba types read-only arrays apart)
        kparams = np.concatenate(([len(c), sa, float(floor), float(alpha), min(1e4, 2.0 / sa),
                                   0.5 * math.sqrt(math.pi / alpha), 0.5 / float(alpha)],
                                  sa * c[:, 0], sa * c[:, 1], w, c[:, 0], c[:, 1]))
        for name, value in (("centers", c), ("alpha", float(alpha)), ("floor", float(floor)), ("weights", w),
                            ("_kparams", kparams)):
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
        sa = math.sqrt(self.alpha)
        cx, cy = self.centers[:, 0], self.centers[:, 1]
        ix = erf(sa * (xmax - cx)) - erf(sa * (xmin - cx))
        iy = erf(sa * (ymax - cy)) - erf(sa * (ymin - cy))
        gauss = float(self.weights @ (ix * iy)) * math.pi / (4.0 * self.alpha)
        return gauss + self.floor * (xmax - xmin) * (ymax - ymin)

    def __repr__(self) -> str:
        return (f"GaussianMixture(centers={self.centers.tolist()}, alpha={self.alpha}, floor={self.floor}, "
                f"weights={self.weights.tolist()})")

    def __eq__(self, other) -> bool:
        if not isinstance(other, GaussianMixture):
            return NotImplemented
        return (self.alpha == other.alpha and self.floor == other.floor
                and np.array_equal(self.centers, other.centers) and np.array_equal(self.weights, other.weights))

    __hash__ = None  # type: ignore[assignment]


# --- results ----------------------------------------------------------------------------


class BoundaryPiece(NamedTuple):
    """One piece of dOmega_i, counter-clockwise: a "segment" ``start`` -> ``end`` or an "arc" of the
    circle ``center``, ``radius`` from ``theta0`` to ``theta1`` (rad, increasing). ``owner`` of the
    other side: a neighbour index, ``UNCOVERED`` or ``STATIC`` (no gradient term); ``moving``: it
    moves with p_i (bisector or own arc)."""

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
    """Agent i's cell Omega_i (Eq. 14-16): ``workload`` T_i (m^2, Eq. 15), ``area`` (m^2), the
    phi-weighted ``centroid`` (m; the own position at workload 0), ``neighbour_positions`` (M, 2)
    it was computed from, ``neighbours`` their indices sharing a moving piece, ``ignored`` the
    coincident ones, ``boundary_force`` (M + 1, 2) m: row j the F_Gamma of the moving pieces
    neighbour j owns the other side of, row M of the own arcs bordering uncovered space."""

    position: np.ndarray
    radius_m: float
    mode: str
    workload: float
    area: float
    centroid: np.ndarray
    neighbours: tuple
    ignored: tuple
    boundary_force: np.ndarray
    neighbour_positions: np.ndarray
    _out: np.ndarray = field(repr=False)  # the kernel's output vector (pieces are read from it)

    @property
    def pieces(self) -> tuple:
        """The boundary as a tuple of :class:`BoundaryPiece` (for plots and tests)."""
        v = self._out.tolist()
        m = len(self.boundary_force) - 1
        ns, na = int(v[7]), int(v[8])
        o = 11 + 2 * (m + 1)

        def owner(slot):
            return slot if slot < m else (UNCOVERED if slot == m else STATIC)

        out = []
        for k in range(o, o + 5 * ns, 5):
            x0, y0, x1, y1, slot = v[k : k + 4] + [int(v[k + 4])]
            out.append(BoundaryPiece("segment", (x0, y0), (x1, y1), None, None, None, None, owner(slot), slot < m))
        for k in range(o + 5 * ns, o + 5 * ns + 6 * na, 6):
            cx, cy, rho, t0, t1, slot = v[k : k + 5] + [int(v[k + 5])]
            out.append(BoundaryPiece("arc", (cx + rho * math.cos(t0), cy + rho * math.sin(t0)),
                                     (cx + rho * math.cos(t1), cy + rho * math.sin(t1)), (cx, cy), rho, t0, t1,
                                     owner(slot), slot <= m))
        return tuple(out)

    def polylines(self, points_per_rad: float = 40.0) -> list:
        """The boundary as polylines, one (M, 2) array (m) per piece: a segment's two ends, an
        arc sampled with ``points_per_rad`` points per radian (at least 8): for figures and
        the viewer (world/tools/plots.py, world/tools/viewer/scene.py)."""
        out = []
        for pc in self.pieces:
            if pc.kind == "segment":
                out.append(np.array([pc.start, pc.end]))
            else:
                th = np.linspace(pc.theta0, pc.theta1, max(8, int(abs(pc.theta1 - pc.theta0) * points_per_rad)))
                cx, cy = pc.center
                out.append(np.column_stack([cx + pc.radius * np.cos(th), cy + pc.radius * np.sin(th)]))
        return out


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


# --- validation -------------------------------------------------------------------------


def _check_domain(domain):
    try:
        d = tuple(map(float, domain))
    except (TypeError, ValueError):
        raise _fail("domain", "(xmin, ymin, xmax, ymax)", repr(domain)) from None
    if len(d) != 4:
        raise _fail("domain", "(xmin, ymin, xmax, ymax)", repr(domain))
    if not all(math.isfinite(v) for v in d):
        raise _fail("domain", "finite values", d)
    if not (d[0] < d[2] and d[1] < d[3]):
        raise _fail("domain", "xmin < xmax and ymin < ymax", d)
    return d


def _check_setting(mode, density, domain):
    """The checks every cell function starts with: ``mode``, ``density``, then ``domain`` (returned)."""
    if mode not in MODES:
        raise _fail("mode", "one of 'sensing', 'full'", repr(mode))
    if not isinstance(density, GaussianMixture):
        raise _fail("density", "a GaussianMixture", type(density).__name__)
    return _check_domain(domain)


def _array(arg, value):
    """``value`` as a new float64 array (C order, writable: the kernel's argument type)."""
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _fail(arg, "numbers", repr(value)) from None


def _check_points(arg, value, n=None, empty_ok=False, values=True):
    """(N, 2) float64 array; ``values``: finite (``local_cell`` leaves that to the kernel)."""
    a = _array(arg, value)
    if empty_ok and a.size == 0:
        a = a.reshape(0, 2)
    if a.ndim != 2 or a.shape[1] != 2 or (n is not None and len(a) != n):
        raise _fail(arg, "shape (N, 2)" if n is None else f"shape ({n}, 2)", f"shape {a.shape}")
    if values and not np.isfinite(a).all():
        raise _fail(arg, "finite values", a.tolist())
    return a


def _check_radii(arg, value, n, values=True):
    """(n,) float64 array; ``values``: finite and > 0 (``local_cell`` leaves that to the kernel)."""
    a = _array(arg, value)
    if a.shape != (n,):
        raise _fail(arg, f"shape ({n},)", f"shape {a.shape}")
    if values and not ((a > 0.0) & (a < math.inf)).all():
        raise _fail(arg, "finite values" if not np.isfinite(a).all() else "radii > 0 m", a.tolist())
    return a


def _check_inside(arg, pts, dom):
    bad = (pts[:, 0] < dom[0]) | (pts[:, 0] > dom[2]) | (pts[:, 1] < dom[1]) | (pts[:, 1] > dom[3])
    if bad.any():
        k = int(np.argmax(bad))
        raise _fail(arg, f"points inside the domain {dom}", f"{pts[k].tolist()} at index {k}")


def _check_obstacles(obstacles):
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
    return np.array(out, dtype=np.float64) if out else np.zeros((0, 3))


def _check_coincident(pos):
    n = len(pos)
    if n < 2:
        return
    d2 = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1)
    d2[np.diag_indices(n)] = np.inf
    k = int(np.argmin(d2))
    i, j = divmod(k, n)
    if d2[i, j] < COINCIDENT_M**2:
        raise _fail("positions", f"distinct agents (pairwise distance >= {COINCIDENT_M} m)",
                    f"agents {min(i, j)} and {max(i, j)} at distance {math.sqrt(d2[i, j]):.3g} m")


# --- public API -------------------------------------------------------------------------


def local_cell(p_i, r_i: float, neighbour_positions, neighbour_radii, density: GaussianMixture, domain,
               mode: str = "sensing", *, obstacles: Sequence = ()) -> LocalCell:
    """Agent i's cell from local knowledge: ``p_i`` (2,) m, ``r_i`` sensing radius m (validated
    in ``full`` mode too), ``neighbour_positions`` (M, 2) m and ``neighbour_radii`` (M,) m of the
    neighbours i knows (any superset of the relevant ones), ``density`` phi, ``domain`` (xmin,
    ymin, xmax, ymax) m, ``mode``, ``obstacles`` ((x, y), radius) discs excluded from the cell.
    Arrays or plain floats and lists alike."""
    dom = _check_setting(mode, density, domain)
    try:
        px, py = map(float, p_i)
    except (TypeError, ValueError):
        raise _fail("p_i", "shape (2,)", f"shape {_array('p_i', p_i).shape}") from None
    if not (math.isfinite(px) and math.isfinite(py)):
        raise _fail("p_i", "finite values", [px, py])
    if not (dom[0] <= px <= dom[2] and dom[1] <= py <= dom[3]):
        _check_inside("p_i", np.array([[px, py]]), dom)
    try:
        r = float(r_i)
    except (TypeError, ValueError):
        raise _fail("r_i", "a number > 0 (m)", repr(r_i)) from None
    if not (math.isfinite(r) and r > 0):
        raise _fail("r_i", "a finite number > 0 (m)", r_i)
    # shapes here, values in the kernel's first pass over the neighbours (_cell reports them)
    pn = _check_points("neighbour_positions", neighbour_positions, empty_ok=True, values=False)
    rn = _check_radii("neighbour_radii", neighbour_radii, len(pn), values=False)
    return _cell(px, py, r, pn, rn, density, dom, mode, _check_obstacles(obstacles))


def partition(positions, radii, density: GaussianMixture, domain, mode: str = "sensing", *,
              obstacles: Sequence = ()) -> Partition:
    """The partition of all agents (Eq. 12-15): ``positions`` (N, 2) m inside ``domain``, ``radii``
    (N,) m, the rest as for :func:`local_cell`; coincident agents raise :class:`CoverageError`."""
    pos, rad, dom, obs = _check_all(positions, radii, density, domain, mode, obstacles)
    n = len(pos)
    cells, others_all, nbrs = [], [], []
    for i in range(n):
        others = np.delete(np.arange(n), i)
        cell = _cell(float(pos[i, 0]), float(pos[i, 1]), float(rad[i]), pos[others], rad[others], density, dom,
                     mode, obs)
        cells.append(cell)
        others_all.append(tuple(int(k) for k in others))
        nbrs.append(tuple(int(others[k]) for k in cell.neighbours))
    workloads = np.array([c.workload for c in cells])
    areas = np.array([c.area for c in cells])
    centroids = np.array([c.centroid for c in cells]).reshape(n, 2)
    for a in (workloads, areas, centroids):
        a.setflags(write=False)
    return Partition(mode, workloads, areas, centroids, tuple(nbrs), tuple(cells), tuple(others_all))


def _check_all(positions, radii, density, domain, mode, obstacles):
    dom = _check_setting(mode, density, domain)
    pos = _check_points("positions", positions)
    if len(pos) == 0:
        raise _fail("positions", "at least one agent", "shape (0, 2)")
    rad = _check_radii("radii", radii, len(pos))
    _check_inside("positions", pos, dom)
    _check_coincident(pos)
    return pos, rad, dom, _check_obstacles(obstacles)


# --- the kernel -------------------------------------------------------------------------

_kernel_fn = None


def load_kernel():
    """The compiled kernel, loaded from numba's cache or compiled into it by one call on a lone
    agent's cell, under a file lock: of processes starting together one compiles, the others load.
    Every controller loads it when it is built, so that no control step compiles or loads it
    (other users load it with their first cell)."""
    global _kernel_fn
    if _kernel_fn is None:
        from agent import _coverage_kernel

        cell = _coverage_kernel.cell
        with _compile_lock(os.path.dirname(_coverage_kernel.__file__)):
            cell(False, 0.5, 0.5, 1.0, (0.0, 0.0, 1.0, 1.0), np.zeros((0, 2)), np.zeros(0),
                 np.zeros((0, 3)), GaussianMixture([(0.5, 0.5)])._kparams)
        _kernel_fn = cell
    return _kernel_fn


@contextlib.contextmanager
def _compile_lock(directory):
    """Exclusive flock on __pycache__/_coverage_kernel.lock next to the kernel (no lock where
    that is not possible: the compile is still safe, numba writes its cache atomically)."""
    path = os.path.join(directory, "__pycache__", "_coverage_kernel.lock")
    fd = None
    try:
        import fcntl

        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        fcntl.flock(fd, fcntl.LOCK_EX)
    except (ImportError, OSError):
        if fd is not None:
            os.close(fd)
        fd = None
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)  # releases the lock


def _cell(px, py, r, pn, rn, density, dom, mode, obs) -> LocalCell:
    """The one cell function behind ``local_cell`` and ``partition`` (validated input; ``pn``, ``rn``,
    ``obs`` float64 arrays in C order). Position, centroid and force are read-only views of the
    kernel's output vector (its layout: agent/_coverage_kernel.py, ``HEADER`` and ``cell``)."""
    out = (_kernel_fn or load_kernel())(mode == "full", px, py, r, dom, pn, rn, obs, density._kparams)
    if out[0] != 0.0:  # an invalid neighbour (only local_cell's input can have one): name it
        _check_points("neighbour_positions", pn)
        _check_radii("neighbour_radii", rn, len(pn))
        raise _fail("neighbour_positions", "finite values", pn.tolist())  # not reached
    out.setflags(write=False)
    pn.setflags(write=False)
    m = len(pn)
    _, mass, area, _, _, _, _, ns, na, ni, nn = out[:11].tolist()
    idx = list(map(int, out[11 + 2 * (m + 1) + 5 * int(ns) + 6 * int(na) :].tolist()))
    ni = int(ni)
    return LocalCell(out[5:7], r, mode, mass, area, out[3:5], tuple(idx[ni:]), tuple(idx[:ni]),
                     out[11 : 13 + 2 * m].reshape(m + 1, 2), pn, out)
