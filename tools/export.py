"""``viscover export RUN.mcap --rosbag2 DIR``: a recorded run as a ROS 2 bag.

The bag is rosbag2 (format version 8, MCAP storage with zstd chunks, CDR serialization,
message definitions of ROS 2 Jazzy), written in pure Python with ``rosbags`` (the ``ros`` extra),
so no ROS installation is needed to write it; ``ros2 bag info``/``ros2 bag play``, RViz
and Foxglove read it. Topics (all in frame ``map``, z = 0, identity orientation):

==================================  =================================  ==================
topic                               type                               messages
==================================  =================================  ==================
``/viscover/poses``                 geometry_msgs/msg/PoseArray        one per tick, poses
                                                                       in agent-id order
``/viscover/agent_<i>/pose``        geometry_msgs/msg/PoseStamped      one per tick agent
                                                                       i was live
``/viscover/cells``                 visualization_msgs/msg/MarkerArray one per tick with
                                                                       commands: each
                                                                       agent's VLVC (the
                                                                       ``cell`` outline of
                                                                       its command) as a
                                                                       closed LINE_STRIP
``/viscover/environment``           visualization_msgs/msg/MarkerArray once, latched
                                                                       (transient-local):
                                                                       walls and Q_delta
==================================  =================================  ==================

Each tick's messages are stamped (header and bag time) with the tick's time: worldsim's
stamp on that tick's states. Marker ids: a cell is ``ns="vlvc", id=i``; an agent that has
no cell at a tick after having one gets a DELETE; walls are ``ns="walls"`` and Q_delta
``ns="q_delta"``, one marker per ring.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["export_rosbag2", "add_commands", "POSES", "CELLS", "ENVIRONMENT", "agent_topic",
           "FRAME"]

POSES = "/viscover/poses"
CELLS = "/viscover/cells"
ENVIRONMENT = "/viscover/environment"
FRAME = "map"
_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
            (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]


def agent_topic(i: int) -> str:
    return f"/viscover/agent_{i}/pose"


def rings(env) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(walls, Q_delta): the closed rings of the environment's boundary and obstacles,
    and of every component of Q_delta; each an (n + 1, 2) array, first point repeated."""
    walls = [np.asarray(env.region.exterior.coords, float)]
    walls += [np.asarray(h.coords, float) for h in env.region.interiors]
    qd = []
    for comp in env.components:
        qd += [np.asarray(r.coords, float) for r in (comp.exterior, *comp.interiors)]
    return walls, qd


def tick_time(run, t: int) -> int:
    """The tick's time (ns since the epoch): worldsim's stamp on the tick's states; runs
    recorded without stamps get t * dt after the epoch."""
    stamps = [s.stamp_ns for s in run.states[t].values() if s.stamp_ns > 0]
    return min(stamps) if stamps else int(round(t * run.problem.scenario.dt * 1e9))


class _Ros:
    """The few ROS 2 messages the bag needs, built from rosbags' typestore."""

    def __init__(self):
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS2_JAZZY)
        t = self.ts.types
        self.Time = t["builtin_interfaces/msg/Time"]
        self.Duration = t["builtin_interfaces/msg/Duration"]
        self.Header = t["std_msgs/msg/Header"]
        self.ColorRGBA = t["std_msgs/msg/ColorRGBA"]
        self.Point = t["geometry_msgs/msg/Point"]
        self.Quaternion = t["geometry_msgs/msg/Quaternion"]
        self.Pose = t["geometry_msgs/msg/Pose"]
        self.Vector3 = t["geometry_msgs/msg/Vector3"]
        self.PoseArray = t["geometry_msgs/msg/PoseArray"]
        self.PoseStamped = t["geometry_msgs/msg/PoseStamped"]
        self.Marker = t["visualization_msgs/msg/Marker"]
        self.MarkerArray = t["visualization_msgs/msg/MarkerArray"]
        self.CompressedImage = t["sensor_msgs/msg/CompressedImage"]
        self.MeshFile = t["visualization_msgs/msg/MeshFile"]

    def header(self, ns: int):
        return self.Header(stamp=self.Time(sec=int(ns // 1_000_000_000),
                                           nanosec=int(ns % 1_000_000_000)), frame_id=FRAME)

    def pose(self, p):
        return self.Pose(position=self.Point(x=float(p[0]), y=float(p[1]), z=0.0),
                         orientation=self.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

    def marker(self, ns_time: int, ns: str, ident: int, points=(), *, action=0,
               width=0.05, color=(0.0, 0.0, 0.0, 1.0)):
        M = self.Marker
        return M(header=self.header(ns_time), ns=ns, id=int(ident), type=M.LINE_STRIP,
                 action=action, pose=self.pose((0.0, 0.0)),
                 scale=self.Vector3(x=float(width), y=0.0, z=0.0),
                 color=self.ColorRGBA(r=float(color[0]), g=float(color[1]), b=float(color[2]),
                                      a=float(color[3])),
                 lifetime=self.Duration(sec=0, nanosec=0), frame_locked=False,
                 points=[self.Point(x=float(x), y=float(y), z=0.0) for x, y in points],
                 colors=[], texture_resource="",
                 texture=self.CompressedImage(header=self.header(0), format="",
                                              data=np.zeros(0, np.uint8)),
                 uv_coordinates=[], text="", mesh_resource="",
                 mesh_file=self.MeshFile(filename="", data=np.zeros(0, np.uint8)),
                 mesh_use_embedded_materials=False)

    def cdr(self, msg) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))


def _qos(*, latched: bool):
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    zero = QosTime(sec=0, nsec=0)  # 0 = unspecified: the RMW's default (infinite)
    return [Qos(history=QosHistory.KEEP_LAST, depth=1 if latched else 10,
                reliability=QosReliability.RELIABLE,
                durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
                deadline=zero, lifespan=zero, liveliness=QosLiveliness.AUTOMATIC,
                liveliness_lease_duration=zero, avoid_ros_namespace_conventions=False)]


def _write_bag(run, path: Path) -> dict:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    ros = _Ros()
    ticks = run.ticks
    ids = sorted({i for t in ticks for i in run.states[t]})
    counts: dict[str, int] = {}
    w = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
    # zstd chunks inside the MCAP (what ros2 bag's zstd storage presets write): readers
    # decompress them transparently, the metadata says no rosbag2-level compression
    w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        def conn(topic, msgtype, *, latched=False):
            return w.add_connection(topic, msgtype, typestore=ros.ts,
                                    offered_qos_profiles=_qos(latched=latched))

        c_env = conn(ENVIRONMENT, "visualization_msgs/msg/MarkerArray", latched=True)
        c_poses = conn(POSES, "geometry_msgs/msg/PoseArray")
        c_cells = conn(CELLS, "visualization_msgs/msg/MarkerArray")
        c_agent = {i: conn(agent_topic(i), "geometry_msgs/msg/PoseStamped") for i in ids}

        def put(c, ns, msg):
            w.write(c, ns, ros.cdr(msg))
            counts[c.topic] = counts.get(c.topic, 0) + 1

        t0 = tick_time(run, ticks[0]) if ticks else 0
        walls, qd = rings(run.problem.env)
        env_markers = [ros.marker(t0, "walls", k, r, width=0.06) for k, r in enumerate(walls)]
        env_markers += [ros.marker(t0, "q_delta", k, r, width=0.02, color=(0.5, 0.5, 0.5, 0.8))
                        for k, r in enumerate(qd)]
        put(c_env, t0, ros.MarkerArray(markers=env_markers))
        had_cell: set[int] = set()
        for t in ticks:
            ns = tick_time(run, t)
            states = run.states[t]
            put(c_poses, ns, ros.PoseArray(header=ros.header(ns),
                                           poses=[ros.pose(states[i].position) for i in sorted(states)]))
            for i in sorted(states):
                put(c_agent[i], ns, ros.PoseStamped(header=ros.header(ns),
                                                    pose=ros.pose(states[i].position)))
            cmds = run.cmds.get(t, {})
            markers = []
            now = set()
            for i in sorted(cmds):
                cell = cmds[i].cell
                if len(cell) < 3:
                    continue
                now.add(i)
                color = (*_PALETTE[i % len(_PALETTE)], 0.9)
                markers.append(ros.marker(ns, "vlvc", i, [*cell, cell[0]], width=0.03, color=color))
            markers += [ros.marker(ns, "vlvc", i, action=ros.Marker.DELETE)
                        for i in sorted(had_cell - now)]
            had_cell = now
            if markers:
                put(c_cells, ns, ros.MarkerArray(markers=markers))
    return counts


def export_rosbag2(run, out_dir) -> dict:
    """Write ``run`` (a :class:`viscover.tools.analysis.Run`) as a rosbag2 bag in ``out_dir``.

    ``out_dir`` must not exist or be an empty folder, in an existing writable folder; the
    bag is written next to it under a temporary name and renamed into place, so a failure
    leaves nothing behind. Raises :class:`viscover.tools.fileio.CliError` for a bad
    ``out_dir``. Returns ``{"path", "messages": {topic: count}, "bytes"}``.
    """
    from viscover.tools.fileio import CliError

    out = Path(out_dir)
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise CliError(f"{out}: exists and is not a folder")
        if any(out.iterdir()):
            raise CliError(f"{out}: folder exists and is not empty (not overwriting a bag)")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise CliError(f"{out}: folder {parent} does not exist")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=parent))
    except OSError as exc:
        raise CliError(f"{out}: cannot write in {parent}: {exc.strerror or exc}") from None
    try:
        bag = tmp / out.name  # the storage file is named after the bag folder
        try:
            counts = _write_bag(run, bag)
        except OSError as exc:
            raise CliError(f"{out}: cannot write the bag: {exc.strerror or exc}") from None
        try:
            os.replace(bag, out)  # onto a missing or empty folder
        except OSError as exc:
            raise CliError(f"{out}: cannot move the bag into place: {exc.strerror or exc}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    size = sum(f.stat().st_size for f in out.iterdir() if f.is_file())
    return {"path": str(out), "messages": counts, "bytes": size}


def cmd_export(args) -> int:
    from viscover.tools.fileio import CliError
    from viscover.tools.log_cli import _load

    if not args.rosbag2:
        raise CliError("nothing to export to: give --rosbag2 DIR")
    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise CliError("--rosbag2 needs the rosbags package: pip install 'viscover[ros]'") from None
    run = _load(args.mcap)
    if not run.ticks:
        raise CliError(f"{args.mcap}: the run has no tick to export")
    rep = export_rosbag2(run, args.rosbag2)
    n = sum(rep["messages"].values())
    print(f"wrote {rep['path']}: rosbag2 (MCAP, CDR), {n} messages on "
          f"{len(rep['messages'])} topics, {len(run.ticks)} ticks, {rep['bytes']} bytes",
          file=sys.stdout)
    return 0


def add_commands(sub) -> None:
    from viscover.control import cliargs as ca

    e = sub.add_parser("export", help="convert a recorded run for other tools (ROS 2 bag)",
                       description="Convert a run's MCAP: --rosbag2 DIR writes a rosbag2 bag "
                                   "(MCAP storage, CDR) with the agents' poses, their VLVCs as "
                                   "markers and the environment, for ros2 bag, RViz, Foxglove.")
    e.add_argument("mcap", metavar="RUN.mcap", type=ca.InputFile(what="MCAP"))
    e.add_argument("--rosbag2", metavar="DIR", type=ca.OutputDir(parents=False, empty=True),
                   help="the bag folder to create (must not exist, or be empty; its parent "
                        "must exist)")
    e.set_defaults(func=cmd_export)
