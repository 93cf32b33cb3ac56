"""`viscover export RUN.mcap --rosbag2 DIR`: the bag, read back with rosbags, against the run."""

import os

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.interfaces import QosDurability  # noqa: E402
from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from conftest import SCENARIOS  # noqa: E402
from runtime_helpers import run as record  # noqa: E402
from viscover.cli import main  # noqa: E402
from viscover.tools.analysis import load_run  # noqa: E402
from viscover.tools.export import (CELLS, ENVIRONMENT, POSES, agent_topic, export_rosbag2,  # noqa: E402
                                   rings, tick_time)
from viscover.tools.fileio import CliError  # noqa: E402

pytestmark = pytest.mark.integration
TS = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    record(d, SCENARIOS / "scene_b.json", steps=15, timeout=120)
    return d / "run.mcap", load_run(d / "run.mcap")


def _read(bag):
    with Reader(bag) as r:
        conns = {c.topic: c for c in r.connections}
        msgs = {t: [] for t in conns}
        for c, stamp, raw in r.messages():
            msgs[c.topic].append((stamp, TS.deserialize_cdr(raw, c.msgtype)))
    return conns, msgs


def _ns(header):
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_bag_holds_the_run(recorded, tmp_path, capsys):
    mcap, run = recorded
    bag = tmp_path / "bag"
    assert main(["export", str(mcap), "--rosbag2", str(bag)]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {bag}: rosbag2")
    assert sorted(p.name for p in bag.iterdir()) == ["bag.mcap", "metadata.yaml"]
    conns, msgs = _read(bag)
    ticks = run.ticks
    ids = sorted({i for t in ticks for i in run.states[t]})
    assert set(conns) == {POSES, CELLS, ENVIRONMENT, *(agent_topic(i) for i in ids)}
    assert all(c.ext.serialization_format == "cdr" for c in conns.values())
    assert conns[POSES].msgtype == "geometry_msgs/msg/PoseArray"
    assert conns[CELLS].msgtype == conns[ENVIRONMENT].msgtype == "visualization_msgs/msg/MarkerArray"

    # one PoseArray per tick, in tick order, poses = the recorded states in agent-id order
    assert len(msgs[POSES]) == len(ticks)
    for t, (stamp, pa) in zip(ticks, msgs[POSES]):
        assert stamp == _ns(pa.header) == tick_time(run, t) and pa.header.frame_id == "map"
        want = np.array([run.states[t][i].position for i in sorted(run.states[t])])
        got = np.array([[p.position.x, p.position.y] for p in pa.poses])
        assert np.array_equal(got, want)
        assert all(p.orientation.w == 1.0 and p.position.z == 0.0 for p in pa.poses)
    # one PoseStamped per tick and agent
    for i in ids:
        got = [(s, (m.pose.position.x, m.pose.position.y)) for s, m in msgs[agent_topic(i)]]
        want = [(tick_time(run, t), tuple(run.states[t][i].position)) for t in ticks
                if i in run.states[t]]
        assert got == want

    # the cells as the agents reported them in their commands, closed line strips
    by_time = {tick_time(run, t): t for t in ticks}
    cell_ticks = [t for t in ticks if run.cmds.get(t)]
    assert len(msgs[CELLS]) == len(cell_ticks)
    for stamp, ma in msgs[CELLS]:
        t = by_time[stamp]
        cmds = run.cmds[t]
        assert sorted(mk.id for mk in ma.markers) == sorted(cmds)
        for mk in ma.markers:
            assert mk.ns == "vlvc" and mk.type == mk.LINE_STRIP and mk.action == mk.ADD
            assert mk.header.frame_id == "map" and _ns(mk.header) == stamp
            pts = [(p.x, p.y) for p in mk.points]
            cell = [tuple(v) for v in cmds[mk.id].cell]
            assert pts == [*cell, cell[0]]

    # the environment once, latched (transient local), walls and Q_delta rings
    assert len(msgs[ENVIRONMENT]) == 1
    (qos,) = conns[ENVIRONMENT].ext.offered_qos_profiles
    assert qos.durability == QosDurability.TRANSIENT_LOCAL and qos.depth == 1
    assert conns[POSES].ext.offered_qos_profiles[0].durability == QosDurability.VOLATILE
    walls, qd = rings(run.problem.env)
    markers = msgs[ENVIRONMENT][0][1].markers
    assert [m.ns for m in markers] == ["walls"] * len(walls) + ["q_delta"] * len(qd)
    for mk, ring in zip(markers, walls + qd):
        assert np.allclose([(p.x, p.y) for p in mk.points], ring)
    assert len(walls) == 1 + len(run.problem.scenario.obstacles)


def test_bad_output_is_one_line_and_leaves_nothing(recorded, tmp_path, capsys):
    mcap, run = recorded
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("keep me")
    for args, words in [
        (["export", str(mcap), "--rosbag2", str(full)], "not empty"),
        (["export", str(mcap), "--rosbag2", str(tmp_path / "missing" / "bag")], "does not exist"),
        (["export", str(tmp_path / "nope.mcap"), "--rosbag2", str(tmp_path / "b1")], "cannot read"),
        (["export", str(full / "x"), "--rosbag2", str(tmp_path / "b2")], "not an MCAP"),
        (["export", str(mcap), "--rosbag2", str(full / "x")], "not a folder"),
    ]:
        assert main(args) == 2, args
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, (args, err)
    assert (full / "x").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full"]  # no temp folder, no bag


def test_read_only_folder(recorded, tmp_path):
    """A folder nobody may write in (root may write anywhere, so a read-only bind mount
    would be needed there: checked through the failing mkdtemp instead)."""
    _, run = recorded
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):  # root
            with pytest.raises(CliError, match="cannot write in"):
                export_rosbag2(run, "/proc/viscover-bag")
        else:
            with pytest.raises(CliError, match="cannot write in"):
                export_rosbag2(run, ro / "bag")
    finally:
        ro.chmod(0o755)


def test_empty_folder_is_filled_and_a_failure_leaves_nothing(recorded, tmp_path, monkeypatch):
    _, run = recorded
    empty = tmp_path / "empty"
    empty.mkdir()
    rep = export_rosbag2(run, empty)
    assert (empty / "metadata.yaml").exists() and rep["messages"][POSES] == len(run.ticks)

    from viscover.tools import export as ex

    def boom(msg):
        raise RuntimeError("disk on fire")
    monkeypatch.setattr(ex._Ros, "cdr", lambda self, msg: boom(msg))
    with pytest.raises(RuntimeError):
        export_rosbag2(run, tmp_path / "half")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


def test_an_independent_ros2_decoder_reads_every_message(recorded, tmp_path):
    """The bag's MCAP decoded by the mcap project's ROS 2 support (ros2msg schemas, CDR),
    not by rosbags: every message, the profile and the schema encodings."""
    mcap_ros2 = pytest.importorskip("mcap_ros2.decoder")
    from mcap.reader import make_reader

    mcap, run = recorded
    bag = tmp_path / "bag"
    export_rosbag2(run, bag)
    with open(bag / "bag.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[mcap_ros2.DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        poses = [dec for _, ch, _, dec in reader.iter_decoded_messages() if ch.topic == POSES]
    assert len(poses) == len(run.ticks)
    last = run.states[run.ticks[-1]]
    assert [(p.position.x, p.position.y) for p in poses[-1].poses] == [
        tuple(last[i].position) for i in sorted(last)]
