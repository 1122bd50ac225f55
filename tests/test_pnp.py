"""PnP: exact synthetic poses recovered by both back ends, with and without outliers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from frontend.config import OdometryConfig, StereoConfig
from frontend.geometry import make_T, pose_error, project, transform_points
from frontend.pnp import reprojection_errors, solve_pnp
from frontend.stereo import StereoMatcher
from frontend.types import Features, Matches, StereoCamera

K = np.array([[400.0, 0.0, 239.5], [0.0, 400.0, 149.5], [0.0, 0.0, 1.0]])
T_CUR_REF = make_T(Rotation.from_euler("xyz", [2.0, -7.0, 1.5], degrees=True).as_matrix(), [0.35, -0.05, 0.6])


def _scene(n: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points in the reference frame that project into a 480x300 current image."""
    rng = np.random.default_rng(seed)
    pts_cur = np.stack([rng.uniform(-4, 4, n), rng.uniform(-2.5, 2.5, n), rng.uniform(3.0, 25.0, n)], axis=1)
    pts_ref = transform_points(np.linalg.inv(T_CUR_REF), pts_cur)
    return pts_ref, project(K, pts_cur)


@pytest.mark.parametrize("backend", ["opencv", "pycolmap"])
def test_noiseless_points_give_the_exact_pose(backend):
    pts, uv = _scene()
    res = solve_pnp(pts, uv, K, OdometryConfig(), backend=backend)
    assert res.ok
    dt, dr = pose_error(T_CUR_REF, res.T_cur_ref)
    assert dt < 1e-3 and dr < 0.01
    assert res.inliers.all() and res.n_inliers == len(pts)
    assert res.reproj_rmse_px < 1e-3


@pytest.mark.parametrize("backend", ["opencv", "pycolmap"])
def test_thirty_percent_outliers_are_rejected(backend):
    pts, uv = _scene(300, seed=1)
    rng = np.random.default_rng(2)
    bad = rng.choice(len(pts), size=90, replace=False)
    uv = uv.copy()
    uv[bad] += rng.uniform(8.0, 60.0, (90, 2)) * rng.choice([-1.0, 1.0], (90, 2))
    res = solve_pnp(pts, uv, K, OdometryConfig(), backend=backend)
    assert res.ok
    dt, dr = pose_error(T_CUR_REF, res.T_cur_ref)
    assert dt < 1e-3 and dr < 0.01
    truth = np.ones(len(pts), bool)
    truth[bad] = False
    assert np.array_equal(res.inliers, truth)


def test_noiseless_stereo_points_give_the_exact_pose():
    """3D points made by keypoint stereo from exact left/right pixels, then PnP in a moved camera."""
    cam = StereoCamera(400.0, 400.0, 239.5, 149.5, 0.25, 480, 300)
    rng = np.random.default_rng(3)
    n = 150
    pts_ref = np.stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(2.0, 20.0, n)], axis=1)
    uv_l = project(cam.K, pts_ref)
    uv_r = uv_l - np.stack([cam.fx * cam.baseline / pts_ref[:, 2], np.zeros(n)], axis=1)
    fl = Features(uv_l.astype(np.float64), np.zeros((n, 1), np.float32), np.ones(n, np.float32), (480, 300))
    fr = Features(uv_r.astype(np.float64), np.zeros((n, 1), np.float32), np.ones(n, np.float32), (480, 300))
    sp = StereoMatcher(StereoConfig(max_depth_m=100.0), cam).points_from_matches(
        fl, fr, Matches(np.arange(n), np.arange(n), np.ones(n, np.float32)))
    assert sp.valid.all()
    np.testing.assert_allclose(sp.points_c, pts_ref, atol=1e-9)
    T = make_T(Rotation.from_euler("y", 4.0, degrees=True).as_matrix(), [0.1, 0.0, 0.8])
    uv_cur = project(cam.K, transform_points(T, sp.points_c))
    for backend in ("opencv", "pycolmap"):
        res = solve_pnp(sp.points_c, uv_cur, cam.K, OdometryConfig(), backend=backend)
        dt, dr = pose_error(T, res.T_cur_ref)
        assert res.ok and dt < 1e-3 and dr < 0.01, backend


def test_too_few_points_is_not_ok():
    pts, uv = _scene(5)
    res = solve_pnp(pts, uv, K, OdometryConfig(min_points=6))
    assert not res.ok and res.n_inliers == 0 and res.inliers.shape == (5,)


def test_non_finite_correspondences_are_ignored():
    pts, uv = _scene(60, seed=4)
    pts = pts.copy()
    pts[:10] = np.nan
    res = solve_pnp(pts, uv, K, OdometryConfig())
    assert res.ok and not res.inliers[:10].any() and res.inliers[10:].all()


def test_reprojection_errors_are_pixel_distances_and_inf_behind():
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0]])
    uv = np.array([[239.5 + 3.0, 149.5 + 4.0], [239.5, 149.5]])
    err = reprojection_errors(np.eye(4), pts, uv, K)
    assert err[0] == pytest.approx(5.0) and np.isinf(err[1])


def test_unknown_backend_is_an_error():
    pts, uv = _scene(20)
    with pytest.raises(ValueError, match="backend"):
        solve_pnp(pts, uv, K, OdometryConfig(), backend="magic")


def test_pose_information_is_the_gauss_newton_information_of_the_reprojection_residuals():
    from scipy.linalg import expm

    from frontend.pnp import pose_information

    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 240], [0, 300, 150], [0, 0, 1]])
    P = np.c_[rng.uniform(-3, 3, 200), rng.uniform(-2, 2, 200), rng.uniform(3, 15, 200)]
    T = make_T(Rotation.from_rotvec([0.01, 0.02, -0.01]).as_matrix(), [0.1, 0.0, 0.3])

    def proj(T):
        p = P @ T[:3, :3].T + T[:3, 3]
        return np.c_[K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]]

    def hat(x):
        M = np.zeros((4, 4))
        M[:3, :3] = [[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]]
        M[:3, 3] = x[3:]
        return M

    uv = proj(T) + rng.normal(0, 0.3, (200, 2))
    info, sigma = pose_information(T, P, uv, K)
    assert sigma == pytest.approx(0.3, rel=0.15)
    J = np.stack([(proj(expm(hat(e * 1e-6)) @ T) - proj(T)).reshape(-1) / 1e-6 for e in np.eye(6)], 1)
    np.testing.assert_allclose(info, J.T @ J / sigma ** 2, rtol=1e-4, atol=1e-6 * np.abs(info).max())
    stereo, _ = pose_information(T, P, uv, K, fb=300.0 * 0.25)       # depth errors: less known along z
    assert stereo[5, 5] < 0.8 * info[5, 5] and np.all(np.linalg.eigvalsh(info - stereo) > -1e-6 * np.abs(info).max())
    assert not np.any(pose_information(T, P[:3], uv[:3], K)[0])
