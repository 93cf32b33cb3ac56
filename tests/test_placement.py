"""geometry.placement: the clear point nearest to a spawn point, against closed forms and
a dense sample of Q_delta (GEOS containment, exact distances)."""

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon

from viscover.geometry import build_environment, visibility_polygon
from viscover.geometry.placement import OVERREACH, nearest_clear_point, spot_taken

ROOM = [(0, 0), (10, 0), (10, 6), (0, 6)]


def test_a_clear_point_stays_where_it_is():
    env = build_environment(ROOM, delta=0.1)
    q = nearest_clear_point(env, (5.0, 3.0), [(7.0, 3.0), (1.0, 1.0)], 0.5)
    assert q.tolist() == [5.0, 3.0]
    assert not spot_taken((5.0, 3.0), np.empty((0, 2)), 1.0)


@pytest.mark.parametrize("angle", [0.0, 0.3, 0.93, 2.0, 4.4])
def test_one_robot_in_the_open_pushes_the_spawn_straight_away_from_it(angle):
    """Closed form: the nearest point outside one disc lies on the ray from its centre
    through the spawn point, at the clearance; the answer is no farther than the
    nearest point at OVERREACH x the clearance, and (so) within the band of the two
    circles around that ray."""
    env = build_environment(ROOM, delta=0.1)
    robot = np.array([5.0, 3.0])
    u = np.array([math.cos(angle), math.sin(angle)])
    spawn = robot + 0.1 * u
    q = nearest_clear_point(env, spawn, [robot], 0.3)
    assert np.hypot(*(q - robot)) >= 0.3
    assert np.hypot(*(q - spawn)) <= 0.3 * OVERREACH - 0.1 + 1e-9
    # within the band, it is near the ray: |q - (robot + 0.3 u)| <= sqrt(band * 2 r)
    assert np.hypot(*(q - (robot + 0.3 * u))) <= math.sqrt(0.3 * (OVERREACH - 1) * 2 * 0.3) + 1e-9


def test_a_spawn_on_top_of_a_robot_in_a_corner_goes_to_the_circle_around_it():
    """The robot stands on the spawn point, near a corner: every point of the circle of
    radius 0.4 around it is equally near; the answer is on it (to the overreach), in
    Q_delta."""
    env = build_environment(ROOM, delta=0.1)
    spot = (0.25, 0.3)
    q = nearest_clear_point(env, spot, [spot], 0.4)
    assert 0.4 <= np.hypot(*(q - spot)) <= 0.4 * OVERREACH + 1e-9
    assert env.contains(q[0], q[1])


def test_the_room_it_was_asked_for_comes_before_a_nearer_spot_behind_a_wall():
    """Spawn point in a small room (x < 2) that robots fill; a thin wall separates it
    from an empty room whose nearest point is 0.3 away; the answer stays in the small
    room, which still has a clear spot farther off."""
    outer = [(0, 0), (6, 0), (6, 4), (0, 4)]
    wall = [(2.0, 0.6), (2.1, 0.6), (2.1, 3.99), (2.0, 3.99)]  # a door at the bottom
    env = build_environment(outer, [wall], delta=0.05)
    spawn = np.array([1.8, 2.0])
    robots = [(1.8, 2.0), (1.8, 1.5), (1.8, 2.5), (1.4, 2.0), (1.4, 1.5), (1.4, 2.5)]
    q = nearest_clear_point(env, spawn, robots, 0.45)
    seen = Polygon(visibility_polygon(env, spawn)).buffer(1e-9)
    assert seen.covers(Point(*q))
    assert min(np.hypot(*(q - np.asarray(r))) for r in robots) >= 0.45
    assert q[0] < 2.0


def test_no_clear_point_anywhere_is_none():
    env = build_environment([(0, 0), (1, 0), (1, 1), (0, 1)], delta=0.1)
    assert nearest_clear_point(env, (0.5, 0.5), [(0.5, 0.5)], 2.0) is None


@pytest.mark.parametrize("seed", range(8))
def test_no_sampled_clear_point_it_sees_is_nearer(seed):
    """Random robots crowding a spawn point in a room with holes: the answer is in
    Q_delta, clear of every robot, and a dense grid of points of Q_delta that the spawn
    point sees holds no clear point nearer than the answer (by more than the spacing)."""
    rng = np.random.default_rng(seed)
    holes = [[(3, 1), (4, 1), (4, 2.5), (3, 2.5)], [(6, 3.5), (7.5, 3.5), (7, 5)]]
    env = build_environment(ROOM, holes, delta=0.15)
    while True:
        spawn = rng.uniform((0.2, 0.2), (9.8, 5.8))
        if env.contains(*spawn):
            break
    robots = spawn + rng.normal(0.0, 0.5, (12, 2))
    robots[0] = spawn + rng.normal(0.0, 0.05, 2)  # one surely takes the spot
    clearance = float(rng.uniform(0.3, 0.8))
    q = nearest_clear_point(env, spawn, robots, clearance)
    assert q is not None and env.contains(*q)
    assert np.hypot(*(robots - q).T).min() >= clearance
    h = 0.02
    xs, ys = np.meshgrid(np.arange(0.0, 10.0, h), np.arange(0.0, 6.0, h))
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1)
    seen = Polygon(visibility_polygon(env, spawn))
    grid = grid[shapely.contains_xy(env.free, grid[:, 0], grid[:, 1])
                & shapely.contains_xy(seen, grid[:, 0], grid[:, 1])]
    gap = np.hypot(grid[:, None, 0] - robots[None, :, 0],
                   grid[:, None, 1] - robots[None, :, 1]).min(axis=1)
    dist = np.hypot(*(grid - spawn).T)
    assert seen.buffer(1e-9).covers(Point(*q))
    assert np.hypot(*(q - spawn)) <= dist[gap >= clearance * OVERREACH + 1e-9].min() + 1e-9
    assert np.hypot(*(q - spawn)) >= dist[gap >= clearance].min() - h * math.sqrt(2)


def test_a_spawn_deep_in_a_packed_block_comes_out_at_its_edge():
    """Robots 0.25 apart fill the square [4, 16]^2 of a 20 x 20 room (no point of it is
    0.3 clear); a spawn at its centre (a robot's spot) comes out through a side's middle,
    at the cusp of the discs of the two outer robots beside the centre line: 0.125 off
    it and sqrt(0.3^2 - 0.125^2) beyond the row (the corners are farther), however far
    the search had to widen."""
    env = build_environment([(0, 0), (20, 0), (20, 20), (0, 20)], delta=0.1)
    xs = np.arange(4.0, 16.0 + 1e-9, 0.25)
    robots = np.stack(np.meshgrid(xs, xs), axis=-1).reshape(-1, 2)
    q = nearest_clear_point(env, (10.0, 10.0), robots, 0.3)
    d = np.hypot(*(q - (10.0, 10.0)))
    cusp = math.hypot(0.125, 6.0 + math.sqrt(0.3 ** 2 - 0.125 ** 2))
    assert cusp - 1e-9 <= d <= cusp + 0.3 * (OVERREACH - 1) * 3
    assert np.hypot(*(robots - q).T).min() >= 0.3
    assert min(abs(q[0] - 10.0), abs(q[1] - 10.0)) <= 0.13  # through a side's middle
