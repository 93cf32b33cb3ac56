"""The ``lu`` controller (after Lu et al.): its partition against the definition sampled
densely, its paths against a brute-force Dijkstra, and a run."""

import heapq
import json

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point

from test_gradient import problem, random_positions
from viscover.control.law import control
from viscover.control.lu import (AgentView, agent_view, follow_path, lu_commands,
                                 region_target, shortest_path, visibility_graph,
                                 visibility_partition)
from viscover.worldsim.simulate import simulate


def sees(region, p, q, r):
    """Reference: q is seen from p iff [p, q] lies in Q (and |q - p| <= r)."""
    segs = shapely.linestrings([[tuple(p), tuple(x)] for x in q])
    ok = shapely.covers(region, segs)
    if r is not None:
        ok &= np.hypot(*(q - p).T) <= r
    return ok


@pytest.mark.parametrize("name,r,seed", [("scene_b", None, 0), ("office", None, 1),
                                         ("scene_b", 3.0, 2), ("scene_c", None, 3)])
def test_partition_is_nearest_seeing_agent(name, r, seed):
    pb = problem(name, sensing_range=r)
    env = pb.env
    pos = random_positions(pb, 6, seed, margin=0.1)
    views = [agent_view(env, p, sensing_range=r) for p in pos]
    regions = [visibility_partition(env, views[i], views[:i] + views[i + 1:])
               for i in range(len(pos))]
    # every region lies in Q_delta, the regions do not overlap, and together they are
    # exactly the part of Q_delta that somebody sees
    seen = shapely.union_all([v.shape for v in views]).intersection(env.free)
    union = shapely.union_all(regions)
    assert all(env.free.buffer(1e-9).covers(g) for g in regions)
    assert sum(g.area for g in regions) == pytest.approx(union.area, rel=1e-9)
    assert union.symmetric_difference(seen).area < 1e-9 * env.free.area
    # dense sampling of the definition
    minx, miny, maxx, maxy = env.free.bounds
    xs, ys = np.meshgrid(np.linspace(minx, maxx, 90), np.linspace(miny, maxy, 60))
    q = np.stack([xs.ravel(), ys.ravel()], 1)
    q = q[shapely.contains_xy(env.free, q[:, 0], q[:, 1])]
    vis = np.stack([sees(env.region, p, q, r) for p in pos], 1)
    d = np.hypot(*(q[:, None, :] - pos[None, :, :]).transpose(2, 0, 1))
    d_seen = np.where(vis, d, np.inf)
    want = np.where(vis.any(1), np.argmin(d_seen, 1), -1)
    got = np.full(len(q), -1)
    for i, g in enumerate(regions):
        got[shapely.contains_xy(g, q[:, 0], q[:, 1])] = i
    # points within 1e-6 of a region boundary (or of the polygonised range disc) are
    # the definition's ties and the discretisation's, not a disagreement
    edge = shapely.distance(shapely.points(q), shapely.union_all([g.boundary for g in regions]))
    near = edge < 1e-6
    if r is not None:
        near |= (np.abs(d - r) < 0.01).any(1)
    assert np.sum(~near) > 1000
    bad = np.flatnonzero((got != want) & ~near)
    assert len(bad) == 0, (q[bad[:5]], got[bad[:5]], want[bad[:5]])
    # some points really are assigned behind another agent's blind spot
    plain_nearest = np.argmin(d, 1)
    assert np.any((want >= 0) & (want != plain_nearest))


def brute_force_length(env, s, g):
    """Dijkstra over *all* vertices of Q_delta plus s and g, every pair tested naively."""
    pts = np.concatenate([env.edge_a, [s, g]])
    free = env.free.buffer(env.tol)
    n = len(pts)
    i, j = np.triu_indices(n, 1)
    ok = shapely.covers(free, shapely.linestrings(np.stack([pts[i], pts[j]], 1)))
    adj = [[] for _ in range(n)]
    for a, b in zip(i[ok], j[ok]):
        w = float(np.hypot(*(pts[a] - pts[b])))
        adj[a].append((b, w))
        adj[b].append((a, w))
    dist = np.full(n, np.inf)
    dist[n - 2] = 0.0
    heap = [(0.0, n - 2)]
    while heap:
        d, a = heapq.heappop(heap)
        if d > dist[a]:
            continue
        for b, w in adj[a]:
            if d + w < dist[b]:
                dist[b] = d + w
                heapq.heappush(heap, (d + w, b))
    return dist[n - 1]


@pytest.mark.parametrize("name", ["scene_a", "scene_b", "scene_c"])
def test_shortest_path_collision_free_and_optimal(name):
    pb = problem(name)
    env = pb.env
    pts = random_positions(pb, 16, 5, margin=0.0)
    free = env.free.buffer(1e-7 * env.scale)
    bent = 0
    for s, g in zip(pts[0::2], pts[1::2]):
        path = shortest_path(env, s, g)
        assert path is not None
        assert np.array_equal(path[0], s) and np.array_equal(path[-1], g)
        assert free.covers(LineString(path))
        length = float(np.hypot(*np.diff(path, axis=0).T).sum())
        assert length == pytest.approx(brute_force_length(env, s, g), rel=1e-12, abs=1e-12)
        assert length >= np.hypot(*(g - s)) - 1e-12
        bent += len(path) > 2
    assert bent >= 2   # the planner, not only straight lines, was tested


def test_path_around_the_notch_of_scene_a():
    """Under the notch of scene_a from one side to the other: a path over its rounded top."""
    pb = problem("scene_a")
    path = shortest_path(pb.env, [3.0, 0.5], [5.0, 0.5])
    assert len(path) > 3 and path[1:-1, 1].min() > 2.0   # over the notch (top at y = 2)
    assert pb.env.free.buffer(1e-9).covers(LineString(path))


def test_follow_path_speed():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 3.0]])
    # k dt L = 0.1 * 4 = 0.4 < first leg 1
    assert np.allclose(follow_path(path, gain=1.0, dt=0.1), [0.4, 0.0])
    # 0.5 * 4 = 2 > first leg: stop at the waypoint
    assert np.allclose(follow_path(path, gain=1.0, dt=0.5), [1.0, 0.0])
    straight = np.array([[0.0, 0.0], [2.0, 2.0]])
    assert np.allclose(follow_path(straight, gain=2.0, dt=0.1), 0.2 * np.array([2.0, 2.0]))


def test_views_on_the_wire_and_byte_count():
    pb = problem("scene_b_range")
    pos = np.asarray(pb.scenario.agents, float)
    cmds = lu_commands(pb.env, pos, density=pb.density, gain=1.0, dt=0.1,
                       sensing_range=pb.scenario.sensing_range)
    views = [agent_view(pb.env, p, sensing_range=3.0) for p in pos]
    for i, c in enumerate(cmds):
        got = [v for j, v in enumerate(views) if j != i and v.shape.intersects(views[i].shape)]
        assert c.received_views == len(got)
        assert c.received_bytes == sum(len(json.dumps(v.to_json(), separators=(",", ":")))
                                       for v in got)
        back = [AgentView.from_json(json.loads(json.dumps(v.to_json()))) for v in got]
        again = visibility_partition(pb.env, views[i], back)
        assert again.symmetric_difference(c.region).area < 1e-12
    with pytest.raises(ValueError):
        AgentView.from_json({"owner": [0, 1], "polygon": [[0, float("inf")]]})
    with pytest.raises(ValueError, match="lu_command"):
        control(pb.env, pos[0], pos[1:], density=pb.density, gain=1.0, dt=0.1,
                controller="lu")


def test_target_is_projected_into_the_region():
    pb = problem("scene_b")
    pos = random_positions(pb, 5, 9)
    views = [agent_view(pb.env, p) for p in pos]
    for i in range(len(pos)):
        reg = visibility_partition(pb.env, views[i], views[:i] + views[i + 1:])
        c, t = region_target(pb.env, pos[i], reg, density=pb.density)
        assert reg.buffer(1e-9).covers(Point(*t))
        if reg.covers(Point(*c)):
            assert np.array_equal(c, t)
        else:
            assert reg.distance(Point(*c)) == pytest.approx(np.hypot(*(c - t)), rel=1e-9)


@pytest.mark.integration  # a whole run, many steps: not in the fast subset
@pytest.mark.parametrize("name,steps", [("scene_b", 400), ("scene_c", 150)])
def test_lu_run_stays_in_q_delta(name, steps):
    pb = problem(name)
    res = simulate(pb, steps=steps, controller="lu")
    assert res.violations == 0 and res.collisions == 0
    assert res.converged or name == "scene_c"   # scene_c takes ~970 steps
    free = pb.env.free.buffer(1e-9 * pb.env.scale)
    P = np.asarray(res.positions)
    chords = shapely.linestrings(np.stack([P[:-1], P[1:]], 2).reshape(-1, 2, 2))
    assert shapely.covers(free, chords).all()
    assert visibility_graph(pb.env) is visibility_graph(pb.env)   # built once
