"""Generated scenarios for scaling tests and benchmarks: N agents at a fixed density.

The room grows with sqrt(N) so that the agent density (agents per unit area) stays the
same; a few obstacles keep it nonconvex. Deterministic for a given seed.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["swarm_scenario"]


def swarm_scenario(n: int, *, area_per_agent: float = 4.0, seed: int = 0,
                   sensing_range: float | None = None, name: str | None = None,
                   layout: str = "square") -> dict:
    """N agents at ``area_per_agent``; ``layout="strip"`` keeps the height fixed (4 units)
    and grows the length with N, so the share of agents near walls does not change with N
    (a square room has relatively fewer wall-side agents as it grows)."""
    side = math.sqrt(n * area_per_agent)
    width, height = side, side
    if layout == "strip":
        height = 4.0
        width = n * area_per_agent / height
    rng = np.random.default_rng(seed)
    obstacles = []
    k_obs = max(1, n // 8)
    tries = 0
    while len(obstacles) < k_obs and tries < 1000:
        tries += 1
        c = rng.uniform([0.2 * width, 0.3 * height], [0.8 * width, 0.7 * height])
        w, h = rng.uniform(0.3, 0.8, 2)
        box = [[c[0] - w, c[1] - h], [c[0] + w, c[1] - h], [c[0] + w, c[1] + h], [c[0] - w, c[1] + h]]
        if all(abs(c[0] - o[0][0] - 0.0) > 2.5 or abs(c[1] - o[0][1]) > 2.5 for o in obstacles):
            obstacles.append(box)
    agents = []
    draws = 0
    while len(agents) < n:
        draws += 1
        if draws > 1000 * n + 10_000:  # a tiny room that its obstacle fills (n = 1)
            raise ValueError(f"cannot place {n} agent(s) in a generated {width:.3g} x "
                             f"{height:.3g} room: too few agents for its obstacles")
        q = rng.uniform([0.5, 0.5], [width - 0.5, height - 0.5])
        if any(o[0][0] - 0.4 < q[0] < o[1][0] + 0.4 and o[0][1] - 0.4 < q[1] < o[2][1] + 0.4
               for o in obstacles):
            continue
        if any(math.dist(q, a) < 0.5 for a in agents):
            continue
        agents.append([round(float(q[0]), 6), round(float(q[1]), 6)])
    return {"name": name or f"swarm{n}",
            "boundary": [[0, 0], [width, 0], [width, height], [0, height]],
            "obstacles": obstacles, "delta": 0.15, "sensing_range": sensing_range,
            "density": {"kind": "uniform"}, "agents": agents, "gain": 1.0, "dt": 0.1,
            "penalty_D": None}
