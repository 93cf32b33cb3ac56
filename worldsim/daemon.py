"""worldsim: the physics and the sensors of a run, and its flight recorder.

A thin shell around :class:`worldsim.core.WorldCore` (the barrier, the integrator, the
safety check and every other decision live there), run over a zenoh client session by
the shared driver (:class:`bus.driver.ZenohDriver`). It adds the two things that are
pure I/O: the MCAP recorder, which subscribes to ``viscover/<run>/**`` and writes every
message it sees (and, derived from them, the typed Foxglove scene: worldsim.foxglove).

Exit status: 0 at the end of the run (or on SIGTERM/SIGINT, with a finished MCAP),
2 on bad arguments, 3 when the router stayed away longer than ``--router-timeout``,
4 when the agents did not all come up within ``--start-timeout``.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time

from viscover.control.options import (Mode, OptionError, check_spawns, load_density_schedule,
                                      parse_spawns)
from viscover.control.problem import ScenarioError, load_scenario
from viscover.protocol.keys import RunKeys

from .core import WorldConfig, WorldCore

__all__ = ["main", "build_parser"]

log = logging.getLogger("worldsim")

EXIT_USAGE = 2


def build_parser() -> argparse.ArgumentParser:
    from viscover import __version__
    from viscover.bus.config import add_zenoh_arguments
    from viscover.control import cliargs as ca
    from viscover.protocol.auth import add_auth_arguments

    ap = ca.ArgumentParser(
        prog="worldsim",
        description="The viscover simulator process: integrates the robots' motion from "
                    "the agents' commands, tells each agent its position, and records all "
                    "traffic of the run to MCAP.")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("--scenario", required=True, type=ca.ScenarioFile(),
                    help="scenario JSON or a shipped scenario's name")
    ap.add_argument("--run", default="run", type=ca.RunId(),
                    help="run id: keys are viscover/<run>/...")
    add_zenoh_arguments(ap, endpoint=ca.Endpoint(), config=ca.Json5File(template=True))
    add_auth_arguments(ap, key_file=ca.InputFile(text=True, what="key file"))
    ap.add_argument("--mode", choices=[m.value for m in Mode], default="lockstep")
    ap.add_argument("--steps", type=ca.positive_int,
                    help="tick limit, >= 1 (default: the scenario's max_steps)")
    ap.add_argument("--record", metavar="RUN.mcap", type=ca.OutputFile(),
                    help="record all traffic to this MCAP")
    ap.add_argument("--summary", metavar="SUMMARY.json", type=ca.OutputFile(),
                    help="write the run summary here")
    ap.add_argument("--start-timeout", type=ca.positive_float, default=60.0,
                    help="seconds to wait for all agents to come up")
    ap.add_argument("--hz", type=ca.positive_float, default=None,
                    help="--mode realtime: integration rate (default 50)")
    ap.add_argument("--time-scale", type=ca.positive_float, default=None,
                    help="--mode realtime: simulated seconds per wall-clock second (default 1)")
    ap.add_argument("--no-foxglove", action="store_true",
                    help="record no Foxglove scene (/viscover/scene, /viscover/agents, "
                         "/viscover/environment) in the MCAP")
    ap.add_argument("--spawn", action="append", default=[], metavar="TICK:X,Y",
                    type=ca.SpawnSpec(),
                    help="an agent that may join at TICK at (X, Y); ids continue after the "
                         "scenario's, in the order given")
    ap.add_argument("--density-schedule", metavar="FILE", type=ca.InputFile(text=True),
                    help='JSON {"changes": [{"tick": T, "density": {...}}, ...]}')
    ap.add_argument("--sensor", choices=["exact", "lidar"],
                    help="send each agent its scan (visibility polygon of Q) with its state")
    ap.add_argument("--beams", type=ca.Number(integer=True, minimum=3, maximum=ca.MAX_BEAMS),
                    default=360, help="lidar: number of beams")
    ap.add_argument("--sensor-range", type=ca.positive_float,
                    help="sensor range (default unlimited)")
    ap.add_argument("--no-safety", action="store_true",
                    help="apply commands that bring an agent closer than delta to a wall "
                         "(for baselines: their collisions are counted, not prevented)")
    ap.add_argument("--join-grace", type=ca.positive_float, default=30.0,
                    help="lockstep: seconds the barrier waits for a joiner's first command; a "
                         "token nobody answers for (a forged one) holds the run no longer")
    ap.add_argument("--router-timeout", type=ca.positive_float, default=300.0,
                    help="seconds to hold the run without a router before ending it "
                         "(exit status 3; the MCAP is finished)")
    ap.add_argument("--profile-out", metavar="FILE", type=ca.OutputFile(),
                    help="benchmarking: at exit, write worldsim's CPU time (all threads, and "
                         "the main thread's) after tick 1 (start-up left out), and the ticks it "
                         "was spent on, as JSON")
    ca.add_common_arguments(ap)  # -q, -v, --log-level, --debug
    from viscover.control.robot import add_robot_arguments

    add_robot_arguments(ap, role="world")
    return ap


def main(argv=None) -> int:
    """``worldsim ARGS``: 0 the run is done or stopped, 2 a bad argument (one line, before
    zenoh), 3 the router stayed away, 130 Ctrl-C before it started, 1 a bug (one line;
    ``--debug`` for the traceback)."""
    from viscover.control.cliargs import guarded

    return guarded("worldsim", lambda: _main(argv), argv=argv)


def _main(argv) -> int:
    from viscover.control.cliargs import check_paths, log_level, needless

    parser = build_parser()
    args = parser.parse_args(argv)
    check_paths(parser, args)  # --record/--summary onto the scenario or each other
    realtime = args.mode == Mode.REALTIME.value
    why = needless([("--hz", args.hz, realtime, "--mode realtime"),
                    ("--time-scale", args.time_scale, realtime, "--mode realtime")])
    if why:
        parser.error(why)
    args.hz = 50.0 if args.hz is None else args.hz
    args.time_scale = 1.0 if args.time_scale is None else args.time_scale
    logging.basicConfig(level=log_level(args), format="%(asctime)s worldsim %(levelname)s %(message)s")
    try:
        pb = load_scenario(args.scenario)
        keys = RunKeys(args.run)
        spawn_list = parse_spawns(args.spawn)
        # (a spawn after --steps is allowed here: it puts its id on the run's roster)
        check_spawns(pb.env, spawn_list, agents=pb.scenario.agents)
        spawns = {len(pb.scenario.agents) + k: s.position for k, s in enumerate(spawn_list)}
        schedule = (load_density_schedule(args.density_schedule, env=pb.env)
                    if args.density_schedule else None)
        from viscover.protocol.auth import codec_from_args

        roster = len(pb.scenario.agents) + len(spawns)
        codec = codec_from_args(args, run=args.run, me="w", roster=roster)
        from viscover.control.robot import robot_model_from_args

        robot = robot_model_from_args(args)
    except (ScenarioError, OptionError, ValueError) as exc:
        print(f"worldsim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    config = WorldConfig(mode=Mode(args.mode), steps=args.steps, start_timeout=args.start_timeout,
                         hz=args.hz, time_scale=args.time_scale, safety=not args.no_safety,
                         sensor=args.sensor, beams=args.beams, sensor_range=args.sensor_range,
                         router_timeout=args.router_timeout, join_grace=args.join_grace, robot=robot)
    try:
        WorldCore(pb, keys, config=config, spawns=spawns, schedule=schedule, codec=codec)  # unicycle starts
    except (OptionError, ValueError) as exc:
        print(f"worldsim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    import zenoh

    from viscover.bus import client_config
    from viscover.bus.config import connect_endpoints, open_client
    from viscover.bus.driver import ZenohDriver
    from viscover.bus.link import router_zid

    from .recorder import Recorder, run_metadata

    conf = client_config(connect_endpoints(args), config_file=args.zenoh_config, role="world",
                         ident=None)
    with open_client(conf, connect_endpoints(args)) as session:
        core = WorldCore(pb, keys, config=config, spawns=spawns, schedule=schedule,
                         now=time.monotonic(), router_zid=router_zid(session),
                         wall_ns=time.time_ns(), codec=codec)
        recorder = None
        if args.record:
            meta = run_metadata(pb.scenario, keys, mode=config.mode.value, steps=core.steps,
                                extra={"scenario_file": args.scenario})
            # its own codec: it checks every tag on the writer thread
            recorder = Recorder(args.record, keys, metadata=meta,
                                problem=None if args.no_foxglove else pb, roster=roster,
                                codec=codec_from_args(args, run=args.run, me="w"))
        driver = ZenohDriver(
            session, core, token=keys.alive_world(),
            subscriptions=[keys.cmd_all(), f"{keys.prefix}/stats/*"],
            liveliness=[keys.alive_agents()], publisher_wait=("/state/",),
            raw={keys.everything(): recorder.put} if recorder is not None else None,
            mark_when=(lambda: core.ticks >= 1) if args.profile_out else None)
        signal.signal(signal.SIGTERM, lambda *_: driver.stop())
        signal.signal(signal.SIGINT, lambda *_: driver.stop())
        try:
            code = driver.run()
        finally:
            if recorder is not None:
                recorder.close()
        if args.summary:
            from viscover.control.fileio import atomic_write_json

            summary = core.summary()
            if recorder is not None:
                summary["recorder"] = recorder.counts()
            atomic_write_json(args.summary, summary)
        if args.profile_out:
            from viscover.control.fileio import atomic_write_json

            # from the end of tick 1 on (start-up and the first ticks left out); the
            # recorder's writer thread and zenoh's threads are in cpu_s, not in main_s
            cpu, main, ticks = driver.cpu_process, driver.cpu_main, core.ticks + 1
            if driver.mark is not None:
                cpu, main, ticks = cpu - driver.mark[0], main - driver.mark[1], core.ticks - 1
            atomic_write_json(args.profile_out, {"ticks": ticks, "cpu_s": cpu, "main_s": main})
        return code


if __name__ == "__main__":
    sys.exit(main())
