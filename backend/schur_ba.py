"""The local bundle adjustment's solver: GTSAM's Levenberg-Marquardt, step for step, on the
stereo / monocular observation factors of `backend.graph`, with the landmarks eliminated first
(the Schur complement) and every observation factor evaluated at once in numpy.

A local BA window is a few poses and about a thousand landmarks. GTSAM eliminates that graph
with its general multifrontal Cholesky, building and factoring a clique per landmark in every
iteration; here each landmark's 3x3 block is inverted in one batched call and the poses' reduced
system (6 per optimised keyframe) is solved densely: the same steps at a fraction of the cost
(tools/bench_backend.py). The algorithm is GTSAM's own (LevenbergMarquardtOptimizer with its
default parameters): lambda from 1e-5, x10 / /10, a step accepted when its model fidelity exceeds
1e-3, GTSAM's stopping rules, the Huber kernel re-weighting each factor's whitened block, a point
at or behind a camera giving the constant error 2 fx with zero Jacobians, a step refused as
indeterminant where a landmark's block fails GTSAM's pivot test. The few factors between poses
alone (the priors that hold keyframes, odometry between factors) are GTSAM's own factors,
evaluated and linearised by GTSAM, and Pose3's retraction is GTSAM's. The results agree with
GTSAM's to rounding (tests/test_schur_ba.py); GTSAM's pivot test on the poses' clique is not
repeated (its order of the poses is COLAMD's), so the two can part where that test refuses a step.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import gtsam
import numpy as np

from backend.graph import X, Between, FactorModels
from backend.tracks import Tracks
from frontend.geometry import project_stereo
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
              fixed_kfs: list[int], landmarks: list[int], betweens: Iterable[Between] = ()
              ) -> tuple[BAArrays, list[tuple[int, int]]]:
    """The problem `build_ba_problem` would make: its observation factors of `landmarks` as arrays
    (the same rows, in its order, with the same sigmas), its priors holding `fixed_kfs` and its
    between factors; and the (landmark, kf id) of each observation row."""
    kfs = list(variable_kfs) + list(fixed_kfs)
    in_graph = set(kfs)
    pose_factors = [gtsam.PriorFactorPose3(X(k), gtsam.Pose3(poses[k]), models.fixed) for k in fixed_kfs]
    pose_factors += [b.factor() for b in betweens if b.a in in_graph and b.b in in_graph]
    k_index = {k: i for i, k in enumerate(kfs)}
    use_mono = models.cfg.use_mono_observations
    sigma = models.cfg.pixel_sigma
    obs, rows, lm_rows = [], [], []
    for j, lm in enumerate(landmarks):
        for kf_id, o in tracks.observations(lm).items():
            if not (use_mono or o.is_stereo):
                continue
            obs.append((lm, kf_id))
            lm_rows.append(j)
            rows.append((o.uL, o.uR, o.v, models.right_sigma(kf_id) if o.is_stereo else sigma))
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
    """Whitened, Huber-reweighted Jacobian blocks of every observation, and the pose factors'
    rows over all poses, at one estimate: the system A dx = b."""

    def __init__(self, A_pose: np.ndarray, A_lm: np.ndarray, b: np.ndarray, A_pf: np.ndarray,
                 b_pf: np.ndarray) -> None:
        self.A_pose, self.A_lm, self.b = A_pose, A_lm, b                # (M,3,6), (M,3,3), (M,3)
        self.A_pf, self.b_pf = A_pf, b_pf                                # (D, 6K), (D,)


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


def _evaluate(p: BAArrays, T: np.ndarray, P: np.ndarray, cam: StereoCamera, huber_k: float,
              jacobians: bool) -> tuple[float, _Linearization | None]:
    """The graph's error (GTSAM's: each observation factor's Huber loss of its whitened error, and
    the pose factors' own) and, with `jacobians`, its linearization."""
    R, t = T[p.kf, :3, :3], T[p.kf, :3, 3]
    pc = np.einsum("mji,mj->mi", R, P[p.lm] - t)          # R^T (p_w - t)
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    front = z > 0
    zi = np.where(front, 1.0 / np.where(front, z, 1.0), 0.0)
    mono = np.isnan(p.meas[:, 1])
    uL, v, uR = project_stereo(cam, pc)
    r = np.stack([uL - p.meas[:, 0], np.where(mono, 0.0, uR - p.meas[:, 1]), v - p.meas[:, 2]], axis=1)
    r[~front] = 2.0 * cam.fx                               # GTSAM's error behind the camera
    r[~front & mono, 1] = 0.0
    e = r / p.sigma
    d = np.sqrt(np.einsum("mi,mi->m", e, e))
    pf_error, A_pf, b_pf = _pose_factors(p, T, jacobians)
    error = float(np.sum(np.where(d <= huber_k, 0.5 * d * d, huber_k * (d - 0.5 * huber_k)))) + pf_error
    if not jacobians:
        return error, None
    sw = np.sqrt(np.where(d <= huber_k, 1.0, huber_k / np.maximum(d, 1e-300)))
    Jp = np.zeros((len(z), 3, 3))                           # d residual / d p_c
    Jp[:, 0, 0] = Jp[:, 1, 0] = cam.fx * zi
    Jp[:, 0, 2] = -cam.fx * x * zi * zi
    Jp[:, 1, 2] = -cam.fx * (x - cam.baseline) * zi * zi
    Jp[:, 2, 1] = cam.fy * zi
    Jp[:, 2, 2] = -cam.fy * y * zi * zi
    Jp[mono, 1] = 0.0
    Jp[~front] = 0.0
    Jp *= (sw[:, None] / p.sigma)[:, :, None]
    dpc = np.zeros((len(z), 3, 6))                          # d p_c / d xi: [p_c]x, -I
    dpc[:, 0, 1], dpc[:, 0, 2] = -z, y
    dpc[:, 1, 0], dpc[:, 1, 2] = z, -x
    dpc[:, 2, 0], dpc[:, 2, 1] = -y, x
    dpc[:, 0, 3] = dpc[:, 1, 4] = dpc[:, 2, 5] = -1.0
    return error, _Linearization(Jp @ dpc, Jp @ R.transpose(0, 2, 1), -sw[:, None] * e, A_pf, b_pf)


def _inv3(H: np.ndarray) -> np.ndarray:
    """Inverses of (N, 3, 3) matrices (the adjugate over the determinant)."""
    a, b, c = H[:, 0, 0], H[:, 0, 1], H[:, 0, 2]
    d, e, f = H[:, 1, 0], H[:, 1, 1], H[:, 1, 2]
    g, h, i = H[:, 2, 0], H[:, 2, 1], H[:, 2, 2]
    adj = np.stack([e * i - f * h, c * h - b * i, b * f - c * e,
                    f * g - d * i, a * i - c * g, c * d - a * f,
                    d * h - e * g, b * g - a * h, a * e - b * d], axis=1).reshape(-1, 3, 3)
    return adj / (a * adj[:, 0, 0] + b * adj[:, 1, 0] + c * adj[:, 2, 0])[:, None, None]


def _determinate(H: np.ndarray) -> bool:
    """GTSAM's test of a landmark eliminated alone (choleskyPartial): its 3x3 block has a Cholesky
    factor, and the factor's last pivot is not 2^12 times smaller than the one before it."""
    with np.errstate(invalid="ignore", divide="ignore"):       # a failed pivot is NaN or inf: refused below
        l00 = np.sqrt(H[:, 0, 0])
        l10, l20 = H[:, 0, 1] / l00, H[:, 0, 2] / l00
        l11 = np.sqrt(H[:, 1, 1] - l10 * l10)
        l22 = np.sqrt(H[:, 2, 2] - l20 * l20 - ((H[:, 1, 2] - l20 * l10) / l11) ** 2)
        if not np.all((l00 > 0) & (l11 > 0) & (l22 > 0)):
            return False
    return bool(np.all(np.frexp(l11)[1] - np.frexp(l22)[1] < 12))


class _Structure:
    """What stays the same over one optimisation: each landmark's first row, and the rows of each pose."""

    def __init__(self, p: BAArrays) -> None:
        self.starts = np.flatnonzero(np.r_[True, np.diff(p.lm) != 0]) if len(p.lm) else np.zeros(0, np.intp)
        if len(self.starts) != len(p.points_w) or not np.all(p.lm[self.starts] == np.arange(len(self.starts))):
            raise ValueError("every landmark needs observations, and the rows must be grouped by landmark")
        order = np.argsort(p.kf, kind="stable")
        bounds = np.searchsorted(p.kf[order], np.arange(len(p.T_w_c) + 1))
        self.pose_rows = [order[bounds[k]:bounds[k + 1]] for k in range(len(p.T_w_c))]


def _solve(p: BAArrays, lin: _Linearization, lam: float, st: _Structure) -> tuple[np.ndarray, np.ndarray] | None:
    """The damped normal equations (H + lam I) dx = A^T b with the landmarks eliminated first:
    (pose steps (K,6), landmark steps (N,3)), or None where GTSAM finds the system indeterminant
    (a landmark's block fails `_determinate`, or the reduced system is not positive definite).
    With W the landmark-pose blocks of H (one per observation: A_lm^T A_pose) as a dense (3N, 6K)
    matrix, the reduced system is S = H_pp - W^T H_ll^-1 W."""
    N, K = len(st.starts), len(p.T_w_c)
    At_l = lin.A_lm.transpose(0, 2, 1)
    Hll = np.add.reduceat(At_l @ lin.A_lm, st.starts, axis=0) + lam * np.eye(3)
    if not _determinate(Hll):
        return None
    Hinv = _inv3(Hll)
    gl = np.add.reduceat(np.einsum("mji,mj->mi", lin.A_lm, lin.b), st.starts, axis=0)
    Wm = At_l @ lin.A_pose                                  # (M, 3, 6)
    W = np.zeros((N, 3, K, 6))
    W[p.lm, :, p.kf] = Wm
    V = np.zeros((N, 3, K, 6))                              # H_ll^-1 W
    V[p.lm, :, p.kf] = Hinv[p.lm] @ Wm
    W, V = W.reshape(3 * N, 6 * K), V.reshape(3 * N, 6 * K)
    S = -(W.T @ V)
    gp = np.empty((K, 6))
    for k, rows in enumerate(st.pose_rows):
        A = lin.A_pose[rows].reshape(-1, 6)
        S[6 * k:6 * k + 6, 6 * k:6 * k + 6] += A.T @ A
        gp[k] = A.T @ lin.b[rows].reshape(-1)
    S += lin.A_pf.T @ lin.A_pf
    S[np.diag_indices(6 * K)] += lam
    rhs = gp.reshape(-1) + lin.A_pf.T @ lin.b_pf - V.T @ gl.reshape(-1)
    try:
        Lc = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None
    dp = np.linalg.solve(Lc.T, np.linalg.solve(Lc, rhs))
    dl = np.einsum("nij,nj->ni", Hinv, gl - (W @ dp).reshape(N, 3))
    return dp.reshape(K, 6), dl


def _linear_error(p: BAArrays, lin: _Linearization, dp: np.ndarray, dl: np.ndarray) -> float:
    """0.5 |A dx - b|^2 of the undamped linearization."""
    r = np.einsum("mij,mj->mi", lin.A_lm, dl[p.lm]) + np.einsum("mij,mj->mi", lin.A_pose, dp[p.kf]) - lin.b
    r_pf = lin.A_pf @ dp.reshape(-1) - lin.b_pf
    return 0.5 * float(np.einsum("mi,mi->", r, r) + r_pf @ r_pf)


def _retract(T: np.ndarray, P: np.ndarray, dp: np.ndarray, dl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T2 = np.stack([gtsam.Pose3(T[k]).retract(dp[k]).matrix() for k in range(len(T))])
    return T2, P + dl


def levenberg_marquardt(p: BAArrays, cam: StereoCamera, huber_k: float, max_iterations: int,
                        relative_tol: float, absolute_tol: float = 1e-12
                        ) -> tuple[np.ndarray, np.ndarray, float, float, int]:
    """(poses (K,4,4), points (N,3), error before, error after, iterations): GTSAM's
    LevenbergMarquardtOptimizer on this problem, iterations counting the accepted steps."""
    T, P = p.T_w_c.copy(), p.points_w.copy()
    st = _Structure(p)
    error = e0 = _evaluate(p, T, P, cam, huber_k, False)[0]
    lam, iterations = LAMBDA_INITIAL, 0
    if error <= 0.0 or max_iterations <= 0:
        return T, P, e0, error, 0
    while True:
        current = error
        _, lin = _evaluate(p, T, P, cam, huber_k, True)
        old_linear = 0.5 * float(np.einsum("mi,mi->", lin.b, lin.b) + lin.b_pf @ lin.b_pf)
        while True:                                         # GTSAM's tryLambda
            success = stop = False
            solved = _solve(p, lin, lam, st)
            if solved is not None:
                dp, dl = solved
                linear_change = old_linear - _linear_error(p, lin, dp, dl)
                if linear_change >= 0:
                    T2, P2 = _retract(T, P, dp, dl)
                    new_error = _evaluate(p, T2, P2, cam, huber_k, False)[0]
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
