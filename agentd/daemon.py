"""agentd: one agent as its own process on the zenoh bus.

A thin shell: it parses the command line, opens a zenoh client session and runs the
agent's state machine (:class:`agentd.core.AgentCore`: every decision lives there) with
the shared zenoh driver (:class:`bus.driver.ZenohDriver`). The agent hears its own
position on ``state/<I>`` and the positions sent to its inbox ``pos/<I>/*``; it answers
discovery queries on the tile it stands on; it commands its velocity on ``cmd/<I>``.

Exit status: 0 when the run is done or the agent is stopped (SIGTERM, SIGINT), 2 on bad
arguments, 3 when worldsim or the router stayed away longer than allowed.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time

from viscover.agentd.compute import run_job
from viscover.agentd.core import RUNTIME_CONTROLLERS, TWO_PHASE, AgentConfig, AgentCore
from viscover.control.law import Controller
from viscover.control.options import Comm, MapMode, Mode
from viscover.control.problem import ScenarioError, load_scenario
from viscover.protocol.keys import RunKeys

__all__ = ["main", "build_parser"]

EXIT_USAGE = 2


def build_parser() -> argparse.ArgumentParser:
    from viscover import __version__
    from viscover.bus.config import add_zenoh_arguments
    from viscover.control import cliargs as ca
    from viscover.protocol.auth import add_auth_arguments

    ap = ca.ArgumentParser(
        prog="agentd",
        description="One viscover agent: receives its position from worldsim, exchanges "
                    "positions with the agents that need them, and commands its velocity "
                    "toward the centroid of its visibility-limited Voronoi cell.")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("--id", type=ca.nonnegative_int, required=True,
                    help="agent id (index in the scenario), >= 0")
    ap.add_argument("--scenario", required=True, type=ca.ScenarioFile(),
                    help="scenario JSON or a shipped scenario's name (the known map)")
    ap.add_argument("--run", default="run", type=ca.RunId(),
                    help="run id: keys are viscover/<run>/...")
    add_zenoh_arguments(ap, endpoint=ca.Endpoint(), config=ca.Json5File(template=True))
    add_auth_arguments(ap, key_file=ca.InputFile(text=True, what="key file"))
    ap.add_argument("--spawned", type=ca.nonnegative_int, default=None, metavar="K",
                    help="agents worldsim may spawn (its --spawn list): ids up to the "
                         "scenario's + K are of this run, any other is ignored (default: the "
                         "key file's roster, else 0)")
    ap.add_argument("--mode", choices=[m.value for m in Mode], default="lockstep")
    ap.add_argument("--comm", choices=[c.value for c in Comm], default="neighbors",
                    help="neighbors: only those who need it; broadcast: everyone (baseline)")
    ap.add_argument("--hz", type=ca.positive_float, default=None,
                    help="--mode realtime: control rate (default 20)")
    ap.add_argument("--controller", choices=list(RUNTIME_CONTROLLERS), default="vlvc",
                    help="vlvc: this paper; the others: baselines (see viscover.control.law)")
    ap.add_argument("--map", choices=[m.value for m in MapMode], default="known", dest="map_mode",
                    help="known: the scenario's map; sensed: only worldsim's scans (uniform phi)")
    ap.add_argument("--delay-ms", type=ca.nonnegative_float, default=0.0,
                    help="fault injection: every cell takes this much longer to compute (the "
                         "agent keeps answering queries meanwhile)")
    ap.add_argument("--router-timeout", type=ca.positive_float, default=300.0,
                    help="seconds to hold still without a router before exiting (status 3)")
    ap.add_argument("--world-timeout", type=ca.positive_float, default=10.0,
                    help="seconds to wait for a vanished worldsim before exiting (status 3)")
    ap.add_argument("--profile-out", metavar="FILE", type=ca.OutputFile(),
                    help="benchmarking: at exit, write this agent's CPU time (cell jobs, zenoh's "
                         "threads, the rest) and its ticks as JSON")
    ca.add_common_arguments(ap)  # -q, -v, --log-level, --debug
    from viscover.control.robot import add_robot_arguments

    add_robot_arguments(ap, role="agent")
    return ap


def main(argv=None) -> int:
    """``agentd ARGS``: 0 done or stopped, 2 a bad argument (one line, before zenoh), 3
    worldsim or the router stayed away, 130 Ctrl-C before it started, 1 a bug (one line;
    ``--debug`` for the traceback)."""
    from viscover.control.cliargs import guarded

    return guarded("agentd", lambda: _main(argv), argv=argv)


def _main(argv) -> int:
    from viscover.control.cliargs import check_paths, log_level, needless

    parser = build_parser()
    args = parser.parse_args(argv)
    check_paths(parser, args)
    why = needless([("--hz", args.hz, args.mode == Mode.REALTIME.value, "--mode realtime")])
    if why:
        parser.error(why)
    args.hz = 20.0 if args.hz is None else args.hz
    logging.basicConfig(level=log_level(args),
                        format=f"%(asctime)s agentd[{args.id}] %(levelname)s %(message)s")
    try:
        pb = load_scenario(args.scenario)
        keys = RunKeys(args.run)
        if args.id < 0:
            raise ValueError("--id must be >= 0")
        from viscover.control.robot import agent_problem, faults_from_args, robot_model_from_args

        robot = robot_model_from_args(args)
        faults = faults_from_args(args, dt=pb.scenario.dt)
        pb = agent_problem(pb, robot.agent_margin)  # it plans in Q_(delta + margin)
        extra = {} if args.tick_timeout is None else {"tick_timeout": args.tick_timeout}
        config = AgentConfig(mode=Mode(args.mode), comm=Comm(args.comm),
                             map_mode=MapMode(args.map_mode),
                             controller=Controller(args.controller), hz=args.hz,
                             world_timeout=args.world_timeout, router_timeout=args.router_timeout,
                             lookahead=robot.lookahead, on_loss=args.on_loss, **extra)
        from viscover.protocol.auth import codec_from_args

        if args.spawned is not None and args.spawned < 0:
            raise ValueError(f"--spawned must be >= 0, got {args.spawned}")
        roster = None if args.spawned is None else len(pb.scenario.agents) + args.spawned
        codec = codec_from_args(args, run=args.run, me=args.id, roster=roster)
        if roster is None:
            roster = codec.ring.ids if codec.authenticated else len(pb.scenario.agents)
        if args.id >= roster:
            raise ValueError(f"--id {args.id} is not of this run: it has agents 0..{roster - 1} "
                             "(the scenario's and --spawned)")
        AgentCore(pb, args.id, keys, config=config, codec=codec, roster=roster)  # refuses
        # what cannot run, before zenoh
    except (ScenarioError, ValueError) as exc:
        print(f"agentd: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    import zenoh

    from viscover.bus import client_config
    from viscover.bus.config import connect_endpoints, open_client
    from viscover.bus.driver import ZenohDriver
    from viscover.bus.faults import FaultInjector
    from viscover.bus.link import router_zid

    conf = client_config(connect_endpoints(args), config_file=args.zenoh_config, role="agent",
                         ident=args.id)
    mark_tick: list[int] = []  # the tick closed when the profile's clocks were marked
    with open_client(conf, connect_endpoints(args)) as session:
        core = AgentCore(pb, args.id, keys, config=config, now=time.monotonic(),
                         router_zid=router_zid(session), wall_ns=time.time_ns(), codec=codec,
                         roster=roster)

        def first_tick_closed() -> bool:
            if core.closed_tick < 0:
                return False
            mark_tick.append(core.closed_tick)
            return True

        driver = ZenohDriver(
            session, core, token=keys.alive_agent(args.id),
            subscriptions=[keys.state(args.id), keys.pos_inbox(args.id), keys.world(),
                           keys.density()] + ([keys.frontier_inbox(args.id), keys.view_inbox(args.id)]
                                              if args.controller in TWO_PHASE else []),
            liveliness=[keys.alive_agents(), keys.alive_world()],
            compute=lambda job: run_job(pb, job), publisher_wait=("/pos/", "/cmd/"),
            compute_delay=args.delay_ms / 1000.0, faults=FaultInjector.of(faults),
            mark_when=first_tick_closed if args.profile_out else None)
        signal.signal(signal.SIGTERM, lambda *_: driver.stop())
        signal.signal(signal.SIGINT, lambda *_: driver.stop())
        code = driver.run()
    if args.profile_out:
        _write_profile(args.profile_out, driver, core, mark_tick)
    return code


def _write_profile(path, driver, core, mark_tick) -> None:
    """CPU seconds split into the cell jobs, zenoh's threads (the network and the
    callbacks that enqueue) and the rest of the main thread (the core: decode, decide,
    encode), with the ticks they were spent on: from the end of the first tick on (the
    start-up, discovery and tick 0, is left out; without a mark, everything)."""

    from viscover.control.fileio import atomic_write_json

    process, main, compute = driver.cpu_process, driver.cpu_main, driver.cpu_compute
    ticks = core.closed_tick + 1 if core.closed_tick >= 0 else 0
    if driver.mark is not None:
        process, main, compute = (process - driver.mark[0], main - driver.mark[1],
                                  compute - driver.mark[2])
        ticks = core.closed_tick - mark_tick[0]
    atomic_write_json(path, {
        "agent": core.id, "ticks": ticks,
        "cpu_s": process, "cell_s": compute,
        "messaging_s": max(process - main, 0.0),
        "rest_s": max(main - compute, 0.0),
        "sent_msgs": core.counters.sent_msgs, "recv_msgs": core.counters.recv_msgs})


if __name__ == "__main__":
    sys.exit(main())
