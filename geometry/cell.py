"""Visibility-limited Voronoi cells (VLVC), their centroids, and the certificate radius.

``V*_{delta,i} = {q in V_i : [p_i, q] in Q_delta}`` (paper eq. 5/7), optionally intersected
with the sensing disc of radius r (Sec. III-E). Everything here is star-shaped w.r.t.
``p_i``: the visibility polygon, each Voronoi half-plane (it contains ``p_i``) and the disc.
So the cell is clipped in place with Sutherland-Hodgman per half-plane (exact for a star
polygon and a half-plane through which the star centre is kept), and the disc is applied
by splitting each edge at the circle and replacing the outer parts by arcs (radial
projection, which is exact for a star-shaped region).

The function takes the agent's own position and only the neighbour positions it was given:
agentd calls it with what it received, never with the whole swarm.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .density import Density, Moments, region_moments
from .environment import Environment
from .local import OBSTACLE, _clip_halfplane, coincident_radius, local_ring
from .visibility import _checked_point, visibility_polygon

__all__ = ["Cell", "compute_cell", "compute_voronoi_cell", "radial_extent", "sector_support",
           "OBSTACLE", "ARC"]

#: Edge label of an arc of the sensing disc.
ARC = -2


@dataclass(frozen=True, eq=False, init=False)
class Cell:
    """One agent's VLVC.

    ``ring`` is the polygon (visibility ∩ Voronoi) relative to nothing: absolute
    coordinates, CCW around ``position``; ``labels[k]`` names the source of edge
    ``ring[k] -> ring[k+1]`` (a neighbour index into the given list, or OBSTACLE). With a
    sensing range the true cell is ``ring`` ∩ disc(position, r); ``seg_a/seg_b`` and the
    arc angles describe that boundary exactly (relative to ``position``).
    """

    position: np.ndarray
    ring: np.ndarray
    labels: np.ndarray
    sensing_range: float | None
    seg_a: np.ndarray
    seg_b: np.ndarray
    seg_labels: np.ndarray
    arc_theta1: np.ndarray
    arc_theta2: np.ndarray
    moments: Moments
    rho: float
    neighbor_index: tuple[int, ...]

    def __init__(self, *, position, ring, labels, sensing_range, seg_a, seg_b, seg_labels,
                 arc_theta1, arc_theta2, moments, rho, neighbor_index):
        # one update of the instance dict: a frozen dataclass's generated __init__ calls
        # object.__setattr__ once per field, 5 us of a 150 us cell (frozen all the same:
        # the dataclass's __setattr__ still refuses any later assignment)
        vars(self).update(position=position, ring=ring, labels=labels,
                          sensing_range=sensing_range, seg_a=seg_a, seg_b=seg_b,
                          seg_labels=seg_labels, arc_theta1=arc_theta1, arc_theta2=arc_theta2,
                          moments=moments, rho=rho, neighbor_index=neighbor_index)

    @property
    def mass(self) -> float:
        return self.moments.mass

    @property
    def area(self) -> float:
        return self.moments.area

    @property
    def centroid(self) -> np.ndarray:
        return self.moments.centroid(self.position)

    @property
    def polar_moment(self) -> float:
        """int over the cell of |q - p|^2 phi(q) dq (the cell's term of H_vis)."""
        return self.moments.polar

    def outline(self, *, arc_segments: int = 64):
        """A shapely polygon of the cell (range disc sampled finely), for plots and tests."""
        import shapely
        from shapely.geometry import Point, Polygon

        if len(self.ring) < 3:
            return Polygon()
        poly = shapely.make_valid(Polygon(self.ring))
        if self.sensing_range is not None:
            disc = Point(*self.position).buffer(self.sensing_range, quad_segs=arc_segments)
            poly = poly.intersection(disc)
        return poly


def _clip_disc(ring: np.ndarray, labels: np.ndarray, r: float):
    """Split ring edges (relative to the centre) at |x| = r: inner segments, outer arcs."""
    aa = np.einsum("ij,ij->i", ring, ring)
    b = _following(ring)
    if float(aa.max()) <= r * r:  # all inside: the disc is convex
        return ring, b, labels, _EMPTY, _EMPTY
    a = ring
    d = b - a
    qa = np.einsum("ij,ij->i", d, d)
    hb = np.einsum("ij,ij->i", a, d)            # half the linear coefficient
    disc = hb * hb - qa * (aa - r * r)          # a quarter of the discriminant
    real = (disc > 0) & (qa > 0)
    # both roots at once (1 where the line misses the circle: the edge is outside)
    roots = np.where(real, (_ROOT_SIGNS * np.sqrt(np.where(real, disc, 0.0)) - hb)
                     / np.where(real, qa, 1.0), 1.0)
    s1 = np.minimum(np.maximum(roots[0], 0.0), 1.0)
    s2 = np.minimum(np.maximum(roots[1], s1), 1.0)
    # an end inside the disc is the vertex itself, not a + 1 * d: that differs from b by
    # an ulp, and the "outer piece" between them became an arc of 1e-10 rad and radius r
    # (r = 1e4: 2 % of the area, and rho = r)
    cut1 = s1 > 0.0
    cut2 = s2 < 1.0
    p1 = np.where(cut1[:, None], a + s1[:, None] * d, a)
    p2 = np.where(cut2[:, None], a + s2[:, None] * d, b)
    # inner piece [p1, p2]; outer pieces [a, p1] and [p2, b] become arcs
    keep = s2 > s1
    sel = np.concatenate([cut1, cut2])
    u = np.concatenate([a, p2])[sel]
    v = np.concatenate([p1, b])[sel]
    th1 = np.arctan2(u[:, 1], u[:, 0])
    th2 = th1 + np.arctan2(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0], np.einsum("ij,ij->i", u, v))
    # fp leftovers (a ~1e-16 "outer piece" at a vertex equal to the centre, or one of
    # length 0) are no arcs: counted, they would claim the cell reaches r there (rho,
    # radial extent)
    nonzero = np.abs(th2 - th1) > 1e-12
    return p1[keep], p2[keep], labels[keep], th1[nonzero], th2[nonzero]


_ROOT_SIGNS = np.array([[-1.0], [1.0]])


def compute_cell(env: Environment, position, neighbors, *, density: Density | None = None,
                 sensing_range: float | None = None, cull: bool = True) -> Cell:
    """The VLVC of the agent at ``position`` given the ``neighbors`` it knows.

    Parameters
    ----------
    env : Environment
    position : (2,) the agent's position, in Q_delta (its boundary included).
    neighbors : (n, 2) positions of the other agents this agent knows (may be empty).
        Agents farther than twice the resulting ``rho`` cannot change the cell.
    density : Density, keyword-only; uniform by default.
    sensing_range : float or None, keyword-only; r of eq. (13)/(14).
    cull : bool, keyword-only
        True (default): only the edges that meet the agent's Voronoi polygon are looked
        at (see :mod:`geometry.local`), so a cell costs what its neighbourhood costs. False: the
        brute-force construction (visibility polygon over every edge of Q_delta, then one
        clip per neighbour), kept as the reference the tests hold the default against.

    Returns
    -------
    Cell. ``neighbor_index`` lists the indices (into ``neighbors``) whose bisector bounds
    the cell along an edge of positive length. A neighbour at exactly ``position`` is
    ignored, and so is one within ``geometry.local.coincident_radius`` of it (a sliver a few
    ulps wide is no cell; the scenario forbids coincident starts, but exact's projection
    can bring two agents onto one vertex of Q_delta).

    Raises
    ------
    OutsideFreeSpaceError
        If ``position`` is farther than ``env.tol`` outside Q_delta.
    """
    density = density or _UNIFORM
    p = _checked_point(env, position)
    nb = np.asarray(neighbors, dtype=float).reshape(-1, 2)
    # one reduction: the sum is finite when every entry is (an overflow is re-checked)
    if len(nb) and not math.isfinite(float(nb.sum())) and not np.isfinite(nb).all():
        raise ValueError("neighbour positions must be finite")
    r = None if sensing_range is None else float(sensing_range)
    if cull:
        ring, labels = local_ring(env, p, nb, r)
    else:
        ring, labels = _brute_force_ring(env, p, nb, r)
    return _finish(env, p, ring, labels, density, r)


def _brute_force_ring(env, p, nb, r):
    """Visibility polygon over every edge, clipped by each neighbour's half-plane."""
    ring = visibility_polygon(env, p, max_range=r) - p
    labels = np.full(len(ring), OBSTACLE, dtype=int)
    rel = nb - p
    dist = np.hypot(rel[:, 0], rel[:, 1])
    same = coincident_radius(env.free.bounds)
    rad = float(np.hypot(ring[:, 0], ring[:, 1]).max(initial=0.0))
    if r is not None:
        rad = min(rad, r)
    for j in np.argsort(dist, kind="stable"):
        if dist[j] <= same:
            continue
        if dist[j] >= 2.0 * rad:
            break  # sorted by distance: nobody farther can cut the cell
        ring, labels = _clip_halfplane(ring, labels, rel[j], 0.5 * dist[j] ** 2, int(j))
        if len(ring) == 0:
            break
        rad = float(np.hypot(ring[:, 0], ring[:, 1]).max())
        if r is not None:
            rad = min(rad, r)
    return ring, labels


#: Rings of up to this many vertices with a uniform density and no range are finished
#: in plain floats: the ~40 numpy calls of the array path cost as much as the loop over
#: about 100 vertices (measured: 46 vs 63 us at 64 vertices, 71 vs 79 us at 128).
_PLAIN_MAX = 96


def _finish(env, p, ring, labels, density, r) -> Cell:
    """The range disc, the exact moments, rho and the neighbours of a ring (relative)."""
    if r is None and density.is_uniform and 0 < len(ring) <= _PLAIN_MAX:
        return _finish_plain(env, p, ring, labels, density.base)
    if len(ring) and r is not None:
        seg_a, seg_b, seg_lab, th1, th2 = _clip_disc(ring, labels, r)
    else:
        seg_a, seg_b, seg_lab = ring, _following(ring), labels
        th1 = th2 = _EMPTY
    mom = region_moments(density, p, seg_a, seg_b, radius=r or 0.0,
                         arc_theta1=th1, arc_theta2=th2)
    if len(th1):
        rho = r
    elif len(seg_a):
        rho = math.sqrt(max(float((seg_a * seg_a).sum(1).max()),
                            float((seg_b * seg_b).sum(1).max())))
    else:
        rho = 0.0
    nbr: tuple[int, ...] = ()
    shared = seg_lab >= 0
    if shared.any():
        d = seg_b[shared] - seg_a[shared]
        long = (d * d).sum(1) > env.tol * env.tol
        nbr = tuple(sorted(set(seg_lab[shared][long].tolist())))
    return Cell(position=p, ring=ring + p, labels=labels, sensing_range=r,
                seg_a=seg_a, seg_b=seg_b, seg_labels=seg_lab, arc_theta1=th1,
                arc_theta2=th2, moments=mom, rho=rho, neighbor_index=nbr)


def _finish_plain(env, p, ring, labels, base) -> Cell:
    """_finish for a small ring, uniform density, no range: the same fan formulas
    (:func:`geometry.density.region_moments`) summed in plain floats."""
    pts = ring.tolist()
    labs = labels.tolist()
    n = len(pts)
    area2 = mx6 = my6 = pol12 = rho2 = 0.0
    tol2 = env.tol * env.tol
    nbr = set()
    bx, by = pts[0]
    for i in range(n - 1, -1, -1):  # edge i: pts[i] -> pts[i + 1]
        ax, ay = pts[i]
        c = ax * by - ay * bx
        area2 += c
        mx6 += c * (ax + bx)
        my6 += c * (ay + by)
        pol12 += c * (ax * ax + ax * bx + bx * bx + ay * ay + ay * by + by * by)
        rr = ax * ax + ay * ay
        if rr > rho2:
            rho2 = rr
        lab = labs[i]
        if lab >= 0 and (bx - ax) ** 2 + (by - ay) ** 2 > tol2:
            nbr.add(lab)
        bx, by = ax, ay
    area = 0.5 * area2
    mom = Moments(mass=base * area, first=np.array([base * mx6 / 6.0, base * my6 / 6.0]),
                  polar=base * pol12 / 12.0, area=area)
    return Cell(position=p, ring=ring + p, labels=labels, sensing_range=None, seg_a=ring,
                seg_b=_following(ring), seg_labels=labels,
                arc_theta1=_EMPTY, arc_theta2=_EMPTY, moments=mom, rho=math.sqrt(rho2),
                neighbor_index=tuple(sorted(nbr)))


def _following(ring: np.ndarray) -> np.ndarray:
    """Each vertex's successor, ring[k + 1] (the last one's is ring[0]): a take with a
    cached index, a third of a concatenation's cost on a cell's few vertices."""
    return ring.take(_successor_index(len(ring)), axis=0)


@functools.lru_cache(maxsize=1024)
def _successor_index(n: int) -> np.ndarray:
    idx = np.arange(1, n + 1)
    if n:
        idx[-1] = 0
    idx.flags.writeable = False
    return idx


_UNIFORM = Density.uniform()
_EMPTY = np.zeros(0)
_EMPTY.flags.writeable = False


def radial_extent(cell: Cell, direction, tol: float) -> float:
    """Distance from the cell's position to its boundary along ``direction``.

    The cell is star-shaped w.r.t. its position, so the ray leaves it once: this is the
    largest step the agent can take toward ``direction`` without leaving the cell (and
    hence Q_delta). Edges through the position itself (the agent on dQ_delta) are not
    exits. Returns 0 for a direction that leaves the cell at once.
    """
    d = np.asarray(direction, dtype=float)
    n = float(np.hypot(*d))
    if n == 0:
        return 0.0
    d = d / n
    a, b = cell.seg_a, cell.seg_b
    best = np.inf
    if len(a):
        e = b - a
        denom = d[0] * e[:, 1] - d[1] * e[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (a[:, 0] * e[:, 1] - a[:, 1] * e[:, 0]) / denom
            u = (a[:, 0] * d[1] - a[:, 1] * d[0]) / denom
        # exclude edges that pass through the position (distance <= tol)
        ee = np.einsum("ij,ij->i", e, e)
        w = np.clip(-np.einsum("ij,ij->i", a, e) / np.where(ee > 0, ee, 1.0), 0, 1)
        through = np.hypot(*(a + w[:, None] * e).T) <= tol
        ok = (denom != 0) & (t > tol) & (u >= -1e-12) & (u <= 1 + 1e-12) & ~through
        if ok.any():
            best = float(t[ok].min())
    if cell.sensing_range is not None and len(cell.arc_theta1):
        # only arcs that actually span this direction bound the ray at r
        ang = math.atan2(d[1], d[0])
        lo = np.minimum(cell.arc_theta1, cell.arc_theta2)
        width = np.abs(cell.arc_theta2 - cell.arc_theta1)
        rel = np.mod(ang - lo, 2 * math.pi)
        if np.any(rel <= width):
            best = min(best, float(cell.sensing_range))
    return 0.0 if not np.isfinite(best) else best


def sector_support(cell: Cell, sectors: int = 8) -> np.ndarray:
    """Upper bounds B_k of the cell's support function over each angular sector.

    Sector k holds the directions ``[2 pi k / K, 2 pi (k+1) / K)`` from the cell's position.
    ``B_k = max over directions u in sector k of max over cell points x of (x - p) . u``.
    An agent at distance d in a direction of sector k can change the cell only if
    ``d < 2 B_k`` (its bisector must come closer than the cell reaches that way), so
    these K numbers are a directional version of the certificate radius rho = max_k B_k.
    Computed exactly from the vertices (the inner max of a convex function over a
    polygon is at a vertex) and, for range arcs, from their end points and their angular
    overlap with each sector.
    """
    width = 2.0 * math.pi / sectors
    lo = np.arange(sectors) * width
    pts = np.concatenate([cell.seg_a, cell.seg_b]) if len(cell.seg_a) else np.zeros((0, 2))
    out = np.zeros(sectors)
    if len(cell.arc_theta1):
        r = float(cell.sensing_range)
        t1, t2 = cell.arc_theta1, cell.arc_theta2
        ends = np.concatenate([np.stack([r * np.cos(t1), r * np.sin(t1)], 1),
                               np.stack([r * np.cos(t2), r * np.sin(t2)], 1)])
        pts = np.concatenate([pts, ends]) if len(pts) else ends
        a = np.minimum(t1, t2)
        b = np.maximum(t1, t2)
        for k in range(sectors):
            # does [a, b] (mod 2 pi) overlap [lo_k, lo_k + width]?
            s = np.mod(a - lo[k], 2 * math.pi)
            overlap = (s <= width) | (s + (b - a) >= 2 * math.pi)
            if np.any(overlap & (b > a)):
                out[k] = r
    if len(pts) == 0:
        return out
    rad = np.hypot(pts[:, 0], pts[:, 1])
    ang = np.mod(np.arctan2(pts[:, 1], pts[:, 0]), 2 * math.pi)
    for k in range(sectors):
        d = np.mod(ang - lo[k], 2 * math.pi)
        inside = d <= width
        # angular distance from each point's direction to the sector
        gap = np.where(inside, 0.0, np.minimum(d - width, 2 * math.pi - d))
        val = rad * np.cos(np.minimum(gap, math.pi / 2))
        out[k] = max(out[k], float(val.max(initial=0.0)))
    if cell.sensing_range is not None:
        out = np.minimum(out, float(cell.sensing_range))
    return out


def compute_voronoi_cell(env: Environment, position, neighbors, *, density: Density | None = None,
                         sensing_range: float | None = None) -> Cell:
    """The plain Voronoi cell ∩ Q (no visibility, no delta): the naive Lloyd baseline.

    Not star-shaped in general, possibly disconnected (Voronoi cell ∩ a nonconvex Q); the
    moments are exact over all its rings. ``position`` may lie anywhere, even inside an
    obstacle (that is how the baseline fails). The range disc, if any, is polygonised
    finely (256 segments per quarter).
    """
    import shapely
    from shapely.geometry import Point, Polygon

    density = density or Density.uniform()
    p = np.asarray(position, dtype=float).reshape(2)
    nb = np.asarray(neighbors, dtype=float).reshape(-1, 2)
    minx, miny, maxx, maxy = env.region.bounds
    pad = env.scale
    ring = np.array([[minx - pad, miny - pad], [maxx + pad, miny - pad], [maxx + pad, maxy + pad],
                     [minx - pad, maxy + pad]]) - p
    labels = np.full(4, OBSTACLE, dtype=int)
    rel = nb - p
    same2 = coincident_radius(env.free.bounds) ** 2  # as in the VLVC constructions
    for j in np.argsort(np.hypot(rel[:, 0], rel[:, 1]), kind="stable"):
        d2 = float(rel[j] @ rel[j])
        if d2 <= same2:
            continue
        ring, labels = _clip_halfplane(ring, labels, rel[j], 0.5 * d2, int(j))
    convex = Polygon(ring + p)
    region = convex.intersection(env.region)
    if sensing_range is not None:
        region = region.intersection(Point(*p).buffer(sensing_range, quad_segs=256))
    a_list, b_list = [], []
    for poly in getattr(region, "geoms", [region]):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        poly = shapely.geometry.polygon.orient(poly, 1.0)
        for r in [poly.exterior, *poly.interiors]:
            xy = np.asarray(r.coords)[:-1] - p
            a_list.append(xy)
            b_list.append(np.roll(xy, -1, axis=0))
    seg_a = np.concatenate(a_list) if a_list else np.zeros((0, 2))
    seg_b = np.concatenate(b_list) if b_list else np.zeros((0, 2))
    mom = region_moments(density, p, seg_a, seg_b)
    rho = float(np.hypot(seg_a[:, 0], seg_a[:, 1]).max(initial=0.0)) if len(seg_a) else 0.0
    nbr = []
    for k, lab in enumerate(labels):
        if lab >= 0:
            from shapely.geometry import LineString

            edge = LineString([ring[k] + p, ring[(k + 1) % len(ring)] + p])
            if edge.intersection(env.region).length > env.tol:
                nbr.append(int(lab))
    return Cell(position=p, ring=ring + p, labels=labels, sensing_range=None, seg_a=seg_a,
                seg_b=seg_b, seg_labels=np.full(len(seg_a), OBSTACLE), arc_theta1=np.zeros(0),
                arc_theta2=np.zeros(0), moments=mom, rho=rho,
                neighbor_index=tuple(sorted(set(nbr))))
