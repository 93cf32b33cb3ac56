"""Visibility polygon of a point in Q_delta by an exact angular sweep.

Algorithm (why it is exact and robust):

1. Every edge endpoint, seen from ``p``, gives an event angle. Between two consecutive
   event angles no edge starts or ends, and edges never cross, so one and the same edge is
   the nearest along every ray of that open interval. We find it with a single ray at the
   interval's *midpoint* (not at event angle +/- epsilon), then intersect the interval's
   two bounding rays with that edge's supporting line. The output vertices are therefore
   exact intersections, whatever the collinearities at the event angles.
2. A point ``p`` on the boundary of Q_delta (Theorem 1 drives agents onto the arcs) is
   handled explicitly: the edges through ``p`` are removed from the ray cast, and the set
   of directions that enter Q_delta at ``p`` (a half-plane on an edge, a wedge at a
   vertex) is added to the events; intervals outside it see nothing (radius 0).
3. Only edges that do not turn their back on ``p`` can be the first hit, and each is
   tested only against the rays of the intervals its angular span covers (found by
   ``searchsorted``), so the work grows with n log n plus the depth complexity of the
   scene rather than with rays x edges. With a sensing range ``r`` edges farther than
   ``r`` are never looked at.
4. Degenerate views stay inside Q_delta: every hit is clamped to the distances of its
   edge from ``p`` (a ray nearly parallel to an edge's line cannot land hundreds of units
   away; fp noise cannot land at ``p``), edges seen edge-on still block the sliver they
   span, and a sliver no edge covers (the same point's angle computed two ways) sees
   nothing. Found by a stress search: p 1e-8 from both walls of a corner, at the tip of
   a 5-degree spike, on nearly flat chains of edges, 1e-11 from a vertex.

The result is a star-shaped polygon, counter-clockwise in angle around ``p``, that may
contain ``p`` itself as a vertex (when ``p`` is on the boundary).
"""

from __future__ import annotations

import math

import numpy as np

from .environment import Environment

__all__ = ["visibility_polygon", "point_segment_distance", "OutsideFreeSpaceError"]

_TWO_PI = 2.0 * math.pi
_ANGLE_MERGE = 1e-12
#: Angular intervals narrower than this that no edge covers are fp noise (see _sweep).
_SLIVER = 1e-9
#: A wedge side measured from p is used when it narrows the wedge by less than this.
_SIDE_AGREES = 0.1
#: Ring vertices closer than this fraction of tol to their predecessor are one vertex
#: (the same point computed two ways). Not tol itself: a corner next to an event less
#: than tol / r away was dropped, cutting O(tol x wall) off the cell (1e-9 of it).
_DEDUPE = 1e-6
#: Sweeps with at most this many (interval, edge) pairs test every pair at once.
_DENSE_PAIRS = 4096
#: d @ _NORMAL is (d_y, -d_x).
_NORMAL = np.array([[0.0, -1.0], [1.0, 0.0]])
#: Event angles every sweep has, so that no interval is wider than pi / 3.
_FIXED = (-math.pi, -2 * math.pi / 3, -math.pi / 3, 0.0, math.pi / 3, 2 * math.pi / 3)
_FIXED_ANGLES = np.array(_FIXED)
_FIXED_ANGLES.flags.writeable = False


class OutsideFreeSpaceError(ValueError):
    """Raised when the query point lies outside Q_delta (beyond the tolerance)."""


def point_segment_distance(p, a, b) -> np.ndarray:
    """Euclidean distance from point ``p`` to each segment ``[a_k, b_k]`` (vectorised)."""
    a = np.asarray(a, dtype=float)
    d = np.asarray(b, dtype=float) - a
    dd = np.einsum("ij,ij->i", d, d)
    return _segment_distance(a - p, d, np.where(dd > 0, dd, 1.0))


def _segment_distance(rel_a, d, dd) -> np.ndarray:
    """Distance from the origin to each segment rel_a + t d, t in [0, 1] (``dd`` = |d|^2,
    1 for a zero-length one). The brute-force view and the local cells both call this
    on the same numbers (rows of ``Environment.edge_table``), so they call the same
    edges incident to p and clamp hits to the same distances."""
    rx, ry = rel_a[:, 0], rel_a[:, 1]
    dx, dy = d[:, 0], d[:, 1]
    t = np.minimum(np.maximum((rx * dx + ry * dy) / -dd, 0.0), 1.0)
    return np.hypot(rx + t * dx, ry + t * dy)


def _wedges_at(env: Environment, p, incident, tol: float) -> list[tuple[float, float]]:
    """Wedges (start angle, sweep) of directions that enter Q_delta from boundary point p.

    The entering directions are the *intersection* of the wedges (see :func:`_in_wedges`):
    p within tol of two edges that share a vertex is at that vertex (its wedge is right
    for convex and reflex corners alike); p within tol of two edges that do not (a neck
    of Q_delta narrower than 2 tol) can leave only between both. (A union let rays from
    p 1e-8 from both walls of a right-angle corner run through the walls.)"""
    a, b, prev = env.edge_a, env.edge_b, env.edge_prev
    inc = set(int(k) for k in incident)  # indices of the edges within tol of p

    def following(k: int) -> int:
        return int(np.flatnonzero(prev == k)[0])

    reflex = env.edge_reflex
    wedges: list[tuple[float, float]] = []
    seen_vertices: set[int] = set()
    for k in sorted(inc):
        if math.dist(p, a[k]) <= tol or int(prev[k]) in inc:
            vertex_edge = k                 # at a[k]
        elif math.dist(p, b[k]) <= tol or following(k) in inc:
            vertex_edge = following(k)      # at b[k], the start of the edge that follows
        else:
            # p inside edge k: the half-plane from the direction of b[k] to that of a[k]
            along = math.atan2(b[k][1] - a[k][1], b[k][0] - a[k][0])
            wedges.append(_wedge(p, along, along + math.pi, b[k], a[k],
                                 not reflex[following(k)], not reflex[k]))
            continue
        if vertex_edge in seen_vertices:
            continue
        seen_vertices.add(vertex_edge)
        v, out_end, in_end = a[vertex_edge], b[vertex_edge], a[prev[vertex_edge]]
        wedges.append(_wedge(p, math.atan2(out_end[1] - v[1], out_end[0] - v[0]),
                             math.atan2(in_end[1] - v[1], in_end[0] - v[0]), out_end, in_end,
                             not reflex[following(vertex_edge)], not reflex[prev[vertex_edge]]))
    return wedges


def _wedge(p, out_v: float, in_v: float, out_end, in_end, out_convex: bool = False,
           in_convex: bool = False) -> tuple[float, float]:
    """The wedge of directions entering Q_delta at a boundary point, from ``out_v``
    counter-clockwise to ``in_v`` (the directions of its sides, from the vertex or along
    the edge), as (start, sweep).

    Each side is also measured from ``p`` to the far endpoint (``out_end``/``in_end``),
    the event angle of the next edge, and the *narrower* of the two is taken. Measured
    only from the vertex, the side differs from that event angle by ~|p - v| / length
    (1e-9 rad for p 1e-7 along an edge, 3.6e-6 rad next to an edge 1e-5 long), and a ray
    in the sliver between them, covered by no edge, slipped past the corner into the
    outside. The narrower side either coincides with the event angle or puts the sliver
    outside the wedge (seen as nothing).

    A far endpoint that is a convex vertex (``out_convex``/``in_convex``) always narrows
    the side, by however much: past it the next edge turns into the free side, so the
    directions between pass outside it. (p 4.4e-9 outside an edge and 9.7e-9 from its
    convex end, just farther than tol: the side measured from p was 0.47 rad narrower,
    and with a range the rays between, meeting no wall, saw 2 r of the outside.) Past a
    reflex one the free space goes on, so only a narrowing below ``_SIDE_AGREES`` is
    taken there."""
    out_p = math.atan2(out_end[1] - p[1], out_end[0] - p[0])
    in_p = math.atan2(in_end[1] - p[1], in_end[0] - p[0])
    d_out = _signed_gap(out_p, out_v)
    d_in = _signed_gap(in_p, in_v)
    full = (in_v - out_v) % _TWO_PI
    start = out_p if 0.0 < d_out < (full if out_convex else _SIDE_AGREES) else out_v
    end = in_p if -(full if in_convex else _SIDE_AGREES) < d_in < 0.0 else in_v
    if abs(d_out) < 1e-15:
        start = out_p  # the same direction: take the event angle's own value
    if abs(d_in) < 1e-15:
        end = in_p
    sweep = (end - start) % _TWO_PI
    if _signed_gap(start, out_v) + _signed_gap(in_v, end) >= full:
        sweep = 0.0  # both sides narrowed past each other: no direction enters
    return start, sweep


def _signed_gap(x: float, y: float) -> float:
    """x - y as an angle in [-pi, pi)."""
    return (x - y + math.pi) % _TWO_PI - math.pi


def _in_wedges(angles: np.ndarray, wedges) -> np.ndarray:
    """Directions in every wedge (their intersection; none given: all directions)."""
    ok = np.ones(len(angles), dtype=bool)
    for start, sweep in wedges:
        ok &= ((angles - start) % _TWO_PI) <= sweep
    return ok


def _ranges(starts: np.ndarray, stops: np.ndarray, n_owners: int | None = None):
    """Concatenate arange(start, stop) for each pair; returns (index, owner).

    With ``n_owners`` the pairs come in blocks of that many, and the owner is the
    position within a block (pair ``k`` belongs to ``k % n_owners``)."""
    counts = np.maximum(stops - starts, 0)
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(starts)), counts)
    offs = np.cumsum(counts) - counts
    idx = np.arange(total) - np.repeat(offs - starts, counts)
    if n_owners is not None:
        owner %= n_owners
    return idx, owner


def _sweep(p, a, b, wedges, far: float, seg_dist: np.ndarray, n_walls: int | None = None):
    """One angular sweep over the front-facing edges [a, b]; returns (vertices, hit).

    ``p`` None means the origin (a local cell's frame: no subtraction, no addition).
    ``seg_dist`` holds each edge's distance from ``p`` (the nearest a hit can be).
    ``hit[i]`` is the edge seen in interval ``i`` (between vertices ``2i`` and ``2i+1``),
    -1 where nothing is seen.

    The first ``n_walls`` edges (all by default) are walls. Any others bound the region
    of interest (the cell's Voronoi polygon, closed around ``p``): they are seen where no
    wall comes first, and since they close the region, no ray misses everything.

    A ray that hits no edge ends at ``far``; pass ``far=0`` when nothing may be missed
    (no sensing range: from a point of the bounded Q_delta every entering ray hits a
    wall, so a miss can only be a zero-width sliver of fp noise, and 0 keeps it inside).
    A sliver (an interval between wall events narrower than ``_SLIVER``) that meets no
    wall sees nothing, whatever bounds it.

    Each edge is tested only against the rays of the intervals its angular span covers
    (a searchsorted range), so the work is O((n + P) log n) with P the total depth
    complexity, instead of rays x edges. Small sweeps (a local cell's) test all pairs
    as one matrix, masked to the same spans: the same answer in fewer numpy calls.
    """
    n_all = len(a)
    n_walls = n_all if n_walls is None else n_walls
    origin = p is None
    ab = np.concatenate((a, b))
    rel = ab if origin else ab - p
    th = np.arctan2(rel[:, 1], rel[:, 0])
    th_a, th_b = th[:n_all], th[n_all:]
    fixed = _FIXED_ANGLES
    if wedges:
        fixed = np.concatenate((fixed, [_wrap(x) for start, sweep in wedges
                                        for x in (start, start + sweep)]))
    if n_walls == n_all:
        ang = wall_ang = _merge_angles(np.concatenate((th, fixed)))
    else:
        wall_ang = _merge_angles(np.concatenate((th_a[:n_walls], th_b[:n_walls], fixed)))
        ang = _merge_angles(np.concatenate((wall_ang, th_a[n_walls:])))
    n_int = len(ang)
    hi = np.empty(n_int)
    hi[:-1] = ang[1:]
    hi[-1] = ang[0] + _TWO_PI
    mid = (ang + hi) * 0.5
    lm = np.concatenate((ang, mid))
    trig = np.empty((2 * n_int, 2))  # rows (cos, sin): starts, then midpoints
    np.cos(lm, out=trig[:, 0])
    np.sin(lm, out=trig[:, 1])
    cos_mid, sin_mid = trig[n_int:, 0], trig[n_int:, 1]
    # an interval's end ray is the next one's start ray (the same direction, not
    # cos(a + 2 pi)): [start rays | end rays]
    trig2 = np.concatenate((trig[:n_int], trig[1:n_int], trig[:1]))
    cos2, sin2 = trig2[:, 0], trig2[:, 1]
    wall_seen = None
    if n_all:
        rel_a, rel_b = rel[:n_all], rel[n_all:]
        e = rel_b - rel_a
        cae = rel_a[:, 0] * e[:, 1] - rel_a[:, 1] * e[:, 0]
        t_min = seg_dist
        r_ab = np.hypot(rel[:, 0], rel[:, 1])
        r_a, r_b = r_ab[:n_all], r_ab[n_all:]
        t_max = np.maximum(r_a, r_b)
        # a front-facing edge subtends less than pi; a tiny negative difference (a
        # micro-edge or a nearly radial one) must give span 0, not 2 pi
        s0 = np.mod(th_a - ang[0], _TWO_PI) + ang[0]
        s1 = s0 + np.maximum(np.mod(th_b - th_a + math.pi, _TWO_PI) - math.pi, 0.0)
        i0 = np.searchsorted(mid, s0, side="right")
        i01 = np.searchsorted(mid, np.concatenate((s1, s1 - _TWO_PI)), side="left")
        i1, j1 = i01[:n_all], i01[n_all:]
        if n_int * n_all <= _DENSE_PAIRS:
            # few rays and edges: every pair at once (fewer numpy calls than the ranges)
            k = np.arange(n_int)[:, None]
            covered = ((k >= i0) & (k < i1)) | (k < j1)
            # cos e_y - sin e_x for every (ray, edge): one product with the edges' normals
            den = trig[n_int:] @ (e @ _NORMAL).T
            # a ray parallel to an edge (den 0) gives t = 0, which is no hit
            t = cae / np.where(den != 0, den, np.inf)
            t = np.where(covered & (t > 0), np.minimum(np.maximum(t, t_min), t_max), np.inf)
            best = t.argmin(axis=1)
            best_t = t[k[:, 0], best]
        else:
            ray, edge = _ranges(np.concatenate([i0, np.zeros_like(j1)]),
                                np.concatenate([i1, j1]), n_all)
            den = cos_mid[ray] * e[edge, 1] - sin_mid[ray] * e[edge, 0]
            t = cae[edge] / np.where(den != 0, den, np.inf)  # parallel: t = 0, no hit
            t = np.where(t > 0, np.minimum(np.maximum(t, t_min[edge]), t_max[edge]), np.inf)
            ok = t < np.inf
            order = np.lexsort((t, ray))
            ray_s = ray[order]
            first = np.concatenate(((True,), ray_s[1:] != ray_s[:-1]))
            sel = order[first]
            sel = sel[ok[sel]]
            best = np.zeros(n_int, dtype=np.intp)
            best[ray[sel]] = edge[sel]
            best_t = np.empty(n_int)
            best_t.fill(np.inf)
            best_t[ray[sel]] = t[sel]
        seen = best_t < np.inf
        hit = np.where(seen, best, -1)
        # the interval's bounding rays meet its edge's line at exact intersections
        # (computed for every interval, kept where it sees an edge)
        he2 = np.concatenate((best, best))
        den2 = cos2 * e[he2, 1] - sin2 * e[he2, 0]
        tt = cae[he2] / np.where(den2 != 0, den2, np.nan)  # parallel: the mid-ray's t
        tt = np.minimum(np.maximum(tt, t_min[he2]), t_max[he2])
        tt = np.where(np.isfinite(tt), tt, np.concatenate((best_t, best_t)))
        # a bounding ray at the edge's own end meets it there: seen from p 2e-8 off its
        # line, the intersection of a ray along the edge was 4e-8 past its end, past a
        # convex corner and 1.6e-8 outside Q_delta
        at_end = np.abs(np.mod(np.concatenate((ang, hi)) - np.concatenate((th_a[best], th_b[best]))
                               + math.pi, _TWO_PI) - math.pi) <= _ANGLE_MERGE
        if np.count_nonzero(at_end):
            tt = np.where(at_end, np.concatenate((r_a[best], r_b[best])), tt)
        tt = np.where(np.concatenate((seen, seen)), tt, far)
    else:
        hit = np.full(n_int, -1)
        tt = np.full(2 * n_int, float(far))
        seen = hit >= 0
    # a sliver no wall covers exists only by fp noise (the same point's angle computed
    # two ways): nothing is seen through it, whatever the range or the region
    if n_walls == n_all:
        narrow = (hi - ang) < _SLIVER
    else:
        if (np.count_nonzero(wall_ang[1:] - wall_ang[:-1] < _SLIVER)
                or wall_ang[0] + _TWO_PI - wall_ang[-1] < _SLIVER):
            k = np.searchsorted(wall_ang, mid, side="right")
            w_all = np.concatenate(((wall_ang[-1] - _TWO_PI,), wall_ang,
                                    (wall_ang[0] + _TWO_PI,)))
            narrow = (w_all[k + 1] - w_all[k]) < _SLIVER
        else:
            narrow = None
    blind = None
    if narrow is not None and np.count_nonzero(narrow):
        if n_walls == n_all:
            wall_seen = seen
        elif n_int * n_all <= _DENSE_PAIRS:
            wall_seen = (t[:, :n_walls] < np.inf).any(axis=1)
        else:
            wall_seen = np.zeros(n_int, dtype=bool)
            wall_seen[ray[ok & (edge < n_walls)]] = True
        blind = narrow & ~wall_seen
    if wedges:
        out = ~_in_wedges(mid, wedges)
        blind = out if blind is None else blind | out
    if blind is not None and np.count_nonzero(blind):
        tt[np.concatenate((blind, blind))] = 0.0
        hit[blind] = -1
    pts = np.empty((n_int, 2, 2))
    pts[:, :, 0] = (tt * cos2).reshape(2, n_int).T
    pts[:, :, 1] = (tt * sin2).reshape(2, n_int).T
    pts = pts.reshape(-1, 2)
    if not origin:
        pts += p
    return pts, hit


def _merge_angles(ang: np.ndarray) -> np.ndarray:
    """Sorted angles in [-pi, pi), those closer than _ANGLE_MERGE to the previous dropped.

    The input must lie in [-pi, pi] (arctan2's range; other angles go through
    :func:`_wrap` first): an angle is kept as it is, not as (a + pi) mod 2 pi - pi, which
    is an ulp of pi away from it, so an event is the very angle of its endpoint."""
    ang = np.sort(ang)
    if ang[-1] >= math.pi:  # pi itself is -pi
        ang = np.concatenate((ang[ang >= math.pi] - _TWO_PI, ang[ang < math.pi]))
    keep = np.empty(len(ang), dtype=bool)
    keep[0] = True
    np.greater(ang[1:] - ang[:-1], _ANGLE_MERGE, out=keep[1:])
    ang = ang[keep]
    if len(ang) > 1 and ang[-1] - ang[0] > _TWO_PI - _ANGLE_MERGE:
        ang = ang[:-1]
    return ang


def _wrap(angle: float) -> float:
    """An angle in [-pi, pi) (as numpy's mod would give it)."""
    return (angle + math.pi) % _TWO_PI - math.pi


def _dedupe_keep(pts: np.ndarray, tol: float) -> np.ndarray:
    """Which ring vertices to keep: those more than tol from their predecessor (one, at
    least)."""
    step = pts - np.concatenate((pts[-1:], pts[:-1]))
    keep = step[:, 0] * step[:, 0] + step[:, 1] * step[:, 1] > tol * tol
    if not np.count_nonzero(keep):
        keep[0] = True
    return keep


def _dedupe_ring(pts: np.ndarray, tol: float) -> np.ndarray:
    if len(pts) == 0:
        return pts
    return pts[_dedupe_keep(pts, tol)]


class _View:
    """What the sweep needs to know about edges ``idx`` (global indices) seen from p.

    Raises OutsideFreeSpaceError when p is farther than tol outside Q_delta: p within
    tol of an edge is on the boundary (its wedges of entering directions are computed);
    otherwise it must be inside. ``idx`` must hold every edge within tol of p.
    """

    __slots__ = ("idx", "a", "b", "dist", "incident", "front", "wedges")

    def __init__(self, env: Environment, p, idx: np.ndarray):
        tol = env.tol
        rows = env.edge_table[idx]
        a, b = rows[:, 0:2], rows[:, 2:4]
        dist = _segment_distance(a - p, rows[:, 4:6], rows[:, 8])
        incident = dist <= tol
        if incident.any():
            self.wedges = _wedges_at(env, p, idx[incident], tol)
        else:
            if not env.contains(float(p[0]), float(p[1])):
                gap = float(env.distance_to_free(p[None])[0])
                raise OutsideFreeSpaceError(f"point {p.tolist()} is outside Q_delta by {gap:.3g}")
            self.wedges = []
        # Only edges with free space on the side of p can be the first hit of a ray that
        # starts in the free space; back faces and edges through p are skipped.
        # cross / |e| is the signed distance from p to the edge's line. Edges whose line
        # passes within tol of p are seen (nearly) edge-on: a radial wall (a shadow edge
        # of a scanned polygon), or the next edge of a nearly flat chain. They stay: they
        # block the thin span they cover, and the sweep clamps every hit to the edge's
        # own distances from p, so fp noise cannot put a hit at t ~ 0 (that collapsed
        # whole intervals onto p) nor hundreds of units away.
        rel = a - p
        cross = rel[:, 0] * rows[:, 6] + rel[:, 1] * rows[:, 7]
        self.front = cross > -rows[:, 10]
        self.idx, self.a, self.b, self.dist, self.incident = idx, a, b, dist, incident


def _checked_point(env: Environment, p) -> np.ndarray:
    p = np.asarray(p, dtype=float).reshape(2)
    if not (math.isfinite(p[0]) and math.isfinite(p[1])):
        raise ValueError(f"query point must be finite, got {p.tolist()}")
    if env.n_edges == 0:
        raise OutsideFreeSpaceError("Q_delta is empty")
    return p


def visibility_polygon(env: Environment, p, *, max_range: float | None = None) -> np.ndarray:
    """Vertices of the visibility polygon of ``p`` in Q_delta, CCW around ``p``.

    Parameters
    ----------
    env : Environment
    p : (2,) array-like
        Query point, in Q_delta (a point on its boundary is fine).
    max_range : float or None, keyword-only
        Only edges closer than this can occlude anything of interest (the caller clips the
        result to the disc of that radius). Rays that see no edge within the range end at
        ``2 * max_range``, and chords between such points stay outside the disc. On a
        large map only the edges near the disc are looked at (the map's edge index).

    Returns
    -------
    (k, 2) float array. ``p`` appears as a vertex when it lies on dQ_delta. A point
    whose visible set has no area (e.g. the tip of a zero-width spike) gives a polygon of
    zero area; it never raises for a point within ``env.tol`` of Q_delta.

    Raises
    ------
    OutsideFreeSpaceError
        If ``p`` is farther than ``env.tol`` outside Q_delta.
    """
    p = _checked_point(env, p)
    if max_range is None:
        idx = np.arange(env.n_edges)
        far = 0.0  # every ray meets a wall: a miss is a zero-width sliver (see _sweep)
    else:
        reach = max_range + env.tol
        idx = env.edges_in_box(p[0] - reach, p[1] - reach, p[0] + reach, p[1] + reach)
        far = 2.0 * max_range
    view = _View(env, p, idx)
    candidates = view.front & ~view.incident
    if max_range is not None:
        candidates &= view.dist <= max_range
    pts, _ = _sweep(p, view.a[candidates], view.b[candidates], view.wedges, far,
                    view.dist[candidates])
    return _dedupe_ring(pts, _DEDUPE * env.tol)
