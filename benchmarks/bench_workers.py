"""Both cores in process: ``viscover simulate`` on 1 worker against W, on one big scene.

``viscover bench workers [--agents 1024] [--steps 30] [--runs 3] [--workers W]`` (or
``make bench-workers``) builds a generated square swarm (``tools.scenegen``, 4 area
units per agent, seed 1) and runs ``simulate`` on it with ``workers=1`` and with
``workers=W`` (default: the machine's cores), alternately, ``--runs`` times each. It
prints per pair the two wall times and their ratio, then the medians: of the pairs'
ratios for whole runs (start-up and the last step's full cells included) and for the
median step (steady state). Pairs, not two medians of separate series, because the
speed of a shared machine drifts by up to 1.6x within a minute (measured here: the same
1,024 cells took 358-594 ms of CPU); a pair's two runs see nearly the same machine.

The issue's target: on a 1,024-agent scene, 2 workers at least 1.7x faster than 1.
Printed, never asserted.
"""

from __future__ import annotations

import statistics
import time

__all__ = ["bench_workers", "format_rows"]


def _timed_run(problem, steps: int, workers: int) -> tuple[float, float]:
    """(wall seconds of the whole run, median seconds of a step after the first)."""
    from viscover.worldsim.simulate import simulate

    marks: list[float] = []
    t0 = time.perf_counter()
    simulate(problem, steps=steps, workers=workers,
             progress=lambda t, err: marks.append(time.perf_counter()))
    wall = time.perf_counter() - t0
    steps_s = [b - a for a, b in zip(marks, marks[1:])]
    return wall, statistics.median(steps_s) if steps_s else wall


def bench_workers(n: int = 1024, steps: int = 30, runs: int = 3, workers: int | None = None,
                  *, out=print) -> dict:
    """Alternating runs on 1 and ``workers`` processes; see the module docstring."""
    from viscover.control.pool import default_workers
    from viscover.control.problem import parse_scenario
    from viscover.tools.scenegen import swarm_scenario

    w = default_workers() if workers is None else workers
    d = swarm_scenario(n, layout="square", seed=1)
    d["tolerance"] = 1e-12  # run all the steps
    pb = parse_scenario(d)
    _timed_run(pb, 1, 1)  # the first cells of a process build the lazy caches: not timed
    pairs = []
    for k in range(runs):
        order = (1, w) if k % 2 == 0 else (w, 1)  # who goes first alternates
        got = {}
        for nw in order:
            got[nw] = _timed_run(pb, steps, nw)
        (a_wall, a_step), (b_wall, b_step) = got[1], got[w]
        pairs.append({"one_s": a_wall, "many_s": b_wall, "one_step_s": a_step,
                      "many_step_s": b_step, "ratio": a_wall / b_wall,
                      "step_ratio": a_step / b_step})
        out(f"  pair {k + 1}/{runs}: 1 worker {a_wall:.2f} s (step {a_step * 1e3:.0f} ms), "
            f"{w} workers {b_wall:.2f} s (step {b_step * 1e3:.0f} ms): "
            f"{a_wall / b_wall:.2f}x, step {a_step / b_step:.2f}x")
    return {"agents": n, "edges": pb.env.n_edges,
            "steps": steps, "workers": w, "pairs": pairs,
            "ratio": statistics.median(p["ratio"] for p in pairs),
            "step_ratio": statistics.median(p["step_ratio"] for p in pairs)}


def format_rows(rep: dict) -> list[str]:
    w = rep["workers"]
    lines = [f"N={rep['agents']} ({rep['edges']:,} Q_delta edges), {rep['steps']} steps, {len(rep['pairs'])} pairs: {w} workers "
             f"against 1, median of the pairs' ratios: whole run {rep['ratio']:.2f}x, "
             f"median step {rep['step_ratio']:.2f}x "
             f"(range {min(p['step_ratio'] for p in rep['pairs']):.2f}-"
             f"{max(p['step_ratio'] for p in rep['pairs']):.2f}x)"]
    if w == 2 and rep["agents"] >= 1024:
        x = rep["step_ratio"]
        lines.append(f"target: 2 workers >= 1.7x faster than 1 at 1,024 agents (median step): "
                     f"{x:.2f}x, {'met' if x >= 1.7 else 'MISSED'}")
    return lines
