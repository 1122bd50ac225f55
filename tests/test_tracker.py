"""Stereo and monocular odometry on a ray-cast sequence of textured planes with a known motion."""

from __future__ import annotations


import cv2
import numpy as np
import pytest

from forestslam.testing.planar_scene import forest_like_scene, small_camera, trajectory

from frontend.anchored import photometric_normalised
from frontend.config import FeaturesConfig, OdometryConfig, StereoConfig
from frontend.geometry import fundamental_from_pose, inv_T, pose_error, project, transform_points
from frontend.mono import MonoTracker
from frontend.pnp import reprojection_errors
from frontend.tracker import Tracker, _sampson_px, flow_track, refine_tracks, scale_motion
from frontend.types import StereoFrame

CAM = small_camera()
N = 16
DT = 0.1                      # 10 Hz; the camera moves 0.15 m per frame (1.5 m/s)


@pytest.fixture(scope="module")
def sequence():
    scene = forest_like_scene(0)
    poses = trajectory(N)
    frames = [scene.render_stereo(CAM, T, i, i * DT)[0] for i, T in enumerate(poses)]
    gt = [inv_T(poses[0]) @ T for T in poses]          # the tracker's world is the first camera
    return frames, gt


class CountingFrontend:
    """The orb+bf front end, counting how often each frame's features are extracted."""

    def __init__(self, max_keypoints: int = 800):
        from frontend.features import create_frontend

        self.fe = create_frontend(FeaturesConfig(name="orb+bf", max_keypoints=max_keypoints))
        self.descriptor_kind = self.fe.descriptor_kind
        self.flow_fb_check = self.fe.flow_fb_check
        self.flow_window_px = self.fe.flow_window_px
        self.n_extract = 0
        self.n_pair = 0

    def extract(self, image):
        self.n_extract += 1
        return self.fe.extract(image)

    def extract_pair(self, left, right):
        self.n_pair += 1
        return self.fe.extract_pair(left, right)

    def match(self, f0, f1):
        return self.fe.match(f0, f1)


def _black(frame: StereoFrame) -> StereoFrame:
    return StereoFrame(frame.index, frame.stamp, np.zeros_like(frame.left), np.zeros_like(frame.right), True)


def _run(tracker, frames):
    return [tracker.track(f) for f in frames]


@pytest.mark.parametrize("between", ["flow", "match"])
def test_keyframe_tracking_recovers_the_motion(sequence, between):
    frames, gt = sequence
    fe = CountingFrontend()
    tr = Tracker(fe, CAM, StereoConfig(), OdometryConfig(between_keyframes=between))
    results = _run(tr, frames)
    assert [r.status for r in results] == ["init"] + ["ok"] * (N - 1)
    dt, dr = pose_error(gt[-1], results[-1].T_w_c)
    path = sum(np.linalg.norm(gt[i + 1][:3, 3] - gt[i][:3, 3]) for i in range(N - 1))
    assert dt < 0.02 * path and dr < 0.5                # 2.3 m travelled
    assert max(pose_error(g, r.T_w_c)[0] for g, r in zip(gt, results)) < 0.06
    s = tr.stats
    assert s["frames"] == N and s["failures_few_inliers"] == s["failures_jump"] == s["bridged"] == 0
    kfs = [r.keyframe for r in results if r.keyframe is not None]
    assert 2 <= len(kfs) < N and s["keyframes"] == len(kfs)
    assert [k.id for k in kfs] == list(range(len(kfs)))
    # match: one extraction per frame, never again; flow: only the keyframes are extracted
    assert fe.n_extract == (N if between == "match" else len(kfs)) and fe.n_pair == 0


def test_the_flow_backward_check_is_the_front_ends_unless_set(sequence):
    """odometry.flow_fb_check None: orb+bf tracks without the backward pass, a learned front end
    with it; set, it wins. With the backward pass the orb+bf tracker still follows the motion."""
    from frontend.features.lightglue import AlikedLightGlue

    assert AlikedLightGlue.flow_fb_check is True and CountingFrontend().fe.flow_fb_check is False
    assert Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig()).flow_fb_check is False
    assert Tracker(object(), CAM, StereoConfig(), OdometryConfig()).flow_fb_check is True
    frames, gt = sequence
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(flow_fb_check=True))
    assert tr.flow_fb_check is True
    results = _run(tr, frames)
    assert [r.status for r in results] == ["init"] + ["ok"] * (N - 1)
    assert max(pose_error(g, r.T_w_c)[0] for g, r in zip(gt, results)) < 0.06


@pytest.mark.parametrize("gate_px,between", [(0.0, "match"), (3.0, "match"), (3.0, "flow")])
def test_frame_results_and_keyframes_are_consistent(sequence, gate_px, between):
    frames, _ = sequence
    cfg = OdometryConfig(kf_assoc_gate_px=gate_px, between_keyframes=between)
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), cfg)
    results = _run(tr, frames)
    kf_pose = {}
    prev = None
    for r in results:
        measured = between == "match" or r.keyframe is not None    # flow: only keyframes are measured in full
        if measured:
            assert r.disparity is not None and r.disparity.shape == (CAM.height, CAM.width)
            assert {"extract", "depth", "total"} <= set(r.timings_ms)
        else:
            assert r.disparity is None and {"flow", "total"} <= set(r.timings_ms) and "extract" not in r.timings_ms
        if r.keyframe is not None:
            k = r.keyframe
            kf_pose[k.id] = k.T_w_c
            assert r.ref_kf_id == k.id and np.allclose(r.T_kf_c, np.eye(4))
            assert k.frame_index == r.index and np.allclose(k.T_w_c, r.T_w_c)
            assert k.thumbnail.shape == (CAM.height // 4, CAM.width // 4) and k.thumbnail.dtype == np.uint8
            assert len(k.stereo.valid) == len(k.features) and k.stereo.valid.sum() > 100
            if prev is not None:
                assert k.prev_kf_id == prev.id
                m = k.matches_prev
                assert m.idx0.max() < len(prev.features) and m.idx1.max() < len(k.features)
                assert len(set(m.idx1.tolist())) == len(m)      # one match per keypoint of the new keyframe
                valid = prev.stereo.valid[m.idx0]
                assert valid.sum() >= cfg.min_inliers
                if gate_px == 0:
                    assert valid.all()                          # only the PnP inliers on the previous 3D points
                else:                                           # everything handed on agrees with the pose
                    T_c_prev = inv_T(k.T_prev_c)
                    uv1 = k.features.keypoints_uv[m.idx1].astype(float)
                    err = reprojection_errors(T_c_prev, prev.stereo.points_c[m.idx0[valid]], uv1[valid], CAM.K)
                    assert np.all(err <= max(gate_px, cfg.pnp_reprojection_px) + 1e-6)
                    if (~valid).any():
                        d = _sampson_px(T_c_prev, prev.features.keypoints_uv[m.idx0[~valid]].astype(float),
                                        uv1[~valid], CAM.K)
                        assert np.all(d <= gate_px + 1e-6)
                np.testing.assert_allclose(prev.T_w_c @ k.T_prev_c, k.T_w_c, atol=1e-9)
            else:
                assert k.prev_kf_id is None
            prev = k
        elif measured:
            assert {"match", "pnp"} <= set(r.timings_ms)
        np.testing.assert_allclose(kf_pose[r.ref_kf_id] @ r.T_kf_c, r.T_w_c, atol=1e-9)


def test_the_flow_window_is_the_front_ends_unless_set(sequence, monkeypatch):
    """odometry.flow_window_px None: orb+bf's flow window is 24 px (whole 8-pixel SIMD rows in
    OpenCV's Lucas-Kanade), a learned front end's 21; set, it wins and reaches the flow."""
    from frontend.features.lightglue import AlikedLightGlue

    assert AlikedLightGlue.flow_window_px == 21 and CountingFrontend().fe.flow_window_px == 24
    assert Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig()).flow_window_px == 24
    assert Tracker(object(), CAM, StereoConfig(), OdometryConfig()).flow_window_px == 21
    frames, gt = sequence
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(flow_window_px=21))
    assert tr.flow_window_px == 21
    seen = []

    def spy(*a, **k):
        seen.append(a[3])
        return flow_track(*a, **k)

    monkeypatch.setattr("frontend.tracker.flow_track", spy)
    results = _run(tr, frames)
    assert seen and set(seen) == {21}
    assert [r.status for r in results] == ["init"] + ["ok"] * (N - 1)
    assert max(pose_error(g, r.T_w_c)[0] for g, r in zip(gt, results)) < 0.06


def test_a_black_frame_is_flagged_and_bridged_not_chained(sequence):
    frames, gt = sequence
    frames = list(frames)
    frames[8] = _black(frames[8])
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig())
    results = _run(tr, frames)
    r = results[8]
    assert r.status == "bridged" and not r.ok
    assert tr.stats["failures_few_inliers"] == 1 and tr.stats["bridged"] == 1
    assert tr.stats["reinitialisations"] == 0
    # constant velocity: the bridged pose is near the truth (the motion is smooth), not a jump
    assert pose_error(gt[8], r.T_w_c)[0] < 0.05
    assert all(x.status == "ok" for x in results[9:])
    assert pose_error(gt[-1], results[-1].T_w_c)[0] < 0.06


@pytest.mark.parametrize("between", ["flow", "match"])
def test_a_stamp_gap_scales_the_motion_model(sequence, between):
    """Frames 6-8 missing from the stream (a 0.4 s gap in the stamps) and frame 9 black: the frame
    after the gap is bridged by the constant-velocity model over the whole gap (four periods),
    not over one frame period, and tracking goes on after it."""
    frames, gt = sequence
    frames = list(frames)
    frames[9] = _black(frames[9])
    stream = frames[:6] + frames[9:]
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(between_keyframes=between))
    results = {r.index: r for r in _run(tr, stream)}
    r = results[9]
    assert r.status == "bridged" and tr.stats["bridged"] == 1
    # the truth's own constant-velocity extrapolation from frames 4-5, over the gap and over one period
    step = inv_T(gt[4]) @ gt[5]
    over_gap, over_one = gt[5] @ scale_motion(step, 4.0), gt[5] @ step
    assert pose_error(over_gap, r.T_w_c)[0] < 0.03
    assert pose_error(over_one, r.T_w_c)[0] > 0.3
    assert all(results[i].status == "ok" for i in range(10, N))
    assert pose_error(gt[N - 1], results[N - 1].T_w_c)[0] < 0.06


def test_long_outage_renews_the_keyframe_at_the_motion_model_pose(sequence):
    frames, gt = sequence
    frames = list(frames)
    for i in (6, 7, 8):
        frames[i] = _black(frames[i])
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(max_bridged_frames=1))
    results = _run(tr, frames)
    assert [r.status for r in results[5:10]] == ["ok", "bridged", "lost", "lost", "ok"]
    assert tr.stats["failures_few_inliers"] == 3 and tr.stats["bridged"] == 1
    assert tr.stats["reinitialisations"] == 2
    # a black frame cannot become a keyframe; frame 9 is tracked against the last good keyframe
    assert all(r.keyframe is None for r in results[6:9])
    assert pose_error(gt[9], results[9].T_w_c)[0] < 0.06


def test_failure_against_the_keyframe_is_recovered_against_the_previous_frame(sequence):
    """A keyframe policy that never asks for keyframes and a high inlier floor: the keyframe goes
    stale, the previous frame still tracks, and that renews the keyframe (no failure counted).
    (Matching every frame: a frame tracked by flow has no features to recover against.)"""
    frames, gt = sequence
    cfg = OdometryConfig(min_inliers=120, kf_min_tracked_ratio=0.0, kf_min_inliers=0, kf_max_parallax=1.0,
                         kf_max_translation_m=100.0, kf_max_rotation_deg=180.0, kf_max_interval_s=100.0,
                         between_keyframes="match")
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), cfg)
    results = _run(tr, frames[:12])
    assert tr.stats["recovered"] >= 2
    assert tr.stats["failures_few_inliers"] == tr.stats["bridged"] == tr.stats["reinitialisations"] == 0
    assert all(r.status in ("init", "ok") for r in results)
    kfs = {r.keyframe.id: r.keyframe for r in results if r.keyframe is not None}
    assert len(kfs) == tr.stats["recovered"] + 1          # only recoveries made keyframes
    for k in kfs.values():
        if k.prev_kf_id is not None:
            np.testing.assert_allclose(kfs[k.prev_kf_id].T_w_c @ k.T_prev_c, k.T_w_c, atol=1e-9)
            assert kfs[k.prev_kf_id].stereo.valid[k.matches_prev.idx0].all()
    assert pose_error(gt[11], results[-1].T_w_c)[0] < 0.06


def test_implausible_jump_is_flagged(sequence):
    """The image of frame 8 stamped 5 ms after frame 7: 0.15 m in 5 ms is 30 m/s."""
    frames, _ = sequence
    frames = list(frames)
    f = frames[8]
    frames[8] = StereoFrame(f.index, frames[7].stamp + 0.005, f.left, f.right, True)
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(max_speed_mps=5.0))
    results = _run(tr, frames[:10])
    assert results[8].status == "bridged" and tr.stats["failures_jump"] == 1
    assert np.linalg.norm(results[8].T_w_c[:3, 3] - results[7].T_w_c[:3, 3]) < 0.02   # 5 ms of motion
    assert results[9].status == "ok"


def test_frame_interval_mode_tracks_every_kth_frame_and_each_is_a_keyframe(sequence):
    frames, gt = sequence
    fe = CountingFrontend()
    tr = Tracker(fe, CAM, StereoConfig(), OdometryConfig(mode="frame_interval", frame_interval=2))
    results = _run(tr, frames)
    assert all(r is None for r in results[1::2])
    done = results[0::2]
    assert all(r.keyframe is not None for r in done) and fe.n_extract == len(done)
    assert tr.stats["skipped"] == N // 2 and tr.stats["keyframes"] == len(done)
    assert pose_error(gt[N - 2], done[-1].T_w_c)[0] < 0.06
    # the stride also applies to keyframe tracking, which keeps fewer keyframes
    tr2 = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(mode="keyframe", frame_interval=2))
    done2 = [r for r in _run(tr2, frames) if r is not None]
    assert len(done2) == N // 2 and tr2.stats["keyframes"] < len(done2)
    assert pose_error(gt[N - 2], done2[-1].T_w_c)[0] < 0.08      # 0.3 m steps: fewer inliers per keyframe


@pytest.mark.parametrize("between", ["flow", "match"])
def test_keypoint_stereo_mode_extracts_pairs_once_and_tracks(sequence, between):
    frames, gt = sequence
    fe = CountingFrontend()
    tr = Tracker(fe, CAM, StereoConfig(method="keypoints"), OdometryConfig(between_keyframes=between))
    results = _run(tr, frames)
    n_kf = sum(r.keyframe is not None for r in results)
    assert fe.n_pair == (N if between == "match" else n_kf) and fe.n_extract == 0
    assert all(r.disparity is None for r in results)
    assert all(r.status in ("init", "ok") for r in results)
    assert pose_error(gt[-1], results[-1].T_w_c)[0] < 0.15


def test_unrectified_frames_are_refused(sequence):
    frames, _ = sequence
    f = frames[0]
    tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig())
    with pytest.raises(ValueError, match="rectified"):
        tr.track(StereoFrame(0, 0.0, f.left, f.right, rectified=False))


def _sim3_aligned_error(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, float]:
    from evo.core.geometry import umeyama_alignment

    R, t, s = umeyama_alignment(est.T, ref.T, with_scale=True)
    aligned = (s * (R @ est.T)).T + t
    return np.linalg.norm(aligned - ref, axis=1), s


@pytest.fixture(scope="module")
def near_sequence():
    """Boards 3-8 m away and 0.3 m steps: enough parallax for a 320x200 essential matrix."""
    scene = forest_like_scene(0, near=3.0, far=8.0, backdrop=12.0)
    poses = trajectory(8, step_m=0.3, yaw_deg_per_frame=0.8)
    frames = [scene.render_stereo(CAM, T, i, i * 0.2)[0] for i, T in enumerate(poses)]
    return frames, [inv_T(poses[0]) @ T for T in poses]


def test_mono_gives_the_direction_and_a_sim3_consistent_path(near_sequence):
    frames, gt = near_sequence
    fe = CountingFrontend(1000)
    tr = MonoTracker(fe, CAM.K, OdometryConfig())
    results = _run(tr, frames)
    assert all(r.status in ("init", "ok") for r in results)
    assert fe.n_extract == len(frames)
    est = np.array([r.T_w_c[:3, 3] for r in results])
    ref = np.array([g[:3, 3] for g in gt])
    angles = []
    for i in range(1, len(frames)):
        d_est = (inv_T(results[i - 1].T_w_c) @ results[i].T_w_c)[:3, 3]
        d_ref = (inv_T(gt[i - 1]) @ gt[i])[:3, 3]
        assert np.linalg.norm(d_est) == pytest.approx(1.0)              # unit steps, no scale
        angles.append(np.degrees(np.arccos(np.clip(d_est @ d_ref / np.linalg.norm(d_ref), -1, 1))))
    assert np.median(angles) < 5.0 and max(angles) < 10.0
    err, scale = _sim3_aligned_error(est, ref)
    path = np.sum(np.linalg.norm(np.diff(ref, axis=0), axis=1))
    assert err.max() < 0.03 * path
    assert scale == pytest.approx(0.3, rel=0.05)        # the true step length
    kfs = [r.keyframe for r in results]
    assert all(k is not None and not k.stereo.valid.any() for k in kfs)
    assert all(k.prev_kf_id == p.id for p, k in zip(kfs, kfs[1:]))
    assert all(len(k.matches_prev) >= OdometryConfig().min_inliers for k in kfs[1:])


def test_mono_bridges_a_black_frame_and_skips_by_interval(near_sequence):
    frames, gt = near_sequence
    frames = list(frames)
    frames[4] = _black(frames[4])
    tr = MonoTracker(CountingFrontend(1000), CAM.K, OdometryConfig())
    results = _run(tr, frames)
    assert results[4].status == "bridged" and results[4].keyframe is None
    assert tr.stats["failures_few_inliers"] == 1 and tr.stats["bridged"] == 1
    assert results[5].status == "ok" and results[5].keyframe.prev_kf_id == results[3].keyframe.id
    # the step over the gap spans two frame intervals: twice the unit length
    step = inv_T(results[3].T_w_c) @ results[5].T_w_c
    assert np.linalg.norm(step[:3, 3]) == pytest.approx(2.0)
    tr2 = MonoTracker(CountingFrontend(1000), CAM.K, OdometryConfig(frame_interval=2))
    res2 = _run(tr2, near_sequence[0])
    assert [r is None for r in res2] == [False, True] * 4 and tr2.stats["skipped"] == 4


def test_mono_standing_still_is_no_step_and_no_failure(near_sequence):
    frames, _ = near_sequence
    f = frames[2]
    still = [frames[0], frames[1], f, StereoFrame(f.index + 100, f.stamp + 0.1, f.left, f.right, True), frames[3]]
    tr = MonoTracker(CountingFrontend(1000), CAM.K, OdometryConfig())
    results = _run(tr, still)
    assert [r.status for r in results] == ["init", "ok", "ok", "ok", "ok"]
    assert results[3].keyframe is None and results[3].ref_kf_id == results[2].keyframe.id
    np.testing.assert_allclose(results[3].T_w_c, results[2].T_w_c)
    assert tr.stats["stationary"] == 1 and tr.stats["failures_few_inliers"] == 0
    assert results[4].keyframe.prev_kf_id == results[2].keyframe.id


def test_sampson_distance_measures_the_epipolar_error():
    rng = np.random.default_rng(3)
    K = CAM.K
    T_c_ref = np.eye(4)
    T_c_ref[:3, :3] = cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0]
    T_c_ref[:3, 3] = [0.3, -0.05, 0.4]
    P = np.column_stack([rng.uniform(-3, 3, 50), rng.uniform(-2, 2, 50), rng.uniform(4, 15, 50)])
    uv0 = project(K, P)
    uv1 = project(K, transform_points(T_c_ref, P))
    assert np.all(_sampson_px(T_c_ref, uv0, uv1, K) < 1e-6)      # exact correspondences
    # move each current point 2 px across its epipolar line: the Sampson distance, a first-order
    # estimate of the smallest correction of both points, lies between 2/sqrt(2) and 2 px
    F = fundamental_from_pose(K, K, T_c_ref)
    lines = np.column_stack([uv0, np.ones(len(uv0))]) @ F.T
    normal = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    d = _sampson_px(T_c_ref, uv0, uv1 + 2.0 * normal, K)
    assert np.all(d > 2.0 / np.sqrt(2) - 0.05) and np.all(d < 2.0 + 1e-6)
    d_along = _sampson_px(T_c_ref, uv0, uv1 + 2.0 * normal[:, ::-1] * [1, -1], K)   # along the line
    assert np.all(d_along < 0.05)


def test_track_refinement_finds_the_reference_patch(sequence):
    """Lucas-Kanade refinement from a perturbed start lands on the true projection of the
    reference pixel's surface point (fronto-parallel boards: the truth is exact)."""
    scene = forest_like_scene(0)
    poses = trajectory(4)
    ref, depth = scene.render_stereo(CAM, poses[0])
    cur, _ = scene.render_stereo(CAM, poses[3])
    grey = cv2.cvtColor(ref.left, cv2.COLOR_RGB2GRAY) if ref.left.ndim == 3 else ref.left
    uv0 = cv2.goodFeaturesToTrack(grey, 400, 0.01, 6).reshape(-1, 2).astype(np.float64)
    uv0 += np.random.default_rng(1).uniform(-0.5, 0.5, uv0.shape)        # off the pixel grid
    z = cv2.remap(depth.astype(np.float32), uv0[:, 0:1].astype(np.float32), uv0[:, 1:2].astype(np.float32),
                  cv2.INTER_NEAREST).reshape(-1)
    win = np.lib.stride_tricks.sliding_window_view(np.pad(depth, 8, mode="edge"), (17, 17))
    c = np.rint(uv0).astype(int)
    flat = (win.max(axis=(2, 3)) - win.min(axis=(2, 3)))[c[:, 1], c[:, 0]] < 1e-3 * z   # one board around it
    P = np.column_stack([(uv0[:, 0] - CAM.cx) / CAM.fx, (uv0[:, 1] - CAM.cy) / CAM.fy, np.ones(len(uv0))]) * z[:, None]
    truth = project(CAM.K, transform_points(inv_T(poses[3]) @ poses[0], P))
    inside = flat & np.all((truth > 10) & (truth < [CAM.width - 10, CAM.height - 10]), axis=1)
    assert inside.sum() > 40
    uv0, truth = uv0[inside], truth[inside]
    start = truth + np.random.default_rng(2).uniform(-0.7, 0.7, truth.shape)     # a detector's error
    cg = cv2.cvtColor(cur.left, cv2.COLOR_RGB2GRAY) if cur.left.ndim == 3 else cur.left
    out = refine_tracks(grey, cg, uv0, start)
    e0 = np.linalg.norm(start - truth, axis=1)
    e1 = np.linalg.norm(out - truth, axis=1)
    assert np.median(e1) < 0.1 < 0.3 < np.median(e0)
    assert np.all(np.linalg.norm(out - start, axis=1) <= OdometryConfig().track_refine_max_px + 1e-9)


def _true_reprojection_errors(results, poses, depths):
    """For every keyframe pair: the surface point at each associated keypoint of the previous
    keyframe (true depth; keypoints inside one board), projected with the true poses, against the new keyframe's keypoint."""
    errs, prev = [], None
    for r in results:
        k = r.keyframe
        if k is None:
            continue
        if prev is not None and len(k.matches_prev):
            m = k.matches_prev
            uv0 = prev.features.keypoints_uv[m.idx0].astype(np.float64)
            d = depths[prev.frame_index]
            z = cv2.remap(d.astype(np.float32), uv0[:, 0:1].astype(np.float32), uv0[:, 1:2].astype(np.float32),
                          cv2.INTER_LINEAR).reshape(-1)
            win = np.lib.stride_tricks.sliding_window_view(np.pad(d, 4, mode="edge"), (9, 9))
            c = np.clip(np.rint(uv0).astype(int), 0, [CAM.width - 1, CAM.height - 1])
            flat = (win.max(axis=(2, 3)) - win.min(axis=(2, 3)))[c[:, 1], c[:, 0]] < 1e-3 * z   # one board
            P = np.column_stack([(uv0[:, 0] - CAM.cx) / CAM.fx, (uv0[:, 1] - CAM.cy) / CAM.fy, np.ones(len(uv0))])
            T = inv_T(poses[k.frame_index]) @ poses[prev.frame_index]
            e = np.linalg.norm(project(CAM.K, transform_points(T, P * z[:, None])) - k.features.keypoints_uv[m.idx1], axis=1)
            errs.append(e[flat & (z < 20)])
        prev = k
    return np.concatenate(errs)


def _render(scene, n):
    """Frames, true poses and left depths of the scene along trajectory(n)."""
    poses = trajectory(n)
    rendered = [scene.render_stereo(CAM, T, i, i * DT) for i, T in enumerate(poses)]
    return [f for f, _ in rendered], poses, [d for _, d in rendered]


def test_refined_tracks_follow_the_surface_point_and_keep_stereo_consistent():
    frames, poses, depths = _render(forest_like_scene(0), N)
    err = {}
    for on in (False, True):
        tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(refine_tracks=on))
        results = _run(tr, frames)
        assert all(r.ok for r in results)
        err[on] = _true_reprojection_errors(results, poses, depths)
        for r in results:
            k = r.keyframe
            if k is None:
                continue
            if on:
                assert "refine" in r.timings_ms or k.prev_kf_id is None
            v = k.stereo.valid                          # the stereo sits on the (refined) keypoints
            np.testing.assert_allclose(project(CAM.K, k.stereo.points_c[v]), k.features.keypoints_uv[v], atol=1e-3)
            np.testing.assert_allclose(k.stereo.uv_right[v, 1], k.features.keypoints_uv[v, 1], atol=1e-3)
    # ORB keypoints sit on the pyramid's grid: the refined observations of the same landmark are
    # much closer to where its surface point really projects
    assert np.median(err[True]) < 0.6 * np.median(err[False])
    assert np.median(err[True]) < 0.25


def _errors_by_track_age(results, poses, depths):
    """{age: errors} of every keyframe observation of a track (followed through matches_prev)
    against the true projection of the surface point under the track's first keypoint (true
    depth; keypoints inside one board)."""
    kfs = [r.keyframe for r in results if r.keyframe is not None]
    first: dict[tuple[int, int], tuple[int, np.ndarray, int]] = {}   # (kf id, kp) -> (frame, point, age)
    by_age: dict[int, list[float]] = {}
    for k in kfs:
        d = depths[k.frame_index]
        win = np.lib.stride_tricks.sliding_window_view(np.pad(d, 4, mode="edge"), (9, 9))
        spread = win.max(axis=(2, 3)) - win.min(axis=(2, 3))
        uv = k.features.keypoints_uv.astype(np.float64)
        inherited = {}
        if k.matches_prev is not None:
            for i0, i1 in zip(k.matches_prev.idx0.tolist(), k.matches_prev.idx1.tolist()):
                if (k.prev_kf_id, i0) in first:
                    inherited[i1] = first[(k.prev_kf_id, i0)]
        for i in range(len(uv)):
            if i in inherited:
                f, P, age = inherited[i]
                T = inv_T(poses[k.frame_index]) @ poses[f]
                e = np.linalg.norm(project(CAM.K, transform_points(T, P[None]))[0] - uv[i])
                by_age.setdefault(age + 1, []).append(e)
                first[(k.id, i)] = (f, P, age + 1)
                continue
            c = np.clip(np.rint(uv[i]).astype(int), 0, [CAM.width - 1, CAM.height - 1])
            z = float(d[c[1], c[0]])
            if np.isfinite(z) and z < 20 and spread[c[1], c[0]] < 1e-3 * z:
                ray = np.array([(uv[i, 0] - CAM.cx) / CAM.fx, (uv[i, 1] - CAM.cy) / CAM.fy, 1.0])
                z = float(cv2.remap(d.astype(np.float32), np.float32([[uv[i, 0]]]), np.float32([[uv[i, 1]]]),
                                    cv2.INTER_LINEAR)[0, 0])
                first[(k.id, i)] = (k.frame_index, ray * z, 0)
    return {a: np.array(v) for a, v in by_age.items()}


def test_anchored_reobservations_do_not_drift_with_track_age():
    """A track's later keyframe observations are measured against its first patch (warped by the
    plane homography), not chained patch to patch: their error against the true surface point
    stays at the level of the first re-observation instead of growing with every keyframe."""
    frames, poses, depths = _render(forest_like_scene(2), 24)
    med = {}
    for on in (False, True):
        # the re-measurement runs at keyframes alone; matching every frame gives this short
        # sequence more keyframes, and so older tracks, than the flow's keyframe cadence
        tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(anchor_refine=on,
                                                                           between_keyframes="match"))
        results = _run(tr, frames)
        assert all(r.ok for r in results)
        by_age = _errors_by_track_age(results, poses, depths)
        old = np.concatenate([v for a, v in by_age.items() if a >= 2])
        med[on] = (np.median(by_age[1]), np.median(old), len(old))
    # measured: chained 0.25 / 0.55 / 0.83 / 1.06 px at ages 1-4, anchored 0.03 / 0.05 / 0.08 / 0.09
    assert med[True][2] >= 30 and med[False][2] >= 30
    assert med[True][1] < 0.3 * med[False][1]
    assert med[True][1] < 0.15 and med[True][0] < 0.1


def test_failed_anchored_remeasurements_end_their_tracks_when_asked(monkeypatch):
    """anchor_failed: end drops the association of every keypoint whose anchored re-measurement
    fails, so such a track ends and the keypoint starts a new landmark; "keep" hands it on at
    its chained position. Every warped track is made to fail here."""
    import frontend.tracker as tracker_mod

    def failing(grey_a, cur_f, uv_a, init, J, window, max_px=2.0, min_ncc=0.8):
        return np.asarray(init, np.float64).copy(), np.zeros(len(init), bool)

    monkeypatch.setattr(tracker_mod, "track_warped", failing)
    frames, _, _ = _render(forest_like_scene(2), 14)
    kept_with_depth = {}
    for mode in ("keep", "end"):
        tr = Tracker(CountingFrontend(), CAM, StereoConfig(), OdometryConfig(anchor_failed=mode,
                                                                           between_keyframes="match"))
        results = _run(tr, frames)
        assert all(r.ok for r in results)
        kfs = {r.keyframe.id: r.keyframe for r in results if r.keyframe is not None}
        assert len(kfs) >= 3
        assert tr.stats["anchor_measured"] > 50 and tr.stats["anchor_failed"] == tr.stats["anchor_measured"]
        n = 0
        for k in kfs.values():
            if k.matches_prev is not None and len(k.matches_prev):
                n += int(kfs[k.prev_kf_id].stereo.valid[k.matches_prev.idx0].sum())
        kept_with_depth[mode] = n
    # every keypoint with depth in the previous keyframe has an anchor there, so its
    # re-measurement was tried and failed: "end" hands none of them on, "keep" hands them all on
    assert kept_with_depth["end"] == 0
    assert kept_with_depth["keep"] >= 50


@pytest.mark.parametrize("window", [21, 24])
def test_flow_follows_a_known_shift_and_drops_tracks_that_do_not_come_back(window):
    """A smooth random texture shifted by (3.4, -1.7) px: flow finds the shift to a few hundredths
    of a pixel; a point whose neighbourhood is replaced by other texture in the second image, or
    that leaves it, is dropped by the forward-backward check or the border test."""
    rng = np.random.default_rng(0)
    big = cv2.GaussianBlur(rng.uniform(0, 255, (260, 340)).astype(np.float32), (0, 0), 2.0)
    big = cv2.normalize(big, None, 0, 255, cv2.NORM_MINMAX)
    M = np.float32([[1, 0, 3.4], [0, 1, -1.7]])
    a = big[30:230, 20:320].astype(np.uint8)
    b = cv2.warpAffine(big, M, (340, 260), flags=cv2.INTER_CUBIC)[30:230, 20:320].astype(np.uint8)
    b[90:130, 140:180] = rng.integers(0, 255, (40, 40), dtype=np.uint8)    # a "leaf" moved in
    uv = np.array([[60.0, 50.0], [200.0, 150.0], [100.0, 160.0], [157.0, 112.0], [298.5, 100.0]])
    q, ok = flow_track(a, b, uv, window, 3, 1.0)
    assert ok[:3].all() and not ok[3] and not ok[4]
    np.testing.assert_allclose(q[:3] - uv[:3], [[3.4, -1.7]] * 3, atol=0.05)
    q0, ok0 = flow_track(a, b, np.zeros((0, 2)), window, 3, 1.0)
    assert q0.shape == (0, 2) and ok0.shape == (0,)
    qf, okf = flow_track(a, b, uv, window, 3, None)     # forward only: the same tracks, the border test alone
    assert okf[:3].all() and not okf[4]
    np.testing.assert_array_equal(qf[:3], q[:3])


def _exposures(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The image at a dim exposure (even grey values 30..156) and exactly that x 1.5 + 20 (65..254:
    no rounding, no clipping)."""
    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    dim = 30 + 2 * (g.astype(np.int64) // 4)
    return dim.astype(np.uint8), (3 * dim // 2 + 20).astype(np.uint8)


def test_track_refinement_ignores_an_exposure_change():
    """The current image x 1.5 + 20: every refined track lands where it did (0.05 px), where
    OpenCV's Lucas-Kanade on the raw intensities moves most of them."""
    scene = forest_like_scene(0)
    poses = trajectory(4)
    ref, depth = scene.render_stereo(CAM, poses[0])
    cur, _ = scene.render_stereo(CAM, poses[3])
    grey = ref.left if ref.left.ndim == 2 else cv2.cvtColor(ref.left, cv2.COLOR_RGB2GRAY)
    dim, bright = _exposures(cur.left)
    uv0 = cv2.goodFeaturesToTrack(grey, 300, 0.01, 6).reshape(-1, 2).astype(np.float64)
    z = depth[np.rint(uv0[:, 1]).astype(int), np.rint(uv0[:, 0]).astype(int)]
    P = np.column_stack([(uv0[:, 0] - CAM.cx) / CAM.fx, (uv0[:, 1] - CAM.cy) / CAM.fy, np.ones(len(uv0))]) * z[:, None]
    truth = project(CAM.K, transform_points(inv_T(poses[3]) @ poses[0], P))
    inside = np.all((truth > 10) & (truth < [CAM.width - 10, CAM.height - 10]), axis=1)
    uv0, truth = uv0[inside], truth[inside]
    start = truth + np.random.default_rng(3).uniform(-0.7, 0.7, truth.shape)
    a = refine_tracks(grey, dim, uv0, start)
    b = refine_tracks(grey, bright, uv0, start)
    moved = np.linalg.norm(a - start, axis=1) > 0.05
    assert moved.mean() > 0.8
    assert np.all(np.linalg.norm(a - b, axis=1) < 0.05)
    raw = [cv2.calcOpticalFlowPyrLK(grey, img, uv0.astype(np.float32).reshape(-1, 1, 2),
                                    start.astype(np.float32).reshape(-1, 1, 2), winSize=(11, 11), maxLevel=1,
                                    flags=cv2.OPTFLOW_USE_INITIAL_FLOW)[0].reshape(-1, 2) for img in (dim, bright)]
    assert np.mean(np.linalg.norm(raw[0] - raw[1], axis=1) > 0.05) > 0.5


@pytest.mark.parametrize("window", [21, 24])
def test_flow_survives_an_exposure_jump(window):
    """Flow from an image to the next one shifted by (3.4, -1.7) px and 1.5 x brighter + 20: the
    tracks are kept and find the shift to 0.1 px (OpenCV's Lucas-Kanade alone loses or misplaces many)."""
    rng = np.random.default_rng(0)
    big = cv2.GaussianBlur(rng.uniform(0, 255, (260, 340)).astype(np.float32), (0, 0), 2.0)
    big = cv2.normalize(big, None, 30, 157, cv2.NORM_MINMAX)
    M = np.float32([[1, 0, 3.4], [0, 1, -1.7]])
    a = np.rint(big[30:230, 20:320]).astype(np.uint8)
    b = cv2.warpAffine(big, M, (340, 260), flags=cv2.INTER_CUBIC)[30:230, 20:320]
    b = np.rint(np.clip(1.5 * b + 20.0, 0, 255)).astype(np.uint8)
    uv = np.stack(np.meshgrid(np.linspace(30, 270, 9), np.linspace(30, 170, 6)), -1).reshape(-1, 2)
    q, ok = flow_track(a, b, uv, window, 3, 1.0)
    assert ok.all()
    np.testing.assert_allclose(q - uv, np.broadcast_to([3.4, -1.7], uv.shape), atol=0.1)
    # the tracker normalises each frame once and hands both images in normalised: the same tracks
    qn, okn = flow_track(photometric_normalised(a), photometric_normalised(b), uv, window, 3, 1.0, normalised=True)
    np.testing.assert_array_equal(qn, q)
    np.testing.assert_array_equal(okn, ok)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, uv.astype(np.float32).reshape(-1, 1, 2), None, winSize=(21, 21),
                                         maxLevel=3)
    raw_err = np.linalg.norm(p1.reshape(-1, 2) - uv - [3.4, -1.7], axis=1)
    assert np.mean((st.reshape(-1) == 0) | (raw_err > 0.1)) > 0.3
