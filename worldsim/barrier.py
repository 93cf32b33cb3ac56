"""A barrier certificate for robot-robot clearance that keeps Theorem 1: pure functions.

:func:`barrier_filter` changes the agents' commands as little as possible (least squares)
so that no two controlled points come closer than ``separation``, after Robotarium's
barrier certificates (Wang, Ames, Egerstedt 2017), in discrete time and split between
the two robots of a pair:

* Pair (i, j), h_ij = |p_i - p_j|^2 - d^2. Robot i takes its half:
  ``2 dt (p_i - p_j) . u_i >= -gamma h_ij / 2``. Since |x + dt w|^2 is convex in dt w and
  at least its tangent, the two halves give h(s) >= (1 - gamma s) h(0) >= 0 along the
  whole straight step s in [0, 1] (not only at the ticks). Each half holds for any
  shortening of u_i along its ray (a speed or turn-rate limit applied later, the
  unicycle's scaling), and for a partner that does not move (a departed robot, one that
  holds still): u = 0 always satisfies it while h >= 0. A pair already closer than d
  (h < 0) may only separate: ``(p_i - p_j) . u_i >= 0``.
* Walls: the corrected step must keep the robot in Q_delta, where its agent can compute
  its next cell. If the nominal step ends in P_i = the intersection of the half-planes
  ``n_e . (x - q_e) >= c`` (q_e the point of wall edge e nearest p_i, n_e the unit normal
  from q_e to p_i, c the clearance to keep), the robot may steer anywhere in P_i: every
  point of P_i is at least c from every edge (the edge lies behind the tangent line at
  its nearest point), and P_i is convex and contains p_i, so the whole segment stays at
  least c from dQ and inside Q. Otherwise (the nominal step hugs a wall) the robot may
  only slow down along its own ray, which stays in its star-shaped cell. Either set is
  convex and holds both u = 0 and the nominal command: the filter is exactly inactive
  when the nominal commands are safe, and always feasible while h >= 0.

Each robot in conflict solves a 2-variable QP with quadprog (Goldfarb-Idnani active set:
exact to rounding, deterministic, no iteration tolerance; an ADMM solver such as OSQP
returns points that may violate a constraint by its tolerance, which a safety layer must
not). The solution is checked against every constraint; if it fails, the robot falls
back to the largest safe fraction of its nominal step, which always exists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Walls", "walls_of", "barrier_filter", "BarrierReport", "filter_commands"]


@dataclass(frozen=True)
class Walls:
    """The edges of dQ (a -> b) and the clearance ``c`` a corrected step must keep."""

    a: np.ndarray
    b: np.ndarray
    clearance: float


def walls_of(env) -> Walls:
    """The walls of ``env`` (the agents' environment: Q and its offset)."""
    rings = [env.region.exterior, *env.region.interiors]
    a, b = [], []
    for r in rings:
        xy = np.asarray(r.coords, dtype=float)
        a.append(xy[:-1])
        b.append(xy[1:])
    # the agents' polygonal Q_delta contains every point at least `offset` from dQ
    return Walls(np.concatenate(a), np.concatenate(b), float(env.offset) * (1 + 1e-9))


@dataclass
class BarrierReport:
    """What the filter did this step."""

    acted: list[int]          # robots whose command it changed
    fallbacks: int = 0        # QPs that failed the check and fell back to the ray


def _nearest_on_edges(p, walls: Walls):
    e = walls.b - walls.a
    ee = np.einsum("ij,ij->i", e, e)
    t = np.clip(np.einsum("ij,ij->i", p - walls.a, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    q = walls.a + t[:, None] * e
    d = np.hypot(*(p - q).T)
    return q, d


def _ray_fraction(rows, rhs, u_nom) -> float:
    """The largest lambda in [0, 1] with rows . (lambda u_nom) >= rhs (rhs <= 0)."""
    lam = 1.0
    for a, b in zip(rows, rhs):
        g = float(a @ u_nom)
        if g < 0:
            lam = min(lam, b / g if b < 0 else 0.0)
    return max(0.0, lam)


def _solve(u_nom, rows, rhs, eq=None):
    """min |u - u_nom|^2 s.t. rows u >= rhs (and eq . u = 0 first, if given)."""
    import quadprog

    C = list(rows)
    b = list(rhs)
    meq = 0
    if eq is not None:
        C.insert(0, eq)
        b.insert(0, 0.0)
        meq = 1
    C = np.asarray(C, dtype=float).reshape(-1, 2)
    b = np.asarray(b, dtype=float)
    return quadprog.solve_qp(np.eye(2), np.asarray(u_nom, dtype=float), C.T, b, meq)[0]


def barrier_filter(points, velocities, dt: float, *, separation: float, gain: float,
                   walls: Walls, movable=None) -> tuple[np.ndarray, BarrierReport]:
    """Commands corrected so that no two ``points`` come closer than ``separation``.

    Parameters
    ----------
    points : (N, 2) the controlled points (a unicycle's lookahead points).
    velocities : (N, 2) the nominal commands (after any speed limit).
    dt : the step (s).
    separation : d, the least distance between two points (2R; 2R + 2l for unicycles).
    gain : gamma in (0, 1]: h may shrink by at most this fraction per step.
    walls : :class:`Walls` for the wall constraints.
    movable : (N,) bool or None: robots whose command may be changed (the live ones);
        the others hold still and count as obstacles.

    Returns the corrected commands (a new array) and a :class:`BarrierReport`. Rows that
    need no correction are returned unchanged, bit for bit.
    """
    from .dynamics import pair_distances

    p = np.asarray(points, dtype=float)
    u = np.asarray(velocities, dtype=float)
    out = u.copy()
    rep = BarrierReport(acted=[])
    n = len(p)
    if n < 2:
        return out, rep
    movable = np.ones(n, bool) if movable is None else np.asarray(movable, bool)
    speed = np.hypot(u[:, 0], u[:, 1])
    reach = 2.0 * dt * speed               # |u - u_nom| <= |u_nom|: a QP never goes farther
    d2 = separation * separation
    within = separation + 8.0 * float(reach.max(initial=0.0)) / gain + 1e-12
    pairs, dist = pair_distances(p, within)
    rows: dict[int, list] = {}
    for (i, j), dij in zip(pairs, dist):
        h = dij * dij - d2
        for a, o in ((i, j), (j, i)):
            if not movable[a]:
                continue
            dp = p[a] - p[o]
            if h < 0:
                rows.setdefault(a, []).append((dp / max(dij, 1e-300), 0.0))
            elif 2.0 * dij * reach[a] > gain * h / 2.0:
                # 2 dt dp . u >= -gamma h / 2, normalised by 2 dt |dp|
                rows.setdefault(a, []).append((dp / dij, -gain * h / (4.0 * dt * dij)))
    for i in sorted(rows):
        A = np.array([r for r, _ in rows[i]])
        b = np.array([s for _, s in rows[i]])
        un = u[i]
        if np.all(A @ un >= b):
            continue  # the nominal command is safe: untouched
        q, dq = _nearest_on_edges(p[i], walls)
        near = dq < walls.clearance + reach[i]
        nrm = (p[i] - q[near]) / np.where(dq[near] > 0, dq[near], 1.0)[:, None]
        wrhs = (walls.clearance - dq[near]) / dt        # dt n . u >= c - dist
        in_poly = bool(np.all(wrhs <= 0.0) and np.all(nrm @ un >= wrhs))
        try:
            if in_poly:
                sol = _solve(un, np.vstack([A, nrm]), np.concatenate([b, wrhs]))
                ok = np.all(A @ sol >= b - 1e-12) and np.all(nrm @ sol >= wrhs - 1e-12)
            else:
                perp = np.array([-un[1], un[0]])
                along = un / np.hypot(*un)
                sol = _solve(un, np.vstack([A, along, -along]),
                             np.concatenate([b, [0.0, -float(np.hypot(*un))]]), eq=perp)
                lam = float(sol @ un) / float(un @ un)
                sol = min(max(lam, 0.0), 1.0) * un      # exactly on the ray
                ok = np.all(A @ sol >= b - 1e-12)
        except ValueError:  # quadprog: "constraints are inconsistent"
            ok = False
        if not ok:
            rep.fallbacks += 1
            sol = _ray_fraction(A, b, un) * un
        out[i] = sol
        rep.acted.append(int(i))
    return out, rep


def filter_commands(model, velocities, points, dt: float, *, walls: Walls | None,
                    radius: float, live=None) -> tuple[np.ndarray, BarrierReport]:
    """The speed limit (direction kept) and, with ``model.safety == "barrier"``, the
    barrier certificate, in that order: what worldsim and the in-process simulation apply
    to the agents' commands before integrating (``control.robot.RobotModel``)."""
    from .dynamics import saturate

    vel = np.asarray(velocities, dtype=float)
    rep = BarrierReport(acted=[])
    if model.vmax is not None and not model.unicycle:
        vel = saturate(vel, model.vmax)
    if model.safety != "barrier":
        return vel, rep
    n = len(vel)
    live = np.ones(n, bool) if live is None else np.asarray(live, bool)
    sep = 2 * radius + (2 * model.lookahead if model.unicycle else 0.0)
    sub, rep = barrier_filter(np.asarray(points, float)[live], vel[live], dt, separation=sep,
                              gain=model.barrier_gain, walls=walls)
    ids = np.flatnonzero(live)
    rep.acted = [int(ids[k]) for k in rep.acted]
    vel = vel.copy()
    vel[live] = sub
    if model.vmax is not None and not model.unicycle:
        vel = saturate(vel, model.vmax)
    return vel, rep
