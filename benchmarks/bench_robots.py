"""From points to robots, measured: limits and unicycles, contacts and the barrier, noise,
and a lossy network. Numbers are printed and written, never asserted.

    python -m viscover.benchmarks.bench_robots [--out out/robots] [--quick] [--workers 2]

Writes ``OUT/robots.json`` (every run's numbers) and ``OUT/robots.md`` (the tables that
``tools.robots_report.render`` makes; ``viscover paper`` can embed the same). Runs are
deterministic (seeded), so the same command gives the same numbers.

* dynamics: every shipped scene, in-process (``worldsim.simulate``, which the lockstep
  runtime equals to 1e-9: tests/test_robots.py), point robot vs speed limit vs unicycle.
* contacts: random starts (seeded; contact-free, at least 2R apart) in four scenes, with
  and without ``--safety barrier``.
* noise: sigma from 0 to delta/3 in the scenes where robots work along walls, with
  delta' = delta and with delta' = delta + noise_margin(sigma).
* loss: the in-memory transport, lockstep, p from 0 to 0.5, the three behaviours an
  agent can have after a loss (query, justified, broadcast-hold).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "measure_all", "measure_dynamics", "measure_contacts", "measure_noise", "measure_loss",
           "random_starts", "true_error_and_H"]

SCENES = ["scene_a_convex", "scene_a", "scene_b", "scene_b_range", "scene_c", "office", "forest"]
#: Robotarium's GRITSbots: 0.2 m/s, and the si_to_uni mapping's angular limit pi rad/s
VMAX, WMAX = 0.2, math.pi


def true_error_and_H(pb, points):
    """max |c - p| and H_vis (eq. 7) of the paper's problem (true delta) at ``points``,
    computed centrally: the same yardstick for every robot model."""
    from viscover.geometry.objective import coverage_cost, free_space_mass
    from viscover.worldsim.simulate import step_all

    cmds = step_all(pb, np.asarray(points, float), hold_outside=True)
    err = max((c.error for c in cmds if c is not None), default=0.0)
    H = coverage_cost([c.cell for c in cmds if c is not None], penalty=pb.penalty,
                      total_mass=free_space_mass(pb.env, pb.density))
    return float(err), float(H)


def _ctrl(res):
    return res.controlled[-1] if res.controlled else res.positions[-1]


def _dyn_job(pb, item):
    from viscover.control.robot import RobotModel
    from viscover.worldsim.simulate import simulate

    label, kw = item
    rb = RobotModel(**kw)
    t0 = time.perf_counter()
    res = simulate(pb, robot=rb)
    err, H = true_error_and_H(pb, _ctrl(res))
    return {"scene": pb.scenario.name, "model": label, "ticks": res.steps,
            "converged": res.converged, "final_error": err, "H_vis": H,
            "violations": res.violations, "min_clearance": float(pb.env.clearance(
                np.concatenate(res.positions)).min()), "s": time.perf_counter() - t0}


MODELS = [("point", {}), (f"point, vmax {VMAX}", {"vmax": VMAX}),
          ("unicycle", {"dynamics": "unicycle"}),
          (f"unicycle, vmax {VMAX}, wmax pi", {"dynamics": "unicycle", "vmax": VMAX, "wmax": WMAX})]


def _pool_map(pb, fn, items, workers):
    from viscover.control.pool import WorkerPool

    pool = WorkerPool(pb, workers)
    try:
        return pool.map(fn, items)
    finally:
        pool.close()


def measure_dynamics(scenes=SCENES, *, workers=1) -> list[dict]:
    from viscover.control.problem import load_scenario

    rows = []
    for scene in scenes:
        rows += _pool_map(load_scenario(scene), _dyn_job, MODELS, workers)
    return rows


def random_starts(pb, n: int, *, seed: int, separation: float, tries: int = 100_000):
    """``n`` points uniform in Q_delta (inside the polygon and the true Q_delta), pairwise
    at least ``separation`` apart: a contact-free random start. Deterministic for a seed."""
    rng = np.random.default_rng(seed)
    minx, miny, maxx, maxy = pb.env.free.bounds
    pts = []
    for _ in range(tries):
        q = rng.uniform([minx, miny], [maxx, maxy])
        if pb.env.distance_to_free(q[None])[0] > 0 or not pb.env.in_true_free_space(q[None])[0]:
            continue
        if all(math.dist(q, r) >= separation for r in pts):
            pts.append(q)
            if len(pts) == n:
                return np.array(pts)
    raise RuntimeError(f"could not place {n} robots {separation} apart in {pb.scenario.name}")


def _contact_job(pb, item):
    from viscover.control.robot import RobotModel
    from viscover.worldsim.simulate import simulate

    n, seed, safety = item
    start = random_starts(pb, n, seed=seed, separation=2 * pb.scenario.delta)
    res = simulate(pb, positions=start, robot=RobotModel(safety=safety))
    err, H = true_error_and_H(pb, res.positions[-1])
    return {"scene": pb.scenario.name, "agents": n, "seed": seed, "safety": safety,
            "ticks": res.steps, "converged": res.converged, "contacts": res.contacts,
            "touched": res.contacts > 0, "min_separation": float(min(res.min_separation)),
            "barrier_acts": res.barrier_acts, "final_error": err, "H_vis": H,
            "violations": res.violations}


#: Six robots in a 4 x 4 room drawn to a narrow peak (variance 0.02): their centroids end
#: closer than 2R, so contacts are the rule, not the exception.
CROWD = {"name": "crowd", "boundary": [[0, 0], [4, 0], [4, 4], [0, 4]], "obstacles": [],
         "delta": 0.15, "agents": [[0.5, 0.5], [3.5, 0.5], [0.5, 3.5], [3.5, 3.5], [2.0, 0.4],
                                   [0.4, 2.0]],
         "gain": 1.0, "dt": 0.1, "max_steps": 600,
         "density": {"kind": "gaussian_mixture", "base": 0.0001, "components": [
             {"mean": [2.0, 2.0], "variance": [0.02, 0.02], "peak": 10.0}]}}
CONTACT_SCENES = [("scene_a", 16), ("office", 8), ("forest", 10), ("scene_b_range", 12),
                  ("crowd", 6)]


def _problem(scene):
    from viscover.control.problem import load_scenario, parse_scenario

    return parse_scenario(CROWD) if scene == "crowd" else load_scenario(scene)


def measure_contacts(scenes=CONTACT_SCENES, *, starts: int = 10, workers=1) -> list[dict]:
    rows = []
    for scene, n in scenes:
        items = [(n, seed, safety) for seed in range(starts) for safety in ("none", "barrier")]
        rows += _pool_map(_problem(scene), _contact_job, items, workers)
    return rows


def _noise_job(pb, item):
    from viscover.control.robot import RobotModel, agent_problem, noise_margin
    from viscover.worldsim.simulate import simulate

    sigma, seed, use_margin, steps = item
    margin = noise_margin(sigma, agents=len(pb.scenario.agents), ticks=steps + 1, risk=1e-3) \
        if (use_margin and sigma > 0) else 0.0
    rb = RobotModel(position_noise=sigma, noise_seed=seed, delta_margin=margin)
    res = simulate(pb, robot=rb, steps=steps)
    # the true configuration's error in the problem the agents solve (Q_delta'), every 5 ticks
    plan = agent_problem(pb, margin)
    start = np.asarray(pb.scenario.agents, float)
    stuck = int((~plan.env.in_true_free_space(start) | (plan.env.distance_to_free(start) > 0)).sum())
    samples = list(range(0, len(res.positions), 5))
    errs = [true_error_and_H(plan, res.positions[t])[0] for t in samples]
    settle = next((t for t, e in zip(samples, errs) if e < max(pb.scenario.tolerance, 0.02)), None)
    err, H = true_error_and_H(pb, res.positions[-1])
    return {"scene": pb.scenario.name, "sigma": sigma, "seed": seed, "margin": margin,
            "starts_outside": stuck,
            "ticks_to_0.02": settle, "final_error": err,
            "late_error": float(np.mean(errs[-10:])), "H_vis": H,
            "violations": res.violations, "min_clearance": float(pb.env.clearance(
                np.concatenate(res.positions)).min())}


SIGMAS = [0.0, 0.005, 0.01, 0.02, 0.05]


def measure_noise(scenes=("scene_c", "forest"), *, seeds=3, steps=600, workers=1) -> list[dict]:
    from viscover.control.problem import load_scenario

    rows = []
    for scene in scenes:
        items = [(s, seed, m, steps) for s in SIGMAS for seed in range(seeds)
                 for m in ((False, True) if s > 0 else (False,))]
        rows += _pool_map(load_scenario(scene), _noise_job, items, workers)
    return rows


def _memory_opts(scene, **kw):
    from viscover.tools.launcher import RunOptions

    return RunOptions(scenario=scene, transport="memory", **kw)


LOSSES = [0.0, 0.05, 0.1, 0.2, 0.3, 0.5]


def _deviation(a, b) -> float:
    """The largest distance between two trajectories over their common ticks, and inf
    when one ran longer (they ended at different ticks)."""
    n = min(len(a), len(b))
    d = float(np.abs(np.asarray(a[:n]) - np.asarray(b[:n])).max()) if n else 0.0
    return d if len(a) == len(b) else max(d, math.inf)
POLICIES = [("query", {}), ("justified", {"on_loss": "justified"}),
            ("broadcast, hold", {"comm": "broadcast"})]


def measure_loss(scenes=("scene_b", "office"), *, seed=1, delay=0.0) -> list[dict]:
    from viscover.control.problem import load_scenario
    from viscover.control.robot import NetFaults
    from viscover.tools.inmemory import run_in_memory

    rows = []
    for scene in scenes:
        pb = load_scenario(scene)
        base = run_in_memory(_memory_opts(scene), workers=1)
        for label, kw in POLICIES:
            for p in LOSSES:
                s = run_in_memory(_memory_opts(scene, faults=NetFaults(loss=p, delay=delay,
                                                                       seed=seed), **kw),
                                  workers=1)
                per = [a for a in s["agents"].values() if a]
                agent_ticks = len(pb.scenario.agents) * (s["ticks"] + 1)
                err, H = true_error_and_H(pb, s["final_positions"])
                rows.append({
                    "scene": scene, "policy": label, "loss": p, "ticks": s["ticks"],
                    "converged": s["converged"], "final_error": err, "H_vis": H,
                    "same_as_lossless": s["trajectory"] == base["trajectory"],
                    "deviation_from_lossless": _deviation(base["trajectory"], s["trajectory"]),
                    "lost": (s.get("faults") or {}).get("lost", 0),
                    "uncertified_cells": sum(a["uncertified_cells"] for a in per) / agent_ticks,
                    "uncertified_commands": s["uncertified_commands"] / agent_ticks,
                    "held": sum(a["held"] for a in per), "shrunk": sum(a["shrunk"] for a in per),
                    "timeouts": sum(a["tick_timeouts"] for a in per) / agent_ticks,
                    "queries_per_agent_tick": sum(a["queries"] for a in per) / agent_ticks,
                    "virtual_s_per_tick": s["virtual_time_s"] / (s["ticks"] + 1),
                    "violations": s["violations"], "contacts": s["contacts"]})
    return rows


def measure_all(*, quick: bool = False, workers: int = 1) -> dict:
    """Every table's rows, as ``robots.json`` holds them; ``tools.robots_report.render``
    makes the markdown (what ``viscover paper`` can call to add the robots section)."""
    q = quick
    return {
        "dynamics": measure_dynamics(["scene_a", "scene_b"] if q else SCENES, workers=workers),
        "contacts": measure_contacts(CONTACT_SCENES[-2:] if q else CONTACT_SCENES,
                                     starts=3 if q else 10, workers=workers),
        "noise": measure_noise(("scene_c",) if q else ("scene_c", "forest"),
                               seeds=1 if q else 3, steps=300 if q else 600, workers=workers),
        "loss": measure_loss(("scene_b",) if q else ("scene_b", "office")),
    }


def main(argv=None) -> int:
    from viscover.control.pool import default_workers
    from viscover.tools.robots_report import render

    ap = argparse.ArgumentParser(prog="bench_robots", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/robots")
    ap.add_argument("--quick", action="store_true", help="two scenes, fewer starts and seeds")
    ap.add_argument("--workers", type=int, default=default_workers())
    ap.add_argument("--log-level", default="ERROR")
    ap.add_argument("--only", choices=["dynamics", "contacts", "noise", "loss"],
                    help="measure one table again and merge it into OUT/robots.json")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level)
    logging.getLogger("agentd").setLevel(logging.ERROR)  # every lost message is a timeout
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    q = args.quick
    if args.only:
        res = json.loads((out / "robots.json").read_text())
        fn = {"dynamics": lambda: measure_dynamics(workers=args.workers),
              "contacts": lambda: measure_contacts(workers=args.workers),
              "noise": lambda: measure_noise(workers=args.workers),
              "loss": lambda: measure_loss()}[args.only]
        res[args.only] = fn()
        res["seconds_" + args.only] = time.perf_counter() - t0
        (out / "robots.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
        (out / "robots.md").write_text(render(res))
        print(render(res))
        return 0
    res = measure_all(quick=q, workers=args.workers)
    res["seconds"] = time.perf_counter() - t0
    (out / "robots.json").write_text(json.dumps(res, indent=1, default=float) + "\n")
    (out / "robots.md").write_text(render(res))
    print(render(res))
    print(f"wrote {out / 'robots.json'} and {out / 'robots.md'} in {res['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
