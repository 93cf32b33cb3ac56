"""Compute time per agent-step of each controller, and what each agent sends (Table I).

``python -m viscover.benchmarks.bench_controllers [SCENE ...] [--steps N] [--repeat K]``
runs vlvc for N steps from the scenario's start (default 0: the start itself) and times,
at that configuration, every agent's work for one tick under each controller:

* vlvc, lloyd, projected: :func:`control.law.control` (cell and step);
* exact: both phases, the agent's cell and its bisector pieces, then its local gradient
  from the pieces it received and the step (projection included);
* lu: the agent's view, its partition region from the views it received, the target and
  the planned path (the visibility graph is built once per environment, not timed; the
  VLVC the command carries for H_vis is not timed either).

Also the bytes each agent sends beyond its position, as compact JSON: exact, its bisector
pieces (one message per neighbour it borders); lu, its view (to every agent whose view
overlaps its own). Medians over agents and repetitions; prints, asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

__all__ = ["bench_controllers", "main"]


def _median_ms(fn, repeat: int) -> float:
    fn()
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples) * 1e3)


def bench_controllers(pb, positions, *, repeat: int = 5) -> dict:
    """ms per agent-step for each controller at ``positions``, and bytes sent per agent."""
    from viscover.control.exact import exact_command
    from viscover.control.law import control
    from viscover.control.lu import (agent_view, lu_command, region_target, shortest_path,
                                     visibility_graph, visibility_partition)
    from viscover.geometry import compute_cell
    from viscover.geometry.gradient import bisector_pieces

    scn = pb.scenario
    env, dens, r = pb.env, pb.density, scn.sensing_range
    pos = np.asarray(positions, dtype=float)
    n = len(pos)
    others = [np.delete(pos, i, axis=0) for i in range(n)]
    out: dict = {"agents": n, "edges": env.n_edges}
    for ctl in ("vlvc", "lloyd", "projected"):
        out[ctl] = float(np.median([_median_ms(lambda i=i: control(
            env, pos[i], others[i], density=dens, gain=scn.gain, dt=scn.dt, sensing_range=r,
            controller=ctl), repeat) for i in range(n)]))
    # exact: phase 1 (cell, pieces), then phase 2 (gradient from what arrived, step)
    cells = [compute_cell(env, pos[i], others[i], density=dens, sensing_range=r)
             for i in range(n)]
    sent = [bisector_pieces(c) for c in cells]
    inbox = [[] for _ in range(n)]
    for j, msgs in enumerate(sent):
        for k, m in msgs.items():
            inbox[k if k < j else k + 1].append(m)
    phase1 = [_median_ms(lambda i=i: bisector_pieces(compute_cell(
        env, pos[i], others[i], density=dens, sensing_range=r)), repeat) for i in range(n)]
    phase2 = [_median_ms(lambda i=i: exact_command(
        env, cells[i], others[i], inbox[i], density=dens, penalty=pb.penalty, gain=scn.gain,
        dt=scn.dt), repeat) for i in range(n)]
    out["exact"] = float(np.median(np.add(phase1, phase2)))
    out["exact_bytes_sent"] = float(np.median([sum(m.nbytes for m in s.values()) for s in sent]))
    # lu
    graph = visibility_graph(env)
    views = [agent_view(env, p, sensing_range=r) for p in pos]
    got = [[views[j] for j in range(n) if j != i and views[j].shape.intersects(views[i].shape)]
           for i in range(n)]

    def lu_tick(i):
        view = agent_view(env, pos[i], sensing_range=r)
        reg = visibility_partition(env, view, got[i])
        _, target = region_target(env, pos[i], reg, density=dens)
        shortest_path(env, pos[i], target, graph=graph)

    out["lu"] = float(np.median([_median_ms(lambda i=i: lu_tick(i), repeat) for i in range(n)]))
    receivers = [sum(1 for i in range(n) if views[j] in got[i]) for j in range(n)]
    out["lu_bytes_sent"] = float(np.median([views[j].nbytes * receivers[j] for j in range(n)]))
    cmds = [lu_command(env, cells[i], views[i], got[i], density=dens, gain=scn.gain, dt=scn.dt,
                       graph=graph) for i in range(n)]
    out["lu_bent_paths"] = int(sum(len(c.path) > 2 for c in cmds))
    return out


def main(argv=None) -> int:
    from viscover.control.problem import load_scenario
    from viscover.worldsim.simulate import simulate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", default=["scene_a", "scene_b", "scene_b_range",
                                                  "scene_c", "office", "forest"])
    ap.add_argument("--steps", type=int, default=0, help="vlvc steps before timing")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    rows = {}
    for name in args.scenes:
        pb = load_scenario(name)
        pos = (simulate(pb, steps=args.steps).positions[-1] if args.steps
               else np.asarray(pb.scenario.agents, float))
        rows[name] = bench_controllers(pb, pos, repeat=args.repeat)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    ctls = ("vlvc", "lloyd", "projected", "exact", "lu")
    print(f"{'scene':<14}{'N':>3}{'edges':>6}" + "".join(f"{c:>10}" for c in ctls)
          + f"{'exact B':>9}{'lu B':>8}   (ms per agent-step; median bytes sent per agent)")
    for name, r in rows.items():
        print(f"{name:<14}{r['agents']:>3}{r['edges']:>6}"
              + "".join(f"{r[c]:>10.3f}" for c in ctls)
              + f"{r['exact_bytes_sent']:>9.0f}{r['lu_bytes_sent']:>8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
