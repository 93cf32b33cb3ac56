"""``viscover sweep``: every controller from the same K random starts, in process.

Table I of the paper says which method is cheaper and which is better without a number;
this module measures them. For one scenario it draws K starts (deterministic for a seed),
runs each controller from each start with the same step limit, tolerance, dt and delta,
and reports per run and per controller what Table I is about: the final H_vis, the
compute per agent-step, the messages and bytes per agent-tick, violations of Theorem 1,
convergence, and (for ``vlvc``) the angle between the exact and the approximate gradient.

Runs are independent, pure functions of (scenario, start, controller, settings): they go
through :class:`viscover.control.pool.WorkerPool` and every field except the measured
compute time is bit-identical whatever the number of workers.

**A run** is the in-process simulation (:func:`viscover.worldsim.simulate.simulate`,
whose trajectories it reproduces bit for bit, tested) with each agent's work timed and
its traffic counted at every tick:

* Compute per agent-step (ms of CPU time, ``time.process_time``, so that other load on
  a shared machine counts less than in wall-clock time): the work one agent does per
  tick with its local data, summed over the tick's agents and divided by N x (ticks + 1). ``vlvc``, ``lloyd``,
  ``projected``: :func:`control.law.control` (cell, centroid, step). ``exact``: its
  cell and the bisector pieces it sends (phase 1), then its local gradient from the
  pieces it received and the step (phase 2, :func:`control.exact.exact_command`).
  ``lu``: its view (:func:`control.lu.agent_view`, with its shapely shape) and
  :func:`control.lu.lu_command` (partition region, projected centroid, planned path);
  the visibility graph (built once per map) and the VLVC it carries for H_vis are not
  timed. H_vis, the checks and the counting are never timed.
* Messages and bytes per agent-tick: what the controller must send over the bus at every
  tick, counted at every tick from that tick's cells, divided by N x (ticks + 1).
  The receivers are the idealised set: exactly the agents whose command depends on the
  message at that tick (the runtime's exchange rule sends 1.04-1.29x the VLVC degree,
  and its discovery queries are not counted here, for any controller).

  - ``vlvc``, ``projected``, ``exact``: agent i sends its
    :class:`protocol.messages.Position` to every j whose cell (VLVC) has i among its
    neighbours (``Cell.neighbor_index``: a bisector edge of i bounds it). ``lloyd``: the
    same with the plain Voronoi cell ∩ Q. Bytes: the message as the runtime encodes it
    (``protocol.codec.PLAIN.body``: compact JSON) with the real sender id, tick and
    position, ``listen`` = the support samples of the agent's previous cell (tick 0: its
    current one; ``agentd.compute.cell_support``), and a 19-digit ``stamp_ns``
    (:data:`STAMP_NS`); one body per tick, the same for every receiver.
  - ``exact`` also sends, in a second phase of the tick, a
    :class:`protocol.messages.Frontier` (its bisector pieces on that bisector,
    :func:`geometry.gradient.bisector_pieces`, possibly none) to each of its plain
    Voronoi neighbours within 2r, as the runtime's agent does (``agentd.compute`` phase 1
    with every other agent known, ``agentd.core``); bytes: the message's body as the
    runtime encodes it.
  - ``lu`` sends no Position: its :class:`protocol.messages.View` (which carries the
    owner's position) goes to every j whose view intersects its own (the views j needs;
    the runtime sends it to every agent it knows, a superset), one message each.
  - ``sealed_bytes_per_agent_tick``: the same messages with authentication on (the
    runtime's default, per-agent keys): each gets the tag a real
    :class:`protocol.auth.AuthCodec` appends (:func:`seal_overhead`, 56-57 bytes).
    ``bytes_per_agent_tick`` is the plain (``--insecure``) figure.
  - ``viscover paper`` measures the runtime's own counters next to these (the
    discovery queries and the runtime's actual receiver sets included).

**exact's step.** With the default penalty D (the bounding box's diagonal) the frontier
terms are 10-100x the cell term and u = -k dH/dp / 2M explodes for an agent that sees
little: at dt = 0.1 exact's steps are several units long, cross walls between two ticks
(collisions) and chatter; a smaller dt does not cure it (the office scene still collides
at dt = 0.02, and the frontier terms jump at H_vis's kinks, where a fixed step chatters
at any dt). So the sweep gives exact the same dt as everybody, a speed limit of delta per
tick (a step that short cannot cross a wall) and :func:`control.exact.adapt_step_limit`
(an agent-local rule: halve the limit when the agent's step reverses, grow it back by
1.2x otherwise). Its convergence test is everybody's: max over agents of |u| / k below
the tolerance (for vlvc |u| / k = |c - p|). ``ExactStep.FIXED`` (delta, no adaptation)
and ``ExactStep.OFF`` (no limit, the plain gradient step of ``simulate``) are there to
show what the limit changes; the JSON says which one ran.

**The angle** (Assumption 1 in one number, ``vlvc`` runs): the exact gradient
(:func:`geometry.gradient.exact_gradient`) against the approximate one 2M(p - c) at
every fifth tick and the last, per agent, counted only while that agent still moves:
|c - p| >= 10 x the tolerance. Near convergence the approximate gradient vanishes and its
direction is numerical noise (an angle of ~90 degrees on average whatever the geometry);
those samples say nothing about Assumption 1. The run's value is the mean over its
counted (tick, agent) samples; the angle at the start and at the end (all agents) are
reported too.
"""

from __future__ import annotations

import enum
import functools
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["START_MODES", "STAMP_NS", "ExactStep", "SweepSettings", "StartsError",
           "draw_starts", "run_start", "sweep", "summarize", "t_interval", "sweep_report",
           "format_summary", "position_body", "cmd_sweep",
           "add_commands"]

START_MODES = ("uniform", "corner")
#: stamp_ns of the counted Position messages: a wall clock in ns (19 digits until 2286).
STAMP_NS = 1_767_225_600_000_000_000
#: Placement attempts per agent (each a batch of candidates) before a start is redrawn.
_TRIES = 40
_BATCH = 64
#: Redraws of one start before giving up.
_REDRAWS = 10
#: Fraction of Q_delta's area a corner cluster covers (at least 4 N s^2).
_CORNER_AREA = 0.05


class StartsError(ValueError):
    """No K starts fit the scenario (a single line)."""


class ExactStep(str, enum.Enum):
    """exact's step rule in the sweep (see the module docstring)."""

    ADAPTIVE = "adaptive"   # |step| <= limit <= delta, limit adapted per agent
    FIXED = "fixed"         # |step| <= delta
    OFF = "off"             # plain -k dt dH/dp / 2M, projected (simulate's exact)


@dataclass(frozen=True)
class SweepSettings:
    """Everything a run depends on besides the scenario, the start and the controller.

    ``steps``: the tick limit (ticks 0..steps, as ``simulate``). ``exact_step``: see
    :class:`ExactStep`. ``angles``: measure the Assumption-1 angle along vlvc runs.
    ``keep_trajectory``: return every tick's positions and H_vis (for plots)."""

    steps: int
    exact_step: ExactStep = ExactStep.ADAPTIVE
    angles: bool = True
    keep_trajectory: bool = False


# --------------------------------------------------------------------------- starts

def _corner_region(env, corner: int, area: float):
    """Part of Q_delta near bounding-box corner ``corner`` (0..3 = SW, SE, NE, NW): the
    connected piece of Q_delta ∩ disc(a, R) holding a, a = the point of Q_delta nearest
    the corner, R the smallest of s, 1.25 s, ... whose piece has at least ``area``."""
    import shapely
    from shapely.geometry import Point
    from shapely.ops import nearest_points

    x0, y0, x1, y1 = env.free.bounds
    cx, cy = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)][corner]
    a = nearest_points(env.free, Point(cx, cy))[0]
    r = 1e-3 * env.scale
    best = None
    while r <= 2 * env.scale:
        piece = env.free.intersection(a.buffer(r, quad_segs=32))
        parts = [g for g in getattr(piece, "geoms", [piece]) if g.area > 0]
        holder = min(parts, key=lambda g: g.distance(a)) if parts else None
        if holder is not None:
            best = holder
            if holder.area >= area:
                break
        r *= 1.25
    shapely.prepare(best)
    return best


def _place(rng, region, n: int, spacing: float):
    """n points uniform in ``region`` (a prepared shapely polygon), pairwise >= spacing
    apart, by sequential rejection; None if an agent found no place in _TRIES batches."""
    import shapely

    x0, y0, x1, y1 = region.bounds
    pts: list[np.ndarray] = []
    for _ in range(n):
        for _try in range(_TRIES):
            cand = np.column_stack([rng.uniform(x0, x1, _BATCH), rng.uniform(y0, y1, _BATCH)])
            ok = shapely.contains_xy(region, cand[:, 0], cand[:, 1])
            if pts:
                have = np.array(pts)
                d = np.hypot(cand[:, None, 0] - have[None, :, 0],
                             cand[:, None, 1] - have[None, :, 1]).min(axis=1)
                ok &= d >= spacing
            hit = np.flatnonzero(ok)
            if len(hit):
                pts.append(cand[hit[0]])
                break
        else:
            return None
    return np.array(pts)


def draw_starts(problem, k: int, *, seed: int, mode: str = "uniform",
                spacing: float | None = None) -> list[np.ndarray]:
    """K starts of the scenario's N agents, deterministic for ``seed``.

    Parameters
    ----------
    problem : control.problem.Problem
    k : number of starts (>= 1).
    seed : int, keyword-only. Start j is drawn from ``numpy.random.default_rng([seed, j])``,
        so the first starts of a larger K are the same starts.
    mode : ``"uniform"``: every agent uniform in (the polygonal) Q_delta; ``"corner"``:
        all agents uniform in one corner cluster of Q_delta (a bounding-box corner drawn
        per start; the cluster is the connected piece of Q_delta around the point nearest
        that corner covering 5 % of Q_delta's area, at least 4 N s^2), like the paper's
        scenes, whose agents start together in a corner.
    spacing : s, the least distance between two agents of a start; default 2 delta (robots
        of radius delta do not overlap).

    Returns a list of (N, 2) arrays, each validated by ``geometry.checks.check_agents``.

    Raises
    ------
    StartsError
        If no K starts fit, decided in bounded time: first by area (N discs of radius s/2
        centred in Q_delta lie in Q_delta grown by s/2, so N pi s^2 / 4 must not exceed
        its area), then by sampling: an agent gets _TRIES batches of 64 candidates, a
        start that jams is redrawn up to _REDRAWS times. ValueError for k < 1 or an
        unknown mode.
    """
    from viscover.geometry.checks import check_agents

    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"--starts must be an integer >= 1, got {k!r}")
    if mode not in START_MODES:
        raise ValueError(f"--start must be one of {', '.join(START_MODES)}, got {mode!r}")
    env = problem.env
    n = len(problem.scenario.agents)
    s = 2.0 * env.delta if spacing is None else float(spacing)
    if not s >= 0:
        raise ValueError(f"spacing must be >= 0, got {spacing!r}")
    room = env.free.buffer(s / 2).area
    need = n * math.pi * s * s / 4
    if need > room:
        raise StartsError(f"no start fits: {n} agents {s:g} apart need {need:.4g} of area, "
                          f"Q_delta grown by {s / 2:g} has {room:.4g}")
    import shapely

    free = env.free
    shapely.prepare(free)
    regions = {}
    target = max(_CORNER_AREA * free.area, 4 * n * s * s)
    out = []
    for j in range(k):
        rng = np.random.default_rng([int(seed), j])
        pts = None
        for _ in range(_REDRAWS):
            if mode == "uniform":
                region = free
            else:
                c = int(rng.integers(4))
                if c not in regions:
                    regions[c] = _corner_region(env, c, target)
                region = regions[c]
            pts = _place(rng, region, n, s)
            if pts is not None:
                break
        if pts is None:
            raise StartsError(f"no {k} starts fit: start {j} jammed {_REDRAWS} times placing "
                              f"{n} agents {s:g} apart ({mode}; {_TRIES} x {_BATCH} "
                              f"candidates per agent)")
        check_agents(env, pts)
        out.append(pts)
    return out


# --------------------------------------------------------------------------- one tick

def position_body(sender: int, tick: int, position, support) -> bytes:
    """The bytes of one Position message as the runtime serialises it
    (``protocol.codec.PLAIN.body``), see the module docstring."""
    from viscover.protocol import messages as m
    from viscover.protocol.codec import PLAIN

    msg = m.Position(sender=int(sender), tick=int(tick),
                     position=(float(position[0]), float(position[1])),
                     listen=[float(a) for a in support], stamp_ns=STAMP_NS)
    return PLAIN.body(msg)


def view_body(sender: int, tick: int, view) -> bytes:
    """The bytes of lu's :class:`protocol.messages.View` as ``agentd.core`` serialises it."""
    from viscover.protocol import messages as m
    from viscover.protocol.codec import PLAIN

    poly = [(float(x), float(y)) for x, y in np.asarray(view.polygon, float).reshape(-1, 2)]
    return PLAIN.body(m.View(sender=int(sender), tick=int(tick),
                             owner=tuple(map(float, view.owner)), polygon=poly,
                             reply=False, stamp_ns=STAMP_NS))


@functools.lru_cache(maxsize=None)
def seal_overhead(n: int) -> tuple[int, ...]:
    """Bytes that authentication (on by default, per-agent keys) adds to one message of
    each of n senders to another agent: measured by sealing with a real
    :class:`protocol.auth.AuthCodec` (the pair-key tag, ``,"auth":"p<id>:<tag>"``)."""
    from viscover.protocol.auth import AuthCodec, RunSecrets
    from viscover.protocol.keys import RunKeys

    run = "sweep0000000000000000"
    secrets_ = RunSecrets(run, max(n, 2), scheme="agent")
    keys = RunKeys(run)
    out = []
    for i in range(n):
        j = (i + 1) % max(n, 2)
        body = position_body(i, 0, (0.0, 0.0), [0.0])
        sealed = AuthCodec(secrets_.keyring(str(i))).seal(body, key=keys.pos(j, i))
        out.append(len(sealed) - len(body))
    return tuple(out)


def _global(i: int, k: int) -> int:
    """Neighbour index k of agent i's cell (into the others, i removed) -> agent index."""
    return k if k < i else k + 1


def _position_traffic(cmds, pos, tick: int, prev_support: list):
    """(messages, bytes, messages per sender) of one tick's Position messages: agent i sends one to every j
    whose cell lists i; its body carries the support of i's previous cell (tick 0 or
    none yet: its current one; an agent with no cell ever: zeros). Updates
    ``prev_support`` in place to this tick's supports."""
    from viscover.agentd.compute import cell_support
    from viscover.agentd.knowledge import DIRECTIONS

    n = len(pos)
    listed = np.zeros(n, int)
    now: list = [None] * n
    for j, c in enumerate(cmds):
        if c is None:
            continue
        now[j] = cell_support(c.cell)
        for k in c.cell.neighbor_index:
            listed[_global(j, k)] += 1
    nbytes = 0
    for i in np.flatnonzero(listed):
        sup = prev_support[i] if prev_support[i] is not None else now[i]
        if sup is None:
            sup = np.zeros(DIRECTIONS)
        nbytes += int(listed[i]) * len(position_body(int(i), tick, pos[i], sup))
    for i in range(n):
        if now[i] is not None:
            prev_support[i] = now[i]
    return int(listed.sum()), nbytes, listed


def _tick_plain(pb, pos, controller):
    """vlvc / lloyd / projected: (commands, seconds per agent, extra msgs, extra bytes)."""
    from viscover.control.law import control
    from viscover.geometry import OutsideFreeSpaceError

    scn = pb.scenario
    n = len(pos)
    cmds, secs = [], np.zeros(n)
    for i in range(n):
        others = np.delete(pos, i, axis=0)
        t0 = time.process_time()
        try:
            cmd = control(pb.env, pos[i], others, density=pb.density, gain=scn.gain, dt=scn.dt,
                          sensing_range=scn.sensing_range, controller=controller)
        except OutsideFreeSpaceError:
            cmd = None
        secs[i] = time.process_time() - t0
        cmds.append(cmd)
    return cmds, secs, np.zeros(n, int), np.zeros(n, int)


def _tick_exact(pb, pos, limits, tick: int = 0):
    """exact: phase 1 as the runtime's agent computes it (``agentd.compute``'s job, with
    every other agent known): the cell, its bisector pieces and its Voronoi neighbours;
    a :class:`protocol.messages.Frontier` to each (pieces possibly none), as
    ``agentd.core`` sends them; then phase 2 from what arrived."""
    from viscover.agentd.compute import CellJob, run_job
    from viscover.control.exact import exact_command
    from viscover.protocol import messages as m
    from viscover.protocol.codec import PLAIN

    scn = pb.scenario
    n = len(pos)
    secs = np.zeros(n)
    cells, pieces, sends = [], [], []
    for i in range(n):
        nb = tuple((j, float(pos[j, 0]), float(pos[j, 1])) for j in range(n) if j != i)
        job = CellJob(position=(float(pos[i, 0]), float(pos[i, 1])), neighbors=nb,
                      density=pb.density, controller="exact")
        t0 = time.process_time()
        res = run_job(pb, job)
        secs[i] += time.process_time() - t0
        if not res.ok:
            cells.append(None)
            pieces.append({})
            sends.append([])
            continue
        ph = res.phase1
        cells.append(ph.cell)
        pieces.append(ph.pieces)           # keyed by agent id
        sends.append(sorted(set(ph.voronoi_neighbors) | set(ph.pieces)))
    inbox: list[list] = [[] for _ in range(n)]
    for j, sent in enumerate(pieces):
        for k, msg in sent.items():
            inbox[int(k)].append(msg)
    cmds = []
    for i, cell in enumerate(cells):
        if cell is None:
            cmds.append(None)
            continue
        t0 = time.process_time()
        cmds.append(exact_command(pb.env, cell, np.delete(pos, i, axis=0), inbox[i],
                                  density=pb.density, penalty=pb.penalty, gain=scn.gain,
                                  dt=scn.dt, max_step=None if limits is None else limits[i]))
        secs[i] += time.process_time() - t0
    msgs = np.array([len(s) for s in sends])
    nbytes = np.zeros(n, int)
    for i, to in enumerate(sends):
        for j in to:
            piece = pieces[i].get(j)
            segs = [] if piece is None else [(tuple(a), tuple(b))
                                             for a, b in piece.segments.tolist()]
            nbytes[i] += len(PLAIN.body(m.Frontier(
                sender=i, tick=int(tick), owner=(float(pos[i, 0]), float(pos[i, 1])),
                segments=segs, stamp_ns=STAMP_NS)))
    return cmds, secs, msgs, nbytes


def _tick_lu(pb, pos, tick: int = 0):
    import shapely

    from viscover.control.lu import AgentView, agent_view, lu_command, visibility_graph
    from viscover.geometry import OutsideFreeSpaceError, compute_cell

    scn = pb.scenario
    n = len(pos)
    graph = visibility_graph(pb.env)
    secs = np.zeros(n)
    views = []
    for i in range(n):
        t0 = time.process_time()
        try:
            v = agent_view(pb.env, pos[i], sensing_range=scn.sensing_range)
        except OutsideFreeSpaceError:
            v = AgentView(owner=pos[i].copy(), polygon=np.zeros((0, 2)))
        shapely.prepare(v.shape)
        secs[i] += time.process_time() - t0
        views.append(v)
    shapes = [v.shape for v in views]
    meets = np.array([[j != i and shapes[j].intersects(shapes[i]) for j in range(n)]
                      for i in range(n)], dtype=bool)
    cmds = []
    for i in range(n):
        try:   # the VLVC, for H_vis only: not timed
            cell = compute_cell(pb.env, pos[i], np.delete(pos, i, axis=0), density=pb.density,
                                sensing_range=scn.sensing_range)
        except OutsideFreeSpaceError:
            cmds.append(None)
            continue
        got = [views[j] for j in range(n) if meets[i, j]]
        t0 = time.process_time()
        cmds.append(lu_command(pb.env, cell, views[i], got, density=pb.density, gain=scn.gain,
                               dt=scn.dt, graph=graph))
        secs[i] += time.process_time() - t0
    msgs = meets.sum(axis=0)   # agent i's view goes to every j it meets (symmetric)
    nbytes = msgs * np.array([len(view_body(i, tick, v)) for i, v in enumerate(views)])
    return cmds, secs, msgs, nbytes


# --------------------------------------------------------------------------- one run

def _angles(pb, pos, cmds, tol):
    """(per-agent angles where the agent moves (|c - p| >= 10 tol), all agents' angles)."""
    from viscover.geometry.gradient import approx_gradient, exact_gradient, gradient_angles

    cells = [c.cell for c in cmds]
    g = exact_gradient(pb.env, pos, density=pb.density, penalty=pb.penalty, cells=cells)
    ang = gradient_angles(g, approx_gradient(cells))
    moving = np.array([c.error >= 10 * tol for c in cmds])
    return ang[moving & np.isfinite(ang)], ang[np.isfinite(ang)]


def _mean(x) -> float | None:
    x = np.asarray(x, dtype=float)
    return float(x.mean()) if x.size else None


def run_start(pb, start, controller: str, settings: SweepSettings, *, index: int = 0) -> dict:
    """One controller from one start: the sweep's record of the run (see the module
    docstring for what is timed and counted). Never raises for a failing run: an
    exception inside the geometry (e.g. two exact agents projected onto the same point)
    ends the run with ``failed`` set to its one-line message."""
    from viscover.control.exact import adapt_step_limit
    from viscover.geometry.objective import coverage_cost, free_space_mass
    from viscover.worldsim.dynamics import count_collisions, integrate

    scn = pb.scenario
    env = pb.env
    pos = np.array(start, dtype=float)
    n = len(pos)
    tol = scn.tolerance
    total = free_space_mass(env, pb.density)
    exact_mode = ExactStep(settings.exact_step)
    limits = None
    if controller == "exact" and exact_mode is not ExactStep.OFF:
        limits = np.full(n, env.delta)
    prev_steps = np.zeros((n, 2))
    prev_support: list = [None] * n
    rec = {"controller": controller, "start": {"index": index, "positions": pos.tolist()},
           "converged": False, "ticks": 0, "violations": 0, "collisions": 0,
           "projections": 0, "failed": None}
    H, errs, traj = [], [], []
    secs = 0.0
    pos_msgs = pos_bytes = extra_msgs = extra_bytes = 0
    overhead = np.array(seal_overhead(n), dtype=np.int64)
    sealed = 0     # what authentication adds to those messages, summed
    ang_moving, ang_start, ang_final = [], None, None
    ticks_run = 0
    last_cmds: list = []
    t = 0
    try:
        for t in range(settings.steps + 1):
            rec["violations"] += int((~env.in_true_free_space(pos)).sum())
            if controller == "exact":
                cmds, s, em, eb = _tick_exact(pb, pos, limits, t)
            elif controller == "lu":
                cmds, s, em, eb = _tick_lu(pb, pos, t)
            else:
                cmds, s, em, eb = _tick_plain(pb, pos, controller)
            ticks_run += 1
            last_cmds = cmds
            secs += float(s.sum())
            extra_msgs += int(em.sum())
            extra_bytes += int(eb.sum())
            sealed += int(np.dot(em, overhead))
            if controller != "lu":
                m, b, per = _position_traffic(cmds, pos, t, prev_support)
                pos_msgs += m
                pos_bytes += b
                sealed += int(np.dot(per, overhead))
            cells = [c.cell for c in cmds if c is not None]
            err = max((c.error for c in cmds if c is not None), default=0.0)
            H.append(coverage_cost(cells, penalty=pb.penalty, total_mass=total))
            errs.append(err)
            if settings.keep_trajectory:
                traj.append(pos.tolist())
            if controller == "vlvc" and settings.angles and all(c is not None for c in cmds):
                last = err < tol or t == settings.steps
                if t % 5 == 0 or last:
                    moving, every = _angles(pb, pos, cmds, tol)
                    ang_moving.extend(moving.tolist())
                    if t == 0:
                        ang_start = _mean(every)
                    if last:
                        ang_final = _mean(every)
            rec["ticks"] = t
            if err < tol:
                rec["converged"] = True
                break
            if t == settings.steps:
                break
            rec["projections"] += sum(bool(getattr(c, "projected", False)) for c in cmds)
            vel = np.array([c.velocity if c is not None else (0.0, 0.0) for c in cmds])
            new = integrate(pos, vel, scn.dt)
            rec["collisions"] += len(count_collisions(env.region, pos, new))
            if limits is not None:
                step = new - pos
                if exact_mode is ExactStep.ADAPTIVE:
                    limits = np.array([adapt_step_limit(limits[i], prev_steps[i], step[i],
                                                        ceiling=env.delta) for i in range(n)])
                prev_steps = step
            pos = new
    except Exception as exc:  # noqa: BLE001 - a failing run is a result, not a crash
        rec["failed"] = f"tick {t}: {type(exc).__name__}: {exc}".splitlines()[0]
    denom = n * max(ticks_run, 1)
    rec.update({
        "H_vis_first": H[0] if H else None,
        "H_vis_final": H[-1] if H else None,
        "final_error": errs[-1] if errs else None,
        # the error 80 % of the way through the run: did it still fall at the end?
        "error_at_80pct": errs[int(0.8 * (len(errs) - 1))] if errs else None,
        # agents whose last step was shortened (vlvc: to the cell; exact: limit/projection)
        "final_clipped": sum(bool(c.clipped) for c in last_cmds if c is not None),
        "final_positions": pos.tolist(),
        "compute_ms_per_agent_step": secs / denom * 1e3,
        "position_msgs_per_agent_tick": pos_msgs / denom,
        "position_bytes_per_agent_tick": pos_bytes / denom,
        "extra_msgs_per_agent_tick": extra_msgs / denom,
        "extra_bytes_per_agent_tick": extra_bytes / denom,
        "msgs_per_agent_tick": (pos_msgs + extra_msgs) / denom,
        "bytes_per_agent_tick": (pos_bytes + extra_bytes) / denom,
        "sealed_bytes_per_agent_tick": (pos_bytes + extra_bytes + sealed) / denom,
    })
    if controller == "exact":
        # what the last step would have been without the step limit: large where the
        # limit collapsed at a kink of H_vis (the gradient does not vanish there)
        rec["final_gradient_speed"] = max(
            (float(np.hypot(*c.gradient.total)) / (2 * c.cell.mass) * scn.gain
             for c in last_cmds if c is not None and c.cell.mass > 0), default=None)
    if controller == "vlvc" and settings.angles:
        rec["angle_deg"] = _mean(ang_moving)
        rec["angle_samples"] = len(ang_moving)
        rec["angle_deg_start"] = ang_start
        rec["angle_deg_final"] = ang_final
    if settings.keep_trajectory:
        rec["trajectory"] = traj
        rec["H_vis"] = H
    return rec


# --------------------------------------------------------------------------- the sweep

#: Order in which a sweep hands runs to the workers (most expensive first).
_COST = {"lu": 0, "exact": 1}


def _run_item(ctx, item) -> dict:
    """WorkerPool job: ``ctx`` = (problem, settings), ``item`` = (start index, start,
    controller)."""
    pb, settings = ctx
    index, start, controller = item
    return run_start(pb, start, controller, settings, index=index)


def sweep(problem, starts: Sequence[np.ndarray], controllers: Sequence[str],
          settings: SweepSettings, *, workers: int | None = None,
          progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """Every controller from every start; the runs in (start, controller) order.

    ``workers``: forked processes (default: the machine's cores; 1 runs inline). Every
    field of every run except ``compute_ms_per_agent_step`` is the same whatever
    ``workers``. ``progress(done, total)`` is called after each batch of runs."""
    from viscover.control.law import CONTROLLERS
    from viscover.control.pool import WorkerPool

    for c in controllers:
        if c not in CONTROLLERS:
            raise ValueError(f"unknown controller {c!r} (known: {', '.join(CONTROLLERS)})")
    items = [(k, np.asarray(s, float), c) for k, s in enumerate(starts) for c in controllers]
    # the slow controllers first, so that no worker is left with a long run at the end
    # of a batch; the results go back into (start, controller) order
    order = sorted(range(len(items)), key=lambda i: (_COST.get(items[i][2], 0), i))
    out: list = [None] * len(items)
    done = 0
    with WorkerPool((problem, settings), workers) as pool:
        batch = max(4 * pool.workers, math.ceil(len(items) / 5))
        for lo in range(0, len(order), batch):
            idx = order[lo:lo + batch]
            for i, rec in zip(idx, pool.map(_run_item, [items[i] for i in idx])):
                out[i] = rec
            done += len(idx)
            if progress:
                progress(done, len(items))
    return out


def t_interval(values, confidence: float = 0.95) -> dict:
    """Mean, sample standard deviation (ddof 1) and the t-distribution confidence interval
    mean ± t_{(1+c)/2, n-1} sd / sqrt(n) of finite ``values``; ``n`` counts them. With
    n = 1 the sd and the interval are None; with n = 0 everything but n is None."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    n = int(x.size)
    if n == 0:
        return {"n": 0, "mean": None, "sd": None, "ci95": None}
    mean = float(x.mean())
    if n == 1:
        return {"n": 1, "mean": mean, "sd": None, "ci95": None}
    sd = float(x.std(ddof=1))
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1)) * sd / math.sqrt(n)
    return {"n": n, "mean": mean, "sd": sd, "ci95": [mean - half, mean + half]}


def summarize(runs: Sequence[dict], controllers: Sequence[str]) -> dict:
    """Per controller: counts, and :func:`t_interval` of final H_vis, ticks, compute,
    traffic; ``gap_to_exact_pct`` (paired per start: 100 (H - H_exact) / H_exact) when
    exact ran; for vlvc the Assumption-1 angles. Failed runs are counted, not averaged."""
    by = {c: [r for r in runs if r["controller"] == c] for c in controllers}
    exact_h = {r["start"]["index"]: r["H_vis_final"] for r in by.get("exact", [])
               if not r["failed"]}
    out = {}
    for c, rs in by.items():
        ok = [r for r in rs if not r["failed"]]
        s = {
            "runs": len(rs), "failed": len(rs) - len(ok),
            "converged": sum(r["converged"] for r in ok),
            "violations": sum(r["violations"] for r in rs),
            "runs_with_violations": sum(r["violations"] > 0 for r in rs),
            "collisions": sum(r["collisions"] for r in rs),
            "projections": sum(r["projections"] for r in rs),
        }
        for key in ("H_vis_final", "ticks", "compute_ms_per_agent_step",
                    "position_msgs_per_agent_tick", "position_bytes_per_agent_tick",
                    "extra_msgs_per_agent_tick", "extra_bytes_per_agent_tick",
                    "msgs_per_agent_tick", "bytes_per_agent_tick",
                    "sealed_bytes_per_agent_tick"):
            s[key] = t_interval([r[key] for r in ok])
        if exact_h:
            s["gap_to_exact_pct"] = t_interval([
                100.0 * (r["H_vis_final"] - exact_h[r["start"]["index"]])
                / exact_h[r["start"]["index"]]
                for r in ok if r["start"]["index"] in exact_h])
        if c == "vlvc" and ok and "angle_deg" in ok[0]:
            s["angle_deg"] = t_interval([r["angle_deg"] for r in ok])
            s["angle_deg_start"] = t_interval([r["angle_deg_start"] for r in ok])
            s["angle_deg_final"] = t_interval([r["angle_deg_final"] for r in ok])
        out[c] = s
    return out


def sweep_report(problem, *, starts: int, seed: int, controllers: Sequence[str], steps: int,
                 mode: str = "uniform", workers: int | None = None,
                 exact_step: str = "adaptive", angles: bool = True,
                 progress: Callable[[int, int], None] | None = None) -> dict:
    """Draw the starts, run the sweep, summarise: the JSON of ``viscover sweep``."""
    from viscover.control.pool import default_workers

    settings = SweepSettings(steps=steps, exact_step=ExactStep(exact_step), angles=angles)
    pts = draw_starts(problem, starts, seed=seed, mode=mode)
    w = default_workers() if workers is None else workers
    t0 = time.perf_counter()
    runs = sweep(problem, pts, controllers, settings, workers=w, progress=progress)
    wall = time.perf_counter() - t0
    scn = problem.scenario
    return {
        "scenario": scn.name, "seed": seed, "start_mode": mode, "starts": starts,
        "agents": len(scn.agents), "controllers": list(controllers), "steps": steps,
        "tolerance": scn.tolerance, "delta": scn.delta, "dt": scn.dt, "gain": scn.gain,
        "penalty_D": problem.penalty, "sensing_range": scn.sensing_range,
        "min_spacing": 2 * problem.env.delta,
        "exact_step": {"rule": settings.exact_step.value, "dt": scn.dt,
                       "max_step": None if settings.exact_step is ExactStep.OFF
                       else problem.env.delta},
        "counting": "per agent-tick = total over the run / (N x (ticks + 1)); receivers: "
                    "the agents whose cell lists the sender (Position), the sender's Voronoi "
                    "neighbours within 2r (exact's Frontier), the agents whose view "
                    "meets the sender's (lu's View, no Position); bytes: compact JSON "
                    "as the runtime encodes it, sealed_bytes: with the authentication "
                    "tag of the default per-agent keys (see tools/sweep.py)",
        "workers": w, "wall_s": wall,
        "runs": runs, "summary": summarize(runs, controllers),
    }


# --------------------------------------------------------------------------- CLI

def _fmt_ci(st: dict, nd: int = 4) -> str:
    if st["mean"] is None:
        return "–"
    if st["ci95"] is None:
        return f"{st['mean']:.{nd}g}"
    half = (st["ci95"][1] - st["ci95"][0]) / 2
    return f"{st['mean']:.{nd}g} ± {half:.2g}"


def format_summary(rep: dict) -> str:
    """The summary as a plain-text table (what ``viscover sweep`` prints without --json)."""
    lines = [f"{rep['scenario']}: {rep['starts']} {rep['start_mode']} starts (seed "
             f"{rep['seed']}), {rep['steps']} steps, tolerance {rep['tolerance']:g}, "
             f"dt {rep['dt']:g}, delta {rep['delta']:g}; exact step {rep['exact_step']['rule']}; "
             f"{rep['wall_s']:.1f} s on {rep['workers']} worker(s)",
             f"{'controller':<10} {'final H_vis (95% CI)':>22} {'gap to exact %':>16} "
             f"{'ticks':>12} {'ms/agent-step':>14} {'msgs':>6} {'bytes':>8} {'sealed':>8} "
             f"{'conv':>7} {'viol':>5} {'coll':>5} {'fail':>4}"]
    for c, s in rep["summary"].items():
        gap = _fmt_ci(s["gap_to_exact_pct"], 3) if "gap_to_exact_pct" in s else "–"
        lines.append(
            f"{c:<10} {_fmt_ci(s['H_vis_final']):>22} {gap:>16} {_fmt_ci(s['ticks'], 3):>12} "
            f"{_fmt_ci(s['compute_ms_per_agent_step'], 3):>14} "
            f"{s['msgs_per_agent_tick']['mean'] or 0:>6.2f} "
            f"{s['bytes_per_agent_tick']['mean'] or 0:>8.0f} "
            f"{s['sealed_bytes_per_agent_tick']['mean'] or 0:>8.0f} "
            f"{s['converged']:>3}/{s['runs'] - s['failed']:<3} {s['violations']:>5} "
            f"{s['collisions']:>5} {s['failed']:>4}")
    v = rep["summary"].get("vlvc", {})
    if v.get("angle_deg") and v["angle_deg"]["mean"] is not None:
        lines.append(f"Assumption 1 (vlvc): mean angle exact vs approximate gradient while "
                     f"moving {_fmt_ci(v['angle_deg'], 3)}°, at the start "
                     f"{_fmt_ci(v['angle_deg_start'], 3)}°, at the end "
                     f"{_fmt_ci(v['angle_deg_final'], 3)}°")
    return "\n".join(lines)


def cmd_sweep(args) -> int:
    from viscover.tools.inputs import load_problem as _load
    from viscover.geometry.checks import InputError
    from viscover.tools.fileio import CliError, atomic_write_json

    # the options' values were checked when parsed (control.cliargs, names twice too)
    ctls = args.controllers.split(",")
    k, steps, seed, workers = args.starts, args.steps, args.seed, args.workers
    pb = _load(args.scenario)
    if steps is None:
        steps = pb.scenario.max_steps
    show = sys.stderr.isatty()

    def prog(done, total):
        if show:
            print(f"\r{pb.scenario.name}: {done}/{total} runs", end="", file=sys.stderr,
                  flush=True)

    try:
        rep = sweep_report(pb, starts=k, seed=seed, controllers=ctls, steps=steps,
                           mode=args.start, workers=workers, exact_step=args.exact_step,
                           angles=not args.no_angles, progress=prog)
    except (StartsError, InputError) as exc:
        raise CliError(f"{args.scenario}: {exc}") from None
    finally:
        if show:
            print(file=sys.stderr)
    if args.out:
        atomic_write_json(args.out, rep)
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print(format_summary(rep))
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser(
        "sweep", help="every controller from the same K random starts (Table I, measured)",
        description="Draw K random starts (deterministic for --seed; agents >= 2 delta apart, "
                    "inside Q_delta), run every controller from each in process (both cores), "
                    "and report final H_vis, compute per agent-step, messages and bytes per "
                    "agent-tick, violations, convergence, with 95 % t-intervals over starts.")
    from viscover.control import cliargs as ca
    from viscover.control.law import CONTROLLERS

    p.add_argument("scenario", type=ca.ScenarioFile(),
                   help="scenario JSON file (or a shipped scenario's name)")
    p.add_argument("--starts", default=20, metavar="K",
                   type=ca.Number(integer=True, minimum=1, maximum=100000),
                   help="number of random starts (default 20)")
    p.add_argument("--seed", default=0, metavar="S", type=ca.nonnegative_int,
                   help="seed of the starts (default 0)")
    p.add_argument("--controllers", default="vlvc,exact,lu", metavar="LIST",
                   type=ca.ChoiceList(CONTROLLERS),
                   help="comma-separated: vlvc, lloyd, projected, exact, lu (default "
                        "vlvc,exact,lu)")
    p.add_argument("--steps", metavar="N", type=ca.positive_int,
                   help="tick limit of every run (default: the scenario's max_steps)")
    p.add_argument("--start", default="uniform", choices=list(START_MODES),
                   help="uniform (in Q_delta, default) or corner (clustered in one corner)")
    p.add_argument("--workers", metavar="W",
                   type=ca.Number(integer=True, minimum=1, maximum=ca.MAX_WORKERS),
                   help="processes (default: the machine's cores)")
    p.add_argument("--exact-step", default="adaptive", choices=[e.value for e in ExactStep],
                   help="exact's step: adaptive (default: at most delta, halved when the "
                        "step reverses), fixed (at most delta), off (plain gradient step)")
    p.add_argument("--no-angles", action="store_true",
                   help="skip the exact-vs-approximate gradient angle along vlvc runs")
    p.add_argument("--json", action="store_true", help="print the JSON report")
    p.add_argument("--out", metavar="SWEEP.json", type=ca.OutputFile(),
                   help="also write the JSON report here")
    p.set_defaults(func=cmd_sweep)
