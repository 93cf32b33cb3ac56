"""``viscover run --transport memory``: the same cores, one process, one in-memory bus.

The world core and every agent core run here over :class:`bus.memory.MemoryBus`, with
the bytes, keys, queries and liveliness tokens a zenoh run has, so a lockstep run makes
the same decisions, sends the same position messages (tick by tick, sender by sender,
recipient by recipient) and writes the same MCAP (channels, topics, schemas, metadata)
as the distributed run, and returns the same summary.

Scheduling, which is what makes it deterministic and fast:

1. deliver everything on the bus (FIFO; cores answer with more puts, queries, replies);
2. when the bus is quiet, run every outstanding cell job of every agent at once on the
   worker pool (``control.pool``), and hand the results back in request order;
3. when nothing at all is pending, advance the virtual clock to the earliest deadline
   and wake the cores that asked for it (timeouts never race real time).

Authentication as over zenoh: unless ``opts.insecure``, each core gets its own keyring
of the run's secrets (``protocol.auth``) and seals and opens through the same codec, so
the bus carries the same tagged bytes; the recorder checks them and records bodies.

Lockstep only: realtime mode is wall-clock behaviour, which this transport does not
imitate (use zenoh). Agents spawned with ``--spawn`` start when the tick summary of their
tick goes out; ``--retire`` stops an agent the same way, as the launcher does.

Robots and faults (``opts.robot``, ``opts.faults``; ``control.robot``): worldsim gets the
robot model; the agents and the worker pool plan in Q contracted by delta + the model's
agent margin; position messages between agents go through the bus's fault injector,
late ones held on the virtual clock (step 3 releases them like a deadline).
"""

from __future__ import annotations

import logging
import sys
import time
import uuid
from dataclasses import dataclass, field

from viscover.agentd.compute import run_job
from viscover.agentd.core import TWO_PHASE, AgentConfig, AgentCore
from viscover.bus.events import (Compute, Computed, Exit, Finalize, Get, Liveliness,
                                 LivelinessGet, Message, Put, QueryArrived, QueryDone,
                                 QueryReply, Reply, SetQueryables, Stop, Timer)
from viscover.bus.memory import MemoryBus
from viscover.control.law import Controller
from viscover.control.options import Comm, MapMode, Mode, load_density_schedule
from viscover.bus.faults import FaultInjector
from viscover.control.pool import WorkerPool
from viscover.control.problem import load_scenario
from viscover.control.robot import NetFaults, RobotModel, agent_problem, lossy_tick_timeout
from viscover.protocol import messages as m
from viscover.protocol.keys import RunKeys
from viscover.worldsim.core import WorldConfig, WorldCore
from viscover.worldsim.recorder import Recorder, run_metadata

__all__ = ["run_in_memory", "MemoryRun"]

log = logging.getLogger("viscover.inmemory")


@dataclass
class _Node:
    """One core on the bus, with its subscriptions and queryables."""

    core: object
    ident: object
    token: str
    queryables: dict = field(default_factory=dict)
    subs: list = field(default_factory=list)
    exited: int | None = None


class MemoryRun:
    """A run of the cores over an in-memory bus (see the module docstring)."""

    def __init__(self, opts, *, workers: int | None = None, progress=None, on_tick=None,
                 tap=None):
        if Mode(opts.mode) is not Mode.LOCKSTEP:
            raise ValueError("--transport memory runs lockstep only (realtime is wall-clock "
                             "behaviour: use --transport zenoh)")
        self.opts = opts
        self.pb = load_scenario(opts.scenario)
        scn = self.pb.scenario
        self.run_id = opts.run_id or f"r{uuid.uuid4().hex[:10]}"
        self.keys = RunKeys(self.run_id)
        self.n0 = len(scn.agents)
        self.steps = opts.steps if opts.steps is not None else scn.max_steps
        self.now = 0.0
        self.wall0 = time.time_ns()
        self.bus = MemoryBus()
        from viscover.tools.launcher import make_secrets, observer_codec

        self.secrets = make_secrets(opts, self.run_id, self.n0)
        self.roster = self.n0 + len(opts.spawn)
        self._observer = observer_codec(self.secrets)
        robot = getattr(opts, "robot", None) or RobotModel()
        faults = getattr(opts, "faults", None) or NetFaults()
        self.bus.faults = FaultInjector.of(faults)
        self.bus.clock = lambda: self.now
        # the agents plan in Q_{delta + margin}; worldsim keeps the true problem
        self.agent_pb = agent_problem(self.pb, robot.agent_margin)
        # the pool forks before any thread exists (the recorder starts one)
        self.pool = WorkerPool(self.agent_pb, workers)
        self.progress = progress
        self.on_tick = on_tick
        timeout = getattr(opts, "tick_timeout", None)
        if timeout is None:
            timeout = lossy_tick_timeout(faults, scn.dt)
        self.agent_cfg = AgentConfig(mode=Mode.LOCKSTEP, comm=Comm(opts.comm),
                                     map_mode=MapMode(opts.map_mode),
                                     controller=Controller(opts.controller),
                                     lookahead=robot.lookahead,
                                     on_loss=getattr(opts, "on_loss", "query"),
                                     **({} if timeout is None else {"tick_timeout": timeout}))
        sensed = MapMode(opts.map_mode) is MapMode.SENSED
        self.world_cfg = WorldConfig(
            mode=Mode.LOCKSTEP, steps=opts.steps, safety=Controller(opts.controller) is Controller.VLVC,
            sensor=opts.sensor if sensed else None, beams=opts.beams,
            sensor_range=opts.sensor_range, robot=robot,
            **({} if getattr(opts, "join_grace", None) is None else {"join_grace": opts.join_grace}))
        spawns = {self.n0 + k: (x, y) for k, (_, x, y) in enumerate(opts.spawn)}
        schedule = load_density_schedule(opts.density_schedule) if opts.density_schedule else None
        self.schedule = sorted([(t, "spawn", self.n0 + k) for k, (t, _, _) in enumerate(opts.spawn)] +
                               [(t, "retire", i) for t, i in opts.retire])
        self.recorder = None
        if opts.record:
            meta = run_metadata(scn, self.keys, mode="lockstep", steps=self.steps,
                                extra={"scenario_file": opts.scenario})
            self.recorder = Recorder(opts.record, self.keys, metadata=meta,
                                     problem=self.pb if opts.foxglove else None,
                                     codec=self._codec("w"), roster=self.roster)
            self.bus.subscribe(self.keys.everything(),
                               lambda key, data: self.recorder.put(key, data, time.time_ns()))
        self.bus.subscribe(self.keys.tick(), self._on_tick)
        if tap is not None:  # e.g. the live Foxglove view: every message of the run
            self.bus.subscribe(self.keys.everything(), self._tap(tap))
        self.world = WorldCore(self.pb, self.keys, config=self.world_cfg, spawns=spawns,
                               schedule=schedule, now=self.now, routerless=True,
                               wall_ns=self.wall0, codec=self._codec("w"))
        self.nodes: dict[object, _Node] = {}
        self.computes: list[tuple[_Node, Compute]] = []
        self.started = time.monotonic()

    def _codec(self, who):
        """``who``'s own codec (the plain one without authentication)."""
        if self.secrets is None:
            from viscover.protocol.codec import PLAIN

            return PLAIN
        from viscover.protocol.auth import AuthCodec

        return AuthCodec(self.secrets.keyring(who))

    def _tap(self, tap):
        def cb(key, data):
            try:  # the checked body, as a viewer on the zenoh bus gets it
                body, _ = self._observer.open(data, key=key)
            except m.DecodeError:
                return
            tap(key, body, time.time_ns())
        return cb

    # -- nodes -----------------------------------------------------------------------------
    def _add_world(self) -> None:
        node = _Node(self.world, "world", self.keys.alive_world())
        self.nodes["world"] = node
        k = self.keys
        for expr in (k.cmd_all(), f"{k.prefix}/stats/*"):
            node.subs.append(self.bus.subscribe(expr, self._deliver_message(node)))
        self.bus.subscribe_liveliness(k.alive_agents(), self._deliver_live(node))
        self.bus.declare_token(node.token)
        self._execute(node, self.world.start(self.now))

    def _add_agent(self, i: int) -> None:
        core = AgentCore(self.agent_pb, i, self.keys, config=self.agent_cfg, now=self.now,
                         routerless=True, wall_ns=self.wall0, codec=self._codec(i),
                         roster=self.roster)
        node = _Node(core, i, self.keys.alive_agent(i))
        self.nodes[i] = node
        k = self.keys
        extra = (k.frontier_inbox(i), k.view_inbox(i)) if self.agent_cfg.controller.value \
            in TWO_PHASE else ()
        for expr in (k.state(i), k.pos_inbox(i), k.world(), k.density(), *extra):
            node.subs.append(self.bus.subscribe(expr, self._deliver_message(node)))
        self.bus.subscribe_liveliness(k.alive_agents(), self._deliver_live(node))
        self.bus.subscribe_liveliness(k.alive_world(), self._deliver_live(node))
        self._execute(node, core.start(self.now))
        self.bus.declare_token(node.token)

    def _deliver_message(self, node: _Node):
        def cb(key, payload):
            self._handle(node, Message(key, payload))
        return cb

    def _deliver_live(self, node: _Node):
        def cb(key, alive):
            self._handle(node, Liveliness(key, alive))
        return cb

    def _handle(self, node: _Node, event) -> None:
        if node.exited is not None:
            if isinstance(event, QueryArrived):
                self.bus.finalize(event.handle)
            return
        self._execute(node, node.core.handle(event, self.now))

    # -- actions -------------------------------------------------------------------------------
    def _execute(self, node: _Node, actions) -> None:
        for a in actions:
            match a:
                case Put(key=key, payload=payload):
                    self.bus.put(key, payload)
                case Get(request=req, keys=keys, payload=payload):
                    self.bus.get(keys, payload,
                                 lambda key, data, req=req: self._handle(node, QueryReply(req, key, data)),
                                 lambda req=req: self._handle(node, QueryDone(req)))
                case LivelinessGet(request=req, keys=keys):
                    there = frozenset().union(*(self.bus.tokens(k) for k in keys))
                    self.bus.queue.append((self._handle, node, QueryDone(req, there)))
                case Reply(handle=h, key=key, payload=payload):
                    self.bus.reply(h, key, payload)
                case Finalize(handle=h):
                    self.bus.finalize(h)
                case SetQueryables(keys=keys):
                    for key in [q for q in node.queryables if q not in keys]:
                        self.bus.undeclare_queryable(node.queryables.pop(key))
                    for key in sorted(keys - set(node.queryables)):
                        node.queryables[key] = self.bus.declare_queryable(
                            key, lambda h, expr, data: self._handle(node, QueryArrived(h, expr, data)))
                case Compute():
                    self.computes.append((node, a))
                case Exit(code=code):
                    self._exit(node, code)

    def _exit(self, node: _Node, code: int) -> None:
        node.exited = code
        for sub in node.subs:
            self.bus.unsubscribe(sub)
        for q in node.queryables.values():
            self.bus.undeclare_queryable(q)
        node.queryables.clear()
        self.bus.undeclare_token(node.token)

    def _on_tick(self, key, payload) -> None:
        try:
            msg = self._observer.decode(payload, m.TickSummary, key=key)
        except m.DecodeError:
            return
        if self.progress is not None:
            self.progress(msg)
        if self.on_tick is not None:
            self.on_tick(msg)
        while self.schedule and self.schedule[0][0] <= msg.tick:
            _, what, ident = self.schedule.pop(0)
            if what == "spawn":
                self._add_agent(ident)
            elif ident in self.nodes and self.nodes[ident].exited is None:
                self._handle(self.nodes[ident], Stop())

    # -- the loop --------------------------------------------------------------------------------
    def _run_computes(self) -> None:
        batch, self.computes = self.computes, []
        results = self.pool.map(run_job, [c.job for _, c in batch])
        for (node, c), res in zip(batch, results):
            self._handle(node, Computed(c.request, res))

    def _wake(self) -> bool:
        """Advance the virtual clock to the earliest deadline; False if nobody has one."""
        live = [n for n in self.nodes.values() if n.exited is None]
        deadlines = [(n.core.deadline(), n) for n in live]
        due = [d for d, _ in deadlines if d is not None]
        late = self.bus.next_due()
        if not due and late is None:
            return False
        if late is not None and (not due or late <= min(due)):
            # a late message is due first (or with a timer): deliver it, and let the
            # cores see it before any timer of the same instant fires
            self.now = max(self.now, late)
            self.bus.release(self.now)
            return True
        self.now = max(self.now, min(due))
        for d, n in deadlines:
            if d is not None and d <= self.now and n.exited is None:
                self._handle(n, Timer())
        return True

    def run(self) -> dict:
        try:
            self._add_world()
            for i in range(self.n0):
                self._add_agent(i)
            while self.nodes["world"].exited is None:
                if self.bus.queue:
                    self.bus.run_queue()
                elif self.computes:
                    self._run_computes()
                elif not self._wake():
                    raise RuntimeError("the in-memory run is stuck: nothing to deliver and "
                                       "no deadline (a bug)")
            # the agents still up get 'done' and stop; let them finish their last words
            while self.bus.queue or self.computes:
                if self.bus.queue:
                    self.bus.run_queue()
                else:
                    self._run_computes()
        finally:
            for node in self.nodes.values():
                if node.exited is None and node.ident != "world":
                    self._execute(node, node.core.handle(Stop(), self.now))
            self.bus.run_queue()
            if self.recorder is not None:
                self.recorder.close()
            self.pool.close(now=sys.exc_info()[0] is not None)
        summary = self.world.summary()
        if self.recorder is not None:
            summary["recorder"] = self.recorder.counts()
        summary["wall_time_s"] = time.monotonic() - self.started
        summary["worldsim_exit"] = self.nodes["world"].exited
        summary["agent_exits"] = {str(i): n.exited for i, n in self.nodes.items() if i != "world"}
        summary["agents_stopped_after_run"] = []  # every core here ends with the world
        summary["run_id"] = self.run_id
        summary["transport"] = "memory"
        summary["virtual_time_s"] = self.now
        if self.bus.faults is not None:
            summary["faults"] = self.bus.faults.counts()
        return summary


def run_in_memory(opts, *, workers: int | None = None, progress=None, on_tick=None,
                  tap=None) -> dict:
    """Run a scenario over the in-memory bus; returns the run's summary. ``tap(key,
    payload, log_time_ns)`` sees every message of the run."""
    return MemoryRun(opts, workers=workers, progress=progress, on_tick=on_tick, tap=tap).run()
