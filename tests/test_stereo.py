"""Stereo depth: SGBM on a ray-cast pair matches the exact depth, invalid disparities are NaN,
sub-pixel lookup at keypoints, and keypoint stereo along rectified rows."""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from forestslam.testing.planar_scene import Plane, PlanarScene, forest_like_scene, noise_texture, small_camera

from frontend.config import FeaturesConfig, StereoConfig
from frontend.geometry import project
from frontend.stereo import StereoMatcher
from frontend.types import Features, Matches, StereoCamera

CAM = small_camera()          # 320x200, f 240, baseline 0.25 m


@pytest.fixture(scope="module")
def rendered():
    frame, depth = forest_like_scene(0).render_stereo(CAM, np.eye(4))
    return frame, depth


def _smooth_mask(depth: np.ndarray, radius: int = 3) -> np.ndarray:
    """Pixels whose neighbourhood has no depth edge (SGBM's block cannot be right at occlusions)."""
    gt = (CAM.fx * CAM.baseline / depth).astype(np.float32)
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return (cv2.dilate(gt, k) - cv2.erode(gt, k)) < 0.5


def _feat(uv) -> Features:
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    n = len(uv)
    return Features(uv, np.zeros((n, 1), np.float32), np.ones(n, np.float32), (CAM.width, CAM.height))


def test_sgbm_depth_matches_ray_cast_depth(rendered):
    """Median disparity error 0.05 px (about 0.3 % in depth) on this scene; 90 % of smooth pixels valid."""
    frame, depth = rendered
    sm = StereoMatcher(StereoConfig(), CAM)
    disp = sm.compute_disparity(frame.left, frame.right)
    assert disp.dtype == np.float32 and disp.shape == depth.shape
    smooth = _smooth_mask(depth)
    valid = np.isfinite(disp) & smooth
    assert valid.sum() / smooth.sum() > 0.85
    gt_disp = CAM.fx * CAM.baseline / depth
    err = np.abs(disp - gt_disp)[valid]
    assert np.median(err) < 0.1
    assert np.mean(err > 1.0) < 0.02
    z = CAM.fx * CAM.baseline / disp[valid]
    assert np.median(np.abs(z - depth[valid]) / depth[valid]) < 0.01


def test_invalid_disparities_are_nan_never_small_values():
    """A textureless board cannot be matched: NaN there (SGBM itself would propagate its
    neighbours' disparities; the original wrote 0.1 into invalid pixels), nothing <= 0 anywhere."""
    rng = np.random.default_rng(1)
    ex, ey, _ = np.eye(3)
    flat = np.full((64, 64), 90.0, np.float32)
    scene = PlanarScene([Plane(np.array([0.0, 0.0, 8.0]), ex, ey, noise_texture(rng), 8.0 / CAM.fx),
                         Plane(np.array([0.3, 0.0, 5.0]), ex, ey, flat, 0.05, half_extent=(1.0, 0.8))])
    frame, depth = scene.render_stereo(CAM, np.eye(4))
    disp = StereoMatcher(StereoConfig(), CAM).compute_disparity(frame.left, frame.right)
    flat_px = np.abs(depth - 5.0) < 1e-6
    inner = cv2.erode(flat_px.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    assert inner.sum() > 500
    assert np.isnan(disp[inner]).mean() > 0.95
    assert not np.any(disp[np.isfinite(disp)] <= 0.0)


def test_depth_range_limits_invalidate_far_and_near(rendered):
    frame, depth = rendered
    sm = StereoMatcher(StereoConfig(max_depth_m=20.0), CAM)
    disp = sm.compute_disparity(frame.left, frame.right)
    far = (depth > 25.0) & _smooth_mask(depth)          # the 30 m backdrop
    assert far.sum() > 1000 and np.isnan(disp[far]).mean() > 0.95
    z = CAM.fx * CAM.baseline / disp[np.isfinite(disp)]
    assert z.max() <= 20.0 + 1e-6
    near = StereoMatcher(StereoConfig(min_depth_m=6.0), CAM).compute_disparity(frame.left, frame.right)
    assert (CAM.fx * CAM.baseline / near[np.isfinite(near)]).min() >= 6.0 - 1e-6


def test_left_padding_gives_the_left_border_disparities(rendered):
    frame, depth = rendered
    border = np.zeros(depth.shape, bool)
    border[:, :96] = True
    border &= _smooth_mask(depth)
    plain = StereoMatcher(StereoConfig(pad_left=False), CAM).compute_disparity(frame.left, frame.right)
    padded = StereoMatcher(StereoConfig(pad_left=True), CAM).compute_disparity(frame.left, frame.right)
    assert np.isnan(plain[:, :96]).all()                 # SGBM never matches its first numDisparities columns
    ok = np.isfinite(padded) & border
    assert ok.sum() / border.sum() > 0.8
    gt_disp = CAM.fx * CAM.baseline / depth
    assert np.median(np.abs(padded - gt_disp)[ok]) < 0.1


def test_subpixel_disparity_at_keypoints_is_bilinear():
    """On a linear disparity map bilinear lookup is exact; points back-project with z = fx*b/d."""
    h, w = CAM.height, CAM.width
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    disp = (10.0 + 0.01 * u + 0.02 * v).astype(np.float32)
    sm = StereoMatcher(StereoConfig(), CAM)
    uv = np.array([[100.25, 50.5], [10.75, 150.125], [300.5, 20.875]])
    sp = sm.points_from_disparity(_feat(uv), disp)
    d = 10.0 + 0.01 * uv[:, 0] + 0.02 * uv[:, 1]
    assert sp.valid.all()
    np.testing.assert_allclose(sp.uv_right, np.stack([uv[:, 0] - d, uv[:, 1]], axis=1), atol=1e-4)
    np.testing.assert_allclose(sp.points_c[:, 2], CAM.fx * CAM.baseline / d, rtol=1e-5)
    np.testing.assert_allclose(project(CAM.K, sp.points_c), uv, atol=1e-6)


def test_lucas_kanade_refinement_brings_keypoint_disparities_closer_to_the_truth(rendered):
    """On the exact planar scene, refining SGBM's disparity at keypoints by 1-D Lucas-Kanade halves
    the median disparity error at least (SGBM's sub-pixel step is coarse)."""
    frame, depth = rendered
    rng = np.random.default_rng(3)
    smooth = _smooth_mask(depth, radius=6)
    vs, us = np.nonzero(smooth[10:-10, 110:-10])
    pick = rng.choice(len(us), 400, replace=False)
    uv = np.column_stack([us[pick] + 110 + rng.uniform(0, 1, 400), vs[pick] + 10 + rng.uniform(0, 1, 400)])
    feats = _feat(uv)
    gt = CAM.fx * CAM.baseline / depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    plain = StereoMatcher(StereoConfig(refine_subpixel=False), CAM)
    refined = StereoMatcher(StereoConfig(refine_subpixel=True), CAM)
    disp = plain.compute_disparity(frame.left, frame.right)
    a = plain.points_from_disparity(feats, disp, frame.left, frame.right)     # refinement off: images ignored
    b = refined.points_from_disparity(feats, disp, frame.left, frame.right)
    ok = a.valid & b.valid
    assert ok.sum() > 300
    err_a = np.abs(uv[ok, 0] - a.uv_right[ok, 0] - gt[ok])
    err_b = np.abs(uv[ok, 0] - b.uv_right[ok, 0] - gt[ok])
    assert np.median(err_b) < 0.5 * np.median(err_a), (np.median(err_a), np.median(err_b))
    # the row and the depth follow the refined disparity
    np.testing.assert_allclose(b.uv_right[ok, 1], uv[ok, 1])
    np.testing.assert_allclose(b.points_c[ok, 2], CAM.fx * CAM.baseline / (uv[ok, 0] - b.uv_right[ok, 0]))


def test_subpixel_lookup_rejects_invalid_or_disagreeing_neighbours():
    disp = np.full((CAM.height, CAM.width), 12.0, np.float32)
    disp[40, 101] = np.nan                       # a NaN neighbour of (100.5, 40.5)
    disp[80:, 200:] = 20.0                       # a disparity step: (199.5, 79.5) straddles it
    sm = StereoMatcher(StereoConfig(), CAM)
    uv = [[100.5, 40.5], [199.5, 79.5], [50.5, 50.5], [-1.0, 10.0], [10.0, 250.0], [319.0, 199.0]]
    sp = sm.points_from_disparity(_feat(uv), disp)
    assert sp.valid.tolist() == [False, False, True, False, False, True]
    assert np.isnan(sp.points_c[~sp.valid]).all() and np.isnan(sp.uv_right[~sp.valid]).all()


def test_keypoint_stereo_keeps_row_consistent_positive_disparities():
    sm = StereoMatcher(StereoConfig(row_tolerance_px=2.0, max_depth_m=40.0), CAM)
    fb = CAM.fx * CAM.baseline
    left = _feat([[100.0, 50.0], [150.0, 60.0], [200.0, 70.0], [250.0, 80.0], [120.0, 90.0], [60.0, 100.0]])
    right = _feat([[100.0 - fb / 5.0, 50.0],     # depth 5 m
                   [150.0 - 6.0, 63.5],          # 3.5 px off the row
                   [200.0 + 2.0, 70.0],          # negative disparity
                   [250.0 - fb / 60.0, 80.0],    # 60 m: beyond max depth
                   [120.0 - 10.0, 90.0],         # wrong, lower confidence than the next
                   [120.0 - fb / 8.0, 91.0]])    # 8 m, 1 px off the row
    m = Matches(np.array([0, 1, 2, 3, 4, 4]), np.array([0, 1, 2, 3, 4, 5]),
                np.array([0.9, 0.9, 0.9, 0.9, 0.2, 0.8], np.float32))
    sp = sm.points_from_matches(left, right, m)
    assert sp.valid.tolist() == [True, False, False, False, True, False]
    assert sp.points_c[0, 2] == pytest.approx(5.0)
    assert sp.points_c[4, 2] == pytest.approx(8.0)
    np.testing.assert_allclose(sp.uv_right[4], [120.0 - fb / 8.0, 91.0])


def test_keypoint_stereo_on_a_rendered_pair(rendered):
    """ORB left-right matches along rows give depth within a few percent of the ray-cast depth."""
    from frontend.features import create_frontend

    frame, depth = rendered
    fe = create_frontend(FeaturesConfig(name="orb+bf", max_keypoints=600))
    fl, fr = fe.extract_pair(frame.left, frame.right)
    sp = StereoMatcher(StereoConfig(method="keypoints"), CAM).points_from_matches(fl, fr, fe.match(fl, fr))
    assert sp.valid.mean() > 0.3
    uv = np.rint(fl.keypoints_uv[sp.valid]).astype(int)
    z_gt = depth[uv[:, 1], uv[:, 0]]
    rel = np.abs(sp.points_c[sp.valid, 2] - z_gt) / z_gt
    assert np.median(rel) < 0.05


def test_matcher_rejects_bad_settings():
    with pytest.raises(ValueError, match="multiple of 16"):
        StereoMatcher(StereoConfig(num_disparities=50), CAM)
    with pytest.raises(ValueError, match="baseline"):
        StereoMatcher(StereoConfig(), StereoCamera(240.0, 240.0, 159.5, 99.5, -0.25, 320, 200))


def test_sgbm_on_the_synthetic_forest_matches_ray_cast_depth():
    """The forest renderer with an ideal (distortion-free, already rectified) 240x150 rig: median
    disparity error about 0.2 px (2-4 % in depth, mostly far trees), > 85 % of surface pixels valid."""
    from forestslam.datasets.calibration import PinholeCamera, StereoCalibration
    from forestslam.datasets.synth.world import ForestWorld, default_calibration

    K = np.array([[160.0, 0.0, 119.5], [0.0, 160.0, 74.5], [0.0, 0.0, 1.0]])
    T_left_right = np.eye(4)
    T_left_right[0, 3] = 0.25
    calib = StereoCalibration(PinholeCamera(K, np.zeros(4), 240, 150), PinholeCamera(K.copy(), np.zeros(4), 240, 150),
                              T_left_right, default_calibration(0.25).T_body_cam.copy())
    world = ForestWorld(30, "loop", seed=0, scale=0.25, calibration=calib)
    cam = StereoCamera(160.0, 160.0, 119.5, 74.5, 0.25, 240, 150)
    left, right = world.render(29)
    z = world.depth(29)
    disp = StereoMatcher(StereoConfig(), cam).compute_disparity(left, right)
    surface = np.isfinite(z)
    ok = np.isfinite(disp) & surface
    assert ok.sum() / surface.sum() > 0.85
    err = np.abs(disp - cam.fx * cam.baseline / z)[ok]
    assert np.median(err) < 0.3 and np.mean(err > 1.0) < 0.08
    rel = np.abs(cam.fx * cam.baseline / disp[ok] - z[ok]) / z[ok]
    assert np.median(rel) < 0.05


def test_sheared_refinement_on_slanted_ground_and_no_depth_across_depth_edges():
    """On the ground the disparity grows downwards, so a square patch is sheared in the right image:
    refining with the patch warped by the local disparity plane is more precise there (measured
    0.044 -> 0.018 px median |error|). Keypoints whose window straddles a depth edge (trunk against
    backdrop) get no depth with min_surface_share, which removes the worst disparities
    (measured p90 |error| 1.33 -> 0.41 px) and keeps almost all of the ground's."""
    cam = small_camera(480, 300, 360.0)
    f, dep = forest_like_scene(3, fx=360.0).render_stereo(cam, np.eye(4))
    uv = cv2.goodFeaturesToTrack(f.left, 1500, 0.005, 4).reshape(-1, 2).astype(np.float32)
    uv += np.float32(np.random.default_rng(0).uniform(-0.5, 0.5, uv.shape))
    feats = Features(uv, np.zeros((len(uv), 1), np.float32), np.ones(len(uv), np.float32), (480, 300))
    fb = cam.fx * cam.baseline
    gt = cv2.remap((fb / dep).astype(np.float32), uv[:, :1], uv[:, 1:], cv2.INTER_LINEAR).reshape(-1)
    win = np.lib.stride_tricks.sliding_window_view(np.pad(dep, 6, mode="edge"), (13, 13))
    rel = ((win.max(axis=(2, 3)) - win.min(axis=(2, 3))) / dep)[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    ground = (uv[:, 1] > cam.cy + 20) & (rel < 0.3) & np.isfinite(gt)
    edge = (rel > 0.5) & np.isfinite(gt)
    assert ground.sum() > 200 and edge.sum() > 100
    res = {}
    for name, cfg in (("square", StereoConfig(refine_plane=False, min_surface_share=0)),
                      ("sheared", StereoConfig(min_surface_share=0)), ("default", StereoConfig())):
        m = StereoMatcher(cfg, cam)
        st = m.points_from_disparity(feats, m.compute_disparity(f.left, f.right), f.left, f.right)
        res[name] = (st.valid, np.abs(uv[:, 0] - st.uv_right[:, 0] - gt))
    v_sq, e_sq = res["square"]
    v_sh, e_sh = res["sheared"]
    v_df, e_df = res["default"]
    assert np.array_equal(v_sq, v_sh)                         # the shear changes values, not validity
    assert np.median(e_sh[v_sh & ground]) < 0.6 * np.median(e_sq[v_sq & ground])
    assert np.percentile(e_df[v_df & edge], 90) < 0.5 * np.percentile(e_sh[v_sh & edge], 90)
    assert (v_df & ground).sum() > 0.85 * (v_sh & ground).sum()
    assert (v_df & edge).sum() < 0.6 * (v_sh & edge).sum()
    assert not np.any(v_df & ~v_sh)                           # the share test only removes depth


def _exposures(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The image at a dim exposure (even grey values 30..156) and exactly that x 1.5 + 20."""
    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    dim = 30 + 2 * (g.astype(np.int64) // 4)
    return dim.astype(np.uint8), (3 * dim // 2 + 20).astype(np.uint8)


def test_disparity_refinement_ignores_the_right_cameras_exposure(rendered):
    """The right image x 1.5 + 20: the refined disparities at keypoints (both Lucas-Kanade steps,
    on the same SGBM map) stay within 0.05 px, and SGBM itself, given the brighter right image,
    keeps its valid share (the right image is mapped onto the left's exposure first)."""
    frame, depth = rendered
    left = _exposures(frame.left)[0]
    dim, bright = _exposures(frame.right)
    rng = np.random.default_rng(5)
    uv = np.column_stack([rng.uniform(110, CAM.width - 10, 500), rng.uniform(10, CAM.height - 10, 500)])
    feats = _feat(uv)
    sm = StereoMatcher(StereoConfig(), CAM)
    disp = sm.compute_disparity(left, dim)
    plain = StereoMatcher(StereoConfig(refine_subpixel=False), CAM).points_from_disparity(feats, disp)
    a = sm.points_from_disparity(feats, disp, left, dim)
    b = sm.points_from_disparity(feats, disp, left, bright)
    ok = a.valid & b.valid
    assert ok.sum() > 300 and np.array_equal(a.valid, b.valid)
    refined = np.abs(a.uv_right[ok, 0] - plain.uv_right[ok, 0]) > 0.05
    assert refined.mean() > 0.5                                   # the refinement did move them
    assert np.all(np.abs(a.uv_right[ok, 0] - b.uv_right[ok, 0]) < 0.05)
    d_bright = sm.compute_disparity(left, bright)
    assert np.isfinite(d_bright).mean() > 0.97 * np.isfinite(disp).mean()
    gt = CAM.fx * CAM.baseline / depth
    smooth = _smooth_mask(depth)
    both = np.isfinite(disp) & np.isfinite(d_bright) & smooth
    assert np.median(np.abs(d_bright - gt)[both]) < 1.2 * np.median(np.abs(disp - gt)[both])


def test_dense_refinement_removes_sgbm_subpixel_error_and_keeps_most_pixels(rendered):
    """The map's dense Lucas-Kanade refinement on the planar test scene: median |disparity error|
    0.085 -> 0.028 px (measured), unbiased, at least 90 % of SGBM's pixels kept."""
    frame, depth = rendered
    sm = StereoMatcher(StereoConfig(), CAM)
    disp = sm.compute_disparity(frame.left, frame.right)
    ref = sm.refine(frame.left, frame.right, disp, window=7)
    gt = CAM.fx * CAM.baseline / depth
    assert ref.dtype == np.float32 and ref.shape == disp.shape
    assert not np.any(np.isfinite(ref) & ~np.isfinite(disp))          # invalid pixels stay invalid
    assert np.isfinite(ref).sum() > 0.9 * np.isfinite(disp).sum()
    both = np.isfinite(ref) & np.isfinite(gt)
    e_sgbm, e_ref = (disp - gt)[both], (ref - gt)[both]
    assert np.median(np.abs(e_ref)) < 0.5 * np.median(np.abs(e_sgbm))
    assert abs(np.median(e_ref)) < 0.01


def test_dense_refinement_finds_a_known_subpixel_shift_whatever_the_right_images_offset():
    """A texture and its copy shifted by exactly 12.3 px: from 12 px everywhere the refinement
    lands within 0.05 px (median), the same whether or not the right image is 25 grey levels
    brighter (each patch's offset is estimated), and NaN pixels stay NaN."""
    from frontend.stereo import refine_disparity

    tex = noise_texture(np.random.default_rng(1), 256)[:120, :200]
    h, w = tex.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    right = cv2.remap(tex, u + np.float32(12.3), v, cv2.INTER_CUBIC)      # right(x) = left(x + 12.3)
    start = np.full((h, w), 12.0, np.float32)
    start[:, :10] = np.nan
    inner = (slice(10, h - 10), slice(30, w - 30))
    a = refine_disparity(tex, right, start, window=7)
    b = refine_disparity(tex, right + 25.0, start, window=7)
    assert np.isfinite(a[inner]).all()
    assert np.median(np.abs(a[inner] - 12.3)) < 0.05
    assert np.max(np.abs(a[inner] - b[inner])) < 1e-3
    assert not np.isfinite(a[:, :10]).any() and not np.isfinite(b[:, :10]).any()
    with pytest.raises(ValueError, match="odd"):
        refine_disparity(tex, right, start, window=6)
