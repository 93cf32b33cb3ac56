"""agentd: one agent as its own process on the zenoh bus.

The agent knows its map (the scenario's environment), its own position (from worldsim's
``state/<I>``), and the positions that other agents send to its inbox
``pos/<I>/*``. From these alone it computes its VLVC centroid and sends its velocity
command to worldsim. Whom it tells and whom it waits for follows
:mod:`agentd.knowledge`; when its knowledge does not certify its cell it discovers the
missing agents with zenoh queries on the spatial tiles that meet the certificate disc.

Threads: zenoh callbacks only enqueue (and answer discovery queries from a locked
snapshot, so that two agents querying each other at once cannot deadlock); all decisions
happen in the main loop.

If worldsim disappears (its liveliness token goes), the agent stops sending and waits up
to ``--world-timeout`` seconds for it to come back, then exits with status 3.

When the router goes (killed, or this agent's link cut for longer than the zenoh lease),
zenoh deletes every remote liveliness token locally; with no router listed by the session
these DELETEs are the link's, not departures, and are ignored. The agent holds still (no
router: nothing to send, no tick timeout) for up to ``--router-timeout`` seconds while
zenoh reconnects. Back on a *restarted* router (new router id), nobody was dropped:
worldsim resends the open tick's states and every agent resends that tick's position
messages and command (receivers keep the first copy). Back on the *same* router, this
agent alone was cut off and worldsim dropped it when its lease expired: it forgets the
run and rejoins as a newcomer with its id, like a restarted process.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import signal
import sys
import threading
import time
from collections import defaultdict

import numpy as np
import shapely
import zenoh

from viscover.control.law import control
from viscover.control.options import OptionError, density_from_spec
from viscover.agentd.knowledge import Knowledge
from viscover.bus import client_config
from viscover.bus.config import add_zenoh_arguments, connect_endpoints
from viscover.bus.link import Departures, RouterWatch
from viscover.bus.publishers import PublisherCache
from viscover.geometry import OutsideFreeSpaceError, sector_support
from viscover.protocol import messages as m
from viscover.protocol.keys import RunKeys
from viscover.control.problem import Problem, ScenarioError, load_scenario

__all__ = ["AgentDaemon", "main", "TileGrid"]

log = logging.getLogger("agentd")

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_WORLD_GONE = 3
#: After an outage, seconds the router link must be up before a discovery query or a
#: liveliness reconciliation: clients retry every 0.2-1 s, so by then the others are back.
STEADY_LINK = 2.0


class TileGrid:
    """Square tiles over the environment's bounding box, for spatially scoped queries."""

    def __init__(self, bounds, size: float):
        self.minx, self.miny = bounds[0], bounds[1]
        self.size = float(size)
        # tiles outside the environment's bounding box hold nobody: never query them
        self.nx = max(1, int(math.ceil((bounds[2] - bounds[0]) / self.size)))
        self.ny = max(1, int(math.ceil((bounds[3] - bounds[1]) / self.size)))

    def index(self, p) -> tuple[int, int]:
        return (int(math.floor((p[0] - self.minx) / self.size)),
                int(math.floor((p[1] - self.miny) / self.size)))

    def farthest(self, tile: tuple[int, int], p) -> float:
        """Distance from p to the farthest corner of a tile."""
        lx = self.minx + tile[0] * self.size
        ly = self.miny + tile[1] * self.size
        dx = max(abs(lx - p[0]), abs(lx + self.size - p[0]))
        dy = max(abs(ly - p[1]), abs(ly + self.size - p[1]))
        return math.hypot(dx, dy)

    def meeting_disc(self, p, radius: float) -> list[tuple[int, int]]:
        """Tiles whose square meets the closed disc (p, radius)."""
        x0, y0 = self.index((p[0] - radius, p[1] - radius))
        x1, y1 = self.index((p[0] + radius, p[1] + radius))
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.nx - 1), min(y1, self.ny - 1)
        out = []
        for ix in range(x0, x1 + 1):
            for iy in range(y0, y1 + 1):
                lx = self.minx + ix * self.size
                ly = self.miny + iy * self.size
                dx = max(lx - p[0], 0.0, p[0] - (lx + self.size))
                dy = max(ly - p[1], 0.0, p[1] - (ly + self.size))
                if dx * dx + dy * dy <= radius * radius:
                    out.append((ix, iy))
        return out


def tile_size_for(problem: Problem) -> float:
    """About one agent spacing: a query then reaches few agents beyond its disc.

    Every agent derives the same value from the shared scenario (bounding box and
    agent count), so all agents agree on the grid."""
    minx, miny, maxx, maxy = problem.env.region.bounds
    n = max(1, len(problem.scenario.agents))
    spacing = math.sqrt(max((maxx - minx) * (maxy - miny), 1e-12) / n)
    scale = problem.env.scale
    return min(max(spacing, scale / 64.0), scale / 2.0)


class Counters:
    def __init__(self):
        self.per_peer = defaultdict(lambda: [0, 0, 0, 0])  # sent msgs, bytes, recv msgs, bytes
        self.sent_msgs = self.sent_bytes = self.recv_msgs = self.recv_bytes = 0
        self.queries = self.query_replies = self.dropped = 0
        self.lock = threading.Lock()

    def _count(self, slot: int, peer, nbytes) -> None:
        """slot 0: sent, slot 2: received (per-peer columns are [msgs, bytes] pairs)."""
        with self.lock:
            if slot == 0:
                self.sent_msgs += 1
                self.sent_bytes += nbytes
            else:
                self.recv_msgs += 1
                self.recv_bytes += nbytes
            if peer is not None:
                c = self.per_peer[peer]
                c[slot] += 1
                c[slot + 1] += nbytes

    def sent(self, peer, nbytes):
        self._count(0, peer, nbytes)

    def received(self, peer, nbytes):
        self._count(2, peer, nbytes)

    def drop(self):
        with self.lock:
            self.dropped += 1

    def snapshot(self, sender: int, tick: int) -> m.Stats:
        with self.lock:
            return m.Stats(
                sender=sender, tick=tick, stamp_ns=time.time_ns(), sent_msgs=self.sent_msgs,
                sent_bytes=self.sent_bytes, recv_msgs=self.recv_msgs, recv_bytes=self.recv_bytes,
                queries=self.queries, query_replies=self.query_replies, dropped=self.dropped,
                per_peer={str(k): m.PeerCount(sent_msgs=v[0], sent_bytes=v[1], recv_msgs=v[2],
                                              recv_bytes=v[3]) for k, v in self.per_peer.items()})


class AgentDaemon:
    """The agent's main loop over an open zenoh session."""

    def __init__(self, session: zenoh.Session, keys: RunKeys, problem: Problem, agent_id: int,
                 *, comm: str = "neighbors", mode: str = "lockstep", hz: float = 20.0,
                 tick_timeout: float = 30.0, world_timeout: float = 10.0,
                 query_timeout: float = 5.0, controller: str = "vlvc", delay_ms: float = 0.0,
                 map_mode: str = "known", router_timeout: float = 300.0):
        if comm not in ("neighbors", "broadcast"):
            raise ValueError(f"comm must be 'neighbors' or 'broadcast', got {comm!r}")
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {mode!r}")
        self.s = session
        self.controller = controller
        self.delay_ms = delay_ms
        if map_mode not in ("known", "sensed"):
            raise ValueError(f"map must be 'known' or 'sensed', got {map_mode!r}")
        if map_mode == "sensed" and not problem.density.is_uniform:
            raise ValueError("--map sensed needs a uniform density: an agent without a map "
                             "cannot integrate phi over regions it has not seen")
        self.map_mode = map_mode
        self.local_env = None
        self.keys = keys
        self.pb = problem
        self.id = int(agent_id)
        self.comm = comm
        self.mode = mode
        self.hz = hz
        self.tick_timeout = tick_timeout
        self.world_timeout = world_timeout
        self.query_timeout = query_timeout
        scn = problem.scenario
        self.r = scn.sensing_range
        self.know = Knowledge(sensing_range=self.r)
        self.tiles = TileGrid(problem.env.region.bounds, tile_size_for(problem))
        self.events: queue.Queue = queue.Queue()
        self.counters = Counters()
        self.lock = threading.Lock()
        self.snap: dict[int, tuple[np.ndarray, float]] = {}
        self.pending: list[tuple[zenoh.Query, m.Discover]] = []
        self.offline = False  # no router, or back from a partition (guarded by self.lock)
        self.latest_tick = -1
        self.inbox: dict[int, dict[int, m.Position]] = defaultdict(dict)
        self.alive: set[int] = set()
        self.dead: set[int] = set()  # seen leaving (liveliness DELETE) and not back
        self.world_alive = False
        self.world_gone_since: float | None = None
        # the router link (agentd.daemon docstring: "When the router goes")
        self.router_zid: str | None = None
        self.offline_since: float | None = None
        self.router_timeout = router_timeout
        self._rejoin_wanted = False
        self._rejoined_at = -math.inf
        self._last_sent: tuple[int, bytes, list[int]] | None = None   # tick, position, to whom
        self._last_cmd: tuple[int, bytes] | None = None
        self._stashed_state: m.State | None = None
        self._reconcile_at: float | None = None
        self.departures: Departures | None = None  # made in run(), with the RouterWatch
        self.stop = threading.Event()
        self.done = False
        self._publishers = PublisherCache(session, wait_for=("/pos/", "/cmd/"))
        self._queryables: dict[tuple[int, int], zenoh.Queryable] = {}
        self.closed_tick = -1
        self._epoch = 0
        self._placed_tick: int | None = None
        self.density = problem.density

    # -- zenoh plumbing -------------------------------------------------------------
    def _send(self, key: str, msg, peer: int | None = None) -> None:
        data = msg if isinstance(msg, bytes) else m.encode(msg)
        self._publishers.get(key).put(data)
        self.counters.sent(peer, len(data))

    def _on_sample(self, kind: str):
        def cb(sample: zenoh.Sample):
            self.events.put((kind, str(sample.key_expr), sample.payload.to_bytes()))
        return cb

    def _on_alive(self, sample: zenoh.Sample):
        # a DELETE is judged later, against the router link (bus.link.Departures)
        self.events.put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT,
                         time.monotonic()))

    def _on_world_alive(self, sample: zenoh.Sample):
        self.events.put(("world_alive", str(sample.key_expr),
                         sample.kind == zenoh.SampleKind.PUT, time.monotonic()))

    def _on_router(self, zid: str | None) -> None:
        """From the RouterWatch thread: queries can come before the main loop hears of it."""
        with self.lock:
            # gone, or back on the same router (we were cut off and will rejoin): hold queries
            self.offline = zid is None or zid == self.router_zid
        self.events.put(("router", None, zid))

    def _update_queryables(self, *points) -> None:
        """Queryables on exactly the tiles holding the given points. At the end of a tick
        the agent declares the tile of its next position (known exactly: worldsim
        integrates p + dt u) before sending its command, so it is reachable there when the
        next tick starts; the old tile is dropped at the start of that tick."""
        want = {self.tiles.index(p) for p in points}
        for t in list(self._queryables):
            if t not in want:
                self._queryables.pop(t).undeclare()
        for t in want - set(self._queryables):
            self._queryables[t] = self.s.declare_queryable(
                self.keys.tile(t[0], t[1], self.id), self._on_query, complete=False)

    def _on_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            msg = m.decode(payload, m.Discover)
        except m.DecodeError:
            self.counters.drop()
            return
        if msg.sender == self.id:
            return
        with self.lock:
            if self.mode == "realtime":
                # no common tick: answer with the newest position we have
                if self.latest_tick >= 0:
                    self._answer(query, msg, self.snap[self.latest_tick])
                else:
                    query.drop()
                return
            snap = self.snap.get(msg.tick)
            unplaced = "/tile/u/u/" in str(query.key_expr)
            if snap is None:
                if self.offline and msg.tick > self.latest_tick and len(self.pending) < 256:
                    # back from a partition, before the main loop noticed: we rejoin at
                    # that tick; answer when its state comes
                    self.pending.append((query, msg))
                elif self.latest_tick >= 0 and msg.tick == self.latest_tick + 1 or \
                        self.latest_tick < 0 and (msg.tick == 0 or unplaced):
                    # the querier is one tick ahead: we get that tick's state as soon as
                    # worldsim closes ours; answer then
                    self.pending.append((query, msg))
                else:
                    # we are not in that tick (a newcomer before its first state, say):
                    # finalize at once so the querier does not wait for us
                    query.drop()
                return
            self._answer(query, msg, snap)

    def _answer(self, query: zenoh.Query, msg: m.Discover, snap) -> None:
        """Reply to a discovery query (caller holds self.lock)."""
        p, ann = snap
        d = math.hypot(p[0] - msg.position[0], p[1] - msg.position[1])
        if msg.inner < d <= msg.radius or (msg.inner == 0 and d == 0):
            found = m.Found(sender=self.id, tick=msg.tick, position=(float(p[0]), float(p[1])),
                            listen=[float(a) for a in ann], stamp_ns=time.time_ns())
            data = m.encode(found)
            # reply on the tile that was asked (the query's key), under our own id
            key = str(query.key_expr).rsplit("/", 1)[0] + f"/{self.id}"
            # enqueue before replying: the querier's next tick causally follows the reply
            self.events.put(("learned", msg, ann))
            try:
                query.reply(key, data)
                self.counters.sent(None, len(data))  # per-peer counts are position messages
                with self.counters.lock:
                    self.counters.query_replies += 1
            except zenoh.ZError as exc:
                log.warning("could not answer a discovery query: %s", exc)
        query.drop()

    # -- message handling -----------------------------------------------------------
    def _handle(self, ev) -> None:
        kind = ev[0]
        if kind == "pos":
            _, key, data = ev
            sender = self.keys.last_int(key)
            try:
                msg = m.decode(data, m.Position)
            except m.DecodeError:
                self.counters.drop()
                return
            if sender is None or msg.sender != sender or sender == self.id:
                self.counters.drop()  # spoofed or misaddressed
                return
            if self.latest_tick >= 0 and not (self.latest_tick - 2 <= msg.tick <= self.latest_tick + 2):
                if self.mode == "lockstep":
                    self.counters.drop()
                    return
            if not self._plausible(msg.position):
                self.counters.drop()  # outside the environment: nobody can be there
                return
            if self.mode == "lockstep" and sender in self.inbox.get(msg.tick, {}):
                self.counters.drop()  # a second position for the same tick: keep the first
                return
            self.counters.received(sender, len(data))
            if self.mode == "lockstep":
                self.inbox[msg.tick][sender] = msg
            else:
                self._rt_peer(msg)
        elif kind == "learned":
            _, msg, ann = ev
            if msg.tick in (self.closed_tick, self.know.tick):
                self.know.record(msg.sender, msg.position, _full(msg.listen), ann, tick=msg.tick)
            if self.mode == "realtime":
                self._rt_seen[msg.sender] = (np.asarray(msg.position, float),
                                             _full(msg.listen), time.monotonic())
        elif kind == "alive":
            _, key, up, at = ev
            k = self.keys.last_int(key)
            if k is None or k == self.id:
                return
            if up:
                self.departures.returned(k)
                self.alive.add(k)
                self.dead.discard(k)
            else:
                self.departures.deleted(k, at)  # a departure once the link is seen up
        elif kind == "world_alive":
            if ev[2]:
                self.departures.returned("world")
                self.world_alive = True
                self.world_gone_since = None
            else:
                self.departures.deleted("world", ev[3])
        elif kind == "router":
            zid = ev[2]
            if zid is None:
                log.warning("router unreachable: holding still until it is back")
                self.offline_since = time.monotonic()
                self.world_gone_since = None  # worldsim's silence is the link's, not its death
            else:
                if self.offline_since is not None and zid == self.router_zid:
                    # the same router, still running: it expired our session, so worldsim
                    # dropped us; come back as a newcomer (like a restart with this id)
                    log.warning("link back after %.1fs: rejoining", time.monotonic() - self.offline_since)
                    if self._rejoined_at < self.offline_since:  # not done already
                        self._rejoin_wanted = True
                elif self.offline_since is not None:
                    log.warning("router back (restarted) after %.1fs: resuming",
                                time.monotonic() - self.offline_since)
                if self.offline_since is not None:
                    # whoever died meanwhile sends no DELETE now: ask who is there
                    self._reconcile_at = time.monotonic() + 3.0
                self.router_zid = zid
                self.offline_since = None
                self.world_alive = True  # the token returns shortly; do not time out meanwhile
        elif kind == "world":
            try:
                msg = m.decode(ev[2], m.World)
            except m.DecodeError:
                self.counters.drop()
                return
            if msg.status == "done":
                self.done = True
            elif msg.status == "running":
                # worldsim's view of who is up: makes broadcast mode agree from tick 0
                self.alive |= set(msg.live) - {self.id}
        elif kind == "density":
            try:
                msg = m.decode(ev[2], m.DensityUpdate)
                self.density = density_from_spec(msg.density)
            except (m.DecodeError, OptionError):
                self.counters.drop()
        elif kind == "state":
            pass  # handled by the loops

    def _settle_departures(self) -> None:
        """Act on DELETEs that were departures (not the router link), and after an outage
        on whoever did not come back."""
        gone = self.departures.confirmed()
        if self._reconcile_at is not None and time.monotonic() >= self._reconcile_at:
            there = self.departures.watch.tokens(
                (self.keys.alive_agents(), self.keys.alive_world()), min_up=STEADY_LINK)
            if there is None:  # the link broke again: ask once it has been steady
                self._reconcile_at = time.monotonic() + 0.5
            else:
                self._reconcile_at = None
                if self.keys.alive_world() not in there:
                    gone.append("world")
                ids = {self.keys.last_int(k) for k in there}
                gone += [k for k in sorted(self.alive) if k not in ids]
        for k in gone:
            if k == "world":
                self.world_alive = False
                self.world_gone_since = time.monotonic()
            else:
                self.alive.discard(k)
                self.dead.add(k)
                self.know.forget(k)

    def _plausible(self, position) -> bool:
        """A position anybody could hold: inside Q for this paper's controller (which
        keeps everyone in Q_delta), inside Q's bounding box for the baselines."""
        x, y = position
        minx, miny, maxx, maxy = self.pb.env.region.bounds
        if not (minx <= x <= maxx and miny <= y <= maxy):
            return False
        if self.controller == "vlvc" and self.map_mode == "known":
            return bool(shapely.intersects_xy(self.pb.env.region, x, y))
        return True

    def _state(self, data) -> m.State | None:
        try:
            msg = m.decode(data, m.State)
        except m.DecodeError:
            self.counters.drop()
            return None
        if msg.agent != self.id or not self._plausible(msg.position):
            self.counters.drop()
            return None
        if self.mode == "lockstep" and msg.tick <= self.closed_tick:
            if msg.tick == self.closed_tick and self._resend(msg.tick):
                return None  # worldsim resends a tick after the router came back
            self.counters.drop()  # a replayed or spoofed old tick
            return None
        return msg

    def _resend(self, tick: int) -> bool:
        """Send this tick's position messages (and command) again: after a router restart
        some were lost in between; receivers keep the first copy of each."""
        done = False
        log.info("resending tick %d (last sent %s, last command %s)", tick,
                 self._last_sent and (self._last_sent[0], self._last_sent[2]),
                 self._last_cmd and self._last_cmd[0])
        if self._last_sent is not None and self._last_sent[0] == tick:
            _, data, contacts = self._last_sent
            for k in contacts:
                self._send(self.keys.pos(k, self.id), data, peer=k)
            done = True
        if self._last_cmd is not None and self._last_cmd[0] == tick:
            self._send(self.keys.cmd(self.id), self._last_cmd[1])
            done = True
        return done

    def _pump(self, timeout: float):
        """Handle events until a state message arrives; returns it (or None on timeout)."""
        if self._stashed_state is not None:
            st, self._stashed_state = self._stashed_state, None
            return st
        deadline = time.monotonic() + timeout
        while not self.stop.is_set() and not self.done and not self._rejoin_wanted:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            try:
                ev = self.events.get(timeout=min(remaining, 0.1))
            except queue.Empty:
                self._settle_departures()
                if self._world_gone_too_long() or self._router_gone_too_long():
                    return None
                continue
            self._settle_departures()
            if ev[0] == "state":
                st = self._state(ev[2])
                if st is not None:
                    return st
                continue
            self._handle(ev)
        return None

    def _world_gone_too_long(self) -> bool:
        return (self.world_gone_since is not None
                and time.monotonic() - self.world_gone_since > self.world_timeout)

    def _router_gone_too_long(self) -> bool:
        return (self.offline_since is not None
                and time.monotonic() - self.offline_since > self.router_timeout)

    def _rejoin(self) -> None:
        """Forget the run's past and start over as a newcomer with this id (worldsim
        dropped us while we were cut off; it adds us back with a new join epoch)."""
        log.info("rejoining as a newcomer (last closed tick %d)", self.closed_tick)
        self._rejoin_wanted = False
        self._rejoined_at = time.monotonic()
        with self.lock:
            self.latest_tick = -1
            self.snap.clear()
            # queries held while offline are for ticks to come: answered in _open_tick
        self.closed_tick = -1
        self.inbox.clear()
        self.know = Knowledge(sensing_range=self.r)
        self._epoch = -1
        self._placed_tick = None
        self._last_sent = self._last_cmd = None
        if self._unplaced is None:
            self._unplaced = self.s.declare_queryable(self.keys.tile_unplaced(self.id),
                                                      self._on_query, complete=False)

    # -- discovery ------------------------------------------------------------------
    def _discover(self, tick: int, p, radius: float, inner: float = 0.0) -> dict[int, m.Found]:
        """Ask the tiles meeting the annulus inner < d <= radius who is there."""
        tiles = [t for t in self.tiles.meeting_disc(p, radius)
                 if self.tiles.farthest(t, p) > inner]
        keys = [self.keys.tile_query(ix, iy) for ix, iy in tiles]
        if getattr(self, "_ask_unplaced", False):
            keys.append(self.keys.tile_unplaced_query())  # newcomers of this tick
        q = m.Discover(sender=self.id, tick=tick, position=(float(p[0]), float(p[1])),
                       radius=radius, inner=inner, listen=[float(a) for a in self.know.announce],
                       stamp_ns=time.time_ns())
        data = m.encode(q)
        watch = self.departures.watch if self.departures else None
        while True:
            # right after an outage others may still be reconnecting (their queryables
            # are not back yet): a query then would miss them, so wait until the link
            # has been steady for a while (the swarm holds still meanwhile)
            if watch is not None and not self._await_steady_router(watch):
                break  # given up: the loops notice the router timeout and exit
            began = time.monotonic()
            found = self._ask(keys, data, tick, p, radius, inner)
            if watch is None or watch.steady(began) or self.stop.is_set():
                break
            # the router went during the query: some replies may be lost; ask again
            log.warning("tick %d: router lost during discovery; asking again when back", tick)
        ids = sorted(found)
        rec = m.DiscoveryRecord(sender=self.id, tick=tick, radius=radius, tiles=tiles, found=ids,
                                positions=[found[k].position for k in ids], stamp_ns=time.time_ns())
        self._send(self.keys.disc(self.id), rec)
        return found

    def _await_steady_router(self, watch: RouterWatch) -> bool:
        """Wait until the router link has been up for ``STEADY_LINK`` seconds; False if
        it has been gone for longer than ``router_timeout`` (or we are stopping)."""
        entered = time.monotonic()
        while watch.up_for() < STEADY_LINK:
            if self.stop.is_set() or \
                    time.monotonic() - max(watch.last_up_at, entered) > self.router_timeout:
                return False
            time.sleep(0.05)
        return True

    def _ask(self, keys, data, tick, p, radius, inner) -> dict[int, m.Found]:
        handlers = []
        for key in keys:
            handlers.append(self.s.get(key, payload=data,
                                       target=zenoh.QueryTarget.ALL,
                                       consolidation=zenoh.ConsolidationMode.NONE,
                                       timeout=self.query_timeout))
            self.counters.sent(None, len(data))
        with self.counters.lock:
            self.counters.queries += len(keys)
        found: dict[int, m.Found] = {}
        for h in handlers:
            for reply in h:
                if reply.ok is None:
                    continue
                raw = reply.ok.payload.to_bytes()
                try:
                    f = m.decode(raw, m.Found)
                except m.DecodeError:
                    self.counters.drop()
                    continue
                key_sender = self.keys.last_int(str(reply.ok.key_expr))
                d = math.hypot(f.position[0] - p[0], f.position[1] - p[1])
                if f.sender == self.id or key_sender != f.sender or f.tick != tick or d > radius \
                        or d <= inner:
                    self.counters.drop()
                    continue
                self.counters.received(None, len(raw))
                found[f.sender] = f
        return found

    # -- lockstep -------------------------------------------------------------------
    def _open_tick(self, st: m.State) -> None:
        p = np.asarray(st.position, dtype=float)
        with self.lock:
            self.latest_tick = st.tick
            if self.offline_since is None:
                self.offline = False
            self.snap[st.tick] = (p, self.know.announce.copy())
            for old in [t for t in self.snap if t < st.tick - 2]:
                del self.snap[old]
            keep = []
            for query, msg in self.pending:
                if msg.tick == st.tick:
                    self._answer(query, msg, self.snap[st.tick])
                elif msg.tick > st.tick:
                    keep.append((query, msg))
                else:
                    query.drop()
            self.pending = keep
        self._update_queryables(p)
        # keep the unplaced queryable through the first tick: neighbours may still ask it
        # for that tick while the new tile queryable is on its way to the router
        if getattr(self, "_unplaced", None) is not None:
            if self._placed_tick is None:
                self._placed_tick = st.tick
            elif st.tick > self._placed_tick:
                self._unplaced.undeclare()
                self._unplaced = None

    def _lockstep_tick(self, st: m.State) -> None:
        t = st.tick
        p = np.asarray(st.position, dtype=float)
        if self.comm == "broadcast":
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
            except ValueError:
                self.counters.drop()
        if self.map_mode == "sensed":
            self._sense(st)
        self._ask_unplaced = False
        if st.epoch != self._epoch:
            # an agent (re)joined somewhere: it may sit inside our completeness radius
            self._epoch = st.epoch
            self.know.reset()
            self._ask_unplaced = True
        self._open_tick(st)
        ann = self.know.announce.copy()
        msg = m.Position(sender=self.id, tick=t, position=(float(p[0]), float(p[1])),
                         listen=[float(a) for a in ann], stamp_ns=time.time_ns())
        data = m.encode(msg)  # the same bytes go to every contact
        for k in contacts:
            self._send(self.keys.pos(k, self.id), data, peer=k)
        self._last_sent = (t, data, list(contacts))
        # wait for every contact's position of this tick (or its death)
        deadline = time.monotonic() + self.tick_timeout
        while not self.stop.is_set():
            box = self.inbox.get(t, {})
            missing = [k for k in contacts if k not in box and k not in self.dead]
            if not missing:
                break
            if self.offline_since is not None:
                deadline = time.monotonic() + self.tick_timeout  # no router: hold, no timeout
            elif time.monotonic() > deadline:
                log.warning("tick %d: no position from %s after %.0fs; going on without",
                            t, missing, self.tick_timeout)
                break
            self._settle_departures()
            if self._router_gone_too_long() or self._world_gone_too_long():
                return  # the main loop exits; never act on a partial view
            try:
                ev = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            if ev[0] == "state":
                nxt = self._state(ev[2])
                if nxt is not None and nxt.tick == t:
                    self._resend(t)  # worldsim resends a tick after the router came back
                elif nxt is not None and nxt.tick > t:
                    # the run went on without us (we were cut off and dropped): rejoin it
                    log.warning("tick %d abandoned: worldsim is at tick %d", t, nxt.tick)
                    self._stashed_state = nxt
                    self._rejoin_wanted = True
                    return
                continue
            self._handle(ev)
            if self._rejoin_wanted:
                return  # the run went on without us; its next state comes to the newcomer
        if self.stop.is_set():
            return  # stopping mid-tick: never act on a partial view
        box = self.inbox.pop(t, {})
        for old in [k for k in self.inbox if k < t]:
            del self.inbox[old]
        known: dict[int, np.ndarray] = {}
        for k, pm in box.items():
            # a position from a non-contact is still that agent's true position now
            known[k] = np.asarray(pm.position, float)
            self.know.record(k, pm.position, _full(pm.listen), ann)
        self.know.settle()  # contacts not heard from (timed out) are unknown now
        if self.delay_ms > 0:  # fault injection: a slow agent (see --delay-ms)
            time.sleep(self.delay_ms / 1000.0)
        cmd = self._control(p, known)
        certified = True
        support = sector_support(cmd.cell) if cmd is not None else np.zeros(8)
        if self.comm == "neighbors" and cmd is not None:
            certified = self.know.certified(support)
            if not certified:
                # expanding search: start at the radius we can already vouch for (or two
                # tiles) and widen only while the cell, shrunk by who was found, needs it
                full = self.know.query_radius(support, st.max_step)
                inner = 0.0
                radius = min(full, max(2.0 * self.tiles.size, float(self.know.completeness.min())))
                if known:
                    # with partners the cell is near its true size: one query with the
                    # slack of query_radius keeps the certificate for many ticks
                    radius = full
                while True:
                    found = self._discover(t, p, radius, inner)
                    self.dead -= set(found)  # it answered for this tick: it is alive
                    for k, f in found.items():
                        known[k] = np.asarray(f.position, float)
                        self.know.record(k, f.position, _full(f.listen), self.know.announce)
                    self.know.after_query(radius)
                    cmd = self._control(p, known)
                    if cmd is None:
                        certified = False
                        break
                    support = sector_support(cmd.cell)
                    certified = self.know.certified(support)
                    if certified or radius >= full:
                        break
                    inner, radius = radius, min(full, max(2.0 * radius,
                                                          self.know.query_radius(support, st.max_step)))
        if cmd is not None:
            nxt = p + self.pb.scenario.dt * np.asarray(cmd.velocity)
            self._update_queryables(p, nxt)
        self._publish_command(t, p, cmd, known, certified)
        step = float(np.hypot(*cmd.velocity)) * self.pb.scenario.dt if cmd is not None else 0.0
        # the announcement's slack must cover the motion of others too: an unknown agent
        # comes closer by up to 2 max_step per tick
        self.know.end_tick(support, max(step, st.max_step))
        self.closed_tick = t
        if t % 10 == 0:  # cumulative counters; the last ones are sent on exit too
            self._send(self.keys.stats(self.id), self.counters.snapshot(self.id, t))

    def _sense(self, st: m.State) -> None:
        """Build this tick's own Q_delta from the scan alone (geometry.sensing)."""
        from viscover.geometry.sensing import local_environment

        if st.scan is None:
            log.error("sensed mode but worldsim sent no scan (start worldsim with --sensor)")
            self.local_env = None
            return
        env = self.pb.env
        q = self.pb.scenario.arc_segments
        offset = env.delta / math.cos(math.pi / (4 * q))  # exact for segment buffers
        self.local_env = local_environment(st.position, np.asarray(st.scan.vertices),
                                           np.asarray(st.scan.obstacle), delta=env.delta,
                                           offset=offset, arc_segments=q,
                                           sensor_range=st.scan.max_range)

    def _control(self, p, known: dict[int, np.ndarray]):
        ids = sorted(known)
        nb = np.array([known[k] for k in ids]).reshape(-1, 2)
        scn = self.pb.scenario
        env = self.local_env if self.map_mode == "sensed" else self.pb.env
        if env is None:
            return None
        try:
            cmd = control(env, p, nb, density=self.density, gain=scn.gain, dt=scn.dt,
                          sensing_range=scn.sensing_range, controller=self.controller)
        except OutsideFreeSpaceError as exc:
            log.error("own position outside Q_delta (%s); holding still", exc)
            return None
        return cmd

    def _publish_command(self, t, p, cmd, known, certified) -> None:
        if cmd is None:
            out = m.Command(sender=self.id, tick=t, velocity=(0.0, 0.0),
                            centroid=(float(p[0]), float(p[1])), position=(float(p[0]), float(p[1])),
                            mass=0.0, rho=0.0, certified=False, known=sorted(known),
                            stamp_ns=time.time_ns())
        else:
            ids = sorted(known)
            out = m.Command(sender=self.id, tick=t,
                            velocity=(float(cmd.velocity[0]), float(cmd.velocity[1])),
                            centroid=(float(cmd.centroid[0]), float(cmd.centroid[1])),
                            position=(float(p[0]), float(p[1])), mass=cmd.cell.mass,
                            rho=cmd.cell.rho, certified=bool(certified), known=ids,
                            neighbors=[ids[j] for j in cmd.cell.neighbor_index],
                            cell=_outline(cmd.cell), stamp_ns=time.time_ns())
        data = m.encode(out)
        self._last_cmd = (t, data)
        self._send(self.keys.cmd(self.id), data)

    def _run_lockstep(self) -> int:
        while not self.stop.is_set() and not self.done:
            if self._rejoin_wanted:
                self._rejoin()
            st = self._pump(timeout=3600.0)
            if st is None:
                if self._world_gone_too_long():
                    log.error("worldsim gone for %.0fs; exiting", self.world_timeout)
                    return EXIT_WORLD_GONE
                if self._router_gone_too_long():
                    log.error("router unreachable for %.0fs; exiting", self.router_timeout)
                    return EXIT_WORLD_GONE
                continue
            if not self.world_alive and self.world_gone_since is not None:
                continue  # a stale state from a dead world
            if self.closed_tick >= 0 and st.tick > self.closed_tick + 1:
                # ticks went by without us: we were cut off and dropped; rejoin with it
                log.warning("worldsim skipped from tick %d to %d: rejoining", self.closed_tick,
                            st.tick)
                self._stashed_state = st
                self._rejoin()
                continue
            self._lockstep_tick(st)
        return EXIT_OK

    # -- realtime -------------------------------------------------------------------
    def _rt_peer(self, msg: m.Position) -> None:
        self._rt_seen[msg.sender] = (np.asarray(msg.position, float), _full(msg.listen),
                                     time.monotonic())

    def _run_realtime(self) -> int:
        """Own control loop at ``hz``: latest own position, latest neighbour positions."""
        self._rt_seen: dict[int, tuple[np.ndarray, float, float]] = {}
        period = 1.0 / self.hz
        last_query = -math.inf
        query_radius = 0.0
        p = None
        max_step = 0.0
        n = 0
        next_t = time.monotonic()
        stale = max(1.0, 5 * period)
        while not self.stop.is_set() and not self.done:
            # drain events; keep the newest own state
            try:
                while True:
                    ev = self.events.get_nowait()
                    if ev[0] == "state":
                        st = self._state(ev[2])
                        if st is not None:
                            p = np.asarray(st.position, float)
                            max_step = st.max_step
                            if st.density is not None:
                                try:
                                    self.density = density_from_spec(st.density)
                                except ValueError:
                                    self.counters.drop()
                            if self.map_mode == "sensed":
                                self._sense(st)
                            self._open_tick(st)
                    else:
                        self._handle(ev)
            except queue.Empty:
                pass
            self._settle_departures()
            if self._world_gone_too_long():
                return EXIT_WORLD_GONE
            if self._router_gone_too_long():
                log.error("router unreachable for %.0fs; exiting", self.router_timeout)
                return EXIT_WORLD_GONE
            now = time.monotonic()
            if p is not None and self.world_alive:
                fresh = {k: v for k, v in self._rt_seen.items()
                         if now - v[2] < stale and k in self.alive}
                ann = self.know.announce
                msg = m.Position(sender=self.id, tick=n, position=(float(p[0]), float(p[1])),
                                 listen=[float(a) for a in ann], stamp_ns=time.time_ns())
                targets = sorted(self.alive - {self.id}) if self.comm == "broadcast" else sorted(
                    k for k, (q, a, _) in fresh.items()
                    if np.hypot(*(q - p)) <= min(self.know.pair_radius(p, q, ann, a) + 4 * max_step,
                                                 2 * self.r if self.r else math.inf))
                data = m.encode(msg)
                for k in targets:
                    self._send(self.keys.pos(k, self.id), data, peer=k)
                known = {k: v[0] for k, v in fresh.items()}
                if self.delay_ms > 0:
                    time.sleep(self.delay_ms / 1000.0)
                cmd = self._control(p, known)
                if cmd is not None and self.comm == "neighbors":
                    drift = 4 * max_step * (now - last_query) * self.hz
                    support = sector_support(cmd.cell)
                    if 2 * support.max() > query_radius - drift or now - last_query > 2.0:
                        query_radius = self.know.query_radius(support, max_step)
                        for k, f in self._discover(n, p, query_radius).items():
                            self._rt_seen[k] = (np.asarray(f.position, float), _full(f.listen), now)
                            known[k] = np.asarray(f.position, float)
                        last_query = now
                        cmd = self._control(p, known)
                self._publish_command(n, p, cmd, known, True)
                if cmd is not None:
                    self.know.announce = np.minimum(2 * sector_support(cmd.cell) * 1.15 + 4 * max_step,
                                                    2 * self.r if self.r else math.inf)
                if n % 10 == 0:
                    self._send(self.keys.stats(self.id), self.counters.snapshot(self.id, n))
                n += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                self.stop.wait(delay)
            else:
                next_t = time.monotonic()
        return EXIT_OK

    # -- lifecycle ------------------------------------------------------------------
    def run(self) -> int:
        k = self.keys
        subs = [
            self.s.declare_subscriber(k.state(self.id), self._on_sample("state")),
            self.s.declare_subscriber(k.pos_inbox(self.id), self._on_sample("pos")),
            self.s.declare_subscriber(k.world(), self._on_sample("world")),
            self.s.declare_subscriber(k.density(), self._on_sample("density")),
        ]
        lv = self.s.liveliness()
        lsubs = [lv.declare_subscriber(k.alive_agents(), self._on_alive, history=True),
                 lv.declare_subscriber(k.alive_world(), self._on_world_alive, history=True)]
        if self.id < len(self.pb.scenario.agents):
            self._update_queryables(np.asarray(self.pb.scenario.agents[self.id], float))
        # Until its first state an agent does not know where it is (a spawned or restarted
        # one); it is reachable on the "unplaced" key, which agents query at the tick the
        # join epoch changes (the tick worldsim first includes the newcomer), and it
        # answers as soon as it has that state. Declared before the liveliness token, so
        # it is in place before anybody can know about this agent.
        self._unplaced = self.s.declare_queryable(k.tile_unplaced(self.id), self._on_query,
                                                  complete=False)
        token = lv.declare_token(k.alive_agent(self.id))
        watch = RouterWatch(self.s, self._on_router, self.stop)
        self.router_zid = watch.initial
        self.departures = Departures(watch)
        watch.start()
        try:
            if self.mode == "lockstep":
                return self._run_lockstep()
            return self._run_realtime()
        finally:
            try:
                self._send(k.stats(self.id), self.counters.snapshot(self.id, max(self.latest_tick, 0)))
            except Exception:  # noqa: BLE001 - best effort on the way out
                pass
            token.undeclare()
            for q in self._queryables.values():
                q.undeclare()
            for s in subs + lsubs:
                s.undeclare()
            with self.lock:
                for query, _ in self.pending:
                    query.drop()
                self.pending = []


def _outline(cell, max_points: int = 400) -> list[tuple[float, float]]:
    """The cell's boundary for viewers: the exact ring, or ring ∩ range disc sampled."""
    if cell.sensing_range is None or not len(cell.arc_theta1):
        ring = cell.ring
    else:
        pts = [cell.seg_a, cell.seg_b]
        r = cell.sensing_range
        for t1, t2 in zip(cell.arc_theta1, cell.arc_theta2):
            th = np.linspace(t1, t2, max(2, int(abs(t2 - t1) / 0.1) + 1))
            pts.append(np.stack([r * np.cos(th), r * np.sin(th)], 1))
        rel = np.concatenate([q for q in pts if len(q)])
        order = np.lexsort((np.hypot(rel[:, 0], rel[:, 1]), np.arctan2(rel[:, 1], rel[:, 0])))
        ring = rel[order] + cell.position
    if len(ring) > max_points:
        ring = ring[:: int(np.ceil(len(ring) / max_points))]
    return [(float(x), float(y)) for x, y in ring]


def _full(listen) -> np.ndarray:
    v = np.asarray(listen, dtype=float)
    return np.full(8, float(v.max())) if v.size != 8 else v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="agentd",
        description="One viscover agent: receives its position from worldsim, exchanges "
                    "positions with the agents that need them, and commands its velocity "
                    "toward the centroid of its visibility-limited Voronoi cell.")
    ap.add_argument("--id", type=int, required=True, help="agent id (index in the scenario)")
    from viscover import __version__

    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument("--scenario", required=True, help="scenario JSON (the known map)")
    ap.add_argument("--run", default="run", help="run id: keys are viscover/<run>/...")
    add_zenoh_arguments(ap)
    ap.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    ap.add_argument("--comm", choices=["neighbors", "broadcast"], default="neighbors",
                    help="neighbors: only those who need it; broadcast: everyone (baseline)")
    ap.add_argument("--hz", type=float, default=20.0, help="realtime control rate")
    ap.add_argument("--controller", choices=["vlvc", "lloyd", "projected"], default="vlvc",
                    help="vlvc: this paper; lloyd, projected: baselines (see viscover.control.law)")
    ap.add_argument("--map", choices=["known", "sensed"], default="known", dest="map_mode",
                    help="known: the scenario's map; sensed: only worldsim's scans (uniform phi)")
    ap.add_argument("--delay-ms", type=float, default=0.0,
                    help="fault injection: sleep this long in every lockstep tick")
    ap.add_argument("--router-timeout", type=float, default=300.0,
                    help="seconds to hold still without a router before exiting (status 3)")
    ap.add_argument("--world-timeout", type=float, default=10.0,
                    help="seconds to wait for a vanished worldsim before exiting (status 3)")
    ap.add_argument("--log-level", default="WARNING",
                    choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level,
                        format=f"%(asctime)s agentd[{args.id}] %(levelname)s %(message)s")
    try:
        pb = load_scenario(args.scenario)
        keys = RunKeys(args.run)
    except (ScenarioError, ValueError) as exc:
        print(f"agentd: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.id < 0:
        print("agentd: error: --id must be >= 0", file=sys.stderr)
        return EXIT_USAGE
    connect = connect_endpoints(args)
    conf = client_config(connect, config_file=args.zenoh_config, role="agent", ident=args.id)
    with zenoh.open(conf) as session:
        try:
            daemon = AgentDaemon(session, keys, pb, args.id, comm=args.comm, mode=args.mode,
                                 hz=args.hz, world_timeout=args.world_timeout,
                                 controller=args.controller, delay_ms=args.delay_ms,
                                 map_mode=args.map_mode, router_timeout=args.router_timeout)
        except ValueError as exc:
            print(f"agentd: error: {exc}", file=sys.stderr)
            return EXIT_USAGE

        def _stop(signum, frame):
            daemon.stop.set()

        signal.signal(signal.SIGTERM, _stop)
        signal.signal(signal.SIGINT, _stop)
        return daemon.run()


if __name__ == "__main__":
    sys.exit(main())
