"""The ``viscover`` command line: validate, cells, simulate, bench, run, replay, commload.

Every user error (bad scenario, bad positions file, unwritable output) is one line on
stderr and exit status 2; no traceback, and no output file is left half-written.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from viscover.tools.inputs import load_positions as _positions
from viscover.tools.inputs import load_problem as _load

__all__ = ["main", "build_parser"]

log = logging.getLogger("viscover")


def cmd_validate(args) -> int:
    pb = _load(args.scenario)
    s = pb.scenario
    env = pb.env
    print(f"{args.scenario}: ok")
    print(f"  name          {s.name}")
    print(f"  environment   {len(s.boundary)}-gon boundary, {len(s.obstacles)} obstacles, "
          f"area {env.region.area:.4g}")
    print(f"  Q_delta       delta={s.delta}, {len(env.components)} component(s), "
          f"{env.n_edges} edges, area {env.free.area:.4g} (arc segments {s.arc_segments}/quarter)")
    print(f"  agents        {len(s.agents)}")
    print(f"  sensing range {s.sensing_range if s.sensing_range is not None else 'unlimited'}")
    print(f"  density       {s.density.kind}")
    print(f"  control       gain={s.gain}, dt={s.dt}, penalty D={pb.penalty:.4g}")
    return 0


def cells_report(pb, pos) -> dict:
    from viscover.geometry.objective import coverage_cost, free_space_mass
    from viscover.worldsim.simulate import step_all

    cmds = step_all(pb, pos)
    agents = []
    for i, c in enumerate(cmds):
        others = [j for j in range(len(pos)) if j != i]
        agents.append({
            "id": i,
            "position": pos[i].tolist(),
            "area": c.cell.area,
            "mass": c.cell.mass,
            "centroid": c.centroid.tolist(),
            "neighbors": [others[k] for k in c.cell.neighbor_index],
            "rho": c.cell.rho,
        })
    total = free_space_mass(pb.env, pb.density)
    H = coverage_cost([c.cell for c in cmds], penalty=pb.penalty, total_mass=total)
    return {"scenario": pb.scenario.name, "agents": agents, "H_vis": H,
            "free_space_mass": total, "penalty_D": pb.penalty}


def cmd_cells(args) -> int:
    pb = _load(args.scenario)
    pos = _positions(args.positions, pb) if args.positions else np.asarray(pb.scenario.agents, float)
    rep = cells_report(pb, pos)
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print(f"{'id':>3} {'area':>9} {'mass':>9} {'centroid':>22} {'rho':>7}  neighbors")
        for a in rep["agents"]:
            c = a["centroid"]
            print(f"{a['id']:>3} {a['area']:9.4f} {a['mass']:9.4f} "
                  f"({c[0]:9.4f}, {c[1]:9.4f}) {a['rho']:7.3f}  {a['neighbors']}")
        print(f"H_vis = {rep['H_vis']:.6g}")
    return 0


def _progress(total: int, desc: str, enabled: bool):
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="step", file=sys.stderr, leave=False)

    def update(t, err):
        bar.n = t
        bar.set_postfix_str(f"max|c-p|={err:.2e}", refresh=False)
        bar.refresh()

    return update, bar.close


def cmd_simulate(args) -> int:
    from viscover.tools.fileio import atomic_output, atomic_write_json
    from viscover.worldsim.simulate import simulate

    from viscover.control.options import OptionError
    from viscover.control.robot import robot_model_from_args
    from viscover.tools.fileio import CliError

    pb = _load(args.scenario)
    try:
        robot = robot_model_from_args(args)
    except OptionError as exc:
        raise CliError(str(exc)) from None
    steps = args.steps if args.steps is not None else pb.scenario.max_steps
    show = sys.stderr.isatty() and not args.quiet
    update, close = _progress(steps, pb.scenario.name, show)
    try:
        res = simulate(pb, steps=steps, progress=update, controller=args.controller,
                       workers=args.workers, robot=robot)
    except (OptionError, ValueError) as exc:
        raise CliError(str(exc)) from None
    finally:
        close()
    out = res.to_json()
    out["scenario"] = pb.scenario.name
    if args.out:
        atomic_write_json(args.out, out)
    if args.plot:
        from viscover.tools.plot import plot_run

        atomic_output(args.plot, lambda tmp: plot_run(
            pb.env, res.positions, [c.cell for c in res.final_commands], res.H_vis, tmp,
            title=f"{pb.scenario.name}: {res.steps} steps, "
                  f"{'converged' if res.converged else 'not converged'}",
            sensing_range=pb.scenario.sensing_range))
    status = "converged" if res.converged else "did not converge"
    print(f"{pb.scenario.name}: {status} after {res.steps} steps; max|c-p|={res.errors[-1]:.3g}; "
          f"H_vis {res.H_vis[0]:.6g} -> {res.H_vis[-1]:.6g}; violations {res.violations}; "
          f"collisions {res.collisions}"
          + (f"; projections {res.projections}" if args.controller == "exact" else "")
          + (f"; least robot distance {min(res.min_separation):.4g}, contacts {res.contacts}"
             if res.min_separation else "")
          + (f"; barrier acted {res.barrier_acts}x" if robot.safety == "barrier" else ""))
    return 0


def cmd_bench(args) -> int:
    from viscover.benchmarks import bench_cells

    if args.what == "cells":
        rep = bench_cells.bench_scenario(_load(args.scenario), repeat=args.repeat)
        rep["scenario"] = args.scenario
        if args.json:
            print(json.dumps(rep, indent=1))
        else:
            print(bench_cells.format_report(rep))
        return 0
    if args.what == "swarm":
        from viscover.benchmarks import bench_swarm

        ns = [int(x) for x in (args.agents or "64,256,1024").split(",")]
        rows = bench_swarm.run_bench(ns, args.steps, workers=args.workers,
                                     sensing_range=args.sensing_range)
        if args.json:
            print(json.dumps(rows, indent=1))
        return 0
    from viscover.benchmarks import bench_run

    if args.agents is None:
        args.agents = "4,8,16,32"
    return bench_run.main(args)


def _workers_arg(text):
    from viscover.control.pool import check_workers

    try:
        return check_workers(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _version() -> str:
    from viscover import __version__

    return __version__


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="viscover",
        description="Distributed coverage control on visibility-limited Voronoi cells "
                    "(Voronoi cell ∩ visibility polygon in the delta-contracted environment).")
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    p.add_argument("--log-level", default="WARNING",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="logging verbosity")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    v = sub.add_parser("validate", help="check a scenario file and summarise it",
                       description="Check a scenario file; print a summary or one error line "
                                   "(exit 2).")
    v.add_argument("scenario", help="scenario JSON file")
    v.set_defaults(func=cmd_validate)

    c = sub.add_parser("cells", help="every agent's VLVC: area, mass, centroid, neighbours, rho",
                       description="Compute each agent's visibility-limited Voronoi cell at the "
                                   "scenario's start positions (or POS.json) and H_vis.")
    c.add_argument("scenario")
    c.add_argument("--positions", metavar="POS.json",
                   help="JSON list of [x, y], one per agent (default: the scenario's agents)")
    c.add_argument("--json", action="store_true", help="print JSON instead of a table")
    c.set_defaults(func=cmd_cells)

    s = sub.add_parser("simulate", help="in-process run of the control law (no network)",
                       description="Integrate p' = k (c* - p) until max |c* - p| < tolerance "
                                   "or --steps steps; check Theorem 1 at every step.")
    s.add_argument("scenario")
    s.add_argument("--steps", type=int, metavar="N", help="step limit (default: max_steps)")
    s.add_argument("--out", metavar="RUN.json", help="write positions, H_vis, convergence")
    s.add_argument("--plot", metavar="RUN.png", help="draw trajectories, final cells and H_vis")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--workers", type=_workers_arg, default=None, metavar="W",
                   help="compute each step's cells on W processes (default: the machine's "
                        "cores); the result is the same bit for bit as with 1")
    s.add_argument("--controller", choices=["vlvc", "lloyd", "projected", "exact", "lu"],
                   default="vlvc",
                   help="vlvc: this paper (default); lloyd, projected: Table I baselines; "
                        "exact: exact-gradient descent (after Marier et al.); lu: visibility "
                        "partition + path planner (after Lu et al.)")
    from viscover.control.robot import add_robot_arguments

    add_robot_arguments(s, role="simulate")
    s.set_defaults(func=cmd_simulate)

    b = sub.add_parser("bench", help="benchmarks (printed, never asserted)",
                       description="'bench cells SCENARIO': time per agent-cell. "
                                   "'bench run': distributed vs in-process steps per second, "
                                   "an agent's CPU per tick, the bus's floor. "
                                   "'bench swarm': the cores at N = 64..1,024 in memory: "
                                   "messages and queries per agent-tick, wall time, memory.")
    b.add_argument("what", choices=["cells", "run", "swarm"])
    b.add_argument("scenario", nargs="?", default="scene_b")
    b.add_argument("--repeat", type=int, default=20, metavar="N", help="bench cells: timing repetitions")
    b.add_argument("--json", action="store_true")
    b.add_argument("--agents", default=None,
                   help="agent counts (bench run: 4,8,16,32; bench swarm: 64,256,1024)")
    b.add_argument("--steps", type=int, default=30, help="bench run, swarm: ticks per run")
    b.add_argument("--workers", type=_workers_arg, default=None, metavar="W",
                   help="bench swarm: cell jobs on W processes (default: the cores)")
    b.add_argument("--range", type=float, default=None, dest="sensing_range",
                   help="bench swarm: sensing range r (default unlimited)")
    b.add_argument("--runs", type=int, default=3, metavar="K",
                   help="bench run: runs per N; speeds are their medians (default 3)")
    b.add_argument("--auth", choices=["both", "agent", "run", "off"], default="both",
                   help="bench run: message authentication of the runs; both = per-agent keys "
                        "and --insecure, side by side (default)")
    b.set_defaults(func=cmd_bench)

    from viscover.tools import export, grad_cli, keys_cli, log_cli, paper, run_cli, sweep

    run_cli.add_commands(sub)
    keys_cli.add_commands(sub)
    log_cli.add_commands(sub)
    paper.add_commands(sub)
    grad_cli.add_commands(sub)
    export.add_commands(sub)
    sweep.add_commands(sub)
    return p


def main(argv=None) -> int:
    from viscover.control.problem import ScenarioError
    from viscover.tools.fileio import CliError, OutputError

    parser = build_parser()
    args = parser.parse_args(argv)
    import signal

    def _terminate(signum, frame):  # SIGTERM takes the same clean path as Ctrl-C
        raise KeyboardInterrupt

    if threading_is_main():
        signal.signal(signal.SIGTERM, _terminate)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return int(args.func(args) or 0)
    except (ScenarioError, CliError, OutputError) as exc:
        print(f"viscover: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("viscover: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


def threading_is_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":
    sys.exit(main())
