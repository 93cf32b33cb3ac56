"""Independent references written straight from the definitions (GEOS via shapely).

Nothing here calls the code under test.
"""

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon


def visible_true_delta(region: Polygon, delta: float, p, qs) -> np.ndarray:
    """q visible from p iff the closed segment [p, q] stays >= delta from dQ (and in Q)."""
    segs = shapely.linestrings([[tuple(p), tuple(q)] for q in qs])
    d = shapely.distance(segs, region.boundary)
    inside = shapely.contains_xy(region, np.asarray(qs)[:, 0], np.asarray(qs)[:, 1])
    return (d >= delta) & inside


def nearest_agent(points, qs) -> np.ndarray:
    pts = np.asarray(points)
    qs = np.asarray(qs)
    d = ((qs[:, None, :] - pts[None, :, :]) ** 2).sum(-1)
    return np.argmin(d, axis=1)


def segment_in(free, p, q, tol=1e-7) -> bool:
    return free.buffer(tol).covers(LineString([tuple(p), tuple(q)]))


def grid(bounds, nx, ny, *, jitter_seed=None):
    minx, miny, maxx, maxy = bounds
    xs = np.linspace(minx, maxx, nx + 2)[1:-1]
    ys = np.linspace(miny, maxy, ny + 2)[1:-1]
    g = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    if jitter_seed is not None:
        rng = np.random.default_rng(jitter_seed)
        g = g + rng.uniform(-0.3, 0.3, g.shape) * [(maxx - minx) / nx, (maxy - miny) / ny]
    return g
