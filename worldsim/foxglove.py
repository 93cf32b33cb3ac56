"""What a run shows in Foxglove: typed foxglove-sdk messages on stable topics.

The same three topics on every run (the run id is not in them), with the SDK's canonical
schemas (``foxglove.SceneUpdate`` and ``foxglove.PosesInFrame``, protobuf), frame ``map``:

=========================  =====================  ==============================================
topic                      schema                 content
=========================  =====================  ==============================================
``/viscover/environment``  foxglove.SceneUpdate   once: the walls (entity ``environment``) and
                                                  Q_delta (entity ``q_delta``)
``/viscover/scene``        foxglove.SceneUpdate   per tick, one entity ``agent/<i>`` per agent: a
                                                  disc (cylinder) at its position and its id as
                                                  text, its VLVC as the agent reported it
                                                  (``Command.cell``, line loop), its centroid
                                                  (sphere), its trail (line strip) and the links
                                                  along which it sent positions this tick (line
                                                  list, from it to each recipient); metadata
                                                  ``tick``, ``certified``. Agents gone since the
                                                  last tick are deleted.
``/viscover/agents``       foxglove.PosesInFrame  per tick: the agents' positions in id order
=========================  =====================  ==============================================

Layers, each usable alone:

* :class:`SceneState` (sans-I/O): feed it the bus records of a run
  (``viscover/<run>/<kind>/...`` topic, payload bytes, log time) and it returns a
  :class:`Frame` whenever a tick is complete (one tick late: see the class). No
  sockets, threads or clocks.
* :func:`environment_update`, :func:`scene_update`, :func:`agents_poses`,
  :func:`frame_messages`: a frame (or the problem) as typed messages.
* :class:`McapSceneWriter`: the same messages into an ``mcap.writer.Writer`` that somebody
  else owns (worldsim's recorder), with the SDK's schema records (name, ``protobuf``, the
  serialized FileDescriptorSet) and ``protobuf`` channels, as foxglove-sdk's own MCAP
  writer writes them.
* :class:`FoxgloveBridge`: a Foxglove WebSocket server (``foxglove.start_server``) fed with
  bus records from any thread (``on_record``); :func:`serve_recording` plays a recorded run
  through one.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from viscover.protocol import messages as m

__all__ = ["SCENE_TOPIC", "AGENTS_TOPIC", "ENVIRONMENT_TOPIC", "FRAME", "Frame", "SceneState", "Trail",
           "environment_update", "scene_update", "agents_poses", "frame_messages",
           "schemas", "McapSceneWriter", "write_scene_mcap", "FoxgloveBridge", "serve_recording",
           "parse_hostport", "TRAIL"]

log = logging.getLogger("viscover.foxglove")

SCENE_TOPIC = "/viscover/scene"
AGENTS_TOPIC = "/viscover/agents"
ENVIRONMENT_TOPIC = "/viscover/environment"
FRAME = "map"
#: an agent's trail keeps its newest TRAIL positions as they came and the older path at
#: a uniform stride (see :class:`Trail`): at most 2 * TRAIL points, whatever the run's length
TRAIL = 32

_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
            (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]
_DECODE = {"state": m.State, "cmd": m.Command, "pos": m.Position, "tick": m.TickSummary,
           "world": m.World}


@dataclass(frozen=True)
class Frame:
    """What one tick shows. Positions in the scenario's frame (metres), time in ns since
    the epoch (worldsim's stamp on the tick's states, else the log time)."""

    tick: int
    time_ns: int
    positions: dict[int, tuple[float, float]]
    cells: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    centroids: dict[int, tuple[float, float]] = field(default_factory=dict)
    certified: dict[int, bool] = field(default_factory=dict)
    trails: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    links: list[tuple[int, int]] = field(default_factory=list)  # (sender, recipient)
    gone: list[int] = field(default_factory=list)


class Trail:
    """An agent's path for the viewer, in bounded points: its newest ``recent`` positions
    as they came, and the older path sampled at a uniform stride from the start (every
    ``stride``-th position, the first always among them), the stride doubling whenever
    more than ``recent`` samples would be kept. At most ``2 * recent`` points, whatever
    the run's length, and the whole path is drawn. Every tick's scene carries the whole
    trail, so its cost per tick must not grow with the run: with a plain 500-point trail
    the scene of a 16-agent, 1,000-tick run was 138 MB (the bus records beside it 46 MB).
    """

    __slots__ = ("recent", "stride", "_n", "_old", "_new")

    def __init__(self, recent: int):
        if recent < 1:
            raise ValueError(f"trail must be >= 1, got {recent}")
        self.recent = recent
        self.stride = 1
        self._n = 0
        self._old: list[tuple[int, tuple[float, float]]] = []   # (index, point), on stride
        self._new: deque[tuple[int, tuple[float, float]]] = deque(maxlen=recent)

    def append(self, p: tuple[float, float]) -> None:
        i, self._n = self._n, self._n + 1
        if i % self.stride == 0:
            self._old.append((i, p))
        self._new.append((i, p))
        # the samples drawn are those older than the newest `recent`; keep at most that many
        window = self._n - self.recent
        while sum(1 for k, _ in self._old if k < window) > self.recent:
            self.stride *= 2
            self._old = [(k, q) for k, q in self._old if k % self.stride == 0]

    @property
    def points(self) -> list[tuple[float, float]]:
        if not self._new:
            return []
        first_new = self._new[0][0]
        return [q for k, q in self._old if k < first_new] + [q for _, q in self._new]


class SceneState:
    """Turns a run's bus records into :class:`Frame` s, one per tick (sans-I/O).

    A tick's frame is emitted one tick late: when worldsim's summary of the *next* tick
    arrives, or a state two ticks on, or :meth:`flush`. The lag is there because an
    observer does not see the bus in worldsim's order: a command of tick t was measured
    arriving after worldsim's summary of tick t (two subscribers, two callback threads),
    never after the next one (worldsim needs tick t+1's commands for that summary, and
    they come after tick t's on the same link). The last tick has no next one, and its
    commands were seen arriving after the run's end (``world`` done, 2 ms later on a
    loaded machine): at the end the frames before the last tick are emitted, and the
    last one when every agent in it has its command for it, or at :meth:`flush`.
    Records of a tick already emitted are dropped (``late``); records that do not decode
    are skipped (``skipped``). A command of tick t describes the cell at tick t's
    positions; an agent without a command at t shows its latest earlier one (realtime
    runs). ``trail``: how many of an agent's newest positions its trail keeps as they
    came (older ones are thinned: :class:`Trail`).
    """

    def __init__(self, *, trail: int = TRAIL):
        Trail(trail)  # refuses trail < 1 here, not at the first frame
        self._trail_len = trail
        self._states: dict[int, dict[int, m.State]] = {}
        self._stamp: dict[int, int] = {}
        self._cmds: dict[int, dict[int, m.Command]] = {}
        self._links: dict[int, set[tuple[int, int]]] = {}
        self._latest_cmd: dict[int, m.Command] = {}
        self._trails: dict[int, Trail] = {}
        self._shown: set[int] = set()
        self.last_tick = -1  # the last tick emitted
        self._done = False  # the run's end was seen: the last frame waits for its commands
        self.skipped = 0
        self.late = 0
        self.frames = 0

    def feed(self, topic: str, payload: bytes, log_time_ns: int) -> list[Frame]:
        """One record of the bus; returns the frames it completes (usually none or one)."""
        parts = topic.split("/")
        if len(parts) < 3 or parts[0] != "viscover" or parts[2] not in _DECODE:
            return []
        kind = parts[2]
        try:
            msg = m.decode(payload, _DECODE[kind])
        except m.DecodeError:
            self.skipped += 1
            return []
        if kind == "world":
            if msg.status != "done":
                return []
            self._done = True
            return self._close_before(max(self._states, default=0)) + self._close_complete()
        if kind == "tick":
            return self._close_before(msg.tick)
        if msg.tick <= self.last_tick:
            self.late += 1
            return []
        if kind == "state":
            self._states.setdefault(msg.tick, {})[msg.agent] = msg
            stamp = msg.stamp_ns or log_time_ns
            self._stamp[msg.tick] = min(self._stamp.get(msg.tick, stamp), stamp)
            return self._close_before(msg.tick - 1)
        if kind == "cmd":
            self._cmds.setdefault(msg.tick, {})[msg.sender] = msg
            return self._close_complete() if self._done else []
        try:  # pos/<to>/<from>
            to, sender = int(parts[3]), int(parts[4])
        except (IndexError, ValueError):
            self.skipped += 1
            return []
        if sender != msg.sender:
            self.skipped += 1
            return []
        self._links.setdefault(msg.tick, set()).add((sender, to))
        return []

    def flush(self) -> list[Frame]:
        """Every tick still open, as frames (the end of a run or of a recording)."""
        return self._close_before(max(self._states, default=-1) + 1)

    def _close_complete(self) -> list[Frame]:
        """The oldest open frames whose every agent has its command for that tick."""
        out: list[Frame] = []
        while self._states:
            t = min(self._states)
            if set(self._states[t]) - set(self._cmds.get(t, ())):
                break
            out += self._close_before(t + 1)
        return out

    def _close_before(self, tick: int) -> list[Frame]:
        out = [self._frame(t) for t in sorted(k for k in self._states if k < tick)]
        for store in (self._cmds, self._links):
            for t in [k for k in store if k <= self.last_tick]:
                del store[t]
        return out

    def _frame(self, t: int) -> Frame:
        states = self._states.pop(t)
        stamp = self._stamp.pop(t)
        positions = {i: (float(s.position[0]), float(s.position[1])) for i, s in sorted(states.items())}
        for i, p in positions.items():
            trail = self._trails.get(i)
            if trail is None:
                trail = self._trails[i] = Trail(self._trail_len)
            trail.append(p)
        for k in sorted(k for k in self._cmds if k <= t):
            self._latest_cmd.update(self._cmds[k])
        cells, centroids, certified = {}, {}, {}
        for i in positions:
            c = self._latest_cmd.get(i)
            if c is None:
                continue
            if len(c.cell) >= 3:
                cells[i] = [(float(x), float(y)) for x, y in c.cell]
            centroids[i] = (float(c.centroid[0]), float(c.centroid[1]))
            certified[i] = bool(c.certified)
        links = sorted(l for l in self._links.get(t, set()) if l[0] in positions and l[1] in positions)
        gone = sorted(self._shown - set(positions))
        self._shown = set(positions)
        for i in gone:
            self._trails.pop(i, None)
            self._latest_cmd.pop(i, None)
        self.last_tick = t
        self.frames += 1
        return Frame(tick=t, time_ns=stamp, positions=positions, cells=cells, centroids=centroids,
                     certified=certified, trails={i: list(self._trails[i].points) for i in positions},
                     links=links, gone=gone)


# -- typed messages ------------------------------------------------------------------------

def _fm():
    import foxglove.messages as fm

    return fm


def _ts(ns: int):
    fm = _fm()
    return fm.Timestamp(int(ns // 1_000_000_000), int(ns % 1_000_000_000))


def _color(rgb, a=1.0):
    return _fm().Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def _pose(x=0.0, y=0.0, z=0.0):
    fm = _fm()
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)),
                   orientation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _line(kind, points, color, thickness, *, z=0.0):
    fm = _fm()
    return fm.LinePrimitive(type=getattr(fm.LinePrimitiveLineType, kind), pose=_pose(),
                            thickness=float(thickness), scale_invariant=False,
                            points=[fm.Point3(x=float(x), y=float(y), z=z) for x, y in points],
                            color=color)


def _rings(geom_rings) -> list[list[tuple[float, float]]]:
    return [[(float(x), float(y)) for x, y in list(r.coords)[:-1]] for r in geom_rings]


def environment_update(problem, time_ns: int):
    """``foxglove.SceneUpdate``: the walls (entity ``environment``, black line loops) and
    Q_delta (entity ``q_delta``, grey line loops, metadata ``delta``)."""
    fm = _fm()
    env = problem.env
    walls = _rings([env.region.exterior, *env.region.interiors])
    qd = _rings([r for comp in env.components for r in (comp.exterior, *comp.interiors)])
    ents = [
        fm.SceneEntity(timestamp=_ts(time_ns), frame_id=FRAME, id="environment",
                       lines=[_line("LineLoop", r, _color((0, 0, 0)), 0.06) for r in walls]),
        fm.SceneEntity(timestamp=_ts(time_ns), frame_id=FRAME, id="q_delta",
                       lines=[_line("LineLoop", r, _color((0.5, 0.5, 0.5), 0.8), 0.02) for r in qd],
                       metadata=[fm.KeyValuePair(key="delta", value=str(problem.scenario.delta))]),
    ]
    return fm.SceneUpdate(entities=ents)


def scene_update(frame: Frame):
    """``foxglove.SceneUpdate`` of one tick: entity ``agent/<i>`` per agent (see the module)."""
    fm = _fm()
    ts = _ts(frame.time_ns)
    ents = []
    for i, p in frame.positions.items():
        rgb = _PALETTE[i % len(_PALETTE)]
        lines = []
        if i in frame.cells:
            lines.append(_line("LineLoop", frame.cells[i], _color(rgb, 0.9), 0.03))
        trail = frame.trails.get(i, [])
        if len(trail) >= 2:
            lines.append(_line("LineStrip", trail, _color(rgb, 0.5), 0.02))
        sent = [frame.positions[to] for frm, to in frame.links if frm == i]
        if sent:
            pts = [q for to in sent for q in (p, to)]
            lines.append(_line("LineList", pts, _color(rgb, 0.6), 0.015, z=0.01))
        spheres = []
        if i in frame.centroids:
            cx, cy = frame.centroids[i]
            spheres.append(fm.SpherePrimitive(pose=_pose(cx, cy), size=fm.Vector3(x=0.12, y=0.12, z=0.12),
                                              color=_color((0.86, 0.08, 0.24))))
        disc = fm.CylinderPrimitive(pose=_pose(p[0], p[1]), size=fm.Vector3(x=0.3, y=0.3, z=0.05),
                                    bottom_scale=1.0, top_scale=1.0, color=_color(rgb))
        label = fm.TextPrimitive(pose=_pose(p[0] + 0.2, p[1] + 0.2, 0.2), billboard=True,
                                 font_size=0.3, scale_invariant=False, color=_color((0, 0, 0)),
                                 text=str(i))
        meta = [fm.KeyValuePair(key="tick", value=str(frame.tick))]
        if i in frame.certified:
            meta.append(fm.KeyValuePair(key="certified", value=str(frame.certified[i]).lower()))
        ents.append(fm.SceneEntity(timestamp=ts, frame_id=FRAME, id=f"agent/{i}", lines=lines,
                                   spheres=spheres, cylinders=[disc], texts=[label], metadata=meta))
    dels = [fm.SceneEntityDeletion(timestamp=ts, type=fm.SceneEntityDeletionType.MatchingId,
                                   id=f"agent/{i}") for i in frame.gone]
    return fm.SceneUpdate(deletions=dels, entities=ents)


def agents_poses(frame: Frame):
    """``foxglove.PosesInFrame``: the agents' positions in id order."""
    fm = _fm()
    return fm.PosesInFrame(timestamp=_ts(frame.time_ns), frame_id=FRAME,
                           poses=[_pose(*p) for _, p in sorted(frame.positions.items())])


def frame_messages(frame: Frame) -> list[tuple[str, object]]:
    """(topic, message) of one tick, scene first."""
    return [(SCENE_TOPIC, scene_update(frame)), (AGENTS_TOPIC, agents_poses(frame))]


def schemas() -> dict[str, object]:
    """topic -> the SDK's ``foxglove.Schema`` (name, encoding ``protobuf``, descriptor bytes)."""
    fm = _fm()
    return {ENVIRONMENT_TOPIC: fm.SceneUpdate.get_schema(), SCENE_TOPIC: fm.SceneUpdate.get_schema(),
            AGENTS_TOPIC: fm.PosesInFrame.get_schema()}


# -- into an MCAP someone else writes -----------------------------------------------------

class McapSceneWriter:
    """Writes the typed scene into an open ``mcap.writer.Writer`` (not thread-safe: call it
    from the thread that writes the file).

    ``writer``: started, not finished; the caller finishes it after :meth:`close`.
    The environment is written at construction (log time ``start_ns``, default now).
    """

    def __init__(self, writer, problem, *, start_ns: int | None = None, trail: int = TRAIL):
        self._w = writer
        self._state = SceneState(trail=trail)
        self._channels: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        for topic, schema in schemas().items():
            sid = self._schema_ids.get(schema.name)
            if sid is None:
                sid = writer.register_schema(name=schema.name, encoding=schema.encoding,
                                             data=bytes(schema.data))
                self._schema_ids[schema.name] = sid
            self._channels[topic] = writer.register_channel(topic=topic, message_encoding="protobuf",
                                                            schema_id=sid)
        self._seq = 0
        self.count = 0
        t0 = start_ns or time.time_ns()
        self._put(ENVIRONMENT_TOPIC, environment_update(problem, t0), t0)

    def _put(self, topic: str, msg, ns: int) -> None:
        self._seq += 1
        self._w.add_message(self._channels[topic], log_time=ns, publish_time=ns,
                            data=msg.encode(), sequence=self._seq)
        self.count += 1

    def on_record(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        """One bus record (as the recorder got it); writes the frames it completes."""
        for frame in self._state.feed(topic, payload, log_time_ns):
            for t, msg in frame_messages(frame):
                self._put(t, msg, frame.time_ns)

    def close(self) -> None:
        """Write the ticks still open (call before ``writer.finish()``). Idempotent."""
        for frame in self._state.flush():
            for t, msg in frame_messages(frame):
                self._put(t, msg, frame.time_ns)


def write_scene_mcap(records: Iterable[tuple[str, bytes, int]], problem, path) -> int:
    """A stand-alone MCAP of the typed scene from bus records ``(topic, payload, log_time)``;
    returns the number of messages written."""
    from mcap.writer import CompressionType, Writer

    records = sorted(records, key=lambda r: r[2])
    with open(path, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile="", library="viscover")
        sw = McapSceneWriter(w, problem, start_ns=records[0][2] if records else None)
        try:
            for r in records:
                sw.on_record(*r)
            sw.close()
        finally:
            w.finish()
    return sw.count


# -- live: a WebSocket server ---------------------------------------------------------------

def parse_hostport(text: str, *, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``PORT``, ``HOST:PORT`` or ``[IPv6]:PORT`` -> (host, port). Raises ValueError."""
    text = str(text).strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = default_host, text
    host = host.strip("[]") or default_host
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise ValueError(f"port must be 0..65535, got {p}")
    return host, p


class _Listener:
    """foxglove ServerListener: subscriptions are handed to the bridge's thread (nothing is
    logged from inside the SDK's callback)."""

    def __init__(self, events: queue.Queue):
        self._events = events

    def on_subscribe(self, client, channel) -> None:
        self._events.put(("subscribe", channel.topic, 0))

    def on_unsubscribe(self, client, channel) -> None:
        pass


class FoxgloveBridge:
    """A Foxglove WebSocket server showing a run live.

    ``FoxgloveBridge(problem, host, port)`` starts the server (foxglove-sdk, subprotocol
    ``foxglove.sdk.v1``; ``port=0`` picks a free one, see :attr:`port`) with the three
    topics advertised. Feed it every record of the run with :meth:`on_record` from any
    thread (a zenoh callback: it only enqueues); a thread of its own converts and logs.
    A client that subscribes gets the environment and the latest tick at once.
    :meth:`close` shows what is still open, then stops the server.

    ``on_frame(frame)``: called on the bridge's thread after each tick is shown.
    Raises RuntimeError (foxglove-sdk's) when the address cannot be bound.
    """

    def __init__(self, problem, host: str = "127.0.0.1", port: int = 8765, *,
                 name: str = "viscover", trail: int = TRAIL, on_frame: Callable | None = None):
        import foxglove
        from foxglove.channels import PosesInFrameChannel, SceneUpdateChannel

        self.problem = problem
        self._q: queue.Queue = queue.Queue()
        self._ctx = foxglove.Context()
        self._env_ch = SceneUpdateChannel(ENVIRONMENT_TOPIC, context=self._ctx)
        self._scene_ch = SceneUpdateChannel(SCENE_TOPIC, context=self._ctx)
        self._agents_ch = PosesInFrameChannel(AGENTS_TOPIC, context=self._ctx)
        self._state = SceneState(trail=trail)
        self._env_time = time.time_ns()
        self._last: Frame | None = None
        self._on_frame = on_frame
        self.subscribed = threading.Event()  # some client subscribed to the scene
        self.logged = 0
        self._server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx,
                                             server_listener=_Listener(self._q))
        self.host = host
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="foxglove-bridge", daemon=True)
        self._thread.start()
        self._env_ch.log(environment_update(problem, self._env_time), log_time=self._env_time)

    @property
    def port(self) -> int:
        return self._server.port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def on_record(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        """One bus record (zenoh key, payload, receive time in ns since the epoch)."""
        if not self._closed:
            self._q.put(("record", topic, payload, log_time_ns))

    def log_frame(self, frame: Frame) -> None:
        """Show one frame (what :meth:`on_record` does once a tick completes)."""
        self._q.put(("frame", frame, 0))

    def _show(self, frame: Frame) -> None:
        self._scene_ch.log(scene_update(frame), log_time=frame.time_ns)
        self._agents_ch.log(agents_poses(frame), log_time=frame.time_ns)
        self._last = frame
        self.logged += 2
        if self._on_frame is not None:
            self._on_frame(frame)

    def _loop(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                break
            try:
                if item[0] == "record":
                    for frame in self._state.feed(*item[1:]):
                        self._show(frame)
                elif item[0] == "frame":
                    self._show(item[1])
                elif item[0] == "flush":
                    for frame in self._state.flush():
                        self._show(frame)
                elif item[0] == "subscribe":
                    if item[1] == ENVIRONMENT_TOPIC:
                        self._env_ch.log(environment_update(self.problem, self._env_time),
                                         log_time=self._env_time)
                    elif item[1] == SCENE_TOPIC:
                        if self._last is not None:
                            self._scene_ch.log(scene_update(self._last), log_time=self._last.time_ns)
                        self.subscribed.set()
                    elif item[1] == AGENTS_TOPIC and self._last is not None:
                        self._agents_ch.log(agents_poses(self._last), log_time=self._last.time_ns)
            except Exception:  # noqa: BLE001 - the view must never stop the run
                log.exception("foxglove bridge: could not show a record")

    def close(self) -> None:
        """Show the ticks still open, stop the thread and the server. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._q.put(("flush",))  # the state belongs to the bridge's thread: flush it there
        self._q.put(None)
        self._thread.join(timeout=10)
        self._server.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def serve_recording(run, host: str = "127.0.0.1", port: int = 8765, *, speed: float = 1.0,
                    wait_client: float | None = None, hold: bool = True,
                    announce: Callable[[str], None] = print, stop: threading.Event | None = None) -> dict:
    """Play a recorded run (``analysis.Run``) through a :class:`FoxgloveBridge` in its
    original timing divided by ``speed``.

    Waits for a client to subscribe to the scene (at most ``wait_client`` s; None: until
    ``stop``), plays, then with ``hold`` keeps the server up (the last tick stays on
    screen) until ``stop`` is set or Ctrl-C. Returns counts.
    """
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    stop = stop or threading.Event()
    state = SceneState()
    frames: list[Frame] = []
    for r in sorted(run.log.records, key=lambda r: r.log_time):
        frames += state.feed(r.topic, r.data, r.log_time)
    frames += state.flush()
    bridge = FoxgloveBridge(run.problem, host, port)
    try:
        announce(f"serving {len(frames)} ticks of run {run.log.run_id} on {bridge.url} "
                 f"(Foxglove: Open connection -> Foxglove WebSocket -> {bridge.url})")
        deadline = None if wait_client is None else time.monotonic() + wait_client
        while not bridge.subscribed.is_set() and not stop.is_set():
            if deadline is not None and time.monotonic() > deadline:
                break
            bridge.subscribed.wait(0.1)
        t0 = frames[0].time_ns if frames else 0
        start = time.monotonic()
        for f in frames:
            if stop.is_set():
                break
            delay = start + (f.time_ns - t0) / 1e9 / speed - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            bridge.log_frame(f)
        announce(f"played {len(frames)} ticks at speed {speed}"
                 + ("; holding the last one (Ctrl-C to stop)" if hold else ""))
        while hold and not stop.is_set():
            stop.wait(0.2)
    finally:
        bridge.close()
    return {"ticks": len(frames), "url": bridge.url}
