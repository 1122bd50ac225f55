"""Signed SGBM disparity bias against ray-cast truth: on the planar test scene and on the forest
renderer with an ideal (distortion-free, rectified) rig, densely and at corners (where keypoints
sit) with and without the Lucas-Kanade refinement (stereo.refine_subpixel). A bias of a tenth of
a pixel at short range becomes a scale error of a few tenths of a percent in the trajectory.

    .venv/bin/python tools/stereo_bias.py [--frames 60 150] [--max-depth 10]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[60, 150])
    ap.add_argument("--max-depth", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()

    from forestslam.testing.planar_scene import forest_like_scene, small_camera

    from forestslam.datasets.calibration import PinholeCamera, StereoCalibration
    from forestslam.datasets.synth.world import ForestWorld, default_calibration
    from frontend.config import StereoConfig
    from frontend.stereo import StereoMatcher
    from frontend.types import Features, StereoCamera

    def signed(disp: np.ndarray, depth: np.ndarray, cam: StereoCamera) -> tuple[float, int]:
        gt = cam.fx * cam.baseline / depth
        v = np.isfinite(disp) & np.isfinite(gt) & (depth < a.max_depth)
        return float(np.median((disp - gt)[v])), int(v.sum())

    cam = small_camera()
    frame, depth = forest_like_scene(0).render_stereo(cam, np.eye(4))
    med, n = signed(StereoMatcher(StereoConfig(), cam).compute_disparity(frame.left, frame.right), depth, cam)
    print(f"planar test scene: signed median disparity error {med:+.4f} px ({n} pixels)")

    K = np.array([[320.0, 0.0, 239.5], [0.0, 320.0, 149.5], [0.0, 0.0, 1.0]])
    T_left_right = np.eye(4)
    T_left_right[0, 3] = 0.25
    calib = StereoCalibration(PinholeCamera(K, np.zeros(4), 480, 300), PinholeCamera(K.copy(), np.zeros(4), 480, 300),
                              T_left_right, default_calibration(0.5).T_body_cam.copy())
    world = ForestWorld(max(a.frames) + 1, "loop", seed=a.seed, scale=0.5, calibration=calib)
    cam = StereoCamera(320.0, 320.0, 239.5, 149.5, 0.25, 480, 300)
    sm = StereoMatcher(StereoConfig(refine_subpixel=False), cam)
    refined = StereoMatcher(StereoConfig(refine_subpixel=True), cam)
    for i in a.frames:
        left, right = world.render(i)
        depth = np.asarray(world.depth(i, "left"), float)
        disp = sm.compute_disparity(left, right)
        med, n = signed(disp, depth, cam)
        print(f"forest renderer, ideal rig, frame {i}: signed median disparity error {med:+.4f} px "
              f"at z < {a.max_depth:g} m ({n} pixels)")
        # at corners (where keypoints sit), SGBM's bilinear lookup and the Lucas-Kanade refinement
        grey = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY) if left.ndim == 3 else left
        uv = cv2.goodFeaturesToTrack(grey, 1000, 0.01, 5).reshape(-1, 2).astype(np.float32)
        uv += 0.5 * np.float32(np.random.default_rng(i).uniform(-1, 1, uv.shape))   # off the pixel grid
        feats = Features(uv, np.zeros((len(uv), 1), np.float32), np.ones(len(uv), np.float32), (480, 300))
        gt_d = cam.fx * cam.baseline / depth
        gt_at = cv2.remap(gt_d.astype(np.float32), uv[:, 0:1], uv[:, 1:2], cv2.INTER_LINEAR).reshape(-1)
        win = np.lib.stride_tricks.sliding_window_view(np.pad(gt_d, 1, mode="edge"), (3, 3))
        spread = (win.max(axis=(2, 3)) - win.min(axis=(2, 3)))[uv[:, 1].astype(int), uv[:, 0].astype(int)]
        with np.errstate(divide="ignore"):
            smooth = np.isfinite(gt_at) & (spread < 0.2) & (cam.fx * cam.baseline / gt_at < a.max_depth)
        for label, m in (("SGBM lookup", sm), ("SGBM + LK", refined)):
            st = m.points_from_disparity(feats, disp, left, right)
            d_est = uv[:, 0] - st.uv_right[:, 0]
            v = st.valid & smooth
            e = d_est[v] - gt_at[v]
            print(f"    corners, {label}: signed median {np.median(e):+.4f} px, mean {np.mean(e):+.4f}, "
                  f"median |e| {np.median(np.abs(e)):.4f} ({int(v.sum())} corners on smooth depth)")


if __name__ == "__main__":
    main()
