"""The LiDAR map: spinning-LiDAR sweeps (`sensor_msgs/PointCloud2`, e.g. BotanicGarden's VLP16 on
`/velodyne_points`) de-skewed with a trajectory and fused into the voxel map.

A sweep's points are in the LiDAR frame at their own firing times (a per-point time field), so a
sweep taken while moving is skewed; `deskew_scan` puts each point into the world with the pose
interpolated at its time, `T_w_c(t) @ T_cam_lidar`. `LidarMapper` does that for every sweep and
several trajectories at once (one pass over the bag gives the optimised and the odometry-only
maps). Which sweeps a run has, and checking the topic and the extrinsic, is the pipeline's business.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from frontend.geometry import interpolate_poses, transform_points
from frontend.types import DenseCloud
from mapping.cloud import cap_points, empty_cloud
from mapping.config import MappingConfig
from mapping.voxel import VoxelAccumulator, voxel_downsample

log = logging.getLogger(__name__)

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


@dataclass
class LidarScan:
    """One sweep as the sensor gave it: points in the LiDAR frame, each at its own time."""

    stamp: float                         # header stamp, seconds
    points_l: np.ndarray                 # (N,3) float64, LiDAR frame
    times: np.ndarray                    # (N,) float64 absolute time of each point, seconds
    intensity: np.ndarray | None = None  # (N,) float64, when the cloud has an intensity field
    per_point_times: bool = True         # False: the cloud has no time field (all points at `stamp`)


def scan_from_msg(msg) -> LidarScan:
    """A `LidarScan` from a PointCloud2 message: `time` (float seconds after the header stamp, the
    velodyne_pointcloud convention; negative when the stamp is the sweep end) or `t` (integer
    nanoseconds after it, Ouster's); without either every point is at the header stamp."""
    xyz, extra = pointcloud2_fields(msg)
    stamp = float(msg.header.stamp.sec) + 1e-9 * float(msg.header.stamp.nanosec)
    if "time" in extra:
        times, per_point = stamp + extra["time"].astype(np.float64), True
    elif "t" in extra:
        times, per_point = stamp + 1e-9 * extra["t"].astype(np.float64), True
    else:
        times, per_point = np.full(len(xyz), stamp), False
    inten = extra.get("intensity")
    return LidarScan(stamp, xyz, times, None if inten is None else inten.astype(np.float64), per_point)


def _in_range(points_l: np.ndarray, cfg: MappingConfig) -> np.ndarray:
    r = np.linalg.norm(points_l, axis=1)
    return (r >= cfg.lidar_min_range_m) & (r <= cfg.lidar_max_range_m)


def _grey(intensity: np.ndarray | None, n: int) -> np.ndarray:
    """(n,3) uint8 grey from intensity scaled to its 99th percentile, or mid grey without one."""
    if intensity is None or len(intensity) != n:
        g = np.full(n, 160, np.uint8)
    else:
        i = np.asarray(intensity, float)
        hi = np.percentile(i, 99) if len(i) else 1.0
        g = np.clip(i / (hi if hi > 0 else 1.0) * 255.0, 0, 255).astype(np.uint8)
    return np.repeat(g[:, None], 3, axis=1)


def lidar_cloud(points_lidar: np.ndarray, T_cam_lidar: np.ndarray, cfg: MappingConfig,
                intensity: np.ndarray | None = None) -> DenseCloud:
    """A camera-frame cloud from one scan taken standing still: points within
    [lidar_min_range_m, lidar_max_range_m] of the sensor, in the camera frame, voxelised at
    `cfg.keyframe_voxel_size`; grey by intensity (scaled to its 99th percentile) or mid grey."""
    p = np.asarray(points_lidar, float).reshape(-1, 3)
    keep = _in_range(p, cfg)
    if not keep.any():
        return empty_cloud()
    col = _grey(None if intensity is None else np.asarray(intensity, float)[keep], int(keep.sum()))
    pts, col = voxel_downsample(transform_points(np.asarray(T_cam_lidar, float), p[keep]), col,
                                cfg.keyframe_voxel_size)
    pts, col = cap_points(pts, col, cfg.max_points_per_keyframe)
    return DenseCloud(pts, col)


def deskew_scan(scan: LidarScan, stamps: np.ndarray, T_w_c: np.ndarray, T_cam_lidar: np.ndarray,
                cfg: MappingConfig) -> tuple[np.ndarray, np.ndarray]:
    """The sweep's points in the world, each moved by the camera pose interpolated at its own time
    (`T_w_c` (N,4,4) at `stamps` (N,)) and `T_cam_lidar`: ((M,3) float64 points, (M,3) uint8 grey).
    Points outside the range limits, or whose time the trajectory does not cover, are left out."""
    keep = _in_range(scan.points_l, cfg)
    if len(stamps):
        keep &= (scan.times >= stamps[0]) & (scan.times <= stamps[-1])
    else:
        keep[:] = False
    if not keep.any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    p, t = scan.points_l[keep], scan.times[keep]
    col = _grey(None if scan.intensity is None else scan.intensity[keep], len(p))
    u, inv = np.unique(t, return_inverse=True)           # a column of lasers fires at one time
    P, _ = interpolate_poses(stamps, T_w_c, u)
    T = P @ np.asarray(T_cam_lidar, float)
    pw = np.einsum("nab,nb->na", T[inv, :3, :3], p) + T[inv, :3, 3]
    return pw, col


@dataclass
class LidarStats:
    """What the last `LidarMapper.accumulate` did."""

    scans: int = 0
    scans_without_times: int = 0
    points_in: int = 0
    points_used: dict[str, int] = field(default_factory=dict)


class LidarMapper:
    """LiDAR sweeps in, one voxel accumulator per trajectory out (then `mapping.fusion.finish_map`).

    `T_cam_lidar`: the LiDAR frame in the frame the trajectories' poses describe (the raw left
    camera for a run's trajectories)."""

    def __init__(self, cfg: MappingConfig, T_cam_lidar: np.ndarray) -> None:
        self.cfg = cfg
        self.T_cam_lidar = np.asarray(T_cam_lidar, float)
        self.stats = LidarStats()

    def accumulate(self, scans: Iterable[LidarScan], trajectories: dict[str, tuple[np.ndarray, np.ndarray]],
                   accumulators: dict[str, VoxelAccumulator] | None = None) -> dict[str, VoxelAccumulator]:
        """Every sweep de-skewed with each trajectory ((stamps, T_w_c) by name) and added to that
        trajectory's accumulator (new ones at `cfg.voxel_size` unless given, e.g. holding the stereo
        clouds for `mapping.source: both`)."""
        from mapping.fusion import ChunkedAdd

        accs = dict(accumulators or {})
        for name in trajectories:
            accs.setdefault(name, VoxelAccumulator(self.cfg.voxel_size))
        adds = {name: ChunkedAdd(accs[name], self.cfg.fusion_chunk_points) for name in trajectories}
        st = LidarStats(points_used={name: 0 for name in trajectories})
        for scan in scans:
            st.scans += 1
            st.scans_without_times += int(not scan.per_point_times)
            st.points_in += len(scan.points_l)
            for name, (stamps, poses) in trajectories.items():
                pw, col = deskew_scan(scan, stamps, poses, self.T_cam_lidar, self.cfg)
                adds[name].add(pw, col)
                st.points_used[name] += len(pw)
        for a in adds.values():
            a.flush()
        if st.scans_without_times:
            log.warning("LiDAR: %d of %d sweeps have no per-point time field (time or t): not de-skewed",
                        st.scans_without_times, st.scans)
        log.info("LiDAR map: %d sweeps, %d points; used %s", st.scans, st.points_in,
                 ", ".join(f"{k} {v}" for k, v in st.points_used.items()))
        self.stats = st
        return accs


@dataclass
class ScaleFromLidar:
    """The metric scale of a scale-free (monocular) trajectory, measured by registering sweeps."""

    poses: np.ndarray                # (N,4,4) the trajectory with metric steps
    pairs: int                       # sweep pairs registered
    pairs_used: int                  # of them, those that moved enough and registered well
    scale_median: float              # metres per trajectory unit (median over the pairs used)


def _sweep_cloud(scan: LidarScan, cfg: MappingConfig, voxel_m: float, max_range_m: float):
    """A sweep as a small Open3D cloud with normals (LiDAR frame, within the range limits and
    `max_range_m`, voxelised)."""
    import open3d as o3d

    p = scan.points_l[_in_range(scan.points_l, cfg) & (np.linalg.norm(scan.points_l, axis=1) <= max_range_m)]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel_m, max_nn=20))
    return pcd, float(np.median(scan.times)) if len(scan.times) else scan.stamp


def scale_from_lidar(scans: Iterable[LidarScan], stamps: np.ndarray, T_w_c: np.ndarray, T_cam_lidar: np.ndarray,
                     cfg: MappingConfig, *, gap: int = 3, voxel_m: float = 0.08, min_motion_m: float = 0.05,
                     min_fitness: float = 0.5, max_range_m: float = 8.0) -> ScaleFromLidar:
    """Give a scale-free trajectory (`T_w_c` at `stamps`, e.g. monocular odometry with unit steps)
    metric steps: sweep k is registered to sweep k - `gap` (point-to-plane ICP, started from the
    trajectory's relative pose at the scale measured so far); the camera displacement it measures
    over the trajectory's over the same interval is a local scale; the scales (median of 5) are
    interpolated at each step of the trajectory, whose rotations are kept. Only points within
    `max_range_m` are registered: farther ones lie on rings a metre or more apart, whose normals are
    wrong, and pull the registration towards no motion (from the true motion, 23 % short with 14 m
    on the synthetic forest, 3 % with 7 m). Pairs that moved less than `min_motion_m` or register
    with a fitness below `min_fitness` are left out; with none left the trajectory is returned as it was."""
    import open3d as o3d

    T_cl = np.asarray(T_cam_lidar, float)
    T_lc = np.linalg.inv(T_cl)
    reg = o3d.pipelines.registration
    recent: list = []
    t_mid, ratio, n_pairs = [], [], 0
    for scan in scans:
        recent.append(_sweep_cloud(scan, cfg, voxel_m, max_range_m))
        if len(recent) <= gap:
            continue
        (tgt, ta), (src, tb) = recent.pop(0), recent[-1]
        n_pairs += 1
        P, inside = interpolate_poses(stamps, T_w_c, np.array([ta, tb]))
        if not inside.all():
            continue
        rel = np.linalg.inv(P[0]) @ P[1]
        rel[:3, 3] *= np.median(ratio) if ratio else 0.0     # the scale so far (none: start at rest)
        init = T_lc @ rel @ T_cl
        res = reg.registration_icp(src, tgt, 4 * voxel_m, init, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=50))
        d_metric = float(np.linalg.norm((T_cl @ res.transformation @ T_lc)[:3, 3]))
        d_traj = float(np.linalg.norm(P[1, :3, 3] - P[0, :3, 3]))
        if res.fitness >= min_fitness and d_metric >= min_motion_m and d_traj > 1e-9:
            t_mid.append(0.5 * (ta + tb))
            ratio.append(d_metric / d_traj)
    out = np.array(T_w_c, float, copy=True)
    if not ratio:
        log.warning("LiDAR scale: none of %d sweep pairs registered with enough motion; trajectory left unscaled",
                    n_pairs)
        return ScaleFromLidar(out, n_pairs, 0, float("nan"))
    r = np.asarray(ratio)
    smooth = np.array([np.median(r[max(0, i - 2):i + 3]) for i in range(len(r))])
    steps = np.diff(out[:, :3, 3], axis=0)
    s = np.interp(0.5 * (stamps[1:] + stamps[:-1]), np.asarray(t_mid), smooth)
    out[1:, :3, 3] = out[0, :3, 3] + np.cumsum(steps * s[:, None], axis=0)
    log.info("LiDAR scale: %d of %d sweep pairs, median %.4f m per trajectory unit", len(r), n_pairs, np.median(r))
    return ScaleFromLidar(out, n_pairs, len(r), float(np.median(r)))
