"""GTSAM factor-graph building blocks of the back end: keys, noise models, the bundle-adjustment
graph over keyframe poses X(i) and landmarks L(j), and the outlier test of its observations.

GTSAM conventions used here (checked in tests/test_backend.py): a `Pose3` variable is the camera in
the world (T_w_c) and `StereoCamera` / `PinholeCamera` project with the OpenCV z-forward frame, so
our T_w_c matrices go in and out unchanged. Pose3 tangent vectors are (rx, ry, rz, tx, ty, tz).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from backend.config import BackendConfig
from backend.tracks import Tracks
from frontend.geometry import project_stereo
from frontend.types import StereoCamera

log = logging.getLogger(__name__)

__all__ = ["L", "X", "Between", "FactorModels", "BAProblem", "build_ba_problem", "observation_chi2",
           "reprojection_chi2", "pose_sigmas", "run_lm"]


def pose_sigmas(rot_rad: float, trans_m: float) -> np.ndarray:
    """(6,) Pose3 sigmas in GTSAM's tangent order (rotation first)."""
    return np.array([rot_rad] * 3 + [trans_m] * 3, dtype=float)


@dataclass
class Between:
    """A relative-pose constraint T_a_b between keyframes a and b (maps points in b to a)."""

    a: int
    b: int
    T_a_b: np.ndarray
    noise: gtsam.noiseModel.Base

    def factor(self) -> gtsam.BetweenFactorPose3:
        return gtsam.BetweenFactorPose3(X(self.a), X(self.b), gtsam.Pose3(self.T_a_b), self.noise)


class FactorModels:
    """One calibration and one noise model per factor kind, declared once."""

    def __init__(self, cfg: BackendConfig, camera: StereoCamera) -> None:
        self.cfg = cfg
        self.camera = camera
        self.K_stereo = gtsam.Cal3_S2Stereo(camera.fx, camera.fy, 0.0, camera.cx, camera.cy, camera.baseline)
        self.K_mono = gtsam.Cal3_S2(camera.fx, camera.fy, 0.0, camera.cx, camera.cy)
        huber = self._huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k)
        self.stereo = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(3, cfg.pixel_sigma))
        self._stereo_kf: dict[int, gtsam.noiseModel.Base] = {}   # keyframes whose blur loosens uR
        self._right_sigma: dict[int, float] = {}
        self.mono = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, cfg.pixel_sigma))
        self.fixed = gtsam.noiseModel.Isotropic.Sigma(6, cfg.fixed_sigma)
        self.odometry = gtsam.noiseModel.Diagonal.Sigmas(
            pose_sigmas(np.radians(cfg.odometry_sigma_rot_deg), cfg.odometry_sigma_trans_m))
        self.pose_graph = gtsam.noiseModel.Diagonal.Sigmas(
            pose_sigmas(np.radians(cfg.pose_graph_sigma_rot_deg), cfg.pose_graph_sigma_trans_m))
        self.loop_sigmas = pose_sigmas(np.radians(cfg.loop_sigma_rot_deg), cfg.loop_sigma_trans_m)

    def loop_noise(self, sigmas: np.ndarray, scale: float = 1.0) -> gtsam.noiseModel.Base:
        """Robust loop noise (Cauchy or Huber with k = cfg.loop_kernel_k * scale sigmas)."""
        k = self.cfg.loop_kernel_k * scale
        est = (gtsam.noiseModel.mEstimator.Cauchy.Create(k) if self.cfg.loop_kernel == "cauchy"
               else gtsam.noiseModel.mEstimator.Huber.Create(k))
        return gtsam.noiseModel.Robust.Create(est, gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, float)))

    def set_keyframe_blur(self, kf_id: int, horizontal_blur_px: float | None) -> None:
        """Stereo observations of keyframe `kf_id` get the right-image sigma its row blur calls for."""
        cfg = self.cfg
        excess = max(0.0, (horizontal_blur_px or 0.0) - cfg.sharp_blur_px) * cfg.blur_disparity_sigma
        if excess <= 0.0:
            return
        s_r = float(np.hypot(cfg.pixel_sigma, excess))
        if cfg.blur_disparity_max_sigma_px is not None:
            s_r = max(cfg.pixel_sigma, min(s_r, cfg.blur_disparity_max_sigma_px))
        self._right_sigma[kf_id] = s_r
        self._stereo_kf[kf_id] = gtsam.noiseModel.Robust.Create(
            self._huber, gtsam.noiseModel.Diagonal.Sigmas(np.array([cfg.pixel_sigma, s_r, cfg.pixel_sigma])))

    @property
    def n_blurred_keyframes(self) -> int:
        """Keyframes whose stereo observations got a looser right-image sigma for their blur."""
        return len(self._right_sigma)

    def is_blurred(self, kf_id: int) -> bool:
        """Did keyframe `kf_id` read motion blur enough to loosen its right-image sigma?"""
        return kf_id in self._right_sigma

    def right_sigma(self, kf_id: int) -> float:
        """Sigma (px) of the right-image coordinate uR of keyframe `kf_id`'s stereo observations."""
        return self._right_sigma.get(kf_id, self.cfg.pixel_sigma)

    def observation_factor(self, obs, lm: int):
        """GenericStereoFactor3D for a stereo observation, GenericProjectionFactorCal3_S2 otherwise."""
        if obs.is_stereo:
            return gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(obs.uL, obs.uR, obs.v),
                                               self._stereo_kf.get(obs.kf_id, self.stereo),
                                               X(obs.kf_id), L(lm), self.K_stereo)
        return gtsam.GenericProjectionFactorCal3_S2(np.array([obs.uL, obs.v]), self.mono,
                                                    X(obs.kf_id), L(lm), self.K_mono)


@dataclass
class BAProblem:
    """A bundle-adjustment graph with its initial values and the observations it contains."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    obs: list[tuple[int, int]]           # (landmark, kf id) of every observation factor
    variable_kfs: list[int]              # poses that are optimised (others in the graph are held)
    fixed_kfs: list[int]
    landmarks: list[int]


def build_ba_problem(tracks: Tracks, poses: dict[int, np.ndarray], models: FactorModels,
                     variable_kfs: Iterable[int], fixed_kfs: Iterable[int], landmarks: Iterable[int],
                     betweens: Iterable[Between] = (), priors: dict[int, np.ndarray] | None = None,
                     extra_factors: Iterable = ()) -> BAProblem:
    """Observation factors of `landmarks` (all their observers must be in variable_kfs | fixed_kfs),
    tight priors holding `fixed_kfs`, `priors` (kf -> T_w_c, tight) on variable poses, between
    factors whose both ends are in the graph, and `extra_factors` as they are."""
    variable_kfs = list(variable_kfs)
    fixed_kfs = list(fixed_kfs)
    landmarks = list(landmarks)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    in_graph = set(variable_kfs) | set(fixed_kfs)
    for k in variable_kfs + fixed_kfs:
        values.insert(X(k), gtsam.Pose3(poses[k]))
    for k in fixed_kfs:
        graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(poses[k]), models.fixed))
    for k, T in (priors or {}).items():
        if k in in_graph:
            graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T), models.fixed))
    obs_list: list[tuple[int, int]] = []
    use_mono = models.cfg.use_mono_observations
    for lm in landmarks:
        values.insert(L(lm), tracks.point_w(lm))
        for kf_id, o in tracks.observations(lm).items():
            if not (use_mono or o.is_stereo):
                continue
            graph.add(models.observation_factor(o, lm))
            obs_list.append((lm, kf_id))
    for b in betweens:
        if b.a in in_graph and b.b in in_graph:
            graph.add(b.factor())
    for f in extra_factors:
        graph.add(f)
    return BAProblem(graph, values, obs_list, variable_kfs, fixed_kfs, landmarks)


def run_lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
           relative_tol: float = 1e-8) -> tuple[gtsam.Values, float, float, int]:
    """Levenberg-Marquardt; returns (result, error before, error after, iterations)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(relative_tol)
    params.setAbsoluteErrorTol(1e-12)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    e0 = graph.error(values)
    result = opt.optimize()
    return result, e0, graph.error(result), opt.iterations()


def observation_chi2(tracks: Tracks, poses: dict[int, np.ndarray], points: dict[int, np.ndarray],
                     obs: list[tuple[int, int]], camera: StereoCamera, sigma: float,
                     right_sigma: Callable[[int], float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Squared whitened reprojection error (non-robust) of each (landmark, kf) observation, and
    whether it is a stereo observation; `right_sigma(kf)` the sigma of uR (default `sigma`). A point
    at or behind the camera gets chi2 = inf."""
    n = len(obs)
    if n == 0:
        return np.zeros(0), np.zeros(0, bool)
    kfs = {kf: i for i, kf in enumerate(dict.fromkeys(kf for _, kf in obs))}
    T = np.stack([poses[kf] for kf in kfs])
    row = np.fromiter((kfs[kf] for _, kf in obs), np.intp, n)
    P = np.array([points[lm] for lm, _ in obs], float).reshape(n, 3)
    meas = np.array([(o.uL, o.uR, o.v) for o in (tracks.observations(lm)[kf] for lm, kf in obs)], float)
    sig = np.full((n, 3), float(sigma))
    if right_sigma is not None:
        sig[:, 1] = [right_sigma(kf) for _, kf in obs]
    return reprojection_chi2(T[row], P, meas, sig, camera), ~np.isnan(meas[:, 1])


def reprojection_chi2(T_w_c: np.ndarray, points_w: np.ndarray, meas: np.ndarray, sigma: np.ndarray,
                      camera: StereoCamera) -> np.ndarray:
    """`observation_chi2` on arrays: per observation row its camera's pose (M,4,4), its landmark
    (M,3), its measurement (uL, uR, v) (M,3) (uR NaN: monocular) and sigmas (M,3)."""
    R, t = T_w_c[:, :3, :3], T_w_c[:, :3, 3]
    p_c = np.einsum("nji,nj->ni", R, points_w - t)          # R^T (p_w - t): world -> camera
    uL, v, uR = project_stereo(camera, p_c)
    stereo = ~np.isnan(meas[:, 1])
    e = np.stack([(uL - meas[:, 0]) / sigma[:, 0], np.where(stereo, uR - meas[:, 1], 0.0) / sigma[:, 1],
                  (v - meas[:, 2]) / sigma[:, 2]], axis=1)
    chi2 = np.sum(e * e, axis=1)
    chi2[~(p_c[:, 2] > 0)] = np.inf
    return chi2
