"""The agent's control law as a pure function (paper eq. 11/12 and 14), and baselines.

``vlvc`` (this paper): u_i = k (c*_i - p_i), with c*_i the phi-weighted centroid of the
agent's (range-limited) VLVC computed from *local* data: the agent's position and the
neighbour positions it has.

Discrete time: one Euler step p + dt*u may leave the cell, because the centroid of a
star-shaped cell need not lie inside it (the paper argues in continuous time, where the
trajectory reaches the cell boundary and the boundary then turns towards the tangent).
We keep the direction of u and shorten the step to the cell's radial extent in that
direction. The cell is star-shaped w.r.t. p, so the whole segment [p, p + dt*u] stays in
the cell and hence in Q_delta: this is exactly the continuous trajectory stopped where it
meets the boundary, and the next step continues from there. No projection, no planner.

Baselines (paper Table I), with no step limiting, so that their failures show:

``lloyd``: Cortes et al. 2004 applied naively: centroid of the plain Voronoi cell ∩ Q
(no visibility, no contraction); centroids can lie in obstacles, paths cross walls.

``projected``: after Lu et al. / Breitenmoser et al.: the centroid of the visible
Voronoi cell projected to the closest point of Q_delta, approached in a straight line (no
path planner). An agent that ends up outside Q_delta computes its visibility from the
nearest point of Q_delta (it cannot see from inside a wall), but moves from where it is.

``exact`` (after Marier et al., :mod:`.exact`) and ``lu`` (after Lu et al., :mod:`.lu`)
need more than the neighbours' positions (their cells' bisector pieces, their
visibility polygons), so they have entry points of their own.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from viscover.geometry import (Cell, Density, Environment, OutsideFreeSpaceError, compute_cell,
                      compute_voronoi_cell, radial_extent)

__all__ = ["Command", "Controller", "control", "CONTROLLERS", "NEEDS_NEIGHBOR_DATA"]


class Controller(str, enum.Enum):
    """The control laws: this paper's, the baselines, and the two methods Table I
    compares with (``exact`` after Marier et al., ``lu`` after Lu et al.)."""

    VLVC = "vlvc"
    LLOYD = "lloyd"
    PROJECTED = "projected"
    EXACT = "exact"
    LU = "lu"


CONTROLLERS = tuple(c.value for c in Controller)
#: Controllers that need more than the neighbours' positions; their entry points.
NEEDS_NEIGHBOR_DATA = {"exact": "viscover.control.exact.exact_command",
                       "lu": "viscover.control.lu.lu_command"}


@dataclass(frozen=True, eq=False)
class Command:
    cell: Cell
    centroid: np.ndarray
    velocity: np.ndarray
    clipped: bool

    @property
    def error(self) -> float:
        """|c - p|: the convergence measure (c = the controller's target)."""
        return float(np.hypot(*(self.centroid - self.cell.position)))


def _nearest_free(env: Environment, q) -> np.ndarray:
    import shapely
    from shapely.ops import nearest_points

    pt = shapely.Point(float(q[0]), float(q[1]))
    if env.free.covers(pt):
        return np.asarray(q, dtype=float)
    near = nearest_points(env.free, pt)[0]
    return np.array([near.x, near.y])


def control(env: Environment, position, neighbors, *, density: Density, gain: float,
            dt: float, sensing_range: float | None = None, controller: str = "vlvc") -> Command:
    """Velocity command of one agent from its own position and known neighbours."""
    p = np.asarray(position, dtype=float)
    try:
        controller = Controller(controller)
    except ValueError:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}") from None
    if controller.value in NEEDS_NEIGHBOR_DATA:
        raise ValueError(f"controller {controller.value!r} needs its neighbours' data, not only "
                         f"their positions: use {NEEDS_NEIGHBOR_DATA[controller.value]}")
    if controller is Controller.LLOYD:
        cell = compute_voronoi_cell(env, p, neighbors, density=density,
                                    sensing_range=sensing_range)
        c = cell.centroid
        return Command(cell=cell, centroid=c, velocity=gain * (c - p), clipped=False)
    if controller is Controller.PROJECTED:
        try:
            cell = compute_cell(env, p, neighbors, density=density, sensing_range=sensing_range)
        except OutsideFreeSpaceError:
            cell = compute_cell(env, _nearest_free(env, p), neighbors, density=density,
                                sensing_range=sensing_range)
        target = _nearest_free(env, cell.centroid)
        return Command(cell=cell, centroid=target, velocity=gain * (target - p), clipped=False)
    cell = compute_cell(env, p, neighbors, density=density, sensing_range=sensing_range)
    c = cell.centroid
    step = gain * dt * (c - p)
    length = float(np.hypot(*step))
    clipped = False
    if length > 0:
        extent = radial_extent(cell, step, env.tol)
        if length > extent:
            step = step * (extent / length)
            clipped = True
    return Command(cell=cell, centroid=c, velocity=step / dt, clipped=clipped)
