"""Local cells: an agent's VLVC from the part of the map its Voronoi polygon covers.

The cell ``{q in V_i : [p_i, q] in Q_delta}`` (∩ the sensing disc) lies inside the Voronoi
polygon V_i of the neighbours the agent was given. So the polygon is built first (a
handful of half-planes, nearest neighbours first), and only the edges of Q_delta that
meet it are looked at (:func:`local_walls`): a cell costs what its neighbourhood costs,
not what the map costs. Then, in the agent's frame (p at the origin):

* where Q_delta is one small convex polygon, the cell is the Voronoi polygon clipped by
  its edges, in plain floats (:func:`convex_room_ring`);
* where Q_delta is convex inside the polygon (no reflex vertex there, no edge facing
  away from p), the cell is the polygon clipped by the half-planes of those edges, with
  no sweep (:func:`convex_ring`);
* otherwise one angular sweep over the edges' pieces inside the polygon and the
  polygon's own edges gives the clipped ring directly (:func:`swept_ring`).

Both return (ring, labels) relative to p, counter-clockwise, with ``labels[k]`` naming
the source of edge ``ring[k] -> ring[k+1]``: a neighbour index, or OBSTACLE. No I/O;
inputs are never modified.
"""

from __future__ import annotations

import math

import numpy as np

from .environment import Environment
from .visibility import OutsideFreeSpaceError, _dedupe_keep, _sweep, _wedges_at

__all__ = ["OBSTACLE", "COINCIDENT", "LocalWalls", "coincident_radius", "voronoi_polygon",
           "local_walls", "convex_ring", "convex_room_ring", "swept_ring", "local_ring"]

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


def local_ring(env: Environment, p: np.ndarray, neighbors: np.ndarray,
               sensing_range: float | None):
    """The cell of p (relative ring, labels) from the given neighbours (absolute)."""
    vor, vor_labels, halfplanes = voronoi_polygon(p, neighbors - p, env.free.bounds)
    if env.convex_walls is not None:
        return convex_room_ring(env, p, vor, vor_labels)
    walls = local_walls(env, p, vor, halfplanes, sensing_range)
    ring, labels = convex_ring(env, vor, vor_labels, walls)
    if ring is None:
        ring, labels = swept_ring(env, vor, vor_labels, walls)
    return ring, labels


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
    x0, y0 = minx - pad - p[0], miny - pad - p[1]
    x1, y1 = maxx + pad - p[0], maxy + pad - p[1]
    poly = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    labs = [OBSTACLE] * 4
    box_n = [(0.0, -1.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0)]
    box_c = [-y0, x1, y1, -x0]
    n = len(rel)
    if n == 0:
        return poly, labs, (np.array(box_n), np.array(box_c))
    d2 = rel[:, 0] * rel[:, 0] + rel[:, 1] * rel[:, 1]
    if n > _NEAREST_FIRST:
        part = np.argpartition(d2, _NEAREST_FIRST)
        head = part[:_NEAREST_FIRST]
        order = head[np.argsort(d2[head], kind="stable")]
        rest = float(d2[part[_NEAREST_FIRST]])  # the nearest of the others
    else:
        order = np.argsort(d2, kind="stable")
        rest = math.inf
    rad2 = max(x * x + y * y for x, y in poly)
    same2 = coincident_radius(bounds) ** 2
    while True:
        stop = False
        for j, (nx, ny), dj in zip(order.tolist(), rel[order].tolist(), d2[order].tolist()):
            if dj <= same2:
                continue
            if dj >= 4.0 * rad2:
                stop = True  # sorted by distance: nobody farther can cut the polygon
                break
            poly, labs, cut = _clip_convex(poly, labs, nx, ny, 0.5 * dj, j)
            if cut:
                rad2 = max(x * x + y * y for x, y in poly)
        if stop or rest >= 4.0 * rad2:
            break
        # a farther neighbour may still cut: take the others, in order
        full = np.argsort(d2, kind="stable")
        order = full[~np.isin(full, order)]
        rest = math.inf
    used = sorted({lab for lab in labs if lab >= 0})
    nrm = box_n + [(float(rel[j, 0]), float(rel[j, 1])) for j in used]
    off = box_c + [0.5 * float(d2[j]) for j in used]
    return poly, labs, (np.array(nrm), np.array(off))


def _clip_convex(poly, labs, nx, ny, c, label):
    """Keep {x : x . n <= c} of a convex polygon (lists); returns (poly, labels, changed).

    A vertex on the line stays once (no duplicate); the new edge along the line gets
    ``label``. An empty list when nothing is kept."""
    s = [nx * x + ny * y - c for x, y in poly]
    if max(s) <= 0.0:
        return poly, labs, False
    out, out_lab = [], []
    m = len(poly)
    for i in range(m):
        k = i + 1 if i + 1 < m else 0
        si, sk = s[i], s[k]
        if si <= 0.0:
            out.append(poly[i])
            if sk <= 0.0:
                out_lab.append(labs[i])
            elif si == 0.0:  # leaving at vertex i itself: the new edge starts there
                out_lab.append(label)
            else:  # leaving: the crossing starts the new edge
                out_lab.append(labs[i])
                f = si / (si - sk)
                (xi, yi), (xk, yk) = poly[i], poly[k]
                out.append((xi + f * (xk - xi), yi + f * (yk - yi)))
                out_lab.append(label)
        elif sk < 0.0:  # entering: the crossing continues edge i (at vertex k: nothing)
            f = si / (si - sk)
            (xi, yi), (xk, yk) = poly[i], poly[k]
            out.append((xi + f * (xk - xi), yi + f * (yk - yi)))
            out_lab.append(labs[i])
    return out, out_lab, True


class LocalWalls:
    """The edges of Q_delta that can change one cell, in the agent's frame.

    ``idx``: their indices into the map's edge arrays; ``a``, ``d``: start and direction
    (relative to p); ``dist``: distance from p; ``incident``: within tol of p;
    ``cross``: a x d (positive where p sees the free side); ``elen``: |d|;
    ``gap``/``den``: the Liang-Barsky rows against the Voronoi polygon's half-planes;
    ``reflex_inside``: the start vertex is a reflex vertex of Q_delta inside the polygon
    (∩ the disc); ``wedges``: the directions entering Q_delta when p is on its boundary.
    """

    __slots__ = ("idx", "a", "d", "dist", "incident", "cross", "elen", "gap", "den",
                 "reflex_inside", "wedges")

    def __init__(self, **fields):
        for name, value in fields.items():
            setattr(self, name, value)


def local_walls(env: Environment, p, vor, halfplanes, sensing_range=None) -> LocalWalls:
    """The edges of Q_delta that can change the cell of p: those meeting its polygon.

    The cell lies in the Voronoi polygon ``vor`` (from the neighbours p was given) and in
    the disc of radius r, and the segment from p to any cell point stays in both: an
    edge that misses vor ∩ disc (widened by 4 tol) cannot cut the cell, so it is dropped.

    Candidates come from the map's edge index (the bounding box of vor ∩ disc; maps of
    up to ``INDEX_MIN_EDGES`` edges take them all); each is clipped against
    ``halfplanes`` (Liang-Barsky: exact normals, where those of vor's own edges point
    anywhere once an edge is nearly zero) and, with a range, tested against the disc.
    With few agents vor is the whole box and nothing is culled.

    Raises
    ------
    OutsideFreeSpaceError
        If p is farther than tol outside Q_delta.
    """
    tol = env.tol
    margin = 4.0 * tol
    xs = [x for x, _ in vor]
    ys = [y for _, y in vor]
    bx0, bx1, by0, by1 = min(xs), max(xs), min(ys), max(ys)
    if sensing_range is not None:
        bx0, by0 = max(bx0, -sensing_range), max(by0, -sensing_range)
        bx1, by1 = min(bx1, sensing_range), min(by1, sensing_range)
    idx = env.edges_in_box(p[0] + bx0 - margin, p[1] + by0 - margin,
                           p[0] + bx1 + margin, p[1] + by1 + margin)
    a = env.edge_a[idx] - p
    d = env.edge_b[idx] - env.edge_a[idx]
    nrm, off = halfplanes
    gap = off - a @ nrm.T                       # (edges, half-planes): c - n . a
    den = d @ nrm.T
    wide = gap + margin * np.hypot(nrm[:, 0], nrm[:, 1])
    t_in, t_out = _liang_barsky(wide, den)
    sel = np.flatnonzero(t_in <= t_out)
    a, d = a[sel], d[sel]
    dist = _distance_to_origin(a, d)
    inside_a = (wide[sel] >= 0).all(axis=1)     # start vertex in the widened polygon
    if sensing_range is not None:
        reach = sensing_range + margin
        near = dist <= reach
        sel, a, d, dist = sel[near], a[near], d[near], dist[near]
        inside_a = inside_a[near] & ((a * a).sum(1) <= reach * reach)
    idx = idx[sel]
    incident = dist <= tol
    if incident.any():
        wedges = _wedges_at(env, p, idx[incident], tol)
    else:
        import shapely  # local: keeps the hot path free of the import lookup

        if not shapely.contains_xy(env.free, p[0], p[1]):
            gap_out = float(env.distance_to_free(p[None])[0])
            raise OutsideFreeSpaceError(f"point {p.tolist()} is outside Q_delta by {gap_out:.3g}")
        wedges = []
    return LocalWalls(idx=idx, a=a, d=d, dist=dist, incident=incident,
                      cross=a[:, 0] * d[:, 1] - a[:, 1] * d[:, 0],
                      elen=np.hypot(d[:, 0], d[:, 1]), gap=gap[sel], den=den[sel],
                      reflex_inside=env.edge_reflex[idx] & inside_a, wedges=wedges)


def _distance_to_origin(a, d):
    """Distance from the origin to each segment a + t d, t in [0, 1]."""
    dd = (d * d).sum(1)
    t = np.clip(-(a * d).sum(1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    c = a + t[:, None] * d
    return np.hypot(c[:, 0], c[:, 1])


def _liang_barsky(gap, den):
    """Parameter range [t_in, t_out] of segments a + t d, t in [0, 1], inside the
    half-planes n . x <= c, given gap = c - n . a and den = n . d (one row per segment);
    t_in > t_out where a segment misses the polygon."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = gap / den
    t_in = np.where(den < 0, ratio, 0.0).max(axis=1, initial=0.0)
    t_out = np.where(den > 0, ratio, 1.0).min(axis=1, initial=1.0)
    parallel_out = ((den == 0) & (gap < 0)).any(axis=1)
    return t_in, np.where(parallel_out, -1.0, t_out)


def convex_ring(env: Environment, vor, vor_labels, walls: LocalWalls):
    """The cell when Q_delta is convex inside the Voronoi polygon; (None, None) otherwise.

    Let W be the polygon (∩ the disc), widened by tol. If no reflex vertex of Q_delta
    lies in W and no edge meeting W has p behind (or on) its line, Q_delta ∩ W is one
    convex piece: each piece's boundary turns only convex, and another piece would,
    being convex and without p, have an edge facing away from p. That piece is what p
    sees, so the cell is W clipped by the half-planes of those edges. p within tol of
    two walls that do not meet (a neck) goes to the sweep, as does any doubt (flat
    vertices, edges seen edge-on).
    """
    back = (walls.cross < env.tol * walls.elen) & ~walls.incident
    if back.any() or walls.reflex_inside.any():
        return None, None
    on = walls.idx[walls.incident]
    prev = env.edge_prev
    if len(on) > 2 or (len(on) == 2 and prev[on[0]] != on[1] and prev[on[1]] != on[0]):
        return None, None
    poly, labs = vor, vor_labels
    for (ax, ay), (dx, dy) in zip(walls.a.tolist(), walls.d.tolist()):
        # free space on the left of a -> a + d: keep {x : (x - a) x d <= 0}
        poly, labs, _ = _clip_convex(poly, labs, dy, -dx, dy * ax - dx * ay, OBSTACLE)
        if not poly:
            break
    return np.array(poly, dtype=float).reshape(-1, 2), np.array(labs, dtype=int)


def convex_room_ring(env: Environment, p, vor, vor_labels):
    """The cell in a Q_delta that is one small convex polygon: the Voronoi polygon
    clipped by every edge's half-plane (p sees all of a convex set), in plain floats.

    Raises OutsideFreeSpaceError when p is farther than tol behind an edge's line (for
    a convex polygon, that is farther than tol outside it)."""
    px, py = float(p[0]), float(p[1])
    tol = env.tol
    poly, labs = vor, vor_labels
    for ax, ay, dx, dy, length in env.convex_walls:
        ax, ay = ax - px, ay - py
        # free space on the left of a -> a + d: keep {x : (x - a) x d <= 0}
        c = dy * ax - dx * ay
        if c < -tol * length:  # p = origin is behind the edge
            gap = float(env.distance_to_free(p[None])[0])
            raise OutsideFreeSpaceError(f"point {p.tolist()} is outside Q_delta by {gap:.3g}")
        poly, labs, _ = _clip_convex(poly, labs, dy, -dx, c, OBSTACLE)
    return np.array(poly, dtype=float).reshape(-1, 2), np.array(labs, dtype=int)


def swept_ring(env: Environment, vor, vor_labels, walls: LocalWalls):
    """The cell by one angular sweep over the walls' pieces inside the Voronoi polygon
    and the polygon's own edges.

    The polygon's edges close the region around p and no piece crosses them, so every
    ray ends at the first wall or at the polygon, whichever comes first: the sweep gives
    the clipped ring directly, each piece labelled by what it lies on.
    """
    t0, t1 = _liang_barsky(walls.gap, walls.den)
    front = walls.cross > -env.tol * np.maximum(walls.elen, 1e-300)
    cand = front & ~walls.incident & (t1 > t0)
    a, d = walls.a[cand], walls.d[cand]
    inner_a = a + t0[cand, None] * d
    inner_b = a + t1[cand, None] * d
    v = np.asarray(vor, dtype=float)
    vb = np.concatenate([v[1:], v[:1]])
    a = np.concatenate([inner_a, v])
    b = np.concatenate([inner_b, vb])
    n_walls = len(inner_a)
    # the sweep's lower clamp of a hit: a whole wall's distance bounds its piece's; p is
    # strictly inside the polygon, so its edges are never seen edge-on and need none
    t_min = np.concatenate([walls.dist[cand], np.zeros(len(v))])
    pts, hit = _sweep(np.zeros(2), a, b, walls.wedges, 0.0, t_min, n_walls)
    edge_label = np.concatenate([np.full(n_walls, OBSTACLE), np.asarray(vor_labels, dtype=int)])
    labels = np.full(len(pts), OBSTACLE, dtype=int)
    labels[0::2] = np.where(hit >= 0, edge_label[hit], OBSTACLE)
    kept = np.flatnonzero(_dedupe_keep(pts, env.tol))
    # a dropped vertex repeats its predecessor: the kept edge ends on the last piece
    nxt = np.concatenate([kept[1:], kept[:1]])
    return pts[kept], labels[(nxt - 1) % len(pts)]
