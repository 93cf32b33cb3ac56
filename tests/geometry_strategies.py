"""Hypothesis strategies for random environments (shared by the geometry tests)."""

import math

from hypothesis import strategies as st
from shapely.geometry import Polygon


@st.composite
def polygon_with_holes(draw, *, max_vertices: int = 12, max_holes: int = 4):
    """(boundary, holes, delta): a star-shaped room 3 to 6 units from the origin with up
    to ``max_holes`` convex holes 0.05 apart and 0.3 inside it."""
    n = draw(st.integers(5, max_vertices))
    radii = draw(st.lists(st.floats(3.0, 6.0), min_size=n, max_size=n))
    jit = draw(st.lists(st.floats(-0.3, 0.3), min_size=n, max_size=n))
    ang = [2 * math.pi * (k + 0.5 + j) / n for k, j in enumerate(jit)]
    boundary = [(r * math.cos(a), r * math.sin(a)) for r, a in zip(radii, ang)]
    outer = Polygon(boundary)
    holes = []
    for _ in range(draw(st.integers(0, max_holes))):
        cx = draw(st.floats(-3, 3))
        cy = draw(st.floats(-3, 3))
        k = draw(st.integers(3, 6))
        rad = draw(st.floats(0.2, 0.9))
        a0 = draw(st.floats(0, math.pi))
        h = Polygon([(cx + rad * math.cos(a0 + 2 * math.pi * j / k),
                      cy + rad * math.sin(a0 + 2 * math.pi * j / k)) for j in range(k)])
        if outer.buffer(-0.3).contains(h) and all(h.distance(o) > 0.05 for o in holes):
            holes.append(h)
    delta = draw(st.floats(0.02, 0.3))
    return boundary, [list(h.exterior.coords)[:-1] for h in holes], delta
