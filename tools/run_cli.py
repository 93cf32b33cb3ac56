"""``viscover run`` and ``viscover demo``: distributed runs over zenoh."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

__all__ = ["add_commands"]


def _plot(pb, summary, path, live=None):
    """The run's PNG: paths, final cells and H_vis per tick, from worldsim's summary.

    Each tick counts only the agents live at it, as ``viscover replay`` does: worldsim's
    trajectory holds every agent of the roster at every tick (a spawned one at its spawn
    point before it came, a retired one where it left), but an agent that is not on the
    map covers nothing and shrinks nobody's cell. ``live`` (per tick of the trajectory,
    the ids worldsim sent that tick's state to; default ``summary["live_per_tick"]``)
    says who; without it every agent counts at every tick, which is right only for a run
    in which nobody came or went. Returns the H_vis curve drawn."""
    from viscover.geometry.objective import free_space_mass
    from viscover.tools.analysis import H_vis, plot_paths
    from viscover.tools.fileio import atomic_output
    from viscover.tools.plot import plot_run
    from viscover.worldsim.simulate import step_all

    traj = summary["trajectory"]
    if live is None:
        live = summary.get("live_per_tick")
    if live is None or len(live) != len(traj):
        live = [range(len(row)) for row in traj]
    frames = [{i: np.asarray(row[i], float) for i in ids if i < len(row)}
              for row, ids in zip(traj, live)]
    total = free_space_mass(pb.env, pb.density)
    stride = max(1, len(frames) // 200)
    idx = list(range(0, len(frames), stride))
    if idx[-1] != len(frames) - 1:
        idx.append(len(frames) - 1)
    H = [H_vis(pb, frames[t], total_mass=total) for t in idx]
    end = summary["final_positions"]  # the final cells: of the agents still live
    ids = sorted(i for i in frames[-1] if i < len(end))
    final = step_all(pb, np.array([end[i] for i in ids], float).reshape(-1, 2),
                     hold_outside=True) if ids else []
    shown = [(i, c.cell) for i, c in zip(ids, final) if c is not None]
    _, paths = plot_paths(frames, [i for i, _ in shown])
    atomic_output(path, lambda tmp: plot_run(
        pb.env, paths, [c for _, c in shown], H, tmp,
        title=f"{pb.scenario.name} over {summary.get('transport', 'zenoh')}: "
              f"{summary['ticks']} ticks, "
              f"{'converged' if summary['converged'] else 'not converged'}",
        sensing_range=pb.scenario.sensing_range))
    return H


def _path(p):
    if not p:
        return None
    from viscover.tools.fileio import CliError

    if not Path(p).is_file():
        raise CliError(f"{p}: no such file")
    return str(Path(p).resolve())


def _spawns(items, pb, steps=None):
    from viscover.control.options import OptionError, check_spawns, parse_spawns
    from viscover.tools.fileio import CliError

    try:
        spawns = parse_spawns(items)
        check_spawns(pb.env, spawns, agents=pb.scenario.agents, steps=steps)
    except OptionError as exc:
        raise CliError(str(exc)) from None
    return [(s.tick, *s.position) for s in spawns]


def _retires(items, pb, spawns, steps=None):
    from viscover.control.options import OptionError, check_retires, parse_retires
    from viscover.tools.fileio import CliError

    n0 = len(pb.scenario.agents)
    try:
        retires = parse_retires(items)
        check_retires(retires, n0 + len(spawns),
                      joins={n0 + k: tick for k, (tick, _, _) in enumerate(spawns)}, steps=steps)
    except OptionError as exc:
        raise CliError(str(exc)) from None
    return [(r.tick, r.agent) for r in retires]


def _schedule(path, pb, steps=None):
    if not path:
        return None
    from viscover.control.options import OptionError, load_density_schedule
    from viscover.tools.fileio import CliError

    try:
        load_density_schedule(path, env=pb.env, steps=steps)
    except OptionError as exc:
        raise CliError(str(exc)) from None
    return str(Path(path).resolve())


def _refused(summary) -> int:
    """Messages refused for their tag: by worldsim, the agents and the recorder."""
    agents = sum(a.get("unauthenticated", 0) for a in summary.get("agents", {}).values() if a)
    rec = (summary.get("recorder") or {}).get("unauthenticated", 0)
    return summary.get("unauthenticated_messages", 0) + agents + rec


def _file_state(path):
    """What identifies the file at ``path`` now (None: there is none)."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_ino, st.st_size, st.st_mtime_ns)


def _recording(path, before) -> str:
    """What an interrupted run left at --record ``path``, as the end of a sentence;
    ``before``: :func:`_file_state` when the run started. Only what is true."""
    from viscover.tools.mcap_io import MAGIC

    now = _file_state(path)
    if now is None:
        return ", no MCAP was written (stopped before the recording began)"
    if now == before:
        return f", no MCAP was written ({path} is as it was: stopped before the recording began)"
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            f.seek(-len(MAGIC), os.SEEK_END)
            finished = head == MAGIC and f.read() == MAGIC and now[1] > 2 * len(MAGIC)
    except OSError:
        finished = False
    if finished:
        return f", MCAP finished at {path}"
    return (f", the MCAP at {path} is incomplete (stopped while it was being started or "
            "written; viscover replay reads what it holds)")


def _options_that_do_nothing(args) -> None:
    """An option given where it has no effect is refused (one line, exit 2), not ignored:
    then fill in the defaults (the parser leaves them None to tell given from not)."""
    from viscover.control.cliargs import needless
    from viscover.tools.fileio import CliError

    why = needless([("--hz", args.hz, args.mode == "realtime", "--mode realtime"),
                    ("--time-scale", args.time_scale, args.mode == "realtime", "--mode realtime"),
                    ("--beams", args.beams, args.sensor == "lidar", "--sensor lidar"),
                    ("--workers", args.workers, args.transport == "memory",
                     "--transport memory")])
    if why:
        raise CliError(why)
    if args.insecure and args.keys is not None:
        raise CliError("--insecure and --keys: choose one (--insecure sends no keys)")
    args.hz = 20.0 if args.hz is None else args.hz
    args.time_scale = 1.0 if args.time_scale is None else args.time_scale
    args.beams = 360 if args.beams is None else args.beams
    args.keys = "agent" if args.keys is None else args.keys


def cmd_run(args) -> int:
    from viscover.tools.fileio import CliError, atomic_write_json
    from viscover.tools.launcher import LaunchError, RunOptions, run_distributed
    from viscover.control.problem import load_scenario

    pb = load_scenario(args.scenario)  # validate before starting anything
    if args.map == "sensed" and (pb.scenario.density.kind != "uniform" or args.density_schedule):
        raise CliError("--map sensed: the density must be uniform (an agent without a map "
                       "cannot integrate phi over regions it has not seen)")
    if args.transport == "memory" and args.mode != "lockstep":
        raise CliError("--transport memory runs lockstep only (realtime is wall-clock "
                       "behaviour: use --transport zenoh)")
    if args.controller in ("exact", "lu") and args.mode != "lockstep":
        raise CliError(f"--controller {args.controller} runs lockstep only (its second "
                       "exchange pairs the cells of one tick)")
    if args.controller in ("exact", "lu") and args.map == "sensed":
        raise CliError(f"--controller {args.controller} needs --map known (its terms are "
                       "integrals over Q_delta's walls)")
    if args.transport == "memory" and (args.connect or args.zenoh_config or args.router_config):
        raise CliError("--connect, --zenoh-config and --router-config need --transport zenoh")
    _options_that_do_nothing(args)
    if args.listen == "tls" and not args.router_config:
        raise CliError("--listen tls needs --router-config with the router's TLS keys "
                       "(see README, Security)")
    last = pb.scenario.max_steps if args.steps is None else args.steps  # the run's last tick
    spawns = _spawns(args.spawn, pb, last)
    from viscover.control.options import OptionError
    from viscover.control.robot import (agent_problem, check_robot_on_map, faults_from_args,
                                        robot_model_from_args)
    from viscover.scenarios import resolve

    try:
        robot = robot_model_from_args(args)
        faults = faults_from_args(args, dt=pb.scenario.dt)
        plan = agent_problem(pb, robot.agent_margin)  # pb itself when there is no margin
        check_robot_on_map(plan, pb, robot, [(f"the spawn at tick {t}", (x, y))
                                             for t, x, y in spawns])
        if robot.unicycle:
            from viscover.worldsim.dynamics import initial_headings

            initial_headings(plan.env, np.asarray(pb.scenario.agents, float), robot.lookahead)
    except (OptionError, ValueError) as exc:
        raise CliError(str(exc)) from None

    opts = RunOptions(scenario=str(resolve(args.scenario).resolve()), steps=args.steps,
                      record=str(Path(args.record).resolve()) if args.record else None,
                      mode=args.mode, comm=args.comm, connect=args.connect or [], hz=args.hz,
                      time_scale=args.time_scale, zenoh_config=_path(args.zenoh_config),
                      router_config=_path(args.router_config), listen_scheme=args.listen,
                      log_level=args.agent_log_level, controller=args.controller,
                      spawn=spawns, retire=_retires(args.retire, pb, spawns, last),
                      density_schedule=_schedule(args.density_schedule, pb, last), map_mode=args.map,
                      sensor=args.sensor, beams=args.beams, sensor_range=args.sensor_range,
                      transport=args.transport, workers=args.workers,
                      foxglove_view=args.foxglove, insecure=args.insecure,
                      key_scheme=args.keys, robot=robot, faults=faults,
                      tick_timeout=args.tick_timeout, on_loss=args.on_loss)
    show = sys.stderr.isatty() and not args.quiet
    before = _file_state(args.record) if args.record else None
    try:
        summary = run_distributed(opts, progress=show)
    except LaunchError as exc:
        raise CliError(str(exc)) from None
    except RuntimeError as exc:
        if args.foxglove is None:
            raise
        raise CliError(f"--foxglove {args.foxglove[0]}:{args.foxglove[1]}: {exc}") from None
    except KeyboardInterrupt:
        print("viscover: interrupted; all processes stopped"
              + (_recording(args.record, before) if args.record else ""), file=sys.stderr)
        return 130
    if not summary.get("final_positions"):
        raise CliError(f"run failed: worldsim exited with status {summary.get('worldsim_exit')}")
    per_tick = ("trajectory", "live_per_tick")  # --trajectory: the positions, who was live
    out = {k: v for k, v in summary.items() if k not in per_tick or args.trajectory}
    if args.json_out:
        atomic_write_json(args.json_out, out)
    if args.plot:
        _plot(pb, summary, args.plot)
    per = summary.get("agents", {})
    msgs = [a["sent_msgs"] for a in per.values() if a]
    status = "converged" if summary["converged"] else "did not converge"
    print(f"{pb.scenario.name} over {args.transport} ({args.mode}, {args.comm}): {status} after "
          f"{summary['ticks']} ticks in {summary['wall_time_s']:.1f}s; violations "
          f"{summary['violations']}; messages sent per agent "
          f"{(np.mean(msgs) if msgs else 0):.0f} (mean); authentication "
          f"{summary.get('authentication', 'off')}, {_refused(summary)} refused; least robot "
          f"distance {_fmt_sep(summary.get('min_separation'))}, contacts {summary.get('contacts', 0)}"
          + (f"; barrier acted {summary.get('barrier_acts', 0)}x" if robot.safety == "barrier" else "")
          + (f"; uncertified commands {summary.get('uncertified_commands', 0)}"
             if faults.active else ""))
    if args.record:
        print(f"recorded {args.record}")
    return _agents_failed(summary)


def _agents_failed(summary) -> int:
    """1 when an agent process stopped on an internal error (its status 1) or on bad
    arguments (2), as the memory transport's run fails; 0 otherwise. An agent killed
    (a negative status) or gone after worldsim (3) is what the swarm is built to
    survive, and the summary says so."""
    bad = sorted((int(i), code) for i, code in (summary.get("agent_exits") or {}).items()
                 if code in (1, 2))
    if not bad:
        return 0
    who = ", ".join(f"{i} (status {code})" for i, code in bad)
    print(f"viscover: error: agent{'s' if len(bad) > 1 else ''} {who} failed; see "
          "its log lines above", file=sys.stderr)
    return 1


def _fmt_sep(x) -> str:
    return "-" if x is None else f"{x:.4g}"


def cmd_demo(args) -> int:
    from viscover.control.cliargs import check_planned_outputs
    from viscover.tools.fileio import CliError, atomic_write_json
    from viscover.tools.launcher import RunOptions, run_distributed
    from viscover.control.problem import load_scenario
    from viscover.scenarios import resolve

    out = Path(args.out_dir)
    scenario = resolve(args.scenario)
    pb = load_scenario(scenario)  # everything is checked before anything starts
    mcap, png, gif, summary_json = check_planned_outputs(
        out, ["RUN.mcap", "RUN.png", "RUN.gif", "SUMMARY.json"],
        inputs=[(f"--scenario {args.scenario}", scenario)])
    out.mkdir(parents=True, exist_ok=True)
    if not args.quiet:
        print(f"viscover demo: {pb.scenario.name}, {len(pb.scenario.agents)} agents as "
              "processes, zenoh router on loopback", file=sys.stderr)
    before = _file_state(mcap)
    try:
        summary = run_distributed(RunOptions(scenario=str(scenario.resolve()),
                                             record=str(mcap.resolve()), steps=args.steps),
                                  progress=sys.stderr.isatty() and not args.quiet)
    except KeyboardInterrupt:
        print("viscover: interrupted; all processes stopped" + _recording(mcap, before),
              file=sys.stderr)
        return 130
    if not summary.get("final_positions"):
        raise CliError(f"demo run failed (worldsim exit {summary.get('worldsim_exit')})")
    atomic_write_json(summary_json, {k: v for k, v in summary.items()
                                     if k not in ("trajectory", "live_per_tick")})
    _plot(pb, summary, png)
    made = [mcap, png, summary_json]
    try:
        from viscover.tools.animate import animate_mcap

        animate_mcap(mcap, gif)
        made.append(gif)
    except ImportError:
        pass
    if args.json:
        print(json.dumps({"scenario": pb.scenario.name, "converged": summary["converged"],
                          "ticks": summary["ticks"], "wall_time_s": summary["wall_time_s"],
                          "violations": summary["violations"],
                          "files": [str(f) for f in made]}, indent=1))
        return 0
    status = "converged" if summary["converged"] else "did not converge"
    print(f"{pb.scenario.name}: {status} after {summary['ticks']} ticks "
          f"({summary['wall_time_s']:.1f}s), Q_delta violations {summary['violations']}")
    for f in made:
        print(f"  wrote {f}")
    print("look at it with:")
    print(f"  viscover replay {mcap}")
    print(f"  viscover commload {mcap}")
    print(f"  viscover replay {mcap} --verify")
    return 0


def _compose_path(scenario: str) -> str:
    """The scenario as the services see it: a path under scenarios/, relative to where
    compose runs (the services mount ./scenarios at /app/scenarios). A shipped
    scenario's name maps to its file; any other path must lie under scenarios/."""
    import posixpath

    from viscover.scenarios import resolve
    from viscover.tools.fileio import CliError

    if "/" not in scenario and not scenario.endswith(".json"):
        return f"scenarios/{resolve(scenario).name}"
    rel = posixpath.normpath(scenario)
    if Path(scenario).is_absolute() or not rel.startswith("scenarios/"):
        raise CliError(f"{scenario}: the services read scenarios from ./scenarios (mounted at "
                       "/app/scenarios): give a path under scenarios/, relative to where "
                       "compose runs")
    return rel


def cmd_compose(args) -> int:
    from viscover.tools.compose import compose_yaml
    from viscover.control.problem import load_scenario

    pb = load_scenario(args.scenario)
    print(compose_yaml(_compose_path(args.scenario), len(pb.scenario.agents), run_id=args.run,
                       steps=args.steps, secure=args.secure))
    return 0


def cmd_router(args) -> int:
    """A zenoh router in this process until SIGTERM/SIGINT (zenohd without installing it)."""
    import signal
    import threading

    import zenoh

    from viscover.bus.config import router_config

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        conf = router_config(args.listen or ["tcp/127.0.0.1:7447"], config_file=args.router_config)
        session = zenoh.open(conf)
    except (zenoh.ZError, OSError, ValueError) as exc:
        reason = str(exc).splitlines()[0].split(" at /")[0]  # drop zenoh's source location
        print(f"viscover router: error: {reason}", file=sys.stderr)
        return 2
    with session:
        print(f"zenoh router {session.info.zid()} listening on "
              f"{', '.join(args.listen or ['tcp/127.0.0.1:7447'])}", flush=True)
        stop.wait()
    return 0


def add_commands(sub) -> None:
    from viscover.control import cliargs as ca

    z = sub.add_parser("router", help="run a zenoh router (for --connect, several hosts, tests)",
                       description="Run a zenoh router in the foreground until Ctrl-C or SIGTERM: "
                                   "what zenohd does, from the Python package. Agents and "
                                   "worldsim on any host reach it with --connect ENDPOINT.")
    z.add_argument("--listen", action="append", metavar="ENDPOINT", type=ca.Endpoint(listen=True),
                   help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    z.add_argument("--router-config", metavar="FILE", type=ca.Json5File(),
                   help="zenoh router config (JSON5): auth, TLS keys, ACL, lease")
    z.set_defaults(func=cmd_router)

    c = sub.add_parser("compose", help="print a docker-compose.yml for a scenario",
                       description="Print a docker-compose.yml: zenoh router, worldsim and one "
                                   "agent service per agent (image built from the Dockerfile).")
    c.add_argument("scenario", type=ca.ScenarioFile(),
                   help="a shipped scenario's name, or a path under scenarios/ relative to "
                        "where compose runs (the services mount ./scenarios)")
    c.add_argument("--run", default="compose", type=ca.RunId(), help="run id")
    c.add_argument("--steps", type=ca.positive_int, help="tick limit, >= 1")
    c.add_argument("--secure", action="store_true",
                   help="router with ./secure/router.json5 (auth, TLS, ACL); clients with "
                        "./secure/client.json5 (template with ${ROLE}/${ID})")
    c.set_defaults(func=cmd_compose)

    r = sub.add_parser(
        "run", help="distributed run: router, worldsim and one process per agent over zenoh",
        description="Start a zenoh router (or use --connect), worldsim and one agentd process "
                    "per agent; record all traffic to MCAP. Ctrl-C stops everything and leaves a "
                    "finished MCAP.")
    r.add_argument("scenario", type=ca.ScenarioFile())
    r.add_argument("--steps", type=ca.positive_int, metavar="N",
                   help="tick limit, >= 1 (default: max_steps)")
    r.add_argument("--record", metavar="RUN.mcap", type=ca.OutputFile(),
                   help="record every message on the bus")
    r.add_argument("--json-out", metavar="SUMMARY.json", type=ca.OutputFile(),
                   help="final_positions, ticks, converged, violations, per-agent counts")
    r.add_argument("--plot", metavar="RUN.png", type=ca.OutputFile(suffixes=ca.IMAGE_SUFFIXES),
                   help="trajectories, final cells, H_vis")
    r.add_argument("--foxglove", metavar="[HOST:]PORT", type=ca.HostPort(as_tuple=True),
                   default=None,
                   help="serve a live Foxglove view for the whole run (foxglove-sdk's WebSocket "
                        "server; host 127.0.0.1 unless given: 0.0.0.0 exposes the run's scene "
                        "to the network). In Foxglove: Open connection -> ws://HOST:PORT")
    r.add_argument("--transport", choices=["zenoh", "memory"], default="zenoh",
                   help="zenoh: a router, worldsim and one process per agent (default); "
                        "memory: the same agent and world cores in this process over an "
                        "in-memory bus, deterministic, for scale studies (lockstep only)")
    r.add_argument("--workers", type=ca.Number(integer=True, minimum=1, maximum=ca.MAX_WORKERS),
                   default=None, metavar="W",
                   help="--transport memory: compute cells on W processes (default: the "
                        "machine's cores)")
    r.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep: tick barrier, deterministic; realtime: free-running loops")
    r.add_argument("--comm", choices=["neighbors", "broadcast"], default="neighbors",
                   help="neighbors: positions only to who needs them; broadcast: baseline")
    r.add_argument("--connect", action="append", metavar="ENDPOINT", type=ca.Endpoint(),
                   help="use an existing zenoh router (e.g. tcp/10.0.0.5:7447)")
    r.add_argument("--zenoh-config", metavar="FILE", type=ca.Json5File(template=True),
                   help="zenoh client config (JSON5) for worldsim and agents; ${ROLE} (agent, "
                        "world, observer) and ${ID} are filled in per process, e.g. for usrpwd "
                        "credentials matching an ACL")
    r.add_argument("--router-config", metavar="FILE", type=ca.Json5File(),
                   help="config of the embedded router: auth dictionary, TLS keys, ACL")
    r.add_argument("--listen", choices=["tcp", "tls"], default="tcp",
                   help="the embedded router's transport (tls needs --router-config with keys)")
    r.add_argument("--hz", type=ca.positive_float, default=None,
                   help="realtime: agents' control rate, > 0 (default 20)")
    r.add_argument("--time-scale", type=ca.positive_float, default=None,
                   help="realtime: simulated seconds per wall-clock second, > 0 (default 1)")
    r.add_argument("--trajectory", action="store_true", help="include the trajectory in --json-out")
    r.add_argument("--controller", choices=["vlvc", "lloyd", "projected", "exact", "lu"],
                   default="vlvc",
                   help="vlvc: this paper (default); lloyd, projected: Table I baselines")
    r.add_argument("--map", choices=["known", "sensed"], default="known",
                   help="known: agents load the map; sensed: agents see only their scans")
    r.add_argument("--sensor", choices=["exact", "lidar"], default="exact",
                   help="sensed mode: exact visibility polygon of Q, or a lidar approximation")
    r.add_argument("--beams", type=ca.Number(integer=True, minimum=3, maximum=ca.MAX_BEAMS),
                   default=None, help=f"--sensor lidar: beams, 3..{ca.MAX_BEAMS} (default 360)")
    r.add_argument("--sensor-range", type=ca.positive_float,
                   help="sensor range, > 0 (default unlimited)")
    r.add_argument("--spawn", action="append", metavar="TICK:X,Y", type=ca.SpawnSpec(),
                   help="start a new agent process at TICK at (X, Y) (repeatable)")
    r.add_argument("--retire", action="append", metavar="TICK:ID", type=ca.RetireSpec(),
                   help="stop agent ID cleanly at TICK (repeatable)")
    r.add_argument("--density-schedule", metavar="FILE", type=ca.InputFile(text=True),
                   help='change phi during the run: {"changes": [{"tick": T, "density": {...}}]}')
    r.add_argument("--keys", choices=["agent", "run"], default=None,
                   help="message authentication: agent = per-agent keys, each agent can speak "
                        "only for itself (default); run = one shared run key, which stops "
                        "outsiders only (see README, Threat model)")
    r.add_argument("--insecure", action="store_true",
                   help="no message authentication (plain JSON; for comparison)")
    r.add_argument("--agent-log-level", default="WARNING", choices=ca.LOG_LEVELS,
                   help="the log level of worldsim and the agents (default WARNING)")
    from viscover.control.robot import add_robot_arguments

    add_robot_arguments(r, role="all")
    r.set_defaults(func=cmd_run)

    d = sub.add_parser("demo", help="the README demo: scene_b over zenoh -> MCAP, PNG, GIF",
                       description="Run a scenario (scene_b) distributed over zenoh on "
                                   "loopback: a router, worldsim and one process per agent; "
                                   "write RUN.mcap, RUN.png, RUN.gif and SUMMARY.json to "
                                   "--out-dir (made if missing; those four files are "
                                   "replaced).")
    d.add_argument("--scenario", default="scene_b", type=ca.ScenarioFile(),
                   help="scenario JSON or a shipped scenario's name (default: scene_b)")
    d.add_argument("--out-dir", default="out", type=ca.OutputDir(), metavar="DIR",
                   help="folder for the four files (default: out)")
    d.add_argument("--steps", type=ca.positive_int, default=None, metavar="N",
                   help="tick limit, >= 1 (default: the scenario's max_steps)")
    d.add_argument("--json", action="store_true",
                   help='print {"scenario", "converged", "ticks", "wall_time_s", '
                        '"violations", "files"} instead of the summary lines')
    d.set_defaults(func=cmd_demo)
