"""The world's transition function: single-integrator robots, dp/dt = u.

Pure: ``integrate(positions, velocities, dt) -> new positions``. worldsim's daemon and
the in-process simulation both call this, which is what makes their trajectories equal.
"""

from __future__ import annotations

import numpy as np

__all__ = ["integrate"]


def integrate(positions, velocities, dt: float) -> np.ndarray:
    """One explicit Euler step, exact for piecewise-constant inputs."""
    p = np.asarray(positions, dtype=float)
    u = np.asarray(velocities, dtype=float)
    return p + dt * u
