"""VLVCs against independent references: GEOS Voronoi (convex), dense sampling of the
definition (nonconvex, with and without range), closed-form Gaussian integrals."""

import math

import numpy as np
import pytest
import shapely
from scipy.special import erf, erfc
from shapely.geometry import MultiPoint, Point, Polygon, box

from conftest import scenario_dict
from viscover.geometry import Density, build_environment, compute_cell, radial_extent, region_moments
from viscover.geometry.objective import coverage_cost, free_space_mass
from geometry_reference import grid, nearest_agent, visible_true_delta
from viscover.control.problem import parse_scenario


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
    from viscover.worldsim.simulate import simulate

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


def _rect_gauss_quadrature(x0, x1, y0, y1, m, v, h):
    """The same integrals by 60-point Gauss-Legendre along each axis (no antiderivative,
    so no cancellation however wide the Gaussian): moments relative to the origin."""
    t, wt = np.polynomial.legendre.leggauss(60)

    def prim(a, b, mu, var):
        s = 0.5 * (b - a) * t + 0.5 * (a + b)
        e = 0.5 * (b - a) * wt * np.exp(-(s - mu) ** 2 / (2 * var))
        return e.sum(), s @ e, (s * s) @ e
    X0, X1, X2 = prim(x0, x1, m[0], v[0])
    Y0, Y1, Y2 = prim(y0, y1, m[1], v[1])
    return h * X0 * Y0, h * np.array([X1 * Y0, X0 * Y1]), h * (X2 * Y0 + X0 * Y2)


@pytest.mark.parametrize("sigma", [3.0, 30.0, 300.0, 1e4, 1e6, 1e10, 1e50])
@pytest.mark.parametrize("offset", [0.0, 0.7, 3.0])
def test_a_gaussian_far_wider_than_the_cell_keeps_every_moment(sigma, offset):
    """A 3.5 x 4.5 rectangle, a Gaussian of sigma 3 to 1e50 whose mean lies ``offset``
    sigmas away (x and y differ): mass, first and polar moments within 1e-12 of the
    quadrature. (Anchored at infinity, the polar moment was 5e-9 off at sigma = 1e3 and
    meaningless, even negative in H_vis, from 1e6 on.)"""
    x0, x1, y0, y1 = 0.5, 4.0, -1.0, 3.5
    mean = (2.0 + offset * sigma, 1.0 - 0.6 * offset * sigma)
    var = (sigma ** 2, 1.3 * sigma ** 2)
    ring = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    mom = region_moments(Density.gaussian_mixture(0.0, [(mean, var, 2.0)]), np.zeros(2),
                         ring, np.roll(ring, -1, axis=0))
    mass, first, polar = _rect_gauss_quadrature(x0, x1, y0, y1, mean, var, 2.0)
    assert mom.mass == pytest.approx(mass, rel=1e-12)
    assert mom.first == pytest.approx(first, rel=1e-12)
    assert mom.polar == pytest.approx(polar, rel=1e-12)


def test_a_flat_gaussian_cell_is_the_uniform_cell_times_its_peak():
    """Range-limited cells (arcs) under a Gaussian of sigma 1e9 centred on the map: flat
    to 1e-16 there, so every cell's moments are the peak times the uniform ones (the
    closed-form fan formulas, another code path) to 1e-12."""
    env = build_environment([(0, 0), (10, 0), (10, 10), (0, 10)], [[(4, 4), (6, 4), (5, 6)]],
                            delta=0.1)
    agents = np.array([[1.0, 1.0], [5.0, 8.0], [8.0, 2.0], [2.5, 6.0]])
    flat = Density.gaussian_mixture(0.0, [((5.0, 5.0), (1e18, 1e18), 3.0)])
    for i, p in enumerate(agents):
        others = np.delete(agents, i, 0)
        for r in (None, 2.0):
            c = compute_cell(env, p, others, density=flat, sensing_range=r)
            u = compute_cell(env, p, others, sensing_range=r)
            assert c.mass == pytest.approx(3.0 * u.area, rel=1e-12)
            assert c.polar_moment == pytest.approx(3.0 * u.polar_moment, rel=1e-12)
            assert np.hypot(*(c.centroid - u.centroid)) <= 1e-12 * env.scale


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
    from viscover.control.law import control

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


# -- degenerate boundary points (found by a stress search against GEOS) ---------------

def _outside(env, cell) -> float:
    """How far the cell's outline reaches out of Q_delta (GEOS distance)."""
    xy = shapely.get_coordinates(cell.outline())
    return float(shapely.distance(shapely.points(xy), env.free).max(initial=0.0))


@pytest.mark.parametrize("offset", [0.5e-8, 1.0e-8, 1.5e-8])
@pytest.mark.parametrize("r", [None, 2.0])
def test_a_point_a_hair_from_both_walls_of_a_corner_sees_no_outside(offset, r):
    # 1e-8 from both walls of a right-angle corner: within tol of both edges, not of the
    # corner; the two half-planes were unioned and the walls dropped from the ray cast
    env = build_environment([(0, 0), (10, 0), (10, 6), (0, 6)], [[(4, 2), (6, 2), (6, 4), (4, 4)]],
                            delta=0.1)
    corner = env.edge_a[np.argmin(np.hypot(*env.edge_a.T))]
    cell = compute_cell(env, corner + offset, [(9.0, 5.0)], sensing_range=r)
    assert _outside(env, cell) < 1e-9
    assert cell.outline().difference(env.free).area < 1e-12


def test_the_tip_of_a_sharp_spike_and_a_neck_narrower_than_tol():
    t = math.tan(math.radians(2.5)) * 8.0
    env = build_environment([(0.0, 0.0), (8.0, -t), (10.0, -3.0), (10.0, 3.0), (8.0, t)], delta=0.05)
    ext = np.asarray(env.free.exterior.coords)[:-1]
    tip = ext[np.argmin(ext[:, 0])]
    ref = compute_cell(env, tip + [1e-6, 0.0], []).area  # well conditioned: 4.4e-8 off the walls
    for d in (1e-7, 2e-7):                                # d sin(2.5 deg) < tol: on both walls
        for r in (None, 3.0):
            cell = compute_cell(env, tip + [d, 0.0], [], sensing_range=r)
            assert _outside(env, cell) < 1e-9, (d, r)
            if r is None:
                assert cell.area == pytest.approx(ref, rel=1e-6)
    off = 0.1 / math.cos(math.pi / 32)
    w = 2 * off + 1e-8  # Q_delta's corridor is 1e-8 wide
    env = build_environment([(0, 0), (3, 0), (3, 1), (7, 1), (7, 0), (10, 0), (10, 3), (7, 3),
                             (7, 1 + w), (3, 1 + w), (3, 3), (0, 3)], delta=0.1)
    for r in (None, 2.0):
        cell = compute_cell(env, (5.0, 1 + w / 2), [], sensing_range=r)
        assert _outside(env, cell) < 1e-9 and cell.area < 1e-6  # along the neck at most


def test_nearly_flat_walls_next_to_the_agent_block_what_they_cover():
    # a wall 1.7e-8 off straight; p on it 1e-7 from the kink: the next edge is nearly
    # collinear with p, and its bounding-ray intersections were ~200 units away
    env = build_environment([(0, 0), (10, 0), (10, 5), (5, 5 + 1.7e-08), (0, 5)], [], delta=0.1)
    p = np.array([5.0000001, 4.899516159762369])
    cell = compute_cell(env, p, [(5.0, 2.5)])
    assert _outside(env, cell) < 1e-9 and cell.rho < 6.0
    # a chain 1.2e-10 off straight with p at its vertex: with a range, the sliver between
    # the chain's edges saw nothing and reached 2r through the wall
    env = build_environment([(0, 0), (10, 0), (10, 5), (7, 5 + 1.2318288969547654e-10),
                             (3, 5 - 1.2517437206742978e-10), (0, 5)], [], delta=0.1)
    p = env.edge_a[int(np.argmin(np.hypot(*(env.edge_a - [3.0, 4.9]).T)))]
    full = compute_cell(env, p, [])
    for r in (3.0, 30.0):
        cell = compute_cell(env, p, [], sensing_range=r)
        assert _outside(env, cell) < 1e-9
    assert cell.area == pytest.approx(full.area, rel=1e-9)  # r = 30 reaches everything


def test_a_far_wall_seen_edge_on_still_blocks_its_sliver_with_a_range():
    B = [[39.35895112452605, -27.16281776035577], [38.29829095274623, -27.60215758857595],
         [37.237630780966406, -27.16281776035577], [36.79829095274623, -26.10215758857595],
         [37.237630780966406, -25.04149741679613], [38.29829095274623, -24.60215758857595],
         [39.358951124526044, -25.04149741679613], [39.729804017335674, -25.93681550026242],
         [41.18276456503594, -26.04574547003829], [42.73455797440107, -25.0526990645939],
         [42.52595881155648, -24.5490961365548], [42.965298639776655, -23.48843596477498],
         [44.02595881155648, -23.0490961365548], [45.086618983336294, -23.48843596477498],
         [45.52595881155647, -24.5490961365548], [45.086618983336294, -25.60975630833462],
         [44.02595881155648, -26.049096136554798], [42.965298639776655, -25.60975630833462],
         [42.94594865853184, -25.56304132118172], [41.32304914605182, -26.601590987354797],
         [39.64357334623689, -26.47567893254869]]
    env = build_environment(B, [], delta=0.05970917300054411, arc_segments=3)
    p = np.array([43.01347485481309, -25.56158009331551])  # 1.3e-11 from a Q_delta vertex
    full = compute_cell(env, p, [])
    cell = compute_cell(env, p, [], sensing_range=env.scale)
    assert _outside(env, cell) < 1e-9
    assert cell.area == pytest.approx(full.area, rel=1e-9) and cell.rho == pytest.approx(full.rho)


@pytest.mark.parametrize("r", [100.0, 1e3, 1e4])
def test_a_range_far_beyond_the_cell_adds_no_arc(r):
    # p 5e-8 from the end of a Q_delta edge: a + 1 * d differed from b by an ulp, and the
    # "outer piece" between them was an arc of radius r (r = 1e4: 2 % of the area)
    env = build_environment([(0, 0), (10, 0), (10, 6), (0, 6)], [[(4, 2), (6, 2), (6, 4), (4, 4)]],
                            delta=0.1)
    p = np.array([0.10048385723763115, 5.899515858247865])
    cell = compute_cell(env, p, [], sensing_range=r)
    ring = Polygon(cell.ring)
    assert len(cell.arc_theta1) == 0
    assert cell.area == pytest.approx(ring.area, rel=1e-12)
    assert np.allclose(cell.centroid, [ring.centroid.x, ring.centroid.y], atol=1e-9)
    assert cell.rho == pytest.approx(np.hypot(*(cell.ring - p).T).max())


def test_a_short_edge_next_to_the_agent_lets_no_ray_past_its_corner():
    # p 1.1e-10 from a vertex whose edge is 1.08e-5 long: seen from p its far end is
    # 3.6e-6 rad off the edge's direction, and the sliver between them ran to the far wall
    B = [[3.075211156132092, 1.255868918341938], [2.7572983569408387, 3.122945493196976],
         [0.8817166992238901, 5.004687583807867], [-0.5442158494506736, 5.074625224982578],
         [-3.1977674433552865, 3.030324946126076], [-3.7138592676139526, 0.5435140643718172],
         [-3.891874865260743, -1.5049228512215909], [-3.274127288712722, -4.098420377922808],
         [-1.303115236268836, -5.039994097876784], [0.7980732315414892, -5.358610257729984],
         [2.3239461612317953, -1.9350216402090066], [4.2080551656369005, -1.1089646929573]]
    H = [[[1.9449644954340064, -0.7404908079911768], [1.8074905819388578, -1.401937156040136],
          [2.4811426261322196, -1.197250274014554]],
         [[-1.3328334556473358, 2.3335370545699905], [-1.7012960878996406, 2.500281963674254],
          [-1.8769676171312515, 2.27805158671905], [-1.758660210641569, 2.0065350651608913],
          [-1.385846123768225, 2.0525574494056884]]]
    env = build_environment(B, H, delta=0.19134195610253518, arc_segments=1)
    p = np.array([1.9595960013824258, -1.7726329575886266])
    fat = env.free.buffer(1e-9)
    for nb in ([], [(0.0, 0.0)]):
        cell = compute_cell(env, p, nb)
        for w in cell.ring:  # star-shaped inside Q_delta
            assert fat.covers(shapely.LineString([tuple(p), tuple(w)])), w


def _dense_cell_area(env, p, others, n=160_000, seed=0):
    """Area of {q : [p, q] in Q_delta and p nearest} by Monte Carlo with GEOS."""
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = env.free.bounds
    qs = rng.uniform([minx, miny], [maxx, maxy], (n, 2))
    qs = qs[shapely.contains_xy(env.free, qs[:, 0], qs[:, 1])]
    if len(others):
        qs = qs[nearest_agent(np.vstack([p, others]), qs) == 0]
    seen = shapely.covers(env.free, shapely.linestrings([[tuple(p), tuple(q)] for q in qs]))
    return seen.sum() / n * (maxx - minx) * (maxy - miny)


def test_small_scenes_use_a_relative_tolerance():
    # the shipped room at 1e-3: an absolute floor of 1e-9 on tol (1e-7 of the scene) put p,
    # 8.7e-10 inside, onto a hole's arc vertex, and its cell lost what it sees past it
    s = 1e-3
    env = build_environment(np.array([(0, 0), (10, 0), (10, 6), (0, 6)]) * s,
                            [np.array([(4, 2), (6, 2), (6, 4), (4, 4)]) * s], delta=0.1 * s)
    assert env.tol <= 1e-9 * env.scale * (1 + 1e-12)
    p = np.array([0.003961545872658834, 0.004092835631471528])
    assert env.free.boundary.distance(Point(*p)) > env.tol  # not on the boundary: not snapped
    poly = Polygon(compute_cell(env, p, []).ring)
    rng = np.random.default_rng(0)
    minx, miny, maxx, maxy = env.free.bounds
    qs = rng.uniform([minx, miny], [maxx, maxy], (100_000, 2))
    qs = qs[shapely.contains_xy(env.free, qs[:, 0], qs[:, 1]) & ~shapely.contains_xy(poly, qs[:, 0], qs[:, 1])]
    qs = qs[shapely.distance(shapely.points(qs), poly) > 1e-9 * env.scale]
    seen = shapely.covers(env.free, shapely.linestrings([[tuple(p), tuple(q)] for q in qs]))
    assert not seen.any(), qs[seen][:3]  # nothing p sees lies outside its cell
    # arcs of a tiny delta with chords shorter than the old tolerance: p at an arc vertex
    # was "on" 11 edges at once, intersected their wedges and lost 20 % of its cell
    B = [[0.0010606601717798214, -0.0010606601717798212], [0.0, -0.0015],
         [-0.0010606601717798212, -0.0010606601717798214], [-0.0015, 0.0],
         [-0.0010606601717798214, 0.0010606601717798212], [0.0, 0.0015],
         [0.001060660171779821, 0.0010606601717798214], [0.001196405604855522, 0.000732941706218255],
         [0.0037843489231422617, 0.0018723977565198414], [0.006150896611298999, 0.000949604920153207],
         [0.006309428252978979, 0.0013323341595622876], [0.0073700884247588005, 0.0017716739877824664],
         [0.00843074859653862, 0.0013323341595622878], [0.008870088424758801, 0.00027167398778246634],
         [0.008430748596538622, -0.0007889861839973549], [0.0073700884247588005, -0.0012283260122175337],
         [0.0063094282529789795, -0.0007889861839973551], [0.005870088424758801, 0.00027167398778246634],
         [0.006006446948050965, 0.0006008725840595786], [0.0037931236130605236, 0.0014639183313790035],
         [0.0013408588432443677, 0.00038420073897119014], [0.0015, 0.0]]
    env = build_environment(B, [], delta=3.3600119108647854e-09, arc_segments=32)
    p = np.array([0.006150895856531042, 0.000949601644943074])
    nb = np.array([[-0.0006855886042125831, -0.0010259925782158774],
                   [-0.0007938767300108038, 9.435861354363485e-05],
                   [-0.0006260452425124263, -0.0012036793826610925]])
    cell = compute_cell(env, p, nb)
    assert cell.area == pytest.approx(_dense_cell_area(env, p, nb), rel=0.03)


def test_a_cell_stays_frozen_and_replaceable():
    """Cell's own __init__ (one dict update) keeps the dataclass contract: every field
    set, assignment refused, dataclasses.replace rebuilds with the change."""
    import dataclasses

    pb = _problem("scene_a")
    pos = np.asarray(pb.scenario.agents, float)
    cell = compute_cell(pb.env, pos[0], pos[1:])
    assert {f.name for f in dataclasses.fields(cell)} == set(vars(cell))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cell.rho = 1.0
    other = dataclasses.replace(cell, rho=123.0)
    assert other.rho == 123.0 and other.ring is cell.ring and cell.rho != 123.0


@pytest.mark.parametrize("n", [3, 31, 32, 33, 95, 96, 97, 200])
def test_uniform_moments_in_plain_floats_and_in_arrays_agree_with_geos(n):
    """A star-shaped ring of n vertices: the plain-float finish (up to _PLAIN_MAX
    vertices) and the array one give GEOS's area and centroid, and the same polar
    moment, whichever side of the threshold n falls."""
    from viscover.geometry import cell as cell_mod

    pb = _problem("scene_b")
    rng = np.random.default_rng(n)
    th = np.sort(rng.uniform(-np.pi, np.pi, n))
    ring = np.stack([np.cos(th), np.sin(th)], 1) * rng.uniform(0.2, 0.4, (n, 1))
    labels = np.where(np.arange(n) % 3 == 0, 1, -1)
    p = np.array([2.0, 3.0])
    ref = Polygon(ring + p)
    got = {}
    for plain_max in (10**6, 0):  # every ring in plain floats, then none
        old = cell_mod._PLAIN_MAX
        cell_mod._PLAIN_MAX = plain_max
        try:
            got[plain_max] = cell_mod._finish(pb.env, p, ring, labels, Density.uniform(), None)
        finally:
            cell_mod._PLAIN_MAX = old
    for c in got.values():
        assert c.area == pytest.approx(ref.area, rel=1e-12)
        assert np.allclose(c.centroid, np.asarray(ref.centroid.coords[0]), rtol=0, atol=1e-12)
        assert c.neighbor_index == (1,)
        assert np.array_equal(c.seg_b, np.roll(ring, -1, axis=0))
    assert got[0].polar_moment == pytest.approx(got[10**6].polar_moment, rel=1e-12)
    assert got[0].rho == got[10**6].rho
