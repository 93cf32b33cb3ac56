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

__all__ = ["InputError", "check_ring", "check_region", "check_agents"]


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


def check_region(boundary, obstacles) -> Polygon:
    """B minus the obstacles, each obstacle strictly inside B and disjoint from the others."""
    outer = check_ring("boundary", boundary)
    holes = [check_ring(f"obstacles[{k}]", o) for k, o in enumerate(obstacles)]
    for k, h in enumerate(holes):
        if not outer.contains(h):
            outside = h.difference(outer).area
            what = f"{outside:.4g} of its area is outside" if outside > 0 else "it touches it"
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


def check_agents(env: Environment, agents) -> None:
    """Every agent inside the polygonal Q_delta (which lies inside the true Q_delta)."""
    pts = np.asarray(agents, dtype=float).reshape(-1, 2)
    if env.free.is_empty:
        raise InputError("delta", f"Q_delta is empty: delta={env.delta} is larger than "
                                  "the environment's inradius")
    d = env.distance_to_free(pts)
    bad = np.flatnonzero(d > env.tol)
    if len(bad):
        i = int(bad[0])
        clearance = float(env.clearance(pts[i:i + 1])[0])
        raise InputError(
            f"agents[{i}]",
            f"agent {i} at {pts[i].tolist()} is outside Q_delta by {d[i]:.4g} "
            f"(clearance to walls {clearance:.4g} < delta {env.delta})")
