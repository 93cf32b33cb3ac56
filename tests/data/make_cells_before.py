"""Record the cells that the geometry core computed before local culling (commit cbc786d).

Run once, against that commit, from the repository root:
    python tests/data/make_cells_before.py > tests/data/cells_before.json
The test (tests/test_local_cells.py) holds today's code against this file; rerunning it on
newer code would only compare the code with itself.
"""

import glob
import json
import sys

import numpy as np

from viscover.control.problem import load_scenario, parse_scenario
from viscover.geometry import compute_cell
from viscover.tools.scenegen import swarm_scenario

CASES = []


def random_free_points(env, n, seed):
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = env.free.bounds
    out = []
    while len(out) < n:
        q = rng.uniform([minx, miny], [maxx, maxy])
        if env.distance_to_free(q[None])[0] == 0 and all(np.hypot(*(q - o)) > 1e-3 for o in out):
            out.append(q)
    return np.asarray(out)


def cc_world(n, seed):
    """CoverageControl's default problem, drawn here: 1024 x 1024, 32 Gaussians."""
    rng = np.random.default_rng(seed)
    comps = []
    for _ in range(32):
        s = rng.uniform(40, 50)
        comps.append({"mean": rng.uniform(0, 1024, 2).tolist(), "variance": [s * s, s * s],
                      "peak": float(rng.uniform(6, 10))})
    agents = rng.uniform(0, 1024, (n, 2)).tolist()
    return {"name": f"cc{n}", "boundary": [[0, 0], [1024, 0], [1024, 1024], [0, 1024]],
            "obstacles": [], "delta": 0.5,
            "density": {"kind": "gaussian_mixture", "base": 0.0, "components": comps},
            "agents": agents}


def record(label, scenario, agents, sensing_range, pb):
    cells = []
    for i, p in enumerate(agents):
        c = compute_cell(pb.env, p, np.delete(agents, i, 0), density=pb.density,
                         sensing_range=sensing_range)
        cells.append({"area": c.area, "mass": c.mass, "centroid": c.centroid.tolist(),
                      "polar": c.polar_moment, "rho": c.rho,
                      "neighbors": list(c.neighbor_index)})
    CASES.append({"label": label, "scenario": scenario, "agents": np.asarray(agents).tolist(),
                  "sensing_range": sensing_range, "cells": cells})


def main():
    from viscover.worldsim.simulate import simulate

    for path in sorted(glob.glob("scenarios/*.json")):
        name = path.split("/")[-1][:-5]
        pb = load_scenario(path)
        with open(path) as f:
            scn = json.load(f)  # stored whole: the shipped scenes may change later
        r = pb.scenario.sensing_range
        given = np.asarray(pb.scenario.agents, float)
        record(f"{name} given", scn, given, r, pb)
        record(f"{name} after 15 steps", scn, simulate(pb, steps=15).positions[-1], r, pb)
        rnd = random_free_points(pb.env, 24, seed=len(name))
        record(f"{name} random 24", scn, rnd, r, pb)
        record(f"{name} random 24, r=2", scn, rnd, 2.0, pb)
    for n, layout in ((64, "strip"), (128, "square")):
        d = swarm_scenario(n, layout=layout, seed=0)
        pb = parse_scenario(d)
        record(f"swarm {layout} {n}", d, np.asarray(d["agents"], float), None, pb)
        record(f"swarm {layout} {n}, r=1.5", d, np.asarray(d["agents"], float), 1.5, pb)
    d = cc_world(32, seed=7)
    pb = parse_scenario(d)
    record("cc world 32", d, np.asarray(d["agents"], float), None, pb)
    record("cc world 32, r=150", d, np.asarray(d["agents"], float), 150.0, pb)
    json.dump({"commit": "cbc786d", "cases": CASES}, sys.stdout, indent=None)


if __name__ == "__main__":
    main()
