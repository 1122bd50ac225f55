"""Camera pose from 3D-2D correspondences: PnP inside RANSAC, then Levenberg-Marquardt on the inliers.

`ransac_pnp` and `refine_lm` are the one PnP and LM refinement of the system (the tracker's
`solve_pnp` and loop verification use them).

Two back ends with the same result packet: OpenCV's solvePnPRansac (the original system's
settings: confidence 0.99, 1000 iterations, 1 px, iterative/LM refinement, at least 6 points)
and pycolmap's LO-RANSAC absolute-pose estimator with its non-linear refinement.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from frontend.config import OdometryConfig
from frontend.geometry import make_T, project

log = logging.getLogger(__name__)


@dataclass
class PnPResult:
    """`T_cur_ref` maps points of the reference frame (where the 3D points live) into the current camera."""

    ok: bool
    T_cur_ref: np.ndarray = field(default_factory=lambda: np.eye(4))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    n_inliers: int = 0
    reproj_rmse_px: float = float("nan")


def reprojection_errors(T_cur_ref: np.ndarray, points_ref: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) pixel distances between `uv` and the projections of `points_ref`; inf behind the camera."""
    p = points_ref @ T_cur_ref[:3, :3].T + T_cur_ref[:3, 3]
    z = p[:, 2]
    err = np.linalg.norm(project(K, p) - uv, axis=1)
    err[~(z > 1e-9)] = np.inf
    return err


def pose_information(T_cur_ref: np.ndarray, points_ref: np.ndarray, uv: np.ndarray, K: np.ndarray,
                     fb: float | None = None, min_sigma_px: float = 0.05) -> tuple[np.ndarray, float]:
    """How well N correspondences (points in the reference frame, pixels in the current image)
    pin down T_cur_ref: the 6x6 information matrix of a left perturbation exp(xi) T_cur_ref,
    xi = (rotation, translation), and the pixel sigma it assumes (the RMS residual, at least
    `min_sigma_px`). With `fb` (fx * baseline) the points are stereo points whose disparity has
    that sigma too, so their depth error enters each residual's covariance. Zero information
    for fewer than four points in front."""
    P_ref = np.asarray(points_ref, float).reshape(-1, 3)
    p = P_ref @ T_cur_ref[:3, :3].T + T_cur_ref[:3, 3]
    uv = np.asarray(uv, float).reshape(-1, 2)
    ok = np.isfinite(p).all(1) & np.isfinite(uv).all(1) & (p[:, 2] > 1e-6)
    p, uv, P_ref = p[ok], uv[ok], P_ref[ok]
    if len(p) < 4:
        return np.zeros((6, 6)), float("nan")
    fx, fy = K[0, 0], K[1, 1]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    res = project(K, p) - uv
    sigma = max(float(np.sqrt(np.mean(np.sum(res ** 2, 1)) / 2.0)), min_sigma_px)
    A = np.zeros((len(p), 2, 3))                          # d pixel / d point (camera frame)
    A[:, 0, 0], A[:, 0, 2] = fx / z, -fx * x / z ** 2
    A[:, 1, 1], A[:, 1, 2] = fy / z, -fy * y / z ** 2
    d_point = np.zeros((len(p), 3, 6))                    # d point / d xi: [-[p]x, I]
    d_point[:, 0, 1], d_point[:, 0, 2], d_point[:, 1, 0] = z, -y, -z
    d_point[:, 1, 2], d_point[:, 2, 0], d_point[:, 2, 1] = x, y, -x
    d_point[:, :, 3:] = np.eye(3)
    J = np.einsum("nij,njk->nik", A, d_point)             # (N, 2, 6)
    W = np.broadcast_to(np.eye(2) / sigma ** 2, (len(p), 2, 2))
    if fb:                                                # depth error: dP = -P * (sigma / d), d = fb / z_ref
        c = np.einsum("nij,nj->ni", A, p - T_cur_ref[:3, 3]) * (sigma * P_ref[:, 2] / fb)[:, None]
        W = (np.eye(2) - np.einsum("ni,nj->nij", c, c) / (sigma ** 2 + np.sum(c * c, 1))[:, None, None]) / sigma ** 2
    return np.einsum("nki,nkl,nlj->ij", J, W, J), sigma


def _finish(T: np.ndarray, points: np.ndarray, uv: np.ndarray, K: np.ndarray, cfg: OdometryConfig) -> PnPResult:
    err = reprojection_errors(T, points, uv, K)
    inl = err <= cfg.pnp_reprojection_px
    n = int(inl.sum())
    rmse = float(np.sqrt(np.mean(err[inl] ** 2))) if n else float("nan")
    return PnPResult(n >= cfg.min_points, T, inl, n, rmse)


_LM_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-12)


def ransac_pnp(points: np.ndarray, uv: np.ndarray, K: np.ndarray, iterations: int, threshold_px: float,
               confidence: float, flags: int, min_inliers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """OpenCV's PnP-RANSAC with the minimal solver `flags`: (rvec, tvec, inlier mask), or None with
    fewer than `min_inliers` inliers. `points` (N,3) and `uv` (N,2) float64, no distortion."""
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(points, uv, K, None, iterationsCount=int(iterations),
                                                 reprojectionError=float(threshold_px),
                                                 confidence=float(confidence), flags=flags)
    if not ok or inliers is None or len(inliers) < min_inliers:
        return None
    mask = np.zeros(len(uv), bool)
    mask[inliers.ravel()] = True
    return rvec, tvec, mask


def refine_lm(points: np.ndarray, uv: np.ndarray, K: np.ndarray, T: np.ndarray, threshold_px: float,
              min_inliers: int, *, inliers: np.ndarray | None = None, rvec: np.ndarray | None = None,
              tvec: np.ndarray | None = None, rounds: int = 2) -> tuple[np.ndarray, bool]:
    """Levenberg-Marquardt (OpenCV solvePnPRefineLM) of the pose T_cur_ref on its inliers, `rounds`
    times, re-selecting the inliers (reprojection error <= `threshold_px`) from each refined pose.

    `inliers`: the first round's (default: selected from T). `rvec`/`tvec`: T's own parameters
    from the solver; given, LM continues from them round after round, else each round starts from
    the pose matrix. Returns (T, ok); not ok (T as far as it got) when fewer than `min_inliers`
    inliers are left."""
    carry = rvec is not None and tvec is not None
    for r in range(rounds):
        if inliers is None or r > 0:
            inliers = reprojection_errors(T, points, uv, K) <= threshold_px
        if inliers.sum() < min_inliers:
            return T, False
        if not carry:
            rvec, _ = cv2.Rodrigues(T[:3, :3])
            tvec = T[:3, 3].reshape(3, 1).copy()
        rvec, tvec = cv2.solvePnPRefineLM(points[inliers], uv[inliers], K, None, rvec, tvec, _LM_CRITERIA)
        T = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    return T, True


def _solve_opencv(points: np.ndarray, uv: np.ndarray, K: np.ndarray, cfg: OdometryConfig) -> np.ndarray | None:
    # SOLVEPNP_ITERATIVE: EPnP on the minimal samples, LM on the consensus set (OpenCV's scheme)
    found = ransac_pnp(points, uv, K, cfg.pnp_iterations, cfg.pnp_reprojection_px, cfg.pnp_confidence,
                       cv2.SOLVEPNP_ITERATIVE, cfg.min_points)
    if found is None:
        return None
    rvec, tvec, _ = found
    return make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))


def _solve_pycolmap(points: np.ndarray, uv: np.ndarray, K: np.ndarray, cfg: OdometryConfig) -> np.ndarray | None:
    import pycolmap

    w = int(max(2.0 * K[0, 2] + 1.0, np.max(uv[:, 0]) + 1.0, 1.0))
    h = int(max(2.0 * K[1, 2] + 1.0, np.max(uv[:, 1]) + 1.0, 1.0))
    cam = pycolmap.Camera(model="PINHOLE", width=w, height=h,
                          params=[float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])])
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(cfg.pnp_reprojection_px)
    est.ransac.confidence = float(cfg.pnp_confidence)
    est.ransac.max_num_trials = int(cfg.pnp_iterations)
    est.ransac.min_num_trials = min(est.ransac.min_num_trials, int(cfg.pnp_iterations))
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = False
    ref.refine_extra_params = False
    if cfg.pnp_refine:
        res = pycolmap.estimate_and_refine_absolute_pose(uv, points, cam, est, ref)
    else:
        res = pycolmap.estimate_absolute_pose(uv, points, cam, est)
    if res is None:
        return None
    T = np.eye(4)
    T[:3, :] = res["cam_from_world"].matrix()
    return T


def solve_pnp(points_ref: np.ndarray, uv: np.ndarray, K: np.ndarray, cfg: OdometryConfig,
              backend: str | None = None) -> PnPResult:
    """Pose of the current camera w.r.t. the reference frame from (N,3) points in the reference frame
    and their (N,2) pixels in the current image.

    `backend` is "opencv" or "pycolmap" (default: cfg.pnp_backend). The result is ok when at least
    cfg.min_points correspondences agree within cfg.pnp_reprojection_px; `inliers` are judged with
    that threshold on the final (refined) pose and `reproj_rmse_px` is their RMS error."""
    backend = backend or cfg.pnp_backend
    points = np.ascontiguousarray(points_ref, np.float64).reshape(-1, 3)
    uv = np.ascontiguousarray(uv, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    n = points.shape[0]
    if uv.shape[0] != n:
        raise ValueError(f"solve_pnp: {n} points but {uv.shape[0]} pixels")
    finite = np.all(np.isfinite(points), axis=1) & np.all(np.isfinite(uv), axis=1)
    if finite.sum() < max(cfg.min_points, 6):
        return PnPResult(False, np.eye(4), np.zeros(n, bool), 0, float("nan"))
    idx = np.flatnonzero(finite)
    P, X = points[idx], uv[idx]
    if backend == "opencv":
        T = _solve_opencv(P, X, K, cfg)
        if T is not None and cfg.pnp_refine:
            T, _ = refine_lm(P, X, K, T, cfg.pnp_reprojection_px, max(cfg.min_points, 4))
    elif backend == "pycolmap":
        T = _solve_pycolmap(P, X, K, cfg)
    else:
        raise ValueError(f"unknown PnP backend {backend!r} (opencv | pycolmap)")
    if T is None or not np.all(np.isfinite(T)):
        return PnPResult(False, np.eye(4), np.zeros(n, bool), 0, float("nan"))
    sub = _finish(T, P, X, K, cfg)
    inliers = np.zeros(n, bool)
    inliers[idx] = sub.inliers
    return PnPResult(sub.ok, T, inliers, sub.n_inliers, sub.reproj_rmse_px)
