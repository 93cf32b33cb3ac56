"""Geometric validation of scenario input: pure functions that name the bad field.

Each check raises :class:`InputError` with ``field`` (a JSON path such as
``obstacles[2]``) and a one-line ``reason``; callers turn it into a CLI error.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LinearRing, Polygon
from shapely.validation import explain_validity

from .environment import Environment
from .local import COINCIDENT, coincident_radius

__all__ = ["InputError", "check_ring", "check_region", "check_delta", "check_agents", "check_scale",
           "MAX_COORDINATE", "MAX_OFFSET_RATIO", "EXTENT_RANGE"]

#: |x| and |y| of any vertex at most this (a georeferenced map, UTM say, is ~1e7)
MAX_COORDINATE = 1e12
#: and at most this many times the map's size: a float's spacing at |x| is ~2e-16 |x|,
#: and the geometry works to ~1e-9 of the map's size (measured: scene_b shrunk to 1.2e-4
#: across and moved to 1e9 lost every cell's mass, and "converged" at step 0)
MAX_OFFSET_RATIO = 1e6
#: the boundary's size (the longer side of its box) within this range: a cell's polar
#: moment grows as the fourth power of the map's size and GEOS's predicates as the
#: square, so far outside it they over- or underflow (measured: scene_b scaled by 1e100
#: overflowed the moments, by 1e160 GEOS refused its own coordinates, by 1e-200 the
#: area underflowed to zero)
EXTENT_RANGE = (1e-6, 1e9)
#: delta at least this fraction of the map's size (the geometry works to ~1e-9 of it)
MIN_DELTA_RATIO = 1e-9


class InputError(ValueError):
    """Bad input, with the JSON path of the offending field."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def check_ring(field: str, coords) -> Polygon:
    """A simple, non-degenerate ring (either orientation); returns its polygon."""
    xy = np.asarray(coords, dtype=float)
    if len(xy) >= 2 and np.all(xy[0] == xy[-1]):
        xy = xy[:-1]  # an explicitly closed ring is fine
    if len(np.unique(xy, axis=0)) < 3:
        raise InputError(field, "degenerate ring: fewer than 3 distinct vertices")
    step = np.diff(np.vstack([xy, xy[:1]]), axis=0)
    if np.any(np.all(step == 0, axis=1)):
        k = int(np.flatnonzero(np.all(step == 0, axis=1))[0])
        raise InputError(field, f"degenerate ring: vertex {k} repeats the next one")
    rel = xy - xy[0]
    extent = float(np.abs(rel).max())
    far = rel[int(np.argmax(np.hypot(rel[:, 0], rel[:, 1])))]
    spread = float(np.abs(far[0] * rel[:, 1] - far[1] * rel[:, 0]).max())
    if spread <= 1e-12 * extent * extent:
        raise InputError(field, "degenerate ring: zero area (collinear vertices)")
    ring = LinearRing(xy)
    if not ring.is_simple:
        raise InputError(field, f"self-intersecting ring ({explain_validity(Polygon(ring))})")
    poly = Polygon(ring)
    if not poly.area > 0:
        raise InputError(field, "degenerate ring: zero area")
    return poly


def check_scale(boundary, obstacles) -> None:
    """Coordinates and the map's size within what float arithmetic here carries (see
    :data:`MAX_COORDINATE`, :data:`EXTENT_RANGE`)."""
    xy = np.asarray(boundary, dtype=float).reshape(-1, 2)
    if len(xy):
        extent = float((xy.max(0) - xy.min(0)).max())
        lo, hi = EXTENT_RANGE
        if extent > 0 and not lo <= extent <= hi:
            raise InputError("boundary", f"the map is {extent:.3g} across, outside "
                                         f"[{lo:g}, {hi:g}]: give it in other units")
    else:
        extent = 0.0
    for field, coords in [("boundary", boundary)] + [(f"obstacles[{k}]", o)
                                                      for k, o in enumerate(obstacles)]:
        xy = np.asarray(coords, dtype=float).reshape(-1, 2)
        big = float(np.abs(xy).max(initial=0.0))
        if not big <= MAX_COORDINATE:
            raise InputError(field, f"a coordinate of magnitude {big:.6g} is beyond "
                                    f"{MAX_COORDINATE:g}: move the map's origin nearer")
        if extent > 0 and big > MAX_OFFSET_RATIO * extent:
            raise InputError(field, f"a coordinate of magnitude {big:.6g} is more than "
                                    f"{MAX_OFFSET_RATIO:g} times the map's size ({extent:.3g}): "
                                    "floats that far from 0 lose the precision the geometry "
                                    "needs; move the map's origin nearer")


def check_delta(delta: float, region: Polygon) -> None:
    """delta at least :data:`MIN_DELTA_RATIO` of the map's size: below it the contraction
    is within float noise of Q itself and its clearance cannot be measured (measured: a
    6 x 4 room with delta 1e-40 made the contraction fail after its 8 tries)."""
    minx, miny, maxx, maxy = region.bounds
    size = max(maxx - minx, maxy - miny)
    if delta < MIN_DELTA_RATIO * size:
        raise InputError("delta", f"{delta:g} is below {MIN_DELTA_RATIO:g} of the map's size "
                                  f"({size:.3g}), finer than its coordinates resolve: give "
                                  "delta in the map's units")


def check_region(boundary, obstacles) -> Polygon:
    """B minus the obstacles, each obstacle strictly inside B and disjoint from the others."""
    check_scale(boundary, obstacles)
    outer = check_ring("boundary", boundary)
    holes = [check_ring(f"obstacles[{k}]", o) for k, o in enumerate(obstacles)]
    for k, h in enumerate(holes):
        if not outer.contains_properly(h):
            outside = h.difference(outer).area
            if outside > 0:
                what = f"{outside:.4g} of its area is outside"
            else:
                at = shapely.get_coordinates(h.boundary.intersection(outer.boundary))
                where = f" at {[round(float(c), 12) + 0.0 for c in at[0]]}" if len(at) else ""
                what = f"it touches the boundary{where}; an obstacle on a wall is a notch " \
                       "in the boundary"
            raise InputError(f"obstacles[{k}]", f"obstacle not inside the boundary ({what})")
    if holes:
        tree = shapely.STRtree(holes)
        for k, h in enumerate(holes):
            for j in tree.query(h, predicate="intersects"):
                j = int(j)
                if j > k:
                    raise InputError(f"obstacles[{j}]",
                                     f"obstacle overlaps or touches obstacles[{k}]")
    region = Polygon(outer.exterior.coords, [h.exterior.coords for h in holes])
    if not region.is_valid:
        raise InputError("obstacles", f"invalid environment: {explain_validity(region)}")
    return region


def check_agents(env: Environment, agents, *, name: str = "agent {i}") -> None:
    """Every agent inside the polygonal Q_delta (which lies inside the true Q_delta).
    ``name``: how a message names point i (``"the point"`` for a lone spawn point)."""
    pts = np.asarray(agents, dtype=float).reshape(-1, 2)
    if len(pts):
        big = np.abs(pts).max(axis=1)
        if not float(big.max()) <= MAX_COORDINATE:
            i = int(np.argmax(~(big <= MAX_COORDINATE)))
            raise InputError(f"agents[{i}]", f"{name.format(i=i)} at {pts[i].tolist()} has a "
                                             f"coordinate beyond {MAX_COORDINATE:g}, far outside "
                                             "the map")
    if env.free.is_empty:
        raise InputError("delta", f"Q_delta is empty: delta={env.delta} is larger than "
                                  "the environment's inradius")
    d = env.distance_to_free(pts)
    bad = np.flatnonzero(d > env.tol)
    if len(bad):
        i = int(bad[0])
        clearance = float(env.clearance(pts[i:i + 1])[0])
        if clearance >= env.delta:
            # in the true Q_delta, not in its polygon: the arcs around concave corners are
            # circumscribed polylines, so the polygon lies a little inside (see
            # geometry.environment); "clearance 0.5 < delta 0.5" would say nothing
            why = (f"its clearance to the walls, {clearance:.6g}, is at least delta = "
                   f"{env.delta}, but Q_delta's polygon lies slightly inside the true Q_delta "
                   f"(its walls are offset by {env.offset / env.delta:.5g} delta, so that the "
                   f"corner arcs' chords keep delta; more arc_segments bring them nearer): "
                   f"move it {d[i]:.4g} farther from the walls")
        else:
            why = f"clearance to the walls {clearance:.6g} < delta = {env.delta}"
        raise InputError(
            f"agents[{i}]", f"{name.format(i=i)} at {pts[i].tolist()} is outside Q_delta by "
                            f"{d[i]:.4g} ({why})")
    # two agents nearer than the cells' coincident radius would share one cell for good
    # (each ignores the other: geometry.local.COINCIDENT)
    same = coincident_radius(env.free.bounds)
    pair = _pair_within(pts, same)
    if pair is not None:
        i, j = pair
        gap = float(np.hypot(*(pts[i] - pts[j])))
        raise InputError(f"agents[{j}]", f"agent {j} is {gap:.3g} from agent {i}, closer than "
                                         f"{same:.3g} ({COINCIDENT:g} of Q_delta's size): "
                                         "the two would share one cell")


def _pair_within(pts: np.ndarray, r: float) -> tuple[int, int] | None:
    """The first pair (i < j, in j's order) of points at most ``r`` apart, or None: a
    grid of cells r wide, each point against the 3 x 3 cells around it (no k-d tree:
    scipy.spatial is ~30 MB of RSS in every agent process that loads a scenario)."""
    if len(pts) < 2 or not r > 0:
        return None
    keys = np.floor((pts - pts.min(0)) / r).astype(np.int64).tolist()
    cells: dict[tuple[int, int], list[int]] = {}
    for j, (kx, ky) in enumerate(keys):
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for i in cells.get((kx + dx, ky + dy), ()):
                    if np.hypot(*(pts[i] - pts[j])) <= r:
                        return i, j
        cells.setdefault((kx, ky), []).append(j)
    return None
