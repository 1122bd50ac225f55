"""Geometric verification of a loop candidate: the feature matcher is the judge, PnP-RANSAC and
the query's own stereo depth confirm the geometry.

For candidate i (earlier keyframe) and query j: match i's features with j's, take the matches
where i has stereo depth, solve PnP (i's 3D points in i's camera vs j's keypoints) for T_j_i,
then check inlier count, inlier ratio, reprojection RMSE and inlier spread, and finally the
3D-3D (stereo) cross-check: the inliers where j has its own stereo depth must agree in disparity
with i's points moved by T_j_i; T is refined on the full stereo reprojection (uL, v, uR) of
those points. Look-alike places (same textures, different geometry) fail here.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from frontend.geometry import inv_T, make_T, project, rotation_angle_deg, transform_points
from frontend.pnp import ransac_pnp, refine_lm
from frontend.types import Features, LoopConstraint, StereoCamera, StereoPoints
from loop.config import LoopConfig

log = logging.getLogger(__name__)


@dataclass(eq=False)
class Verification:
    """Outcome of verifying the pair (i earlier, j query). `T_i_j` maps points of j into i."""

    i: int
    j: int
    ok: bool
    reason: str                     # "" when ok, else why it was rejected
    T_i_j: np.ndarray | None = None
    n_matches: int = 0
    n_3d: int = 0                   # matches where i has stereo depth
    n_inliers: int = 0
    inlier_ratio: float = 0.0
    reproj_rmse_px: float = float("inf")
    spread: float = 0.0
    stereo_ratio: float = 0.0       # inliers with query depth that agree in disparity
    n_stereo: int = 0
    ms: float = 0.0

    def constraint(self, accepted: bool | None = None, reason: str | None = None) -> LoopConstraint:
        T = self.T_i_j if self.T_i_j is not None else np.full((4, 4), np.nan)
        return LoopConstraint(self.i, self.j, T, self.n_inliers, self.inlier_ratio, self.reproj_rmse_px,
                              accepted=self.ok if accepted is None else accepted,
                              reason=self.reason if reason is None else reason)


def _solve_pnp(points_ref: np.ndarray, uv: np.ndarray, K: np.ndarray, cfg: LoopConfig):
    """T_cur_ref: OpenCV RANSAC with the AP3P minimal solver, then LM on the inliers (twice,
    re-selecting inliers; frontend.pnp). AP3P rather than the tracker's EPnP/iterative solver: a
    wrong candidate (few inliers, RANSAC runs all its iterations) costs ~3x less."""
    P = np.ascontiguousarray(points_ref, np.float64)
    X = np.ascontiguousarray(uv, np.float64)
    thr = float(cfg.pnp_reprojection_px)
    found = ransac_pnp(P, X, K, int(cfg.pnp_iterations), thr, float(cfg.pnp_confidence), cv2.SOLVEPNP_AP3P, 6)
    if found is None:
        return None
    rvec, tvec, inl = found
    T, ok = refine_lm(P, X, K, make_T(cv2.Rodrigues(rvec)[0], tvec.ravel()), thr, 6, inliers=inl,
                      rvec=rvec, tvec=tvec)
    return T if ok and np.all(np.isfinite(T)) else None


def _reproj(T_c_r: np.ndarray, P_r: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of reference points in the current camera, and their depth there."""
    X = transform_points(T_c_r, P_r)
    z = X[:, 2]
    return project(K, X, np.where(np.abs(z) < 1e-9, 1e-9, z)), z


def refine_stereo(T_c_r: np.ndarray, P_r: np.ndarray, uvl: np.ndarray, ur: np.ndarray,
                  camera: StereoCamera, huber_px: float = 1.0) -> np.ndarray:
    """Refine T_c_r on the stereo reprojection error (uL, v, uR) of reference points P_r observed
    at (uvl, ur) in the current rectified stereo pair (NaN ur: mono residual only)."""
    K, b = camera.K, camera.baseline
    has_r = np.isfinite(ur)
    R0 = T_c_r[:3, :3]
    x0 = np.concatenate([Rotation.from_matrix(R0).as_rotvec(), T_c_r[:3, 3]])

    def res(x: np.ndarray) -> np.ndarray:
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        X = P_r @ R.T + x[3:]
        z = np.maximum(X[:, 2], 1e-6)
        uv = project(K, X, z)
        r_u = project(K, X - np.array([b, 0.0, 0.0]), z)[:, 0]     # the right camera, b along x
        out = [uv[:, 0] - uvl[:, 0], uv[:, 1] - uvl[:, 1], np.where(has_r, r_u - np.nan_to_num(ur), 0.0)]
        return np.concatenate(out)

    sol = least_squares(res, x0, loss="huber", f_scale=huber_px, method="trf", max_nfev=50)
    return make_T(Rotation.from_rotvec(sol.x[:3]).as_matrix(), sol.x[3:])


def verify_pair(i: int, feats_i: Features, stereo_i: StereoPoints, j: int, feats_j: Features,
                stereo_j: StereoPoints, matcher, camera: StereoCamera, cfg: LoopConfig) -> Verification:
    """Verify that query j sees the place of keyframe i; see the module docstring."""
    t0 = time.perf_counter()
    v = Verification(i, j, False, "")

    def done(reason: str) -> Verification:
        v.reason = reason
        v.ok = reason == ""
        v.ms = (time.perf_counter() - t0) * 1e3
        return v

    if len(feats_i) == 0 or len(feats_j) == 0:
        return done("few_matches")
    m = matcher.match(feats_i, feats_j)
    v.n_matches = len(m)
    if v.n_matches < cfg.min_inliers:
        return done("few_matches")
    idx_i = np.asarray(m.idx0, np.int64)
    idx_j = np.asarray(m.idx1, np.int64)
    P_i = np.asarray(stereo_i.points_c, float)[idx_i]
    has3d = np.asarray(stereo_i.valid, bool)[idx_i] & np.isfinite(P_i).all(1) & (P_i[:, 2] > 0)
    idx_i, idx_j, P_i = idx_i[has3d], idx_j[has3d], P_i[has3d]
    v.n_3d = len(idx_i)
    if v.n_3d < cfg.min_inliers:
        return done("few_3d")
    uv_j = np.asarray(feats_j.keypoints_uv, float)[idx_j]
    K = camera.K
    T_j_i = _solve_pnp(P_i, uv_j, K, cfg)
    if T_j_i is None:
        return done("pnp_failed")

    thr = cfg.pnp_reprojection_px

    def measure(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv_p, z = _reproj(T, P_i, K)
        err = np.linalg.norm(uv_p - uv_j, axis=1)
        return (err <= thr) & (z > 0), err

    # stereo cross-check and refinement with the query's own depth
    uvr_j = np.asarray(stereo_j.uv_right, float)[idx_j]
    qvalid = np.asarray(stereo_j.valid, bool)[idx_j] & np.isfinite(uvr_j).all(1)
    d_meas = uv_j[:, 0] - uvr_j[:, 0]
    fb = camera.fx * camera.baseline

    def stereo_agree(T: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inliers whose query disparity agrees with the prediction, and those informative for
        the check (predicted or measured disparity >= stereo_check_min_disp_px: far points agree
        with any geometry)."""
        X = transform_points(T, P_i)
        d_pred = fb / np.maximum(X[:, 2], 1e-6)
        sel = mask & qvalid
        agree = sel & (np.abs(d_pred - d_meas) <= cfg.stereo_check_disp_px)
        informative = sel & (np.maximum(d_pred, np.nan_to_num(d_meas)) >= cfg.stereo_check_min_disp_px)
        return agree, informative

    inl, err = measure(T_j_i)
    if inl.sum() < cfg.min_inliers:          # cheap early exit before the stereo refinement
        v.n_inliers = int(inl.sum())
        v.inlier_ratio = v.n_inliers / max(1, v.n_3d)
        return done("few_inliers")
    if cfg.stereo_check:
        agree, _ = stereo_agree(T_j_i, inl)
        use = inl & (agree | ~qvalid)
        if use.sum() >= 6:
            ur = np.where(agree, uvr_j[:, 0], np.nan)[use]
            T_j_i = refine_stereo(T_j_i, P_i[use], uv_j[use], ur, camera)
            inl, err = measure(T_j_i)
        agree, informative = stereo_agree(T_j_i, inl)
        v.n_stereo = int(informative.sum())
        v.stereo_ratio = float((agree & informative).sum() / v.n_stereo) if v.n_stereo else 0.0

    v.n_inliers = int(inl.sum())
    v.inlier_ratio = v.n_inliers / max(1, v.n_3d)
    v.reproj_rmse_px = float(np.sqrt(np.mean(err[inl] ** 2))) if v.n_inliers else float("inf")
    v.T_i_j = inv_T(T_j_i)
    if v.n_inliers < cfg.min_inliers:
        return done("few_inliers")
    if v.inlier_ratio < cfg.min_inlier_ratio:
        return done("low_inlier_ratio")
    if v.reproj_rmse_px > cfg.max_reproj_error_px:
        return done("reproj_error")
    w, h = camera.width, camera.height
    q = uv_j[inl]
    v.spread = float(np.ptp(q[:, 0]) * np.ptp(q[:, 1]) / max(1.0, w * h))
    if v.spread < cfg.min_inlier_spread:
        return done("clustered_inliers")
    if cfg.stereo_check:
        if v.n_stereo < cfg.stereo_check_min_points:
            return done("few_stereo")
        if v.stereo_ratio < cfg.stereo_check_min_ratio:
            return done("stereo_inconsistent")
    if cfg.max_loop_distance_m is not None and np.linalg.norm(v.T_i_j[:3, 3]) > cfg.max_loop_distance_m:
        return done("too_far")
    if cfg.max_loop_angle_deg is not None and rotation_angle_deg(v.T_i_j[:3, :3]) > cfg.max_loop_angle_deg:
        return done("too_far")
    return done("")
