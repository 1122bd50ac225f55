"""Signed SGBM disparity bias against ray-cast truth: on the planar test scene and on the forest
renderer with an ideal (distortion-free, rectified) rig. A bias of a tenth of a pixel at short
range becomes a scale error of a few tenths of a percent in the trajectory.

    .venv/bin/python tools/stereo_bias.py [--frames 60 150] [--max-depth 10]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[60, 150])
    ap.add_argument("--max-depth", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from planar_scene import forest_like_scene, small_camera

    from forestslam.calibration import PinholeCamera, StereoCalibration
    from forestslam.synth.world import ForestWorld, default_calibration
    from frontend.config import StereoConfig
    from frontend.stereo import StereoMatcher
    from frontend.types import StereoCamera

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
    sm = StereoMatcher(StereoConfig(), cam)
    for i in a.frames:
        left, right = world.render(i)
        med, n = signed(sm.compute_disparity(left, right), np.asarray(world.depth(i, "left"), float), cam)
        print(f"forest renderer, ideal rig, frame {i}: signed median disparity error {med:+.4f} px "
              f"at z < {a.max_depth:g} m ({n} pixels)")


if __name__ == "__main__":
    main()
