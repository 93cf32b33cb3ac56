"""Visibility polygon: against GEOS segment tests, on random polygons with holes (hypothesis),
on boundary points, collinear edges and grazing vertices."""

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, Polygon

from viscover.geometry import OutsideFreeSpaceError, build_environment, visibility_polygon
from viscover.geometry.checks import InputError, check_region
from geometry_strategies import polygon_with_holes

TOL = 1e-7


def _env(boundary, holes=(), delta=0.1, q=8):
    region = check_region(boundary, holes)
    return build_environment(region.exterior.coords, [h.coords for h in region.interiors],
                             delta=delta, arc_segments=q)


def check_visibility(env, p, *, n_samples=300, seed=0):
    """Star-shaped w.r.t. p, inside Q_delta, covers p, and complete (GEOS reference)."""
    v = visibility_polygon(env, p)
    free = env.free
    fat = free.buffer(TOL)
    poly = shapely.make_valid(Polygon(v)) if len(v) >= 3 else Polygon()
    # covers p
    assert poly.distance(Point(p)) <= TOL if not poly.is_empty else True
    # star-shaped: the segment from p to every vertex lies in Q_delta
    for w in v:
        assert fat.covers(LineString([tuple(p), tuple(w)])), (p, w)
    # inside Q_delta
    if not poly.is_empty:
        assert poly.difference(fat).area <= 1e-9
    # complete: every sampled point that GEOS says is visible is in the polygon, and
    # every sampled point in the polygon's interior is visible
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = free.bounds
    qs = rng.uniform([minx, miny], [maxx, maxy], (n_samples, 2))
    inside_free = shapely.contains_xy(free, qs[:, 0], qs[:, 1])
    shrunk = poly.buffer(-1e-6) if not poly.is_empty else poly
    grown = poly.buffer(1e-6) if not poly.is_empty else Point(p).buffer(1e-6)
    for q in qs[inside_free]:
        seg = LineString([tuple(p), tuple(q)])
        strictly_visible = free.buffer(-1e-6).covers(seg) if free.buffer(-1e-6).covers(Point(p)) \
            else None
        vis = free.covers(seg)
        if vis and strictly_visible is not False:
            assert grown.covers(Point(q)), ("missed visible point", p, q)
        if shrunk.covers(Point(q)):
            assert fat.covers(seg), ("point in polygon not visible", p, q)
    return v


ROOM = [(0, 0), (10, 0), (10, 6), (0, 6)]


def test_interior_point_rectangle_obstacle():
    env = _env(ROOM, [[(4, 2), (6, 2), (6, 4), (4, 4)]])
    check_visibility(env, (1.0, 3.0))


def test_collinear_with_edges_and_grazing_vertex():
    # p on the line through the obstacles' bottom edges: the edges are seen edge-on and
    # the ray through their corners grazes them
    env = _env(ROOM, [[(3, 2), (4, 2), (4, 3), (3, 3)], [(6, 2), (7, 2), (7, 3), (6, 3)]],
               delta=0.1, q=1)
    # q=1 keeps the contracted corners sharp-ish; pick p collinear with contracted edges
    a = env.edge_a
    k = int(np.argmin(np.abs(a[:, 1] - 1.9) + np.abs(a[:, 0] - 2.9)))
    y = a[k, 1]
    for x in (0.5, 1.3, 2.2):
        check_visibility(env, (x, y), seed=int(10 * x))
    # grazing: a ray through two obstacle corners at once
    c1 = np.array([4.1, 3.1])
    c2 = np.array([6.0 - 0.1, 2.0 - 0.1])
    p = c1 + 1.5 * (c1 - c2)
    if env.free.covers(Point(*p)):
        check_visibility(env, p)


def test_point_on_edge_and_on_arc_vertex():
    env = _env(ROOM, [[(4, 2), (6, 2), (6, 4), (4, 4)]], delta=0.3, q=4)
    # midpoint of an outer edge
    ext = np.asarray(env.components[0].exterior.coords)
    mid = 0.5 * (ext[0] + ext[1])
    check_visibility(env, mid)
    # every vertex of the hole's arcs (concave vertices of Q_delta), exactly
    hole = np.asarray(env.components[0].interiors[0].coords)[:-1]
    for k in range(0, len(hole), 3):
        check_visibility(env, hole[k], n_samples=150, seed=k)
    # a point in the middle of an arc chord
    check_visibility(env, 0.5 * (hole[1] + hole[2]), n_samples=150)


def test_outside_raises():
    env = _env(ROOM, [[(4, 2), (6, 2), (6, 4), (4, 4)]])
    with pytest.raises(OutsideFreeSpaceError):
        visibility_polygon(env, (5.0, 3.0))
    with pytest.raises(ValueError):
        visibility_polygon(env, (math.nan, 1.0))


def test_range_limited_agrees_inside_disc():
    env = _env(ROOM, [[(4, 2), (6, 2), (6, 4), (4, 4)], [(7, 4.5), (8, 4.5), (8, 5), (7, 5)]])
    p = (2.0, 1.0)
    full = Polygon(visibility_polygon(env, p))
    r = 2.5
    disc = Point(p).buffer(r, quad_segs=128)
    lim = shapely.make_valid(Polygon(visibility_polygon(env, p, max_range=r)))
    assert lim.intersection(disc).symmetric_difference(full.intersection(disc)).area < 1e-9


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(polygon_with_holes(), st.floats(0, 1), st.floats(0, 1), st.sampled_from(
    ["interior", "edge", "vertex"]), st.integers(1, 8))
def test_random_polygons(data, u, w, where, q):
    boundary, holes, delta = data
    try:
        env = _env(boundary, holes, delta=delta, q=q)
    except InputError:
        assume(False)
    assume(env.n_edges > 0)
    if where == "interior":
        minx, miny, maxx, maxy = env.free.bounds
        p = (minx + u * (maxx - minx), miny + w * (maxy - miny))
        assume(env.free.contains(Point(p)))
    else:
        k = int(u * (env.n_edges - 1))
        a, b = env.edge_a[k], env.edge_b[k]
        p = tuple(a) if where == "vertex" else tuple(a + w * (b - a))
    check_visibility(env, np.asarray(p), n_samples=120)


def test_edges_whose_line_passes_through_p():
    """Regression: an edge seen exactly edge-on (its line through p) hit at t ~ 1e-17 by
    fp noise and collapsed whole intervals onto p (found with scanned polygons, whose
    shadow edges are radial)."""
    from viscover.geometry.sensing import environment_of_region

    p = np.array([1.0, 1.0]) * (1 / 3) * 3  # exactly (1, 1)
    for tri in ([(3, 3), (4, 4), (4, 3)], [(0.5 + 2.5 * 0.1, 0.5 + 2.5 * 0.1 + 2), (2, 4), (1, 4)]):
        region = Polygon([(0, 0), (6, 0), (6, 6), (0, 6)], [tri])
        env = environment_of_region(region)
        check_visibility(env, p, n_samples=300)
    # the case that found it, exactly as it happened (float bits matter)
    import json
    from pathlib import Path

    for name in ("radial_edge_case.json", "micro_edge_case.json"):
        case = json.loads((Path(__file__).parent / "data" / name).read_text())
        env = environment_of_region(Polygon(case["exterior"], case["holes"]))
        check_visibility(env, np.array(case["p"]), n_samples=400)
    # radial edges of a scanned star polygon
    from viscover.geometry.sensing import scan_exact

    region = Polygon([(0, 0), (10, 0), (10, 6), (0, 6)], [[(4, 2), (6, 2), (6, 4), (4, 4)]])
    q_env = environment_of_region(region)
    q = np.array([1.2345678901234, 2.9876543210987])
    v, _ = scan_exact(q_env, q)
    star = environment_of_region(Polygon(v))
    out = Polygon(visibility_polygon(star, q))
    assert out.area == pytest.approx(Polygon(v).area, rel=1e-9)


def test_a_point_a_hair_from_a_vertex_sees_no_spike():
    """Regression (hypothesis, 1 in ~1,600 draws): p 1e-7 of the way along an edge of a
    convex pentagon. The half-plane's side towards the near vertex was measured along the
    edge, the event angle of that vertex from p; 1e-9 rad apart, the sliver between them
    let a ray slip past the vertex to the far radius, 30 units outside."""
    boundary = [(2.4270509831248424, 1.7633557568774194), (-0.927050983124842, 2.853169548885461),
                (-3.0, 3.6739403974420594e-16), (-0.9270509831248427, -2.8531695488854605),
                (2.427050983124842, -1.76335575687742)]
    env = _env(boundary, delta=0.125, q=1)
    a, b = env.edge_a[0], env.edge_b[0]
    check_visibility(env, a + 1e-7 * (b - a), n_samples=120)


def _random_room(seed):
    """A random star-shaped room with a triangular hole (and the rng, for more draws)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 10))
    ang = 2 * np.pi * (np.arange(n) + 0.5 + rng.uniform(-0.3, 0.3, n)) / n
    rad = rng.uniform(3, 6, n)
    boundary = list(zip(rad * np.cos(ang), rad * np.sin(ang)))
    hole = [(0.5 + 0.6 * math.cos(t), 0.3 + 0.6 * math.sin(t)) for t in (0.3, 2.4, 4.4)]
    env = _env(boundary, [hole], delta=float(rng.uniform(0.05, 0.3)), q=int(rng.integers(1, 5)))
    return rng, env


@pytest.mark.parametrize("seed", range(6))
def test_points_near_vertices_on_random_polygons(seed):
    """p on an edge within 1e-12..1e-5 of either end, on random polygons with holes: the
    regime where the wedge's sides and the next edges' event angles nearly coincide."""
    rng, env = _random_room(seed)
    for k in rng.choice(env.n_edges, size=min(6, env.n_edges), replace=False):
        a, b = env.edge_a[k], env.edge_b[k]
        for w in (1e-12, 1e-9, 1e-7, 1e-5, 1 - 1e-9, 1 - 1e-7):
            check_visibility(env, a + w * (b - a), n_samples=40, seed=int(k))


@pytest.mark.parametrize("seed", [3, 5, 18, 27])
def test_range_limited_points_near_vertices_see_only_free_space(seed):
    """With a sensing range, a ray that meets no edge ends at 2r, so a ray slipping past
    a vertex showed as a spike of the clipped polygon outside Q_delta (806 of 11,900
    probes near vertices before the fix, none after). 1e-6: at nearly flat vertices an
    exact intersection with the next edge's line can sit ~1.6e-7 beyond the vertex."""
    rng, env = _random_room(seed)
    fat = env.free.buffer(1e-6)
    for k in range(env.n_edges):
        a, b = env.edge_a[k], env.edge_b[k]
        for w in (0.0, 1e-9, 1e-7, 1e-5, 1 - 1e-7):
            p = a + w * (b - a)
            for r in (1.0, 3.0):
                v = visibility_polygon(env, p, max_range=r)
                seen = shapely.make_valid(Polygon(v)).intersection(Point(p).buffer(r, quad_segs=64))
                for q in shapely.get_coordinates(seen):
                    assert fat.covers(LineString([tuple(p), tuple(q)])), (k, w, r, p, q)
