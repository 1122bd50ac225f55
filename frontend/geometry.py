"""SE(3) and camera geometry helpers: the one place for rigid transforms, projection and quaternions.

Conventions (DESIGN.md): `T_a_b` is a 4x4 matrix mapping points in frame b to frame a;
camera frames are OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np


def _rotation():
    """scipy's Rotation, imported when first needed: the tracking process never needs it, and the
    import (scipy.spatial) is a quarter of a second of its startup."""
    from scipy.spatial.transform import Rotation

    return Rotation


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build a 4x4 transform from a 3x3 rotation and a 3-vector translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (exact, without a general matrix inverse)."""
    R = T[:3, :3]
    t = T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N,3) points from frame b to frame a."""
    points_b = np.asarray(points_b, dtype=float).reshape(-1, 3)
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def project(K: np.ndarray, points_c: np.ndarray, z: np.ndarray | None = None) -> np.ndarray:
    """Pinhole projection of (N,3) camera-frame points to (N,2) pixels (no distortion):
    u = fx x / z + cx, v = fy y / z + cy. `z`: the depths to divide by instead of the points' own
    (e.g. a copy kept away from 0). Points at z <= 0 give inf, NaN or mirrored pixels, for the
    caller to mask. The one pinhole projection of every stage."""
    p = np.asarray(points_c, dtype=float).reshape(-1, 3)
    z = p[:, 2] if z is None else z
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)


def project_stereo(camera, points_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(uL, v, uR) of (N,3) points in the left camera of a rectified pair (frontend.types.StereoCamera):
    `project` into the left image, and uR = uL - fx baseline / z."""
    p = np.asarray(points_c, dtype=float).reshape(-1, 3)
    uv = project(camera.K, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        return uv[:, 0], uv[:, 1], uv[:, 0] - camera.fx * camera.baseline / p[:, 2]


def back_project(K: np.ndarray, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(N,2) pixels with (N,) depths (z) to (N,3) camera-frame points."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    z = np.asarray(depth, dtype=float).reshape(-1)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def quat_xyzw_to_R(q: np.ndarray) -> np.ndarray:
    return _rotation().from_quat(np.asarray(q, dtype=float)).as_matrix()


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    return _rotation().from_matrix(np.asarray(R, dtype=float)).as_quat()


def T_from_tum_row(row: np.ndarray) -> np.ndarray:
    """TUM row (tx ty tz qx qy qz qw), without the stamp, to a 4x4 transform."""
    row = np.asarray(row, dtype=float)
    return make_T(quat_xyzw_to_R(row[3:7]), row[0:3])


def T_to_tum_row(T: np.ndarray) -> np.ndarray:
    """4x4 transform to (tx ty tz qx qy qz qw)."""
    return np.concatenate([T[:3, 3], R_to_quat_xyzw(T[:3, :3])])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (robust near 0 and 180)."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) difference between two poses."""
    d = inv_T(T_a) @ T_b
    return float(np.linalg.norm(d[:3, 3])), rotation_angle_deg(d[:3, :3])


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses T_w_x (M,4,4) at times `t` (M,) from a trajectory (`stamps` (N,) increasing, `poses`
    (N,4,4)), linear in translation and SLERP in rotation between the two neighbouring poses, for
    all times at once. Returns (poses, (M,) bool mask of the times inside [stamps[0], stamps[-1]]);
    poses outside are the nearest end pose."""
    stamps = np.asarray(stamps, dtype=float).reshape(-1)
    poses = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    t = np.asarray(t, dtype=float).reshape(-1)
    inside = (t >= stamps[0]) & (t <= stamps[-1]) if len(stamps) else np.zeros(len(t), bool)
    out = np.tile(np.eye(4), (len(t), 1, 1))
    if len(stamps) == 1:
        out[:] = poses[0]
    if len(stamps) < 2 or len(t) == 0:
        return out, inside
    k = np.clip(np.searchsorted(stamps, t, side="right"), 1, len(stamps) - 1)
    t0, t1 = stamps[k - 1], stamps[k]
    a = np.clip(np.where(t1 > t0, (t - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0), 0.0, 1.0)
    Rotation = _rotation()
    r0 = Rotation.from_matrix(poses[k - 1, :3, :3])
    rel = (r0.inv() * Rotation.from_matrix(poses[k, :3, :3])).as_rotvec()
    out[:, :3, :3] = (r0 * Rotation.from_rotvec(rel * a[:, None])).as_matrix()
    out[:, :3, 3] = (1.0 - a)[:, None] * poses[k - 1, :3, 3] + a[:, None] * poses[k, :3, 3]
    return out, inside


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = np.asarray(v, dtype=float).reshape(3)
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def fundamental_from_pose(K0: np.ndarray, K1: np.ndarray, T_c1_c0: np.ndarray) -> np.ndarray:
    """F with x1^T F x0 = 0 for pixels x0 in camera 0 and x1 in camera 1 (T_c1_c0 maps c0 -> c1)."""
    R, t = T_c1_c0[:3, :3], T_c1_c0[:3, 3]
    E = skew(t) @ R
    F = np.linalg.inv(K1).T @ E @ np.linalg.inv(K0)
    n = np.linalg.norm(F)
    return F / n if n > 0 else F
