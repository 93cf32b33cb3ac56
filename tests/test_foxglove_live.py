"""Foxglove, typed and live: the converter, the MCAP writer, the bridge and replay --foxglove,
checked with a plain WebSocket client that decodes by the schemas the server advertises."""

import base64
import json
import os
import select
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets.sync.client")
pytest.importorskip("google.protobuf")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

from conftest import SCENARIOS  # noqa: E402
from runtime_helpers import run as record  # noqa: E402
from viscover.protocol import messages as m  # noqa: E402
from viscover.worldsim import foxglove as fv  # noqa: E402
from viscover.tools.analysis import load_run  # noqa: E402

SUBPROTOCOL = "foxglove.sdk.v1"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("fox")
    record(d, SCENARIOS / "scene_b.json", steps=12, timeout=120)
    return d / "run.mcap", load_run(d / "run.mcap")


def _records(run):
    return [(r.topic, r.data, r.log_time) for r in sorted(run.log.records, key=lambda r: r.log_time)]


def _classes(schema_b64_or_bytes, name):
    raw = schema_b64_or_bytes if isinstance(schema_b64_or_bytes, bytes) else base64.b64decode(schema_b64_or_bytes)
    fds = descriptor_pb2.FileDescriptorSet.FromString(raw)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def check_scene(run, scene, seen_ticks):
    """One decoded foxglove.SceneUpdate against the recorded states, commands and links."""
    ents = {e.id: e for e in scene.entities}
    assert ents, "empty scene"
    ticks = {int(next(kv.value for kv in e.metadata if kv.key == "tick")) for e in ents.values()}
    assert len(ticks) == 1
    t = ticks.pop()
    seen_ticks.append(t)
    states = run.states[t]
    assert set(ents) == {f"agent/{i}" for i in states}
    sent = {(frm, to) for tt, frm, to, _, _ in run.pos if tt == t}
    for i, st in states.items():
        e = ents[f"agent/{i}"]
        assert e.frame_id == "map"
        (disc,) = e.cylinders
        assert (disc.pose.position.x, disc.pose.position.y) == tuple(st.position)
        assert [x.text for x in e.texts] == [str(i)]
        kinds = {ln.type: ln for ln in e.lines}  # 0 strip (trail), 1 loop (cell), 2 list (links)
        cmd = run.cmds[t][i]
        assert [(p.x, p.y) for p in kinds[1].points] == [tuple(v) for v in cmd.cell]
        (cen,) = e.spheres
        assert (cen.pose.position.x, cen.pose.position.y) == tuple(cmd.centroid)
        if t > 0:
            trail = [(p.x, p.y) for p in kinds[0].points]
            # the agent's positions up to t, as a Trail keeps them (the whole path while it
            # is short; beyond 2 * TRAIL ticks the older part at a stride)
            expect = fv.Trail(fv.TRAIL)
            for k in sorted(k for k in run.states if k <= t and i in run.states[k]):
                expect.append(tuple(run.states[k][i].position))
            assert trail[-1] == tuple(st.position) and trail == expect.points
            assert len(trail) == t + 1 or t + 1 > 2 * fv.TRAIL
        recipients = sorted(to for frm, to in sent if frm == i)
        if recipients:
            pts = [(p.x, p.y) for p in kinds[2].points]
            assert pts[0::2] == [tuple(st.position)] * len(recipients)
            assert pts[1::2] == [tuple(states[to].position) for to in recipients]
        else:
            assert 2 not in kinds
    return t


# -- the pure converter ------------------------------------------------------------------

def _state(i, t, p, stamp=1000):
    return m.encode(m.State(agent=i, tick=t, position=p, stamp_ns=stamp + t))


def _cmd(i, t, p):
    cell = [(p[0] - 1, p[1] - 1), (p[0] + 1, p[1] - 1), (p[0] + 1, p[1] + 1)]
    return m.encode(m.Command(sender=i, tick=t, velocity=(0, 0), centroid=p, position=p, mass=1,
                              rho=1, certified=True, cell=cell))


def _summary(t):
    return m.encode(m.TickSummary(tick=t, max_error=1, live=2, violations=0))


def test_scene_state_emits_each_tick_one_tick_late():
    st = fv.SceneState(trail=2)
    k = "viscover/r"
    assert st.feed(f"{k}/state/0", _state(0, 0, (1, 1)), 5) == []
    st.feed(f"{k}/state/1", _state(1, 0, (2, 2)), 5)
    st.feed(f"{k}/cmd/0", _cmd(0, 0, (1, 1)), 6)
    st.feed(f"{k}/pos/1/0", m.encode(m.Position(sender=0, tick=0, position=(1, 1), listen=[1])), 6)
    st.feed(f"{k}/pos/1/7", m.encode(m.Position(sender=0, tick=0, position=(1, 1), listen=[1])), 6)
    assert st.feed(f"{k}/tick", _summary(0), 7) == []
    st.feed(f"{k}/state/0", _state(0, 1, (1.5, 1)), 8)
    st.feed(f"{k}/state/1", _state(1, 1, (2.5, 2)), 8)
    # seen after worldsim's summary of tick 0 (as measured): still in tick 0's frame
    st.feed(f"{k}/cmd/1", _cmd(1, 0, (2, 2)), 8)
    (f0,) = st.feed(f"{k}/tick", _summary(1), 9)
    assert f0.tick == 0 and f0.time_ns == 1000 and f0.links == [(0, 1)]  # the spoofed one is dropped
    assert set(f0.cells) == {0, 1} and f0.centroids == {0: (1.0, 1.0), 1: (2.0, 2.0)}
    assert st.skipped == 1
    # tick 1 had no commands: the latest earlier ones are shown
    st.feed(f"{k}/state/0", _state(0, 2, (2, 1)), 9)
    (f1,) = st.feed(f"{k}/state/0", _state(0, 3, (2.5, 1)), 10)  # a state two ticks on
    assert f1.tick == 1 and f1.cells[0] == f0.cells[0] and f1.trails[0] == [(1.0, 1.0), (1.5, 1.0)]
    assert st.feed(f"{k}/cmd/1", _cmd(1, 1, (2, 2)), 10) == [] and st.late == 1
    # the run's end: the frames before its last tick; the last waits for its commands
    (f2,) = st.feed(f"{k}/world", m.encode(m.World(status="done", tick=3)), 11)
    # trail=2 keeps the newest two as they came; three points are below 2 * 2: no thinning
    assert f2.gone == [1] and f2.trails[0] == [(1.0, 1.0), (1.5, 1.0), (2.0, 1.0)]
    (f3,) = st.feed(f"{k}/cmd/0", _cmd(0, 3, (3, 1)), 11)  # seen after the end, as measured
    assert f3.tick == 3 and f3.gone == [] and f3.centroids == {0: (3.0, 1.0)}
    assert st.late == 1 and st.flush() == []
    schema = fv.schemas()[fv.SCENE_TOPIC]
    update = _classes(bytes(schema.data), schema.name).FromString(fv.scene_update(f2).encode())
    assert [d.id for d in update.deletions] == ["agent/1"]
    assert [e.id for e in update.entities] == ["agent/0"]
    assert st.feed(f"{k}/state/0", b"{not json", 12) == [] and st.skipped == 2
    with pytest.raises(ValueError):
        fv.SceneState(trail=0)


def test_scene_state_flushes_a_last_tick_that_never_completes():
    """An agent that sends nothing for the last tick: the frame comes out at flush."""
    st = fv.SceneState()
    k = "viscover/r"
    for i in (0, 1):
        st.feed(f"{k}/state/{i}", _state(i, 0, (i + 1, 1)), 5)
    st.feed(f"{k}/cmd/0", _cmd(0, 0, (1, 1)), 6)
    assert st.feed(f"{k}/world", m.encode(m.World(status="done", tick=0)), 7) == []
    (f0,) = st.flush()
    assert f0.tick == 0 and set(f0.positions) == {0, 1} and set(f0.cells) == {0}


def test_parse_hostport():
    assert fv.parse_hostport("8765") == ("127.0.0.1", 8765)
    assert fv.parse_hostport("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert fv.parse_hostport("[::1]:9000") == ("::1", 9000)
    for bad in ["x", "1:99999", "host:"]:
        with pytest.raises(ValueError):
            fv.parse_hostport(bad)


# -- into an MCAP, with the SDK's schemas ------------------------------------------------

@pytest.mark.integration
def test_mcap_writer_uses_the_sdks_canonical_schemas(recorded, tmp_path):
    import foxglove
    from foxglove.channels import PosesInFrameChannel, SceneUpdateChannel
    from mcap.reader import make_reader

    _, run = recorded
    mine = tmp_path / "scene.mcap"
    n = fv.write_scene_mcap(_records(run), run.problem, mine)
    assert n == 1 + 2 * len(run.ticks)
    sdk = tmp_path / "sdk.mcap"  # the same channels written by foxglove-sdk's own MCAP writer
    ctx = foxglove.Context()
    with foxglove.open_mcap(str(sdk), context=ctx):
        SceneUpdateChannel(fv.SCENE_TOPIC, context=ctx).log(fv.environment_update(run.problem, 1))
        PosesInFrameChannel(fv.AGENTS_TOPIC, context=ctx).log(
            fv.agents_poses(fv.Frame(tick=0, time_ns=1, positions={0: (1.0, 2.0)})))

    def channels(path):
        with open(path, "rb") as f:
            s = make_reader(f).get_summary()
        return {c.topic: (c.message_encoding, s.schemas[c.schema_id].name,
                          s.schemas[c.schema_id].encoding, s.schemas[c.schema_id].data)
                for c in s.channels.values()}
    got, want = channels(mine), channels(sdk)
    for topic in want:
        assert got[topic] == want[topic]
    assert got[fv.ENVIRONMENT_TOPIC] == want[fv.SCENE_TOPIC]
    Scene = _classes(got[fv.SCENE_TOPIC][3], "foxglove.SceneUpdate")
    seen = []
    with open(mine, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            if ch.topic == fv.SCENE_TOPIC:
                t = check_scene(run, Scene.FromString(msg.data), seen)
                assert msg.log_time == min(s.stamp_ns for s in run.states[t].values())
    assert seen == run.ticks


# -- live: the WebSocket server ------------------------------------------------------------

class Client:
    """A plain Foxglove WebSocket client: advertisement, subscribe, decode by schema."""

    def __init__(self, url, timeout=10):
        self._conn = websockets.connect(url, subprotocols=[SUBPROTOCOL], open_timeout=timeout,
                                        max_size=None)
        self.ws = self._conn.__enter__()
        assert self.ws.subprotocol == SUBPROTOCOL
        self.channels = {}
        self.info = None
        self.subs = {}
        self.pending_binary = []

    def read_advertisement(self, topics, timeout=10):
        deadline = time.monotonic() + timeout
        while not set(topics) <= {c["topic"] for c in self.channels.values()}:
            msg = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(msg, bytes):
                self.pending_binary.append(msg)
                continue
            d = json.loads(msg)
            if d["op"] == "serverInfo":
                self.info = d
            elif d["op"] == "advertise":
                for c in d["channels"]:
                    self.channels[c["id"]] = c
        return {c["topic"]: c for c in self.channels.values()}

    def subscribe(self, channel, sub_id):
        self.subs[sub_id] = channel
        self.ws.send(json.dumps({"op": "subscribe",
                                 "subscriptions": [{"id": sub_id, "channelId": channel["id"]}]}))

    def messages(self, until, timeout=30):
        """(topic, log_time, payload) of message-data frames until ``until(topic, ...)``."""
        deadline = time.monotonic() + timeout
        while True:
            msg = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(msg, str):
                continue
            if msg[0] != 0x01:  # MessageData
                continue
            sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
            topic = self.subs[sub_id]["topic"]
            yield topic, log_time, msg[13:]
            if until(topic, log_time, msg[13:]):
                return

    def close(self):
        self._conn.__exit__(None, None, None)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _check_advertised(ch, schema_name):
    assert ch["encoding"] == "protobuf" and ch["schemaName"] == schema_name
    assert ch["schemaEncoding"] == "protobuf"
    return _classes(ch["schema"], schema_name)


def _read_line(proc, timeout):
    deadline = time.monotonic() + timeout
    buf = b""
    while time.monotonic() < deadline:
        r, _, _ = select.select([proc.stdout], [], [], 0.1)
        if r:
            c = os.read(proc.stdout.fileno(), 1)
            if not c:
                break
            buf += c
            if c == b"\n":
                return buf.decode()
        elif proc.poll() is not None:
            break
    raise AssertionError(f"no line from the server within {timeout} s: {buf!r}")


@pytest.mark.integration
def test_replay_serves_the_run_over_foxglove_websocket(recorded):
    mcap, run = recorded
    proc = subprocess.Popen([sys.executable, "-m", "viscover.cli", "replay", str(mcap), "--foxglove",
                             "127.0.0.1:0", "--speed", "20"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        line = _read_line(proc, 30)
        url = line.split(" on ", 1)[1].split()[0]
        assert url.startswith("ws://127.0.0.1:")
        with Client(url) as client:
            _replay_checks(client, run)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            out, err = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            raise
    assert proc.returncode == 0, err
    assert b"stopped" in out


def _replay_checks(client, run):
    chans = client.read_advertisement([fv.SCENE_TOPIC, fv.AGENTS_TOPIC, fv.ENVIRONMENT_TOPIC])
    Scene = _check_advertised(chans[fv.SCENE_TOPIC], "foxglove.SceneUpdate")
    _check_advertised(chans[fv.ENVIRONMENT_TOPIC], "foxglove.SceneUpdate")
    Poses = _check_advertised(chans[fv.AGENTS_TOPIC], "foxglove.PosesInFrame")
    client.subscribe(chans[fv.ENVIRONMENT_TOPIC], 1)
    client.subscribe(chans[fv.AGENTS_TOPIC], 2)
    client.subscribe(chans[fv.SCENE_TOPIC], 3)  # the last: replay starts on this one
    seen, env, poses = [], [], 0
    last = run.ticks[-1]
    for topic, log_time, data in client.messages(
            lambda topic, lt, d: topic == fv.SCENE_TOPIC and seen and seen[-1] == last):
        if topic == fv.SCENE_TOPIC:
            check_scene(run, Scene.FromString(data), seen)
        elif topic == fv.ENVIRONMENT_TOPIC:
            env.append(Scene.FromString(data))
        else:
            p = Poses.FromString(data)
            assert p.frame_id == "map" and len(p.poses) == run.n
            poses += 1
    assert seen == run.ticks  # every tick once, in order
    assert poses >= len(run.ticks) - 1  # the last one may come after the last scene
    assert env and {e.id for e in env[0].entities} == {"environment", "q_delta"}
    walls = next(e for e in env[0].entities if e.id == "environment").lines
    assert len(walls) == 1 + len(run.problem.scenario.obstacles)
    ring = [(p.x, p.y) for p in walls[0].points]
    assert np.allclose(ring, list(run.problem.env.region.exterior.coords)[:-1])


@pytest.mark.integration
def test_bridge_shows_records_fed_from_another_thread(recorded):
    import threading

    _, run = recorded
    with fv.FoxgloveBridge(run.problem, "127.0.0.1", 0) as bridge, Client(bridge.url) as client:
        chans = client.read_advertisement([fv.SCENE_TOPIC])
        Scene = _check_advertised(chans[fv.SCENE_TOPIC], "foxglove.SceneUpdate")
        client.subscribe(chans[fv.SCENE_TOPIC], 7)
        assert bridge.subscribed.wait(10)
        feeder = threading.Thread(target=lambda: [bridge.on_record(*r) for r in _records(run)])
        feeder.start()
        seen = []
        last = run.ticks[-1]
        for topic, _, data in client.messages(lambda *a: seen and seen[-1] == last):
            check_scene(run, Scene.FromString(data), seen)
        feeder.join(10)
        assert seen == run.ticks
        # a late viewer gets the environment and the latest tick as soon as it subscribes
        with Client(bridge.url) as late:
            _late_viewer(late, run)
    assert bridge.logged == 2 * len(run.ticks)


def _late_viewer(late, run):
    last = run.ticks[-1]
    chans = late.read_advertisement([fv.SCENE_TOPIC, fv.ENVIRONMENT_TOPIC])
    Scene = _check_advertised(chans[fv.SCENE_TOPIC], "foxglove.SceneUpdate")
    late.subscribe(chans[fv.ENVIRONMENT_TOPIC], 1)
    late.subscribe(chans[fv.SCENE_TOPIC], 2)
    got = {}
    for topic, _, data in late.messages(lambda *a: len(got) == 2):
        got[topic] = Scene.FromString(data)
    late_seen = []
    check_scene(run, got[fv.SCENE_TOPIC], late_seen)
    assert late_seen == [last]
    env = {e.id for e in got[fv.ENVIRONMENT_TOPIC].entities}
    assert env == {"environment", "q_delta"}


@pytest.mark.integration
def test_replay_foxglove_bad_address_is_one_line(recorded, capsys):
    import socket

    from viscover.cli import main

    mcap, _ = recorded
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["replay", str(mcap), "--foxglove", f"127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Address already in use" in err, err
    assert main(["replay", str(mcap), "--foxglove", "127.0.0.1:notaport"]) == 2
    assert "expected [HOST:]PORT" in capsys.readouterr().err


@pytest.mark.integration
def test_a_live_run_serves_foxglove_while_it_runs():
    """viscover run --foxglove: a viewer connected mid-run sees the agents move."""
    proc = subprocess.Popen([sys.executable, "-m", "viscover", "run", "forest", "--foxglove",
                             "127.0.0.1:0", "--quiet"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        line = b""
        while b"ws://" not in line and time.monotonic() < deadline:
            r, _, _ = select.select([proc.stderr], [], [], 0.2)
            if r:
                line = proc.stderr.readline()
        url = line.decode().split("open ", 1)[1].split()[0]
        with Client(url) as client:
            chans = client.read_advertisement([fv.SCENE_TOPIC, fv.AGENTS_TOPIC])
            Poses = _check_advertised(chans[fv.AGENTS_TOPIC], "foxglove.PosesInFrame")
            client.subscribe(chans[fv.AGENTS_TOPIC], 1)
            frames = []
            for _, log_time, data in client.messages(lambda *a: len(frames) >= 5, timeout=60):
                frames.append(Poses.FromString(data))
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.communicate(timeout=30)
    n = len(load_scenario_agents())
    assert all(len(f.poses) == n for f in frames)
    first = [(p.position.x, p.position.y) for p in frames[0].poses]
    last = [(p.position.x, p.position.y) for p in frames[-1].poses]
    assert first != last  # live: the agents moved between the frames the viewer got


def load_scenario_agents():
    return json.loads((SCENARIOS / "forest.json").read_text())["agents"]


def test_a_trail_keeps_the_newest_points_and_samples_the_whole_path_within_a_bound():
    """Runs of 1 to 10,000 ticks: never more than 2 * recent points, the newest
    ``recent`` exactly as they came, and before them the path from its first position on
    at one uniform stride, no coarser than needed (the whole path is drawn, never a
    straight jump from the start to the recent part)."""
    recent = 8
    for length in (1, 5, 16, 17, 100, 1000, 10000):
        tr = fv.Trail(recent)
        path = [(float(k), float(k % 7)) for k in range(length)]
        for k, p in enumerate(path):
            tr.append(p)
            assert len(tr.points) <= 2 * recent
        pts = tr.points
        assert pts[-min(length, recent):] == path[-recent:]      # the newest as they came
        assert pts[0] == path[0]
        idx = [int(x) for x, _ in pts]
        old = idx[:len(idx) - min(length, recent)]
        assert idx == sorted(set(idx))                            # in order, no repeats
        gaps = [b - a for a, b in zip(old, old[1:])]
        assert len(set(gaps)) <= 1, (length, gaps)                # one stride
        if length > recent:
            # the samples reach the recent part: no gap wider than the stride
            assert idx[len(old)] - (old[-1] if old else 0) <= max(gaps, default=1)
            # and the stride is the finest that keeps at most `recent` samples
            stride = gaps[0] if gaps else 1
            assert stride == 1 or (length - 1) // (stride // 2) + 1 > recent
        if length <= 2 * recent:
            assert pts == path                                    # nothing dropped yet
    with pytest.raises(ValueError):
        fv.Trail(0)
