"""worldsim: the physics and the sensors of a run, and its flight recorder.

It integrates dp_i/dt = u_i with the commands the agents send, tells each agent its own
position (localisation in a common frame), records every message under
``viscover/<run>/**`` to MCAP, and never computes an agent's control.

Lockstep (default): tick t+1 starts only when every live agent has answered tick t.
An agent whose liveliness token disappears is dropped from the barrier at once, so a dead
agent never stalls the run; the others re-cover its area.

Realtime: a fixed-rate integrator in wall-clock time with the latest command of each
agent; nobody waits for anybody. A command carries the step the agent allowed itself
(its cell's radial extent), and worldsim never moves an agent farther than that on one
command, so a late agent cannot be carried out of its cell.

Router outage: when the router goes, zenoh deletes every agent's token locally; with no
router listed by the session those DELETEs are ignored and the run holds (lockstep: the
barrier waits; realtime: nobody moves) for up to ``--router-timeout`` seconds. When a
router is back, worldsim resends the open tick's states (every 2 s until the tick
completes: agents resend their positions and commands of that tick, receivers keep the
first copy), and after a grace of 5 s drops agents whose tokens did not come back.
Messages sent during the outage are lost, so the MCAP has a gap there.

Safety: a command that would put an agent closer than delta to a wall (Theorem 1 says
the control law never does) is refused and counted (``unsafe_commands``); violations of
Q_delta in the recorded trajectory are counted too, never clamped silently.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import queue
import signal
import sys
import threading
import time

import numpy as np
import zenoh

from viscover.bus import client_config
from viscover.bus.config import add_zenoh_arguments, connect_endpoints
from viscover.bus.link import Departures, RouterWatch
from viscover.bus.publishers import PublisherCache
from viscover.protocol import messages as m
from viscover.protocol.keys import RunKeys
from viscover.control.options import (OptionError, check_spawns, load_density_schedule,
                                      parse_spawns)
from viscover.control.problem import Problem, ScenarioError, load_scenario

from .dynamics import integrate
from .recorder import Recorder
from .simulate import count_collisions

__all__ = ["WorldSim", "main"]

log = logging.getLogger("worldsim")

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_ROUTER_GONE = 3
EXIT_NO_AGENTS = 4


class WorldSim:
    def __init__(self, session: zenoh.Session, keys: RunKeys, problem: Problem, *,
                 mode: str = "lockstep", steps: int | None = None, record: str | None = None,
                 start_timeout: float = 60.0, hz: float = 50.0, time_scale: float = 1.0,
                 metadata: dict | None = None, scene_publisher=None, safety: bool = True,
                 spawns: dict[int, tuple[float, float]] | None = None,
                 density_schedule=None, sensor: str | None = None, beams: int = 360,
                 sensor_range: float | None = None, router_timeout: float = 300.0):
        self.s = session
        self.keys = keys
        self.pb = problem
        self.mode = mode
        scn = problem.scenario
        self.steps = scn.max_steps if steps is None else steps
        self.start_timeout = start_timeout
        self.hz = hz
        self.time_scale = time_scale
        self.n0 = len(scn.agents)
        self.spawns = dict(sorted((spawns or {}).items()))
        if self.spawns and list(self.spawns) != list(range(self.n0, self.n0 + len(self.spawns))):
            raise ValueError(f"spawned agents must have ids {self.n0}..; got {list(self.spawns)}")
        self.n = self.n0 + len(self.spawns)
        self.pos = np.asarray(list(scn.agents) + list(self.spawns.values()), dtype=float).reshape(-1, 2)
        self.schedule = {c.tick: c.density.model_dump() for c in
                         (density_schedule.changes if density_schedule else [])}
        self.density_version = 0
        self.density_spec = None
        self._density_sent: dict[int, int] = {}
        self.sensor = sensor
        self.beams = beams
        self.sensor_range = sensor_range
        if sensor is not None:
            from viscover.geometry.sensing import environment_of_region

            self._q_env = environment_of_region(problem.env.region)
        self.events: queue.Queue = queue.Queue()
        self.alive: set[int] = set()
        self.stop = threading.Event()
        self.violations = 0
        self.unsafe = 0
        self.collisions = 0
        self.safety = safety
        self.running = False
        self.joins = 0
        self.dropped = 0
        self.router_timeout = router_timeout
        self.offline_since: float | None = None
        self.router_gave_up = False  # the run ended after --router-timeout without a router
        self._resend_at: float | None = None
        self._reconcile_at: float | None = None
        self.outages = 0
        self.departures: Departures | None = None  # made in run(), with the RouterWatch
        self.stats: dict[int, m.Stats] = {}
        self.trajectory: list[list[list[float]]] = []
        self.ticks = 0
        self.converged = False
        self.max_error = math.inf
        self.wall = 0.0
        self.scene_publisher = scene_publisher
        self.recorder = None
        if record:
            meta = {"scenario": {"json": scn.model_dump_json()},
                    "run": {k: str(v) for k, v in (metadata or {}).items()}}
            meta["run"].update({"run_id": keys.run, "mode": mode, "steps": str(self.steps)})
            extra = scene_publisher.schemas() if scene_publisher else None
            self.recorder = Recorder(record, keys, metadata=meta, extra_schemas=extra)
        self._pubs = PublisherCache(session, wait_for=("/state/",))

    # -- plumbing -------------------------------------------------------------------
    def _send(self, key: str, msg) -> None:
        self._pubs.get(key).put(m.encode(msg))

    def _scene(self, *args) -> None:
        """Visualisation must never stop the physics: errors are logged and skipped."""
        if self.scene_publisher is None:
            return
        try:
            self.scene_publisher.publish(*args)
        except Exception:  # noqa: BLE001
            log.exception("could not publish the Foxglove scene; disabling it")
            self.scene_publisher = None

    def _on_all(self, sample: zenoh.Sample) -> None:
        if self.recorder is not None:
            self.recorder.put(str(sample.key_expr), sample.payload.to_bytes())

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        self.events.put(("cmd", str(sample.key_expr), sample.payload.to_bytes()))

    def _on_stats(self, sample: zenoh.Sample) -> None:
        self.events.put(("stats", str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        # a DELETE is judged later, against the router link (bus.link.Departures)
        self.events.put(("alive", str(sample.key_expr),
                         (sample.kind == zenoh.SampleKind.PUT, time.monotonic())))

    def _on_router(self, zid) -> None:
        now = time.monotonic()
        if zid is None:
            log.warning("router unreachable: holding the run until it is back")
            self.offline_since = now
            self.outages += 1
        elif self.offline_since is not None:
            log.warning("router back after %.1fs: resending the open tick", now - self.offline_since)
            self.offline_since = None
            self._resend_at = now + 1.0     # clients need a moment to redeclare
            self._reconcile_at = now + 5.0  # then whoever is not back is gone

    def _after_outage(self, tick: int, max_step: float, barrier: set[int], cmds) -> None:
        """Resend the open tick and drop agents that did not come back (lockstep)."""
        self._reconcile()
        now = time.monotonic()
        if self._resend_at is not None and now >= self._resend_at:
            self._resend_at = now + 2.0
            self._publish_states(tick, max_step, only=sorted(barrier & self.alive))

    def _reconcile(self) -> None:
        """After an outage, drop the agents whose liveliness tokens did not come back.

        Only through a link that stayed up throughout: a query through a broken one
        returns nobody, at once, and would drop everybody."""
        if self._reconcile_at is None or time.monotonic() < self._reconcile_at:
            return
        there = self.departures.watch.tokens((self.keys.alive_agents(),), min_up=1.0)
        if there is None:
            self._reconcile_at = time.monotonic() + 0.5  # ask again once it is steady
            return
        self._reconcile_at = None
        back = {self.keys.last_int(key) for key in there}
        for k in sorted(self.alive - back):
            log.warning("agent %d did not come back after the outage: dropped", k)
            self._depart(k)

    def _handle(self, ev, cmds: dict[int, m.Command], tick: int | None) -> None:
        kind, key, data = ev
        if kind == "router":
            self._on_router(data)
            return
        if kind == "alive":
            k = self.keys.last_int(key)
            up, at = data
            if k is None or k >= self.n:
                return
            if up:
                self.departures.returned(k)
                if self.running and k not in self.alive:
                    self.joins += 1  # tells agents to distrust their completeness radii
                    log.info("agent %d joined (epoch %d)", k, self.joins)
                self.alive.add(k)
            else:
                self.departures.deleted(k, at)  # a departure once the link is seen up
            return
        sender = self.keys.last_int(key)
        try:
            msg = m.decode(data, m.Command if kind == "cmd" else m.Stats)
        except m.DecodeError:
            self.dropped += 1
            return
        if sender is None or msg.sender != sender or sender >= self.n:
            self.dropped += 1
            return
        if kind == "stats":
            self.stats[sender] = msg
            return
        if tick is not None and msg.tick != tick:
            if self.mode == "lockstep":
                self.dropped += 1  # stale or from the future
                return
        if self.mode == "lockstep" and sender in cmds:
            self.dropped += 1  # a second command for the same tick: keep the first
            return
        cmds[sender] = msg

    def _pump(self, cmds, tick, timeout: float) -> bool:
        try:
            ev = self.events.get(timeout=min(timeout, 0.1))
        except queue.Empty:
            ev = None
        if ev is not None:
            self._handle(ev, cmds, tick)
        for k in self.departures.confirmed() if self.departures else []:
            self._depart(k)
        return ev is not None

    def _depart(self, k: int) -> None:
        if k in self.alive:
            self.alive.discard(k)
            self._density_sent.pop(k, None)  # a restarted agent needs the density again
            log.info("agent %d gone", k)

    # -- physics ----------------------------------------------------------------------
    def _apply(self, cmds: dict[int, m.Command], dt: float, limit: dict[int, float] | None = None):
        """Integrate one step; refuse commands that would leave Q_delta (true delta)."""
        env = self.pb.env
        vel = np.zeros_like(self.pos)
        for i, c in cmds.items():
            if i in self.alive:
                vel[i] = c.velocity
        new = integrate(self.pos, vel, dt)
        if limit is not None:
            for i, cap in limit.items():
                d = new[i] - self.pos[i]
                n = float(np.hypot(*d))
                if n > cap:
                    new[i] = self.pos[i] + d * (cap / n)
        moved = np.flatnonzero(np.any(new != self.pos, axis=1))
        if len(moved):
            ok = env.in_true_free_space(new[moved])
            for i in moved[~ok]:
                self.unsafe += 1
                if self.safety:
                    log.warning("refused command of agent %d: would leave Q_delta", i)
                    new[i] = self.pos[i]
        self.collisions += len(count_collisions(env.region, self.pos, new))
        step = float(np.hypot(*(new - self.pos).T).max(initial=0.0))
        self.pos = new
        bad = ~env.in_true_free_space(self.pos)
        self.violations += int(bad.sum())
        return step

    def _check_router_timeout(self) -> None:
        if self.offline_since is not None and \
                time.monotonic() - self.offline_since > self.router_timeout:
            log.error("router unreachable for %.0fs: ending the run", self.router_timeout)
            self.router_gave_up = True
            self.stop.set()

    def _wait_for_agents(self) -> bool:
        deadline = time.monotonic() + self.start_timeout
        while len(self.alive & set(range(self.n0))) < self.n0 and not self.stop.is_set():
            if time.monotonic() > deadline:
                return False
            self._pump({}, None, 0.1)
        return not self.stop.is_set()

    def _publish_states(self, tick: int, max_step: float, only=None) -> None:
        now = time.time_ns()
        if tick in self.schedule and only is None:
            self.density_version += 1
            self.density_spec = self.schedule[tick]
            self._send(self.keys.density(), m.DensityUpdate(tick=tick, density=self.density_spec,
                                                            stamp_ns=now))
        for i in sorted(self.alive) if only is None else only:
            p = self.pos[i]
            dens = None
            if self._density_sent.get(i, 0) != self.density_version:
                dens = self.density_spec
                self._density_sent[i] = self.density_version
            self._send(self.keys.state(i), m.State(agent=i, tick=tick, position=(float(p[0]), float(p[1])),
                                                  max_step=max_step, epoch=self.joins,
                                                  density=dens, scan=self._scan(p), stamp_ns=now))

    def _scan(self, p):
        """The sensor: visibility polygon of Q from p (exact, or a lidar approximation)."""
        if self.sensor is None:
            return None
        from viscover.geometry.sensing import scan_exact, scan_lidar

        if self.sensor == "exact":
            v, flags = scan_exact(self._q_env, p, max_range=self.sensor_range)
        else:
            v, flags = scan_lidar(self._q_env, p, self.beams, max_range=self.sensor_range)
        return m.Scan(vertices=[(float(x), float(y)) for x, y in v],
                      obstacle=[bool(f) for f in flags], max_range=self.sensor_range)

    # -- loops ------------------------------------------------------------------------
    def _run_lockstep(self, progress=None) -> None:
        dt = self.pb.scenario.dt
        tol = self.pb.scenario.tolerance
        max_step = 0.0
        for t in range(self.steps + 1):
            if self.stop.is_set():
                break
            self.trajectory.append(self.pos.tolist())
            barrier = set(self.alive)  # an agent that joins mid-tick starts next tick
            self._publish_states(t, max_step)
            cmds: dict[int, m.Command] = {}
            while not self.stop.is_set():
                missing = [i for i in barrier & self.alive if i not in cmds]
                if not missing:
                    break
                self._pump(cmds, t, 0.2)
                if self._resend_at is not None or self._reconcile_at is not None:
                    self._after_outage(t, max_step, barrier, cmds)
                self._check_router_timeout()
            self._resend_at = None
            self.ticks = t
            errs = [math.hypot(c.centroid[0] - c.position[0], c.centroid[1] - c.position[1])
                    for i, c in cmds.items() if i in self.alive]
            self.max_error = max(errs, default=0.0)
            if t % 5 == 0:  # the 3D view needs no more; it costs ~25 % of a tick at N = 16
                self._scene(t, self.pos, cmds, self.alive)
            self._send(self.keys.tick(), m.TickSummary(tick=t, max_error=self.max_error,
                                                      live=len(self.alive), violations=self.violations,
                                                      stamp_ns=time.time_ns()))
            if progress:
                progress(t, self.max_error, len(self.alive))
            if self.alive and self.max_error < tol:
                self.converged = True
                break
            if t == self.steps or not self.alive:
                break
            max_step = self._apply(cmds, dt)

    def _run_realtime(self, progress=None) -> None:
        """Integrate at ``hz`` in wall-clock time (scaled) with the latest commands."""
        dt_sim = self.pb.scenario.dt
        tol = self.pb.scenario.tolerance
        period = 1.0 / self.hz
        cmds: dict[int, m.Command] = {}
        travelled: dict[int, float] = {}
        seen_tick: dict[int, int] = {}
        max_step = 0.0
        last = time.monotonic()
        for t in range(self.steps + 1):
            if self.stop.is_set():
                break
            while self.offline_since is not None and not self.stop.is_set():
                self._pump(cmds, None, 0.2)  # no router: nobody hears anything, nobody moves
                self._check_router_timeout()
                last = time.monotonic()
            self.trajectory.append(self.pos.tolist())
            self._publish_states(t, max_step)
            deadline = last + period
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._pump(cmds, None, remaining)
            self._reconcile()  # realtime needs no resend: states go out every step
            now = time.monotonic()
            h = (now - last) * self.time_scale  # simulated seconds since the last step
            last = now
            # each command allows at most dt_sim * |u| of travel (the agent's clipped step)
            limit = {}
            for i, c in cmds.items():
                if seen_tick.get(i) != c.tick:
                    seen_tick[i] = c.tick
                    travelled[i] = 0.0
                allowed = math.hypot(*c.velocity) * dt_sim - travelled.get(i, 0.0)
                limit[i] = max(allowed, 0.0)
            before = self.pos.copy()
            max_step = self._apply(cmds, h, limit)
            for i in cmds:
                travelled[i] = travelled.get(i, 0.0) + float(np.hypot(*(self.pos[i] - before[i])))
            self.ticks = t
            errs = [math.hypot(c.centroid[0] - c.position[0], c.centroid[1] - c.position[1])
                    for i, c in cmds.items() if i in self.alive]
            self.max_error = max(errs, default=math.inf)
            if t % 5 == 0:
                self._scene(t, self.pos, cmds, self.alive)
            self._send(self.keys.tick(), m.TickSummary(tick=t, max_error=min(self.max_error, 1e9),
                                                      live=len(self.alive), violations=self.violations,
                                                      stamp_ns=time.time_ns()))
            if progress:
                progress(t, self.max_error, len(self.alive))
            if len(errs) == len(self.alive) and self.alive and self.max_error < tol:
                self.converged = True
                break

    def run(self, progress=None) -> int:
        k = self.keys
        subs = [self.s.declare_subscriber(k.everything(), self._on_all),
                self.s.declare_subscriber(k.cmd_all(), self._on_cmd),
                self.s.declare_subscriber(f"{k.prefix}/stats/*", self._on_stats)]
        lsub = self.s.liveliness().declare_subscriber(k.alive_agents(), self._on_alive, history=True)
        token = self.s.liveliness().declare_token(k.alive_world())
        watch = RouterWatch(self.s, lambda zid: self.events.put(("router", None, zid)), self.stop)
        self.departures = Departures(watch)
        watch.start()
        t0 = time.monotonic()
        try:
            self._send(k.world(), m.World(status="waiting", stamp_ns=time.time_ns()))
            if not self._wait_for_agents():
                if not self.stop.is_set():
                    log.error("only %d of %d agents came up within %.0fs", len(self.alive), self.n,
                              self.start_timeout)
                    return EXIT_NO_AGENTS
                return EXIT_OK
            if self.scene_publisher is not None:
                self.scene_publisher.publish_static()
            self._send(k.world(), m.World(status="running", live=sorted(self.alive),
                                          stamp_ns=time.time_ns()))
            t0 = time.monotonic()
            self.running = True
            if self.mode == "lockstep":
                self._run_lockstep(progress)
            else:
                self._run_realtime(progress)
            self.wall = time.monotonic() - t0  # the loop only, not start-up or shutdown
            self.final_live = sorted(self.alive)
            self._send(k.world(), m.World(status="done", tick=self.ticks, live=self.final_live,
                                          stamp_ns=time.time_ns()))
            # collect the agents' last counters
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline and not self.stop.is_set():
                self._pump({}, None, 0.05)
            return EXIT_ROUTER_GONE if self.router_gave_up else EXIT_OK
        finally:
            if not self.wall:
                self.wall = time.monotonic() - t0
            token.undeclare()
            lsub.undeclare()
            for s in subs:
                s.undeclare()
            if self.recorder is not None:
                self.recorder.close()

    def summary(self) -> dict:
        agents = {}
        for i in range(self.n):
            st = self.stats.get(i)
            agents[str(i)] = ({"sent_msgs": st.sent_msgs, "sent_bytes": st.sent_bytes,
                               "recv_msgs": st.recv_msgs, "recv_bytes": st.recv_bytes,
                               "queries": st.queries, "query_replies": st.query_replies,
                               "dropped": st.dropped} if st else None)
        return {"scenario": self.pb.scenario.name, "run": self.keys.run, "mode": self.mode,
                "final_positions": self.pos.tolist(), "ticks": self.ticks,
                "converged": self.converged, "max_error": self.max_error,
                "violations": self.violations, "unsafe_commands": self.unsafe,
                "collisions": self.collisions,
                "dropped_messages": self.dropped, "router_outages": self.outages,
                "router_gave_up": self.router_gave_up,
                "live_agents": getattr(self, "final_live", sorted(self.alive)),
                "wall_time_s": self.wall, "agents": agents, "trajectory": self.trajectory}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="worldsim",
        description="The viscover simulator process: integrates the robots' motion from "
                    "the agents' commands, tells each agent its position, and records all "
                    "traffic of the run to MCAP.")
    from viscover import __version__

    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("--scenario", required=True)
    ap.add_argument("--run", default="run", help="run id: keys are viscover/<run>/...")
    add_zenoh_arguments(ap)
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument("--steps", type=int, help="tick limit (default: the scenario's max_steps)")
    ap.add_argument("--record", metavar="RUN.mcap", help="record all traffic to this MCAP")
    ap.add_argument("--summary", metavar="SUMMARY.json", help="write the run summary here")
    ap.add_argument("--start-timeout", type=float, default=60.0,
                    help="seconds to wait for all agents to come up")
    ap.add_argument("--hz", type=float, default=50.0, help="realtime integration rate")
    ap.add_argument("--time-scale", type=float, default=1.0,
                    help="realtime: simulated seconds per wall-clock second")
    ap.add_argument("--no-foxglove", action="store_true", help="do not publish SceneUpdates")
    ap.add_argument("--spawn", action="append", default=[], metavar="TICK:X,Y",
                    help="an agent that may join at TICK at (X, Y); ids continue after the "
                         "scenario's, in the order given")
    ap.add_argument("--density-schedule", metavar="FILE",
                    help='JSON {"changes": [{"tick": T, "density": {...}}, ...]}')
    ap.add_argument("--sensor", choices=["exact", "lidar"],
                    help="send each agent its scan (visibility polygon of Q) with its state")
    ap.add_argument("--beams", type=int, default=360, help="lidar: number of beams")
    ap.add_argument("--sensor-range", type=float, help="sensor range (default unlimited)")
    ap.add_argument("--no-safety", action="store_true",
                    help="apply commands that bring an agent closer than delta to a wall "
                         "(for baselines: their collisions are counted, not prevented)")
    ap.add_argument("--router-timeout", type=float, default=300.0,
                    help="seconds to hold the run without a router before ending it "
                         "(exit status 3; the MCAP is finished)")
    ap.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s worldsim %(levelname)s %(message)s")
    try:
        pb = load_scenario(args.scenario)
        keys = RunKeys(args.run)
    except (ScenarioError, ValueError) as exc:
        print(f"worldsim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    connect = connect_endpoints(args)
    try:
        spawn_list = parse_spawns(args.spawn)
        check_spawns(pb.env, spawn_list)
        spawns = {len(pb.scenario.agents) + k: s.position for k, s in enumerate(spawn_list)}
        schedule = load_density_schedule(args.density_schedule) if args.density_schedule else None
    except OptionError as exc:
        print(f"worldsim: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    conf = client_config(connect, config_file=args.zenoh_config, role="world", ident=None)
    with zenoh.open(conf) as session:
        scene = None
        if not args.no_foxglove:
            try:
                from viscover.worldsim.foxglove import ScenePublisher

                scene = ScenePublisher(session, keys, pb)
            except ImportError:
                scene = None
        sim = WorldSim(session, keys, pb, mode=args.mode, steps=args.steps, record=args.record,
                       start_timeout=args.start_timeout, hz=args.hz, time_scale=args.time_scale,
                       metadata={"scenario_file": args.scenario}, scene_publisher=scene,
                       safety=not args.no_safety, spawns=spawns, density_schedule=schedule,
                       sensor=args.sensor, beams=args.beams, sensor_range=args.sensor_range,
                       router_timeout=args.router_timeout)

        def _stop(signum, frame):
            sim.stop.set()

        signal.signal(signal.SIGTERM, _stop)
        signal.signal(signal.SIGINT, _stop)
        code = sim.run()
        if args.summary:
            from viscover.tools.fileio import atomic_write_json

            atomic_write_json(args.summary, sim.summary())
        return code


if __name__ == "__main__":
    sys.exit(main())
