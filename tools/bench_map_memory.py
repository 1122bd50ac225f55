"""Benchmark: memory and time of map building (MapBuilder) for many synthetic keyframes.

    .venv/bin/python tools/bench_map_memory.py --keyframes 400 --points 20000
    .venv/bin/python tools/bench_map_memory.py --keyframes 400 --source disparity   # 480x300 images (scale 0.5)

`points`: each keyframe gets `--points` random points in its camera frustum (1-12 m), voxelised at
insertion like `keyframe_cloud` does; `disparity`: each keyframe cloud comes from `keyframe_cloud`
on a synthetic 480x300 disparity (ground plane + trunks). Keyframes lie on a 30 m circle, so
views overlap as in a loop. Prints RSS after the imports, after the insertions, after fusion,
and the process peak (ru_maxrss).
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--keyframes", type=int, default=400)
    ap.add_argument("--points", type=int, default=20000, help="points per keyframe before voxelisation (source=points)")
    ap.add_argument("--source", choices=["points", "disparity"], default="points")
    ap.add_argument("--voxel", type=float, default=0.05)
    args = ap.parse_args()

    from frontend.geometry import make_T
    from frontend.types import DenseCloud, StereoCamera
    from mapping.cloud import cap_points, keyframe_cloud
    from mapping.config import MappingConfig
    from mapping.fusion import MapBuilder
    from mapping.voxel import voxel_downsample
    from scipy.spatial.transform import Rotation

    cfg = MappingConfig(voxel_size=args.voxel, keyframe_voxel_size=args.voxel)
    rng = np.random.default_rng(0)
    cam = StereoCamera(321.5, 321.0, 229.8, 154.0, 0.2537, 480, 300)
    print(f"after imports: RSS {rss_mb():.0f} MB")

    def pose(k: int) -> np.ndarray:   # cameras on a 30 m circle in the x-z plane, looking along the tangent
        a = 2 * np.pi * k / args.keyframes
        R = Rotation.from_euler("y", -a).as_matrix()
        return make_T(R, [15 * np.cos(a) - 15, 0.0, 15 * np.sin(a)])

    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    mb = MapBuilder(cfg)
    poses = {}
    t0 = time.perf_counter()
    n_raw = 0
    for k in range(args.keyframes):
        if args.source == "points":
            z = rng.uniform(1.0, 12.0, args.points)
            uv = rng.uniform([0, 0], [cam.width, cam.height], (args.points, 2))
            pts = np.c_[(uv[:, 0] - cam.cx) / cam.fx * z, (uv[:, 1] - cam.cy) / cam.fy * z, z]
            col = rng.integers(0, 256, (args.points, 3), dtype=np.uint8)
            p, c = voxel_downsample(pts, col, cfg.keyframe_voxel_size)
            p, c = cap_points(p, c, cfg.max_points_per_keyframe)
            cloud = DenseCloud(p, c)
            n_raw += args.points
        else:
            # ground 1.2 m below the camera, plus vertical trunks at random distances
            with np.errstate(divide="ignore"):
                disp = (cam.fy * cam.baseline / 1.2 * (vv - cam.cy) / cam.fy).astype(np.float32)
            disp[vv <= cam.cy + 2] = np.nan
            for _ in range(12):
                zt = rng.uniform(2, 12)
                u0 = rng.uniform(0, cam.width)
                half = 0.15 * cam.fx / zt
                m = np.abs(uu - u0) < half
                d = cam.fx * cam.baseline / zt
                disp[m & ~(disp > d)] = d
            img = rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8)
            cloud = keyframe_cloud(img, disp, cam, cfg)
            n_raw += int(np.isfinite(disp[::cfg.pixel_stride, ::cfg.pixel_stride]).sum())
        mb.add(k, cloud)
        poses[k] = pose(k)
    t_add = time.perf_counter() - t0
    print(f"{args.keyframes} keyframes ({args.source}): {n_raw} raw points -> {mb.n_points} stored "
          f"({mb.nbytes / 2**20:.1f} MB of arrays), {t_add:.1f} s; RSS {rss_mb():.0f} MB, peak {peak_mb():.0f} MB")
    t0 = time.perf_counter()
    pcd = mb.fuse(poses)
    t_fuse = time.perf_counter() - t0
    print(f"fused map: {len(pcd.points)} points in {t_fuse:.1f} s; RSS {rss_mb():.0f} MB, peak {peak_mb():.0f} MB")


if __name__ == "__main__":
    main()
