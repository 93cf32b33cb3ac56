"""In-process simulation: every agent's controller and the integrator in one loop.

This is the reference the distributed runtime must reproduce to 1e-9. Each agent's cell
is computed with the same function agentd calls; here it is simply given all the other
positions (the cell function prunes those that cannot matter, farther than 2*rho).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from viscover.control.law import Command, control
from viscover.control.pool import Pending
from viscover.geometry import OutsideFreeSpaceError
from viscover.geometry.objective import coverage_cost_of, free_space_mass
from viscover.control.problem import Problem

from .dynamics import count_collisions, integrate

__all__ = ["SimResult", "step_all", "simulate", "count_collisions"]


@dataclass
class SimResult:
    """Per-step records; index 0 is the start."""

    positions: list[np.ndarray] = field(default_factory=list)   # (N, 2) per step
    centroids: list[np.ndarray] = field(default_factory=list)   # (N, 2) per step
    masses: list[np.ndarray] = field(default_factory=list)      # (N,) per step
    H_vis: list[float] = field(default_factory=list)
    errors: list[float] = field(default_factory=list)           # max |c - p| per step
    violations: int = 0
    violation_log: list[tuple[int, int, float]] = field(default_factory=list)
    collisions: int = 0
    collision_log: list[tuple[int, int]] = field(default_factory=list)
    converged: bool = False
    steps: int = 0
    projections: int = 0       # steps projected back into Q_delta (controller "exact")
    final_commands: list[Command] = field(default_factory=list)
    # robots (control.robot.RobotModel); positions are the body centres (axle centres)
    headings: list[np.ndarray] = field(default_factory=list)    # (N,) per step, unicycles
    controlled: list[np.ndarray] = field(default_factory=list)  # (N, 2) the agents' points
    min_separation: list[float] = field(default_factory=list)   # per step
    contacts: int = 0          # robot-pair steps closer than 2R
    barrier_acts: int = 0      # robot-steps whose command the barrier changed

    def to_json(self) -> dict:
        return {
            "positions": [p.tolist() for p in self.positions],
            "centroids": [c.tolist() for c in self.centroids],
            "masses": [m.tolist() for m in self.masses],
            "H_vis": self.H_vis,
            "max_error": self.errors,
            "converged": self.converged,
            "steps": self.steps,
            "violations": self.violations,
            "violation_log": [list(v) for v in self.violation_log],
            "collisions": self.collisions,
            "projections": self.projections,
            "min_separation": self.min_separation,
            "contacts": self.contacts,
            "barrier_acts": self.barrier_acts,
            **({"headings": [h.tolist() for h in self.headings]} if self.headings else {}),
        }


@dataclass(frozen=True)
class _Step:
    """One step's commands as arrays: what the simulation reads of them at every step
    (the cells' positions, masses and polar moments, the centroids and velocities; the
    same floats as the commands'). ``valid[i]`` is False for an agent outside Q_delta
    (it holds). ``commands`` holds the commands themselves where they were computed in
    full (in this process, or the pool's last step); pool workers send only the arrays,
    because the cells' rings and segments cost ~950 KB of pickles a step at 1,024
    agents, unpickled serially by the parent."""

    valid: np.ndarray
    position: np.ndarray
    mass: np.ndarray
    polar: np.ndarray
    centroid: np.ndarray
    velocity: np.ndarray
    commands: list | None = None

    @property
    def errors(self) -> np.ndarray:
        """|c - p| of each valid agent (``Command.error``, elementwise: the same floats)."""
        d = self.centroid[self.valid] - self.position[self.valid]
        return np.hypot(d[:, 0], d[:, 1])


def _packed(cmds) -> np.ndarray:
    """(n, 9) rows: valid, cell position, mass, polar moment, centroid, velocity."""
    out = np.zeros((len(cmds), 9))
    for k, c in enumerate(cmds):
        if c is not None:
            out[k, 0] = 1.0
            out[k, 1:3] = c.cell.position
            out[k, 3] = c.cell.mass
            out[k, 4] = c.cell.polar_moment
            out[k, 5:7] = c.centroid
            out[k, 7:9] = c.velocity
    return out


def _step_of(packed: np.ndarray, commands=None) -> _Step:
    return _Step(valid=packed[:, 0] > 0, position=packed[:, 1:3], mass=packed[:, 3],
                 polar=packed[:, 4], centroid=packed[:, 5:7], velocity=packed[:, 7:9],
                 commands=commands)


def _step_of_commands(cmds: list) -> _Step:
    return _step_of(_packed(cmds), cmds)


def _slim_commands_of(problem: Problem, task) -> np.ndarray:
    """:func:`_commands_of`, packed for the trip back (a pool task): one float array per
    slice (:func:`_packed`). One array pickles in microseconds; 1,024 small objects of
    three arrays each cost ~18 ms of CPU a step to pickle and unpickle, half of it in
    the parent."""
    return _packed(_commands_of(problem, task))


def _commands_of(problem: Problem, task) -> list:
    """The commands of a slice of agents (a pool task: module level, so it pickles)."""
    positions, lo, hi, hold_outside, controller = task
    scn = problem.scenario
    out = []
    for i in range(lo, hi):
        others = np.delete(positions, i, axis=0)
        try:
            out.append(control(problem.env, positions[i], others, density=problem.density,
                               gain=scn.gain, dt=scn.dt, sensing_range=scn.sensing_range,
                               controller=controller))
        except OutsideFreeSpaceError:
            if not hold_outside:
                raise
            out.append(None)
    return out


def step_all(problem: Problem, positions: np.ndarray, *, hold_outside: bool = False,
             controller: str = "vlvc", pool=None, slim: bool = False):
    """Every agent's command at the given configuration (central computation).

    With ``hold_outside`` an agent outside Q_delta (a Theorem 1 violation, which the
    simulation reports) gets ``None`` instead of raising: it holds still. With ``pool``
    (a ``control.pool.WorkerPool`` over this problem) the agents are split into slices
    computed on its workers; the commands are the same bit for bit (``exact`` and
    ``lu``, which couple the agents' cells, run here either way). ``slim``: the result
    is a ``_Step`` of arrays (what a step of the simulation reads); the pool's workers
    send back only those, not the cells' polygons (without workers its ``commands``
    hold the commands in full, as they are computed here anyway).
    """
    return step_all_async(problem, positions, hold_outside=hold_outside, controller=controller,
                          pool=pool, slim=slim).get()


def step_all_async(problem: Problem, positions: np.ndarray, *, hold_outside: bool = False,
                   controller: str = "vlvc", pool=None, slim: bool = False) -> Pending:
    """:func:`step_all` started on the pool's workers; the commands at ``.get()``. Without
    workers (or for ``exact`` and ``lu``) the work is done at ``.get()``."""
    scn = problem.scenario
    if controller == "exact":
        from viscover.control.exact import exact_commands

        return _here(slim, lambda: exact_commands(
            problem.env, positions, density=problem.density, penalty=problem.penalty,
            gain=scn.gain, dt=scn.dt, sensing_range=scn.sensing_range,
            hold_outside=hold_outside))
    if controller == "lu":
        from viscover.control.lu import lu_commands

        return _here(slim, lambda: lu_commands(
            problem.env, positions, density=problem.density, gain=scn.gain, dt=scn.dt,
            sensing_range=scn.sensing_range, hold_outside=hold_outside))
    n = len(positions)
    if pool is None or pool.workers == 1 or n < 2 * pool.workers:
        task = (positions, 0, n, hold_outside, controller)
        return _here(slim, lambda: _commands_of(problem, task))
    # many slices per worker: the slow ones (big cells) do not leave a worker idle at the
    # end (a worker claims the next slice for a few microseconds: slices are cheap)
    cuts = np.linspace(0, n, 32 * pool.workers + 1).astype(int)
    tasks = [(positions, lo, hi, hold_outside, controller) for lo, hi in zip(cuts[:-1], cuts[1:])
             if hi > lo]
    if slim:
        parts = pool.map_async(_slim_commands_of, tasks, shared=True)
        return Pending(lambda: _step_of(np.concatenate(parts.get())))
    parts = pool.map_async(_commands_of, tasks, shared=True)
    return Pending(lambda: [c for part in parts.get() for c in part])


def _here(slim: bool, commands: Callable[[], list]) -> Pending:
    """Commands computed in this process at ``get()``: in full, and with ``slim`` as the
    ``_Step`` of them (its ``commands`` kept)."""
    if slim:
        return Pending(lambda: _step_of_commands(commands()))
    return Pending(commands)


def simulate(problem: Problem, *, steps: int | None = None, positions=None,
             progress: Callable[[int, float], None] | None = None,
             controller: str = "vlvc", workers: int | None = 1, robot=None) -> SimResult:
    """Run the control law until max |c - p| < tolerance or ``steps`` steps.

    Every configuration is checked against Theorem 1 with the *true* delta (clearance to
    dQ >= delta - 1e-9); violations are counted, never clamped. ``workers``: the cells
    of a step are computed on this many processes (``None``: the machine's cores); the
    result is the same bit for bit.

    ``robot`` (``control.robot.RobotModel``, default the point robot) applies the same
    physics as worldsim: limits, unicycles (``positions`` are then axle centres; the cells
    are the lookahead points', in Q contracted by delta + l), the barrier certificate and
    localization noise (the agents compute from their estimates; the truth is checked).
    """
    from viscover.control.pool import WorkerPool
    from viscover.control.robot import RobotModel, agent_problem

    rb = robot or RobotModel()
    plan = agent_problem(problem, rb.agent_margin)   # problem itself for the point robot
    with WorkerPool(plan, workers) as pool:
        return _simulate(problem, plan, rb, steps=steps, positions=positions,
                         progress=progress, controller=controller, pool=pool)


def _simulate(problem: Problem, plan: Problem, rb, *, steps, positions, progress, controller,
              pool) -> SimResult:
    from .barrier import filter_commands, walls_of
    from .dynamics import (contact_pairs, initial_headings, localize, lookahead_points,
                           min_separation, unicycle_step)

    scn = problem.scenario
    env = problem.env
    walls = walls_of(plan.env) if rb.safety == "barrier" else None
    radius = rb.body_radius(scn.delta)
    limit = scn.max_steps if steps is None else steps
    pos = np.array(scn.agents if positions is None else positions, dtype=float)
    heading = initial_headings(plan.env, pos, rb.lookahead) if rb.unicycle else None
    # H_vis (eq. 7) of the problem the agents solve: over Q_(delta + margin)
    total = free_space_mass(plan.env, problem.density)
    res = SimResult()

    def controlled(pos, heading, t):
        est = pos if rb.position_noise == 0 else localize(
            pos, t, sigma=rb.position_noise, seed=rb.noise_seed, region=env.region)
        return est if heading is None else lookahead_points(est, heading, rb.lookahead)

    # pipelined: a step's cells are computed on the workers while this process checks
    # the configuration and books the step before (the same results, in the same order).
    # The last step of a run of fixed length comes in full (its cells are the result)
    ctrl = controlled(pos, heading, 0)
    pending = step_all_async(plan, ctrl, hold_outside=True, controller=controller, pool=pool,
                             slim=limit > 0)
    for t in range(limit + 1):
        ok = env.in_true_free_space(pos)
        for i in np.flatnonzero(~ok):
            res.violations += 1
            res.violation_log.append((t, int(i), float(env.clearance(pos[i:i + 1])[0])))
        if len(pos) > 1:
            res.min_separation.append(min_separation(pos))
            res.contacts += len(contact_pairs(pos, radius))
        got = pending.get()  # a _Step, but for a run of no steps (one full step)
        step = got if isinstance(got, _Step) else _step_of_commands(got)
        err = float(step.errors.max(initial=0.0))
        last = err < scn.tolerance or t == limit
        if last and step.commands is None:
            # converged early: the last step's commands with their cells (the same
            # computation, in full)
            step = _step_of_commands(step_all(plan, ctrl, hold_outside=True,
                                              controller=controller, pool=pool))
        new = None
        if not last:
            if step.commands is not None:
                res.projections += sum(bool(getattr(c, "projected", False))
                                       for c in step.commands)
            vel = np.where(step.valid[:, None], step.velocity, 0.0)
            if not rb.is_default:
                true_ctrl = pos if heading is None else lookahead_points(pos, heading,
                                                                         rb.lookahead)
                vel, rep = filter_commands(rb, vel, true_ctrl, scn.dt, walls=walls,
                                           radius=radius)
                res.barrier_acts += len(rep.acted)
            if heading is not None:
                new, new_heading = unicycle_step(pos, heading, vel, scn.dt,
                                                 lookahead=rb.lookahead, vmax=rb.vmax,
                                                 wmax=rb.wmax)
            else:
                new, new_heading = integrate(pos, vel, scn.dt), None
            next_ctrl = controlled(new, new_heading, t + 1)
            pending = step_all_async(plan, next_ctrl, hold_outside=True, controller=controller,
                                     pool=pool, slim=t + 1 < limit)
        # the book of step t (while the workers compute step t + 1)
        res.positions.append(pos.copy())
        if heading is not None:
            res.headings.append(heading.copy())
        if ctrl is not pos:
            res.controlled.append(ctrl.copy())
        res.centroids.append(np.where(step.valid[:, None], step.centroid, ctrl))
        res.masses.append(np.where(step.valid, step.mass, 0.0))
        res.H_vis.append(coverage_cost_of(step.mass[step.valid].tolist(),
                                          step.polar[step.valid].tolist(),
                                          penalty=plan.penalty, total_mass=total))
        res.errors.append(err)
        res.steps = t
        res.final_commands = step.commands or []
        if progress:
            progress(t, err)
        if last:
            res.converged = err < scn.tolerance
            break
        for i in count_collisions(env.region, pos, new):
            res.collisions += 1
            res.collision_log.append((t, i))
        pos, heading, ctrl = new, new_heading, next_ctrl
    return res
