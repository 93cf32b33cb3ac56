"""One agent's cell and command as a job: the expensive, pure part of a tick.

The agent core asks for it with a :class:`bus.events.Compute` action and gets a
:class:`CellResult` back; the zenoh daemon runs it inline, the in-memory transport runs
a whole tick's jobs at once on a process pool (``control.pool``). A result carries only
what the core needs (velocity, centroid, mass, neighbours, support, outline), so it is
small to ship between processes.

The ``exact`` and ``lu`` controllers need a second exchange per tick, so their tick has
two jobs: the :class:`CellJob` (phase 1) returns, besides the cell, what the agent must
send and the region whose support function certifies what it must know; the
:class:`FrontierJob` (phase 2) turns what it received into the command.

* ``exact`` (after Marier et al.): the gradient's (9c) terms come from the neighbours'
  cell boundaries on their shared bisectors, and every such piece lies on a Voronoi edge
  of the two agents. So the agent certifies its knowledge against its plain Voronoi
  polygon (clipped to the range disc): then it knows every agent that can send it a
  piece, and it sends each of its Voronoi neighbours its pieces (possibly none).
* ``lu`` (after Lu et al.): an agent j can claim a point of i's view only if it is
  closer to that point, i.e. only if it lies in the influence region of i's view; so i
  certifies against its view (clipped to the range disc) and exchanges views with every
  agent it knows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from viscover.control.law import control
from viscover.geometry import Density, OutsideFreeSpaceError

from .knowledge import DIRECTIONS, support_samples_from

__all__ = ["CellJob", "CellResult", "FrontierJob", "Phase1", "run_job", "outline", "cell_support"]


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
class Phase1:
    """What phase 1 of ``exact`` or ``lu`` hands to phase 2 and to the exchange."""

    cell: object                                   # the agent's VLVC (geometry.Cell)
    neighbor_ids: tuple[int, ...]                  # the neighbours the cell was computed with
    neighbor_positions: np.ndarray                 # (n, 2), same order
    pieces: dict                                   # exact: id -> BisectorPieces to send
    voronoi_neighbors: tuple[int, ...] = ()        # exact: whom to send to and wait for
    view: object = None                            # lu: this agent's control.lu.AgentView


@dataclass(frozen=True)
class FrontierJob:
    """Phase 2 of ``exact`` or ``lu``: the command from phase 1 and what arrived."""

    controller: str
    phase1: Phase1
    received: tuple                                # exact: BisectorPieces; lu: AgentView
    density: Density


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
    phase1: Phase1 | None = None   # exact, lu: what the second exchange needs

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


def run_job(problem, job) -> CellResult:
    """The command for ``job`` (pure: the same job gives the same result anywhere)."""
    if isinstance(job, FrontierJob):
        return _phase2(problem, job)
    if job.controller in ("exact", "lu"):
        return _phase1(problem, job)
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


# -- exact and lu: two phases -------------------------------------------------------------
def _clipped_support(points: np.ndarray, r: float | None) -> tuple[np.ndarray, float]:
    """Support samples and reach of a polygon (relative points) clipped to the range disc
    (the support of an intersection is at most the smaller of the two)."""
    h = support_samples_from(points)
    rho = float(np.hypot(points[:, 0], points[:, 1]).max(initial=0.0)) if len(points) else 0.0
    if r is not None:
        h = np.minimum(h, r)
        rho = min(rho, float(r))
    return h, rho


def _phase1(problem, job: CellJob) -> CellResult:
    from viscover.geometry import compute_cell
    from viscover.geometry.gradient import bisector_pieces
    from viscover.geometry.local import coincident_radius, voronoi_polygon

    scn = problem.scenario
    env = problem.env
    r = scn.sensing_range
    p = np.asarray(job.position, float)
    ids = [k for k, _, _ in job.neighbors]
    nb = np.array([(x, y) for _, x, y in job.neighbors], dtype=float).reshape(-1, 2)
    try:
        cell = compute_cell(env, p, nb, density=job.density, sensing_range=r)
    except OutsideFreeSpaceError as exc:
        return CellResult(ok=False, error=str(exc))
    if job.controller == "exact":
        poly, labs, _ = voronoi_polygon(p, nb - p, env.free.bounds)
        pts = np.asarray(poly, float).reshape(-1, 2)
        support, rho = _clipped_support(pts, r)
        # the wait set must be the same relation seen from both ends, so it is not read
        # off one Voronoi computation's labels alone: near-coincident agents (exact's
        # projection can put two within 1e-15 of one vertex of Q_delta) split an edge in
        # one agent's arithmetic and not in the other's.  An agent is a Voronoi neighbour
        # when some vertex of our polygon is equidistant to it within a tolerance far
        # above rounding and far below any real geometry; that test gives the same answer
        # from both ends except within the tolerance band itself.
        tol = 1e-9 * max(1.0, float(np.hypot(*(np.ptp(pts, axis=0)))))
        if len(nb) and len(pts):
            rel = nb - p
            gap = (np.hypot(*(pts[:, None, :] - rel[None, :, :]).transpose(2, 0, 1))
                   - np.hypot(*pts.T)[:, None]).min(axis=0)
            touching = set(np.flatnonzero(gap <= tol).tolist())
        else:
            touching = set()
        lengths = np.hypot(*(np.roll(pts, -1, axis=0) - pts).T)
        touching |= {k for k, ln in zip(labs, lengths) if k >= 0 and ln > 0.0}
        # a Voronoi edge carries pieces only where it is within r of both agents
        same = coincident_radius(env.free.bounds)  # one on us has no bisector with us
        vn = sorted(ids[k] for k in touching if same < np.hypot(*(nb[k] - p)) and
                    (r is None or np.hypot(*(nb[k] - p)) <= 2.0 * r))
        pieces = {ids[k]: msg for k, msg in bisector_pieces(cell).items()}
        extra = Phase1(cell, tuple(ids), nb, pieces, tuple(vn))
    else:
        from viscover.control.lu import agent_view

        view = agent_view(env, p, sensing_range=r)
        rel = np.asarray(view.polygon, float).reshape(-1, 2) - p
        support, rho = _clipped_support(rel, r)
        extra = Phase1(cell, tuple(ids), nb, {}, view=view)
    return CellResult(
        ok=True, centroid=tuple(float(v) for v in cell.centroid), mass=float(cell.mass),
        rho=rho, neighbors=tuple(ids[j] for j in cell.neighbor_index),
        support=tuple(float(v) for v in support), outline=outline(cell), phase1=extra)


def _phase2(problem, job: FrontierJob) -> CellResult:
    scn = problem.scenario
    ph = job.phase1
    if job.controller == "exact":
        from viscover.control.exact import exact_command

        cmd = exact_command(problem.env, ph.cell, ph.neighbor_positions, list(job.received),
                            density=job.density, penalty=problem.penalty, gain=scn.gain,
                            dt=scn.dt)
    else:
        from viscover.control.lu import lu_command

        cmd = lu_command(problem.env, ph.cell, ph.view, list(job.received),
                         density=job.density, gain=scn.gain, dt=scn.dt)
    cell = ph.cell
    return CellResult(
        ok=True, velocity=(float(cmd.velocity[0]), float(cmd.velocity[1])),
        centroid=(float(cmd.centroid[0]), float(cmd.centroid[1])), mass=float(cell.mass),
        rho=float(cell.rho), neighbors=tuple(ph.neighbor_ids[j] for j in cell.neighbor_index),
        support=tuple(float(v) for v in cell_support(cell)), outline=outline(cell))
