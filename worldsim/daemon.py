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


def _number(name, *, minimum: float | None = None, strict: bool = True, integer: bool = False):
    def parse(text):
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise argparse.ArgumentTypeError(f"{name} must be {kind}, got {text!r}") from None
        if v != v or v in (float("inf"), float("-inf")):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
        if minimum is not None and (v <= minimum if strict else v < minimum):
            rel = ">" if strict else ">="
            raise argparse.ArgumentTypeError(f"{name} must be {rel} {minimum:g}, got {text!r}")
        return v
    return parse


def build_parser() -> argparse.ArgumentParser:
    from viscover import __version__
    from viscover.bus.config import add_zenoh_arguments
    from viscover.protocol.auth import add_auth_arguments

    ap = argparse.ArgumentParser(
        prog="worldsim",
        description="The viscover simulator process: integrates the robots' motion from "
                    "the agents' commands, tells each agent its position, and records all "
                    "traffic of the run to MCAP.")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("--scenario", required=True, help="scenario JSON or a shipped scenario's name")
    ap.add_argument("--run", default="run", help="run id: keys are viscover/<run>/...")
    add_zenoh_arguments(ap)
    add_auth_arguments(ap)
    ap.add_argument("--mode", choices=[m.value for m in Mode], default="lockstep")
    ap.add_argument("--steps", type=_number("--steps", minimum=0, strict=False, integer=True),
                    help="tick limit (default: the scenario's max_steps)")
    ap.add_argument("--record", metavar="RUN.mcap", help="record all traffic to this MCAP")
    ap.add_argument("--summary", metavar="SUMMARY.json", help="write the run summary here")
    ap.add_argument("--start-timeout", type=_number("--start-timeout", minimum=0), default=60.0,
                    help="seconds to wait for all agents to come up")
    ap.add_argument("--hz", type=_number("--hz", minimum=0), default=50.0,
                    help="realtime integration rate")
    ap.add_argument("--time-scale", type=_number("--time-scale", minimum=0), default=1.0,
                    help="realtime: simulated seconds per wall-clock second")
    ap.add_argument("--no-foxglove", action="store_true",
                    help="record no Foxglove scene (/viscover/scene, /viscover/agents, "
                         "/viscover/environment) in the MCAP")
    ap.add_argument("--spawn", action="append", default=[], metavar="TICK:X,Y",
                    help="an agent that may join at TICK at (X, Y); ids continue after the "
                         "scenario's, in the order given")
    ap.add_argument("--density-schedule", metavar="FILE",
                    help='JSON {"changes": [{"tick": T, "density": {...}}, ...]}')
    ap.add_argument("--sensor", choices=["exact", "lidar"],
                    help="send each agent its scan (visibility polygon of Q) with its state")
    ap.add_argument("--beams", type=_number("--beams", minimum=3, strict=False, integer=True),
                    default=360, help="lidar: number of beams")
    ap.add_argument("--sensor-range", type=_number("--sensor-range", minimum=0),
                    help="sensor range (default unlimited)")
    ap.add_argument("--no-safety", action="store_true",
                    help="apply commands that bring an agent closer than delta to a wall "
                         "(for baselines: their collisions are counted, not prevented)")
    ap.add_argument("--join-grace", type=_number("--join-grace", minimum=0), default=30.0,
                    help="lockstep: seconds the barrier waits for a joiner's first command; a "
                         "token nobody answers for (a forged one) holds the run no longer")
    ap.add_argument("--router-timeout", type=_number("--router-timeout", minimum=0), default=300.0,
                    help="seconds to hold the run without a router before ending it "
                         "(exit status 3; the MCAP is finished)")
    ap.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    from viscover.control.robot import add_robot_arguments

    add_robot_arguments(ap, role="world")
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s worldsim %(levelname)s %(message)s")
    try:
        pb = load_scenario(args.scenario)
        keys = RunKeys(args.run)
        spawn_list = parse_spawns(args.spawn)
        check_spawns(pb.env, spawn_list)
        spawns = {len(pb.scenario.agents) + k: s.position for k, s in enumerate(spawn_list)}
        schedule = load_density_schedule(args.density_schedule) if args.density_schedule else None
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
    from viscover.bus.config import connect_endpoints
    from viscover.bus.driver import ZenohDriver
    from viscover.bus.link import router_zid

    from .recorder import Recorder, run_metadata

    conf = client_config(connect_endpoints(args), config_file=args.zenoh_config, role="world",
                         ident=None)
    with zenoh.open(conf) as session:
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
            raw={keys.everything(): recorder.put} if recorder is not None else None)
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
        return code


if __name__ == "__main__":
    sys.exit(main())
