"""Where a new robot can stand: the clear point of Q_delta nearest to where it was asked
for (worldsim's spawns).

A robot cannot be put where another one stands: two bodies of radius R overlap closer
than 2R, and two point agents on one point share one cell and move together for good. A
spawn point is checked against the scenario's starts before a run, but where the other
robots are when the spawn comes is known only while running, so the simulator moves a
spawn onto a taken spot to the nearest clear point instead (waiting for the spot to
clear would hold every agent that counts the newcomer as a contact, and forever when a
robot has come to rest there).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
import shapely.ops
from shapely.geometry import Point, Polygon

from .environment import Environment
from .visibility import visibility_polygon

__all__ = ["QUAD_SEGS", "OVERREACH", "spot_taken", "nearest_clear_point"]

#: segments per quarter circle of the discs kept clear (a polygon circumscribing each)
QUAD_SEGS = 64
#: the circumscribing polygon's vertices lie at this multiple of the clearance
#: (1 / cos(pi / 256) = 1.000075)
OVERREACH = 1.0 / math.cos(math.pi / (4 * QUAD_SEGS))


def spot_taken(point, others, clearance: float) -> bool:
    """Whether any of ``others`` ((n, 2)) stands closer than ``clearance`` to ``point``."""
    pts = np.asarray(others, dtype=float).reshape(-1, 2)
    if not len(pts):
        return False
    d = np.hypot(pts[:, 0] - float(point[0]), pts[:, 1] - float(point[1]))
    return bool(d.min() < clearance)


def nearest_clear_point(env: Environment, point, others, clearance: float):
    """The point of Q_delta nearest to ``point`` that is at least ``clearance`` from each
    of ``others``: ``point`` itself when it is clear, None when no point of Q_delta is.

    Points ``point`` sees (its visibility polygon in Q_delta) come first: a robot asked
    for in a crowded room is put in that room, not behind a thin wall that happens to be
    nearer. Only when the whole visible region is taken is the rest of Q_delta searched.
    Both searches look in a disc around ``point`` that doubles until it holds an
    answer, so a spawn into a large swarm costs what its neighbourhood costs.

    Near-optimal, not exact: the discs are kept clear as polygons circumscribing them
    (edges at ``clearance``, vertices at ``OVERREACH`` x ``clearance`` = 1.000075 x from
    the centre), and the answer is taken from the region shrunk by a hair (1e-9 of the
    map). So it lies strictly inside Q_delta, at least ``clearance`` from every robot
    (checked again with exact distances: an answer that failed the check would be None,
    never a wrong point), and no farther from ``point`` than the nearest point that is
    ``OVERREACH x clearance`` from every robot.

    Parameters
    ----------
    env : Environment
    point : (2,) where the robot was asked for, in Q_delta.
    others : (n, 2) where the other robots stand.
    clearance : float > 0, the least distance from each of them.
    """
    p = np.asarray(point, dtype=float).reshape(2)
    pts = np.asarray(others, dtype=float).reshape(-1, 2)
    clearance = float(clearance)
    if not spot_taken(p, pts, clearance):
        return p.copy()
    hair = 1e-9 * env.scale
    # a disc's polygon with n vertices on radius R has its edges at R cos(pi / n)
    rad = (clearance + hair) * OVERREACH
    here = Point(float(p[0]), float(p[1]))
    minx, miny, maxx, maxy = env.free.bounds
    whole = math.hypot(maxx - minx, maxy - miny) + math.hypot(*(p - (minx, miny)))
    gap = np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1])
    for seen_only in (True, False):
        # a window around p, widened until it holds an answer: robots farther than
        # reach + rad cannot take a point of the window, nor can anything outside it be
        # nearer than an answer inside its inscribed radius
        reach = 4.0 * rad
        while True:
            last = reach >= whole
            window = here.buffer(reach, quad_segs=QUAD_SEGS)
            space = env.free.intersection(window)
            if seen_only:
                seen = Polygon(visibility_polygon(env, p, max_range=reach)).buffer(0)
                space = space.intersection(seen)
            near = pts[gap < reach + rad]
            taken = shapely.union_all(shapely.buffer(shapely.points(near), rad,
                                                     quad_segs=QUAD_SEGS))
            free = space.difference(taken).buffer(-hair)
            if not free.is_empty:
                q = shapely.ops.nearest_points(free, here)[0]
                q = np.array([q.x, q.y])
                if last or math.hypot(*(q - p)) <= reach / OVERREACH:
                    if env.contains(q[0], q[1]) and not spot_taken(q, pts, clearance):
                        return q
                    return None  # (never seen: the exact check refuses GEOS's answer)
            if last:
                break
            reach *= 2.0
    return None
