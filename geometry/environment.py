"""The environment Q and its delta-contraction Q_delta, prepared once for fast queries.

Q = B minus the obstacles. Q_delta = {q in Q : dist(q, dQ) >= delta}. Its exact boundary
has circular arcs of radius delta around the concave vertices of Q; we approximate each
arc by a *circumscribed* polyline, so the polygon we return lies inside the true Q_delta
and Theorem 1's guarantee (agents stay at least delta from every wall) holds for the true
delta, not only for the polygon.

Why circumscribed: an inscribed chord of a quarter arc split into ``q`` pieces cuts
``delta * (1 - cos(pi / 4q))`` into the clearance. Offsetting by
``delta / cos(pi / 4q)`` instead makes every chord tangent to (or outside) the true arc.
GEOS rounds the number of pieces per fillet, so the first guess can still cut in by a
hair; :func:`contract` measures the clearance exactly (segment-to-segment distances in
GEOS) and enlarges the offset until the polygon's boundary is at least delta from dQ.

This module does no I/O: it takes arrays, returns new objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.polygon import orient

__all__ = ["Environment", "build_environment", "contract", "polygons", "DEFAULT_ARC_SEGMENTS"]

#: Segments per quarter circle on the arcs of Q_delta (GEOS ``quad_segs``).
DEFAULT_ARC_SEGMENTS = 8
#: Maps with more edges than this have their edges filtered by box (see edges_in_box).
INDEX_MIN_EDGES = 128
#: ... and with more than this, through an STRtree (see edges_in_box).
TREE_MIN_EDGES = 8192
#: A convex Q_delta of at most this many edges is clipped against directly (convex_walls).
CONVEX_MAX_EDGES = 64
#: Columns of Environment.edge_table.
TABLE_COLUMNS = ("ax", "ay", "bx", "by", "dx", "dy", "nx", "ny", "dd", "length", "tol_length",
                 "reflex")


def polygons(geom) -> list[Polygon]:
    """The polygons of a (multi)polygon or collection, empty parts left out."""
    return _polygons(geom)


def _polygons(geom) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    if isinstance(geom, MultiPolygon):
        return list(geom.geoms)
    # GeometryCollection from a degenerate buffer: keep the areal parts only.
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon) and not g.is_empty]


def contract(region: Polygon, delta: float, *, arc_segments: int = DEFAULT_ARC_SEGMENTS):
    """Return the polygonal delta-contraction of ``region``, lying inside the true one.

    Parameters
    ----------
    region : shapely Polygon (with holes)
        The environment Q.
    delta : float
        Clearance, > 0, in the scenario's length unit.
    arc_segments : int, keyword-only
        Segments per quarter circle on the concave arcs.

    Returns
    -------
    (geometry, offset) : the contracted (Multi)Polygon, possibly empty when delta is larger
        than Q's inradius, and the offset actually used (>= delta).
    """
    if not delta > 0:
        raise ValueError(f"delta must be > 0, got {delta!r}")
    if arc_segments < 1:
        raise ValueError(f"arc_segments must be >= 1, got {arc_segments!r}")
    offset = delta / math.cos(math.pi / (4 * arc_segments))
    boundary = region.boundary
    for _ in range(8):
        free = region.buffer(-offset, quad_segs=arc_segments)
        if free.is_empty:
            return free, offset
        clearance = shapely.distance(free.boundary, boundary)
        if clearance >= delta * (1 - 1e-12):
            return free, offset
        # chord distances scale with the offset: rescale (GEOS may merge fillet pieces)
        offset *= (delta / max(clearance, 1e-3 * delta)) * (1 + 1e-9)
    raise RuntimeError("could not contract the region to the requested clearance")


@dataclass(frozen=True, eq=False)
class Environment:
    """Q and Q_delta with the edge arrays that the visibility sweep needs.

    Edges of Q_delta are oriented so that the free space is on their *left* (exterior
    rings counter-clockwise, holes clockwise). ``edge_prev[k]`` is the edge that ends where
    edge ``k`` starts, so the free-space wedge at vertex ``edge_a[k]`` is known.
    """

    region: Polygon
    delta: float
    arc_segments: int
    offset: float
    free: Polygon | MultiPolygon
    components: tuple[Polygon, ...]
    edge_a: np.ndarray
    edge_b: np.ndarray
    edge_prev: np.ndarray
    edge_component: np.ndarray
    scale: float
    tol: float
    _region_boundary: object = field(repr=False)
    #: derived data built on first use (edge index, reflex flags): a per-tick map from a
    #: scan that is used for one cell never pays for them
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def n_edges(self) -> int:
        return len(self.edge_a)

    @property
    def edge_reflex(self) -> np.ndarray:
        """True where the vertex ``edge_a[k]`` is not a strictly convex corner of Q_delta.

        Reflex vertices (and, conservatively, flat ones) are where the free space stops
        being locally convex; the cell code's convex fast path needs none inside a cell.
        """
        out = self._cache.get("reflex")
        if out is None:
            d_out = self.edge_b - self.edge_a
            d_in = d_out[self.edge_prev]
            cross = d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]
            size = np.hypot(*d_in.T) * np.hypot(*d_out.T)
            out = self._cache["reflex"] = cross <= 1e-12 * size
        return out

    @property
    def convex_walls(self) -> list | None:
        """For a Q_delta that is one convex polygon of at most ``CONVEX_MAX_EDGES`` edges,
        its edges as (ax, ay, dx, dy, length) floats; None for any other."""
        if "convex" not in self._cache:
            walls = None
            if (len(self.components) == 1 and not self.components[0].interiors
                    and self.n_edges <= CONVEX_MAX_EDGES and not self.edge_reflex.any()):
                d = self.edge_b - self.edge_a
                walls = [(ax, ay, dx, dy, math.hypot(dx, dy))
                         for (ax, ay), (dx, dy) in zip(self.edge_a.tolist(), d.tolist())]
            self._cache["convex"] = walls
        return self._cache["convex"]

    @property
    def free_bounds(self) -> tuple[float, float, float, float]:
        """(minx, miny, maxx, maxy) of Q_delta as floats (GEOS asked once)."""
        out = self._cache.get("bounds")
        if out is None:
            out = self._cache["bounds"] = tuple(float(c) for c in self.free.bounds)
        return out

    @property
    def edge_table(self) -> np.ndarray:
        """Per-edge numbers the sweeps read, one row per edge (read-only), columns
        ``TABLE_COLUMNS``: a, b, d = b - a, the normal (d_y, -d_x), |d|^2 (1 for a
        zero-length edge), |d|, tol |d| and the reflex flag of the start vertex.

        One gather of a row set gives a local cell everything about its walls, and the
        brute-force view reads the same numbers, so both compute the same distances."""
        out = self._cache.get("table")
        if out is None:
            a, b = self.edge_a, self.edge_b
            d = b - a
            dd = np.einsum("ij,ij->i", d, d)
            elen = np.sqrt(dd)
            out = np.column_stack([a, b, d, d[:, 1], -d[:, 0], np.where(dd > 0, dd, 1.0), elen,
                                   self.tol * elen, self.edge_reflex.astype(float)])
            out.flags.writeable = False
            self._cache["table"] = out
        return out

    @property
    def edge_columns(self) -> np.ndarray:
        """``edge_table`` transposed (one contiguous row per column): what a product
        with a few half-planes reads, and reduces along the short axis."""
        out = self._cache.get("columns")
        if out is None:
            out = np.ascontiguousarray(self.edge_table.T)
            out.flags.writeable = False
            self._cache["columns"] = out
        return out

    def warm(self) -> "Environment":
        """Build the lazy caches now (the reflex flags, the convex walls, the edge table,
        the edge index): a process about to fork workers does it once instead of once
        per worker."""
        _ = self.edge_reflex, self.convex_walls, self.edge_columns, self.free_bounds
        if self.n_edges:
            a, b = self.edge_a[0], self.edge_a[0]
            self.edges_in_box(float(a[0]), float(a[1]), float(b[0]), float(b[1]))
        return self

    def edges_in_box(self, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
        """Indices (ascending) of the edges whose bounding box meets [x0, x1] x [y0, y1].

        Maps of up to ``INDEX_MIN_EDGES`` edges return every index (filtering them costs
        more than it culls). Up to ``TREE_MIN_EDGES``, the edges' boxes are compared in
        four vectorised tests: 11-16 us a query on 185-2,776 edges against 24-38 us for
        an STRtree's (a box to build, GEOS's traversal, a sort), even at 8,536 edges.
        Larger maps use an STRtree built on first use. Both return the same edges.
        """
        n = self.n_edges
        if n <= INDEX_MIN_EDGES:
            return np.arange(n)
        if n <= TREE_MIN_EDGES:
            if x0 > x1:  # a box given corner to corner either way, as shapely.box takes it
                x0, x1 = x1, x0
            if y0 > y1:
                y0, y1 = y1, y0
            bx0, by0, bx1, by1 = self._edge_boxes()
            hit = bx0 <= x1
            hit &= bx1 >= x0
            hit &= by0 <= y1
            hit &= by1 >= y0
            return hit.nonzero()[0]
        tree = self._cache.get("tree")
        if tree is None:
            tree = self._cache["tree"] = shapely.STRtree(
                shapely.linestrings(np.stack([self.edge_a, self.edge_b], axis=1)))
        return np.sort(tree.query(shapely.box(x0, y0, x1, y1)))

    def _edge_boxes(self):
        """(minx, miny, maxx, maxy) of every edge, as four contiguous arrays."""
        out = self._cache.get("boxes")
        if out is None:
            lo = np.minimum(self.edge_a, self.edge_b)
            hi = np.maximum(self.edge_a, self.edge_b)
            out = self._cache["boxes"] = tuple(np.ascontiguousarray(c) for c in
                                               (lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]))
        return out

    def clearance(self, points) -> np.ndarray:
        """Signed distance to dQ: positive inside Q, negative outside (exact, GEOS)."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        geoms = shapely.points(pts)
        d = shapely.distance(geoms, self._region_boundary)
        inside = shapely.contains_xy(self.region, pts[:, 0], pts[:, 1]) | (d == 0)
        return np.where(inside, d, -d)

    def in_true_free_space(self, points, *, atol: float = 1e-9) -> np.ndarray:
        """Theorem 1's test: clearance >= delta - atol, for the true delta."""
        return self.clearance(points) >= self.delta - atol

    def contains(self, x: float, y: float) -> bool:
        """Whether (x, y) lies in the polygonal Q_delta (its boundary excluded).

        The point test of every cell: ``shapely.lib.contains_xy`` on the prepared Q_delta,
        the function ``shapely.contains_xy`` calls after its argument handling (half the
        cost of one test)."""
        return bool(shapely.lib.contains_xy(self.free, x, y))

    def in_region(self, x: float, y: float) -> bool:
        """Whether (x, y) lies in Q (its boundary included): ``shapely.lib.intersects_xy``
        on the prepared Q, without ``shapely.intersects_xy``'s argument handling (an
        agent asks it of every position it receives)."""
        return bool(shapely.lib.intersects_xy(self.region, x, y))

    def distance_to_free(self, points) -> np.ndarray:
        """Distance from each point to the polygonal Q_delta (0 inside)."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        return shapely.distance(shapely.points(pts), self.free)

    def component_of(self, point) -> int:
        """Index of the Q_delta component holding ``point`` (nearest one if on its edge)."""
        pt = shapely.Point(float(point[0]), float(point[1]))
        d = [c.distance(pt) for c in self.components]
        return int(np.argmin(d))


def edge_arrays(comps):
    """Oriented edges of polygons: (a, b, index of the previous edge, component index)."""
    a_list, b_list, prev_list, comp_list = [], [], [], []
    base = 0
    for ci, poly in enumerate(comps):
        for ring in [poly.exterior, *poly.interiors]:
            xy = np.asarray(ring.coords, dtype=float)[:-1]
            n = len(xy)
            a_list.append(xy)
            b_list.append(np.roll(xy, -1, axis=0))
            prev_list.append(base + (np.arange(n) - 1) % n)
            comp_list.append(np.full(n, ci))
            base += n
    if not a_list:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    return (np.concatenate(a_list), np.concatenate(b_list), np.concatenate(prev_list),
            np.concatenate(comp_list))


def _tolerance(scale: float, bounds) -> float:
    """1e-9 of the scene, but never below the coordinates' own resolution (a small scene
    far from the origin). An absolute floor of 1e-9 was 1e-7 of a scene 0.01 wide: points
    8.7e-10 inside were snapped onto the boundary, and with arc edges shorter than that a
    point was "on" 11 edges at once and lost 20 % of its cell (found by a stress search)."""
    magnitude = max((abs(float(c)) for c in bounds if math.isfinite(c)), default=0.0)
    return max(1e-9 * scale if math.isfinite(scale) else 0.0, 1e-13 * magnitude, 1e-300)


def build_environment(boundary, obstacles=(), *, delta: float,
                      arc_segments: int = DEFAULT_ARC_SEGMENTS) -> Environment:
    """Build Q from rings (either orientation) and contract it by ``delta``.

    The rings must already be valid (the scenario model checks that); this function only
    orients and prepares them.
    """
    region = orient(Polygon(boundary, [list(o) for o in obstacles]), sign=1.0)
    free, offset = contract(region, delta, arc_segments=arc_segments)
    comps = tuple(orient(p, sign=1.0) for p in _polygons(free))
    edge_a, edge_b, edge_prev, edge_comp = edge_arrays(comps)
    minx, miny, maxx, maxy = region.bounds
    scale = float(math.hypot(maxx - minx, maxy - miny))
    shapely.prepare(region)
    if not free.is_empty:
        shapely.prepare(free)
    boundary_geom = region.boundary
    shapely.prepare(boundary_geom)
    return Environment(
        region=region, delta=float(delta), arc_segments=int(arc_segments), offset=offset,
        free=free, components=comps, edge_a=edge_a, edge_b=edge_b, edge_prev=edge_prev,
        edge_component=edge_comp, scale=scale, tol=_tolerance(scale, region.bounds),
        _region_boundary=boundary_geom,
    )
