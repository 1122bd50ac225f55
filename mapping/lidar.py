"""LiDAR scans as keyframe clouds (monocular mode has no stereo depth): decode a
`sensor_msgs/PointCloud2`, move it into the camera frame with `T_cam_lidar`, range-limit, voxelise.

Which scan belongs to which keyframe (nearest stamp) is the pipeline's business; a bag without
the LiDAR topic is reported there.
"""

from __future__ import annotations

import numpy as np

from frontend.geometry import transform_points
from frontend.types import DenseCloud
from mapping.cloud import cap_points, empty_cloud
from mapping.config import MappingConfig
from mapping.voxel import voxel_downsample

# sensor_msgs/PointField datatypes -> numpy
_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud2_fields(msg) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(N,3) float64 x y z (non-finite rows dropped) and the other scalar fields of a PointCloud2 message."""
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _PF_DTYPES or f.count != 1:
            continue
        names.append(f.name)
        formats.append(endian + _PF_DTYPES[f.datatype])
        offsets.append(f.offset)
    for need in ("x", "y", "z"):
        if need not in names:
            raise ValueError(f"PointCloud2 has no '{need}' field (fields: {[f.name for f in msg.fields]})")
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    n = int(msg.width) * int(msg.height)
    raw = np.asarray(msg.data, dtype=np.uint8)
    if msg.height > 1 and msg.row_step != msg.width * msg.point_step:  # padded rows
        raw = raw.reshape(msg.height, msg.row_step)[:, : msg.width * msg.point_step].reshape(-1)
    rec = np.frombuffer(raw.tobytes()[: n * msg.point_step], dtype=dt, count=n)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    ok = np.isfinite(xyz).all(axis=1)
    extra = {k: np.asarray(rec[k])[ok] for k in names if k not in ("x", "y", "z")}
    return xyz[ok], extra


def lidar_cloud(points_lidar: np.ndarray, T_cam_lidar: np.ndarray, cfg: MappingConfig,
                intensity: np.ndarray | None = None) -> DenseCloud:
    """A keyframe cloud from one scan: points within [lidar_min_range_m, lidar_max_range_m] of the
    sensor, in the camera frame, voxelised at `cfg.keyframe_voxel_size`; grey by intensity
    (scaled to its 99th percentile) or mid grey."""
    p = np.asarray(points_lidar, float).reshape(-1, 3)
    r = np.linalg.norm(p, axis=1)
    keep = (r >= cfg.lidar_min_range_m) & (r <= cfg.lidar_max_range_m)
    if not keep.any():
        return empty_cloud()
    p = p[keep]
    if intensity is not None and len(intensity) == len(keep):
        i = np.asarray(intensity, float)[keep]
        hi = np.percentile(i, 99) if len(i) else 1.0
        g = np.clip(i / (hi if hi > 0 else 1.0) * 255.0, 0, 255).astype(np.uint8)
    else:
        g = np.full(len(p), 160, np.uint8)
    col = np.repeat(g[:, None], 3, axis=1)
    pts, col = voxel_downsample(transform_points(np.asarray(T_cam_lidar, float), p), col, cfg.keyframe_voxel_size)
    pts, col = cap_points(pts, col, cfg.max_points_per_keyframe)
    return DenseCloud(pts, col)
