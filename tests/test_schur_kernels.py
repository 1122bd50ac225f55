"""The compiled elimination of `backend.schur_kernels` against a dense solve of the same system."""

import numpy as np

from backend.schur_kernels import back_substitute, reduce_landmarks


def _system(rng, n_landmarks=6, n_poses=4):
    """Rows grouped by landmark (2-3 poses each), SPD landmark blocks, and the dense H, g they make."""
    kf, lm = [], []
    for n in range(n_landmarks):
        for k in sorted(rng.choice(n_poses, rng.integers(2, 4), replace=False)):
            kf.append(k)
            lm.append(n)
    kf, lm = np.array(kf, np.intp), np.array(lm, np.intp)
    A = rng.normal(size=(n_landmarks, 5, 3))
    Hll = A.transpose(0, 2, 1) @ A
    gl = rng.normal(size=(n_landmarks, 3))
    W = rng.normal(size=(len(kf), 3, 6))
    B = rng.normal(size=(40, 6 * n_poses))
    Hpp = B.T @ B
    gp = rng.normal(size=6 * n_poses)
    D = 3 * n_landmarks
    H = np.zeros((D + 6 * n_poses, D + 6 * n_poses))
    for n in range(n_landmarks):
        H[3 * n:3 * n + 3, 3 * n:3 * n + 3] = Hll[n]
    for r, (k, n) in enumerate(zip(kf, lm)):
        H[3 * n:3 * n + 3, D + 6 * k:D + 6 * k + 6] = W[r]
        H[D + 6 * k:D + 6 * k + 6, 3 * n:3 * n + 3] = W[r].T
    H[D:, D:] = Hpp
    starts = np.flatnonzero(np.r_[True, np.diff(lm) != 0])
    return kf, lm, starts, Hll, gl, W, Hpp, gp, H, np.r_[gl.reshape(-1), gp]


def test_the_landmarks_elimination_solves_the_damped_system():
    rng = np.random.default_rng(0)
    kf, lm, starts, Hll, gl, W, Hpp, gp, H, g = _system(rng)
    lam = 0.3
    S, rhs = Hpp + lam * np.eye(len(Hpp)), gp.copy()
    ok, Lf, Y, z = reduce_landmarks(Hll, gl, W, kf, starts, lam, S, rhs)
    assert ok
    assert np.array_equal(S, S.T)                                     # each pair's block and its mirror alike
    dp = np.linalg.solve(S, rhs)
    dl = back_substitute(Lf, Y, z, kf, starts, dp)
    x = np.linalg.solve(H + lam * np.eye(len(H)), g)
    assert np.abs(dl.reshape(-1) - x[:3 * len(Hll)]).max() < 1e-10
    assert np.abs(dp - x[3 * len(Hll):]).max() < 1e-10


def test_a_landmark_block_that_fails_gtsams_pivot_test_is_refused():
    rng = np.random.default_rng(1)
    kf, lm, starts, Hll, gl, W, Hpp, gp, _, _ = _system(rng)
    Hll[2] = np.diag([1.0, 1.0, 2.0 ** -26])          # last pivot 2^13 below the one before it
    ok = reduce_landmarks(Hll, gl, W, kf, starts, 0.0, Hpp.copy(), gp.copy())[0]
    assert not ok
    Hll[2] = np.diag([1.0, 1.0, -1.0])                # no Cholesky factor
    assert not reduce_landmarks(Hll, gl, W, kf, starts, 0.0, Hpp.copy(), gp.copy())[0]
    assert reduce_landmarks(Hll, gl, W, kf, starts, 2.0, Hpp.copy(), gp.copy())[0]     # damped enough
