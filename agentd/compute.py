"""One agent's cell and command as a job: the expensive, pure part of a tick.

The agent core asks for it with a :class:`bus.events.Compute` action and gets a
:class:`CellResult` back; the zenoh daemon runs it inline, the in-memory transport runs
a whole tick's jobs at once on a process pool (``control.pool``). A result carries only
what the core needs (velocity, centroid, mass, neighbours, support, outline), so it is
small to ship between processes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from viscover.control.law import control
from viscover.geometry import Density, OutsideFreeSpaceError

from .knowledge import DIRECTIONS, support_samples_from

__all__ = ["CellJob", "CellResult", "run_job", "outline", "cell_support"]


@dataclass(frozen=True)
class CellJob:
    """Compute the command of the agent at ``position`` that knows ``neighbors``.

    ``neighbors`` are ``(id, x, y)`` sorted by id; ``scan`` (map-free mode) is the
    sensor's view the agent builds its Q_delta from (``protocol.messages.Scan``)."""

    position: tuple[float, float]
    neighbors: tuple[tuple[int, float, float], ...]
    density: Density
    controller: str = "vlvc"
    scan: object | None = None


@dataclass(frozen=True)
class CellResult:
    """What the core needs of a computed cell. ``ok`` False: the agent is outside its
    Q_delta (it holds still); the other fields are then zero."""

    ok: bool
    velocity: tuple[float, float] = (0.0, 0.0)
    centroid: tuple[float, float] = (0.0, 0.0)
    mass: float = 0.0
    rho: float = 0.0
    neighbors: tuple[int, ...] = ()
    support: tuple[float, ...] = (0.0,) * DIRECTIONS
    outline: list = ()
    error: str = ""

    @property
    def step(self) -> float:
        """|u|: the speed the command asks for (the step is speed * dt)."""
        return math.hypot(*self.velocity)


def _sensed_env(problem, position, scan):
    from viscover.geometry.sensing import local_environment

    env = problem.env
    q = problem.scenario.arc_segments
    offset = env.delta / math.cos(math.pi / (4 * q))  # exact for segment buffers
    return local_environment(position, np.asarray(scan.vertices), np.asarray(scan.obstacle),
                             delta=env.delta, offset=offset, arc_segments=q,
                             sensor_range=scan.max_range)


def run_job(problem, job: CellJob) -> CellResult:
    """The command for ``job`` (pure: the same job gives the same result anywhere)."""
    scn = problem.scenario
    env = problem.env if job.scan is None else _sensed_env(problem, job.position, job.scan)
    ids = [k for k, _, _ in job.neighbors]
    nb = np.array([(x, y) for _, x, y in job.neighbors], dtype=float).reshape(-1, 2)
    try:
        cmd = control(env, np.asarray(job.position, float), nb, density=job.density,
                      gain=scn.gain, dt=scn.dt, sensing_range=scn.sensing_range,
                      controller=job.controller)
    except OutsideFreeSpaceError as exc:
        return CellResult(ok=False, error=str(exc))
    cell = cmd.cell
    return CellResult(
        ok=True, velocity=(float(cmd.velocity[0]), float(cmd.velocity[1])),
        centroid=(float(cmd.centroid[0]), float(cmd.centroid[1])), mass=float(cell.mass),
        rho=float(cell.rho), neighbors=tuple(ids[j] for j in cell.neighbor_index),
        support=tuple(float(v) for v in cell_support(cell)), outline=outline(cell))


def cell_support(cell) -> np.ndarray:
    """The cell's exact support samples (``agentd.knowledge``), relative to its agent."""
    pts = np.concatenate([cell.seg_a, cell.seg_b]) if len(cell.seg_a) else np.zeros((0, 2))
    arcs = list(zip(cell.arc_theta1, cell.arc_theta2))
    return support_samples_from(pts, arcs, float(cell.sensing_range or 0.0))


def outline(cell, max_points: int = 400) -> list[list[float]]:
    """The cell's boundary for viewers: the exact ring, or ring ∩ range disc sampled."""
    if cell.sensing_range is None or not len(cell.arc_theta1):
        ring = cell.ring
    else:
        pts = [cell.seg_a, cell.seg_b]
        r = cell.sensing_range
        for t1, t2 in zip(cell.arc_theta1, cell.arc_theta2):
            th = np.linspace(t1, t2, max(2, int(abs(t2 - t1) / 0.1) + 1))
            pts.append(np.stack([r * np.cos(th), r * np.sin(th)], 1))
        rel = np.concatenate([q for q in pts if len(q)])
        order = np.lexsort((np.hypot(rel[:, 0], rel[:, 1]), np.arctan2(rel[:, 1], rel[:, 0])))
        ring = rel[order] + cell.position
    if len(ring) > max_points:
        ring = ring[:: int(np.ceil(len(ring) / max_points))]
    return ring.tolist()
