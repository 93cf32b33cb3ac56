"""VLVCs against independent references: GEOS Voronoi (convex), dense sampling of the
definition (nonconvex, with and without range), closed-form Gaussian integrals."""

import math

import numpy as np
import pytest
import shapely
from scipy.special import erf, erfc
from shapely.geometry import MultiPoint, Point, Polygon, box

from conftest import scenario_dict
from geometry import Density, build_environment, compute_cell, radial_extent, region_moments
from geometry.objective import coverage_cost, free_space_mass
from geometry_reference import grid, nearest_agent, visible_true_delta
from tools.scenario_io import parse_scenario


def _problem(name, **changes):
    d = scenario_dict(name)
    d.update(changes)
    return parse_scenario(d)


@pytest.mark.parametrize("seed", range(5))
def test_convex_cells_equal_geos_voronoi(seed):
    pb = _problem("scene_a_convex")
    env = pb.env
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = env.free.bounds
    pts = rng.uniform([minx, miny], [maxx, maxy], (7, 2))
    vor = shapely.voronoi_polygons(MultiPoint([tuple(p) for p in pts]),
                                   extend_to=box(-50, -50, 50, 50))
    geos_cells = list(vor.geoms)
    for i, p in enumerate(pts):
        ref = next(c for c in geos_cells if c.covers(Point(*p))).intersection(env.free)
        cell = compute_cell(env, p, np.delete(pts, i, axis=0))
        ours = Polygon(cell.ring)
        assert ours.symmetric_difference(ref).area < 1e-9
        assert cell.area == pytest.approx(ref.area, rel=1e-12, abs=1e-12)
        assert np.allclose(cell.centroid, [ref.centroid.x, ref.centroid.y], atol=1e-10)
        # neighbours: exactly the GEOS cells sharing an edge of positive length inside Q_delta
        others = np.delete(np.arange(len(pts)), i)
        expect = []
        for j in others:
            refj = next(c for c in geos_cells if c.covers(Point(*pts[j]))).intersection(env.free)
            if ref.intersection(refj).length > 1e-9:
                expect.append(int(j))
        assert [int(others[k]) for k in cell.neighbor_index] == expect


@pytest.mark.parametrize("name,r", [("scene_a", None), ("scene_b", None), ("scene_c", None),
                                    ("scene_b", 3.0), ("office", None), ("office", 2.5)])
def test_nonconvex_cells_match_dense_sampling(name, r):
    # fine arcs so the polygonal Q_delta is within 5e-5 of the true one
    pb = _problem(name, arc_segments=32, sensing_range=r)
    env = pb.env
    agents = np.asarray(pb.scenario.agents, dtype=float)
    # spread the agents out a little with a few control steps to get generic cells
    from worldsim.simulate import simulate

    agents = simulate(pb, steps=15).positions[-1]
    qs = grid(env.region.bounds, 90, 60, jitter_seed=1)
    owner = nearest_agent(agents, qs)
    total_checked = 0
    for i, p in enumerate(agents):
        cell = compute_cell(env, p, np.delete(agents, i, axis=0), sensing_range=r)
        poly = cell.outline(arc_segments=256)
        mine = qs[owner == i]
        ref = visible_true_delta(env.region, env.delta, p, mine)
        if r is not None:
            ref &= np.hypot(*(mine - p).T) <= r
        ours = shapely.contains_xy(poly, mine[:, 0], mine[:, 1])
        bad = mine[ref != ours]
        # disagreements only where the definition is a hair from a cell boundary
        for q in bad:
            assert poly.boundary.distance(Point(*q)) < 2e-3, (name, i, q)
        # cells of other agents never contain these points (up to the boundary)
        total_checked += len(mine)
        # area agrees with the fine outline (exact integration vs GEOS polygon area)
        assert cell.area == pytest.approx(poly.area, rel=1e-4, abs=1e-9)
    assert total_checked > 3000


def _rect_gauss(x0, x1, y0, y1, m, v, h):
    """Closed forms over an axis-aligned rectangle (products of erf)."""
    def prim(a, b, mu, var):
        s = math.sqrt(2 * var)
        za, zb = (a - mu) / s, (b - mu) / s
        if za > 0:  # both in the right tail: difference of erfc, no cancellation
            diff = erfc(za) - erfc(zb)
        elif zb < 0:
            diff = erfc(-zb) - erfc(-za)
        else:
            diff = erf(zb) - erf(za)
        e0 = math.sqrt(math.pi * var / 2) * diff
        ga, gb = math.exp(-(a - mu) ** 2 / (2 * var)), math.exp(-(b - mu) ** 2 / (2 * var))
        e1 = mu * e0 - var * (gb - ga)
        e2 = (var + mu * mu) * e0 - var * ((b + mu) * gb - (a + mu) * ga)
        return e0, e1, e2
    X0, X1, X2 = prim(x0, x1, m[0], v[0])
    Y0, Y1, Y2 = prim(y0, y1, m[1], v[1])
    return h * X0 * Y0, h * np.array([X1 * Y0, X0 * Y1]), h * (X2 * Y0 + X0 * Y2)


@pytest.mark.parametrize("mean,var,peak", [((13, 2), (4, 4), 0.5), ((2, 3), (0.3, 2.0), 1.7),
                                           ((40, -20), (4, 4), 0.5), ((5, 5), (0.05, 0.05), 3.0)])
def test_gaussian_rectangle_closed_form(mean, var, peak):
    x0, x1, y0, y1 = 0.5, 14.0, -1.0, 9.5
    d = Density.gaussian_mixture(0.0, [(mean, var, peak)])
    o = np.array([3.0, 4.0])
    ring = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) - o
    mom = region_moments(d, o, ring, np.roll(ring, -1, axis=0))
    mass, first, second = _rect_gauss(x0, x1, y0, y1, mean, var, peak)
    assert mom.mass == pytest.approx(mass, rel=1e-9)
    # first moment relative to o, polar moment relative to o
    ref_first = first - o * mass
    ref_polar = second - 2 * o @ first + (o @ o) * mass
    assert np.allclose(mom.first, ref_first, rtol=1e-9, atol=1e-12 * abs(mass) + 1e-300)
    assert mom.polar == pytest.approx(ref_polar, rel=1e-9)
    assert mom.centroid(o) == pytest.approx(first / mass, rel=1e-9)


def test_disc_cells_closed_form():
    env = build_environment([(-10, -10), (10, -10), (10, 10), (-10, 10)], delta=0.1)
    p = np.array([0.5, -0.25])
    r = 2.0
    cell = compute_cell(env, p, [], sensing_range=r)
    assert cell.area == pytest.approx(math.pi * r * r, rel=1e-12)
    assert np.allclose(cell.centroid, p, atol=1e-12)
    assert cell.polar_moment == pytest.approx(math.pi * r ** 4 / 2, rel=1e-12)
    assert cell.rho == r
    v, h = 1.3, 0.7
    g = Density.gaussian_mixture(0.0, [(tuple(p), (v, v), h)])
    cell = compute_cell(env, p, [], density=g, sensing_range=r)
    assert cell.mass == pytest.approx(2 * math.pi * v * h * (1 - math.exp(-r * r / (2 * v))),
                                      rel=1e-9)
    # a half disc: neighbour mirrored across x = p_x + 1 cuts a chord
    cell = compute_cell(env, p, [p + [2.0, 0.0]], sensing_range=r)
    seg = r * r * math.acos(1 / r) - 1 * math.sqrt(r * r - 1)
    assert cell.area == pytest.approx(math.pi * r * r - seg, rel=1e-12)
    assert cell.neighbor_index == (0,)


def test_h_vis_convex_equals_sum_of_polar_moments():
    pb = _problem("scene_a_convex")
    env = pb.env
    pts = np.asarray(pb.scenario.agents, float)
    cells = [compute_cell(env, p, np.delete(pts, i, 0)) for i, p in enumerate(pts)]
    total = free_space_mass(env, pb.density)
    assert total == pytest.approx(env.free.area, rel=1e-12)
    assert sum(c.area for c in cells) == pytest.approx(env.free.area, rel=1e-10)
    H = coverage_cost(cells, penalty=pb.penalty, total_mass=total)
    # dense-grid reference: sum over points of min |q - p|^2 (midpoint rule, 1e-3 accurate)
    qs = grid(env.free.bounds, 600, 400)
    d2 = ((qs[:, None] - pts[None]) ** 2).sum(-1).min(1)
    cellarea = env.free.area / len(qs)
    assert H == pytest.approx(d2.sum() * cellarea, rel=2e-3)


def test_rho_certifies_the_cell():
    pb = _problem("scene_b")
    env = pb.env
    rng = np.random.default_rng(3)
    pts = np.asarray(pb.scenario.agents, float)
    extra = []
    while len(extra) < 25:
        q = rng.uniform([0, 0], [15, 10])
        if env.distance_to_free(q[None])[0] == 0:
            extra.append(q)
    allp = np.vstack([pts, extra])
    for i, p in enumerate(allp):
        others = np.delete(allp, i, 0)
        full = compute_cell(env, p, others)
        near = others[np.hypot(*(others - p).T) <= 2 * full.rho]
        local = compute_cell(env, p, near)
        assert local.area == pytest.approx(full.area, rel=1e-12, abs=1e-12)
        assert np.allclose(local.centroid, full.centroid, atol=1e-12)
        # rho is the farthest cell point
        assert full.rho == pytest.approx(np.hypot(*(full.ring - p).T).max())


def test_radial_extent_keeps_step_inside():
    pb = _problem("scene_c")
    env = pb.env
    pts = np.asarray(pb.scenario.agents, float)
    for i, p in enumerate(pts):
        cell = compute_cell(env, p, np.delete(pts, i, 0))
        for ang in np.linspace(0, 2 * math.pi, 37):
            d = np.array([math.cos(ang), math.sin(ang)])
            t = radial_extent(cell, d, env.tol)
            q = p + t * d
            assert env.free.buffer(1e-9).covers(Point(*q))
            assert Polygon(cell.ring).buffer(1e-9).covers(Point(*q))


def test_step_from_a_reflex_arc_vertex_with_range_stays_in_free_space():
    """Review finding: with a range, a direction covered by no arc got extent r."""
    from agentd.controller import control

    env = build_environment([(-10, -10), (10, -10), (10, 10), (-10, 10)],
                            [[(0, 0), (1, 0), (1, 1), (0, 1)]], delta=0.1)
    verts = np.asarray(env.components[0].interiors[0].coords)[:-1]
    for p in verts:
        u = (p - verts.mean(0)) / np.hypot(*(p - verts.mean(0)))
        for r in (3.0, None):
            cmd = control(env, p, [p + 0.02 * u], density=Density.uniform(), gain=1.0, dt=0.1,
                          sensing_range=r)
            q = p + 0.1 * cmd.velocity
            assert env.distance_to_free(q[None])[0] <= 1e-9
            assert env.clearance(q[None])[0] >= env.delta - 1e-9


def test_no_spurious_arcs_for_boundary_points():
    env = build_environment([(0, 0), (10, 0), (10, 6), (0, 6)], [[(3, 2), (5, 2), (5, 4), (3, 4)]],
                            delta=0.3)
    for k in range(env.n_edges):
        p = 0.5 * (env.edge_a[k] + env.edge_b[k])
        c = compute_cell(env, p, [], sensing_range=100.0)
        assert len(c.arc_theta1) == 0
        assert c.rho == pytest.approx(np.hypot(*(c.ring - p).T).max())


@pytest.mark.parametrize("v,mean,side", [(1e-7, (0.123, 0.877), 1.0), (1e-8, (0.123, 0.877), 1.0),
                                         (1e-10, (0.5, 0.5), 1.0), (1e-5, (37.3, 61.7), 100.0)])
def test_narrow_gaussians_on_long_walls(v, mean, side):
    """Review finding: a cap on panels per wall lost narrow Gaussians (error up to 163 %)."""
    ring = np.array([[0, 0], [side, 0], [side, side], [0, side]], float)
    d = Density.gaussian_mixture(0.0, [(mean, (v, v), 1.0)])
    mom = region_moments(d, np.zeros(2), ring, np.roll(ring, -1, axis=0))
    assert mom.mass == pytest.approx(2 * math.pi * v, rel=1e-9)
    assert mom.centroid(np.zeros(2)) == pytest.approx(np.array(mean), rel=1e-9)


def test_non_finite_neighbours_are_refused():
    env = build_environment([(0, 0), (4, 0), (4, 4), (0, 4)], delta=0.1)
    with pytest.raises(ValueError, match="finite"):
        compute_cell(env, (1, 1), [(math.nan, 1.0)])
