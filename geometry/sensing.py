"""Map-free agents: the sensor (visibility polygon of Q) and the local delta-contraction.

worldsim plays an omnidirectional range sensor: from p it returns the visibility polygon
of *Q* (not of Q_delta), each edge marked ``obstacle`` (it lies on a wall) or free (a
window onto unseen space). An agent without a map builds its free space from that scan:

    F = V_Q(p)  minus  the union over obstacle edges e of  buffer(e, delta)

and computes its visibility polygon inside F. Why the visible obstacle edges are enough:
take any q with [p, q] in Q_delta... and conversely let [p, q] leave Q_delta; follow the
segment from p and stop at the first point x where dist(x, dQ) = delta. Every point of
[p, x] is at distance >= delta from dQ, so the disc of radius delta around x is in Q and
touches dQ at a point w; the segment [p, w] stays in Q (it lies in the union of the
segment [p, x], which has clearance >= delta, and the disc's radius [x, w], which is in the
closed disc), so w is *visible* from p: it lies on a visible obstacle edge. Hence the
first point where a segment from p comes within delta of a wall is within delta of a wall
p can see, and subtracting the delta-buffers of the visible obstacle edges from V_Q(p)
cuts every segment exactly where Q_delta does. Points beyond windows are not visible in
Q, so not in Q_delta-visibility either. The polygonal arcs use the same circumscribed
offset as :func:`geometry.environment.contract`, so the two constructions agree up to the
arc resolution (GEOS may place the arc vertices of a segment buffer and of a polygon
buffer at different phases).
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.polygon import orient

from .environment import Environment, _polygons, _tolerance, edge_arrays
from .visibility import visibility_polygon

__all__ = ["scan_exact", "scan_lidar", "environment_of_region", "local_environment"]


def environment_of_region(region: Polygon, *, tol_scale: float | None = None) -> Environment:
    """An Environment whose free space is ``region`` itself (no contraction): for sensing."""
    comps = tuple(orient(p, sign=1.0) for p in _polygons(region))
    edge_a, edge_b, edge_prev, edge_comp = edge_arrays(comps)
    minx, miny, maxx, maxy = region.bounds
    scale = tol_scale or float(math.hypot(maxx - minx, maxy - miny))
    free = shapely.MultiPolygon(comps) if len(comps) > 1 else (comps[0] if comps else Polygon())
    if not free.is_empty:
        shapely.prepare(free)
    return Environment(region=free, delta=0.0, arc_segments=0, offset=0.0, free=free,
                       components=comps, edge_a=edge_a, edge_b=edge_b, edge_prev=edge_prev,
                       edge_component=edge_comp,
                       scale=scale, tol=_tolerance(scale, region.bounds),
                       _region_boundary=free.boundary)


def _mark_edges(q_env: Environment, verts: np.ndarray) -> np.ndarray:
    """True for scan edges lying on a wall of Q: both ends and the midpoint on one wall."""
    nxt = np.roll(verts, -1, axis=0)
    tol = 1e-7 * max(1.0, q_env.scale)
    a, b = q_env.edge_a, q_env.edge_b
    e = b - a
    length = np.hypot(e[:, 0], e[:, 1])

    def dist_to_walls(pts):  # (k, m) point-segment distances
        w = pts[:, None, :] - a[None, :, :]
        t = np.clip((w * e[None]).sum(-1) / np.maximum(length ** 2, 1e-300), 0.0, 1.0)
        c = a[None] + t[..., None] * e[None]
        return np.hypot(*(pts[:, None, :] - c).transpose(2, 0, 1))

    ok = (dist_to_walls(verts) <= tol) & (dist_to_walls(nxt) <= tol) & \
        (dist_to_walls(0.5 * (verts + nxt)) <= tol)
    return ok.any(axis=1)


def scan_exact(q_env: Environment, p, *, max_range: float | None = None):
    """The exact polygon sensor: (vertices (k, 2), obstacle flags (k,)) of V_Q(p)."""
    v = visibility_polygon(q_env, p, max_range=max_range)
    if max_range is not None:
        # a range sensor sees nothing beyond r: cut the polygon at the disc (its arcs
        # become window edges, since they lie on no wall)
        p = np.asarray(p, float)
        view = shapely.make_valid(Polygon(v)).intersection(
            Point(float(p[0]), float(p[1])).buffer(max_range, quad_segs=32))
        part = min(_polygons(view), key=lambda g: g.distance(Point(*p)))
        v = np.asarray(orient(part, 1.0).exterior.coords)[:-1]
    return v, _mark_edges(q_env, v)


def scan_lidar(q_env: Environment, p, beams: int, *, max_range: float | None = None):
    """A lidar-like scan: ``beams`` rays; consecutive hits on one wall make an obstacle edge."""
    p = np.asarray(p, float)
    ang = np.linspace(-math.pi, math.pi, beams, endpoint=False)
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    a, b = q_env.edge_a - p, q_env.edge_b - p
    e = b - a
    den = d[:, 0:1] * e[None, :, 1] - d[:, 1:2] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[:, 0] * e[:, 1] - a[:, 1] * e[:, 0])[None, :] / den
        u = (a[None, :, 0] * d[:, 1:2] - a[None, :, 1] * d[:, 0:1]) / den
    ok = (den != 0) & (t > 1e-12) & (u >= 0) & (u <= 1)
    t = np.where(ok, t, np.inf)
    hit = np.argmin(t, axis=1)
    dist = t[np.arange(beams), hit]
    limit = max_range if max_range is not None else math.inf
    wall = np.isfinite(dist) & (dist <= limit)
    dist = np.minimum(dist, limit if math.isfinite(limit) else dist)
    verts = p + d * dist[:, None]
    flags = wall & np.roll(wall, -1) & (hit == np.roll(hit, -1))
    return verts, flags


def local_environment(p, verts, obstacle, *, delta: float, offset: float,
                      arc_segments: int, sensor_range: float | None = None) -> Environment:
    """The agent's own Q_delta around p, from one scan (see the module docstring).

    With a range-limited sensor a wall just beyond the range is unseen, yet its delta
    band reaches inside; only the disc of radius ``sensor_range - offset`` is certain,
    so the free space is cut there.
    """
    view = shapely.make_valid(Polygon(np.asarray(verts, float)))
    walls = [LineString([tuple(verts[k]), tuple(verts[(k + 1) % len(verts)])])
             for k in np.flatnonzero(np.asarray(obstacle, bool))]
    free = view
    if walls:
        grown = shapely.union_all([w.buffer(offset, quad_segs=arc_segments) for w in walls])
        free = view.difference(grown)
    if sensor_range is not None:
        free = free.intersection(Point(float(p[0]), float(p[1])).buffer(
            max(sensor_range - offset, 0.0), quad_segs=32))
    parts = _polygons(free)
    if not parts:
        return environment_of_region(Polygon())
    pt = Point(float(p[0]), float(p[1]))
    own = min(parts, key=lambda g: g.distance(pt))
    return environment_of_region(own)
