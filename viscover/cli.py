"""The ``viscover`` command line: validate, cells, simulate, bench, run, replay, commload.

One error path (:func:`main`, through ``control.cliargs.guarded``): every value is
checked before anything starts (the types of ``control.cliargs`` on every option, then
each command's own checks); a user error (bad scenario, bad positions file, unwritable
output, an output onto an input) is one line on stderr and exit status 2; Ctrl-C is one
line and 130; anything unexpected is one line and 1 (``--debug`` for the traceback). No
traceback otherwise, and no output file is left half-written.

Nothing heavy is imported at module level: a Ctrl-C while ``viscover`` starts lands in
:func:`main`'s error path, not in an import.
"""

from __future__ import annotations

import json
import sys

__all__ = ["main", "build_parser"]


def _load(path):
    from viscover.tools.inputs import load_problem

    return load_problem(path)


def _positions(path, problem):
    from viscover.tools.inputs import load_positions

    return load_positions(path, problem)


def validate_report(path, pb) -> dict:
    """What ``viscover validate --json`` prints for a valid scenario."""
    s, env = pb.scenario, pb.env
    return {"scenario": str(path), "ok": True, "name": s.name,
            "boundary_vertices": len(s.boundary), "obstacles": len(s.obstacles),
            "area": env.region.area, "delta": s.delta, "q_delta_components": len(env.components),
            "q_delta_edges": env.n_edges, "q_delta_area": env.free.area,
            "arc_segments": s.arc_segments, "agents": len(s.agents),
            "sensing_range": s.sensing_range, "density": s.density.kind, "gain": s.gain,
            "dt": s.dt, "penalty_D": pb.penalty}


def cmd_validate(args) -> int:
    pb = _load(args.scenario)
    s = pb.scenario
    env = pb.env
    if args.json:
        print(json.dumps(validate_report(args.scenario, pb), indent=1))
        return 0
    print(f"{args.scenario}: ok")
    print(f"  name          {s.name}")
    print(f"  environment   {len(s.boundary)}-gon boundary, {len(s.obstacles)} obstacles, "
          f"area {env.region.area:.4g}")
    print(f"  Q_delta       delta={s.delta}, {len(env.components)} component(s), "
          f"{env.n_edges} edges, area {env.free.area:.4g} (arc segments {s.arc_segments}/quarter; "
          f"walls offset by {env.offset / s.delta:.4g} delta, so that the arcs' chords keep delta)")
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
    import numpy as np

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
    from viscover.control.robot import agent_problem, check_robot_on_map, robot_model_from_args
    from viscover.tools.fileio import CliError

    pb = _load(args.scenario)
    try:
        robot = robot_model_from_args(args)
        check_robot_on_map(agent_problem(pb, robot.agent_margin), pb, robot)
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


def _to_stderr(line: str) -> None:
    """Progress lines where ``--json`` keeps stdout for the document."""
    print(line, file=sys.stderr, flush=True)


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
                                     sensing_range=args.sensing_range,
                                     out=_to_stderr if args.json else print)
        if args.json:
            print(json.dumps(rows, indent=1))
        return 0
    if args.what == "workers":
        from viscover.benchmarks import bench_workers

        from viscover.tools.fileio import CliError

        if args.workers is not None and args.workers < 2:
            raise CliError(f"--workers {args.workers}: bench workers compares 1 worker with W; "
                           "give W >= 2")

        out = _to_stderr if args.json else print
        try:
            reps = [bench_workers.bench_workers(n, args.steps, args.runs, args.workers, out=out)
                    for n in [int(x) for x in (args.agents or "1024").split(",")]]
        except ValueError as exc:  # the generator cannot build that swarm
            raise CliError(f"--agents: {exc}") from None
        for rep in reps:
            for line in bench_workers.format_rows(rep):
                out(line)
        if args.json:
            print(json.dumps(reps, indent=1))
        return 0
    from viscover.benchmarks import bench_run

    if args.agents is None:
        args.agents = "4,8,16,32"
    return bench_run.main(args)


def _version() -> str:
    from viscover import __version__

    return __version__


def build_parser():
    """The whole CLI: every command's parser, each with the common options."""
    from viscover.control import cliargs as ca

    p = ca.ArgumentParser(
        prog="viscover",
        description="Distributed coverage control on visibility-limited Voronoi cells "
                    "(Voronoi cell ∩ visibility polygon in the delta-contracted environment).",
        epilog="Errors are one line on stderr: exit status 2 for a bad value or input, 130 "
               "for Ctrl-C, 1 for anything unexpected (--debug prints its traceback).")
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    ca.add_common_arguments(p)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    scenario = ca.ScenarioFile()
    positions = ca.InputFile(text=True, what="positions")
    workers = ca.Number(integer=True, minimum=1, maximum=ca.MAX_WORKERS)

    v = sub.add_parser("validate", help="check a scenario file and summarise it",
                       description="Check a scenario file; print a summary or one error line "
                                   "(exit 2).")
    v.add_argument("scenario", type=scenario, help="scenario JSON file (or a shipped name)")
    v.add_argument("--json", action="store_true",
                   help='print the summary as JSON: {"scenario", "ok", "name", "agents", ...}')
    v.set_defaults(func=cmd_validate)

    c = sub.add_parser("cells", help="every agent's VLVC: area, mass, centroid, neighbours, rho",
                       description="Compute each agent's visibility-limited Voronoi cell at the "
                                   "scenario's start positions (or POS.json) and H_vis.")
    c.add_argument("scenario", type=scenario)
    c.add_argument("--positions", metavar="POS.json", type=positions,
                   help="JSON list of [x, y], one per agent (default: the scenario's agents)")
    c.add_argument("--json", action="store_true", help="print JSON instead of a table")
    c.set_defaults(func=cmd_cells)

    s = sub.add_parser("simulate", help="in-process run of the control law (no network)",
                       description="Integrate p' = k (c* - p) until max |c* - p| < tolerance "
                                   "or --steps steps; check Theorem 1 at every step.")
    s.add_argument("scenario", type=scenario)
    s.add_argument("--steps", type=ca.positive_int, metavar="N",
                   help="step limit, >= 1 (default: max_steps)")
    s.add_argument("--out", metavar="RUN.json", type=ca.OutputFile(),
                   help="write positions, H_vis, convergence")
    s.add_argument("--plot", metavar="RUN.png", type=ca.OutputFile(suffixes=ca.IMAGE_SUFFIXES),
                   help="draw trajectories, final cells and H_vis")
    s.add_argument("--workers", type=workers, default=None, metavar="W",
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
                                   "messages and queries per agent-tick, wall time, memory. "
                                   "'bench workers': simulate on 1 worker against W on a "
                                   "1,024-agent swarm, in alternating pairs.")
    b.add_argument("what", choices=["cells", "run", "swarm", "workers"])
    b.add_argument("scenario", nargs="?", default="scene_b", type=scenario)
    b.add_argument("--repeat", type=ca.positive_int, default=20, metavar="N",
                   help="bench cells: timing repetitions")
    b.add_argument("--json", action="store_true")
    b.add_argument("--agents", default=None, type=ca.IntList(minimum=1),
                   help="agent counts (bench run: 4,8,16,32; bench swarm: 64,256,1024; "
                        "bench workers: 1024)")
    b.add_argument("--steps", type=ca.positive_int, default=30,
                   help="bench run, swarm, workers: ticks per run (default 30)")
    b.add_argument("--workers", type=workers, default=None, metavar="W",
                   help="bench swarm, workers: cell jobs on W processes (default: the cores)")
    b.add_argument("--range", type=ca.positive_float, default=None, dest="sensing_range",
                   help="bench swarm: sensing range r (default unlimited)")
    b.add_argument("--runs", type=ca.positive_int, default=3, metavar="K",
                   help="bench run: runs per N; speeds are their medians; bench workers: "
                        "pairs of runs (default 3)")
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
    for cmd in set(sub.choices.values()):  # every command, also those added above
        ca.add_common_arguments(cmd, sub=True)
    return p


def _run(argv) -> int:
    import logging
    import signal
    import threading

    from viscover.control import cliargs

    parser = build_parser()
    args = parser.parse_args(argv)
    cliargs.check_paths(parser, args)  # no output onto an input, before anything starts

    def _terminate(signum, frame):  # SIGTERM and SIGHUP take the same clean path as Ctrl-C
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
        signal.signal(signal.SIGHUP, _terminate)
    logging.basicConfig(level=cliargs.log_level(args),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return int(args.func(args) or 0)


def main(argv=None) -> int:
    """``viscover ARGS``: the exit status (0 ok, 2 a user error, 130 Ctrl-C, 1 a bug)."""
    try:
        from viscover.control.cliargs import guarded
    except KeyboardInterrupt:  # Ctrl-C in the first milliseconds
        print("viscover: interrupted", file=sys.stderr)
        return 130
    return guarded("viscover", lambda: _run(argv), argv=argv)


if __name__ == "__main__":
    sys.exit(main())
