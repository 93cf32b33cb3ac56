"""Local cells (culled edges, convex fast path, Gaussian tail bound) against references
that do not share their code: the cells recorded before the rewrite (commit cbc786d),
the brute-force sweep over every edge, GEOS (Voronoi polygons, intersections, distances)
and closed-form Gaussian integrals."""

import contextlib
import math
import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import MultiPoint, Point, box

from geometry_strategies import polygon_with_holes
from test_cells import _rect_gauss
from viscover.control.problem import parse_scenario
from viscover.geometry import Density, build_environment, compute_cell, region_moments
from viscover.geometry.checks import InputError, check_region
from viscover.geometry import local
from viscover.geometry.local import convex_ring, local_walls, voronoi_polygon
from viscover.tools.scenegen import swarm_scenario

RECORDED = json.loads((Path(__file__).parent / "data" / "cells_before.json").read_text())


def _agree(cell, ref, scale, *, rel=1e-9):
    """Area, mass, polar moment (relative), centroid (relative to the scene), neighbours.

    Area and polar moment are relative down to a cell of 1e-12 scene^2, and so is the
    mass (at the cell's own mean density): below that a cell is a sliver whose corners
    are intersections of nearly parallel lines, and the two constructions' corners
    differ by some 40 ulps of the coordinates (a cell of 2e-11 at a vertex: 1.6e-9 of
    its mass), which no order of operations avoids."""
    assert cell.area == pytest.approx(ref["area"], rel=rel, abs=1e-12 * scale ** 2)
    density = ref["mass"] / ref["area"] if ref["area"] > 0 else 0.0
    assert cell.mass == pytest.approx(ref["mass"], rel=rel, abs=1e-12 * scale ** 2 * density + 1e-300)
    assert cell.polar_moment == pytest.approx(ref["polar"], rel=rel, abs=1e-12 * scale ** 4)
    assert np.hypot(*(cell.centroid - np.asarray(ref["centroid"]))) <= rel * scale
    assert list(cell.neighbor_index) == list(ref["neighbors"])


@pytest.mark.parametrize("case", RECORDED["cases"], ids=[c["label"] for c in RECORDED["cases"]])
@pytest.mark.parametrize("cull", [True, False])
def test_cells_equal_those_recorded_before_the_rewrite(case, cull):
    """Every shipped scene (as given, after 15 steps, 24 random agents, with r = 2), swarms
    of 64 and 128 agents, CoverageControl's 32-Gaussian world: 866 cells of commit cbc786d."""
    pb = parse_scenario(case["scenario"])
    agents = np.asarray(case["agents"], float)
    for i, ref in enumerate(case["cells"]):
        cell = compute_cell(pb.env, agents[i], np.delete(agents, i, 0), density=pb.density,
                            sensing_range=case["sensing_range"], cull=cull)
        _agree(cell, ref, pb.env.scale)


# -- random rooms with holes and random swarms ------------------------------------------

@st.composite
def rooms(draw):
    boundary, holes, delta = draw(polygon_with_holes(max_vertices=10, max_holes=5))
    try:
        region = check_region(boundary, holes)
    except InputError:
        assume(False)
    env = build_environment(region.exterior.coords, [h.coords for h in region.interiors],
                            delta=delta, arc_segments=draw(st.integers(1, 6)))
    assume(env.n_edges > 0)
    return env


def _swarm(env, n, seed, on_boundary):
    """n distinct agents in Q_delta; ``on_boundary`` of them on its edges or vertices."""
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = env.free.bounds
    pts = []
    for _ in range(on_boundary):
        k = int(rng.integers(env.n_edges))
        w = float(rng.choice([0.0, rng.uniform(), 1e-7]))
        pts.append(env.edge_a[k] + w * (env.edge_b[k] - env.edge_a[k]))
    tries = 0
    while len(pts) < n and tries < 5000:
        tries += 1
        q = rng.uniform([minx, miny], [maxx, maxy])
        if shapely.contains_xy(env.free, q[0], q[1]):
            pts.append(q)
    pts = np.asarray(pts)
    keep = [i for i in range(len(pts)) if all(np.hypot(*(pts[i] - pts[j])) > 1e-6 for j in range(i))]
    return pts[keep]


def _mixture(seed, k, scale=4.0):
    rng = np.random.default_rng(seed)
    return Density.gaussian_mixture(float(rng.uniform(0, 0.5)), [
        (tuple(rng.uniform(-scale, scale, 2)), tuple(rng.uniform(0.3, 4.0, 2)),
         float(rng.uniform(0.1, 2.0))) for _ in range(k)])


def _geos_voronoi(agents, i, env):
    """Agent i's Voronoi cell from GEOS (the reference for the polygon culled against)."""
    big = box(*env.free.bounds).buffer(10 * env.scale)
    cells = shapely.voronoi_polygons(MultiPoint([tuple(q) for q in agents]), extend_to=big)
    return next(c for c in cells.geoms if c.covers(Point(*agents[i])))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rooms(), st.integers(1, 14), st.integers(0, 3), st.integers(0, 2**31),
       st.sampled_from([None, 0.8, 2.5]), st.sampled_from([0, 1, 6]), st.booleans())
def test_culled_cells_equal_brute_force_and_keep_every_edge_that_matters(
        env, n, on_boundary, seed, r, n_gauss, ranged):
    agents = _swarm(env, n, seed, on_boundary)
    assume(len(agents) >= 1)
    density = _mixture(seed, n_gauss) if n_gauss else Density.uniform()
    segs = shapely.linestrings(np.stack([env.edge_a, env.edge_b], axis=1))
    for i, p in enumerate(agents):
        others = np.delete(agents, i, 0)
        with _ranged_cells(ranged):
            cell = compute_cell(env, p, others, density=density, sensing_range=r)
        brute = compute_cell(env, p, others, density=density, sensing_range=r, cull=False)
        _agree(cell, {"area": brute.area, "mass": brute.mass, "polar": brute.polar_moment,
                      "centroid": brute.centroid, "neighbors": brute.neighbor_index}, env.scale)
        # every edge meeting the GEOS Voronoi cell (∩ the disc) was kept
        region = _geos_voronoi(agents, i, env) if len(others) else box(*env.free.bounds)
        if r is not None:
            region = region.intersection(Point(*p).buffer(r, quad_segs=64))
        matters = np.flatnonzero(shapely.distance(segs, region) <= 1e-12 * env.scale)
        vor, _, halfplanes = voronoi_polygon(p, others - p, env.free.bounds)
        kept = set(local_walls(env, p, vor, halfplanes, r).idx.tolist())
        missing = set(matters.tolist()) - kept
        assert not missing, (i, sorted(missing))


def _near_boundary(env, rng, kind, exponent):
    """A point 10**exponent (relative to the scene) from the boundary of Q_delta: off a
    vertex in a random direction, along an edge from its start, or off an edge's
    interior on either side (on an arc too: arcs are runs of short edges); None when it
    falls outside Q_delta by more than tol/2."""
    k = int(rng.integers(env.n_edges))
    a, b = env.edge_a[k], env.edge_b[k]
    off = 10.0 ** exponent * env.scale
    if kind == "vertex":
        ang = rng.uniform(0, 2 * np.pi)
        q = a + off * np.array([np.cos(ang), np.sin(ang)])
    elif kind == "at vertex":
        q = a.copy()
    elif kind == "along edge":
        q = a + min(off / np.hypot(*(b - a)), 0.5) * (b - a)
    else:
        n = np.array([-(b - a)[1], (b - a)[0]]) / np.hypot(*(b - a))
        q = a + rng.uniform() * (b - a) + rng.choice([-1.0, 0.0, 1.0]) * off * n
    return q if env.distance_to_free(q[None])[0] <= 0.5 * env.tol else None


@contextlib.contextmanager
def _ranged_cells(allowed: bool):
    """With ``allowed`` False, cells with a range always take the local sweep (not the
    visibility polygon within range, which the brute force also builds)."""
    saved = local._RANGED_CLIPS
    local._RANGED_CLIPS = saved if allowed else -1
    try:
        yield
    finally:
        local._RANGED_CLIPS = saved


def _outside(env, cell) -> float:
    xy = shapely.get_coordinates(cell.outline())
    return float(shapely.distance(shapely.points(xy), env.free).max(initial=0.0))


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rooms(), st.integers(0, 10), st.integers(0, 2**31), st.sampled_from([None, 0.8, 2.5]),
       st.sampled_from([0, 1, 6]),
       st.lists(st.tuples(st.sampled_from(["vertex", "at vertex", "along edge", "edge"]),
                          st.floats(-11.0, -6.0)), min_size=1, max_size=4), st.booleans())
@pytest.mark.integration  # a whole run, many steps: not in the fast subset
def test_agents_a_hair_from_the_boundary_agree_with_brute_force(env, n, seed, r, n_gauss, near,
                                                                 ranged):
    """Agents 1e-11 to 1e-6 (of the scene) from vertices, along and off edges and arcs,
    among random ones: culled and brute-force cells agree to 1e-9 (area, mass, polar
    moment, centroid, neighbours), and both stay inside Q_delta (GEOS; up to p's own
    distance from it, and tol)."""
    rng = np.random.default_rng(seed)
    hair = [q for q in (_near_boundary(env, rng, kind, e) for kind, e in near) if q is not None]
    assume(hair)
    agents = _swarm(env, n, seed, 0)
    agents = np.concatenate([np.asarray(hair), agents]) if len(agents) else np.asarray(hair)
    keep = [i for i in range(len(agents))
            if all(np.hypot(*(agents[i] - agents[j])) > 1e-6 for j in range(i))]
    agents = agents[keep]
    density = _mixture(seed, n_gauss) if n_gauss else Density.uniform()
    for i in range(min(len(hair), len(agents))):
        p, others = agents[i], np.delete(agents, i, 0)
        with _ranged_cells(ranged):
            cell = compute_cell(env, p, others, density=density, sensing_range=r)
        brute = compute_cell(env, p, others, density=density, sensing_range=r, cull=False)
        _agree(cell, {"area": brute.area, "mass": brute.mass, "polar": brute.polar_moment,
                      "centroid": brute.centroid, "neighbors": brute.neighbor_index}, env.scale)
        # p itself may lie up to tol/2 outside, and is a vertex of its cell; p within tol
        # of a reflex vertex is taken to be at it, and the wedge's sides through p (not
        # through the vertex) may run up to tol outside (the code before did the same)
        reach = float(env.distance_to_free(p[None])[0]) + env.tol
        assert _outside(env, cell) < reach and _outside(env, brute) < reach


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rooms(), st.integers(2, 14), st.integers(0, 2**31), st.sampled_from([None, 1.5]))
def test_the_convex_fast_path_is_geos_voronoi_cell_intersect_free_space(env, n, seed, r):
    """Where the fast path applies, the cell is the piece of (V ∩ Q_delta ∩ disc) that
    holds p, by GEOS (the theorem in convex_ring's docstring, checked independently)."""
    agents = _swarm(env, n, seed, 0)
    assume(len(agents) >= 2)
    taken = 0
    for i, p in enumerate(agents):
        others = np.delete(agents, i, 0)
        vor, labels, halfplanes = voronoi_polygon(p, others - p, env.free.bounds)
        walls = local_walls(env, p, vor, halfplanes, r)
        if convex_ring(env, vor, labels, walls)[0] is None:
            continue
        taken += 1
        ref = _geos_voronoi(agents, i, env).intersection(env.free)
        if r is not None:
            ref = ref.intersection(Point(*p).buffer(r, quad_segs=256))
        piece = min(getattr(ref, "geoms", [ref]), key=lambda g: g.distance(Point(*p)))
        cell = compute_cell(env, p, others, sensing_range=r)
        tol = 2e-5 * cell.area if r is not None else 1e-9 * env.scale ** 2  # disc: 256/quarter
        assert abs(cell.area - piece.area) <= tol, (i, cell.area, piece.area)
    # the fast path is common: an interior agent away from obstacles takes it
    assume(taken > 0)


@pytest.mark.parametrize("n,layout,r", [(256, "square", None), (256, "strip", None),
                                        (512, "strip", 1.5), (300, "square", 2.0)])
def test_large_maps_use_the_index_and_agree_with_brute_force(n, layout, r):
    pb = parse_scenario(swarm_scenario(n, layout=layout, seed=3))
    env = pb.env
    assert env.n_edges > 128  # the STRtree path
    agents = np.asarray(pb.scenario.agents, float)
    segs = shapely.linestrings(np.stack([env.edge_a, env.edge_b], axis=1))
    rng = np.random.default_rng(n)
    for i in rng.choice(n, 12, replace=False):
        p, others = agents[i], np.delete(agents, i, 0)
        cell = compute_cell(env, p, others, sensing_range=r)
        brute = compute_cell(env, p, others, sensing_range=r, cull=False)
        _agree(cell, {"area": brute.area, "mass": brute.mass, "polar": brute.polar_moment,
                      "centroid": brute.centroid, "neighbors": brute.neighbor_index}, env.scale)
        vor, _, halfplanes = voronoi_polygon(p, others - p, env.free.bounds)
        walls = local_walls(env, p, vor, halfplanes, r)
        region = _geos_voronoi(agents, i, env)
        if r is not None:
            region = region.intersection(Point(*p).buffer(r, quad_segs=64))
        matters = set(np.flatnonzero(shapely.distance(segs, region) <= 1e-12 * env.scale).tolist())
        assert matters <= set(walls.idx.tolist())
        assert len(walls.idx) < 0.1 * env.n_edges  # and the rest was culled


def test_edges_in_box_finds_every_edge_geos_finds():
    env = parse_scenario(swarm_scenario(512, layout="square", seed=1)).env
    segs = shapely.linestrings(np.stack([env.edge_a, env.edge_b], axis=1))
    rng = np.random.default_rng(0)
    minx, miny, maxx, maxy = env.free.bounds
    for _ in range(50):
        x0, y0 = rng.uniform([minx, miny], [maxx, maxy])
        w, h = rng.uniform(0.01, 8, 2)
        ref = np.flatnonzero(shapely.intersects(segs, box(x0, y0, x0 + w, y0 + h)))
        assert set(ref.tolist()) <= set(env.edges_in_box(x0, y0, x0 + w, y0 + h).tolist())


def test_the_box_filter_and_the_strtree_find_the_same_edges(monkeypatch):
    import viscover.geometry.environment as environment

    env = parse_scenario(swarm_scenario(256, layout="square", seed=2)).env
    assert environment.INDEX_MIN_EDGES < env.n_edges <= environment.TREE_MIN_EDGES
    rng = np.random.default_rng(3)
    minx, miny, maxx, maxy = env.free.bounds
    boxes = [(x0, y0, x0 + w, y0 + h) for (x0, y0), (w, h) in
             zip(rng.uniform([minx, miny], [maxx, maxy], (60, 2)), rng.uniform(0.0, 6.0, (60, 2)))]
    # boxes that touch an edge's box at exactly a vertex are found by both, and boxes
    # given from their other corners
    boxes += [(float(x), float(y), float(x) + 1.0, float(y) + 1.0) for x, y in env.edge_a[:20]]
    boxes += [(x1, y1, x0, y0) for x0, y0, x1, y1 in boxes[:10]] + \
        [(x0, y1, x1, y0) for x0, y0, x1, y1 in boxes[10:20]]
    by_filter = [env.edges_in_box(*b).tolist() for b in boxes]
    assert "tree" not in env._cache
    monkeypatch.setattr(environment, "TREE_MIN_EDGES", 0)
    assert [env.edges_in_box(*b).tolist() for b in boxes] == by_filter
    assert "tree" in env._cache
    assert sum(map(len, by_filter)) > 0


def test_small_maps_build_no_index():
    env = build_environment([(0, 0), (4, 0), (4, 4), (0, 4)], [[(1, 1), (2, 1), (2, 2)]], delta=0.1)
    assert env.n_edges <= 128
    compute_cell(env, (3.0, 3.0), [(0.5, 3.5)])
    assert "tree" not in env._cache
    assert list(env.edges_in_box(0, 0, 0.1, 0.1)) == list(range(env.n_edges))


@pytest.mark.parametrize("name", ["scene_b", "office", "forest"])
def test_reflex_flags_agree_with_geos(name):
    """A vertex is convex iff a short chord across its corner stays in Q_delta (GEOS)."""
    from conftest import scenario_dict

    env = parse_scenario(scenario_dict(name)).env
    a, b, prev = env.edge_a, env.edge_b, env.edge_prev
    for k in range(env.n_edges):
        v = a[k]
        u_in = a[prev[k]] - v
        u_out = b[k] - v
        h = 1e-3 * min(np.hypot(*u_in), np.hypot(*u_out))
        chord_mid = v + 0.5 * (h * u_in / np.hypot(*u_in) + h * u_out / np.hypot(*u_out))
        cross = u_out[0] * u_in[1] - u_out[1] * u_in[0]
        if abs(cross) < 1e-6 * np.hypot(*u_in) * np.hypot(*u_out):
            continue  # nearly flat: either answer is safe (flagged reflex is conservative)
        convex = bool(shapely.contains_xy(env.free, *chord_mid))
        assert env.edge_reflex[k] == (not convex), k


# -- the Gaussian tail bound ------------------------------------------------------------

@pytest.mark.parametrize("seed", range(4))
def test_skipped_components_stay_below_the_bound_on_rectangles(seed):
    """40 components over a 100 x 100 world, a 12 x 9 rectangle: region_moments (which
    skips most) against the sum of the closed forms of all 40."""
    rng = np.random.default_rng(seed)
    comps = [(tuple(rng.uniform(0, 100, 2)), tuple(rng.uniform(4, 25, 2)), float(rng.uniform(1, 10)))
             for _ in range(40)]
    dens = Density.gaussian_mixture(0.0, comps)
    x0, y0 = rng.uniform(0, 88, 2)
    x1, y1 = x0 + 12, y0 + 9
    o = np.array([x0 + 3.0, y0 + 4.0])
    ring = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) - o
    mom = region_moments(dens, o, ring, np.roll(ring, -1, axis=0))
    mass, first, second = 0.0, np.zeros(2), 0.0
    for m, v, h in comps:
        cm, cf, cs = _rect_gauss(x0, x1, y0, y1, m, v, h)
        mass, first, second = mass + cm, first + cf, second + cs
    assert mom.mass == pytest.approx(mass, rel=1e-9)
    assert mom.centroid(o) == pytest.approx(first / mass, rel=1e-9)
    ref_polar = second - 2 * o @ first + (o @ o) * mass
    assert mom.polar == pytest.approx(ref_polar, rel=1e-9)


def test_a_cell_far_in_every_tail_keeps_its_mass():
    """Every component is 9 to 16 sigma away: nothing may be skipped for being small,
    since the bound is relative to the cell's own mass (base 0)."""
    comps = [((100.0 + 10 * k, 5.0), (100.0, 100.0), 1.0) for k in range(8)]
    dens = Density.gaussian_mixture(0.0, comps)
    ring = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    mom = region_moments(dens, np.zeros(2), ring, np.roll(ring, -1, axis=0))
    ref = sum(_rect_gauss(0, 10, 0, 10, m, v, h)[0] for m, v, h in comps)
    assert ref > 0 and mom.mass == pytest.approx(ref, rel=1e-9)


@pytest.mark.parametrize("r", [None, 150.0])
def test_coveragecontrol_world_cells_against_the_per_component_sum(r):
    """The 32-Gaussian world: the skipping, shared-node integration against one call per
    component (each a single-component mixture: no skipping, its own nodes)."""
    case = next(c for c in RECORDED["cases"] if c["label"] == "cc world 32")
    pb = parse_scenario(case["scenario"])
    d = pb.density
    singles = [Density.gaussian_mixture(0.0, [(m, v, h)]) for m, v, h in
               zip(d.means, d.variances, d.peaks)]
    agents = np.asarray(case["agents"], float)
    for i in range(0, len(agents), 4):
        cell = compute_cell(pb.env, agents[i], np.delete(agents, i, 0), density=d, sensing_range=r)
        ref = [region_moments(s, cell.position, cell.seg_a, cell.seg_b, radius=r or 0.0,
                              arc_theta1=cell.arc_theta1, arc_theta2=cell.arc_theta2) for s in singles]
        mass = sum(m.mass for m in ref)
        first = sum(m.first for m in ref)
        assert cell.mass == pytest.approx(mass, rel=1e-12)
        assert cell.polar_moment == pytest.approx(sum(m.polar for m in ref), rel=1e-12)
        assert np.hypot(*(cell.centroid - (cell.position + first / mass))) <= 1e-12 * cell.rho


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("r", [None, 1.0])
def test_convex_rooms_are_clipped_directly(seed, r):
    """A convex Q_delta (convex hull of random points): the cells equal GEOS's V ∩ Q_delta
    (∩ disc) and the brute-force sweep, and a point outside is refused as before."""
    from viscover.geometry import OutsideFreeSpaceError

    rng = np.random.default_rng(seed)
    hull = MultiPoint(rng.uniform(-5, 5, (12, 2))).convex_hull
    env = build_environment(list(hull.exterior.coords)[:-1], delta=0.1, arc_segments=2)
    assert env.convex_walls is not None
    agents = _swarm(env, 9, seed, 2)
    for i, p in enumerate(agents):
        others = np.delete(agents, i, 0)
        cell = compute_cell(env, p, others, sensing_range=r)
        brute = compute_cell(env, p, others, sensing_range=r, cull=False)
        _agree(cell, {"area": brute.area, "mass": brute.mass, "polar": brute.polar_moment,
                      "centroid": brute.centroid, "neighbors": brute.neighbor_index}, env.scale)
        ref = _geos_voronoi(agents, i, env).intersection(env.free)
        if r is not None:
            ref = ref.intersection(Point(*p).buffer(r, quad_segs=256))
        assert cell.area == pytest.approx(ref.area, rel=2e-5 if r else 1e-9)
    ext = np.asarray(env.free.exterior.coords)[:-1]
    centre = ext.mean(0)
    out = ext[0] + 1e-3 * (ext[0] - centre) / np.hypot(*(ext[0] - centre))
    with pytest.raises(OutsideFreeSpaceError):
        compute_cell(env, out, [])
    with pytest.raises(OutsideFreeSpaceError):
        compute_cell(env, out, [], cull=False)


@pytest.mark.parametrize("beyond", [0.5, 1.5, 5.0, 15.0])
def test_a_point_just_past_a_sharp_corner_of_a_convex_room_is_refused_like_the_brute_force(
        beyond):
    """Past the apex of a 5.7-degree corner a point can be within tol of both walls'
    lines and still tol / sin(2.9 deg) outside: both constructions decide alike (a cell
    within tol of Q_delta, OutsideFreeSpaceError beyond)."""
    from viscover.geometry import OutsideFreeSpaceError

    env = build_environment([(0, 0), (10, 0), (10, 1)], delta=0.01, arc_segments=2)
    assert env.convex_walls is not None
    ring = np.asarray(env.free.exterior.coords)[:-1]
    # the sharpest vertex and its inner bisector
    prev, nxt = np.roll(ring, 1, 0) - ring, np.roll(ring, -1, 0) - ring
    u = prev / np.hypot(*prev.T)[:, None]
    w = nxt / np.hypot(*nxt.T)[:, None]
    k = int(np.argmax((u * w).sum(1)))
    inward = (u[k] + w[k]) / np.hypot(*(u[k] + w[k]))
    p = ring[k] - beyond * env.tol * inward
    outside = float(env.distance_to_free(p[None])[0])
    assert outside == pytest.approx(beyond * env.tol, rel=1e-3)
    results = []
    for cull in (True, False):
        try:
            results.append(compute_cell(env, p, [[8.0, 0.3]], cull=cull).area)
        except OutsideFreeSpaceError:
            results.append("outside")
    assert results[0] == pytest.approx(results[1], abs=1e-9) if "outside" not in results \
        else results == ["outside", "outside"], results
    assert (results[0] == "outside") == (outside > env.tol)


# -- Liang-Barsky against GEOS -----------------------------------------------------------

def _halfplane_polygon(rng):
    """A convex polygon as half-planes n . x <= c around the origin (3-7 of them)."""
    k = int(rng.integers(3, 8))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    nrm = np.stack([np.cos(ang), np.sin(ang)], 1) * rng.uniform(0.5, 2.0, (k, 1))
    off = rng.uniform(0.5, 2.0, k)
    return nrm, off


@pytest.mark.parametrize("seed", range(6))
def test_liang_barsky_agrees_with_geos(seed):
    """The segment parameters inside a convex polygon, against shapely's intersection of
    the segment with the polygon (built by clipping a big box by the half-planes), for
    random segments and for segments exactly parallel to a side, inside and outside it."""
    rng = np.random.default_rng(seed)
    nrm, off = _halfplane_polygon(rng)
    poly = box(-50, -50, 50, 50)
    for (nx, ny), c in zip(nrm, off):  # {x : n . x <= c} as a big polygon
        t = np.array([-ny, nx]) / math.hypot(nx, ny)
        foot = np.array([nx, ny]) * c / (nx * nx + ny * ny)
        back = -np.array([nx, ny]) / math.hypot(nx, ny) * 100
        poly = poly.intersection(shapely.Polygon([foot - 100 * t, foot + 100 * t,
                                                  foot + 100 * t + back, foot - 100 * t + back]))
    a = rng.uniform(-3, 3, (300, 2))
    d = rng.uniform(-3, 3, (300, 2))
    # segments along a side's direction, shifted in or out of it: den is 0 (or -0.0)
    j = rng.integers(len(nrm), size=60)
    side = np.stack([-nrm[j, 1], nrm[j, 0]], 1)
    d[:60] = side * rng.choice([-1.0, 1.0], (60, 1))
    a[:60] = nrm[j] * (off[j] / (nrm[j] ** 2).sum(1) * rng.choice([0.5, 1.3], 60))[:, None]
    gap = off[:, None] - nrm @ a.T
    den = nrm @ d.T
    den[np.abs(den) < 1e-12] = rng.choice([0.0, -0.0], int((np.abs(den) < 1e-12).sum()))
    t_in, t_out = local._liang_barsky(gap, den)
    for k in range(len(a)):
        seg = shapely.LineString([a[k], a[k] + d[k]])
        part = seg.intersection(poly)
        length = math.hypot(*d[k])
        if part.length < 1e-9 * length:
            if part.is_empty or part.length == 0:
                assert t_in[k] >= t_out[k] - 1e-12, k
            continue
        assert t_out[k] - t_in[k] == pytest.approx(part.length / length, abs=1e-9), k
        lo = np.asarray(part.coords)[np.argmin([np.dot(np.asarray(q) - a[k], d[k]) for q in part.coords])]
        assert np.hypot(*(a[k] + t_in[k] * d[k] - lo)) <= 1e-9 * max(1.0, length), k


def test_liang_barsky_keeps_a_parallel_segment_inside_whatever_the_sign_of_zero():
    """den = -0.0 (n = (0, -2) against a leftward horizontal edge, written out: 0 * -3 +
    -2 * 0) with the segment inside that half-plane keeps it whole; outside, it is
    dropped. (gap / -0.0 is -inf for gap > 0: taken as is, it would drop the segment.)"""
    den = np.array([[0.0 * -3.0 + -2.0 * 0.0]])
    assert den[0, 0] == 0 and math.copysign(1.0, den[0, 0]) == -1.0  # the case itself
    for gap, inside in ((np.array([[1.0]]), True), (np.array([[-1.0]]), False),
                        (np.array([[0.0]]), True)):
        t_in, t_out = local._liang_barsky(gap, den.copy())
        if inside:
            assert (t_in[0], t_out[0]) == (0.0, 1.0)
        else:
            assert t_in[0] > t_out[0]
