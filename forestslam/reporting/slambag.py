"""ROS outputs of a run: a bag with the trajectories (`nav_msgs/Path`) and the map
(`sensor_msgs/PointCloud2`), so RViz or Foxglove can replay what the original system published live.

Formats (`mapping.bag_format`): `ros1` (a `.bag` file), `ros2-sqlite3` and `mcap` (a ROS 2 bag
folder, rosbag2 metadata version 8, with a `.db3` or `.mcap` file). Written with the one bag
writer, `forestslam.datasets.bagio.BagWriter`.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from forestslam.datasets.bagio import BagWriter, header_msg, pose_stamped_msg, typestore_for

log = logging.getLogger(__name__)

PATH_TOPIC = "/forest_slam/path_{name}"
MAP_TOPIC = "/forest_slam/map"
PATH_TYPE = "nav_msgs/msg/Path"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
_FLOAT32 = 7  # sensor_msgs/PointField.FLOAT32
#: mapping.bag_format -> (BagWriter version, storage)
BAG_FORMATS = {"ros1": ("ros1", "sqlite3"), "ros2-sqlite3": ("ros2", "sqlite3"), "mcap": ("ros2", "mcap")}


def bag_name(fmt: str) -> str:
    """The run folder's name of the bag: `slam.bag` (ROS1 file) or `slam_bag` (ROS 2 bag folder)."""
    return "slam.bag" if fmt == "ros1" else "slam_bag"


def path_msg(version: str, stamps: np.ndarray, poses: np.ndarray, frame_id: str, seq: int = 0):
    """nav_msgs/Path of the poses T_w_x (N,4,4) at `stamps` (N,), header at the last stamp."""
    out = [pose_stamped_msg(t, P, frame_id, version=version, seq=i) for i, (t, P) in enumerate(zip(stamps, poses))]
    last = float(stamps[-1]) if len(stamps) else 0.0
    return typestore_for(version).types[PATH_TYPE](header=header_msg(last, frame_id, version, seq), poses=out)


def pack_rgb(colors: np.ndarray) -> np.ndarray:
    """(N,3) uint8 RGB to the PCL convention: 0x00RRGGBB as uint32 bits viewed as float32."""
    c = np.asarray(colors, dtype=np.uint32).reshape(-1, 3)
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)


def pointcloud2_msg(version: str, points: np.ndarray, colors: np.ndarray | None, frame_id: str, stamp: float):
    """sensor_msgs/PointCloud2 with fields x y z rgb (float32, rgb packed), unorganised (height 1)."""
    T = typestore_for(version).types
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(pts)
    rec = np.empty(n, dtype=np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")]))
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["rgb"] = pack_rgb(colors if colors is not None else np.full((n, 3), 255, np.uint8))
    PF = T["sensor_msgs/msg/PointField"]
    fields = [PF(name=name, offset=4 * i, datatype=_FLOAT32, count=1) for i, name in enumerate(("x", "y", "z", "rgb"))]
    return T[CLOUD_TYPE](header=header_msg(stamp, frame_id, version), height=1, width=n, fields=fields, is_bigendian=False,
                         point_step=16, row_step=16 * n, data=rec.view(np.uint8).reshape(-1), is_dense=True)


def write_slam_bag(path: str | os.PathLike, trajectories: dict[str, tuple[np.ndarray, np.ndarray]],
                   map_points: np.ndarray | None, map_colors: np.ndarray | None = None, *,
                   frame_id: str = "world", path_snapshots: int = 1, map_stamp: float | None = None,
                   fmt: str = "ros1") -> dict[str, int]:
    """Write a bag (`fmt` one of BAG_FORMATS; a ROS 2 bag is a folder): per trajectory `name` ->
    (stamps (N,), poses T_w_x (N,4,4)) a latched `nav_msgs/Path` on `/forest_slam/path_<name>` (`path_snapshots` growing paths, the last one
    complete) and the map as one latched `sensor_msgs/PointCloud2` on `/forest_slam/map` at the
    end of the run. Written atomically. Returns the message count per topic.
    """
    end = 0.0
    for stamps, _ in trajectories.values():
        if len(stamps):
            end = max(end, float(np.max(stamps)))
    if map_stamp is not None:
        end = float(map_stamp)
    if fmt not in BAG_FORMATS:
        raise ValueError(f"bag format {fmt!r}: expected one of {', '.join(BAG_FORMATS)}")
    version, storage = BAG_FORMATS[fmt]
    with BagWriter(Path(path), version, storage=storage, callerid="/forest_slam") as w:
        for name, (stamps, poses) in trajectories.items():
            stamps = np.asarray(stamps, float).reshape(-1)
            poses = np.asarray(poses, float).reshape(-1, 4, 4)
            if len(stamps) != len(poses):
                raise ValueError(f"trajectory {name}: {len(stamps)} stamps but {len(poses)} poses")
            topic = PATH_TOPIC.format(name=name)
            n = len(stamps)
            k = max(1, min(int(path_snapshots), n)) if n else 1
            ends = np.unique(np.linspace(0, n, k + 1).round().astype(int)[1:]) if n else np.array([0])
            for seq, e in enumerate(ends):
                msg = path_msg(version, stamps[:e], poses[:e], frame_id, seq)
                w.write(topic, msg, float(stamps[e - 1]) if e > 0 else end, PATH_TYPE, latched=True)
        if map_points is not None:
            msg = pointcloud2_msg(version, map_points, map_colors, frame_id, end)
            w.write(MAP_TOPIC, msg, end, CLOUD_TYPE, latched=True)
        counts = dict(w.counts)
    log.info("wrote %s: %s", path, ", ".join(f"{k} x{v}" for k, v in counts.items()))
    return counts
