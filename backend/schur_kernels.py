"""The observation factors' loops of `backend.schur_ba`, compiled (numba).

In NumPy each LM iteration of a local BA window (about 2800 observations of 1000 landmarks over
15 poses) was some forty array passes over small blocks, and the landmarks' elimination built a
dense matrix of every landmark's rows over every pose's columns to form the reduced system. Here
one pass over the observation rows evaluates or linearises them, and the elimination takes each
landmark's rows against each other: the poses' blocks it touches, nothing else. The formulas and
GTSAM's conventions are those documented in `backend.schur_ba`. Compiled on first use and cached
beside this file (`load` compiles or loads them ahead of time).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# numpy's error model: a division by 0 gives inf or NaN (a failed pivot, refused by its test) and never raises
_jit = njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _camera_point(T, P, kf, lm, m, pc):
    """p_c = R^T (p_w - t) of row m (pose T[kf[m]], landmark P[lm[m]]) into pc."""
    R = T[kf[m]]
    dx, dy, dz = P[lm[m], 0] - R[0, 3], P[lm[m], 1] - R[1, 3], P[lm[m], 2] - R[2, 3]
    pc[0] = R[0, 0] * dx + R[1, 0] * dy + R[2, 0] * dz
    pc[1] = R[0, 1] * dx + R[1, 1] * dy + R[2, 1] * dz
    pc[2] = R[0, 2] * dx + R[1, 2] * dy + R[2, 2] * dz


@_jit
def _whitened(pc, meas, sigma, m, fx, fy, cx, cy, baseline, e):
    """Row m's whitened error into e (GTSAM's: the constant 2 fx behind the camera, uR's 0 for a
    monocular row); returns (in front, monocular)."""
    x, y, z = pc[0], pc[1], pc[2]
    mono = math.isnan(meas[m, 1])
    front = z > 0
    if front:
        uL = fx * x / z + cx
        v = fy * y / z + cy
        uR = uL - fx * baseline / z
        e[0] = (uL - meas[m, 0]) / sigma[m, 0]
        e[1] = 0.0 if mono else (uR - meas[m, 1]) / sigma[m, 1]
        e[2] = (v - meas[m, 2]) / sigma[m, 2]
    else:
        e[0] = 2.0 * fx / sigma[m, 0]
        e[1] = 0.0 if mono else 2.0 * fx / sigma[m, 1]
        e[2] = 2.0 * fx / sigma[m, 2]
    return front, mono


@_jit
def _huber(d, k):
    return 0.5 * d * d if d <= k else k * (d - 0.5 * k)


@_jit
def observation_error(T, P, kf, lm, meas, sigma, fx, fy, cx, cy, baseline, huber_k):
    """The observation factors' total error: each row's Huber loss of its whitened error."""
    pc, e = np.empty(3), np.empty(3)
    total = 0.0
    for m in range(len(kf)):
        _camera_point(T, P, kf, lm, m, pc)
        _whitened(pc, meas, sigma, m, fx, fy, cx, cy, baseline, e)
        total += _huber(math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), huber_k)
    return total


@_jit
def linearize(T, P, kf, lm, meas, sigma, fx, fy, cx, cy, baseline, huber_k, n_landmarks):
    """Each row's whitened, Huber-reweighted blocks A_pose (M,3,6), A_lm (M,3,3), b (M,3) and the
    undamped normal equations' blocks they make: H_ll (N,3,3), g_l (N,3), W = A_lm^T A_pose
    (M,3,6), and the poses' diagonal blocks H_pp (K,6,6) and gradients g_p (K,6)."""
    M, K = len(kf), len(T)
    A_pose, A_lm, b = np.zeros((M, 3, 6)), np.zeros((M, 3, 3)), np.empty((M, 3))
    Hll, gl = np.zeros((n_landmarks, 3, 3)), np.zeros((n_landmarks, 3))
    W = np.empty((M, 3, 6))
    Hpp, gp = np.zeros((K, 6, 6)), np.zeros((K, 6))
    pc, e, w = np.empty(3), np.empty(3), np.empty(3)
    for m in range(M):
        _camera_point(T, P, kf, lm, m, pc)
        front, mono = _whitened(pc, meas, sigma, m, fx, fy, cx, cy, baseline, e)
        d = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        sw = 1.0 if d <= huber_k else math.sqrt(huber_k / max(d, 1e-300))
        for i in range(3):
            b[m, i] = -sw * e[i]
        if front:
            x, y, z = pc[0], pc[1], pc[2]
            zi = 1.0 / z
            for i in range(3):
                w[i] = sw / sigma[m, i]
            if mono:
                w[1] = 0.0
            # d residual / d p_c, row by row: [a0, 0, c0], [a1, 0, c1], [0, a2, c2]
            a0, a1, a2 = w[0] * fx * zi, w[1] * fx * zi, w[2] * fy * zi
            c0, c1, c2 = -a0 * x * zi, -a1 * (x - baseline) * zi, -a2 * y * zi
            # d p_c / d xi = [[p_c]x, -I], so d residual / d xi = [Jp [p_c]x, -Jp]
            Ap = A_pose[m]
            Ap[0, 0], Ap[0, 1], Ap[0, 2], Ap[0, 3], Ap[0, 5] = -c0 * y, c0 * x - a0 * z, a0 * y, -a0, -c0
            Ap[1, 0], Ap[1, 1], Ap[1, 2], Ap[1, 3], Ap[1, 5] = -c1 * y, c1 * x - a1 * z, a1 * y, -a1, -c1
            Ap[2, 0], Ap[2, 1], Ap[2, 2], Ap[2, 4], Ap[2, 5] = a2 * z - c2 * y, c2 * x, -a2 * x, -a2, -c2
            R = T[kf[m]]
            for j in range(3):                 # A_lm = Jp R^T
                A_lm[m, 0, j] = a0 * R[j, 0] + c0 * R[j, 2]
                A_lm[m, 1, j] = a1 * R[j, 0] + c1 * R[j, 2]
                A_lm[m, 2, j] = a2 * R[j, 1] + c2 * R[j, 2]
        l, k = lm[m], kf[m]
        Al, Ap, bm = A_lm[m], A_pose[m], b[m]
        for i in range(3):
            for j in range(i, 3):              # the upper triangle; mirrored below
                Hll[l, i, j] += Al[0, i] * Al[0, j] + Al[1, i] * Al[1, j] + Al[2, i] * Al[2, j]
            gl[l, i] += Al[0, i] * bm[0] + Al[1, i] * bm[1] + Al[2, i] * bm[2]
            for j in range(6):
                W[m, i, j] = Al[0, i] * Ap[0, j] + Al[1, i] * Ap[1, j] + Al[2, i] * Ap[2, j]
        for i in range(6):
            for j in range(i, 6):
                Hpp[k, i, j] += Ap[0, i] * Ap[0, j] + Ap[1, i] * Ap[1, j] + Ap[2, i] * Ap[2, j]
            gp[k, i] += Ap[0, i] * bm[0] + Ap[1, i] * bm[1] + Ap[2, i] * bm[2]
    for H in (Hll, Hpp):
        for n in range(H.shape[0]):
            for i in range(H.shape[1]):
                for j in range(i):
                    H[n, i, j] = H[n, j, i]
    return A_pose, A_lm, b, Hll, gl, W, Hpp, gp


@_jit
def _cholesky3(H, lam, L):
    """The lower Cholesky factor of H + lam I (3x3) into L; False where GTSAM's test of a landmark
    eliminated alone (choleskyPartial) refuses it: no factor, or a last pivot 2^12 times smaller
    than the one before it."""
    l00 = math.sqrt(H[0, 0] + lam) if H[0, 0] + lam >= 0 else math.nan
    l10, l20 = H[0, 1] / l00, H[0, 2] / l00
    s11 = H[1, 1] + lam - l10 * l10
    l11 = math.sqrt(s11) if s11 >= 0 else math.nan
    l21 = (H[1, 2] - l20 * l10) / l11
    s22 = H[2, 2] + lam - l20 * l20 - l21 * l21
    l22 = math.sqrt(s22) if s22 >= 0 else math.nan
    if not (l00 > 0 and l11 > 0 and l22 > 0):
        return False
    if not (math.frexp(l11)[1] - math.frexp(l22)[1] < 12):
        return False
    L[0], L[1], L[2], L[3], L[4], L[5] = l00, l10, l20, l11, l21, l22
    return True


@_jit
def _forward(L, B, out):
    """L^-1 B for a (3, n) right-hand side B."""
    for c in range(B.shape[1]):
        y0 = B[0, c] / L[0]
        y1 = (B[1, c] - L[1] * y0) / L[3]
        out[0, c], out[1, c], out[2, c] = y0, y1, (B[2, c] - L[2] * y0 - L[4] * y1) / L[5]


@_jit
def reduce_landmarks(Hll, gl, W, kf, starts, lam, S, rhs):
    """Eliminate every landmark from the damped system: with H_ll + lam I = L L^T per landmark and
    Y = L^-1 W per row, subtract Y_a^T Y_b from S's (pose a, pose b) block for every pair of the
    landmark's rows and Y_a^T L^-1 g_l from rhs (S: (6K,6K), rhs: (6K,), both in place). Returns
    (ok, L's six entries (N,6), Y (M,3,6), L^-1 g_l (N,3)); not ok where a landmark's block fails
    `_cholesky3`'s test."""
    N, M = len(Hll), len(kf)
    Lf, Y, z = np.empty((N, 6)), np.empty((M, 3, 6)), np.empty((N, 3))
    g = np.empty((3, 1))
    zc = np.empty((3, 1))
    for n in range(N):
        if not _cholesky3(Hll[n], lam, Lf[n]):
            return False, Lf, Y, z
        r0, r1 = starts[n], (starts[n + 1] if n + 1 < N else M)
        for i in range(3):
            g[i, 0] = gl[n, i]
        _forward(Lf[n], g, zc)
        for i in range(3):
            z[n, i] = zc[i, 0]
        for r in range(r0, r1):
            _forward(Lf[n], W[r], Y[r])
        for a in range(r0, r1):
            ca = 6 * kf[a]
            Ya = Y[a]
            for i in range(6):
                rhs[ca + i] -= Ya[0, i] * z[n, 0] + Ya[1, i] * z[n, 1] + Ya[2, i] * z[n, 2]
            for bb in range(a, r1):            # each pair once: (a, b) and its mirror (b, a)
                cb = 6 * kf[bb]
                Yb = Y[bb]
                for i in range(6):
                    for j in range(i if bb == a else 0, 6):
                        v = Ya[0, i] * Yb[0, j] + Ya[1, i] * Yb[1, j] + Ya[2, i] * Yb[2, j]
                        S[ca + i, cb + j] -= v
                        if bb != a or j != i:
                            S[cb + j, ca + i] -= v
    return True, Lf, Y, z


@_jit
def back_substitute(Lf, Y, z, kf, starts, dp):
    """The landmarks' steps L^-T (L^-1 g_l - sum of Y dp over the landmark's rows), (N,3), given
    the poses' steps dp (6K,)."""
    N, M = len(Lf), len(kf)
    dl = np.empty((N, 3))
    for n in range(N):
        r0, r1 = starts[n], (starts[n + 1] if n + 1 < N else M)
        y0, y1, y2 = z[n, 0], z[n, 1], z[n, 2]
        for r in range(r0, r1):
            c = 6 * kf[r]
            for j in range(6):
                y0 -= Y[r, 0, j] * dp[c + j]
                y1 -= Y[r, 1, j] * dp[c + j]
                y2 -= Y[r, 2, j] * dp[c + j]
        l00, l10, l20, l11, l21, l22 = Lf[n, 0], Lf[n, 1], Lf[n, 2], Lf[n, 3], Lf[n, 4], Lf[n, 5]
        x2 = y2 / l22
        x1 = (y1 - l21 * x2) / l11
        dl[n, 0], dl[n, 1], dl[n, 2] = (y0 - l10 * x1 - l20 * x2) / l00, x1, x2
    return dl


@_jit
def linear_error(A_pose, A_lm, b, kf, lm, dp, dl):
    """|A dx - b|^2 of the observation rows (not halved)."""
    total = 0.0
    for m in range(len(kf)):
        c, n = 6 * kf[m], lm[m]
        for i in range(3):
            r = -b[m, i]
            for j in range(3):
                r += A_lm[m, i, j] * dl[n, j]
            for j in range(6):
                r += A_pose[m, i, j] * dp[c + j]
            total += r * r
    return total


def load() -> None:
    """Compile the kernels for `backend.schur_ba`'s argument types (or load them from the cache)."""
    T, P = np.eye(4)[None].copy(), np.array([[0.0, 0.0, 5.0]])
    idx = np.zeros(1, np.intp)
    meas, sigma = np.array([[1.0, 0.5, 1.0]]), np.ones((1, 3))
    observation_error(T, P, idx, idx, meas, sigma, 1.0, 1.0, 0.0, 0.0, 0.1, 0.5)
    A_pose, A_lm, b, Hll, gl, W, Hpp, gp = linearize(T, P, idx, idx, meas, sigma, 1.0, 1.0, 0.0, 0.0, 0.1, 0.5, 1)
    _, Lf, Y, z = reduce_landmarks(Hll, gl, W, idx, idx, 1.0, np.eye(6), np.zeros(6))
    back_substitute(Lf, Y, z, idx, idx, np.zeros(6))
    linear_error(A_pose, A_lm, b, idx, idx, np.zeros(6), np.zeros((1, 3)))
