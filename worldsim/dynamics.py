"""The world's physics as pure functions: single-integrator robots, dp/dt = u.

``integrate(positions, velocities, dt) -> new positions``; ``count_collisions`` names the
robots whose straight move left Q. worldsim's core and the in-process simulation both
call these, which is what makes their trajectories equal.
"""

from __future__ import annotations

import numpy as np

__all__ = ["integrate", "count_collisions"]


def integrate(positions, velocities, dt: float) -> np.ndarray:
    """One explicit Euler step, exact for piecewise-constant inputs."""
    p = np.asarray(positions, dtype=float)
    u = np.asarray(velocities, dtype=float)
    return p + dt * u


def count_collisions(region, before: np.ndarray, after: np.ndarray) -> list[int]:
    """Agents whose straight move left Q (crossed an obstacle or the boundary)."""
    import shapely

    moved = np.flatnonzero(np.any(before != after, axis=1))
    if not len(moved):
        return []
    segs = shapely.linestrings(np.stack([before[moved], after[moved]], axis=1))
    return [int(i) for i in moved[~shapely.covers(region, segs)]]
