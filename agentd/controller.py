"""The agent's control law as a pure function (paper eq. 11/12 and 14).

u_i = k (c*_i - p_i), with c*_i the phi-weighted centroid of the agent's (range-limited)
VLVC computed from *local* data: the agent's position and the neighbour positions it has.

Discrete time: one Euler step p + dt*u may leave the cell, because the centroid of a
star-shaped cell need not lie inside it (the paper argues in continuous time, where the
trajectory reaches the cell boundary and the boundary then turns towards the tangent).
We keep the direction of u and shorten the step to the cell's radial extent in that
direction. The cell is star-shaped w.r.t. p, so the whole segment [p, p + dt*u] stays in
the cell and hence in Q_delta: this is exactly the continuous trajectory stopped where it
meets the boundary, and the next step continues from there. No projection, no planner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geometry import Cell, Density, Environment, compute_cell, radial_extent

__all__ = ["Command", "control"]


@dataclass(frozen=True, eq=False)
class Command:
    cell: Cell
    centroid: np.ndarray
    velocity: np.ndarray
    clipped: bool

    @property
    def error(self) -> float:
        """|c - p|: the convergence measure."""
        return float(np.hypot(*(self.centroid - self.cell.position)))


def control(env: Environment, position, neighbors, *, density: Density, gain: float,
            dt: float, sensing_range: float | None = None) -> Command:
    """Velocity command of one agent from its own position and known neighbours."""
    p = np.asarray(position, dtype=float)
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
