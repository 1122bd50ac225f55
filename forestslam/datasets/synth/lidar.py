"""A VLP16-like spinning LiDAR for the synthetic forest, ray cast against the world mesh.

16 lasers from -15 to +15 degrees elevation (2 degree steps), one revolution per sweep at
`rate_hz`, every `azimuth_step_deg` a column of 16 firings. The rig keeps moving during a sweep,
so each column is cast from the LiDAR pose at its own firing time and its points are given in
the LiDAR frame of that instant, as a real sensor reports them: a scan taken while moving is
skewed, and putting it into the world needs the pose at each point's time (de-skewing).

Each sweep is one `sensor_msgs/PointCloud2` in the velodyne_pointcloud layout (x y z intensity
float32, ring uint16, time float32 = seconds after the header stamp, which is the sweep start).
The LiDAR frame is the Velodyne one (x forward, y left, z up); it sits on a mast above the body.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from forestslam.datasets.bagio import POINTCLOUD2_TYPE, pointcloud2_msg
from forestslam.datasets.synth import scene as sc
from forestslam.datasets.synth.path import body_poses, speed_profile
from forestslam.datasets.synth.world import CAMERA_HEIGHT_M, START_STAMP_S
from frontend.geometry import inv_T, make_T

LIDAR_TOPIC = "/velodyne_points"       # as in BotanicGarden's bags
LIDAR_FRAME = "velodyne"

#: Reflectance (0..1) of each material as the laser sees it (near infrared: foliage is bright).
_REFLECTANCE = {sc.GROUND: 0.25, sc.BARK: 0.35, sc.BUSH: 0.55, sc.CROWN: 0.6, sc.LOG: 0.3, sc.ROCK: 0.4}


def _T_body_lidar() -> np.ndarray:
    """The LiDAR on a mast 0.45 m above the body origin, slightly yawed and pitched (1.5 and 0.5
    degrees), so that a wrong or ignored extrinsic shows in the map."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("zyx", [1.5, 0.5, 0.0], degrees=True).as_matrix()
    return make_T(R, [0.05, 0.0, 0.45])


@dataclass(frozen=True)
class LidarSpec:
    """What the simulated sensor does (VLP16 figures from its data sheet)."""

    rings: int = 16
    elevation_min_deg: float = -15.0
    elevation_max_deg: float = 15.0
    rate_hz: float = 10.0                 # revolutions per second: one sweep per camera frame
    azimuth_step_deg: float = 0.2         # VLP16 at 10 Hz: 1800 columns a revolution
    range_noise_m: float = 0.025          # Gaussian range noise (data sheet: +-3 cm accuracy)
    range_quantum_m: float = 0.002        # VLP16 range resolution
    min_range_m: float = 0.5
    max_range_m: float = 100.0

    @property
    def columns(self) -> int:
        return int(round(360.0 / self.azimuth_step_deg))

    def directions(self) -> np.ndarray:
        """(columns, rings, 3) unit directions in the LiDAR frame; columns in firing order
        (clockwise seen from above, starting behind the sensor), rings from the lowest laser."""
        el = np.radians(np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.rings))
        az = np.pi - np.arange(self.columns) * (2.0 * np.pi / self.columns)
        ce, se = np.cos(el), np.sin(el)
        return np.stack([np.outer(np.cos(az), ce), np.outer(np.sin(az), ce),
                         np.broadcast_to(se, (self.columns, self.rings))], axis=-1)

    def column_times(self) -> np.ndarray:
        """(columns,) firing time of each column after the sweep start, seconds."""
        return np.arange(self.columns) / (self.columns * self.rate_hz)


@dataclass
class LidarSweep:
    """One simulated sweep: points in the LiDAR frame at their firing times."""

    stamp: float                 # sweep start (header stamp), seconds
    points_l: np.ndarray         # (N,3) float32, LiDAR frame at each point's time
    intensity: np.ndarray        # (N,) float32, 0..255
    ring: np.ndarray             # (N,) uint16, 0 = lowest laser
    time: np.ndarray             # (N,) float32 seconds after `stamp`


class SyntheticLidar:
    """Sweeps of the LiDAR riding on the robot of a `ForestWorld` (deterministic per sweep index).

    `still_s` and `speed` must be those the world was built with: the LiDAR pose at any time is
    computed from the same path, speed profile and terrain as the world's ground truth."""

    def __init__(self, world, still_s: float, speed: float = 1.0, spec: LidarSpec | None = None,
                 T_body_lidar: np.ndarray | None = None, nthreads: int = 0) -> None:
        self.world = world
        self.spec = spec or LidarSpec()
        self.T_body_lidar = _T_body_lidar() if T_body_lidar is None else np.asarray(T_body_lidar, float)
        self._still_s, self._speed = float(still_s), float(speed)
        self._body_h = CAMERA_HEIGHT_M - world.calibration.T_body_cam[2, 3]
        self._dirs = self.spec.directions()
        self._times = self.spec.column_times()
        self._nthreads = nthreads
        self._rc = None
        period = 1.0 / self.spec.rate_hz
        span = float(world.stamps[-1] - world.stamps[0])
        n = int(np.floor(span / period + 1e-9))           # whole sweeps within the image stamps
        self.stamps = world.stamps[0] + period * np.arange(n)

    @property
    def T_cam_lidar(self) -> np.ndarray:
        """The LiDAR frame in the left (raw) camera frame, as the calibration file gives it."""
        return inv_T(self.world.calibration.T_body_cam) @ self.T_body_lidar

    def __len__(self) -> int:
        return len(self.stamps)

    def T_w_lidar(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) LiDAR poses at times `t` (seconds, the world's stamps)."""
        s = speed_profile(np.asarray(t, float) - START_STAMP_S, self._still_s, self._speed)
        return body_poses(self.world.path, s, self.world.terrain, self._body_h) @ self.T_body_lidar

    def sweep(self, k: int) -> LidarSweep:
        """Sweep `k`: every column cast from the LiDAR pose at its firing time, range noise added,
        points beyond the range limits or without a hit dropped."""
        import open3d as o3d

        if self._rc is None:
            self._rc = self.world.scene.raycasting_scene(self._nthreads)
        spec = self.spec
        T = self.T_w_lidar(self.stamps[k] + self._times)                       # (C,4,4)
        d_w = np.einsum("cab,crb->cra", T[:, :3, :3], self._dirs)              # (C,R,3)
        o_w = np.broadcast_to(T[:, None, :3, 3], d_w.shape)
        rays = np.concatenate([o_w, d_w], axis=-1).reshape(-1, 6).astype(np.float32)
        res = self._rc.cast_rays(o3d.core.Tensor.from_numpy(rays))
        r_true = res["t_hit"].numpy().astype(np.float64)
        rng = np.random.default_rng([self.world.seed, 8, int(k)])
        r = r_true + rng.standard_normal(len(r_true)) * spec.range_noise_m
        r = np.round(r / spec.range_quantum_m) * spec.range_quantum_m
        keep = np.isfinite(r_true) & (r >= spec.min_range_m) & (r <= spec.max_range_m)
        d_l = self._dirs.reshape(-1, 3)[keep]
        n_w = res["primitive_normals"].numpy()[keep].astype(np.float64)
        cos_inc = np.abs(np.einsum("ij,ij->i", n_w, d_w.reshape(-1, 3)[keep]))
        tri = res["primitive_ids"].numpy()[keep].astype(np.int64)
        refl = np.vectorize(_REFLECTANCE.get, otypes=[float])(self.world.scene.material[tri])
        intensity = np.clip(255.0 * refl * (0.3 + 0.7 * cos_inc), 0.0, 255.0)
        ring = np.broadcast_to(np.arange(spec.rings, dtype=np.uint16), (spec.columns, spec.rings)).reshape(-1)
        times = np.broadcast_to(self._times[:, None], (spec.columns, spec.rings)).reshape(-1)
        return LidarSweep(float(self.stamps[k]), (d_l * r[keep, None]).astype(np.float32),
                          intensity.astype(np.float32), ring[keep].copy(), times[keep].astype(np.float32))

    def messages(self, version: str = "ros1", topic: str = LIDAR_TOPIC):
        """(topic, msgtype, stamp, PointCloud2) of every sweep, in time order (for `write_stereo_bag`)."""
        for k in range(len(self)):
            sw = self.sweep(k)
            fields = {"x": sw.points_l[:, 0], "y": sw.points_l[:, 1], "z": sw.points_l[:, 2],
                      "intensity": sw.intensity, "ring": sw.ring, "time": sw.time}
            yield topic, POINTCLOUD2_TYPE, sw.stamp, pointcloud2_msg(sw.stamp, fields, LIDAR_FRAME,
                                                                    version=version, seq=k)

    def description(self) -> dict:
        """What `<name>.meta.json` says about the LiDAR."""
        s = self.spec
        return {"topic": LIDAR_TOPIC, "frame_id": LIDAR_FRAME, "sweeps": len(self), "rings": s.rings,
                "elevation_deg": [s.elevation_min_deg, s.elevation_max_deg], "rate_hz": s.rate_hz,
                "azimuth_step_deg": s.azimuth_step_deg, "range_noise_m": s.range_noise_m,
                "range_m": [s.min_range_m, s.max_range_m],
                "fields": "x y z intensity (float32), ring (uint16), time (float32, s after the header stamp)",
                "T_body_lidar": [[round(float(x), 12) for x in row] for row in self.T_body_lidar]}
