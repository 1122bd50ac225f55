"""Compare the two stereo depth sources (SGBM vs left-right keypoint matching) on the synthetic forest.

For a few frames of a synthetic sequence the rectified pair goes through the front end; the depth
each method gives at the left keypoints is compared with the ray-cast depth through the same
sub-pixel keypoint in the rectified left camera. Prints, per front end and method: the share of
keypoints with depth, the median absolute disparity error (px), the median and 90th-percentile
relative depth error, and the share of gross errors (> 5 % in depth), and the same median on the
keypoints both methods have depth for.

    .venv/bin/python tools/eval_stereo_depth.py --frames 8 --features orb+bf aliked+lightglue
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def ray_cast_depth(world, T_w_rect: np.ndarray, K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """z-depth in the rectified left camera through pixels uv (inf where the ray hits nothing)."""
    import open3d as o3d

    d_c = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))])
    rays = np.empty((len(uv), 6), np.float32)
    rays[:, :3] = T_w_rect[:3, 3]
    rays[:, 3:] = d_c @ T_w_rect[:3, :3].T
    t = world._rc.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
    return t.astype(np.float64)     # the ray has z = 1 in the camera, so t is the z-depth


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=8, help="frames evaluated (spread over the sequence)")
    ap.add_argument("--length", type=int, default=400, help="frames of the synthetic sequence")
    ap.add_argument("--trajectory", default="loop")
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--features", nargs="+", default=["orb+bf", "aliked+lightglue"])
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()

    import torch

    torch.set_num_threads(a.threads)
    from forestslam.datasets.synth.world import ForestWorld
    from frontend.config import FeaturesConfig, StereoConfig
    from frontend.features import create_frontend
    from frontend.stereo import StereoMatcher
    from frontend.types import StereoFrame

    world = ForestWorld(a.length, a.trajectory, seed=a.seed, scale=a.scale)
    calib = world.calibration
    cam = calib.rectified_camera
    idx = np.linspace(0, a.length - 1, a.frames + 2).round().astype(int)[1:-1]
    frames = []
    for i in idx:
        L, R = world.render(int(i))
        frames.append((int(i), calib.rectify(StereoFrame(int(i), float(world.stamps[i]), L, R))))
    sgbm = StereoMatcher(StereoConfig(method="sgbm"), cam)
    kps = StereoMatcher(StereoConfig(method="keypoints"), cam)
    print(f"{a.trajectory} seed {a.seed}, {cam.width}x{cam.height}, frames {idx.tolist()}")
    print(f"{'features':18s} {'method':10s} {'with depth':>10s} {'disp px':>8s} {'med rel err':>11s} {'p90':>7s} "
          f"{'>5%':>6s} {'common':>7s} {'ms':>7s}")
    for name in a.features:
        fe = create_frontend(FeaturesConfig(name=name))
        acc = {"sgbm": [], "keypoints": []}
        n_kp = 0
        ms = {"sgbm": 0.0, "keypoints": 0.0}
        for i, fr in frames:
            fl, frr = fe.extract_pair(fr.left, fr.right)
            n_kp += len(fl)
            T_w_rect = world.T_w_cam(i, "left") @ calib.T_left_rectleft
            z_gt = ray_cast_depth(world, T_w_rect, cam.K, fl.keypoints_uv.astype(np.float64))
            t0 = time.perf_counter()
            sp = sgbm.points_from_disparity(fl, sgbm.compute_disparity(fr.left, fr.right))
            ms["sgbm"] += (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            sk = kps.points_from_matches(fl, frr, fe.match(fl, frr))
            ms["keypoints"] += (time.perf_counter() - t0) * 1e3
            both = sp.valid & sk.valid & np.isfinite(z_gt)
            for m, p in (("sgbm", sp), ("keypoints", sk)):
                v = p.valid & np.isfinite(z_gt)
                rel = np.abs(p.points_c[:, 2] - z_gt) / z_gt
                d_err = np.abs(cam.fx * cam.baseline / p.points_c[:, 2] - cam.fx * cam.baseline / z_gt)
                acc[m].append((rel[v], d_err[v], rel[both], int(p.valid.sum())))
        for m in ("sgbm", "keypoints"):
            rel = np.concatenate([r[0] for r in acc[m]])
            dpx = np.concatenate([r[1] for r in acc[m]])
            common = np.concatenate([r[2] for r in acc[m]])
            n_valid = sum(r[3] for r in acc[m])
            print(f"{name:18s} {m:10s} {n_valid / max(n_kp, 1):10.3f} {np.median(dpx):8.3f} {np.median(rel):11.4f} "
                  f"{np.percentile(rel, 90):7.4f} {np.mean(rel > 0.05):6.3f} {np.median(common):7.4f} "
                  f"{ms[m] / len(frames):7.1f}")


if __name__ == "__main__":
    main()
