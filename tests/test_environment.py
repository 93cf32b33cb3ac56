"""Q_delta: inside the true delta-contraction, close to it, components kept apart."""

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from conftest import scenario_dict
from viscover.geometry import build_environment, contract
from viscover.control.problem import parse_scenario


@pytest.mark.parametrize("name", ["scene_a", "scene_b", "scene_c", "office", "forest"])
@pytest.mark.parametrize("q", [1, 2, 8])
def test_polygon_lies_inside_true_contraction(name, q):
    d = scenario_dict(name)
    d["arc_segments"] = q
    env = parse_scenario(d).env
    # every boundary point (dense along each edge) is >= delta from dQ: exact GEOS distance
    dense = env.free.boundary.segmentize(0.01)
    pts = shapely.get_coordinates(dense)
    clearance = shapely.distance(shapely.points(pts), env.region.boundary)
    assert clearance.min() >= env.delta * (1 - 1e-9)
    # and the lost clearance is what the arc resolution predicts (plus GEOS's rounding)
    true_free = env.region.buffer(-env.delta, quad_segs=256)
    missing = true_free.difference(env.free).area
    perimeter = true_free.boundary.length
    bound = 2.5 * env.delta * (1 / math.cos(math.pi / (4 * q)) - 1) * perimeter
    assert missing <= bound + 1e-9
    assert env.free.difference(true_free.buffer(1e-6)).area < 1e-9


def test_disconnected_components():
    # a wall with a 0.2 gap: with delta = 0.15 the gap closes and Q_delta splits in two
    region = Polygon([(0, 0), (4, 0), (4, 2), (0, 2)],
                     [[(1.9, 0.5), (2.1, 0.5), (2.1, 1.9), (1.9, 1.9)],
                      ])
    env = build_environment(region.exterior.coords, [h.coords for h in region.interiors],
                            delta=0.15)
    assert len(env.components) == 1  # the gap above the wall is 0.1 < 0.3: closed, but below open
    region2 = Polygon([(0, 0), (4, 0), (4, 2), (2.1, 2), (2.1, 0.2), (1.9, 0.2), (1.9, 2), (0, 2)])
    env2 = build_environment(region2.exterior.coords, [], delta=0.15)
    assert len(env2.components) == 2
    assert env2.component_of((0.5, 1.0)) != env2.component_of((3.5, 1.0))


def test_contract_rejects_bad_delta():
    sq = Polygon([(0, 0), (1, 0), (1, 1), (0, 1)])
    with pytest.raises(ValueError, match="delta"):
        contract(sq, 0.0)
    empty, _ = contract(sq, 0.6)
    assert empty.is_empty
