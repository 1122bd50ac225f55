"""The bundle adjustments' solver (the local BA's windows and the final BA): GTSAM's
Levenberg-Marquardt, step for step, on the stereo / monocular observation factors of
`backend.graph`, with the landmarks eliminated first (the Schur complement) and the observation
factors evaluated in compiled loops (`backend.schur_kernels`).

A local BA window is a few poses and about a thousand landmarks. GTSAM eliminates that graph
with its general multifrontal Cholesky, building and factoring a clique per landmark in every
iteration; here each landmark's 3x3 block is factored and eliminated into the blocks of the
poses it is seen from, and the poses' reduced system (6 per optimised keyframe) is solved
densely: the same steps at a fraction of the cost (tools/bench_backend.py). The algorithm is
GTSAM's own (LevenbergMarquardtOptimizer with its default parameters): lambda from 1e-5,
x10 / /10, a step accepted when its model fidelity exceeds 1e-3, GTSAM's stopping rules, the
Huber kernel re-weighting each factor's whitened block, a point at or behind a camera giving the
constant error 2 fx with zero Jacobians, a step refused as indeterminant where a landmark's block
fails GTSAM's pivot test. The few factors between poses alone (the priors that hold keyframes,
odometry between factors) are GTSAM's own factors, evaluated and linearised by GTSAM, and Pose3's
retraction is GTSAM's. The results agree with GTSAM's to rounding (tests/test_schur_ba.py);
GTSAM's pivot test on the poses' clique is not repeated (its order of the poses is COLAMD's), so
the two can part where that test refuses a step.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.linalg import solve_triangular

from backend import schur_kernels as kernels
from backend.graph import X, Between, FactorModels
from backend.tracks import Tracks
from frontend.types import StereoCamera

LAMBDA_INITIAL, LAMBDA_FACTOR, LAMBDA_MAX, MIN_MODEL_FIDELITY = 1e-5, 10.0, 1e5, 1e-3   # GTSAM's defaults


@dataclass
class BAArrays:
    """A bundle-adjustment problem as arrays. Observation rows are grouped by landmark."""

    T_w_c: np.ndarray        # (K, 4, 4) poses of every keyframe in the problem
    keys: list[int]          # (K,) their GTSAM keys
    pose_factors: list       # GTSAM factors on poses alone: priors holding keyframes, between factors
    points_w: np.ndarray     # (N, 3)
    kf: np.ndarray           # (M,) row's pose (index into T_w_c)
    lm: np.ndarray           # (M,) row's landmark (index into points_w), non-decreasing
    meas: np.ndarray         # (M, 3) uL, uR, v; uR NaN: a monocular observation
    sigma: np.ndarray        # (M, 3) pixel sigmas of uL, uR, v


def ba_arrays(tracks: Tracks, poses: dict[int, np.ndarray], models: FactorModels, variable_kfs: list[int],
              fixed_kfs: list[int], landmarks: list[int], betweens: Iterable[Between] = (),
              extra_factors: Iterable = ()) -> tuple[BAArrays, list[tuple[int, int]]]:
    """The problem `build_ba_problem` would make: its observation factors of `landmarks` as arrays
    (the same rows, in its order, with the same sigmas), its priors holding `fixed_kfs`, its
    between factors and `extra_factors` (GTSAM factors on poses, e.g. loops); and the
    (landmark, kf id) of each observation row."""
    kfs = list(variable_kfs) + list(fixed_kfs)
    in_graph = set(kfs)
    pose_factors = [gtsam.PriorFactorPose3(X(k), gtsam.Pose3(poses[k]), models.fixed) for k in fixed_kfs]
    pose_factors += [b.factor() for b in betweens if b.a in in_graph and b.b in in_graph]
    pose_factors += list(extra_factors)
    k_index = {k: i for i, k in enumerate(kfs)}
    use_mono = models.cfg.use_mono_observations
    sigma = models.cfg.pixel_sigma
    right_sigma = {k: models.right_sigma(k) for k in kfs}
    obs, rows, lm_rows = [], [], []
    for j, lm in enumerate(landmarks):
        for kf_id, o in tracks.observations(lm).items():
            if not (use_mono or o.is_stereo):
                continue
            obs.append((lm, kf_id))
            lm_rows.append(j)
            rows.append((o.uL, o.uR, o.v, right_sigma[kf_id] if o.is_stereo else sigma))
    a = np.array(rows, float).reshape(-1, 4)
    sig = np.full((len(a), 3), sigma)
    sig[:, 1] = a[:, 3]
    arrays = BAArrays(T_w_c=np.stack([poses[k] for k in kfs]).reshape(-1, 4, 4), keys=[X(k) for k in kfs],
                      pose_factors=pose_factors,
                      points_w=np.array([tracks.point_w(lm) for lm in landmarks], float).reshape(-1, 3),
                      kf=np.fromiter((k_index[kf] for _, kf in obs), np.intp, len(obs)),
                      lm=np.array(lm_rows, np.intp), meas=a[:, :3].copy(), sigma=sig)
    return arrays, obs


class _Linearization:
    """The system A dx = b at one estimate: each observation row's whitened, Huber-reweighted
    blocks (A_pose (M,3,6), A_lm (M,3,3), b (M,3)) and the pose factors' rows over all poses
    (A_pf (D,6K), b_pf (D,)); and the undamped normal equations H dx = A^T b in the blocks the
    elimination uses (shared by every lambda tried there): the landmarks' 3x3 blocks H_ll (N,3,3)
    and gradients g_l (N,3), the landmark-pose blocks W (one per row: A_lm^T A_pose, (M,3,6)), and
    the poses' H_pp (6K,6K) and g_p (6K,)."""

    def __init__(self, p: BAArrays, T: np.ndarray, P: np.ndarray, cam: StereoCamera, huber_k: float) -> None:
        _, self.A_pf, self.b_pf = _pose_factors(p, T, True)
        (self.A_pose, self.A_lm, self.b, self.Hll, self.gl, self.W, Hpp, gp) = kernels.linearize(
            T, P, p.kf, p.lm, p.meas, p.sigma, cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline, huber_k, len(P))
        self.Hpp = self.A_pf.T @ self.A_pf
        self.gp = self.A_pf.T @ self.b_pf + gp.reshape(-1)
        for k in range(len(T)):
            self.Hpp[6 * k:6 * k + 6, 6 * k:6 * k + 6] += Hpp[k]

    def error(self) -> float:
        """0.5 |b|^2: the linear model's error at dx = 0."""
        return 0.5 * float(np.einsum("mi,mi->", self.b, self.b) + self.b_pf @ self.b_pf)


def _pose_factors(p: BAArrays, T: np.ndarray, jacobians: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """The pose factors' error and (with `jacobians`) GTSAM's linearisation of them, stacked as
    rows over the 6K pose columns."""
    values = gtsam.Values()
    for key, T_k in zip(p.keys, T):
        values.insert(key, gtsam.Pose3(T_k))
    error = float(sum(f.error(values) for f in p.pose_factors))
    if not jacobians or not p.pose_factors:
        return error, np.zeros((0, 6 * len(T))), np.zeros(0)
    column = {key: 6 * i for i, key in enumerate(p.keys)}
    rows_A, rows_b = [], []
    for f in p.pose_factors:
        jf = f.linearize(values)
        A, b = jf.jacobian()
        full = np.zeros((len(b), 6 * len(T)))
        for n, key in enumerate(jf.keys()):
            full[:, column[key]:column[key] + 6] = A[:, 6 * n:6 * n + 6]
        rows_A.append(full)
        rows_b.append(b)
    return error, np.concatenate(rows_A), np.concatenate(rows_b)


def _error(p: BAArrays, T: np.ndarray, P: np.ndarray, cam: StereoCamera, huber_k: float) -> float:
    """The graph's error (GTSAM's): each observation factor's Huber loss of its whitened error,
    and the pose factors' own."""
    return (kernels.observation_error(T, P, p.kf, p.lm, p.meas, p.sigma, cam.fx, cam.fy, cam.cx, cam.cy,
                                      cam.baseline, huber_k) + _pose_factors(p, T, False)[0])


def _landmark_starts(p: BAArrays) -> np.ndarray:
    """Each landmark's first observation row."""
    M, N = len(p.lm), len(p.points_w)
    starts = np.flatnonzero(np.r_[True, np.diff(p.lm) != 0]) if M else np.zeros(0, np.intp)
    if len(starts) != N or not np.all(p.lm[starts] == np.arange(len(starts))):
        raise ValueError("every landmark needs observations, and the rows must be grouped by landmark")
    return starts


def _solve(p: BAArrays, lin: _Linearization, lam: float, starts: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray] | None:
    """The damped normal equations (H + lam I) dx = A^T b with the landmarks eliminated first:
    (pose steps (K,6), landmark steps (N,3)), or None where GTSAM finds the system indeterminant
    (a landmark's block fails GTSAM's pivot test, or the reduced system is not positive definite).
    With H_ll + lam I = L L^T per landmark and Y = L^-1 W per row, the reduced system is
    S = H_pp + lam I - sum of Y_a^T Y_b over each landmark's pairs of rows, and its right-hand side
    g_p - sum of Y^T L^-1 g_l (`schur_kernels.reduce_landmarks`)."""
    K = len(p.T_w_c)
    S, rhs = lin.Hpp.copy(), lin.gp.copy()
    S[np.diag_indices(6 * K)] += lam
    ok, Lf, Y, z = kernels.reduce_landmarks(lin.Hll, lin.gl, lin.W, p.kf, starts, lam, S, rhs)
    if not ok:
        return None
    try:
        Lc = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None
    dp = solve_triangular(Lc, solve_triangular(Lc, rhs, lower=True, check_finite=False), lower=True, trans="T",
                          check_finite=False)
    return dp.reshape(K, 6), kernels.back_substitute(Lf, Y, z, p.kf, starts, dp)


def _linear_error(p: BAArrays, lin: _Linearization, dp: np.ndarray, dl: np.ndarray) -> float:
    """0.5 |A dx - b|^2 of the undamped linearization."""
    r_pf = lin.A_pf @ dp.reshape(-1) - lin.b_pf
    rows = kernels.linear_error(lin.A_pose, lin.A_lm, lin.b, p.kf, p.lm, dp.reshape(-1), dl)
    return 0.5 * (rows + float(r_pf @ r_pf))


def _retract(T: np.ndarray, P: np.ndarray, dp: np.ndarray, dl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T2 = np.empty((len(T), 4, 4))             # C order (GTSAM's matrices are Eigen's column-major)
    for k in range(len(T)):
        T2[k] = gtsam.Pose3(T[k]).retract(dp[k]).matrix()
    return T2, P + dl


def levenberg_marquardt(p: BAArrays, cam: StereoCamera, huber_k: float, max_iterations: int,
                        relative_tol: float, absolute_tol: float = 1e-12
                        ) -> tuple[np.ndarray, np.ndarray, float, float, int]:
    """(poses (K,4,4), points (N,3), error before, error after, iterations): GTSAM's
    LevenbergMarquardtOptimizer on this problem, iterations counting the accepted steps."""
    T, P = p.T_w_c.copy(), p.points_w.copy()
    starts = _landmark_starts(p)
    error = e0 = _error(p, T, P, cam, huber_k)
    lam, iterations = LAMBDA_INITIAL, 0
    if error <= 0.0 or max_iterations <= 0:
        return T, P, e0, error, 0
    while True:
        current = error
        lin = _Linearization(p, T, P, cam, huber_k)
        old_linear = lin.error()
        while True:                                         # GTSAM's tryLambda
            success = stop = False
            solved = _solve(p, lin, lam, starts)
            if solved is not None:
                dp, dl = solved
                linear_change = old_linear - _linear_error(p, lin, dp, dl)
                if linear_change >= 0:
                    T2, P2 = _retract(T, P, dp, dl)
                    new_error = _error(p, T2, P2, cam, huber_k)
                    change = error - new_error
                    if linear_change > np.finfo(float).eps * old_linear:
                        success = change / linear_change > MIN_MODEL_FIDELITY
                    stop = abs(change) < relative_tol * error
            if success:
                T, P, error = T2, P2, new_error
                lam /= LAMBDA_FACTOR
                iterations += 1
                break
            if stop:
                break
            lam *= LAMBDA_FACTOR
            if lam >= LAMBDA_MAX:
                break
        decrease = current - error
        converged = (error <= 0.0 or (relative_tol > 0 and decrease / current <= relative_tol)
                     or decrease <= absolute_tol)
        if iterations >= max_iterations or converged or not np.isfinite(current):
            return T, P, e0, error, iterations
