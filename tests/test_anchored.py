"""Re-observations against the track's first patch: disparity planes, plane homographies and the
warped Lucas-Kanade track (frontend/anchored.py)."""

from __future__ import annotations


import cv2
import numpy as np

from forestslam.testing.planar_scene import forest_like_scene, small_camera

from frontend.anchored import disparity_planes, plane_affines, track_warped
from frontend.geometry import inv_T, make_T, project, transform_points
from scipy.spatial.transform import Rotation

CAM = small_camera(480, 300, 360.0)
FB = CAM.fx * CAM.baseline


def test_disparity_planes_recover_an_affine_disparity_and_fall_back_to_fronto_parallel():
    h, w = 120, 160
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    a, b, c = 0.01, 0.05, 3.0                     # a ground-like plane: disparity grows downwards
    disp = (a * u + b * v + c).astype(np.float32)
    disp[:, 100:] = 40.0                          # a near trunk on the right
    disp[:40, :] = np.nan                         # no disparity at the top
    uv = np.array([[50.3, 80.7], [95.2, 80.0], [50.0, 20.0], [2.0, 80.0]])
    d0 = a * uv[:, 0] + b * uv[:, 1] + c
    pl, share = disparity_planes(disp, uv, d0, half=6)
    np.testing.assert_allclose(pl[0], [a, b, c], atol=1e-4)        # inside the plane
    np.testing.assert_allclose(pl[1], [a, b, c], atol=1e-4)        # next to the trunk: trunk pixels left out
    np.testing.assert_allclose(pl[2], [0, 0, d0[2]])               # no disparity around it: fronto-parallel
    np.testing.assert_allclose(pl[3], [0, 0, d0[3]])               # window leaves the image
    np.testing.assert_allclose(share[:2], [1.0, 143 / 169])          # 2 of the 13 columns are trunk
    assert share[2] == 0 and np.isnan(share[3])
    pl, share = disparity_planes(None, uv, d0)
    np.testing.assert_allclose(pl[:, 2], d0)
    assert np.isnan(share).all()


def test_plane_affines_predict_points_of_a_tilted_plane_exactly():
    # the ground plane y = 1.5 m below the camera, seen from the anchor and after a turn and a step
    T_w_a = np.eye(4)
    T_w_c = make_T(Rotation.from_euler("xyz", [2.0, 8.0, -1.0], degrees=True).as_matrix(), [0.3, -0.05, 1.2])
    rng = np.random.default_rng(0)
    uv = np.column_stack([rng.uniform(20, 460, 50), rng.uniform(200, 290, 50)])
    z = 1.5 * CAM.fy / (uv[:, 1] - CAM.cy)        # depth of the ground under each pixel
    d = FB / z                                    # = (fb / (1.5 fy)) (v - cy): affine in the pixel
    k = FB / (1.5 * CAM.fy)
    planes = np.column_stack([np.zeros(50), np.full(50, k), np.full(50, -k * CAM.cy)])
    np.testing.assert_allclose(np.sum(planes * np.column_stack([uv, np.ones(50)]), 1), d)
    T_c_a = inv_T(T_w_c) @ T_w_a

    def true_map(x):
        zz = 1.5 * CAM.fy / (x[:, 1] - CAM.cy)
        P = np.column_stack([(x[:, 0] - CAM.cx) / CAM.fx * zz, (x[:, 1] - CAM.cy) / CAM.fy * zz, zz])
        return project(CAM.K, transform_points(T_c_a, P))

    p, J, ok = plane_affines(CAM.K, T_c_a, planes, FB, uv)
    assert ok.all()
    np.testing.assert_allclose(p, true_map(uv), atol=1e-6)
    e = 1e-4
    Jn = np.stack([(true_map(uv + [e, 0]) - true_map(uv - [e, 0])) / (2 * e),
                   (true_map(uv + [0, e]) - true_map(uv - [0, e])) / (2 * e)], axis=2)
    np.testing.assert_allclose(J, Jn, atol=1e-5)
    # a plane behind the anchor camera (negative disparity) is not usable
    _, _, ok = plane_affines(CAM.K, T_c_a, -planes, FB, uv)
    assert not ok.any()


def test_warped_track_finds_the_surface_point_after_a_large_viewpoint_change():
    """After 1.5 m forward and a 3 degree turn the patches have grown by 10-40 %: tracking the
    anchor patch unwarped (what chaining keyframes would do over several steps) misses by half a
    pixel, the warped track lands within a few hundredths."""
    scene = forest_like_scene(1, fx=CAM.fx)
    T_a = np.eye(4)
    T_c = make_T(Rotation.from_euler("y", 3.0, degrees=True).as_matrix(), [0.2, 0.0, 1.5])
    fa, dep_a = scene.render_stereo(CAM, T_a)
    fc, dep_c = scene.render_stereo(CAM, T_c)
    uv = cv2.goodFeaturesToTrack(fa.left, 500, 0.01, 7).reshape(-1, 2).astype(np.float64)
    uv += np.random.default_rng(0).uniform(-0.5, 0.5, uv.shape)
    z = cv2.remap(dep_a.astype(np.float32), uv[:, :1].astype(np.float32), uv[:, 1:].astype(np.float32),
                  cv2.INTER_NEAREST).reshape(-1)
    P = np.column_stack([(uv[:, 0] - CAM.cx) / CAM.fx * z, (uv[:, 1] - CAM.cy) / CAM.fy * z, z])
    T_c_a = inv_T(T_c) @ T_a
    Pc = transform_points(T_c_a, np.nan_to_num(P, posinf=1e6))
    truth = project(CAM.K, Pc)
    z_seen = cv2.remap(dep_c.astype(np.float32), truth[:, :1].astype(np.float32), truth[:, 1:].astype(np.float32),
                       cv2.INTER_LINEAR).reshape(-1)
    vis = (np.isfinite(z) & (np.abs(z_seen - Pc[:, 2]) < 0.02 * Pc[:, 2]) & (truth[:, 0] > 8)
           & (truth[:, 0] < CAM.width - 8) & (truth[:, 1] > 8) & (truth[:, 1] < CAM.height - 8))
    uv, truth, z = uv[vis], truth[vis], z[vis]
    assert len(uv) > 100
    init = truth + np.random.default_rng(1).normal(0, 0.7, truth.shape)
    planes, _ = disparity_planes((FB / dep_a).astype(np.float32), uv, FB / z)
    pred, J, ok = plane_affines(CAM.K, T_c_a, planes, FB, uv)
    assert ok.all() and np.median(np.linalg.norm(pred - truth, axis=1)) < 1e-3
    p, good = track_warped(fa.left, fc.left, uv, init, J)
    assert good.mean() > 0.7
    assert np.all(p[~good] == init[~good])                      # failures keep the start
    J_bad = J.copy()
    J_bad[:5] = 0.0                                             # singular warps fail, and only they
    p_bad, good_bad = track_warped(fa.left, fc.left, uv, init, J_bad)
    assert not good_bad[:5].any() and np.array_equal(good_bad[5:], good[5:])
    err = np.linalg.norm(p[good] - truth[good], axis=1)
    q, st, _ = cv2.calcOpticalFlowPyrLK(fa.left, fc.left, uv.astype(np.float32).reshape(-1, 1, 2),
                                        init.astype(np.float32).reshape(-1, 1, 2).copy(), winSize=(11, 11),
                                        maxLevel=1, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    plain = np.linalg.norm(q.reshape(-1, 2) - truth, axis=1)[st.reshape(-1) == 1]
    assert np.median(err) < 0.08
    assert np.median(err) < 0.3 * np.median(plain)
    # the same patches without the warp (identity J) are no better than plain LK
    # (measured: warped 0.04 px, plain LK 0.50 px, unwarped template 0.30 px on half as many)
    p_id, good_id = track_warped(fa.left, fc.left, uv, init, np.repeat(np.eye(2)[None], len(uv), 0))
    assert good_id.sum() < good.sum()
    assert np.median(np.linalg.norm(p_id[good_id] - truth[good_id], axis=1)) > 3 * np.median(err)


def test_warped_track_ignores_an_exposure_change():
    """The current image x 1.5 + 20 (exactly, no clipping): the anchored re-measurements land
    where they did, within 0.05 px."""
    scene = forest_like_scene(1, fx=CAM.fx)
    T_c = make_T(Rotation.from_euler("y", 3.0, degrees=True).as_matrix(), [0.2, 0.0, 1.5])
    fa, dep_a = scene.render_stereo(CAM, np.eye(4))
    fc, _ = scene.render_stereo(CAM, T_c)
    dim = 30 + 2 * (fc.left.astype(np.int64) // 4)
    bright = (3 * dim // 2 + 20).astype(np.uint8)
    uv = cv2.goodFeaturesToTrack(fa.left, 300, 0.01, 7).reshape(-1, 2).astype(np.float64)
    z = dep_a[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    planes, _ = disparity_planes((FB / dep_a).astype(np.float32), uv, FB / z)
    pred, J, ok = plane_affines(CAM.K, inv_T(T_c), planes, FB, uv)
    inside = ok & np.all((pred > 12) & (pred < [CAM.width - 12, CAM.height - 12]), axis=1)
    uv, pred, J = uv[inside], pred[inside], J[inside]
    init = pred + np.random.default_rng(2).normal(0, 0.5, pred.shape)
    p, good = track_warped(fa.left, dim.astype(np.uint8), uv, init, J)
    q, good_b = track_warped(fa.left, bright, uv, init, J)
    assert good.sum() > 100 and np.array_equal(good, good_b)
    assert np.all(np.linalg.norm(p - q, axis=1)[good] < 0.05)
