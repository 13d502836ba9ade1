"""Values derived from a scenario: one agent's vehicle parameters, the obstacle arrays, the
density's mass over the region that counts and the target ratio c (docs/design.md §4)."""

from __future__ import annotations

import math

import numpy as np

from agent.params import VehicleParams
from bus.declare import num, show
from world.errors import ScenarioError
from world.truth.scenario.model import PER_AGENT_KEYS


def vehicle_params(s: Scenario, i: int) -> VehicleParams:
    """Agent ``i``'s :class:`VehicleParams`: its entry of every per-agent swarm list (E_i, r_i,
    v_max, u_max; ``PER_AGENT_KEYS`` are the vehicle's fields, tests/world/test_scenario.py)."""
    if not (0 <= i < s.swarm.n):
        raise IndexError(f"i: expected an agent index in [0, {s.swarm.n - 1}], found {i}")
    return VehicleParams(**{name: float(s.per_agent(name)[i]) for name in PER_AGENT_KEYS})


def obstacle_arrays(s: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle centres (M, 2) in m and radii (M,) in m."""
    oc = np.asarray([o.center_m for o in s.obstacles], dtype=np.float64).reshape(-1, 2)
    return oc, np.asarray([o.radius_m for o in s.obstacles], dtype=np.float64)


def density_of(s: Scenario):
    """The scenario's density phi (Sec. 5), an ``agent.coverage.GaussianMixture``."""
    from agent.coverage import GaussianMixture

    d = s.density
    return GaussianMixture(np.asarray(d.centers_m, dtype=float), alpha=d.alpha, floor=d.floor,
                           weights=np.asarray(d.weights, dtype=float))


def _disk_mass(s: Scenario, center, radius: float, n: int = 96) -> float:
    """Integral of phi over a disk (polar Gauss-Legendre, n x 2n nodes; phi is smooth,
    so this is exact to ~1e-12 relative for the paper's radii)."""
    xr, wr = np.polynomial.legendre.leggauss(n)
    r = 0.5 * radius * (xr + 1.0)
    wr = 0.5 * radius * wr
    th = np.linspace(0.0, 2.0 * np.pi, 2 * n, endpoint=False)  # periodic: trapezoid is spectral
    x = center[0] + r[:, None] * np.cos(th)[None, :]
    y = center[1] + r[:, None] * np.sin(th)[None, :]
    d = s.density
    phi = np.full(x.shape, d.floor)
    for (cx, cy), w in zip(d.centers_m, d.weights):
        phi += w * np.exp(-d.alpha * ((x - cx) ** 2 + (y - cy) ** 2))
    return float(np.sum(phi * (r * wr)[:, None]) * (2.0 * np.pi / th.size))


def density_mass_m2(s: Scenario) -> float:
    """Total workload integral(phi) over the region that counts (m^2, phi-weighted):
    all of Q in closed form (erf; the paper's phi gives 8,442,476.53 m^2), minus the
    obstacle disks when ``partition.obstacles_in_workload`` is false (then the disks
    must lie inside Q and not overlap each other)."""
    x0, y0, x1, y1 = s.domain.bounds_m
    total = density_of(s).total_mass((x0, y0, x1, y1))
    if not s.partition.obstacles_in_workload:
        for i, o in enumerate(s.obstacles):
            (cx, cy), r = o.center_m, o.radius_m
            if not (x0 <= cx - r and cx + r <= x1 and y0 <= cy - r and cy + r <= y1):
                raise ScenarioError(
                    f"obstacles[{i}]: expected a disk inside the domain when partition.obstacles_in_workload "
                    f"= false, found centre {show(list(o.center_m))} radius {num(r)}", key=f"obstacles[{i}]")
            for j in range(i):
                q = s.obstacles[j]
                if math.dist(o.center_m, q.center_m) < r + q.radius_m:
                    raise ScenarioError(
                        f"obstacles[{i}]: expected disjoint obstacles when partition.obstacles_in_workload "
                        f"= false, found an overlap with obstacles[{j}]", key=f"obstacles[{i}]")
            total -= _disk_mass(s, o.center_m, r)
    return total


def target_ratio(s: Scenario) -> float:
    """The target ratio c of J = sum T^2/E - 2 c sum T (docs/design.md §4), in workload
    units: ``partition.target_ratio`` if a number, else ("auto")
    density_mass_m2(s) / (sum E_i * agent.workload_unit_m2). With the paper's values
    this is R* = 908 (Fig. 3a)."""
    if s.partition.target_ratio != "auto":
        return float(s.partition.target_ratio)
    return density_mass_m2(s) / (float(np.sum(s.swarm.capability)) * s.agent.workload_unit_m2)
