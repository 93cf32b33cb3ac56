"""The world's physics as pure functions: point robots (dp/dt = u) and unicycles.

``integrate(positions, velocities, dt) -> new positions``; ``count_collisions`` names the
robots whose straight move left Q. worldsim's core and the in-process simulation both
call these, which is what makes their trajectories equal. For robots
(``control.robot.RobotModel``): ``saturate`` (a speed limit that keeps the direction),
``unicycle_step`` (differential drive through the near-identity diffeomorphism),
``pair_distances`` and ``min_separation`` (robot-robot clearance).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["integrate", "count_collisions", "saturate", "lookahead_points", "si_to_uni",
           "initial_headings", "localize", "contact_pairs",
           "unicycle_step", "pair_distances", "min_separation"]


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


# -- robots (control.robot.RobotModel) ----------------------------------------------------
# Theorem 1 survives a speed limit: the cell is star-shaped w.r.t. p, and a limit only
# shortens the step along the same ray, so the shorter segment stays in the cell (and in
# Q_delta). That is why commands are scaled as a whole and never clipped per component.

def saturate(velocities, vmax: float | None) -> np.ndarray:
    """Scale each row so that |u| <= vmax, keeping its direction (None: unchanged).

    >>> saturate([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]], 1.0).tolist()
    [[0.6000000000000001, 0.8], [0.3, 0.4], [0.0, 0.0]]
    """
    u = np.asarray(velocities, dtype=float)
    if vmax is None:
        return u
    n = np.hypot(u[:, 0], u[:, 1])
    scale = np.where(n > vmax, vmax / np.where(n > 0, n, 1.0), 1.0)
    return u * scale[:, None]


def lookahead_points(positions, headings, lookahead: float) -> np.ndarray:
    """z = (x, y) + l (cos theta, sin theta): the point a unicycle's agent controls."""
    p = np.asarray(positions, dtype=float)
    th = np.asarray(headings, dtype=float)
    return p + lookahead * np.stack([np.cos(th), np.sin(th)], axis=1)


def si_to_uni(velocities, headings, lookahead: float) -> np.ndarray:
    """(v, omega) that give the lookahead point the velocity u (Robotarium's
    ``create_si_to_uni_mapping``, without its per-component clip): v = u . h,
    omega = (u . n) / l, h = (cos theta, sin theta), n = (-sin theta, cos theta)."""
    u = np.asarray(velocities, dtype=float)
    c, s = np.cos(headings), np.sin(headings)
    return np.stack([c * u[:, 0] + s * u[:, 1], (-s * u[:, 0] + c * u[:, 1]) / lookahead], axis=1)


_SAMPLES = 512   # quadrature points of the time a limited unicycle needs along its ray


def unicycle_step(positions, headings, velocities, dt: float, *, lookahead: float,
                  vmax: float | None = None, wmax: float | None = None,
                  limit=None) -> tuple[np.ndarray, np.ndarray]:
    """Integrate differential-drive robots for ``dt`` under the near-identity feedback.

    Each robot's inner loop applies, continuously, (v, omega) = ``si_to_uni(k u, theta)``
    with the agent's velocity u for the lookahead point z held over the step, and k <= 1
    the largest factor with |v| <= vmax and |omega| <= wmax. Then dz/dt = k u: z moves
    along the ray of u, never off it, by sigma <= |u| dt (less when a limit binds). With
    alpha = angle(u) - theta, d alpha / d sigma = -sin(alpha) / l, so

        tan(alpha / 2) = tan(alpha_0 / 2) exp(-sigma / l)           (exact),
        time(sigma) = integral of max(1/|u|, |cos a| / vmax, |sin a| / (wmax l)) d sigma,

    and sigma solves time(sigma) = dt (the integral by the trapezoid rule on 512 points;
    only how far along the ray, never the ray itself, carries that error). ``limit``
    (per robot, or None) caps sigma: the realtime integrator's allowance.

    Returns the new axle centres (N, 2) and headings (N,). Robots with u = 0 stay put.
    """
    p = np.asarray(positions, dtype=float)
    th = np.asarray(headings, dtype=float)
    u = np.asarray(velocities, dtype=float)
    speed = np.hypot(u[:, 0], u[:, 1])
    moving = speed > 0
    new_p, new_th = p.copy(), th.copy()
    if not moving.any():
        return new_p, new_th
    idx = np.flatnonzero(moving)
    U = speed[idx]
    phi = np.arctan2(u[idx, 1], u[idx, 0])
    alpha0 = np.mod(phi - th[idx] + np.pi, 2 * np.pi) - np.pi        # in [-pi, pi)
    l = float(lookahead)
    reach = U * dt                                                   # sigma with no limit
    if vmax is None and wmax is None:
        sigma = reach
    else:
        s = np.linspace(0.0, 1.0, _SAMPLES + 1)[None, :] * reach[:, None]
        a = _alpha(alpha0[:, None], s, l)
        g = np.broadcast_to(1.0 / U[:, None], a.shape)
        if vmax is not None:
            g = np.maximum(g, np.abs(np.cos(a)) / vmax)
        if wmax is not None:
            g = np.maximum(g, np.abs(np.sin(a)) / (wmax * l))
        ds = reach / _SAMPLES
        T = np.concatenate([np.zeros((len(idx), 1)),
                            np.cumsum(0.5 * (g[:, 1:] + g[:, :-1]), axis=1) * ds[:, None]], axis=1)
        sigma = np.empty(len(idx))
        for r in range(len(idx)):
            k = int(np.searchsorted(T[r], dt, side="right"))
            if k > _SAMPLES:
                sigma[r] = reach[r]
            else:
                t0, t1 = T[r, k - 1], T[r, k]
                w = (dt - t0) / (t1 - t0) if t1 > t0 else 0.0
                sigma[r] = s[r, k - 1] + w * (s[r, k] - s[r, k - 1])
        sigma = np.minimum(sigma, reach)
    if limit is not None:
        sigma = np.minimum(sigma, np.asarray(limit, dtype=float)[idx])
    h0 = np.stack([np.cos(th[idx]), np.sin(th[idx])], axis=1)
    z0 = p[idx] + l * h0
    z1 = z0 + (sigma / U)[:, None] * u[idx]
    a1 = _alpha(alpha0, sigma, l)
    th1 = phi - a1
    new_th[idx] = np.mod(th1 + np.pi, 2 * np.pi) - np.pi
    new_p[idx] = z1 - l * np.stack([np.cos(th1), np.sin(th1)], axis=1)
    return new_p, new_th


def _alpha(alpha0, sigma, l: float):
    """The heading error after the lookahead point travelled sigma along its ray.

    alpha0 = +-pi (driving straight back) is an equilibrium of d alpha = -sin(alpha) / l."""
    back = np.abs(np.abs(alpha0) - np.pi) < 1e-15
    with np.errstate(over="ignore"):
        a = 2.0 * np.arctan(np.tan(alpha0 / 2.0) * np.exp(-np.asarray(sigma) / l))
    return np.where(back, alpha0, a)


def pair_distances(positions, within: float):
    """Pairs (i < j) closer than ``within`` and their distances, with a k-d tree."""
    from scipy.spatial import cKDTree

    p = np.asarray(positions, dtype=float)
    if len(p) < 2:
        return np.zeros((0, 2), dtype=int), np.zeros(0)
    pairs = cKDTree(p).query_pairs(within, output_type="ndarray")
    if not len(pairs):
        return pairs.reshape(0, 2), np.zeros(0)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    d = np.hypot(*(p[pairs[:, 0]] - p[pairs[:, 1]]).T)
    return pairs, d


def contact_pairs(positions, radius: float) -> np.ndarray:
    """Pairs (i < j) of discs of ``radius`` that overlap: closer than 2R (by more than
    rounding, 1e-9 relative: a barrier holds pairs at 2R exactly, touching)."""
    pairs, d = pair_distances(positions, 2.0 * radius)
    return pairs[d < 2.0 * radius * (1.0 - 1e-9)]


def min_separation(positions) -> float:
    """The smallest distance between two robots (inf with fewer than two)."""
    from scipy.spatial import cKDTree

    p = np.asarray(positions, dtype=float)
    if len(p) < 2:
        return math.inf
    d, _ = cKDTree(p).query(p, k=2)
    return float(d[:, 1].min())


def initial_headings(agent_env, positions, lookahead: float, *, tries: int = 32) -> np.ndarray:
    """Start headings of unicycles whose axle centres are at ``positions``.

    Heading 0 (facing +x) where the lookahead point lies in the agents' Q_delta (the
    environment contracted by delta + l, where their cells live); otherwise the first of
    ``tries`` equally spaced headings that puts it deepest inside. Raises ValueError
    naming the robot when no heading does (its axle centre is too close to a wall for a
    lookahead point with clearance delta + l).
    """
    import shapely

    p = np.asarray(positions, dtype=float)
    out = np.zeros(len(p))
    cand = np.arange(tries) * (2 * np.pi / tries)
    cand = np.mod(cand + np.pi, 2 * np.pi) - np.pi
    for i, q in enumerate(p):
        z = q + lookahead * np.array([1.0, 0.0])
        if agent_env.free.covers(shapely.Point(z[0], z[1])):
            continue
        zs = q + lookahead * np.stack([np.cos(cand), np.sin(cand)], axis=1)
        inside = shapely.covers(agent_env.free, shapely.points(zs))
        if not inside.any():
            raise ValueError(f"robot {i} at {q.tolist()}: no heading puts its lookahead point "
                             f"(l = {lookahead:g}) in Q contracted by {agent_env.delta:g}; start "
                             f"it at least {agent_env.delta:g} from every wall")
        clear = agent_env.clearance(zs)
        clear[~inside] = -np.inf
        out[i] = cand[int(np.argmax(clear))]
    return out


def localize(positions, tick: int, *, sigma: float, seed: int, region) -> np.ndarray:
    """Each robot's estimate of its own position at ``tick``: truth + N(0, sigma^2 I).

    The error of robot i at tick t comes from ``default_rng([seed, t, i])``: the same in
    any process and in any order. A map-aware localizer never reports a pose inside a
    wall, so an estimate outside Q is replaced by the nearest point of Q (it happens only
    when |e| exceeds the robot's clearance, which is >= delta)."""
    import shapely
    from shapely.ops import nearest_points

    p = np.asarray(positions, dtype=float)
    out = p.copy()
    for i in range(len(p)):
        q = p[i] + np.random.default_rng([int(seed), int(tick), i]).normal(0.0, sigma, 2)
        if not shapely.intersects_xy(region, q[0], q[1]):
            near = nearest_points(region, shapely.Point(q[0], q[1]))[0]
            q = np.array([near.x, near.y])
        out[i] = q
    return out
