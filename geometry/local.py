"""Local cells: an agent's VLVC from the part of the map its Voronoi polygon covers.

The cell ``{q in V_i : [p_i, q] in Q_delta}`` (∩ the sensing disc) lies inside the Voronoi
polygon V_i of the neighbours the agent was given. So the polygon is built first (a
handful of half-planes, nearest neighbours first), and only the edges of Q_delta that
meet it are looked at (:func:`local_walls`): a cell costs what its neighbourhood costs,
not what the map costs. Then, in the agent's frame (p at the origin):

* where Q_delta is one small convex polygon, the cell is the Voronoi polygon clipped by
  its edges, in plain floats (:func:`convex_room_ring`);
* with a sensing range that at most ``_RANGED_CLIPS`` of the polygon's bisectors reach,
  the disc limits the cell: the visibility polygon within range (the edges near the
  disc, from the map's index), clipped by those bisectors (:func:`ranged_ring`);
* where Q_delta is convex inside the polygon (no reflex vertex there, no edge facing
  away from p), the cell is the polygon clipped by the half-planes of those edges, with
  no sweep (:func:`convex_ring`);
* otherwise one angular sweep over the edges' pieces inside the polygon and the
  polygon's own edges gives the clipped ring directly (:func:`swept_ring`).

p within tol of dQ_delta is on the boundary, for all of them as for the brute force:
the walls through p give way to the sides of its wedge of entering directions
(:func:`geometry.visibility._wedges_at`), so every path and the brute force cut the
cell along the same rays.

All return (ring, labels) relative to p, counter-clockwise, with ``labels[k]`` naming
the source of edge ``ring[k] -> ring[k+1]``: a neighbour index, or OBSTACLE. No I/O;
inputs are never modified.

A cell is a few hundred numpy calls on arrays of tens of elements, so what a call costs
is what a cell costs: truth tests use ``np.count_nonzero`` (a third of ``ndarray.any``'s
cost at this size, here and in :mod:`geometry.visibility`), and loops over a handful of
items stay in plain floats.
"""

from __future__ import annotations

import math

import numpy as np

from .environment import INDEX_MIN_EDGES, Environment
from .visibility import (_DEDUPE, OutsideFreeSpaceError, _dedupe_keep, _segment_distance, _sweep,
                         _wedges_at, point_segment_distance, visibility_polygon)

__all__ = ["OBSTACLE", "COINCIDENT", "LocalWalls", "coincident_radius", "voronoi_polygon",
           "clip_by_neighbors", "local_walls", "convex_ring", "convex_room_ring", "ranged_ring", "swept_ring",
           "local_ring"]

#: Edge label of a visibility (environment or shadow) edge, and of the polygon's box.
OBSTACLE = -1
#: Neighbours sorted in full only when the nearest ones leave doubt (see voronoi_polygon).
_NEAREST_FIRST = 24
# Neighbours closer than this fraction of Q_delta's box are taken to stand on the agent:
# their bisector would cut a sliver a few ulps wide (or, with two on either side, nothing
# at all), so they are ignored as an exactly coincident one is, by every construction.
COINCIDENT = 1e-12


def coincident_radius(bounds) -> float:
    """Distance under which a neighbour counts as standing on the agent (see COINCIDENT)."""
    minx, miny, maxx, maxy = bounds
    return COINCIDENT * max(maxx - minx, maxy - miny)
#: voronoi_polygon's half-planes start with the box's four sides.
_BOX_SIDES = 4
#: With a sensing range, a cell whose disc at most this many Voronoi bisectors reach is
#: built from the visibility polygon within range (ranged_ring), not by the local sweep.
_RANGED_CLIPS = 2


def local_ring(env: Environment, p: np.ndarray, neighbors: np.ndarray,
               sensing_range: float | None):
    """The cell of p (relative ring, labels) from the given neighbours (absolute)."""
    rel = neighbors - p
    if env.convex_walls is not None:
        ring, labels = convex_room_ring(env, p, rel)
        if ring is not None:
            return ring, labels
    vor, vor_labels, halfplanes = voronoi_polygon(p, rel, env.free_bounds)
    if sensing_range is not None:
        ring, labels = ranged_ring(env, p, rel, vor_labels, sensing_range)
        if ring is not None:
            return ring, labels
    walls = local_walls(env, p, vor, halfplanes, sensing_range)
    ring, labels = convex_ring(env, vor, vor_labels, walls)
    if ring is None:
        ring, labels = swept_ring(env, vor, vor_labels, walls)
    return ring, labels


def ranged_ring(env: Environment, p, rel, vor_labels, r: float):
    """The cell built as the brute force builds it, when the sensing disc is what limits
    it: the visibility polygon within range r (the edges near the disc only, from the
    map's index), clipped by the bisectors of the Voronoi polygon that reach into the
    disc, nearest first. (None, None) when more than ``_RANGED_CLIPS`` do: then the
    polygon limits the cell and the local sweep costs less.

    Only the Voronoi polygon's own bisectors can cut the cell (it lies inside the
    polygon), and only those nearer than r to p can cut the disc; the brute force clips
    by the same ones, in the same order, so both give the same cell."""
    used = sorted({lab for lab in vor_labels if lab >= 0})
    # the brute force's own distances (np.hypot), so that both clip the same way
    dists = np.hypot(rel[used, 0], rel[used, 1]).tolist() if used else []
    near = [(dist, j) for dist, j in zip(dists, used) if dist < 2.0 * r]
    if len(near) > _RANGED_CLIPS:
        return None, None
    ring = visibility_polygon(env, p, max_range=r) - p
    labels = np.full(len(ring), OBSTACLE, dtype=int)
    if near:
        rad = min(float(np.hypot(ring[:, 0], ring[:, 1]).max(initial=0.0)), r)
        for dist, j in sorted(near):
            if dist >= 2.0 * rad:
                break  # sorted by distance: nobody farther can cut the cell
            ring, labels = _clip_halfplane(ring, labels, rel[j], 0.5 * dist ** 2, int(j))
            if len(ring) == 0:
                break
            rad = min(float(np.hypot(ring[:, 0], ring[:, 1]).max()), r)
    return ring, labels


#: Rings of up to this many vertices are clipped by a half-plane in plain floats.
_PLAIN_CLIP = 48


def _clip_halfplane(ring: np.ndarray, labels: np.ndarray, normal: np.ndarray,
                    offset: float, label: int):
    """Keep {x : x . normal <= offset}; Sutherland-Hodgman, labels carried (vectorised
    for long rings, in plain floats for short ones, like :func:`_clip_convex`)."""
    if len(ring) == 0:
        return ring, labels
    if len(ring) <= _PLAIN_CLIP:
        nx, ny = float(normal[0]), float(normal[1])
        poly, labs, cut = _clip_convex(ring.tolist(), labels.tolist(), nx, ny, float(offset),
                                       label)
        if not cut:
            return ring, labels
        return np.array(poly, dtype=float).reshape(-1, 2), np.array(labs, dtype=labels.dtype)
    s = ring @ normal - offset
    inside = s <= 0
    if inside.all():
        return ring, labels
    if not inside.any():
        return ring[:0], labels[:0]
    nxt = np.roll(np.arange(len(ring)), -1)
    s_next = s[nxt]
    crossing = inside != inside[nxt]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(crossing, s / (s - s_next), 0.0)
    x = ring + f[:, None] * (ring[nxt] - ring)
    exiting = crossing & inside
    pts = np.empty((len(ring), 2, 2))
    pts[:, 0] = ring
    pts[:, 1] = x
    lab = np.empty((len(ring), 2), dtype=labels.dtype)
    lab[:, 0] = labels
    lab[:, 1] = np.where(exiting, label, labels)
    keep = np.stack([inside, crossing], axis=1)
    return pts[keep], lab[keep]


def voronoi_polygon(p, rel, bounds):
    """The agent's Voronoi polygon from the given neighbours, inside Q_delta's box.

    Parameters
    ----------
    p : (2,) the agent's position.
    rel : (n, 2) the neighbours relative to p; one within ``coincident_radius(bounds)`` is ignored.
    bounds : (minx, miny, maxx, maxy) of Q_delta; the box is padded by 1 % of its
        shorter side (a strip's box stays thin), so it never cuts Q_delta.

    Returns
    -------
    (vertices, labels, halfplanes). Vertices relative to p, counter-clockwise, as a list
    of (x, y); ``labels[k]`` names the edge from vertex k to k+1 (a neighbour index, or
    OBSTACLE for the box). ``halfplanes`` = (normals (k, 2), offsets (k,)): the box sides
    and the bisectors that bound the polygon, {x : n . x <= c}, whose intersection it is.

    Neighbours are taken nearest first and the loop stops at the first one farther than
    twice the polygon's reach (its bisector cannot cut it). A handful of vertices and
    neighbours: plain floats beat numpy here.
    """
    minx, miny, maxx, maxy = bounds
    pad = 0.01 * max(min(maxx - minx, maxy - miny), 1e-300)
    # plain floats (p[0] is a numpy scalar: every clip's arithmetic on it cost 3x)
    px, py = float(p[0]), float(p[1])
    x0, y0 = minx - pad - px, miny - pad - py
    x1, y1 = maxx + pad - px, maxy + pad - py
    poly = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    labs = [OBSTACLE] * 4
    box_n = [(0.0, -1.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0)]
    box_c = [-y0, x1, y1, -x0]
    if len(rel) == 0:
        return poly, labs, (box_n, box_c)
    poly, labs, sel = clip_by_neighbors(poly, labs, rel, coincident_radius(bounds))
    nrm = box_n + [(x, y) for x, y in sel]
    off = box_c + [0.5 * (x * x + y * y) for x, y in sel]
    return poly, labs, (nrm, off)


def clip_by_neighbors(poly, labs, rel, same):
    """Clip the convex polygon ``poly`` (a list of (x, y) around the origin, p, with
    edge labels ``labs``) by the bisector half-plane of each neighbour ``rel`` (relative
    to p), nearest first; one within ``same`` of p is ignored.

    Returns (poly, labs, sel): ``sel`` the relative positions of the neighbours whose
    bisector bounds the result (in the order of their indices). The loop stops at the
    first neighbour farther than twice the polygon's reach (its bisector cannot cut it);
    the nearest ``_NEAREST_FIRST`` are sorted, the rest only when they may still cut."""
    n = len(rel)
    if n <= _NEAREST_FIRST:
        pts = rel.tolist()
        d2 = [x * x + y * y for x, y in pts]
        order = sorted(range(n), key=d2.__getitem__)  # stable, as argsort(kind="stable")
        rest = math.inf
    else:
        d2a = rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1]
        part = np.argpartition(d2a, _NEAREST_FIRST)
        head = part[:_NEAREST_FIRST]
        order = head[np.argsort(d2a[head], kind="stable")].tolist()
        rest = float(d2a[part[_NEAREST_FIRST]])  # the nearest of the others
        pts = d2 = None
    rad2 = max(x * x + y * y for x, y in poly)
    same2 = same * same
    while True:
        stop = False
        if pts is None:
            sub = rel[order]
            cand = zip(order, sub.tolist(), (sub[:, 0] * sub[:, 0] + sub[:, 1] * sub[:, 1]).tolist())
        else:
            cand = ((j, pts[j], d2[j]) for j in order)
        stale = False  # rad2 is an upper bound until recomputed (cuts only shrink)
        for j, (nx, ny), dj in cand:
            if dj <= same2:
                continue
            if dj >= 4.0 * rad2 and stale:
                rad2 = max([x * x + y * y for x, y in poly])
                stale = False
            if dj >= 4.0 * rad2:
                stop = True  # sorted by distance: nobody farther can cut the polygon
                break
            poly, labs, cut = _clip_convex(poly, labs, nx, ny, 0.5 * dj, j)
            if not poly:  # (a polygon around p never empties: a guard, not a case)
                return poly, labs, []
            stale = stale or cut
        if stale:
            rad2 = max([x * x + y * y for x, y in poly])
        if stop or rest >= 4.0 * rad2:
            break
        # a farther neighbour may still cut: take the others, in order
        full = np.argsort(d2a, kind="stable")
        order = full[~np.isin(full, order)].tolist()
        rest = math.inf
    used = sorted({lab for lab in labs if lab >= 0})
    sel = rel[used].tolist() if pts is None else [pts[j] for j in used]
    return poly, labs, sel


def _clip_convex(poly, labs, nx, ny, c, label):
    """Keep {x : x . n <= c} of a convex polygon (lists); returns (poly, labels, changed).

    A vertex on the line stays once (no duplicate); the new edge along the line gets
    ``label``. An empty list when nothing is kept."""
    s = [nx * x + ny * y - c for x, y in poly]
    if max(s) <= 0.0:
        return poly, labs, False
    out, out_lab = [], []
    add, add_lab = out.append, out_lab.append
    for (xi, yi), (xk, yk), si, sk, lab in zip(poly, poly[1:] + poly[:1], s, s[1:] + s[:1], labs):
        if si <= 0.0:
            add((xi, yi))
            if sk <= 0.0:
                add_lab(lab)
            elif si == 0.0:  # leaving at vertex i itself: the new edge starts there
                add_lab(label)
            else:  # leaving: the crossing starts the new edge
                add_lab(lab)
                f = si / (si - sk)
                add((xi + f * (xk - xi), yi + f * (yk - yi)))
                add_lab(label)
        elif sk < 0.0:  # entering: the crossing continues edge i (at vertex k: nothing)
            f = si / (si - sk)
            add((xi + f * (xk - xi), yi + f * (yk - yi)))
            add_lab(lab)
    return out, out_lab, True


class LocalWalls:
    """The edges of Q_delta that can change one cell, in the agent's frame.

    ``idx``: their indices into the map's edge arrays; ``a``, ``b``, ``d``: start, end and
    direction (relative to p; ``b`` is ``edge_b - p``, not ``a + d``, which differs by an
    ulp of the coordinates: 1e-9 rad seen from 1e-7 away); ``dist``: distance from p
    (the brute-force view's numbers); ``incident``: within tol of p; ``cross``: a x d
    (positive where p sees the free side); ``tol_elen``: tol |d|; ``gap``/``den``: the
    Liang-Barsky columns against the Voronoi polygon's half-planes (not widened; one
    row per half-plane); ``reflex_inside``: the start vertex is a reflex vertex of
    Q_delta inside that polygon (∩ the disc); ``wedges``: the directions entering Q_delta
    when p is on its boundary. What only the sweep reads (``dist`` when no wall came
    near p, ``gap``, ``den``) is computed on first use: the convex cells never need it.
    """

    __slots__ = ("idx", "a", "b", "d", "dd", "_dist", "incident", "cross", "tol_elen",
                 "_wide", "_den", "_sel", "_margin", "reflex_inside", "wedges")

    def __init__(self, *, idx, rows, rel, dist, incident, cross, wide, den, sel, margin,
                 reflex_inside, wedges):
        self.idx, self.a, self.b = idx, rel[:, 0:2], rel[:, 2:4]
        self.d, self.dd, self.tol_elen = rows[:, 4:6], rows[:, 8], rows[:, 10]
        self._dist, self.incident, self.cross = dist, incident, cross
        self._wide, self._den, self._sel, self._margin = wide, den, sel, margin
        self.reflex_inside, self.wedges = reflex_inside, wedges

    @property
    def dist(self) -> np.ndarray:
        """Each wall's distance from p (the brute-force view's formula and numbers),
        computed on first use when no wall's line came within tol of p."""
        if self._dist is None:
            self._dist = _segment_distance(self.a, self.d, self.dd)
        return self._dist

    @property
    def gap(self) -> np.ndarray:
        """c - n . a for each (half-plane, wall), not widened."""
        return self._wide[:, self._sel] - self._margin[:, None]

    @property
    def den(self) -> np.ndarray:
        """n . d for each (half-plane, wall)."""
        return self._den[:, self._sel]


def local_walls(env: Environment, p, vor, halfplanes, sensing_range=None) -> LocalWalls:
    """The edges of Q_delta that can change the cell of p: those meeting its polygon.

    The cell lies in the Voronoi polygon ``vor`` (from the neighbours p was given) and in
    the disc of radius r, and the segment from p to any cell point stays in both: an
    edge that misses vor ∩ disc (widened by 4 tol) cannot cut the cell, so it is dropped.

    Candidates come from the map's edge index (the bounding box of vor ∩ disc; maps of
    up to ``INDEX_MIN_EDGES`` edges take them all); each is clipped against
    ``halfplanes`` (Liang-Barsky: exact normals, where those of vor's own edges point
    anywhere once an edge is nearly zero) and, with a range, tested against the disc.
    With few agents vor is the whole box and nothing is culled. Everything about the
    kept edges comes from one gather of the map's ``edge_table``.

    Raises
    ------
    OutsideFreeSpaceError
        If p is farther than tol outside Q_delta.
    """
    tol = env.tol
    margin = 4.0 * tol
    px, py = float(p[0]), float(p[1])
    if env.n_edges > INDEX_MIN_EDGES:
        xs = [x for x, _ in vor]
        ys = [y for _, y in vor]
        bx0, bx1, by0, by1 = min(xs), max(xs), min(ys), max(ys)
        if sensing_range is not None:
            bx0, by0 = max(bx0, -sensing_range), max(by0, -sensing_range)
            bx1, by1 = min(bx1, sensing_range), min(by1, sensing_range)
        idx = env.edges_in_box(px + bx0 - margin, py + by0 - margin,
                               px + bx1 + margin, py + by1 + margin)
        cols = env.edge_columns[:, idx]
    else:
        idx = None  # every edge: a box query costs more than it culls
        cols = env.edge_columns
    # the bisectors only: the box sides lie outside Q_delta's bounds (padded), so no edge
    # is ever cut by them. n . (x - p) <= c + margin |n|, written for x in map
    # coordinates; the rows are half-planes and the columns edges, so the reductions run
    # along the short axis. A handful of half-planes: their offsets in plain floats
    nrm, off = halfplanes[0][_BOX_SIDES:], halfplanes[1][_BOX_SIDES:]
    m_list = [margin * math.hypot(nx, ny) for nx, ny in nrm]  # margin |n|
    nxy = np.array(nrm, dtype=float).reshape(-1, 2)
    m = np.array(m_list, dtype=float)
    cp = np.array([nx * px + ny * py + c + mm for (nx, ny), c, mm in zip(nrm, off, m_list)],
                  dtype=float)
    prod = nxy @ cols[0:2]
    np.subtract(cp[:, None], prod, out=prod)     # (half-planes, edges): c - n . a, widened
    wide = prod
    den = nxy @ cols[4:6]
    t_in, t_out = _liang_barsky(wide, den)
    sel = (t_in <= t_out).nonzero()[0]
    r_sel = env.edge_table[sel if idx is None else idx[sel]]
    rel = r_sel[:, 0:4] - np.concatenate((p, p))
    cross = rel[:, 0] * r_sel[:, 6]
    cross += rel[:, 1] * r_sel[:, 7]
    if sensing_range is not None:
        dist = _segment_distance(rel[:, 0:2], r_sel[:, 4:6], r_sel[:, 8])
        reach = sensing_range + margin
        near = (dist <= reach).nonzero()[0]
        sel, r_sel, rel, dist, cross = sel[near], r_sel[near], rel[near], dist[near], cross[near]
    elif np.count_nonzero(np.abs(cross) <= r_sel[:, 10] * 2.0):
        # an edge's line passes within tol of p (with room for rounding): the brute
        # force's own distances decide which are incident
        dist = _segment_distance(rel[:, 0:2], r_sel[:, 4:6], r_sel[:, 8])
    else:
        dist = None  # no edge within tol: the sweep computes them if it needs them
    idx = sel if idx is None else idx[sel]
    if dist is not None and len(dist) and float(dist.min()) <= tol:
        incident = dist <= tol
        wedges = _wedges_at(env, p, idx[incident], tol)
    else:
        if not env.contains(px, py):
            gap_out = float(env.distance_to_free(p[None])[0])
            raise OutsideFreeSpaceError(f"point {p.tolist()} is outside Q_delta by {gap_out:.3g}")
        incident = _NONE_INCIDENT[:len(sel)] if len(sel) <= len(_NONE_INCIDENT) \
            else np.zeros(len(sel), dtype=bool)
        wedges = []
    reflex = r_sel[:, 11] > 0.0
    if np.count_nonzero(reflex):  # the start vertex in the widened polygon (∩ the disc)
        reflex &= (wide[:, sel] >= 0).all(axis=0)
        if sensing_range is not None:
            reflex &= (rel[:, 0:2] ** 2).sum(1) <= reach * reach
    return LocalWalls(idx=idx, rows=r_sel, rel=rel, dist=dist, incident=incident, cross=cross,
                      wide=wide, den=den, sel=sel, margin=m, reflex_inside=reflex,
                      wedges=wedges)


_NONE_INCIDENT = np.zeros(4096, dtype=bool)
_NONE_INCIDENT.flags.writeable = False
_ZEROS = np.zeros(4096)
_ZEROS.flags.writeable = False


def _liang_barsky(gap, den):
    """Parameter range [t_in, t_out] of segments a + t d, t in [0, 1], inside the
    half-planes n . x <= c, given gap = c - n . a and den = n . d (one row per
    half-plane, one column per segment); t_in > t_out where a segment misses the polygon.

    A half-plane parallel to a segment (den = 0) leaves it whole when gap >= 0 and
    empty when gap < 0: gap / +0.0 is +inf or -inf (nan for gap = 0, which fmin
    skips), so it needs no case of its own once -0.0 is made +0.0 (-0.0 would flip the
    sign). (Instructions a call, callgrind: 66k / 74k / 122k at 3 x 24 / 3 x 107 /
    6 x 300 against 78k / 91k / 166k for a masked division; reductions with ``where=``
    grow twice as fast with the size, 323k at 6 x 300.)"""
    den = den + 0.0  # -0.0 -> +0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = gap / den
    entering = den < 0.0
    t_in = np.fmax.reduce(np.where(entering, ratio, 0.0), axis=0, initial=0.0)
    t_out = np.fmin.reduce(np.where(entering, 1.0, ratio), axis=0, initial=1.0)
    return t_in, t_out


def convex_ring(env: Environment, vor, vor_labels, walls: LocalWalls):
    """The cell when Q_delta is convex inside the Voronoi polygon; (None, None) otherwise.

    Let W be the polygon (∩ the disc), widened by tol. If no reflex vertex of Q_delta
    lies in W and no edge meeting W has p behind (or on) its line, Q_delta ∩ W is one
    convex piece: each piece's boundary turns only convex, and another piece would,
    being convex and without p, have an edge facing away from p. That piece is what p
    sees, so the cell is W clipped by the half-planes of those edges. p within tol of
    two walls that do not meet (a neck) goes to the sweep, as does any doubt (flat
    vertices, edges seen edge-on).

    p within tol of a wall is on the boundary, as the sweep takes it: the walls through
    p are replaced by the sides of the wedge of directions entering Q_delta there
    (:func:`_wedge_clip`), so both give the same cell.
    """
    back = walls.cross < walls.tol_elen
    if np.count_nonzero(walls.reflex_inside) or np.count_nonzero(back & ~walls.incident):
        return None, None
    on = walls.idx[walls.incident]
    prev = env.edge_prev
    if len(on) > 2 or (len(on) == 2 and prev[on[0]] != on[1] and prev[on[1]] != on[0]):
        return None, None
    poly, labs = vor, vor_labels
    if len(on):
        poly, labs = _wedge_clip(poly, labs, walls.wedges)
        if poly is None:
            return None, None
        keep = ~walls.incident
        a, d = walls.a[keep], walls.d[keep]
    else:
        a, d = walls.a, walls.d
    for (ax, ay), (dx, dy) in zip(a.tolist(), d.tolist()):
        if not poly:
            break
        # free space on the left of a -> a + d: keep {x : (x - a) x d <= 0}
        poly, labs, _ = _clip_convex(poly, labs, dy, -dx, dy * ax - dx * ay, OBSTACLE)
    return np.array(poly, dtype=float).reshape(-1, 2), np.array(labs, dtype=int)


def _wedge_clip(poly, labs, wedges):
    """Keep the directions of every wedge (start, sweep) from the origin (p); None when
    one is wider than pi (not convex: the sweep handles it).

    The brute-force sweep sees nothing outside the wedges: the cell is cut along the
    wedges' sides, rays from p at exactly the sweep's event angles."""
    for start, sweep in wedges:
        if sweep > math.pi + 1e-12:  # (a half-plane's is pi up to an ulp or two)
            return None, None
        end = start + sweep
        # left of the direction of start, right of the direction of end
        poly, labs, _ = _clip_convex(poly, labs, math.sin(start), -math.cos(start), 0.0, OBSTACLE)
        if poly:
            poly, labs, _ = _clip_convex(poly, labs, -math.sin(end), math.cos(end), 0.0, OBSTACLE)
        if not poly:
            break
    return poly, labs


def convex_room_ring(env: Environment, p, rel):
    """The cell in a Q_delta that is one small convex polygon, in plain floats: p sees
    all of a convex set, so the cell is Q_delta itself clipped by the neighbours'
    bisectors (``rel``: relative to p), nearest first, as the Voronoi polygon is.

    p within tol of an edge is on the boundary: the edges through it give way to the
    sides of its wedge of entering directions (as in the sweep), starting from the
    padded box (:func:`voronoi_polygon`). Returns (None, None) when that wedge is not
    convex (it never is, but then the sweep decides). Raises OutsideFreeSpaceError when
    p is farther than tol outside Q_delta: farther than tol behind an edge's line, or
    behind one by less, near a sharp corner, and farther than tol from every edge."""
    px, py = float(p[0]), float(p[1])
    tol = env.tol
    walls = []
    near = []
    room = []
    for k, (ax, ay, dx, dy, length) in enumerate(env.convex_walls):
        ax, ay = ax - px, ay - py
        # free space on the left of a -> a + d: keep {x : (x - a) x d <= 0}
        c = dy * ax - dx * ay
        if c < -tol * length:  # p = origin is behind the edge
            gap = float(env.distance_to_free(p[None])[0])
            raise OutsideFreeSpaceError(f"point {p.tolist()} is outside Q_delta by {gap:.3g}")
        if c <= 2.0 * tol * length:
            # its line passes within tol of p (with room for rounding): maybe through p;
            # the brute force's own distance decides
            near.append(k)
        walls.append((dy, -dx, c))
        room.append((ax, ay))
    if near:
        near = np.array(near)
        dist = point_segment_distance(p, env.edge_a[near], env.edge_b[near])
        on = near[dist <= tol]
        if not len(on) and any(walls[k][2] < 0.0 for k in near.tolist()):
            # behind an edge's line by at most tol, yet farther than tol from every edge:
            # past a sharp corner, up to tol / sin(angle / 2) outside; the brute force's
            # containment test decides, as it does there
            gap = float(env.distance_to_free(p[None])[0])
            if gap > tol:
                raise OutsideFreeSpaceError(
                    f"point {p.tolist()} is outside Q_delta by {gap:.3g}")
    else:
        on = ()
    if not len(on):
        # p strictly inside: start from Q_delta itself (its edges run counter-clockwise)
        poly, labs = room, [OBSTACLE] * len(room)
        if len(rel):
            poly, labs, _ = clip_by_neighbors(poly, labs, rel, coincident_radius(env.free_bounds))
        return np.array(poly, dtype=float).reshape(-1, 2), np.array(labs, dtype=int)
    poly, labs, _ = voronoi_polygon(p, rel, env.free_bounds)
    poly, labs = _wedge_clip(poly, labs, _wedges_at(env, p, on, tol))
    if poly is None:
        return None, None
    for k in sorted(on.tolist(), reverse=True):
        del walls[k]
    for nx, ny, c in walls:
        if not poly:
            break
        poly, labs, _ = _clip_convex(poly, labs, nx, ny, c, OBSTACLE)
    return np.array(poly, dtype=float).reshape(-1, 2), np.array(labs, dtype=int)


def swept_ring(env: Environment, vor, vor_labels, walls: LocalWalls):
    """The cell by one angular sweep over the walls' pieces inside the Voronoi polygon
    and the polygon's own edges.

    The polygon's edges close the region around p and no piece crosses them, so every
    ray ends at the first wall or at the polygon, whichever comes first: the sweep gives
    the clipped ring directly, each piece labelled by what it lies on.
    """
    # the pieces end on the polygon's edges, not 4 tol past them: a piece that reached
    # past a nearly radial edge (a neighbour 2e-6 away) crossed it inside an interval
    # between events, and the interval saw the edge beyond the wall, 0.04 outside
    t0, t1 = _liang_barsky(walls.gap, walls.den)
    cand = (walls.cross > -walls.tol_elen) & (t1 > t0)
    if walls.wedges:
        cand &= ~walls.incident
    a, d = walls.a[cand], walls.d[cand]
    t0, t1 = t0[cand, None], t1[cand, None]
    # an uncut end is the wall's own end, as the brute-force sweep sees it: a + 1 * d is
    # an ulp off edge_b - p, which from p 1e-7 away moved the event by 1e-9 rad and
    # opened a sliver between this wall and the next one through which a ray escaped
    inner_a = a + t0 * d  # t0 = 0 gives a itself, exactly
    inner_b = np.where(t1 < 1.0, a + t1 * d, walls.b[cand])
    v = np.array(vor, dtype=float)
    n_walls = len(inner_a)
    a = np.concatenate([inner_a, v])
    b = np.concatenate([inner_b, v[1:], v[:1]])
    # the sweep's lower clamp of a hit: a whole wall's distance bounds its piece's; p is
    # strictly inside the polygon, so its edges are never seen edge-on and need none
    zeros = _ZEROS[:len(v)] if len(v) <= len(_ZEROS) else np.zeros(len(v))
    t_min = np.concatenate([walls.dist[cand], zeros])
    pts, hit = _sweep(None, a, b, walls.wedges, 0.0, t_min, n_walls)
    # what each interval saw (the last entry, for hit = -1: nothing)
    edge_label = np.array([OBSTACLE] * n_walls + list(vor_labels) + [OBSTACLE])
    labels = np.empty(len(pts), dtype=int)
    labels.fill(OBSTACLE)
    labels[0::2] = edge_label[hit]
    kept = _dedupe_keep(pts, _DEDUPE * env.tol).nonzero()[0]
    # a dropped vertex repeats its predecessor: the kept edge ends on the last piece
    nxt = np.concatenate([kept[1:], kept[:1]])
    return pts[kept], labels[(nxt - 1) % len(pts)]
