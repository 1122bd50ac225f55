"""The map's range model: a keyframe's depths fused over the neighbouring keyframes that agree, so
far surfaces enter the map when enough views agree and near ones gain accuracy."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from frontend.geometry import make_T
from frontend.types import StereoCamera
from mapping.cloud import DepthView, effective_max_depth, fused_keyframe_cloud, keyframe_cloud
from mapping.config import MappingConfig

CAM = StereoCamera(fx=200.0, fy=200.0, cx=119.5, cy=74.5, baseline=0.25, width=240, height=150)
FB = CAM.fx * CAM.baseline


def _img(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (CAM.height, CAM.width, 3), dtype=np.uint8)


def _plane_view(Z: float, dz: float, noise_px: float = 0.0, seed: int = 0) -> DepthView:
    """A camera `dz` m forward of the reference looking at the plane z = Z (reference frame): its
    disparity fb / (Z - dz) everywhere, plus `noise_px` of independent noise per pixel."""
    d = np.full((CAM.height, CAM.width), FB / (Z - dz), np.float32)
    if noise_px:
        d += np.random.default_rng(seed).normal(0.0, noise_px, d.shape).astype(np.float32)
    return DepthView(make_T(np.eye(3), [0.0, 0.0, dz]), d, _img(seed))


def _cfg(**kw) -> MappingConfig:
    # refine_window_px None: these disparities are set by hand, not matched on the images
    base = dict(max_depth_m=30.0, max_depth_std_m=0.5, disparity_std_px=0.25, pixel_stride=4,
                keyframe_voxel_size=0.01, max_points_per_keyframe=None, refine_window_px=None)
    return MappingConfig(**{**base, **kw})


def test_a_far_plane_enters_the_map_when_enough_views_agree():
    Z = 12.0                                                  # one view: 12^2 * 0.25 / 50 = 0.72 m > 0.35
    ref = _plane_view(Z, 0.0)
    cfg = _cfg(max_depth_std_m=0.35)
    alone = fused_keyframe_cloud(ref, [], CAM, cfg)
    two = fused_keyframe_cloud(ref, [_plane_view(Z, 0.5), _plane_view(Z, -0.5)], CAM, cfg)
    six = fused_keyframe_cloud(ref, [_plane_view(Z, 0.5 * k) for k in (-3, -2, -1, 1, 2, 3)], CAM, cfg)
    assert len(alone.points_c) == 0 and len(two.points_c) == 0           # 0.72 / sqrt(3) = 0.42 m
    assert len(six.points_c) > 1000                                      # 0.72 / sqrt(7) = 0.27 m
    np.testing.assert_allclose(six.points_c[:, 2], Z, atol=1e-3)
    # without the error limit, one view alone is kept; nothing beyond max_depth_m is
    assert len(fused_keyframe_cloud(ref, [], CAM, _cfg(max_depth_std_m=None)).points_c) > 1000
    assert len(fused_keyframe_cloud(ref, [], CAM, _cfg(max_depth_std_m=None, max_depth_m=10.0)).points_c) == 0


def test_one_view_alone_follows_the_single_keyframe_rule():
    ref = _plane_view(5.0, 0.0)
    cfg = _cfg(max_depth_std_m=0.2, pixel_stride=2)
    a = fused_keyframe_cloud(ref, [], CAM, cfg)
    b = keyframe_cloud(ref.image, ref.disparity, CAM, cfg.model_copy(update={"min_texture": None,
                                                                          "max_disparity_step_px": None}))
    np.testing.assert_allclose(np.sort(a.points_c, axis=0), np.sort(b.points_c, axis=0), atol=1e-5)


def test_fusion_averages_the_disparity_noise_of_the_agreeing_views():
    Z, noise = 6.0, 0.25
    cfg = _cfg(max_depth_std_m=None, keyframe_voxel_size=0.001, fusion_max_disparity_diff_px=1.5)
    ref = _plane_view(Z, 0.0, noise, seed=0)
    nb = [_plane_view(Z, 0.3 * k, noise, seed=10 + k) for k in (-4, -3, -2, -1, 1, 2, 3, 4)]
    single = fused_keyframe_cloud(ref, [], CAM, cfg).points_c[:, 2] - Z
    fused = fused_keyframe_cloud(ref, nb, CAM, cfg).points_c[:, 2] - Z
    sigma_z = Z * Z * noise / FB                                          # 0.18 m
    assert np.std(single) == pytest.approx(sigma_z, rel=0.15)
    assert np.std(fused) < 0.5 * np.std(single) and abs(np.mean(fused)) < 0.01   # 9 views: 1/3 expected


def test_fusion_of_every_pixel_at_stride_one():
    Z = 8.0                                                    # stride 1: 36000 pixels
    ref = _plane_view(Z, 0.0)
    c = fused_keyframe_cloud(ref, [_plane_view(Z, 0.5)], CAM, _cfg(pixel_stride=1, max_depth_std_m=None))
    assert len(c.points_c) > 30000
    np.testing.assert_allclose(c.points_c[:, 2], Z, atol=1e-3)


def test_the_compiled_view_loop_adds_what_the_formulas_give():
    from mapping.fusion_kernels import add_agreeing_view

    rng = np.random.default_rng(3)
    T = make_T(Rotation.from_rotvec([0.02, -0.05, 0.01]).as_matrix(), [0.3, -0.05, 0.4])
    vv, uu = np.mgrid[0:CAM.height, 0:CAM.width]
    disp = (3.0 + 0.02 * uu + 0.01 * vv + 0.5 * np.sin(uu / 7.0)).astype(np.float32)
    disp[40:60, 100:130] = np.nan                              # no disparity there
    # half the points on the view's surface (slightly off it), half anywhere
    pu, pv = rng.uniform(0, CAM.width - 1, 2500), rng.uniform(0, CAM.height - 1, 2500)
    pz = FB / (3.0 + 0.02 * pu + 0.01 * pv + 0.5 * np.sin(pu / 7.0)) * rng.uniform(0.97, 1.03, 2500)
    on = np.stack([(pu - CAM.cx) / CAM.fx * pz, (pv - CAM.cy) / CAM.fy * pz, pz], axis=1)
    on = (on - T[:3, 3]) @ T[:3, :3]                            # into the reference frame
    anywhere = np.stack([rng.uniform(-4, 4, 2500), rng.uniform(-2, 2, 2500), rng.uniform(0.5, 20, 2500)], axis=1)
    X = np.concatenate([on, anywhere])
    n = len(X)
    S0, num0 = rng.uniform(0.1, 1.0, n), rng.uniform(-1, 1, n)
    S, num = S0.copy(), num0.copy()
    dz, max_diff = 1e-3, 1.0
    add_agreeing_view(X, T, disp, CAM.fx, CAM.fy, CAM.cx, CAM.cy, FB, 0.3, dz, max_diff, S, num)

    Xj, Xe = X @ T[:3, :3].T + T[:3, 3], (X * (1 + dz)) @ T[:3, :3].T + T[:3, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = (CAM.fx * Xj[:, 0] / Xj[:, 2] + CAM.cx).astype(np.float32).astype(float)
        v = (CAM.fy * Xj[:, 1] / Xj[:, 2] + CAM.cy).astype(np.float32).astype(float)
        inside = (Xj[:, 2] > 0.3) & (Xe[:, 2] > 0.3) & (u >= 0) & (v >= 0) & (u < CAM.width - 1) & (v < CAM.height - 1)
        u0, v0 = np.floor(np.where(inside, u, 0)).astype(int), np.floor(np.where(inside, v, 0)).astype(int)
        a, b = np.where(inside, u, 0) - u0, np.where(inside, v, 0) - v0
        meas = ((1 - b) * ((1 - a) * disp[v0, u0] + a * disp[v0, u0 + 1])
                + b * ((1 - a) * disp[v0 + 1, u0] + a * disp[v0 + 1, u0 + 1]))
        r = meas - FB / Xj[:, 2]
        g = (FB / Xe[:, 2] - FB / Xj[:, 2]) / (X[:, 2] * dz)
        agree = inside & (np.abs(r) <= max_diff)
    assert 0.2 * n < agree.sum() < 0.9 * n                      # some agree, some do not
    np.testing.assert_array_equal(S == S0, ~agree)              # only the agreeing points change
    np.testing.assert_allclose(S[agree], S0[agree] + g[agree] ** 2, rtol=1e-9)
    np.testing.assert_allclose(num[agree], num0[agree] + g[agree] * r[agree], rtol=1e-7, atol=1e-12)


def test_a_view_that_sees_something_else_does_not_pull_the_depth():
    Z = 6.0
    ref = _plane_view(Z, 0.0)
    occluded = _plane_view(Z, 0.5)
    occluded.disparity[:] = FB / 2.0                                       # a trunk 2 m in front of it
    c = fused_keyframe_cloud(ref, [occluded], CAM, _cfg(max_depth_std_m=None))
    np.testing.assert_allclose(c.points_c[:, 2], Z, atol=1e-4)
    # one that agrees within the threshold does pull it: half-way in disparity
    near = _plane_view(Z, 0.0)
    near.disparity += 0.5
    z = fused_keyframe_cloud(ref, [near], CAM, _cfg(max_depth_std_m=None)).points_c[:, 2]
    assert np.allclose(z, FB / (FB / Z + 0.25), atol=0.01)


def test_the_range_grows_with_the_views_the_model_allows():
    one = effective_max_depth(CAM, _cfg(max_depth_std_m=0.2, fusion_views=0))
    eight = effective_max_depth(CAM, _cfg(max_depth_std_m=0.2, fusion_views=8))
    assert one == pytest.approx(np.sqrt(0.2 * FB / 0.25))
    assert eight == pytest.approx(one * 17 ** 0.25)


def _kf(i: int, Z: float):
    """What MapFusion reads of a keyframe packet: a camera 0.4 i m forward, the plane z = Z ahead."""
    from types import SimpleNamespace

    v = _plane_view(Z, 0.4 * i, seed=i)
    return SimpleNamespace(id=i, T_w_c=v.T_w_c, image_left=v.image, image_right=v.image, disparity=v.disparity)


@pytest.mark.parametrize("views", [0, 2])
def test_map_fusion_builds_every_keyframe_and_holds_a_bounded_window(views):
    from frontend.config import StereoConfig
    from mapping.stage import MapFusion

    mf = MapFusion(_cfg(fusion_views=views, max_depth_std_m=None), StereoConfig(), CAM)
    for i in range(7):
        mf.insert(_kf(i, 20.0))
        assert len(mf._window) <= 2 * views + 1
    assert len(mf.builder) == (7 if views == 0 else 7 - views)              # the last ones wait for their window
    pcd = mf.fuse({i: make_T(np.eye(3), [0.0, 0.0, 0.4 * i]) for i in range(7)})
    assert len(mf.builder) == 7 and len(pcd.points) > 100
    np.testing.assert_allclose(np.asarray(pcd.points)[:, 2], 20.0, atol=1e-3)


def test_map_views_follow_their_keyframes_pose_and_wait_for_the_keyframes_after_them(monkeypatch):
    # keyframes 0.4 m apart facing the plane z = 20; after each one a map view 0.2 m further on
    from frontend.config import StereoConfig
    from frontend.types import MapView
    from mapping.stage import MapFusion

    W = 2
    mf = MapFusion(_cfg(fusion_views=W, max_depth_std_m=None), StereoConfig(), CAM)
    # a map view's disparity is SGBM's on its pair: here the plane's, exactly, from the view's depth
    disparities = iter(np.full((CAM.height, CAM.width), FB / (20.0 - 0.4 * i - 0.2), np.float32) for i in range(6))
    monkeypatch.setattr(mf._matcher(), "compute_disparity", lambda left, right: next(disparities))
    T_kf_c = make_T(np.eye(3), [0.0, 0.0, 0.2])
    for i in range(6):
        mf.insert(_kf(i, 20.0))
        mf.insert_view(MapView(3 * i + 1, 0.1 * i, i, T_kf_c, make_T(np.eye(3), [0.0, 0.0, 0.4 * i + 0.2]),
                               _img(10 + i), _img(10 + i)))
        assert sum(e.T_kf_c is None for e in mf._window) <= 2 * W + 1   # the window counts keyframes
        assert mf.builder.n_views == max(0, i + 1 - W)                   # a view waits for the W keyframes after it
    # a view's points lie on the plane only when placed by T_kf_c (at its keyframe's pose: 0.2 m short)
    pts = np.asarray(mf.fuse({i: make_T(np.eye(3), [0.0, 0.0, 0.4 * i]) for i in range(6)}).points)
    assert mf.builder.n_views == 6 and mf.builder.stats.n_views == 6 and len(mf.builder) == 6
    assert len(pts) > 100
    np.testing.assert_allclose(pts[:, 2], 20.0, atol=1e-3)
    # the optimised poses move each keyframe 1 m sideways (20 voxels): the views' points move with it
    moved = np.asarray(mf.fuse({i: make_T(np.eye(3), [1.0, 0.0, 0.4 * i]) for i in range(6)}).points)
    assert len(moved) == len(pts)
    assert cKDTree(pts + [1.0, 0.0, 0.0]).query(moved)[0].max() < 1e-3
    mf.builder.remove(5)                                                    # a keyframe takes its views along
    assert mf.builder.n_views == 5 and 5 not in mf.builder


def test_map_fusion_refines_a_keyframes_disparity_with_its_right_image(caplog):
    """A rendered planar scene through MapFusion: with the keyframe's right image its SGBM
    disparity is refined (mapping.refine_window_px) and the cloud's depths come closer to the
    truth (median error 4.4 -> 2.6 cm, measured); a keyframe without one enters unrefined, with
    one warning."""
    import logging
    from types import SimpleNamespace

    from forestslam.testing.planar_scene import forest_like_scene, small_camera
    from frontend.config import StereoConfig
    from frontend.geometry import project
    from frontend.stereo import StereoMatcher
    from mapping.stage import MapFusion

    cam = small_camera()
    frame, depth = forest_like_scene(0).render_stereo(cam, np.eye(4))
    disp = StereoMatcher(StereoConfig(), cam).compute_disparity(frame.left, frame.right)

    def depth_errors(refine, right):
        cfg = _cfg(fusion_views=0, max_depth_std_m=None, pixel_stride=2, keyframe_voxel_size=0.001,
                   refine_window_px=refine)
        mf = MapFusion(cfg, StereoConfig(), cam)
        mf.insert(SimpleNamespace(id=0, T_w_c=np.eye(4), image_left=frame.left, image_right=right, disparity=disp))
        pts = np.asarray(mf.fuse({0: np.eye(4)}).points)
        uv = np.rint(project(cam.K, pts)).astype(int)
        return np.abs(pts[:, 2] - depth[uv[:, 1], uv[:, 0]])

    plain = depth_errors(None, frame.right)
    refined = depth_errors(7, frame.right)
    assert len(refined) > 0.8 * len(plain)
    assert np.median(refined) < 0.7 * np.median(plain)
    with caplog.at_level(logging.WARNING, logger="mapping.stage"):
        unrefined = depth_errors(7, None)
    np.testing.assert_array_equal(unrefined, plain)
    assert sum("no right image" in r.getMessage() for r in caplog.records) == 1
    with pytest.raises(ValueError, match="odd"):
        MappingConfig(refine_window_px=6)


def test_map_views_are_frames_tracked_against_their_keyframe_every_interval_frames():
    from types import SimpleNamespace

    from forestslam.tracking_process import MapViewPicker
    from frontend.types import FrameResult

    frame = SimpleNamespace(left=_img(1), right=_img(2))
    kf = SimpleNamespace(id=0)

    def result(i, status="ok", keyframe=None):
        return FrameResult(i, 0.1 * i, np.eye(4), status != "lost", status, ref_kf_id=0, T_kf_c=np.eye(4),
                           keyframe=keyframe)

    picker = MapViewPicker(3)
    statuses = {0: ("init", kf), 5: ("bridged", None), 8: ("ok", kf), 9: ("lost", None)}
    picked = [i for i in range(16) if picker.pick(result(i, *statuses.get(i, ("ok", None))), frame) is not None]
    # every 3rd frame after a keyframe or view; a bridged frame is no view; keyframe 8 starts again
    assert picked == [3, 6, 11, 14]
    v = MapViewPicker(3)
    v.pick(result(0, "init", kf), frame)
    view = v.pick(result(3), frame)
    assert (view.frame_index, view.ref_kf_id) == (3, 0) and view.image_left is frame.left
    assert all(MapViewPicker(None).pick(result(i), frame) is None for i in range(5))
