"""The world's decisions as a sans-I/O state machine: barrier, integration, safety, scene.

:class:`WorldCore` is worldsim without its I/O. Fed the agents' commands and counters,
their liveliness and the router link (``handle(event, now)``, :mod:`bus.events`), it
returns what to publish (states, run status, tick summaries, density changes), and says
when it next needs to be woken (``deadline()``). (The Foxglove scene is derived from
the recorded traffic: ``worldsim.foxglove``.) It never
computes an agent's control, never sleeps and never reads a clock. The zenoh daemon
(``worldsim.daemon``) and the in-memory transport (``tools.inmemory``) drive it.

Phases: WAITING (for every scenario agent's liveliness token, up to ``start_timeout``),
RUNNING (lockstep: tick t+1 starts only when every live agent answered tick t, and an
agent whose token disappears leaves the barrier at once; realtime: a fixed-rate
integrator with the latest command of each agent), FINISHING (``world: done`` sent; the
agents' last counters are collected for a second), DONE.

Router outage: with no router nothing moves (lockstep: the barrier waits; realtime:
nobody is integrated). When a router is back, the open tick's states are resent
(``bus.outage.RESEND_AFTER``, then every ``RESEND_EVERY`` until the tick completes), and
agents whose tokens did not come back are dropped (``RECONCILE_AFTER``).

Joins (lockstep): a liveliness token carries no tag, so it alone cannot make anybody a
member for long. A member that joined by its token (at the start, or later) is waited
for in the barrier as before, but if no command with a valid tag for a tick sent to it
since comes within ``join_grace`` seconds (a forged token of an absent agent of the
roster: nobody stands behind it), it is no longer waited for: it becomes a *candidate*,
which gets every tick's state (a challenge) and is admitted again from the tick after
its first command for one of them (an older command would be a replay). A later token
of such an id makes it a candidate at once, so a forger cycling tokens costs the run one
grace per id. Honest joiners answer within the grace and see no difference.

Safety: a command that would put an agent closer than delta to a wall (Theorem 1 says
the control law never does) is refused and counted (``unsafe_commands``); violations of
Q_delta in the trajectory are counted too, never clamped silently.

Robots (``config.robot``, :class:`control.robot.RobotModel`; the default is the point
robot of before, untouched): speed and turn-rate limits, unicycles (the pose is
integrated here and sent in the state; the agent controls the point ``lookahead`` ahead
of the axle), the barrier certificate (:mod:`worldsim.barrier`), and localization noise
(each state carries the robot's own estimate). Every tick the smallest distance between
two robots and the pairs closer than 2R go in the tick summary.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass

import numpy as np

from viscover.bus import outage
from viscover.bus.events import (Exit, Liveliness, LivelinessGet, LinkPoll, Message, Put,
                                 QueryDone, Stop, Timer)
from viscover.control.options import Mode
from viscover.control.robot import RobotModel, agent_problem
from viscover.geometry.local import coincident_radius
from viscover.geometry.placement import nearest_clear_point, spot_taken
from viscover.protocol import messages as m
from viscover.protocol.codec import PLAIN, Codec
from viscover.protocol.keys import RunKeys

from .dynamics import (count_collisions, initial_headings, integrate, localize,
                       contact_pairs, lookahead_points, min_separation, unicycle_step)

__all__ = ["WorldConfig", "WorldCore", "WorldPhase", "EXIT_OK", "EXIT_ROUTER_GONE",
           "EXIT_NO_AGENTS"]

log = logging.getLogger("worldsim")

EXIT_OK = 0
EXIT_ROUTER_GONE = 3
EXIT_NO_AGENTS = 4


class WorldPhase(enum.Enum):
    WAITING = "waiting"
    RUNNING = "running"
    FINISHING = "finishing"
    DONE = "done"


@dataclass(frozen=True)
class WorldConfig:
    mode: Mode = Mode.LOCKSTEP
    steps: int | None = None          # None: the scenario's max_steps
    start_timeout: float = 60.0
    hz: float = 50.0                  # realtime integration rate
    time_scale: float = 1.0           # realtime: simulated seconds per wall-clock second
    safety: bool = True
    sensor: str | None = None         # "exact" | "lidar": scans in the states (map-free)
    beams: int = 360
    sensor_range: float | None = None
    router_timeout: float = 300.0
    collect_for: float = 1.0          # seconds to collect the last counters after "done"
    join_grace: float = 30.0          # lockstep: seconds a joiner may stay silent (Joins)
    robot: RobotModel = RobotModel()  # the robots' physics and sensing (default: points)


class WorldCore:
    """The simulator of a run: physics, sensors and the lockstep barrier.

    Parameters
    ----------
    problem : control.problem.Problem
    keys : RunKeys
    config : WorldConfig, keyword-only
    spawns : {id: (x, y)}, keyword-only: agents that may join later (ids after the
        scenario's, consecutive).
    schedule : protocol.scenario.DensitySchedule or None, keyword-only.
    now, routerless, router_zid, wall_ns, codec : as for :class:`agentd.core.AgentCore`.
    """

    def __init__(self, problem, keys: RunKeys, *, config: WorldConfig = WorldConfig(),
                 spawns: dict[int, tuple[float, float]] | None = None, schedule=None,
                 now: float = 0.0, routerless: bool = False, router_zid: str | None = None,
                 wall_ns: int = 0, codec: Codec = PLAIN):
        self.pb = problem
        self.codec = codec
        self.keys = keys
        self.cfg = config
        scn = problem.scenario
        self.steps = scn.max_steps if config.steps is None else config.steps
        self.n0 = len(scn.agents)
        self.spawns = dict(sorted((spawns or {}).items()))
        if self.spawns and list(self.spawns) != list(range(self.n0, self.n0 + len(self.spawns))):
            raise ValueError(f"spawned agents must have ids {self.n0}..; got {list(self.spawns)}")
        self.n = self.n0 + len(self.spawns)
        self.pos = np.asarray(list(scn.agents) + list(self.spawns.values()),
                              dtype=float).reshape(-1, 2)
        self._robots_init()
        self.schedule = {c.tick: c.density.model_dump() for c in
                         (schedule.changes if schedule else [])}
        self.density_version = 0
        self.density_spec = None
        self._density_sent: dict[int, int] = {}
        self._q_env = None
        if config.sensor is not None:
            from viscover.geometry.sensing import environment_of_region

            self._q_env = environment_of_region(problem.env.region)
        self._wall0 = int(wall_ns) - int(now * 1e9)
        self.link = outage.LinkTracker(router_zid, now, routerless=routerless)
        self.departures = outage.Departures(self.link)
        self.alive: set[int] = set()
        # spawned ids that have not stood on the map yet: one whose token comes while a
        # robot stands within 2R of its spawn point is put at the nearest clear point
        # (geometry.placement) and counted
        self._unplaced: set[int] = set(self.spawns)
        self.spawns_moved = 0
        self.spawns_overlapping = 0
        self.rejoins_moved = 0        # came back (or late) onto a robot: placed clear of it
        self.rejoins_overlapping = 0
        # lockstep joins (module docstring): member -> [since, first tick sent or None];
        # candidate -> first tick sent (or None); ids that let a grace pass
        self.unproven: dict[int, list] = {}
        self.candidates: dict[int, int | None] = {}
        self.suspects: set[int] = set()
        self.phase = WorldPhase.WAITING
        self.started_at = now
        self.run_began = now
        self.finished_at = now
        self.violations = 0
        self.unsafe = 0
        self.collisions = 0
        self.contacts = 0          # robot-pair ticks closer than 2R
        self.contact_events = 0    # pairs that came into contact
        self.min_sep = math.inf    # the smallest robot-robot distance of the run
        self.barrier_acts = 0      # robot-ticks whose command the barrier changed
        self.barrier_fallbacks = 0
        self.uncertified_cmds = 0  # commands whose agent could not certify its cell
        self._tick_sep: float | None = None
        self._tick_contacts = 0
        self._tick_barrier = 0
        self._in_contact: set = set()
        self.joins = 0
        self.dropped = 0
        self.outages = 0
        self.router_gave_up = False
        self.resend_at: float | None = None
        self.reconcile_at: float | None = None
        self._reconcile_request: int | None = None
        self._reconcile_began = 0.0
        self._requests = 0
        self.stats: dict[int, m.Stats] = {}
        self.trajectory: list[list[list[float]]] = []
        self._live: dict[int, set[int]] = {}  # tick -> the agents sent its state
        self.ticks = 0
        self.t = -1
        self.max_step = 0.0
        self.cmds: dict[int, m.Command] = {}
        self.barrier: set[int] = set()
        self.converged = False
        self.max_error = math.inf
        self.final_live: list[int] | None = None
        self.exit_code: int | None = None
        # realtime
        self.rt_last = now
        self.rt_next = now
        self.travelled: dict[int, float] = {}
        self.seen_tick: dict[int, int] = {}
        self._now = now
        self._out: list = []

    # -- the driver's interface -----------------------------------------------------------
    def start(self, now: float) -> list:
        self._now = now
        self.started_at = now
        self._put(self.keys.world(), m.World(status="waiting", stamp_ns=self._stamp(now)))
        self._maybe_begin(now)
        return self._take()

    def handle(self, event, now: float) -> list:
        self._now = now
        if self.phase is WorldPhase.DONE:
            return self._take()
        match event:
            case Message(key=key, payload=payload):
                self._on_message(key, payload, now)
            case Liveliness(key=key, alive=up):
                self._on_liveliness(key, up, now)
            case LinkPoll(zid=zid):
                self._on_link(zid, now)
            case QueryDone(request=req, keys=there):
                if req == self._reconcile_request:
                    self._reconciled(there, now)
            case Timer():
                self._on_timer(now)
            case Stop():
                self._end(EXIT_OK, now, collect=False)
        for k in self.departures.confirmed():
            self._depart(k)
        return self._take()

    def deadline(self) -> float | None:
        times = [self.departures.next_check(), self.resend_at, self.reconcile_at]
        if self.phase is WorldPhase.WAITING:
            times.append(self.started_at + self.cfg.start_timeout)
        if self.link.offline_since is not None:
            times.append(self.link.offline_since + self.cfg.router_timeout)
        if self.phase is WorldPhase.RUNNING and self.cfg.mode is Mode.REALTIME:
            times.append(self.rt_next)
        if self.phase is WorldPhase.FINISHING:
            times.append(self.finished_at + self.cfg.collect_for)
        if self.phase is WorldPhase.RUNNING and self.unproven and self.link.up:
            times.append(min(u[0] for u in self.unproven.values()) + self.cfg.join_grace)
        times = [t for t in times if t is not None]
        return min(times) if times else None

    @property
    def done(self) -> bool:
        return self.phase is WorldPhase.DONE

    # -- helpers ------------------------------------------------------------------------------
    def _take(self) -> list:
        out, self._out = self._out, []
        return out

    def _stamp(self, now: float) -> int:
        return self._wall0 + int(now * 1e9)

    def _put(self, key: str, msg) -> None:
        self._out.append(Put(key, self.codec.encode(msg, key=key)))

    # -- inputs ---------------------------------------------------------------------------------
    def _on_message(self, key: str, payload: bytes, now: float) -> None:
        kind = self.keys.kind(key)
        if kind not in ("cmd", "stats"):
            return  # the recorder sees everything; the core only commands and counters
        sender = self.keys.last_int(key)
        try:
            msg = self.codec.decode(payload, m.Command if kind == "cmd" else m.Stats, key=key)
        except m.DecodeError:
            self.dropped += 1
            return
        if sender is None or msg.sender != sender or sender >= self.n:
            self.dropped += 1
            return
        if kind == "stats":
            old = self.stats.get(sender)
            if old is not None and msg.tick < old.tick:
                self.dropped += 1  # older counters than the ones we have: a replay
                return
            self.stats[sender] = msg
            return
        if self.phase is not WorldPhase.RUNNING:
            return
        if self.cfg.mode is Mode.LOCKSTEP and not self._proof(sender, msg.tick):
            self.dropped += 1  # a candidate's command moves nothing: it joins next tick
            return
        if self.cfg.mode is Mode.REALTIME:
            old = self.cmds.get(sender)
            if old is not None and msg.tick < old.tick:
                self.dropped += 1  # older than the command in force: a replay
                return
            self.cmds[sender] = msg
            return
        if msg.tick != self.t:
            self.dropped += 1  # stale or from the future
            return
        if sender in self.cmds:
            self.dropped += 1  # a second command for the same tick: keep the first
            return
        self.cmds[sender] = msg
        self._barrier_progress(now)

    def _on_liveliness(self, key: str, up: bool, now: float) -> None:
        k = self.keys.last_int(key)
        if k is None or k >= self.n:
            return
        if up:
            self.departures.returned(k)
            # a spawn, a latecomer or an agent back from the dead: while it was not alive
            # nobody kept clear of its robot, so another may stand on it now
            spawn = k in self._unplaced
            if k not in self.alive and k not in self.candidates and \
                    (spawn or self.phase is WorldPhase.RUNNING):
                self._place_joiner(k, spawn=spawn)
            self._unplaced.discard(k)
            lockstep = self.cfg.mode is Mode.LOCKSTEP
            if lockstep and k not in self.alive and k in self.suspects:
                self._challenge(k)  # silent once already: challenged, not waited for
                return
            if lockstep and k not in self.alive:
                self.unproven[k] = [now, None]
            if self.cfg.mode is Mode.REALTIME and k not in self.alive:
                self.cmds.pop(k, None)  # a restarted agent counts its ticks from 0 again
            if self.phase is not WorldPhase.WAITING and k not in self.alive:
                self.joins += 1  # tells agents to distrust their completeness radii
                log.info("agent %d joined (epoch %d)", k, self.joins)
            self.alive.add(k)
            self._maybe_begin(now)
        else:
            self.departures.deleted(k, now)  # a departure once the link is seen up

    def _join_clearance(self) -> float:
        """How near a live robot may stand to one that joins: 2R (bodies touch closer),
        for point robots the distance under which two agents count as one."""
        if self._radius > 0:
            return 2.0 * self._radius
        return coincident_radius(self.pb.env.free_bounds)

    def _place_joiner(self, k: int, *, spawn: bool) -> None:
        """Agent ``k`` joins the live ones: a spawn stands at its spawn point, an agent
        that comes back (restarted, or back from a partition) or comes late where its
        robot stood, unless a live robot stands within the clearance of that spot; then
        at the nearest clear point of the agents' Q_delta (a unicycle facing where its
        lookahead point fits). No such point at all: where it was, with a warning.
        Counted apart for spawns (``spawns_*``) and the others (``rejoins_*``)."""
        live = sorted(j for j in self.alive if j != k)
        clearance = self._join_clearance()
        if not spot_taken(self.pos[k], self.pos[live], clearance):
            return
        what = "spawned" if spawn else "back"
        spot = nearest_clear_point(self._agent_env, self.pos[k], self.pos[live], clearance)
        heading = None
        if spot is not None and self.heading is not None:
            try:
                heading = float(initial_headings(self._agent_env, spot[None],
                                                 self.cfg.robot.lookahead)[0])
            except ValueError:
                spot = None  # no heading fits its lookahead point there
        if spot is None:
            if spawn:
                self.spawns_overlapping += 1
            else:
                self.rejoins_overlapping += 1
            log.warning("agent %d %s at %s overlaps a robot: no point of Q_delta is "
                        "%.3g clear of every robot", k, what, self.pos[k].tolist(), clearance)
            return
        log.info("agent %d %s: placed at (%.6g, %.6g), %.3g from where it was: a robot "
                 "stood within %.3g of it", k, what, spot[0], spot[1],
                 float(np.hypot(*(spot - self.pos[k]))), clearance)
        self.pos[k] = spot
        if heading is not None:
            self.heading[k] = heading
        if spawn:
            self.spawns_moved += 1
        else:
            self.rejoins_moved += 1

    # -- joins (lockstep; see the module docstring) -----------------------------------------
    def _proof(self, k: int, tick: int) -> bool:
        """A validly tagged command of ``k`` for ``tick``: does it count (True), or is ``k``
        a candidate (False)? A first answer to a state sent since a join is a proof."""
        if k in self.candidates:
            first = self.candidates[k]
            if first is not None and first <= tick <= self.t:
                del self.candidates[k]
                self.suspects.discard(k)
                self.joins += 1  # tells agents to distrust their completeness radii
                log.info("agent %d answered: a member again from the next tick (epoch %d)",
                         k, self.joins)
                self.alive.add(k)
            return False
        u = self.unproven.get(k)
        if u is not None and u[1] is not None and tick >= u[1]:
            del self.unproven[k]
        return True

    def _challenge(self, k: int) -> None:
        if k in self.candidates:
            return
        self.candidates[k] = None
        if self.phase is WorldPhase.RUNNING:
            self._publish_states(self.t, self.max_step, only=[k])

    def _silenced(self, now: float) -> None:
        """Members that said nothing for ``join_grace`` since they joined: candidates.
        (Never without a router: nobody can answer then; the grace restarts when back.)"""
        if not self.link.up:
            return
        late = sorted(k for k, u in self.unproven.items() if now >= u[0] + self.cfg.join_grace)
        for k in late:
            del self.unproven[k]
            if k in self.alive:
                log.warning("agent %d sent no command %.0f s after joining: not waited for "
                            "until it does", k, self.cfg.join_grace)
                self.suspects.add(k)
                self.alive.discard(k)
                self.candidates.setdefault(k, None)
        if late:
            self._barrier_progress(now)  # the next tick's states challenge them
            for k in late:
                if self.candidates.get(k, 0) is None and self.phase is WorldPhase.RUNNING:
                    self._publish_states(self.t, self.max_step, only=[k])

    def _depart(self, k: int) -> None:
        self.unproven.pop(k, None)
        self.candidates.pop(k, None)
        if k in self.alive:
            self.alive.discard(k)
            self._density_sent.pop(k, None)  # a restarted agent needs the density again
            log.info("agent %d gone", k)
            self._barrier_progress(self._now)

    def _on_link(self, zid, now: float) -> None:
        change = self.link.poll(zid, now)
        if change is outage.LinkChange.DOWN:
            log.warning("router unreachable: holding the run until it is back")
            self.outages += 1
        elif change is not None:
            log.warning("router back: resending the open tick")
            for u in self.unproven.values():
                u[0] = now  # joiners could not answer meanwhile
            self.resend_at = now + outage.RESEND_AFTER     # clients need a moment
            self.reconcile_at = now + outage.RECONCILE_AFTER  # then whoever is not back is gone
            self.rt_last = now

    def _on_timer(self, now: float) -> None:
        if self.link.offline_for(now) >= self.cfg.router_timeout:
            log.error("router unreachable for %.0fs: ending the run", self.cfg.router_timeout)
            self.router_gave_up = True
            self._end(EXIT_ROUTER_GONE, now, collect=False)
            return
        if self.phase is WorldPhase.WAITING and now >= self.started_at + self.cfg.start_timeout:
            log.error("only %d of %d agents came up within %.0fs", len(self.alive), self.n,
                      self.cfg.start_timeout)
            self._finish_now(EXIT_NO_AGENTS)
            return
        if self.phase is WorldPhase.FINISHING and now >= self.finished_at + self.cfg.collect_for:
            self._finish_now(self.exit_code if self.exit_code is not None else EXIT_OK)
            return
        if self.phase is WorldPhase.RUNNING and self.unproven:
            self._silenced(now)
        if self.reconcile_at is not None and now >= self.reconcile_at:
            self._reconcile(now)
        if self.resend_at is not None and now >= self.resend_at:
            if self.phase is WorldPhase.RUNNING and self.cfg.mode is Mode.LOCKSTEP:
                self.resend_at = now + outage.RESEND_EVERY
                self._publish_states(self.t, self.max_step, only=sorted(self.barrier & self.alive))
            else:
                self.resend_at = None  # realtime needs no resend: states go out every step
        if self.phase is WorldPhase.RUNNING and self.cfg.mode is Mode.REALTIME and \
                now >= self.rt_next:
            self._rt_step(now)

    def _reconcile(self, now: float) -> None:
        """After an outage, drop the agents whose liveliness tokens did not come back.

        Only through a link that stayed up throughout: a query through a broken one
        returns nobody, at once, and would drop everybody."""
        if self.link.up_for(now) < outage.STEADY_LINK:
            self.reconcile_at = now + outage.RETRY_EVERY
            return
        self.reconcile_at = None
        self._requests += 1
        self._reconcile_request = self._requests
        self._reconcile_began = now
        self._out.append(LivelinessGet(self._reconcile_request, (self.keys.alive_agents(),)))

    def _reconciled(self, there: frozenset, now: float) -> None:
        self._reconcile_request = None
        if not self.link.steady(self._reconcile_began):
            self.reconcile_at = now + outage.RETRY_EVERY
            return
        back = {self.keys.last_int(key) for key in there}
        for k in sorted(self.alive - back):
            log.warning("agent %d did not come back after the outage: dropped", k)
            self._depart(k)

    # -- the run ------------------------------------------------------------------------------
    def _maybe_begin(self, now: float) -> None:
        if self.phase is not WorldPhase.WAITING or \
                len(self.alive & set(range(self.n0))) < self.n0:
            return
        self.phase = WorldPhase.RUNNING
        self._put(self.keys.world(), m.World(status="running", live=sorted(self.alive),
                                             stamp_ns=self._stamp(now)))
        self.run_began = now
        self.rt_last = now
        for u in self.unproven.values():
            u[0] = now  # the grace runs from the start
        self._open(0, now)

    def _open(self, t: int, now: float) -> None:
        self.t = t
        self.trajectory.append(self.pos.tolist())
        self._measure_clearance()
        if self._sensing:
            self._sense(t)
        if self.cfg.mode is Mode.LOCKSTEP:
            self.barrier = set(self.alive)  # an agent that joins mid-tick starts next tick
            self.cmds = {}
            self._publish_states(t, self.max_step)
            self._barrier_progress(now)
        else:
            self._publish_states(t, self.max_step)
            self.rt_next = now + 1.0 / self.cfg.hz

    def _barrier_progress(self, now: float) -> None:
        if self.phase is not WorldPhase.RUNNING or self.cfg.mode is not Mode.LOCKSTEP:
            return
        if any(i not in self.cmds for i in self.barrier & self.alive):
            return
        self.resend_at = None
        t = self.t
        self.ticks = t
        errs = [math.hypot(c.centroid[0] - c.position[0], c.centroid[1] - c.position[1])
                for i, c in self.cmds.items() if i in self.alive]
        self.max_error = max(errs, default=0.0)
        self.uncertified_cmds += sum(1 for i, c in self.cmds.items()
                                     if i in self.alive and not c.certified)
        self._tick_done(t, now)
        if self.phase is not WorldPhase.RUNNING:
            return
        if self.alive and self.max_error < self.pb.scenario.tolerance:
            self.converged = True
            self._end(EXIT_OK, now)
            return
        if t == self.steps or not self.alive:
            self._end(EXIT_OK, now)
            return
        self.max_step = self._apply(self.cmds, self.pb.scenario.dt)
        self._open(t + 1, now)

    def _tick_done(self, t: int, now: float) -> None:
        self._put(self.keys.tick(), m.TickSummary(tick=t, max_error=min(self.max_error, 1e9),
                                                  live=len(self.alive), violations=self.violations,
                                                  min_separation=self._tick_sep,
                                                  contacts=self._tick_contacts,
                                                  barrier=self._tick_barrier,
                                                  stamp_ns=self._stamp(now)))

    def _rt_step(self, now: float) -> None:
        """Integrate since the last step with the latest commands, then the next step."""
        if not self.link.up:
            self.rt_last = now  # no router: nobody hears anything, nobody moves
            self.rt_next = now + 1.0 / self.cfg.hz
            return
        dt_sim = self.pb.scenario.dt
        h = (now - self.rt_last) * self.cfg.time_scale  # simulated seconds since the last step
        self.rt_last = now
        # each command allows at most dt_sim * |u| of travel (the agent's clipped step)
        limit = {}
        for i, c in self.cmds.items():
            if self.seen_tick.get(i) != c.tick:
                self.seen_tick[i] = c.tick
                self.travelled[i] = 0.0
            allowed = math.hypot(*c.velocity) * dt_sim - self.travelled.get(i, 0.0)
            limit[i] = max(allowed, 0.0)
        before = self.pos.copy()
        self.max_step = self._apply(self.cmds, h, limit)
        for i in self.cmds:
            self.travelled[i] = self.travelled.get(i, 0.0) + float(np.hypot(*(self.pos[i] - before[i])))
        t = self.t
        self.ticks = t
        errs = [math.hypot(c.centroid[0] - c.position[0], c.centroid[1] - c.position[1])
                for i, c in self.cmds.items() if i in self.alive]
        self.max_error = max(errs, default=math.inf)
        self._tick_done(t, now)
        if len(errs) == len(self.alive) and self.alive and self.max_error < self.pb.scenario.tolerance:
            self.converged = True
            self._end(EXIT_OK, now)
            return
        if t >= self.steps:
            self._end(EXIT_OK, now)
            return
        self._open(t + 1, now)

    def _end(self, code: int, now: float, *, collect: bool = True) -> None:
        """The run is over: tell everybody, then collect the last counters."""
        if self.phase in (WorldPhase.FINISHING, WorldPhase.DONE):
            if not collect:
                self._finish_now(self.exit_code if self.exit_code is not None else code)
            return
        was_running = self.phase is WorldPhase.RUNNING
        self.finished_at = now
        self.final_live = sorted(self.alive)
        self.exit_code = code
        if was_running:
            self._put(self.keys.world(), m.World(status="done", tick=self.ticks,
                                                 live=self.final_live, stamp_ns=self._stamp(now)))
        if collect and was_running:
            self.phase = WorldPhase.FINISHING
        else:
            self._finish_now(code)

    def _finish_now(self, code: int) -> None:
        if self.phase is WorldPhase.RUNNING or self.phase is WorldPhase.WAITING:
            self.finished_at = self._now
        self.phase = WorldPhase.DONE
        self.exit_code = code
        self._out.append(Exit(code))

    # -- physics --------------------------------------------------------------------------------
    def _apply(self, cmds: dict[int, m.Command], dt: float,
               limit: dict[int, float] | None = None) -> float:
        """Integrate one step; refuse commands that would leave Q_delta (true delta)."""
        env = self.pb.env
        rb = self.cfg.robot
        vel = np.zeros_like(self.pos)
        for i, c in cmds.items():
            if i in self.alive:
                vel[i] = c.velocity
        vel = self._robot_commands(vel, dt)
        heading = None
        if rb.unicycle:
            cap = None
            if limit is not None:
                cap = np.full(self.n, np.inf)
                for i, c in limit.items():
                    cap[i] = c
            new, heading = unicycle_step(self.pos, self.heading, vel, dt, lookahead=rb.lookahead,
                                         vmax=rb.vmax, wmax=rb.wmax, limit=cap)
        else:
            new = integrate(self.pos, vel, dt)
        if limit is not None and not rb.unicycle:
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
                if self.cfg.safety:
                    log.warning("refused command of agent %d: would leave Q_delta", i)
                    new[i] = self.pos[i]
                    if heading is not None:
                        heading[i] = self.heading[i]
        self.collisions += len(count_collisions(env.region, self.pos, new))
        if heading is None:
            step = float(np.hypot(*(new - self.pos).T).max(initial=0.0))
        else:  # what the agents' certificates need: how far a controlled point moved
            z0 = lookahead_points(self.pos, self.heading, rb.lookahead)
            z1 = lookahead_points(new, heading, rb.lookahead)
            step = float(np.hypot(*(z1 - z0).T).max(initial=0.0))
            self.heading = heading
        self.pos = new
        bad = ~env.in_true_free_space(self.pos)
        self.violations += int(bad.sum())
        return step

    # -- robots (control.robot.RobotModel) ------------------------------------------------------
    def _robots_init(self) -> None:
        """Headings, the agents' environment (for the barrier) and the sensing state."""
        rb = self.cfg.robot
        self.heading = None
        self._agent_env = self.pb.env
        if rb.agent_margin > 0 or rb.unicycle:
            self._agent_env = agent_problem(self.pb, rb.agent_margin).env
        if rb.unicycle:
            self.heading = initial_headings(self._agent_env, self.pos, rb.lookahead)
        self._sensing = rb.position_noise > 0
        self._reported: dict[int, np.ndarray] = {}
        self._walls = None
        self._err: np.ndarray | None = None
        self._radius = rb.body_radius(self.pb.scenario.delta)

    def _controlled(self, pos=None) -> np.ndarray:
        """The points the agents control: the positions, or the unicycles' lookaheads."""
        pos = self.pos if pos is None else pos
        if self.heading is None:
            return pos
        return lookahead_points(pos, self.heading, self.cfg.robot.lookahead)

    def _robot_commands(self, vel: np.ndarray, dt: float) -> np.ndarray:
        """The speed limit (direction kept) and the barrier certificate, in that order."""
        rb = self.cfg.robot
        self._tick_barrier = 0
        if rb.vmax is None and rb.safety == "none":
            return vel
        from .barrier import filter_commands, walls_of

        if rb.safety == "barrier" and self._walls is None:
            self._walls = walls_of(self._agent_env)
        live = np.zeros(self.n, bool)
        live[sorted(self.alive)] = True
        vel, rep = filter_commands(rb, vel, self._controlled(), dt, walls=self._walls,
                                   radius=self._radius, live=live)
        self._tick_barrier = len(rep.acted)
        self.barrier_acts += len(rep.acted)
        self.barrier_fallbacks += rep.fallbacks
        return vel

    def _measure_clearance(self) -> None:
        """The smallest distance between two live robots, and who is in contact (< 2R)."""
        ids = sorted(self.alive)
        if len(ids) < 2:
            self._tick_sep, self._tick_contacts = None, 0
            return
        pts = self.pos[ids]
        sep = min_separation(pts)
        self._tick_sep = sep
        self.min_sep = min(self.min_sep, sep)
        now = {(ids[a], ids[b]) for a, b in contact_pairs(pts, self._radius)}
        self._tick_contacts = len(now)
        self.contacts += len(now)
        self.contact_events += len(now - self._in_contact)
        self._in_contact = now

    def _sense(self, t: int) -> None:
        """Each robot's own position estimate at tick t (``dynamics.localize``), and the
        largest change of any controlled point the agents hear of (their certificates
        bound how far an unknown agent's reported position can have come)."""
        rb = self.cfg.robot
        est = localize(self.pos, t, sigma=rb.position_noise, seed=rb.noise_seed,
                       region=self.pb.env.region)
        self._reported = {i: est[i] for i in range(self.n)}
        err = est - self.pos
        if self._err is not None:  # |reported change| <= true step + |change of the error|
            self.max_step += float(np.hypot(*(err - self._err).T).max(initial=0.0))
        self._err = err

    def _publish_states(self, tick: int, max_step: float, only=None) -> None:
        now = self._stamp(self._now)
        if tick in self.schedule and only is None:
            self.density_version += 1
            self.density_spec = self.schedule[tick]
            self._put(self.keys.density(), m.DensityUpdate(tick=tick, density=self.density_spec,
                                                           stamp_ns=now))
        ids = sorted(self.alive | set(self.candidates)) if only is None else only
        self._live.setdefault(tick, set()).update(ids)
        for i in ids:
            u = self.unproven.get(i)
            if u is not None and u[1] is None:
                u[1] = tick
            if i in self.candidates and self.candidates[i] is None:
                self.candidates[i] = tick
            p = self._reported.get(i, self.pos[i]) if self._sensing else self.pos[i]
            dens = None
            if self._density_sent.get(i, 0) != self.density_version:
                dens = self.density_spec
                self._density_sent[i] = self.density_version
            self._put(self.keys.state(i), m.State(agent=i, tick=tick,
                                                  position=(float(p[0]), float(p[1])),
                                                  max_step=max_step, epoch=self.joins,
                                                  density=dens, scan=self._scan(self.pos[i]),
                                                  heading=None if self.heading is None else
                                                  float(self.heading[i]), stamp_ns=now))

    def _scan(self, p):
        """The sensor: visibility polygon of Q from p (exact, or a lidar approximation)."""
        if self.cfg.sensor is None:
            return None
        from viscover.geometry.sensing import scan_exact, scan_lidar

        if self.cfg.sensor == "exact":
            v, flags = scan_exact(self._q_env, p, max_range=self.cfg.sensor_range)
        else:
            v, flags = scan_lidar(self._q_env, p, self.cfg.beams, max_range=self.cfg.sensor_range)
        return m.Scan(vertices=[(float(x), float(y)) for x, y in v],
                      obstacle=[bool(f) for f in flags], max_range=self.cfg.sensor_range)

    # -- the summary --------------------------------------------------------------------------
    def summary(self) -> dict:
        agents = {}
        for i in range(self.n):
            st = self.stats.get(i)
            agents[str(i)] = ({"sent_msgs": st.sent_msgs, "sent_bytes": st.sent_bytes,
                               "recv_msgs": st.recv_msgs, "recv_bytes": st.recv_bytes,
                               "queries": st.queries, "query_replies": st.query_replies,
                               "dropped": st.dropped, "extra_msgs": st.extra_msgs,
                               "extra_bytes": st.extra_bytes,
                               "unauthenticated": st.unauthenticated,
                               "uncertified_cells": st.uncertified_cells,
                               "tick_timeouts": st.tick_timeouts, "shrunk": st.shrunk,
                               "held": st.held} if st else None)
        wall = max(self.finished_at - self.run_began, 0.0) if self.phase is not WorldPhase.WAITING \
            else 0.0
        return {"scenario": self.pb.scenario.name, "run": self.keys.run, "mode": self.cfg.mode.value,
                "final_positions": self.pos.tolist(), "ticks": self.ticks,
                "converged": self.converged, "max_error": self.max_error,
                "violations": self.violations, "unsafe_commands": self.unsafe,
                "collisions": self.collisions,
                "min_separation": self.min_sep if math.isfinite(self.min_sep) else None,
                "contacts": self.contacts, "contact_events": self.contact_events,
                "spawns_moved": self.spawns_moved,
                "spawns_overlapping": self.spawns_overlapping,
                "rejoins_moved": self.rejoins_moved,
                "rejoins_overlapping": self.rejoins_overlapping,
                "barrier_acts": self.barrier_acts, "barrier_fallbacks": self.barrier_fallbacks,
                "uncertified_commands": self.uncertified_cmds,
                "robot": self.cfg.robot.to_json(),
                "final_headings": None if self.heading is None else self.heading.tolist(),
                "dropped_messages": self.dropped,
                "authentication": (self.codec.ring.scheme if self.codec.authenticated else "off"),
                "unauthenticated_messages": self.codec.rejected,
                "router_outages": self.outages,
                "router_gave_up": self.router_gave_up,
                "live_agents": self.final_live if self.final_live is not None else sorted(self.alive),
                "wall_time_s": wall, "agents": agents, "trajectory": self.trajectory,
                "live_per_tick": [sorted(self._live.get(t, ())) for t in range(len(self.trajectory))]}
