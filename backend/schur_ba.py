"""The bundle adjustments' solver (the local BA's windows and the final BA): GTSAM's
Levenberg-Marquardt, step for step, on the stereo / monocular observation factors of
`backend.graph`, with the landmarks eliminated first (the Schur complement) and every
observation factor evaluated at once in numpy.

A local BA window is a few poses and about a thousand landmarks. GTSAM eliminates that graph
with its general multifrontal Cholesky, building and factoring a clique per landmark in every
iteration; here the landmarks' 3x3 blocks are factored in one batched call and the poses' reduced
system (6 per optimised keyframe) is solved densely: the same steps at a fraction of the cost
(tools/bench_backend.py). The final BA's thousands of landmarks are eliminated a chunk at a time,
each chunk over the few keyframes that observe it. The algorithm is GTSAM's own (LevenbergMarquardtOptimizer with its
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
from scipy.linalg import solve_triangular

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
    w = np.where(front[:, None], sw[:, None] / p.sigma, 0.0)   # each row's weight; none behind the camera
    w[mono, 1] = 0.0
    # d residual / d p_c, row by row: [a0, 0, c0], [a1, 0, c1], [0, a2, c2]
    a0, a1, a2 = w[:, 0] * cam.fx * zi, w[:, 1] * cam.fx * zi, w[:, 2] * cam.fy * zi
    c0, c1, c2 = -a0 * x * zi, -a1 * (x - cam.baseline) * zi, -a2 * y * zi
    Jp = np.zeros((len(z), 3, 3))
    Jp[:, 0, 0], Jp[:, 0, 2] = a0, c0
    Jp[:, 1, 0], Jp[:, 1, 2] = a1, c1
    Jp[:, 2, 1], Jp[:, 2, 2] = a2, c2
    # d p_c / d xi = [[p_c]x, -I], so d residual / d xi = [Jp [p_c]x, -Jp]
    A_pose = np.empty((len(z), 3, 6))
    A_pose[:, 0, 0], A_pose[:, 0, 1], A_pose[:, 0, 2] = -c0 * y, c0 * x - a0 * z, a0 * y
    A_pose[:, 1, 0], A_pose[:, 1, 1], A_pose[:, 1, 2] = -c1 * y, c1 * x - a1 * z, a1 * y
    A_pose[:, 2, 0], A_pose[:, 2, 1], A_pose[:, 2, 2] = a2 * z - c2 * y, c2 * x, -a2 * x
    A_pose[:, :, 3:] = -Jp
    return error, _Linearization(A_pose, Jp @ R.transpose(0, 2, 1), -sw[:, None] * e, A_pf, b_pf)


def _cholesky3(H: np.ndarray) -> tuple[np.ndarray, ...] | None:
    """The lower Cholesky factors L (H = L L^T) of (N, 3, 3) blocks as their six entries
    (l00, l10, l20, l11, l21, l22), or None where GTSAM's test of a landmark eliminated alone
    (choleskyPartial) refuses one: a block without a Cholesky factor, or whose factor's last
    pivot is 2^12 times smaller than the one before it."""
    with np.errstate(invalid="ignore", divide="ignore"):       # a failed pivot is NaN or inf: refused below
        l00 = np.sqrt(H[:, 0, 0])
        l10, l20 = H[:, 0, 1] / l00, H[:, 0, 2] / l00
        l11 = np.sqrt(H[:, 1, 1] - l10 * l10)
        l21 = (H[:, 1, 2] - l20 * l10) / l11
        l22 = np.sqrt(H[:, 2, 2] - l20 * l20 - l21 * l21)
        if not np.all((l00 > 0) & (l11 > 0) & (l22 > 0)):
            return None
    if not np.all(np.frexp(l11)[1] - np.frexp(l22)[1] < 12):
        return None
    return l00, l10, l20, l11, l21, l22


def _forward3(L: tuple[np.ndarray, ...], B: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """L^-1 B for (N, 3, ...) right-hand sides, or for (M, 3, ...) ones each with block `rows[m]`."""
    factors = (x if rows is None else x[rows] for x in L)
    l00, l10, l20, l11, l21, l22 = (x.reshape(x.shape + (1,) * (B.ndim - 2)) for x in factors)
    y0 = B[:, 0] / l00
    y1 = (B[:, 1] - l10 * y0) / l11
    y2 = (B[:, 2] - l20 * y0 - l21 * y1) / l22
    return np.stack([y0, y1, y2], axis=1)


def _backward3(L: tuple[np.ndarray, ...], y: np.ndarray) -> np.ndarray:
    """L^-T y for (N, 3) vectors."""
    l00, l10, l20, l11, l21, l22 = L
    x2 = y[:, 2] / l22
    x1 = (y[:, 1] - l21 * x2) / l11
    x0 = (y[:, 0] - l10 * x1 - l20 * x2) / l00
    return np.stack([x0, x1, x2], axis=1)


CHUNK_LANDMARKS = 2048    # landmarks per dense block of the elimination: a local window's are one block


class _Structure:
    """What stays the same over one optimisation: each landmark's first row, the rows of each
    pose, and the chunks of consecutive landmarks the elimination takes one at a time (each
    with its first and last landmark and row, the poses its rows observe and each row's index
    among those)."""

    def __init__(self, p: BAArrays) -> None:
        M, N = len(p.lm), len(p.points_w)
        self.starts = np.flatnonzero(np.r_[True, np.diff(p.lm) != 0]) if M else np.zeros(0, np.intp)
        if len(self.starts) != N or not np.all(p.lm[self.starts] == np.arange(len(self.starts))):
            raise ValueError("every landmark needs observations, and the rows must be grouped by landmark")
        order = np.argsort(p.kf, kind="stable")
        bounds = np.searchsorted(p.kf[order], np.arange(len(p.T_w_c) + 1))
        self.pose_rows = [order[bounds[k]:bounds[k + 1]] for k in range(len(p.T_w_c))]
        self.chunks = []
        for l0 in range(0, N, CHUNK_LANDMARKS):
            l1 = min(l0 + CHUNK_LANDMARKS, N)
            r0, r1 = self.starts[l0], (self.starts[l1] if l1 < N else M)
            poses, row_pose = np.unique(p.kf[r0:r1], return_inverse=True)
            self.chunks.append((l0, l1, r0, r1, poses, row_pose))


class _Normal:
    """The undamped normal equations H dx = A^T b of one linearization, in the blocks the
    elimination uses (shared by every lambda tried there): the landmarks' 3x3 blocks H_ll (N,3,3)
    and gradients g_l (N,3), the landmark-pose blocks W (one per observation: A_lm^T A_pose,
    (M,3,6)), and the poses' H_pp (6K,6K) and g_p (6K,)."""

    def __init__(self, p: BAArrays, lin: _Linearization, st: _Structure) -> None:
        At_l = lin.A_lm.transpose(0, 2, 1)
        self.Hll = np.add.reduceat(At_l @ lin.A_lm, st.starts, axis=0)
        self.gl = np.add.reduceat(np.einsum("mji,mj->mi", lin.A_lm, lin.b), st.starts, axis=0)
        self.W = At_l @ lin.A_pose
        self.Hpp = lin.A_pf.T @ lin.A_pf
        self.gp = lin.A_pf.T @ lin.b_pf
        for k, rows in enumerate(st.pose_rows):
            A = lin.A_pose[rows].reshape(-1, 6)
            self.Hpp[6 * k:6 * k + 6, 6 * k:6 * k + 6] += A.T @ A
            self.gp[6 * k:6 * k + 6] += A.T @ lin.b[rows].reshape(-1)


def _solve(p: BAArrays, ne: _Normal, lam: float, st: _Structure) -> tuple[np.ndarray, np.ndarray] | None:
    """The damped normal equations (H + lam I) dx = A^T b with the landmarks eliminated first:
    (pose steps (K,6), landmark steps (N,3)), or None where GTSAM finds the system indeterminant
    (a landmark's block fails `_cholesky3`'s test, or the reduced system is not positive definite).
    With H_ll = L L^T per landmark and U = L^-1 W as a dense matrix (a landmark's 3 rows, 6 columns
    per pose), the reduced system is S = H_pp - U^T U and its right-hand side g_p - U^T L^-1 g_l;
    U is built and applied a chunk of landmarks at a time, over the poses that chunk observes."""
    N, K = len(ne.Hll), len(p.T_w_c)
    L = _cholesky3(ne.Hll + lam * np.eye(3))
    if L is None:
        return None
    Y = _forward3(L, ne.W, p.lm)
    zl = _forward3(L, ne.gl)
    S, rhs = ne.Hpp.copy(), ne.gp.copy()
    S[np.diag_indices(6 * K)] += lam
    parts = []
    for l0, l1, r0, r1, poses, row_pose in st.chunks:
        U = np.zeros((l1 - l0, 3, len(poses), 6))
        U.transpose(0, 2, 1, 3)[p.lm[r0:r1] - l0, row_pose] = Y[r0:r1]
        U = U.reshape(3 * (l1 - l0), 6 * len(poses))
        cols = (6 * poses[:, None] + np.arange(6)).reshape(-1)
        S[np.ix_(cols, cols)] -= U.T @ U
        rhs[cols] -= U.T @ zl[l0:l1].reshape(-1)
        parts.append((U, cols))
    try:
        Lc = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None
    dp = solve_triangular(Lc, solve_triangular(Lc, rhs, lower=True, check_finite=False), lower=True, trans="T",
                          check_finite=False)
    Udp = np.concatenate([U @ dp[cols] for U, cols in parts]).reshape(N, 3) if parts else np.zeros((0, 3))
    return dp.reshape(K, 6), _backward3(L, zl - Udp)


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
        ne = _Normal(p, lin, st)
        while True:                                         # GTSAM's tryLambda
            success = stop = False
            solved = _solve(p, ne, lam, st)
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
