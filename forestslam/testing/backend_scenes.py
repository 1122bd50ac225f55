"""Exact synthetic keyframe sequences for testing and benchmarking the back end.

Known camera poses and landmarks give Keyframe packets as the front end would send them: left
keypoints, stereo right positions and points, matches to the previous keyframe (true
correspondences), front-end poses (truth or perturbed) and, on request, pixel noise, monocular
keypoints (no stereo match), gross outliers (random pixels on a correctly associated keypoint,
i.e. a wrong measurement) and moving landmarks (a swaying leaf: a point that oscillates about its
place while it is tracked).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from frontend.geometry import back_project, inv_T, make_T, project_stereo, transform_points
from frontend.types import Features, Keyframe, Matches, StereoCamera, StereoPoints


def default_camera() -> StereoCamera:
    """A small rectified stereo camera (480x300, 25 cm baseline)."""
    return StereoCamera(fx=300.0, fy=300.0, cx=239.5, cy=149.5, baseline=0.25, width=480, height=300)


def forward_trajectory(n: int, step_m: float = 0.5, yaw_deg: float = 2.0, pitch_deg: float = 0.5) -> list[np.ndarray]:
    """T_w_c of `n` keyframes moving forward (camera z) `step_m` each with a slight, oscillating
    rotation; the first pose is the identity."""
    poses = []
    p = np.zeros(3)
    for k in range(n):
        R = Rotation.from_euler("yx", [np.radians(yaw_deg) * np.sin(0.4 * k),
                                       np.radians(pitch_deg) * np.sin(0.7 * k)]).as_matrix()
        poses.append(make_T(R, p))
        p = p + R @ np.array([0.0, 0.0, step_m])
    return poses


def landmarks_ahead(T_w_c: np.ndarray, camera: StereoCamera, n: int, rng: np.random.Generator,
                    depth_m: tuple[float, float] = (2.0, 15.0)) -> np.ndarray:
    """(n,3) world points uniformly in the image of camera T_w_c at depths in `depth_m`."""
    uv = rng.uniform([0.0, 0.0], [camera.width - 1.0, camera.height - 1.0], size=(n, 2))
    z = rng.uniform(*depth_m, size=n)
    return transform_points(T_w_c, back_project(camera.K, uv, z))


def perturb(T: np.ndarray, rng: np.random.Generator, trans_m: float, rot_deg: float) -> np.ndarray:
    """T with a translation of exactly `trans_m` and a rotation of exactly `rot_deg` (random directions)."""
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    dT = make_T(Rotation.from_rotvec(a / np.linalg.norm(a) * np.radians(rot_deg)).as_matrix(),
                d / np.linalg.norm(d) * trans_m)
    return T @ dT


@dataclass
class SyntheticSequence:
    camera: StereoCamera
    poses_true: list[np.ndarray]        # T_w_c per keyframe
    points_w: np.ndarray                # (M,3) true landmarks
    keyframes: list[Keyframe]
    landmark_ids: list[np.ndarray]      # per keyframe: true landmark of each keypoint
    outlier: list[np.ndarray]           # per keyframe: keypoint measurement is a gross outlier
    moving: np.ndarray | None = None    # (M,) landmark oscillates (moving_fraction)


def make_sequence(poses_true: list[np.ndarray], points_w: np.ndarray, camera: StereoCamera,
                  rng: np.random.Generator, poses_frontend: list[np.ndarray] | None = None,
                  pixel_noise: float = 0.0, mono_fraction: float = 0.0, outlier_fraction: float = 0.0,
                  depth_range_m: tuple[float, float] = (0.5, 40.0), moving_fraction: float = 0.0,
                  moving_amplitude_m: float = 0.1) -> SyntheticSequence:
    """Keyframe packets observing `points_w` from `poses_true`. `poses_frontend` (default: truth)
    are the front-end T_w_c; T_prev_c is their relative pose. A `moving_fraction` of the
    landmarks sways: at keyframe k it is displaced by amplitude * sin(phase + 1.3 k) along its own
    random direction (a leaf at about 0.7 Hz seen by keyframes 0.3 s apart)."""
    fe = poses_true if poses_frontend is None else poses_frontend
    moving = rng.random(len(points_w)) < moving_fraction
    direction = rng.normal(size=points_w.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    phase = rng.uniform(0.0, 2 * np.pi, len(points_w))
    kfs: list[Keyframe] = []
    ids_all: list[np.ndarray] = []
    outl_all: list[np.ndarray] = []
    fb = camera.fx * camera.baseline
    for k, T in enumerate(poses_true):
        offset = (moving * moving_amplitude_m * np.sin(phase + 1.3 * k))[:, None] * direction
        p_c = transform_points(inv_T(T), points_w + offset)
        z = p_c[:, 2]
        u, v, ur = project_stereo(camera, p_c)
        vis = ((z > depth_range_m[0]) & (z < depth_range_m[1]) & (u >= 0) & (u <= camera.width - 1)
               & (v >= 0) & (v <= camera.height - 1) & (ur >= 0))
        ids = rng.permutation(np.flatnonzero(vis))
        n = len(ids)
        uL = u[ids] + rng.normal(0.0, pixel_noise, n) if pixel_noise else u[ids].copy()
        vv = v[ids] + rng.normal(0.0, pixel_noise, n) if pixel_noise else v[ids].copy()
        uR = ur[ids] + rng.normal(0.0, pixel_noise, n) if pixel_noise else ur[ids].copy()
        outl = rng.random(n) < outlier_fraction
        m = int(outl.sum())
        uL[outl] = rng.uniform(0, camera.width - 1, m)
        vv[outl] = rng.uniform(0, camera.height - 1, m)
        uR[outl] = uL[outl] - rng.uniform(fb / 15.0, fb / 2.0, m)
        mono = rng.random(n) < mono_fraction
        disp = uL - uR
        pts = back_project(camera.K, np.stack([uL, vv], 1), fb / disp)
        uv_r = np.stack([uR, vv], 1)
        uv_r[mono] = np.nan
        pts[mono] = np.nan
        feats = Features(np.stack([uL, vv], 1).astype(np.float32), np.zeros((n, 1), np.float32),
                         np.ones(n, np.float32), (camera.width, camera.height))
        stereo = StereoPoints(uv_r.astype(np.float32), pts.astype(np.float32), ~mono)
        prev_id = matches = T_prev_c = None
        if k > 0:
            prev_ids = ids_all[-1]
            pos_prev = {int(lm): i for i, lm in enumerate(prev_ids)}
            pairs = [(pos_prev[int(lm)], i) for i, lm in enumerate(ids) if int(lm) in pos_prev]
            idx = np.array(pairs, dtype=np.int64).reshape(-1, 2)
            matches = Matches(idx[:, 0], idx[:, 1], np.ones(len(idx), np.float32))
            prev_id = k - 1
            T_prev_c = inv_T(fe[k - 1]) @ fe[k]
        kfs.append(Keyframe(id=k, frame_index=3 * k, stamp=0.3 * k, T_w_c=fe[k].copy(), features=feats,
                            stereo=stereo, prev_kf_id=prev_id, matches_prev=matches, T_prev_c=T_prev_c))
        ids_all.append(ids)
        outl_all.append(outl)
    return SyntheticSequence(camera, list(poses_true), points_w, kfs, ids_all, outl_all, moving)


def long_sequence(n_keyframes: int, rng: np.random.Generator, new_per_kf: int = 25, pixel_noise: float = 0.5,
                  step_m: float = 0.5, depth_m: tuple[float, float] = (2.0, 12.0)) -> SyntheticSequence:
    """A long forward run: `new_per_kf` fresh landmarks ahead of every keyframe (the map grows
    linearly while each keyframe sees a bounded number). Front-end poses drift slowly."""
    camera = default_camera()
    poses = forward_trajectory(n_keyframes, step_m=step_m)
    pts = np.concatenate([landmarks_ahead(T, camera, new_per_kf, rng, depth_m) for T in poses])
    fe = [poses[0]]
    for k in range(1, n_keyframes):     # odometry: true relative motion with a small error each step
        fe.append(fe[-1] @ perturb(inv_T(poses[k - 1]) @ poses[k], rng, 0.005, 0.1))
    # visible up to 15 m (trees hide what is further away): each landmark is seen by ~20 keyframes
    return make_sequence(poses, pts, camera, rng, poses_frontend=fe, pixel_noise=pixel_noise,
                         depth_range_m=(0.5, 15.0))
