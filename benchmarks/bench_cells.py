"""Time per agent-cell (visibility + Voronoi clipping + exact moments).

``viscover bench cells SCENARIO`` times one scene; ``python -m benchmarks.bench_cells``
runs the whole suite: every shipped scene, generated maps of ~100, 1,000 and 10,000
vertices with the fitted growth exponent, the arc resolution's effect and the sensing
range's effect. Prints medians and ratios; asserts nothing.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import time

import numpy as np

from viscover.geometry import build_environment, compute_cell
from viscover.geometry.checks import check_region
from viscover.control.problem import Problem, load_scenario

__all__ = ["bench_scenario", "format_report", "generated_map", "main"]


def _time_cells(env, density, positions, sensing_range, repeat):
    samples = []
    for i in range(len(positions)):
        others = np.delete(positions, i, axis=0)
        compute_cell(env, positions[i], others, density=density, sensing_range=sensing_range)
        for _ in range(repeat):
            t0 = time.perf_counter()
            compute_cell(env, positions[i], others, density=density, sensing_range=sensing_range)
            samples.append(time.perf_counter() - t0)
    s = np.asarray(samples) * 1e3
    return {"median_ms": float(np.median(s)), "p95_ms": float(np.percentile(s, 95)),
            "samples": int(len(s))}


def bench_scenario(pb: Problem, *, repeat: int = 20, sensing_range="scenario") -> dict:
    r = pb.scenario.sensing_range if sensing_range == "scenario" else sensing_range
    pos = np.asarray(pb.scenario.agents, dtype=float)
    out = _time_cells(pb.env, pb.density, pos, r, repeat)
    out.update({"edges": pb.env.n_edges, "agents": len(pos), "sensing_range": r})
    return out


def format_report(rep: dict) -> str:
    return (f"{rep.get('scenario', '')}: {rep['edges']} edges, {rep['agents']} agents: "
            f"median {rep['median_ms']:.3f} ms, p95 {rep['p95_ms']:.3f} ms per agent-cell")


def generated_map(n_vertices: int, *, seed: int = 0, delta: float = 0.05):
    """A square with roughly n_vertices/6 hexagonal obstacles on a jittered grid."""
    rng = np.random.default_rng(seed)
    k = max(1, (n_vertices - 4) // 6)
    side = math.ceil(math.sqrt(k))
    size = 4.0 * side
    obstacles = []
    for idx in range(k):
        gx, gy = divmod(idx, side)
        c = np.array([2.0 + 4.0 * gx, 2.0 + 4.0 * gy]) + rng.uniform(-0.6, 0.6, 2)
        rad = rng.uniform(0.4, 1.0)
        a0 = rng.uniform(0, math.pi)
        ang = a0 + np.arange(6) * math.pi / 3
        obstacles.append(np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)], 1))
    boundary = [[0, 0], [size, 0], [size, size], [0, size]]
    region = check_region(boundary, obstacles)
    env = build_environment(region.exterior.coords, [h.coords for h in region.interiors],
                            delta=delta, arc_segments=1)
    # agents in the channels between obstacles
    agents = []
    while len(agents) < 8:
        q = rng.uniform(0, size, 2)
        q = np.floor(q / 4.0) * 4.0 + 4.0  # grid corners lie in the channels
        q = np.minimum(q, size - 0.5)
        if env.distance_to_free(q[None])[0] == 0 and not any(np.all(q == a) for a in agents):
            agents.append(q)
    return env, np.asarray(agents)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    from viscover.geometry import Density

    report = {"scenes": [], "generated": [], "arc_resolution": [], "range": []}
    for path in sorted(glob.glob("scenarios/*.json")):
        rep = bench_scenario(load_scenario(path), repeat=args.repeat)
        rep["scenario"] = path
        report["scenes"].append(rep)
        print(format_report(rep), flush=True)
    uni = Density.uniform()
    for n in (100, 1000, 10000):
        env, agents = generated_map(n)
        rep = _time_cells(env, uni, agents, None, max(2, args.repeat // (1 + n // 2000)))
        rep["edges"] = env.n_edges
        report["generated"].append(rep)
        print(f"generated map: {env.n_edges} edges: median {rep['median_ms']:.3f} ms, "
              f"p95 {rep['p95_ms']:.3f} ms", flush=True)
    g = report["generated"]
    x = np.log([r["edges"] for r in g])
    y = np.log([r["median_ms"] for r in g])
    slope = float(np.polyfit(x, y, 1)[0])
    report["growth_exponent"] = slope
    print(f"fitted growth exponent (time ~ n^a): a = {slope:.2f}  (n log n fits a ~ 1.1)")
    pb = load_scenario("scenarios/scene_b.json")
    base_ms = None
    for q in (1, 2, 4, 8, 16, 32):
        data = pb.scenario.model_copy(update={"arc_segments": q})
        from viscover.control.problem import prepare

        pq = prepare(data)
        rep = bench_scenario(pq, repeat=args.repeat)
        loss = pq.scenario.delta * (1 / math.cos(math.pi / (4 * q)) - 1)
        rep.update({"arc_segments": q, "clearance_lost": loss})
        base_ms = base_ms or rep["median_ms"]
        report["arc_resolution"].append(rep)
        print(f"scene_b arc_segments={q:>2}: {rep['edges']:>4} edges, median "
              f"{rep['median_ms']:.3f} ms ({rep['median_ms'] / base_ms:.2f}x q=1), "
              f"straight-edge clearance given up {loss:.2e}", flush=True)
    env, agents = generated_map(1000)
    unlimited = _time_cells(env, uni, agents, None, args.repeat)["median_ms"]
    for r in (16.0, 8.0, 4.0, 2.0, 1.0):
        rep = _time_cells(env, uni, agents, r, args.repeat)
        rep["sensing_range"] = r
        report["range"].append(rep)
        print(f"1000-vertex map, r={r:>4}: median {rep['median_ms']:.3f} ms "
              f"({rep['median_ms'] / unlimited:.2f}x unlimited)", flush=True)
    if args.json:
        print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
