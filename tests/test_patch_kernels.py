"""The compiled per-patch Lucas-Kanade of `track_warped` (frontend/patch_kernels.py) against a
plain NumPy statement of the same Gauss-Newton iteration, and its edge cases."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from forestslam.testing.planar_scene import forest_like_scene, small_camera
from frontend.anchored import disparity_planes, plane_affines, track_patches, track_warped
from frontend.geometry import inv_T, make_T
from frontend.patch_kernels import bilinear, sample_window

CAM = small_camera(480, 300, 360.0)
FB = CAM.fx * CAM.baseline


def _sample(img, x, y):
    """cv2.remap's bilinear samples, NaN where a neighbour is outside."""
    return cv2.remap(img, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan).astype(np.float64)


def _reference(anchor, cur, ua, init, J, half, iterations, eps, max_px, min_ncc):
    """One patch at a time, in NumPy: the template sampled through J^-1, then Gauss-Newton steps
    on the translation with the patch's gain and bias eliminated, then the checks."""
    anchor, cur = anchor.astype(np.float32), cur.astype(np.float32)
    r = np.arange(-half - 1, half + 2, dtype=np.float64)
    oy, ox = np.meshgrid(r, r, indexing="ij")
    iy, ix = oy[1:-1, 1:-1], ox[1:-1, 1:-1]
    out, good = init.copy(), np.zeros(len(init), bool)
    h, w = cur.shape
    for i in range(len(init)):
        Ji = np.linalg.inv(J[i])
        T = _sample(anchor, ua[i, 0] + Ji[0, 0] * ox + Ji[0, 1] * oy, ua[i, 1] + Ji[1, 0] * ox + Ji[1, 1] * oy)
        if not np.isfinite(T).all():                  # the template reaches outside the anchor image
            continue
        gx = 0.5 * (T[1:-1, 2:] - T[1:-1, :-2])
        gy = 0.5 * (T[2:, 1:-1] - T[:-2, 1:-1])
        T = T[1:-1, 1:-1]
        Tz = T - T.mean()
        G = np.stack([gx.ravel(), gy.ravel()])
        H = G @ G.T
        if not (np.linalg.det(H) > 1e-6 * np.trace(H) ** 2 and Tz.std() > 1.0):
            continue
        p, converged = init[i].copy(), False
        for _ in range(iterations):
            I = _sample(cur, p[0] + ix, p[1] + iy)
            gain = I.std() / Tz.std()
            e = (I - I.mean()) - gain * Tz            # the residual once gain and bias are fitted
            dp = np.linalg.solve(H, G @ e.ravel()) / gain
            p -= dp
            if dp @ dp < eps * eps:
                converged = True
                break
            if not np.isfinite(p).all():
                break
        if not converged:
            continue
        I = _sample(cur, p[0] + ix, p[1] + iy)
        Iz = I - I.mean()
        ncc = (Iz * Tz).sum() / np.sqrt((Iz * Iz).sum() * (Tz * Tz).sum())
        inside = half <= p[0] < w - half - 1 and half <= p[1] < h - half - 1
        if inside and np.nan_to_num(ncc, nan=-1.0) >= min_ncc and np.linalg.norm(p - init[i]) <= max_px:
            out[i], good[i] = p, True
    return out, good


def _warped_scene():
    scene = forest_like_scene(1, fx=CAM.fx)
    T_c = make_T(Rotation.from_euler("y", 3.0, degrees=True).as_matrix(), [0.2, 0.0, 1.0])
    fa, dep_a = scene.render_stereo(CAM, np.eye(4))
    fc, _ = scene.render_stereo(CAM, T_c)
    uv = cv2.goodFeaturesToTrack(fa.left, 200, 0.01, 7).reshape(-1, 2).astype(np.float64)
    z = dep_a[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    planes, _ = disparity_planes((FB / dep_a).astype(np.float32), uv, FB / z)
    pred, J, ok = plane_affines(CAM.K, inv_T(T_c), planes, FB, uv)
    keep = ok & np.all((pred > -5) & (pred < [CAM.width + 5, CAM.height + 5]), axis=1)
    init = pred[keep] + np.random.default_rng(3).normal(0, 0.6, (int(keep.sum()), 2))
    return fa.left, fc.left, uv[keep], init, J[keep]


def test_the_compiled_track_equals_a_per_patch_numpy_statement_of_it():
    anchor, cur, uv, init, J = _warped_scene()
    assert len(uv) > 100
    on_border = np.any((init < 8) | (init > [CAM.width - 9, CAM.height - 9]), axis=1)
    assert on_border.any()                       # windows that leave the image are part of the fixture
    for iterations, min_ncc in ((20, 0.8), (3, -1.0)):
        p, good = track_warped(anchor, cur, uv, init, J, 11, iterations, 0.01, 2.0, min_ncc)
        q, good_ref = _reference(anchor, cur, uv, init, J, 5, iterations, 0.01, 2.0, min_ncc)
        assert good.sum() > 20 and not good[on_border].all()
        np.testing.assert_array_equal(good, good_ref)
        np.testing.assert_allclose(p, q, atol=1e-3)
        np.testing.assert_array_equal(p[~good], init[~good])


def test_identity_warp_recovers_a_shift_whatever_the_gain_and_bias():
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (120, 160)).astype(np.float32), (0, 0), 2.0)
    uv = np.array([[40.0, 40.0], [80.2, 60.7], [120.0, 90.0], [3.0, 60.0]])
    for shift, tol in ((np.array([1.0, -2.0]), 1e-3), (np.array([0.37, -0.62]), 0.06)):   # bilinear sampling biases fractions
        M = np.float32([[1, 0, -shift[0]], [0, 1, -shift[1]]])        # cur(x) = base(x - shift)
        cur = cv2.warpAffine(base, M, (160, 120), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        p, ok = track_patches(base, cur, uv, uv + shift + [0.5, 0.5], 11, 2.0)
        q, ok_b = track_patches(base, cur * 1.4 + 25.0, uv, uv + shift + [-0.4, 0.3], 11, 2.0)
        assert ok[:3].all() and not ok[3] and np.array_equal(ok, ok_b)   # the last window leaves the image
        np.testing.assert_allclose(p[:3] - uv[:3], np.tile(shift, (3, 1)), atol=tol)
        np.testing.assert_allclose(q[:3], p[:3], atol=2e-3)
        np.testing.assert_array_equal(p[3], uv[3] + shift + [0.5, 0.5])


def test_samples_match_opencvs_bilinear_remap_and_its_border():
    rng = np.random.default_rng(1)
    img = rng.uniform(0, 255, (30, 40)).astype(np.float32)
    x = np.concatenate([rng.uniform(-1, 40, 300), [0.0, 38.999, 39.0, -1e-9]])
    y = np.concatenate([rng.uniform(-1, 30, 300), [0.0, 5.0, 5.0, 5.0]])
    ref = _sample(img, x[None], y[None])[0]
    got = np.array([bilinear(img, a, b) for a, b in zip(x, y)])
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    assert np.isnan(ref).sum() > 10
    np.testing.assert_allclose(got[~np.isnan(ref)], ref[~np.isnan(ref)], rtol=1e-5, atol=1e-3)
    out = np.empty(25)
    for px, py in ((10.3, 12.8), (2.0, 2.0), (1.99, 5.0), (36.99, 5.0), (37.0, 5.0)):
        m = sample_window(img, px, py, 2, out)
        oy, ox = np.meshgrid(np.arange(-2, 3.0), np.arange(-2, 3.0), indexing="ij")
        win = _sample(img, px + ox, py + oy)
        if np.isnan(win).any():
            assert np.isnan(m)
        else:
            np.testing.assert_allclose(out, win.ravel(), rtol=1e-5, atol=1e-3)
            assert abs(m - win.mean()) < 1e-3
