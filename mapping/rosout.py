"""ROS outputs of a run: a bag with the trajectories (`nav_msgs/Path`) and the map
(`sensor_msgs/PointCloud2`), so RViz or Foxglove can replay what the original system published live.

Formats (`mapping.bag_format`): `ros1` (a `.bag` file), `ros2-sqlite3` and `mcap` (a ROS 2 bag
folder, rosbag2 metadata version 8, with a `.db3` or `.mcap` file). Written with rosbags directly
(mapping does not import the application's bag helpers).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from frontend.geometry import R_to_quat_xyzw
from frontend.io import atomic_path

log = logging.getLogger(__name__)

PATH_TOPIC = "/forest_slam/path_{name}"
MAP_TOPIC = "/forest_slam/map"
PATH_TYPE = "nav_msgs/msg/Path"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32
BAG_FORMATS = ("ros1", "ros2-sqlite3", "mcap")
ROS2_BAG_VERSION = 8          # rosbag2 metadata version (rosbags writes 8 or 9; 8 is read by Iron and later)


def bag_name(fmt: str) -> str:
    """The run folder's name of the bag: `slam.bag` (ROS1 file) or `slam_bag` (ROS 2 bag folder)."""
    return "slam.bag" if fmt == "ros1" else "slam_bag"


def _typestore(fmt: str = "ros1"):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)


def _ns(t: float) -> int:
    return max(int(round(float(t) * 1e9)), 0)


def _header(ts, stamp: float, frame_id: str, seq: int = 0):
    T = ts.types
    ns = _ns(stamp)
    Header = T["std_msgs/msg/Header"]
    extra = {"seq": seq} if "seq" in Header.__dataclass_fields__ else {}   # ROS 2 headers have no seq
    return Header(**extra, stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                  frame_id=frame_id)


def path_msg(ts, stamps: np.ndarray, poses: np.ndarray, frame_id: str, seq: int = 0):
    """nav_msgs/Path of the poses T_w_x (N,4,4) at `stamps` (N,), header at the last stamp."""
    T = ts.types
    Pose, Point, Quat, PoseStamped = (T["geometry_msgs/msg/Pose"], T["geometry_msgs/msg/Point"],
                                      T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/PoseStamped"])
    out = []
    for i, (t, P) in enumerate(zip(stamps, poses)):
        q = R_to_quat_xyzw(P[:3, :3])
        out.append(PoseStamped(header=_header(ts, t, frame_id, i),
                               pose=Pose(position=Point(x=float(P[0, 3]), y=float(P[1, 3]), z=float(P[2, 3])),
                                         orientation=Quat(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))))
    last = float(stamps[-1]) if len(stamps) else 0.0
    return T[PATH_TYPE](header=_header(ts, last, frame_id, seq), poses=out)


def pack_rgb(colors: np.ndarray) -> np.ndarray:
    """(N,3) uint8 RGB to the PCL convention: 0x00RRGGBB as uint32 bits viewed as float32."""
    c = np.asarray(colors, dtype=np.uint32).reshape(-1, 3)
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)


def pointcloud2_msg(ts, points: np.ndarray, colors: np.ndarray | None, frame_id: str, stamp: float):
    """sensor_msgs/PointCloud2 with fields x y z rgb (float32, rgb packed), unorganised (height 1)."""
    T = ts.types
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(pts)
    rec = np.empty(n, dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")]))
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["rgb"] = pack_rgb(colors if colors is not None else np.full((n, 3), 255, np.uint8))
    PF = T["sensor_msgs/msg/PointField"]
    fields = [PF(name=name, offset=4 * i, datatype=_FLOAT32, count=1) for i, name in enumerate(("x", "y", "z", "rgb"))]
    return T[CLOUD_TYPE](header=_header(ts, stamp, frame_id), height=1, width=n, fields=fields, is_bigendian=False,
                         point_step=16, row_step=16 * n, data=rec.view(np.uint8).reshape(-1), is_dense=True)


class _BagOut:
    """One writer API over rosbags' ROS1 and ROS 2 writers: `add(topic, type, latched)`, `write`."""

    def __init__(self, path, fmt: str):
        if fmt not in BAG_FORMATS:
            raise ValueError(f"bag format {fmt!r}: expected one of {', '.join(BAG_FORMATS)}")
        self.fmt = fmt
        self.ts = _typestore(fmt)
        if fmt == "ros1":
            from rosbags.rosbag1 import Writer

            self.w = Writer(path)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer(path, version=ROS2_BAG_VERSION, storage_plugin=plugin)

    def __enter__(self):
        self.w.open()
        return self

    def __exit__(self, *exc):
        self.w.close()

    def add(self, topic: str, msgtype: str, latched: bool):
        if self.fmt == "ros1":
            return self.w.add_connection(topic, msgtype, typestore=self.ts, latching=int(latched),
                                         callerid="/forest_slam")
        return self.w.add_connection(topic, msgtype, typestore=self.ts,
                                     offered_qos_profiles=[_latched_qos()] if latched else [])

    def write(self, conn, stamp_ns: int, msg, msgtype: str) -> None:
        data = self.ts.serialize_ros1(msg, msgtype) if self.fmt == "ros1" else self.ts.serialize_cdr(msg, msgtype)
        self.w.write(conn, stamp_ns, data)


def _latched_qos():
    """The QoS of a latched ROS 2 topic (reliable, transient local, keep last 1)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=never, lifespan=never,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=never,
               avoid_ros_namespace_conventions=False)


@contextlib.contextmanager
def _atomic_bag(path: Path, fmt: str):
    """A temporary path to write the bag at, renamed onto `path` on success. A ROS 2 bag folder is
    written under its final name inside a temporary folder, since its storage file is named after it."""
    if fmt == "ros1":
        with atomic_path(path) as tmp:
            yield tmp
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_parent = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp_parent / path.name
        if path.is_dir():
            shutil.rmtree(path)
        os.replace(tmp_parent / path.name, path)
    finally:
        shutil.rmtree(tmp_parent, ignore_errors=True)


def write_slam_bag(path: str | os.PathLike, trajectories: dict[str, tuple[np.ndarray, np.ndarray]],
                   map_points: np.ndarray | None, map_colors: np.ndarray | None = None, *,
                   frame_id: str = "world", path_snapshots: int = 1, map_stamp: float | None = None,
                   fmt: str = "ros1") -> dict[str, int]:
    """Write a bag (`fmt` one of BAG_FORMATS; a ROS 2 bag is a folder): per trajectory `name` ->
    (stamps (N,), poses T_w_x (N,4,4)) a latched `nav_msgs/Path` on `/forest_slam/path_<name>` (`path_snapshots` growing paths, the last one
    complete) and the map as one latched `sensor_msgs/PointCloud2` on `/forest_slam/map` at the
    end of the run. Written atomically. Returns the message count per topic.
    """
    counts: dict[str, int] = {}
    end = 0.0
    for stamps, _ in trajectories.values():
        if len(stamps):
            end = max(end, float(np.max(stamps)))
    if map_stamp is not None:
        end = float(map_stamp)
    with _atomic_bag(Path(path), fmt) as tmp:
        with _BagOut(tmp, fmt) as w:
            ts = w.ts
            for name, (stamps, poses) in trajectories.items():
                stamps = np.asarray(stamps, float).reshape(-1)
                poses = np.asarray(poses, float).reshape(-1, 4, 4)
                if len(stamps) != len(poses):
                    raise ValueError(f"trajectory {name}: {len(stamps)} stamps but {len(poses)} poses")
                topic = PATH_TOPIC.format(name=name)
                conn = w.add(topic, PATH_TYPE, latched=True)
                n = len(stamps)
                k = max(1, min(int(path_snapshots), n)) if n else 1
                ends = np.unique(np.linspace(0, n, k + 1).round().astype(int)[1:]) if n else np.array([0])
                for seq, e in enumerate(ends):
                    msg = path_msg(ts, stamps[:e], poses[:e], frame_id, seq)
                    t = stamps[e - 1] if e > 0 else end
                    w.write(conn, _ns(t), msg, PATH_TYPE)
                counts[topic] = len(ends)
            if map_points is not None:
                conn = w.add(MAP_TOPIC, CLOUD_TYPE, latched=True)
                msg = pointcloud2_msg(ts, map_points, map_colors, frame_id, end)
                w.write(conn, _ns(end), msg, CLOUD_TYPE)
                counts[MAP_TOPIC] = 1
    log.info("wrote %s: %s", path, ", ".join(f"{k} x{v}" for k, v in counts.items()))
    return counts
