"""ROS outputs of a run: a ROS1 bag with the trajectories (`nav_msgs/Path`) and the map
(`sensor_msgs/PointCloud2`), so RViz or Foxglove can replay what the original system published live.

Written with rosbags directly (mapping does not import the application's bag helpers).
"""

from __future__ import annotations

import logging
import os

import numpy as np

from frontend.geometry import R_to_quat_xyzw
from frontend.io import atomic_path

log = logging.getLogger(__name__)

PATH_TOPIC = "/forest_slam/path_{name}"
MAP_TOPIC = "/forest_slam/map"
PATH_TYPE = "nav_msgs/msg/Path"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC)


def _ns(t: float) -> int:
    return max(int(round(float(t) * 1e9)), 0)


def _header(ts, stamp: float, frame_id: str, seq: int = 0):
    T = ts.types
    ns = _ns(stamp)
    return T["std_msgs/msg/Header"](seq=seq, stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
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


def write_slam_bag(path: str | os.PathLike, trajectories: dict[str, tuple[np.ndarray, np.ndarray]],
                   map_points: np.ndarray | None, map_colors: np.ndarray | None = None, *,
                   frame_id: str = "world", path_snapshots: int = 1, map_stamp: float | None = None) -> dict[str, int]:
    """Write a ROS1 bag: per trajectory `name` -> (stamps (N,), poses T_w_x (N,4,4)) a latched
    `nav_msgs/Path` on `/forest_slam/path_<name>` (`path_snapshots` growing paths, the last one
    complete) and the map as one latched `sensor_msgs/PointCloud2` on `/forest_slam/map` at the
    end of the run. Written atomically. Returns the message count per topic.
    """
    from rosbags.rosbag1 import Writer

    ts = _typestore()
    counts: dict[str, int] = {}
    end = 0.0
    for stamps, _ in trajectories.values():
        if len(stamps):
            end = max(end, float(np.max(stamps)))
    if map_stamp is not None:
        end = float(map_stamp)
    with atomic_path(path) as tmp:
        with Writer(tmp) as w:
            for name, (stamps, poses) in trajectories.items():
                stamps = np.asarray(stamps, float).reshape(-1)
                poses = np.asarray(poses, float).reshape(-1, 4, 4)
                if len(stamps) != len(poses):
                    raise ValueError(f"trajectory {name}: {len(stamps)} stamps but {len(poses)} poses")
                topic = PATH_TOPIC.format(name=name)
                conn = w.add_connection(topic, PATH_TYPE, typestore=ts, latching=1, callerid="/forest_slam")
                n = len(stamps)
                k = max(1, min(int(path_snapshots), n)) if n else 1
                ends = np.unique(np.linspace(0, n, k + 1).round().astype(int)[1:]) if n else np.array([0])
                for seq, e in enumerate(ends):
                    msg = path_msg(ts, stamps[:e], poses[:e], frame_id, seq)
                    t = stamps[e - 1] if e > 0 else end
                    w.write(conn, _ns(t), ts.serialize_ros1(msg, PATH_TYPE))
                counts[topic] = len(ends)
            if map_points is not None:
                conn = w.add_connection(MAP_TOPIC, CLOUD_TYPE, typestore=ts, latching=1, callerid="/forest_slam")
                msg = pointcloud2_msg(ts, map_points, map_colors, frame_id, end)
                w.write(conn, _ns(end), ts.serialize_ros1(msg, CLOUD_TYPE))
                counts[MAP_TOPIC] = 1
    log.info("wrote %s: %s", path, ", ".join(f"{k} x{v}" for k, v in counts.items()))
    return counts
