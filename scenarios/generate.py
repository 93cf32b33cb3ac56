"""Regenerate the shipped scenario files: ``python scenarios/generate.py``.

The paper's figures are lost, so the scenes are designed to fit its descriptions
(NOTES.md): sizes, agent counts, start corners, delta = 0.15. The two harder scenes
(an office floor, a forest of 24 obstacles) are built with shapely so their rings are
valid by construction. Output is deterministic.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from shapely.geometry import Polygon, box
from shapely.geometry.polygon import orient
from shapely.ops import unary_union

HERE = Path(__file__).resolve().parent


def ring(poly) -> list:
    return [[round(x, 6), round(y, 6)] for x, y in list(poly.exterior.coords)[:-1]]


def base(name, boundary, obstacles, agents, **kw):
    d = {"name": name, "boundary": boundary, "obstacles": obstacles, "delta": 0.15,
         "sensing_range": None, "density": {"kind": "uniform"}, "agents": agents,
         "gain": 1.0, "dt": 0.1, "penalty_D": None}
    d.update(kw)
    return d


def office():
    """A 20 x 12 floor: corridor along y in [5, 7], three rooms on each side, 1 m doors."""
    floor = box(0, 0, 20, 12)
    t = 0.2
    walls = [box(0, 5 - t, 20, 5), box(0, 7, 20, 7 + t)]
    for x in (6.5, 13.5):
        walls += [box(x, 0, x + t, 5), box(x, 7, x + t, 12)]
    doors = []
    for x0, x1 in ((0, 6.5), (6.7, 13.5), (13.7, 20)):
        cx = (x0 + x1) / 2
        doors += [box(cx - 0.5, 4.7, cx + 0.5, 5.1), box(cx - 0.5, 6.9, cx + 0.5, 7.3)]
    solid = unary_union(walls).difference(unary_union(doors))
    free = orient(floor.difference(solid).buffer(0), 1.0)
    assert isinstance(free, Polygon), free.geom_type
    boundary = ring(free)
    holes = [[[round(x, 6), round(y, 6)] for x, y in list(h.coords)[:-1]] for h in free.interiors]
    # interior furniture: a desk in two rooms, a pillar in the corridor
    holes += [ring(box(2, 1.5, 4, 2.5)), ring(box(15.5, 9, 17.5, 10)), ring(box(9.8, 5.8, 10.2, 6.2))]
    agents = [[1.0 + 0.6 * i, 0.5] for i in range(4)] + [[1.0 + 0.6 * i, 1.0] for i in range(4)]
    return base("office", boundary, holes, agents)


def forest():
    """20 x 20 with 24 rotated polygons of 3 to 6 sides, separated by >= 0.6."""
    rng = np.random.default_rng(7)
    placed = []
    while len(placed) < 24:
        c = rng.uniform(2, 18, 2)
        k = int(rng.integers(3, 7))
        rad = rng.uniform(0.5, 1.2)
        ang0 = rng.uniform(0, 2 * math.pi)
        pts = [(c[0] + rad * math.cos(ang0 + 2 * math.pi * j / k),
                c[1] + rad * math.sin(ang0 + 2 * math.pi * j / k)) for j in range(k)]
        poly = Polygon(pts)
        if any(poly.distance(q) < 0.6 for q in placed):
            continue
        if poly.distance(Polygon([(0.5, 0.5), (4, 0.5), (4, 3), (0.5, 3)])) < 0.5:
            continue  # keep the start area clear
        placed.append(poly)
    agents = [[1.0 + 0.7 * i, 1.0] for i in range(5)] + [[1.0 + 0.7 * i, 2.0] for i in range(5)]
    return base("forest", [[0, 0], [20, 0], [20, 20], [0, 20]], [ring(p) for p in placed], agents)


SCENE_B_OBSTACLES = [
    [[3, 2], [5, 2], [5, 6], [3, 6]],
    [[7, 6.5], [10, 6.5], [10, 8.5], [7, 8.5]],
    [[8, 1.5], [11, 1.5], [11, 3], [9.5, 4.5], [8, 3]],
    [[12, 5.5], [13.5, 5.5], [13.5, 9], [12, 9]],
    [[5.5, 8], [6.5, 8], [6.5, 9.2], [5.5, 9.2]],
]


def scenes():
    top_left = [[0.4, 3.6], [0.8, 3.6], [0.4, 3.2], [0.8, 3.2], [1.2, 3.5]]
    yield base("scene_a_convex", [[0, 0], [6, 0], [6, 4], [0, 4]], [], top_left)
    yield base("scene_a", [[0, 0], [3.8, 0], [3.8, 2], [4.2, 2], [4.2, 0], [6, 0], [6, 4], [0, 4]],
               [], top_left)
    b_agents = [[1, 1], [1.5, 8.5], [6, 4], [14, 1]]
    yield base("scene_b", [[0, 0], [15, 0], [15, 10], [0, 10]], SCENE_B_OBSTACLES, b_agents)
    yield base("scene_b_range", [[0, 0], [15, 0], [15, 10], [0, 10]], SCENE_B_OBSTACLES, b_agents,
               sensing_range=3.0,
               density={"kind": "gaussian_mixture", "base": 0.1,
                        "components": [{"mean": [13, 2], "variance": [4, 4], "peak": 0.5}]})
    corridor = [[0, 0], [6, 0], [6, 2], [6.5, 2], [6.5, 0], [20, 0], [20, 3], [13.5, 3],
                [13.5, 1], [13, 1], [13, 3], [0, 3]]
    yield base("scene_c", corridor, [], [[0.4, 0.5], [0.4, 1.5], [0.4, 2.5], [1.0, 1.0], [1.0, 2.0]])
    yield office()
    yield forest()


if __name__ == "__main__":
    for s in scenes():
        (HERE / f"{s['name']}.json").write_text(json.dumps(s, indent=1) + "\n")
        print("wrote", s["name"])
