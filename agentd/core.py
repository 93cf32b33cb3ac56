"""The agent's decisions as a sans-I/O state machine.

:class:`AgentCore` is the whole agent without its I/O: feed it what arrived with the
current time (``handle(event, now)``, events from :mod:`bus.events`), carry out the
actions it returns (publish these bytes on this key, query these tiles, answer this
query, compute this cell), and wake it at ``deadline()``. It imports no zenoh, never
sleeps and never reads a clock: time is an input. The zenoh daemon (``agentd.daemon``)
and the in-memory transport (``tools.inmemory``) are two drivers of it.

A lockstep tick, in phases (:class:`Phase`)::

    IDLE --state(t)--> EXCHANGE --all contacts heard--> COMPUTE --cell certified--> IDLE
                                                          |  ^
                                           not certified  v  | found
                                                        DISCOVER

* IDLE: waiting for worldsim's ``state/<I>`` of the next tick.
* EXCHANGE: this tick's position went to the contacts ``agentd.knowledge`` names; the
  core waits for theirs (or their departure; or ``tick_timeout``, never while the router
  is gone: without a router nobody can send, so the agent holds still).
* COMPUTE: a :class:`bus.events.Compute` job (``agentd.compute``) is out.
* DISCOVER: the cell was not certified by what the agent knows; a spatially scoped query
  asks the tiles meeting the certificate disc who is there (after an outage only once the
  link has been steady, ``bus.outage.STEADY_LINK``), then the cell is computed again.
  The search widens (inner radius, outer radius) until the cell is certified.

Then the command goes to worldsim and the core is IDLE again. Realtime mode runs the
same steps from a period timer at ``hz`` with the newest positions heard.

Departures (liveliness DELETEs) are judged against the router link
(:class:`bus.outage.Departures`); a router that restarted means everybody was cut off
(worldsim resends the open tick, the agents resend their positions and command); the
same router coming back means this agent alone was cut off and dropped: it forgets the
run and rejoins as a newcomer with its id.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from viscover.bus import outage
from viscover.bus.events import (Compute, Computed, Exit, Finalize, Get, Liveliness,
                                 LivelinessGet, LinkPoll, Message, Put, QueryArrived,
                                 QueryDone, QueryReply, Reply, SetQueryables, Stop, Timer)
from viscover.control.law import Controller
from viscover.control.options import Comm, MapMode, Mode, OptionError, density_from_spec
from viscover.control.robot import DEFAULT_LOOKAHEAD
from viscover.protocol import messages as m
from viscover.protocol.codec import PLAIN, Codec
from viscover.protocol.keys import RunKeys

from .compute import CellJob, CellResult
from .counters import Counters
from .knowledge import DIRECTIONS, Knowledge, as_samples
from .tiles import TileGrid, tile_size_for

__all__ = ["AgentConfig", "AgentCore", "Phase", "EXIT_OK", "EXIT_GONE", "RUNTIME_CONTROLLERS"]

log = logging.getLogger("agentd")

EXIT_OK = 0
EXIT_GONE = 3  # worldsim or the router gone for longer than allowed
#: The controllers an agent can run over the bus (exact and lu with a second exchange).
RUNTIME_CONTROLLERS = ("vlvc", "lloyd", "projected", "exact", "lu")
#: Controllers that need a second exchange per tick (agentd.compute: two phases).
TWO_PHASE = ("exact", "lu")


class Phase(enum.Enum):
    IDLE = "idle"
    EXCHANGE = "exchange"
    COMPUTE = "compute"
    DISCOVER = "discover"
    FRONTIER = "frontier"   # exact, lu: the second exchange (bisector pieces, views)
    STOPPED = "stopped"


@dataclass(frozen=True)
class AgentConfig:
    """How an agent runs (validated by the CLI before anything starts)."""

    mode: Mode = Mode.LOCKSTEP
    comm: Comm = Comm.NEIGHBORS
    map_mode: MapMode = MapMode.KNOWN
    controller: Controller = Controller.VLVC
    hz: float = 20.0
    tick_timeout: float = 30.0
    world_timeout: float = 10.0
    query_timeout: float = 5.0
    router_timeout: float = 300.0
    stats_every: int = 10
    #: a unicycle's lookahead l: with a heading in the state, the agent controls the
    #: point l ahead of the axle (``control.robot``); its cell lives in Q_{delta+l}
    lookahead: float = DEFAULT_LOOKAHEAD
    #: after a tick timeout, a cell the agent cannot certify: "query" (discover who is
    #: there, as on any tick) or "justified" (no query: move only as far as what it
    #: knows justifies, ``_justified``; a lossy radio spares a round trip)
    on_loss: str = "query"


@dataclass
class _Tick:
    """The open lockstep tick."""

    t: int
    p: np.ndarray
    max_step: float
    contacts: list[int]
    ann: np.ndarray
    scan: object | None
    opened_at: float
    ask_unplaced: bool = False
    known: dict[int, np.ndarray] = field(default_factory=dict)
    result: CellResult | None = None
    certified: bool = True
    deadline: float | None = None        # tick timeout (None while the router is gone)
    # discovery: the expanding search
    full: float = 0.0
    inner: float = 0.0
    radius: float = 0.0
    searched: bool = False
    query: "_Query | None" = None
    # exact, lu: the second exchange
    phase1: object | None = None        # agentd.compute.Phase1
    frontier_wait: frozenset = frozenset()
    phase2: bool = False
    announce: tuple | None = None       # the certified region's support (exact, lu)
    heard_all: bool = True               # every contact's position came (broadcast's certificate)
    timed_out: bool = False
    stand_ins: tuple = ()                # ghosts computed at their last positions (on_loss)
    job_ids: frozenset = frozenset()     # the known agents the cell job was given


@dataclass
class _Query:
    """A discovery query: its request id, what it asked, what came back."""

    request: int
    tick: int
    p: np.ndarray
    radius: float
    inner: float
    tiles: list
    keys: tuple
    payload: bytes
    began: float | None = None           # None: waiting for a steady link
    found: dict = field(default_factory=dict)


class AgentCore:
    """One agent: knowledge, certificate, whom to tell and wait for, discovery, control.

    Parameters
    ----------
    problem : control.problem.Problem, the shared scenario (the map, for ``known`` mode).
    agent_id : int
    keys : RunKeys of the run.
    config : AgentConfig, keyword-only.
    now : float, keyword-only. The driver's clock at construction (seconds).
    routerless : bool, keyword-only. True on a bus without a router (in-memory): the
        link is always up and liveliness DELETEs are departures at once.
    router_zid : str or None, keyword-only. The router the session is linked to.
    wall_ns : int, keyword-only. Wall-clock ns since the epoch at ``now`` (message
        stamps are ``wall_ns + (t - now) * 1e9``).
    codec : protocol.codec.Codec, keyword-only: how messages become bytes and back.
    roster : int or None, keyword-only. The agents that may exist in the run, ids
        0..roster-1: the scenario's and those worldsim may spawn (``--spawn``). Messages,
        queries and liveliness of any other id are ignored. Default: the codec's key
        file's roster, else the scenario's agents (and this agent).
    """

    def __init__(self, problem, agent_id: int, keys: RunKeys, *, config: AgentConfig = AgentConfig(),
                 now: float = 0.0, routerless: bool = False, router_zid: str | None = None,
                 wall_ns: int = 0, codec: Codec = PLAIN, roster: int | None = None):
        if config.map_mode is MapMode.SENSED and not problem.density.is_uniform:
            raise ValueError("--map sensed needs a uniform density: an agent without a map "
                             "cannot integrate phi over regions it has not seen")
        if config.controller.value in TWO_PHASE:
            name = config.controller.value
            if config.mode is Mode.REALTIME:
                raise ValueError(f"--controller {name} runs lockstep only: its second "
                                 "exchange pairs the cells of one tick")
            if config.map_mode is MapMode.SENSED:
                raise ValueError(f"--controller {name} needs the map (--map known): its "
                                 "terms are integrals over Q_delta's walls")
        self.pb = problem
        self._region_box = tuple(problem.env.region.bounds)  # a GEOS call per message otherwise
        self.id = int(agent_id)
        self.keys = keys
        self.cfg = config
        self.codec = codec
        if roster is None:
            ring = getattr(codec, "ring", None)
            roster = ring.ids if ring is not None else len(problem.scenario.agents)
        self.roster = max(int(roster), self.id + 1)
        self._density_tick = -1
        self.rt_ticks: dict[int, int] = {}   # realtime: the newest tick heard per sender
        self._wall0 = int(wall_ns) - int(now * 1e9)
        self.r = problem.scenario.sensing_range
        self.know = Knowledge(sensing_range=self.r)
        self.tiles = TileGrid(problem.env.region.bounds, tile_size_for(problem))
        self.counters = Counters()
        self._last_stats: dict | None = None  # what _send_stats last sent, without its stamp
        self.density = problem.density
        self.link = outage.LinkTracker(router_zid, now, routerless=routerless)
        self.departures = outage.Departures(self.link)
        self.alive: set[int] = set()
        self.dead: set[int] = set()
        self.world_alive = False
        self.world_gone_since: float | None = None
        self.phase = Phase.IDLE
        self.open: _Tick | None = None
        self.closed_tick = -1
        self.latest_tick = -1
        self.epoch = 0
        self.inbox: dict[int, dict[int, m.Position]] = {}
        self.snap: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.pending: list[tuple[object, str, m.Discover]] = []
        self.last_sent: tuple[int, bytes, list[int]] | None = None
        self.last_cmd: tuple[int, bytes] | None = None
        self.stashed: m.State | None = None
        self.rejoin_wanted = False
        self.rejoined_at = -math.inf
        self.reconcile_at: float | None = None
        self.reconcile_request: int | None = None
        self.placed_tick: int | None = None
        self.unplaced = True
        self.tile_keys: frozenset[str] = frozenset()
        self._queryables: frozenset[str] | None = None
        self._requests = 0
        self._computing: int | None = None
        self.exit_code: int | None = None
        self.uncertified = 0   # commands sent from a cell the agent could not certify
        # realtime
        self.rt_seen: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self.rt_state: m.State | None = None
        self.rt_next = now
        self.rt_n = 0
        self.rt_busy = False
        self.rt_last_query = -math.inf
        self.rt_query_radius = 0.0
        self.rt_known: dict[int, np.ndarray] = {}
        self.rt_queried = False
        self.rt_query: _Query | None = None
        # exact, lu: what arrived per tick, what was sent (for resends and late replies)
        self.extra_inbox: dict[int, dict[int, object]] = {}
        self.extra_sent: dict[int, dict[int, bytes]] = {}
        self.views: dict[int, tuple[object, frozenset]] = {}   # lu: tick -> (view, sent to)
        self.view_asked: dict[int, set[int]] = {}                # lu: asked before we had one
        self._now = now
        self._out: list = []

    # -- the driver's interface ---------------------------------------------------------
    def start(self, now: float) -> list:
        """Actions before anything arrives: the queryables to declare."""
        self._now = now
        if self.id < len(self.pb.scenario.agents):
            self.tile_keys = frozenset({self._tile_key(self.pb.scenario.agents[self.id])})
        self._sync_queryables()
        return self._take()

    def handle(self, event, now: float) -> list:
        """Feed one event; returns the actions to carry out, in order."""
        self._now = now
        if self.phase is Phase.STOPPED:
            if isinstance(event, QueryArrived):
                self._out.append(Finalize(event.handle))
            return self._take()
        match event:
            case Message(key=key, payload=payload):
                self._on_message(key, payload, now)
            case QueryArrived(handle=h, key=key, payload=payload):
                self._on_query(h, key, payload, now)
            case QueryReply(request=req, key=key, payload=payload):
                self._on_reply(req, key, payload)
            case QueryDone(request=req, keys=found):
                self._on_query_done(req, found, now)
            case Computed(request=req, result=result):
                self._on_computed(req, result, now)
            case Liveliness(key=key, alive=up):
                self._on_liveliness(key, up, now)
            case LinkPoll(zid=zid):
                self._on_link(zid, now)
            case Timer():
                self._on_timer(now)
            case Stop():
                self._finish(EXIT_OK, "stopped", now)
        self._settle_departures(now)
        return self._take()

    def deadline(self) -> float | None:
        """When the core must next be woken with :class:`bus.events.Timer`."""
        times = [self.departures.next_check(), self.reconcile_at]
        if self.world_gone_since is not None:
            times.append(self.world_gone_since + self.cfg.world_timeout)
        if self.link.offline_since is not None:
            times.append(self.link.offline_since + self.cfg.router_timeout)
        tk = self.open
        if tk is not None and self.phase in (Phase.EXCHANGE, Phase.FRONTIER):
            times.append(tk.deadline)
        if tk is not None and tk.query is not None and tk.query.began is None:
            times.append(self._steady_at())
        if self.cfg.mode is Mode.REALTIME and self.rt_state is not None:
            times.append(self.rt_next)
        times = [t for t in times if t is not None]
        return min(times) if times else None

    @property
    def done(self) -> bool:
        return self.phase is Phase.STOPPED

    # -- helpers -------------------------------------------------------------------------
    def _take(self) -> list:
        out, self._out = self._out, []
        return out

    def _stamp(self, now: float) -> int:
        return self._wall0 + int(now * 1e9)

    def _put(self, key: str, payload: bytes, peer: int | None = None, count: bool = True) -> None:
        self._out.append(Put(key, payload))
        if count:
            self.counters.sent(peer, len(payload))

    def _request(self) -> int:
        self._requests += 1
        return self._requests

    def _tile_key(self, p) -> str:
        ix, iy = self.tiles.index(p)
        return self.keys.tile(ix, iy, self.id)

    def _sync_queryables(self) -> None:
        want = set(self.tile_keys)
        if self.unplaced:
            want.add(self.keys.tile_unplaced(self.id))
        want = frozenset(want)
        if want != self._queryables:
            self._queryables = want
            self._out.append(SetQueryables(want))

    def _plausible(self, position) -> bool:
        """A position anybody could hold: inside Q for this paper's controller (which
        keeps everyone in Q_delta), inside Q's bounding box for the baselines."""
        x, y = position
        minx, miny, maxx, maxy = self._region_box
        if not (minx <= x <= maxx and miny <= y <= maxy):
            return False
        if self.cfg.controller is Controller.VLVC and self.cfg.map_mode is MapMode.KNOWN:
            return self.pb.env.in_region(float(x), float(y))
        return True

    def _member(self, k) -> bool:
        """An id that may exist in this run (the scenario's or a spawned one)."""
        return k is not None and 0 <= k < self.roster

    def _offline(self) -> bool:
        """No router, or back on the same one after being cut off (about to rejoin)."""
        return not self.link.up or self.rejoin_wanted

    def _finish(self, code: int, reason: str, now: float) -> None:
        if self.phase is Phase.STOPPED:
            return
        self._send_stats(max(self.latest_tick, 0), now)
        for handle, _, _ in self.pending:
            self._out.append(Finalize(handle))
        self.pending = []
        self.phase = Phase.STOPPED
        self.exit_code = code
        self._out.append(Exit(code, reason))

    def _send_stats(self, tick: int, now: float) -> None:
        """Send the cumulative counters, unless they are what was last sent: on exit right
        after a tenth tick, a second copy would say nothing new (and on a virtual clock it
        would be byte-identical, which the recorder drops as a replay)."""
        snap = self.counters.snapshot(self.id, tick, self._stamp(now),
                                      unauthenticated=self.codec.rejected)
        same = snap.model_dump(exclude={"stamp_ns"})
        if same == self._last_stats:
            return
        self._last_stats = same
        key = self.keys.stats(self.id)
        self._put(key, self.codec.encode(snap, key=key), count=False)

    # -- messages --------------------------------------------------------------------------
    def _on_message(self, key: str, payload: bytes, now: float) -> None:
        kind = self.keys.kind(key)
        if kind == "state":
            self._on_state(key, payload, now)
        elif kind == "pos":
            self._on_position(key, payload)
        elif kind == "world":
            self._on_world(key, payload, now)
        elif kind in ("frontier", "view"):
            self._on_extra(kind, key, payload)
        elif kind == "density":
            try:
                msg = self.codec.decode(payload, m.DensityUpdate, key=key)
                if msg.tick < self._density_tick:
                    raise m.DecodeError("an older density than the one in use")
                self.density = density_from_spec(msg.density)
                self._density_tick = msg.tick
            except (m.DecodeError, OptionError):
                self.counters.drop()
        else:
            self.counters.drop()

    def _on_world(self, key: str, payload: bytes, now: float) -> None:
        try:
            msg = self.codec.decode(payload, m.World, key=key)
        except m.DecodeError:
            self.counters.drop()
            return
        if msg.status == "done":
            self._finish(EXIT_OK, "run done", now)
        elif msg.status == "running":
            # worldsim's view of who is up: makes broadcast mode agree from tick 0
            self.alive |= {k for k in msg.live if self._member(k)} - {self.id}

    def _on_position(self, key: str, payload: bytes) -> None:
        sender = self.keys.last_int(key)
        try:
            msg = self.codec.decode(payload, m.Position, key=key)
        except m.DecodeError:
            self.counters.drop()
            return
        if sender is None or msg.sender != sender or sender == self.id or \
                not self._member(sender):
            self.counters.drop()  # spoofed, misaddressed, or nobody of this run
            return
        lockstep = self.cfg.mode is Mode.LOCKSTEP
        if lockstep and self.latest_tick >= 0 and \
                not (self.latest_tick - 2 <= msg.tick <= self.latest_tick + 2):
            self.counters.drop()
            return
        if not self._plausible(msg.position):
            self.counters.drop()  # outside the environment: nobody can be there
            return
        if lockstep and sender in self.inbox.get(msg.tick, {}):
            self.counters.drop()  # a second position for the same tick: keep the first
            return
        if not lockstep and msg.tick < self.rt_ticks.get(sender, -1):
            self.counters.drop()  # older than the newest we have from it: a replay
            return
        self.counters.received(sender, len(payload))
        if lockstep:
            self.inbox.setdefault(msg.tick, {})[sender] = msg
            if self.open is not None and msg.tick == self.open.t:
                self._talk_back(sender, msg.tick)
            if self.phase is Phase.EXCHANGE and msg.tick == self.open.t:
                self._exchange_progress()
        else:
            self.rt_ticks[sender] = msg.tick
            self.rt_seen[sender] = (np.asarray(msg.position, float), as_samples(msg.listen),
                                    self._now)

    def _on_state(self, key: str, payload: bytes, now: float) -> None:
        try:
            st = self.codec.decode(payload, m.State, key=key)
        except m.DecodeError:
            self.counters.drop()
            return
        if st.agent != self.id or not self._plausible(st.position):
            self.counters.drop()
            return
        if self.cfg.mode is Mode.REALTIME:
            if self.rt_state is not None and st.tick < self.rt_state.tick:
                self.counters.drop()  # older than the state in use: a replay
                return
            self._rt_on_state(st, now)
            return
        if not self.world_alive and self.world_gone_since is not None:
            return  # a stale state from a dead world
        if st.tick <= self.closed_tick:
            if not (st.tick == self.closed_tick and self._resend(st.tick)):
                self.counters.drop()  # a replayed or spoofed old tick
            return
        # worldsim opens one tick at a time: a state beyond the next tick is plausible only
        # when worldsim's own key vouches for it (it went on without us); else it is
        # dropped, and one for the next tick while ours is open waits for ours to close
        vouched = self.codec.proves_sender
        if self.phase is not Phase.IDLE:
            if st.tick == self.open.t:
                self._resend(st.tick)  # worldsim resends a tick after the router came back
                return
            if not vouched:
                if st.tick == self.open.t + 1 and self.stashed is None:
                    self.stashed = st
                else:
                    self.counters.drop()
                return
            # the run went on without us (we were cut off and dropped): rejoin it
            log.warning("tick %d abandoned: worldsim is at tick %d", self.open.t, st.tick)
            self.stashed = st
            self._rejoin(now)
            self._run_stashed(now)
            return
        if self.closed_tick >= 0 and st.tick > self.closed_tick + 1:
            if not vouched:
                self.counters.drop()
                return
            log.warning("worldsim skipped from tick %d to %d: rejoining", self.closed_tick, st.tick)
            self.stashed = st
            self._rejoin(now)
            self._run_stashed(now)
            return
        self._open_tick(st, now)

    def _run_stashed(self, now: float) -> None:
        if self.stashed is not None and self.phase is Phase.IDLE:
            st, self.stashed = self.stashed, None
            if self.closed_tick < 0 or st.tick == self.closed_tick + 1:
                self._open_tick(st, now)

    def _resend(self, tick: int) -> bool:
        """Send this tick's position messages (and command) again: after a router
        restart some were lost in between; receivers keep the first copy of each."""
        done = False
        log.info("resending tick %d", tick)
        if self.last_sent is not None and self.last_sent[0] == tick:
            _, body, contacts = self.last_sent
            for k in contacts:
                key = self.keys.pos(k, self.id)
                self._put(key, self.codec.seal(body, key=key), peer=k)
            done = True
        if tick in self.extra_sent:
            kind = "frontier" if self.cfg.controller is Controller.EXACT else "view"
            for j, data in self.extra_sent[tick].items():
                self._put(getattr(self.keys, kind)(j, self.id), data, count=False)
            done = True
        if self.last_cmd is not None and self.last_cmd[0] == tick:
            self._put(self.keys.cmd(self.id), self.last_cmd[1])
            done = True
        return done

    # -- lockstep ------------------------------------------------------------------------
    def _point(self, st: m.State) -> np.ndarray:
        """Where this agent is, as its controller sees it: the position, or for a unicycle
        (a heading in the state) the point ``lookahead`` ahead of its axle centre."""
        p = np.asarray(st.position, dtype=float)
        if st.heading is None:
            return p
        return p + self.cfg.lookahead * np.array([math.cos(st.heading), math.sin(st.heading)])

    def _open_tick(self, st: m.State, now: float) -> None:
        t = st.tick
        p = self._point(st)
        if self.cfg.comm is Comm.BROADCAST:
            self.know.begin_tick(t, p, st.max_step)
            # everyone of the scenario (worldsim waited for all of them) plus joiners,
            # minus the departed: independent of when each liveliness PUT arrived here
            everyone = set(range(len(self.pb.scenario.agents))) | self.alive
            contacts = sorted(everyone - self.dead - {self.id})
        else:
            contacts = self.know.begin_tick(t, p, st.max_step)
        if st.density is not None:
            try:
                self.density = density_from_spec(st.density)
            except OptionError:
                self.counters.drop()
        ask_unplaced = False
        if st.epoch != self.epoch:
            # an agent (re)joined somewhere: it may sit inside our completeness radius
            self.epoch = st.epoch
            self.know.reset()
            ask_unplaced = True
        self.latest_tick = t
        self.snap[t] = (p, self.know.announce.copy())
        for old in [k for k in self.snap if k < t - 2]:
            del self.snap[old]
        keep = []
        for handle, key, msg in self.pending:
            if msg.tick == t:
                self._answer(handle, key, msg, self.snap[t])
            elif msg.tick > t:
                keep.append((handle, key, msg))
            else:
                self._out.append(Finalize(handle))
        self.pending = keep
        self.tile_keys = frozenset({self._tile_key(p)})
        # keep the unplaced queryable through the first tick: neighbours may still ask
        # it for that tick while the new tile queryable is on its way to the router
        if self.unplaced:
            if self.placed_tick is None:
                self.placed_tick = t
            elif t > self.placed_tick:
                self.unplaced = False
        self._sync_queryables()
        tk = _Tick(t=t, p=p, max_step=float(st.max_step), contacts=contacts,
                   ann=self.know.announce.copy(), scan=st.scan, opened_at=now,
                   ask_unplaced=ask_unplaced)
        tk.deadline = now + self.cfg.tick_timeout if self.link.up else None
        self.open = tk
        msg = m.Position(sender=self.id, tick=t, position=(float(p[0]), float(p[1])),
                         listen=[float(a) for a in tk.ann], stamp_ns=self._stamp(now))
        body = self.codec.body(msg)  # serialised once, sealed per contact
        for k in contacts:
            key = self.keys.pos(k, self.id)
            self._put(key, self.codec.seal(body, key=key), peer=k)
        self.last_sent = (t, body, list(contacts))
        if self.cfg.map_mode is MapMode.SENSED and st.scan is None:
            log.error("sensed mode but worldsim sent no scan (start worldsim with --sensor)")
        self.phase = Phase.EXCHANGE
        for k in sorted(self.inbox.get(t, {})):
            self._talk_back(k, t)
        self._exchange_progress()

    def _talk_back(self, sender: int, t: int) -> None:
        """With ``on_loss="justified"``: a position from an agent that is no contact of
        ours means it counts us as one (it heard us last tick, we lost its message): send
        it ours, or it waits for us until its timeout, and next tick the roles swap. With
        "query" the discovery query re-pairs the two instead."""
        if self.cfg.on_loss != "justified" or self.last_sent is None or \
                self.last_sent[0] != t or sender in self.last_sent[2]:
            return
        _, body, contacts = self.last_sent
        key = self.keys.pos(sender, self.id)
        self._put(key, self.codec.seal(body, key=key), peer=sender)
        contacts.append(sender)

    def _missing(self) -> list[int]:
        tk = self.open
        box = self.inbox.get(tk.t, {})
        return [k for k in tk.contacts if k not in box and k not in self.dead]

    def _exchange_progress(self) -> None:
        if self.phase is Phase.EXCHANGE and not self._missing():
            self._exchange_done()

    def _exchange_done(self) -> None:
        tk = self.open
        tk.heard_all = not self._missing()
        box = self.inbox.pop(tk.t, {})
        for old in [k for k in self.inbox if k < tk.t]:
            del self.inbox[old]
        for k, pm in box.items():
            # a position from a non-contact is still that agent's true position now
            tk.known[k] = np.asarray(pm.position, float)
            self.know.record(k, pm.position, pm.listen)
        self.know.settle()  # contacts not heard from (timed out) are unknown now
        if not tk.known and self.know.vouched() <= 0.0 and self.cfg.comm is Comm.NEIGHBORS and \
                not (tk.timed_out and self.cfg.on_loss == "justified"):
            # knowing nobody, no cell can be certified (it needs 2 rho <= 0): its cell
            # would be the whole view, the costliest one there is (on a 4,600-edge strip
            # the sweep's depth complexity ran to millions of pairs), and is never used.
            # Search first, compute after.
            self._start_search(tk, None)
            return
        self._compute(tk)

    def _job(self, p, known: dict[int, np.ndarray], scan) -> CellJob:
        nb = tuple((k, float(known[k][0]), float(known[k][1])) for k in sorted(known))
        if self.cfg.map_mode is MapMode.SENSED and scan is None:
            scan = _NO_SCAN
        return CellJob(position=(float(p[0]), float(p[1])), neighbors=nb, density=self.density,
                       controller=self.cfg.controller.value,
                       scan=scan if self.cfg.map_mode is MapMode.SENSED else None)

    def _compute(self, tk: _Tick) -> None:
        self.phase = Phase.COMPUTE
        known = tk.known
        if tk.timed_out and self.cfg.on_loss == "justified":
            # aim with the unheard contacts where they were last (stand-ins); the step is
            # then shortened to what their motion since allows (_justified)
            # (last tick's partners too: a ghost beyond the isotropic radius is pruned from
            # the certificate's view, but it still shapes the cell)
            extra = {k: np.asarray(g[0], float) for k, g in self.know.ghosts.items()
                     if k not in known}
            extra.update({k: np.asarray(prt.position, float)
                          for k, prt in self.know.previous.items() if k not in known})
            tk.stand_ins = tuple(sorted(extra))
            known = {**extra, **known}
        tk.job_ids = frozenset(tk.known)
        job = self._job(tk.p, known, tk.scan)
        if job.scan is _NO_SCAN:
            self._on_computed_tick(tk, CellResult(ok=False, error="no scan"), self._now)
            return
        self._computing = self._request()
        self._out.append(Compute(self._computing, job))

    def _on_computed(self, request: int, result: CellResult, now: float) -> None:
        if request != self._computing:
            return  # from a tick abandoned meanwhile
        self._computing = None
        if self.cfg.mode is Mode.REALTIME:
            self._rt_computed(result, now)
            return
        tk = self.open
        if tk is None or self.phase is not Phase.COMPUTE:
            return
        if tk.phase2:  # exact, lu: the command from what the second exchange brought
            tk.result = result
            self._close_tick(now)
            return
        if not result.ok:
            log.error("own position outside Q_delta (%s); holding still", result.error)
        self._on_computed_tick(tk, result, now)

    def _on_computed_tick(self, tk: _Tick, result: CellResult, now: float) -> None:
        if result.ok and set(tk.known) - tk.job_ids:
            self._compute(tk)  # someone became known while the job was out: again, with it
            return
        tk.result = result
        if not result.ok:
            tk.certified = False
            self._close_tick(now)
            return
        if self.cfg.comm is Comm.BROADCAST:
            tk.certified = tk.heard_all  # everyone's position, or a cell that may be wrong
            if not tk.certified:
                self.counters.uncertified_cells += 1
            self._cell_done(tk, now)
            return
        support = np.asarray(result.support)
        tk.certified = self.know.certified(support, result.rho) and not tk.stand_ins
        if not tk.certified:
            self.counters.uncertified_cells += 1
        if tk.certified or (tk.searched and tk.radius >= tk.full) or \
                (tk.timed_out and self.cfg.on_loss == "justified"):
            self._cell_done(tk, now)
            return
        if not tk.searched:
            self._start_search(tk, result.rho)
            return
        tk.full = min(tk.full, self.know.query_radius(result.rho, tk.max_step))
        tk.inner, tk.radius = tk.radius, min(tk.full, max(
            2.0 * tk.radius, self.know.query_radius(result.rho, tk.max_step)))
        self._discover(tk, now)

    def _cell_done(self, tk: _Tick, now: float) -> None:
        """The cell is as certified as it gets: command, or the second exchange first."""
        if tk.result.phase1 is None:
            self._close_tick(now)
        else:
            self._start_frontier(tk, now)

    # -- exact, lu: the second exchange ---------------------------------------------------
    def _start_frontier(self, tk: _Tick, now: float) -> None:
        """Send what the others need of this cell and wait for what we need of theirs.

        ``exact``: each Voronoi neighbour gets this cell's boundary on their bisector
        (possibly none), and is waited for: every piece the agent can need lies on a
        Voronoi edge, and Voronoi neighbours are mutual. ``lu``: every agent it knows
        gets its view and is waited for; one that did not know it answers with its own
        (``View.reply``), so each side gets the views it needs (agentd.compute)."""
        ph = tk.result.phase1
        tk.phase1 = ph
        tk.announce = tk.result.support  # partners must cover what was certified
        t = tk.t
        sent: dict[int, bytes] = {}
        if self.cfg.controller is Controller.EXACT:
            send = sorted(set(ph.voronoi_neighbors) | set(ph.pieces))
            for j in send:
                piece = ph.pieces.get(j)
                segs = [] if piece is None else [
                    (tuple(a), tuple(b)) for a, b in piece.segments.tolist()]
                msg = m.Frontier(sender=self.id, tick=t, owner=(float(tk.p[0]), float(tk.p[1])),
                                 segments=segs, stamp_ns=self._stamp(now))
                key = self.keys.frontier(j, self.id)
                sent[j] = self.codec.encode(msg, key=key)
            tk.frontier_wait = frozenset(ph.voronoi_neighbors)
        else:
            view = self._view_msg(t, ph.view, reply=False, now=now)
            for j in ph.neighbor_ids:
                key = self.keys.view(j, self.id)
                sent[j] = self.codec.seal(view, key=key)
            tk.frontier_wait = frozenset(ph.neighbor_ids)
            self.views[t] = (ph.view, frozenset(ph.neighbor_ids))
            for old in [k for k in self.views if k < t - 2]:
                del self.views[old]
            for j in sorted(self.view_asked.pop(t, set()) - set(ph.neighbor_ids)):
                self._reply_view(t, j, now)
        kind = "frontier" if self.cfg.controller is Controller.EXACT else "view"
        for j, data in sent.items():
            self._put(getattr(self.keys, kind)(j, self.id), data, count=False)
            self.counters.extra(len(data))
        self.extra_sent = {t: sent}
        self.phase = Phase.FRONTIER
        tk.deadline = now + self.cfg.tick_timeout if self.link.up else None
        self._frontier_progress()

    def _view_msg(self, t: int, view, *, reply: bool, now: float) -> bytes:
        poly = [(float(x), float(y)) for x, y in np.asarray(view.polygon, float).reshape(-1, 2)]
        return self.codec.body(m.View(sender=self.id, tick=t, owner=tuple(map(float, view.owner)),
                                      polygon=poly, reply=reply, stamp_ns=self._stamp(now)))

    def _reply_view(self, t: int, j: int, now: float) -> None:
        view = self.views.get(t)
        if view is None:
            return
        key = self.keys.view(j, self.id)
        data = self.codec.seal(self._view_msg(t, view[0], reply=True, now=now), key=key)
        self._put(key, data, count=False)
        self.counters.extra(len(data))

    def _frontier_missing(self) -> list[int]:
        tk = self.open
        box = self.extra_inbox.get(tk.t, {})
        return sorted(j for j in tk.frontier_wait if j not in box and j not in self.dead)

    def _frontier_progress(self) -> None:
        tk = self.open
        if self.phase is not Phase.FRONTIER or self._frontier_missing():
            return
        self._frontier_done(tk)

    def _frontier_done(self, tk: _Tick) -> None:
        from .compute import FrontierJob

        box = self.extra_inbox.pop(tk.t, {})
        for old in [k for k in self.extra_inbox if k < tk.t]:
            del self.extra_inbox[old]
        received = tuple(box[j] for j in sorted(box))
        tk.phase2 = True
        self.phase = Phase.COMPUTE
        self._computing = self._request()
        self._out.append(Compute(self._computing, FrontierJob(
            self.cfg.controller.value, tk.phase1, received, self.density)))

    def _on_extra(self, kind: str, key: str, payload: bytes) -> None:
        """A bisector piece (exact) or a view (lu) from another agent."""
        if self.cfg.controller.value not in TWO_PHASE or \
                (kind == "frontier") != (self.cfg.controller is Controller.EXACT):
            self.counters.drop()
            return
        sender = self.keys.last_int(key)
        model = m.Frontier if kind == "frontier" else m.View
        try:
            msg = self.codec.decode(payload, model, key=key)
        except m.DecodeError:
            self.counters.drop()
            return
        if sender is None or msg.sender != sender or sender == self.id or \
                (self.latest_tick >= 0 and not (self.latest_tick - 2 <= msg.tick <= self.latest_tick + 2)) \
                or not self._plausible(msg.owner):
            self.counters.drop()
            return
        box = self.extra_inbox.setdefault(msg.tick, {})
        if sender in box:
            self.counters.drop()  # a second copy: keep the first
            return
        if kind == "frontier":
            from viscover.geometry.gradient import BisectorPieces

            box[sender] = BisectorPieces(owner=np.asarray(msg.owner, float),
                                         segments=np.asarray(msg.segments, float).reshape(-1, 2, 2))
        else:
            from viscover.control.lu import AgentView

            box[sender] = AgentView(owner=np.asarray(msg.owner, float),
                                    polygon=np.asarray(msg.polygon, float).reshape(-1, 2))
            if not msg.reply:  # it knows us: answer unless it gets our view anyway
                mine = self.views.get(msg.tick)
                if mine is None:
                    self.view_asked.setdefault(msg.tick, set()).add(sender)
                elif sender not in mine[1]:
                    self._reply_view(msg.tick, sender, self._now)
        tk = self.open
        if tk is not None and self.phase is Phase.FRONTIER and msg.tick == tk.t:
            self._frontier_progress()

    def _start_search(self, tk: _Tick, rho: float | None) -> None:
        """The expanding search: start at the radius we can already vouch for (or two
        tiles) and widen only while the cell, shrunk by who was found, needs it."""
        if rho is None:  # no cell yet: the widest a search can need
            tk.full = 2.0 * self.r if self.r else 2.0 * self.pb.env.scale
        else:
            tk.full = self.know.query_radius(rho, tk.max_step)
        tk.inner = 0.0
        tk.radius = min(tk.full, max(2.0 * self.tiles.size, self.know.vouched()))
        if tk.known:
            # with partners the cell is near its true size: one query with the slack of
            # query_radius keeps the certificate for many ticks
            tk.radius = tk.full
        tk.searched = True
        self._discover(tk, self._now)

    def _discover(self, tk: _Tick, now: float) -> None:
        """Ask the tiles meeting the annulus inner < d <= radius who is there."""
        self.phase = Phase.DISCOVER
        tiles = [t for t in self.tiles.meeting_disc(tk.p, tk.radius)
                 if self.tiles.farthest(t, tk.p) > tk.inner]
        keys = [self.keys.tile_query(ix, iy) for ix, iy in tiles]
        if tk.ask_unplaced:
            keys.append(self.keys.tile_unplaced_query())  # newcomers of this tick
        q = m.Discover(sender=self.id, tick=tk.t, position=(float(tk.p[0]), float(tk.p[1])),
                       radius=tk.radius, inner=tk.inner,
                       listen=[float(a) for a in self.know.announce], stamp_ns=self._stamp(now))
        tk.query = _Query(request=self._request(), tick=tk.t, p=tk.p, radius=tk.radius,
                          inner=tk.inner, tiles=tiles, keys=tuple(keys),
                          payload=self.codec.encode(q, key=self.keys.discovery()))
        self._ask(tk.query, now)

    def _steady_at(self) -> float:
        """When the link will have been up for STEADY_LINK (inf while it is down)."""
        if not self.link.up:
            return math.inf
        return self.link.last_down_at + outage.STEADY_LINK + 1e-6

    def _ask(self, q: _Query, now: float) -> None:
        # right after an outage others may still be reconnecting (their queryables are
        # not back yet): a query then would miss them, so wait until the link has been
        # steady for a while (the swarm holds still meanwhile)
        if self.link.up_for(now) < outage.STEADY_LINK:
            q.began = None
            return
        q.began = now
        q.found = {}
        self.counters.queries += len(q.keys)
        self.counters.sent(None, len(q.payload), count=len(q.keys))
        self._out.append(Get(q.request, q.keys, q.payload, self.cfg.query_timeout))

    def _query_of(self, request: int) -> _Query | None:
        if self.cfg.mode is Mode.REALTIME:
            q = self.rt_query
            return q if q is not None and q.request == request else None
        tk = self.open
        if tk is not None and tk.query is not None and tk.query.request == request:
            return tk.query
        return None

    def _on_reply(self, request: int, key: str, payload: bytes) -> None:
        q = self._query_of(request)
        if q is None:
            return
        try:
            f = self.codec.decode(payload, m.Found, key=self.keys.discovery())
        except m.DecodeError:
            self.counters.drop()
            return
        key_sender = self.keys.last_int(key)
        d = math.hypot(f.position[0] - q.p[0], f.position[1] - q.p[1])
        if f.sender == self.id or key_sender != f.sender or not self._member(f.sender) or \
                f.tick != q.tick or \
                d > q.radius or d <= q.inner:
            self.counters.drop()
            return
        self.counters.received(None, len(payload))
        q.found[f.sender] = f

    def _on_query_done(self, request: int, found_keys: frozenset, now: float) -> None:
        if request == self.reconcile_request:
            self._reconciled(found_keys, now)
            return
        q = self._query_of(request)
        if q is None:
            return
        if not self.link.steady(q.began):
            # the router went during the query: some replies may be lost; ask again
            log.warning("tick %d: router lost during discovery; asking again when back", q.tick)
            q.request = self._request()
            self._ask(q, now)
            return
        ids = sorted(q.found)
        rec = m.DiscoveryRecord(sender=self.id, tick=q.tick, radius=q.radius, tiles=q.tiles,
                                found=ids, positions=[q.found[k].position for k in ids],
                                stamp_ns=self._stamp(now))
        key = self.keys.disc(self.id)
        self._put(key, self.codec.encode(rec, key=key), count=True)
        if self.cfg.mode is Mode.REALTIME:
            self._rt_found(q, now)
            return
        tk = self.open
        tk.query = None
        self.dead -= set(q.found)  # it answered for this tick: it is alive
        for k, f in q.found.items():
            tk.known[k] = np.asarray(f.position, float)
            self.know.record(k, f.position, f.listen)
        self.know.after_query(q.radius)
        if not tk.known and tk.radius < tk.full:
            # still nobody: a lone cell is the whole view (the costliest there is) and
            # can only say "widen"; widen first, compute once someone is known
            tk.inner, tk.radius = tk.radius, min(tk.full, 2.0 * tk.radius)
            self._discover(tk, now)
            return
        self._compute(tk)

    def _close_tick(self, now: float) -> None:
        tk = self.open
        res = tk.result
        if res is not None and res.ok:
            nxt = tk.p + self.pb.scenario.dt * np.asarray(res.velocity)
            # declare the tile of the next position (known exactly: worldsim integrates
            # p + dt u) before the command, so the agent is reachable there when the next
            # tick starts; the old tile is dropped at the start of that tick
            self.tile_keys = frozenset({self._tile_key(tk.p), self._tile_key(nxt)})
            self._sync_queryables()
        if not tk.certified and self.cfg.comm is Comm.NEIGHBORS:
            self.uncertified += 1
        if not tk.certified and res is not None and res.ok:
            res = self._justified(tk, res)
        data = self._command(tk.t, tk.p, res, tk.known, tk.certified, now)
        self.last_cmd = (tk.t, data)
        self._put(self.keys.cmd(self.id), data)
        support = np.asarray(tk.announce if tk.announce is not None else res.support) \
            if res is not None and res.ok else np.zeros(DIRECTIONS)
        self.know.end_tick(support)
        self.closed_tick = tk.t
        if tk.t % self.cfg.stats_every == 0:  # cumulative; the last ones go out on exit
            self._send_stats(tk.t, now)
        self.open = None
        self.phase = Phase.IDLE
        if self.rejoin_wanted:
            self._rejoin(now)
        self._run_stashed(now)

    def _justified(self, tk: _Tick, res: CellResult) -> CellResult:
        """The move an uncertified cell allows: what certified knowledge justifies.

        Certified knowledge at this tick: the positions heard (exact), each ghost g
        (known before, unheard now) somewhere in the disc (g0, u), and everybody else
        farther than C = ``know.isotropic``. The cell was computed from the heard positions
        (and, with ``on_loss="justified"``, the ghosts' last positions), so it lies in
        Q_delta, is star-shaped w.r.t. p, and the step already ends inside it. A point
        p + t d of the step is in the agent's *true* cell if, in addition, it is closer
        to p than to any possible position of the others:

        * unknown agents: t <= C / 2;
        * ghost (g0, u), w = g0 - p: t + u <= |t d - w|, i.e. t <= (|w|^2 - u^2) /
          (2 (u + d . w)) when u + d . w > 0 (else no bound); a disc reaching p: t = 0.

        The step keeps its direction and is shortened to the least of these (0: hold).
        """
        u = np.asarray(res.velocity, dtype=float)
        speed = float(np.hypot(*u))
        step = self.pb.scenario.dt * speed
        if step == 0.0:
            return res
        d = u / speed
        reach = max(0.0, self.know.isotropic / 2.0)
        for k, (g, unc) in self.know.ghosts.items():
            if k in tk.known:
                continue
            w = np.asarray(g, dtype=float) - tk.p
            ww = float(w @ w)
            if unc * unc >= ww:
                reach = 0.0
                break
            den = 2.0 * (unc + float(d @ w))
            if den > 0.0:
                reach = min(reach, (ww - unc * unc) / den)
        if step <= reach:
            return res
        if reach <= 0.0:
            self.counters.held += 1
            reach = 0.0
        else:
            self.counters.shrunk += 1
        scale = reach / step
        return dataclasses.replace(res, velocity=(float(u[0] * scale), float(u[1] * scale)))

    def _command(self, t: int, p, res: CellResult | None, known, certified: bool,
                 now: float) -> bytes:
        ids = sorted(known)
        if res is None or not res.ok:
            out = m.Command(sender=self.id, tick=t, velocity=(0.0, 0.0),
                            centroid=(float(p[0]), float(p[1])),
                            position=(float(p[0]), float(p[1])), mass=0.0, rho=0.0,
                            certified=False, known=ids, stamp_ns=self._stamp(now))
        else:
            out = m.Command(sender=self.id, tick=t, velocity=res.velocity, centroid=res.centroid,
                            position=(float(p[0]), float(p[1])), mass=res.mass, rho=res.rho,
                            certified=bool(certified), known=ids, neighbors=list(res.neighbors),
                            cell=list(res.outline), stamp_ns=self._stamp(now))
        return self.codec.encode(out, key=self.keys.cmd(self.id))

    # -- discovery queries from others ---------------------------------------------------------
    def _on_query(self, handle, key: str, payload: bytes, now: float) -> None:
        try:
            msg = self.codec.decode(payload, m.Discover, key=self.keys.discovery())
        except m.DecodeError:
            self.counters.drop()
            self._out.append(Finalize(handle))
            return
        if msg.sender == self.id or not self._member(msg.sender) or \
                not self._plausible(msg.position):
            if msg.sender != self.id:
                self.counters.drop()  # nobody of this run: never waited for, never told
            self._out.append(Finalize(handle))
            return
        if self.cfg.mode is Mode.REALTIME:
            # no common tick: answer with the newest position we have
            if self.latest_tick >= 0:
                self._answer(handle, key, msg, self.snap[self.latest_tick])
            else:
                self._out.append(Finalize(handle))
            return
        snap = self.snap.get(msg.tick)
        if snap is not None:
            self._answer(handle, key, msg, snap)
            return
        unplaced = "/tile/u/u/" in key
        if self._offline() and msg.tick > self.latest_tick and len(self.pending) < 256:
            # back from a partition, before we noticed: we rejoin at that tick; answer
            # when its state comes
            self.pending.append((handle, key, msg))
        elif (self.latest_tick >= 0 and msg.tick == self.latest_tick + 1) or \
                (self.latest_tick < 0 and (msg.tick == 0 or unplaced)):
            # the querier is one tick ahead: we get that tick's state as soon as worldsim
            # closes ours; answer then
            self.pending.append((handle, key, msg))
        else:
            # we are not in that tick (a newcomer before its first state, say): finalize
            # at once so the querier does not wait for us
            self._out.append(Finalize(handle))

    def _answer(self, handle, key: str, msg: m.Discover, snap) -> None:
        p, ann = snap
        d = math.hypot(p[0] - msg.position[0], p[1] - msg.position[1])
        if msg.inner < d <= msg.radius or (msg.inner == 0 and d == 0):
            found = m.Found(sender=self.id, tick=msg.tick, position=(float(p[0]), float(p[1])),
                            listen=[float(a) for a in ann], stamp_ns=0)
            data = self.codec.encode(found, key=self.keys.discovery(), to=msg.sender)
            # the querier is our partner at that tick from now on
            if msg.tick in (self.closed_tick, self.know.tick):
                self.know.record(msg.sender, msg.position, as_samples(msg.listen), ann, tick=msg.tick)
                tk = self.open
                if tk is not None and tk.t == msg.tick and msg.tick != self.closed_tick:
                    # the querier is known now (no ghost any more): its position must
                    # shape this tick's cell, or the certificate vouches for a cell
                    # computed without it (found with a lost position message)
                    tk.known.setdefault(msg.sender, np.asarray(msg.position, float))
            if self.cfg.mode is Mode.REALTIME:
                self.rt_seen[msg.sender] = (np.asarray(msg.position, float), as_samples(msg.listen),
                                            self._now)
            # reply on the tile that was asked (the query's key), under our own id
            self._out.append(Reply(handle, key.rsplit("/", 1)[0] + f"/{self.id}", data))
            self.counters.sent(None, len(data))  # per-peer counts are position messages
            self.counters.query_replies += 1
        self._out.append(Finalize(handle))

    # -- liveliness, departures, the router link ---------------------------------------------
    def _on_liveliness(self, key: str, up: bool, now: float) -> None:
        if key == self.keys.alive_world():
            if up:
                self.departures.returned("world")
                self.world_alive = True
                self.world_gone_since = None
            else:
                self.departures.deleted("world", now)
            return
        k = self.keys.last_int(key)
        if k is None or k == self.id or not self._member(k):
            return
        if up:
            self.rt_ticks.pop(k, None)  # a restarted agent counts its ticks from 0 again
            self.departures.returned(k)
            self.alive.add(k)
            self.dead.discard(k)
        else:
            self.departures.deleted(k, now)  # a departure once the link is seen up

    def _settle_departures(self, now: float) -> None:
        gone = self.departures.confirmed()
        for k in gone:
            self._depart(k, now)

    def _depart(self, k, now: float) -> None:
        if k == "world":
            self.world_alive = False
            self.world_gone_since = now
            return
        self.alive.discard(k)
        self.dead.add(k)
        self.know.forget(k)
        self._exchange_progress()
        if self.open is not None and self.phase is Phase.FRONTIER:
            self._frontier_progress()

    def _on_link(self, zid: str | None, now: float) -> None:
        change = self.link.poll(zid, now)
        tk = self.open
        if change is outage.LinkChange.DOWN:
            log.warning("router unreachable: holding still until it is back")
            self.world_gone_since = None  # worldsim's silence is the link's, not its death
            if tk is not None:
                tk.deadline = None  # no router: hold, no timeout
        elif change is not None:
            if change is outage.LinkChange.RETURNED:
                # the same router, still running: it expired our session, so worldsim
                # dropped us; come back as a newcomer (like a restart with this id)
                log.warning("link back: rejoining")
                self.rejoin_wanted = True
                if self.phase is Phase.EXCHANGE or self.phase is Phase.IDLE:
                    self._rejoin(now)
            else:
                log.warning("router back (restarted): resuming")
            # whoever died meanwhile sends no DELETE now: ask who is there
            self.reconcile_at = now + outage.RECONCILE_AFTER
            self.world_alive = True  # the token returns shortly; do not time out meanwhile
            if tk is not None and self.open is tk:
                tk.deadline = now + self.cfg.tick_timeout

    def _on_timer(self, now: float) -> None:
        if self.world_gone_since is not None and \
                now - self.world_gone_since >= self.cfg.world_timeout:
            log.error("worldsim gone for %.0fs; exiting", self.cfg.world_timeout)
            self._finish(EXIT_GONE, "worldsim gone", now)
            return
        if self.link.offline_for(now) >= self.cfg.router_timeout:
            log.error("router unreachable for %.0fs; exiting", self.cfg.router_timeout)
            self._finish(EXIT_GONE, "router gone", now)
            return
        if self.reconcile_at is not None and now >= self.reconcile_at:
            self._reconcile(now)
        tk = self.open
        if tk is not None and self.phase is Phase.EXCHANGE and tk.deadline is not None \
                and now >= tk.deadline:
            log.warning("tick %d: no position from %s after %.3gs; going on without",
                        tk.t, self._missing(), self.cfg.tick_timeout)
            self.counters.tick_timeouts += 1
            tk.timed_out = True
            self._exchange_done()
        if tk is not None and self.phase is Phase.FRONTIER and tk.deadline is not None \
                and now >= tk.deadline:
            log.warning("tick %d: nothing from %s for the second exchange after %.0fs; going "
                        "on without", tk.t, self._frontier_missing(), self.cfg.tick_timeout)
            self._frontier_done(tk)
        if tk is not None and tk.query is not None and tk.query.began is None and \
                self.link.up_for(now) >= outage.STEADY_LINK:
            self._ask(tk.query, now)
        if self.cfg.mode is Mode.REALTIME:
            self._rt_timer(now)

    def _reconcile(self, now: float) -> None:
        """After an outage: ask which tokens exist, through a link that is steady."""
        if self.link.up_for(now) < outage.STEADY_LINK:
            self.reconcile_at = now + outage.RETRY_EVERY
            return
        self.reconcile_at = None
        self.reconcile_request = self._request()
        self._reconcile_began = now
        self._out.append(LivelinessGet(self.reconcile_request,
                                       (self.keys.alive_agents(), self.keys.alive_world())))

    def _reconciled(self, there: frozenset, now: float) -> None:
        self.reconcile_request = None
        if not self.link.steady(self._reconcile_began):
            self.reconcile_at = now + outage.RETRY_EVERY  # the link broke again: ask later
            return
        if self.keys.alive_world() not in there:
            self._depart("world", now)
        ids = {self.keys.last_int(k) for k in there}
        for k in sorted(self.alive):
            if k not in ids:
                self._depart(k, now)

    def _rejoin(self, now: float) -> None:
        """Forget the run's past and start over as a newcomer with this id (worldsim
        dropped us while we were cut off; it adds us back with a new join epoch)."""
        log.info("rejoining as a newcomer (last closed tick %d)", self.closed_tick)
        self.rejoin_wanted = False
        self.rejoined_at = now
        self.latest_tick = -1
        self.snap.clear()
        # queries held while offline are for ticks to come: answered when they open
        self.closed_tick = -1
        self.inbox.clear()
        self.know = Knowledge(sensing_range=self.r)
        self.epoch = -1
        self.placed_tick = None
        self.last_sent = self.last_cmd = None
        self.open = None
        self._computing = None
        self.phase = Phase.IDLE
        self.unplaced = True
        self._sync_queryables()

    # -- realtime ---------------------------------------------------------------------------

    def _rt_on_state(self, st: m.State, now: float) -> None:
        """Keep the newest own state; the period timer does the rest."""
        first = self.rt_state is None
        self.rt_state = st
        if st.density is not None:
            try:
                self.density = density_from_spec(st.density)
            except OptionError:
                self.counters.drop()
        p = self._point(st)
        self.latest_tick = st.tick
        self.snap[st.tick] = (p, self.know.announce.copy())
        for old in [k for k in self.snap if k < st.tick - 2]:
            del self.snap[old]
        self.tile_keys = frozenset({self._tile_key(p)})
        if self.unplaced:
            if self.placed_tick is None:
                self.placed_tick = st.tick
            elif st.tick > self.placed_tick:
                self.unplaced = False
        self._sync_queryables()
        if first:
            self.rt_next = now
        self.rt_point = p

    def _rt_timer(self, now: float) -> None:
        period = 1.0 / self.cfg.hz
        if self.rt_state is None or now < self.rt_next:
            return
        self.rt_next = max(self.rt_next + period, now) if now - self.rt_next < period \
            else now + period
        if self.rt_busy or not self.world_alive:
            return
        self._now = now
        st = self.rt_state
        p = self.rt_point
        stale = max(1.0, 5 * period)
        fresh = {k: v for k, v in self.rt_seen.items() if now - v[2] < stale and k in self.alive}
        ann = self.know.announce
        msg = m.Position(sender=self.id, tick=self.rt_n, position=(float(p[0]), float(p[1])),
                         listen=[float(a) for a in ann], stamp_ns=self._stamp(now))
        if self.cfg.comm is Comm.BROADCAST:
            targets = sorted(self.alive - {self.id})
        else:
            cap = 2 * self.r if self.r else math.inf
            # positions are up to a second old here: take 4 steps of slack either way
            slack = 4 * st.max_step
            targets = sorted(k for k, (q, a, _) in fresh.items()
                             if np.hypot(*(q - p)) <= cap and
                             self.know.pair_needed(p, q, ann, a, slack, slack))
        body = self.codec.body(msg)
        for k in targets:
            key = self.keys.pos(k, self.id)
            self._put(key, self.codec.seal(body, key=key), peer=k)
        self.rt_known = {k: v[0] for k, v in fresh.items()}
        self.rt_p = p
        self.rt_busy = True
        self.rt_queried = False
        self._rt_compute()

    def _rt_compute(self) -> None:
        job = self._job(self.rt_p, self.rt_known, self.rt_state.scan)
        if job.scan is _NO_SCAN:
            self._rt_computed(CellResult(ok=False, error="no scan"), self._now)
            return
        self._computing = self._request()
        self._out.append(Compute(self._computing, job))

    def _rt_computed(self, result: CellResult, now: float) -> None:
        st = self.rt_state
        if result.ok and self.cfg.comm is Comm.NEIGHBORS and not self.rt_queried:
            drift = 4 * st.max_step * (now - self.rt_last_query) * self.cfg.hz
            if 2 * result.rho > self.rt_query_radius - drift or now - self.rt_last_query > 2.0:
                self.rt_query_radius = self.know.query_radius(result.rho, st.max_step)
                self.rt_queried = True
                self.rt_last_query = now
                tiles = self.tiles.meeting_disc(self.rt_p, self.rt_query_radius)
                keys = tuple(self.keys.tile_query(ix, iy) for ix, iy in tiles)
                q = m.Discover(sender=self.id, tick=self.rt_n,
                               position=(float(self.rt_p[0]), float(self.rt_p[1])),
                               radius=self.rt_query_radius, inner=0.0,
                               listen=[float(a) for a in self.know.announce],
                               stamp_ns=self._stamp(now))
                self.rt_query = _Query(request=self._request(), tick=self.rt_n, p=self.rt_p,
                                       radius=self.rt_query_radius, inner=0.0, tiles=tiles,
                                       keys=keys,
                                       payload=self.codec.encode(q, key=self.keys.discovery()))
                self._ask(self.rt_query, now)
                if self.rt_query.began is not None:
                    return  # the command goes out when the answers are in
                self.rt_query = None  # no steady link: go on with what is known
        data = self._command(self.rt_n, self.rt_p, result, self.rt_known, True, now)
        self._put(self.keys.cmd(self.id), data)
        if result.ok:
            self.know.announce = np.asarray(result.support, float)
        if self.rt_n % self.cfg.stats_every == 0:
            self._send_stats(self.rt_n, now)
        self.rt_n += 1
        self.rt_busy = False

    def _rt_found(self, q: _Query, now: float) -> None:
        for k, f in q.found.items():
            self.rt_seen[k] = (np.asarray(f.position, float), as_samples(f.listen), now)
            self.rt_known[k] = np.asarray(f.position, float)
        self.rt_query = None
        self._rt_compute()


_NO_SCAN = object()
