"""The coverage objective H_vis (eq. 7) and its range-limited form H_vis,r (eq. 13).

H = sum_i int_{V*_i} |q - p_i|^2 phi dq + D^2 * int_{Q_delta minus the cells} phi dq.

The VLVCs have disjoint interiors (they lie in disjoint Voronoi cells), so the uncovered
mass is the mass of Q_delta minus the cells' masses; both are exact (see density.py).
For the range-limited objective pass D = r.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .cell import Cell
from .density import Density, region_moments
from .environment import Environment

__all__ = ["free_space_mass", "coverage_cost", "coverage_cost_of"]


def free_space_mass(env: Environment, density: Density) -> float:
    """int over Q_delta of phi (all components, holes subtracted)."""
    if env.n_edges == 0:
        return 0.0
    minx, miny, maxx, maxy = env.region.bounds
    origin = np.array([(minx + maxx) / 2, (miny + maxy) / 2])
    return region_moments(density, origin, env.edge_a - origin, env.edge_b - origin).mass


def coverage_cost(cells: Sequence[Cell], *, penalty: float, total_mass: float) -> float:
    """H_vis given every agent's cell, the penalty D and the mass of Q_delta."""
    return coverage_cost_of([c.mass for c in cells], [c.polar_moment for c in cells],
                            penalty=penalty, total_mass=total_mass)


def coverage_cost_of(masses, polar_moments, *, penalty: float, total_mass: float) -> float:
    """H_vis from the cells' masses and polar moments (sequences of floats, summed in
    order: the same floats whether they come from cells or from arrays' ``tolist()``)."""
    covered = sum(masses)
    return float(sum(polar_moments) + penalty ** 2 * max(total_mass - covered, 0.0))
