"""``lu``: visibility-based Voronoi partition, projected centroid, planned path (after Lu et al. [20]).

The other side of the paper's Table I. Per agent and tick:

1. **Partition.** Each point q of Q_delta goes to the nearest agent that *sees* q (the
   segment [p_j, q] lies in Q, and |q - p_j| <= r with a range). Regions extend behind
   other agents' blind spots and can be disconnected. Agent i's region is

       R_i = (V_i ∩ Q_delta) minus the union over j of (V_j ∩ {q : |q - p_j| < |q - p_i|}),

   V_j the view (visibility polygon) of agent j. So every agent needs the views of the
   agents whose views overlap its own: an input here (:class:`AgentView`), with its size
   in bytes as JSON carries it, so the runtime can count them.
2. **Target.** The phi-weighted centroid of R_i, projected to the closest point of R_i
   (within the agent's component of Q_delta): [20]'s "closest point inside the visible
   Voronoi cell".
3. **Path.** The shortest path from p_i to the target inside Q_delta: a straight line if
   that stays in Q_delta, else Dijkstra on the visibility graph of Q_delta's reflex
   vertices (:func:`shortest_path`). It is followed at the control law's speed: in a
   tick of length dt the agent moves along the path by min(k dt L, L_1), L the path's
   length and L_1 its first leg's. So the speed is k L, eq. (11)'s k |c - p| with the
   path length for the straight distance, except that no tick goes past the next
   waypoint (the straight motion of one tick stays on the path, inside Q_delta). With a
   straight path the step is k dt (target - p), the ``projected`` baseline's.

Where it departs from [20]: [20] discretises the environment and grows regions by
flooding a grid; here the regions are exact polygons (shapely). [20] has no
delta-contraction: here agents *see* in Q (what their sensor sees, as in the sensed mode
of worldsim), the partition is of Q_delta (the region this project covers), and paths are
planned in Q_delta (where a robot of radius delta fits). A target seen in Q may lie
behind a corner of Q_delta, which is where the path planner acts. [20]'s second
algorithm (driving towards frontiers to explore) is not implemented.

The command also carries the agent's VLVC (``cell``), which this controller does not
use: the objective H_vis (eq. 7) is evaluated the same way for every controller.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point, Polygon
from shapely.geometry.polygon import orient

from viscover.geometry import (Cell, Density, Environment, OutsideFreeSpaceError, compute_cell,
                               region_moments, visibility_polygon)
from viscover.geometry.environment import polygons as _polygons
from viscover.geometry.sensing import environment_of_region

from .law import Command

__all__ = ["AgentView", "LuCommand", "VisibilityGraph", "agent_view", "visibility_partition",
           "region_target", "visibility_graph", "shortest_path", "follow_path", "lu_command",
           "lu_commands"]

#: Segments per quarter circle of the sensing disc in a view polygon.
_DISC_SEGMENTS = 16


# --------------------------------------------------------------------------- views

@dataclass(frozen=True, eq=False)
class AgentView:
    """What agent j sends the agents whose views overlap its own: its position and its
    view, the visibility polygon of p_j in Q (clipped to the sensing disc, polygonised
    with 16 segments per quarter circle), absolute coordinates, one ring.

    JSON (:meth:`to_json`): ``{"owner": [x, y], "polygon": [[x, y], ...]}``.
    """

    owner: np.ndarray
    polygon: np.ndarray

    def to_json(self) -> dict:
        return {"owner": [float(self.owner[0]), float(self.owner[1])],
                "polygon": np.asarray(self.polygon, dtype=float).reshape(-1, 2).tolist()}

    @classmethod
    def from_json(cls, obj: Mapping) -> "AgentView":
        owner = np.asarray(obj["owner"], dtype=float).reshape(2)
        poly = np.asarray(obj["polygon"], dtype=float).reshape(-1, 2)
        if not (np.all(np.isfinite(owner)) and np.all(np.isfinite(poly))):
            raise ValueError("an agent view must be finite numbers")
        return cls(owner=owner, polygon=poly)

    @property
    def nbytes(self) -> int:
        """Size of the compact JSON encoding, bytes."""
        return len(json.dumps(self.to_json(), separators=(",", ":")))

    @functools.cached_property
    def shape(self):
        """The view as a valid shapely geometry (empty for fewer than 3 vertices)."""
        if len(self.polygon) < 3:
            return Polygon()
        return shapely.make_valid(Polygon(self.polygon))


@functools.lru_cache(maxsize=8)
def _sight(env: Environment) -> Environment:
    """Q itself as an Environment, for what the sensors see (no contraction)."""
    return environment_of_region(env.region, tol_scale=env.scale)


def agent_view(env: Environment, position, *, sensing_range: float | None = None) -> AgentView:
    """The view of an agent at ``position``: its visibility polygon in Q (a sensor sees in
    Q, not only in Q_delta), clipped to the disc of radius ``sensing_range``."""
    p = np.asarray(position, dtype=float).reshape(2)
    poly = visibility_polygon(_sight(env), p, max_range=sensing_range)
    if sensing_range is not None and len(poly) >= 3:
        disc = Point(*p).buffer(sensing_range, quad_segs=_DISC_SEGMENTS)
        geom = shapely.make_valid(Polygon(poly)).intersection(disc)
        parts = _polygons(geom)
        if parts:
            # star-shaped about p: one part holds p (fp slivers aside)
            best = max(parts, key=lambda g: g.area)
            poly = np.asarray(orient(best, 1.0).exterior.coords)[:-1]
    return AgentView(owner=p, polygon=poly)


# --------------------------------------------------------------------------- partition

def _closer_halfplane(p_i, p_j, reach: float) -> Polygon:
    """{q : |q - p_j| < |q - p_i|} within ``reach`` of the bisector's midpoint."""
    d = p_j - p_i
    n = d / np.hypot(*d)
    t = np.array([-n[1], n[0]])
    m = 0.5 * (p_i + p_j)
    return Polygon([m - reach * t, m + reach * t, m + reach * t + reach * n,
                    m - reach * t + reach * n])


def visibility_partition(env: Environment, view: AgentView,
                         neighbor_views: Sequence[AgentView]):
    """Agent i's region R_i of the visibility-based Voronoi partition of Q_delta.

    Parameters
    ----------
    env : Environment
    view : the agent's own :class:`AgentView` (its ``owner`` is the agent's position).
    neighbor_views : the views of other agents (any that overlap ``view``; others do not
        change the result).

    Returns
    -------
    shapely Polygon or MultiPolygon (possibly with holes, possibly empty): the points
    of Q_delta that the agent sees and that no agent seeing them is nearer to. Ties
    (measure zero) go to neither.
    """
    p = view.owner
    region = view.shape.intersection(env.free)
    reach = 4.0 * env.scale
    taken = [nv.shape.intersection(_closer_halfplane(p, nv.owner, reach))
             for nv in neighbor_views
             if not np.array_equal(nv.owner, p) and nv.shape.intersects(region)]
    if taken:
        region = region.difference(shapely.union_all(taken))
    parts = _polygons(region)
    if not parts:
        return Polygon()
    return parts[0] if len(parts) == 1 else shapely.MultiPolygon(parts)


def _moments(density: Density, origin, geom):
    """Exact moments of a shapely (Multi)Polygon (rings oriented, holes subtracted)."""
    a_list, b_list = [], []
    for poly in _polygons(geom):
        poly = orient(poly, 1.0)
        for ring in [poly.exterior, *poly.interiors]:
            xy = np.asarray(ring.coords)[:-1] - origin
            a_list.append(xy)
            b_list.append(np.roll(xy, -1, axis=0))
    if not a_list:
        return region_moments(density, origin, np.zeros((0, 2)), np.zeros((0, 2)))
    return region_moments(density, origin, np.concatenate(a_list), np.concatenate(b_list))


def region_target(env: Environment, position, region, *, density: Density):
    """(centroid, target): the phi-weighted centroid of ``region`` and its closest point
    in the part of ``region`` in ``position``'s component of Q_delta (the target). An
    empty or massless region gives ``position`` for both."""
    p = np.asarray(position, dtype=float).reshape(2)
    mom = _moments(density, p, region)
    if mom.mass <= 0:
        return p.copy(), p.copy()
    c = mom.centroid(p)
    reachable = region
    if len(env.components) > 1:
        reachable = region.intersection(env.components[env.component_of(p)])
    if reachable.is_empty:
        return c, p.copy()
    pt = Point(*c)
    if reachable.covers(pt):
        return c, c.copy()
    from shapely.ops import nearest_points

    near = nearest_points(reachable, pt)[0]
    return c, np.array([near.x, near.y])


# --------------------------------------------------------------------------- paths

@dataclass(frozen=True, eq=False)
class VisibilityGraph:
    """The visibility graph of Q_delta's reflex vertices, for shortest paths.

    ``nodes`` (n, 2) are the reflex vertices (interior angle > pi, seen from the free
    space: the vertices of the polygonised arcs around Q's convex corners), ``prev`` and
    ``next`` their neighbours along the boundary. ``edges`` (m, 2) index node pairs whose
    segment lies in Q_delta and is tangent to the boundary at both ends (a shortest path
    bends only there), ``lengths`` (m,) their lengths. ``free`` is Q_delta grown by
    ``env.tol``, prepared, for segment tests (a path may run along the boundary).
    """

    nodes: np.ndarray
    prev: np.ndarray
    next: np.ndarray
    edges: np.ndarray
    lengths: np.ndarray
    free: object


def _tangent(nodes, prev, nxt, direction) -> np.ndarray:
    """A line from each node along ``direction`` keeps both boundary neighbours on one
    side (or on it): the node is a possible bend of a shortest path in that direction."""
    c1 = direction[:, 0] * (prev - nodes)[:, 1] - direction[:, 1] * (prev - nodes)[:, 0]
    c2 = direction[:, 0] * (nxt - nodes)[:, 1] - direction[:, 1] * (nxt - nodes)[:, 0]
    return c1 * c2 >= 0


def _segments_free(free, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if len(a) == 0:
        return np.zeros(0, dtype=bool)
    return shapely.covers(free, shapely.linestrings(np.stack([a, b], axis=1)))


@functools.lru_cache(maxsize=8)
def visibility_graph(env: Environment) -> VisibilityGraph:
    """The :class:`VisibilityGraph` of ``env`` (built once per environment, cached)."""
    a, b, prev_edge = env.edge_a, env.edge_b, env.edge_prev
    e_in = b[prev_edge] - a[prev_edge]
    e_out = b - a
    turn = e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]
    reflex = np.flatnonzero(turn < 0)            # a right turn with free space on the left
    nodes = a[reflex]
    prev = a[prev_edge[reflex]]
    nxt = b[reflex]
    free = env.free.buffer(env.tol)
    shapely.prepare(free)
    n = len(nodes)
    i, j = np.triu_indices(n, 1)
    d = nodes[j] - nodes[i]
    ok = _tangent(nodes[i], prev[i], nxt[i], d) & _tangent(nodes[j], prev[j], nxt[j], d)
    i, j = i[ok], j[ok]
    vis = _segments_free(free, nodes[i], nodes[j])
    i, j = i[vis], j[vis]
    lengths = np.hypot(*(nodes[j] - nodes[i]).T)
    return VisibilityGraph(nodes=nodes, prev=prev, next=nxt, edges=np.stack([i, j], 1),
                           lengths=lengths, free=free)


def shortest_path(env: Environment, start, goal, *,
                  graph: VisibilityGraph | None = None) -> np.ndarray | None:
    """The shortest path from ``start`` to ``goal`` inside Q_delta, as (k, 2) waypoints
    from start to goal (k = 2 for a straight line); None if they are not connected.

    Both points must be in Q_delta (its boundary included). The path runs along
    straight segments between reflex vertices of Q_delta (the classical visibility-graph
    result for polygonal domains), found with Dijkstra (scipy.sparse.csgraph). A path may
    touch dQ_delta (Q_delta is closed); segments are tested against Q_delta grown by
    ``env.tol``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    s = np.asarray(start, dtype=float).reshape(2)
    g = np.asarray(goal, dtype=float).reshape(2)
    graph = graph or visibility_graph(env)
    if np.array_equal(s, g) or _segments_free(graph.free, s[None], g[None])[0]:
        return np.stack([s, g])
    n = len(graph.nodes)
    rows, cols, wts = [graph.edges[:, 0]], [graph.edges[:, 1]], [graph.lengths]
    for idx, pt in ((n, s), (n + 1, g)):
        d = graph.nodes - pt
        ok = _tangent(graph.nodes, graph.prev, graph.next, d)
        cand = np.flatnonzero(ok)
        vis = cand[_segments_free(graph.free, np.repeat(pt[None], len(cand), 0),
                                  graph.nodes[cand])]
        rows.append(np.full(len(vis), idx))
        cols.append(vis)
        wts.append(np.hypot(*(graph.nodes[vis] - pt).T))
    # a zero length (start on a node) must stay an edge: csgraph drops explicit zeros
    w = np.maximum(np.concatenate(wts), 1e-300)
    mat = coo_matrix((w, (np.concatenate(rows), np.concatenate(cols))),
                     shape=(n + 2, n + 2)).tocsr()
    dist, pred = dijkstra(mat, directed=False, indices=n, return_predecessors=True)
    if not math.isfinite(dist[n + 1]):
        return None
    order = [n + 1]
    while order[-1] != n:
        order.append(int(pred[order[-1]]))
    pts = np.concatenate([graph.nodes, s[None], g[None]])
    return pts[order[::-1]]


def follow_path(path: np.ndarray, *, gain: float, dt: float) -> np.ndarray:
    """Where the agent is after one tick on ``path``: min(k dt L, L_1) along it, L the
    path length, L_1 the first leg's (see the module docstring)."""
    legs = np.hypot(*np.diff(path, axis=0).T)
    total = float(legs.sum())
    if total == 0.0:
        return path[0].copy()
    step = min(gain * dt * total, float(legs[0]))
    return path[0] + (path[1] - path[0]) * (step / float(legs[0]))


# --------------------------------------------------------------------------- command

@dataclass(frozen=True, eq=False)
class LuCommand(Command):
    """A :class:`~viscover.control.law.Command` of the ``lu`` controller.

    ``centroid`` is the target (the projected centroid), so ``error`` = |target - p|;
    ``region`` the agent's partition region, ``region_centroid`` its centroid, ``path``
    the planned waypoints, ``received_views`` / ``received_bytes`` how many views it
    used and their JSON size. ``cell`` is the VLVC, for H_vis only.
    """

    region: object
    region_centroid: np.ndarray
    path: np.ndarray
    received_views: int
    received_bytes: int


def lu_command(env: Environment, cell: Cell, view: AgentView,
               neighbor_views: Sequence[AgentView], *, density: Density, gain: float,
               dt: float, graph: VisibilityGraph | None = None) -> LuCommand:
    """Velocity command of one agent from its view and the views it received.

    Parameters
    ----------
    env : Environment
    cell : the agent's VLVC (``compute_cell``), carried for H_vis; not used to steer.
    view : the agent's own :func:`agent_view`.
    neighbor_views : the views of the agents whose views overlap the agent's.
    density, gain, dt : keyword-only; phi, k and the time step (seconds).
    graph : keyword-only; the environment's :func:`visibility_graph` (cached if omitted).
    """
    p = np.asarray(view.owner, dtype=float)
    region = visibility_partition(env, view, neighbor_views)
    c, target = region_target(env, p, region, density=density)
    path = shortest_path(env, p, target, graph=graph)
    if path is None:            # unreachable (another component): hold still
        path = np.stack([p, p])
        target = p.copy()
    nxt = follow_path(path, gain=gain, dt=dt)
    return LuCommand(cell=cell, centroid=target, velocity=(nxt - p) / dt, clipped=False,
                     region=region, region_centroid=c, path=path,
                     received_views=len(neighbor_views),
                     received_bytes=sum(v.nbytes for v in neighbor_views))


def lu_commands(env: Environment, positions, *, density: Density, gain: float, dt: float,
                sensing_range: float | None = None,
                hold_outside: bool = False) -> list[LuCommand | None]:
    """Every agent's :func:`lu_command`, views exchanged centrally: each agent receives
    the views that intersect its own (what the runtime must deliver).

    With ``hold_outside`` an agent outside Q_delta gets ``None`` (it holds still; its view
    still counts for the others), otherwise that raises
    :class:`~viscover.geometry.OutsideFreeSpaceError`.
    """
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    graph = visibility_graph(env)
    views = []
    for p in pos:
        try:
            views.append(agent_view(env, p, sensing_range=sensing_range))
        except OutsideFreeSpaceError:   # inside an obstacle: sees nothing
            if not hold_outside:
                raise
            views.append(AgentView(owner=p.copy(), polygon=np.zeros((0, 2))))
    shapes = [v.shape for v in views]
    for s in shapes:
        shapely.prepare(s)
    out: list[LuCommand | None] = []
    for i in range(len(pos)):
        try:
            cell = compute_cell(env, pos[i], np.delete(pos, i, axis=0), density=density,
                                sensing_range=sensing_range)
        except OutsideFreeSpaceError:
            if not hold_outside:
                raise
            out.append(None)
            continue
        got = [views[j] for j in range(len(pos)) if j != i and shapes[j].intersects(shapes[i])]
        out.append(lu_command(env, cell, views[i], got, density=density, gain=gain, dt=dt,
                              graph=graph))
    return out
