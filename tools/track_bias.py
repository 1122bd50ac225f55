"""Where a trajectory's scale error comes from, frame pair by frame pair on the synthetic forest:
PnP between frames i and i+gap with the 3D points of frame i's keypoints taken from ray-cast
truth or from stereo, and their 2D positions in frame i+gap taken from the matcher (the
detector's keypoints) or refined by Lucas-Kanade tracking (odometry.refine_tracks). The signed
error of the translation length against the truth (rectified left cameras) is averaged over the
pairs; "truth 3D + projected truth 2D" is the check of the geometry itself (0 to rounding).

    .venv/bin/python tools/track_bias.py [--rig botanic|ideal] [--length 800] [--frames 400] [--step 4] [--gap 8]
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", choices=["botanic", "ideal"], default="botanic",
                    help="botanic: the distorted BotanicGarden-like rig the synthetic bags use; "
                         "ideal: no distortion, parallel cameras (nothing to rectify)")
    ap.add_argument("--length", type=int, default=800,
                    help="frames of the synthetic loop (the path depends on it; 800 = the loop800 bag)")
    ap.add_argument("--frames", type=int, default=400, help="first frames of the sequence to use")
    ap.add_argument("--step", type=int, default=4, help="a pair starts every STEP frames")
    ap.add_argument("--gap", type=int, default=8, help="frames between the two of a pair")
    ap.add_argument("--seed", type=int, default=7)
    a = ap.parse_args()
    if a.frames + a.gap >= a.length:
        ap.error(f"--frames {a.frames} + --gap {a.gap} must stay below --length {a.length}")

    from tqdm import tqdm

    from forestslam.datasets.calibration import PinholeCamera, StereoCalibration
    from forestslam.datasets.synth.world import ForestWorld, default_calibration
    from frontend.config import FeaturesConfig, OdometryConfig, StereoConfig
    from frontend.features import create_frontend
    from frontend.geometry import inv_T, project, transform_points
    from frontend.pnp import solve_pnp
    from frontend.stereo import StereoMatcher, grey_image
    from frontend.tracker import refine_tracks
    from frontend.types import StereoFrame

    calib = default_calibration(0.5)
    if a.rig == "ideal":
        K = np.array([[320.0, 0.0, 239.5], [0.0, 320.0, 149.5], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[0, 3] = float(calib.T_left_right[0, 3])
        calib = StereoCalibration(PinholeCamera(K, np.zeros(4), 480, 300), PinholeCamera(K.copy(), np.zeros(4), 480, 300),
                                  T, calib.T_body_cam.copy())
    world = ForestWorld(a.length, "loop", seed=a.seed, scale=0.5, calibration=calib)
    cam = calib.rectified_camera
    stereo = StereoMatcher(StereoConfig(), cam)
    fe = create_frontend(FeaturesConfig())
    ocfg = OdometryConfig()
    R_left_rect = calib.T_left_rectleft[:3, :3]

    def T_w_rect(i: int) -> np.ndarray:
        return world.T_w_cam(i, "left") @ calib.T_left_rectleft

    cache: dict[int, tuple] = {}

    def frame(i: int) -> tuple:
        if i not in cache:
            left, right = world.render(i)
            fr = calib.rectify(StereoFrame(i, 0.0, left, right, rectified=False))
            cache[i] = (fr, fe.extract(fr.left))
        return cache[i]

    variants = ("truth 3D + detected 2D", "truth 3D + refined 2D", "stereo 3D + detected 2D",
                "stereo 3D + refined 2D", "truth 3D + projected truth 2D")
    errors: dict[str, list[float]] = {k: [] for k in variants}
    for i in tqdm(range(0, a.frames, a.step), desc="frame pairs", unit="pair"):
        j = i + a.gap
        (fi, ki), (fj, kj) = frame(i), frame(j)
        T_true = inv_T(T_w_rect(j)) @ T_w_rect(i)
        length = float(np.linalg.norm(T_true[:3, 3]))
        cache.pop(i, None)
        if length < 0.1:
            continue
        m = fe.match(ki, kj)
        uv_i = ki.keypoints_uv[m.idx0].astype(np.float64)
        uv_j = kj.keypoints_uv[m.idx1].astype(np.float64)
        rays = np.column_stack([(uv_i[:, 0] - cam.cx) / cam.fx, (uv_i[:, 1] - cam.cy) / cam.fy, np.ones(len(uv_i))])
        z = world.ray_depth(world.T_w_cam(i, "left"), rays @ R_left_rect.T)    # z in the rectified frame
        P_true = rays * z[:, None]
        disp = stereo.compute_disparity(fi.left, fi.right)
        P_stereo = stereo.points_from_disparity(ki, disp, fi.left, fi.right).points_c[m.idx0]
        uv_ref = refine_tracks(grey_image(fi.left), grey_image(fj.left), uv_i, uv_j,
                               ocfg.track_refine_window_px, ocfg.track_refine_max_px)
        uv_proj = project(cam.K, transform_points(T_true, P_true))
        ok = np.isfinite(z) & (z < StereoConfig().max_depth_m) & np.all(np.isfinite(P_stereo), axis=1)
        for name, P, uv in zip(variants, (P_true, P_true, P_stereo, P_stereo, P_true),
                               (uv_j, uv_ref, uv_j, uv_ref, uv_proj)):
            r = solve_pnp(P[ok], uv[ok], cam.K, ocfg)
            if r.ok:
                errors[name].append((np.linalg.norm(r.T_cur_ref[:3, 3]) - length) / length)
    print(f"rig {a.rig}, pairs {a.gap} frames apart; signed error of the translation length:")
    for name in variants:
        e = 100.0 * np.asarray(errors[name])
        if len(e):
            print(f"  {name:30s} mean {e.mean():+.3f} %  (sem {e.std() / np.sqrt(len(e)):.3f})  "
                  f"median {np.median(e):+.3f} %  rms {np.sqrt(np.mean(e ** 2)):.3f} %  pairs {len(e)}")


if __name__ == "__main__":
    main()
