"""Back end: GTSAM conventions, landmark tracks, local BA from perturbed poses (with and without
gross outliers), graph connectivity without shared landmarks, loop factors and the pose graph."""

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X
from scipy.spatial.transform import Rotation

from backend import Backend, LocalBAStats
from backend.config import BackendConfig
from backend.graph import FactorModels, observation_chi2
from forestslam.testing.backend_scenes import default_camera, forward_trajectory, landmarks_ahead, make_sequence, perturb
from backend.tracks import Observation, Tracks
from frontend.geometry import inv_T, make_T, pose_error, transform_points

CAM = default_camera()


def _scene(n_kf=12, n_pts=300, seed=0):
    rng = np.random.default_rng(seed)
    poses = forward_trajectory(n_kf)
    pts = landmarks_ahead(poses[0], CAM, n_pts, rng)
    fe = [poses[0]] + [perturb(T, rng, 0.10, 2.0) for T in poses[1:]]   # 10 cm, 2 deg; first = truth (gauge)
    return rng, poses, pts, fe


def _run(seq, cfg=None, global_opt=True):
    be = Backend(cfg or BackendConfig(), seq.camera)
    stats = [be.add_keyframe(kf) for kf in seq.keyframes]
    if global_opt:
        be.optimize_global()
    return be, stats


def _max_errors(poses_true, est):
    e = [pose_error(poses_true[k], est[k]) for k in range(len(poses_true))]
    return max(d for d, _ in e), max(a for _, a in e)


# --- conventions -------------------------------------------------------------------------------
def test_gtsam_stereo_camera_uses_T_w_c_and_opencv_frame():
    T_w_c = make_T(Rotation.from_euler("xyz", [3, -10, 5], degrees=True).as_matrix(), [1.0, -2.0, 0.5])
    p_c = np.array([0.7, -0.4, 6.0])
    p_w = transform_points(T_w_c, p_c)[0]
    K = gtsam.Cal3_S2Stereo(CAM.fx, CAM.fy, 0.0, CAM.cx, CAM.cy, CAM.baseline)
    sp = gtsam.StereoCamera(gtsam.Pose3(T_w_c), K).project(p_w)
    uL = CAM.fx * p_c[0] / p_c[2] + CAM.cx
    assert sp.uL() == pytest.approx(uL, abs=1e-9)
    assert sp.uR() == pytest.approx(uL - CAM.fx * CAM.baseline / p_c[2], abs=1e-9)
    assert sp.v() == pytest.approx(CAM.fy * p_c[1] / p_c[2] + CAM.cy, abs=1e-9)


def test_observation_chi2_is_the_whitened_error_of_the_stereo_and_projection_factors():
    T_w_c = make_T(Rotation.from_euler("y", 7, degrees=True).as_matrix(), [0.2, 0.1, -0.3])
    p_w = transform_points(T_w_c, [0.5, 0.2, 5.0])[0]
    tracks = Tracks()
    cfg = BackendConfig(pixel_sigma=0.7)
    models = FactorModels(cfg, CAM)
    lm_s = tracks.new_landmark(p_w, Observation(0, 0, 300.0, 280.0, 170.0))       # stereo, off by pixels
    lm_m = tracks.new_landmark(p_w + 0.1, Observation(0, 1, 310.0, math.nan, 160.0))  # monocular
    chi2, stereo = observation_chi2(tracks, {0: T_w_c}, {lm_s: p_w, lm_m: p_w + 0.1}, [(lm_s, 0), (lm_m, 0)],
                                    CAM, cfg.pixel_sigma)
    assert stereo.tolist() == [True, False]
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose3(T_w_c))
    v.insert(L(lm_s), p_w)
    v.insert(L(lm_m), p_w + 0.1)
    for r, lm in enumerate((lm_s, lm_m)):
        f = models.observation_factor(tracks.observations(lm)[0], lm)
        white = f.unwhitenedError(v) / cfg.pixel_sigma
        assert chi2[r] == pytest.approx(float(white @ white), rel=1e-9)
        assert chi2[r] > 1.0


def test_has_stereo_follows_every_added_and_removed_observation():
    rng = np.random.default_rng(3)
    tracks = Tracks()
    for step in range(600):
        ids = tracks.ids()
        action = rng.choice(4, p=[0.4, 0.3, 0.2, 0.1]) if ids else 0   # add, re-observe, drop one, drop all
        stereo_uR = 280.0 if rng.random() < 0.5 else math.nan
        obs = Observation(int(rng.integers(8)), step, 300.0, stereo_uR, 170.0)
        if action == 0:
            tracks.new_landmark(rng.normal(size=3), obs)
        elif action == 1:
            tracks.add_observation(int(rng.choice(ids)), obs)
        elif action == 2:
            lm = int(rng.choice(ids))
            if tracks.n_obs(lm):
                tracks.remove_observation(lm, int(rng.choice(list(tracks.observations(lm)))))
        else:
            tracks.remove_landmark(int(rng.choice(ids)))
        for lm in tracks.ids():
            assert tracks.has_stereo(lm) == any(o.is_stereo for o in tracks.observations(lm).values())
    assert len(tracks) > 10


# --- tracks and local BA -----------------------------------------------------------------------
def test_landmarks_persist_across_keyframes_and_sit_at_the_true_points():
    rng, poses, pts, _ = _scene()
    seq = make_sequence(poses, pts, CAM, rng)
    be, _ = _run(seq)
    ids, P = be.landmarks()
    assert len(ids) > 150
    tr = be.tracks
    longest = 0
    for lm, p in zip(ids.tolist(), P):
        obs = tr.observations(lm)
        true_ids = {int(seq.landmark_ids[k][o.kp_index]) for k, o in obs.items()}
        assert len(true_ids) == 1                          # one landmark = one true point
        np.testing.assert_allclose(p, pts[true_ids.pop()], atol=1e-4)   # float32 keypoints
        assert sorted(obs) == list(range(min(obs), max(obs) + 1))   # re-observed by consecutive keyframes
        longest = max(longest, len(obs))
    assert longest == len(poses)
    assert be.metrics()["observations"] == sum(len(tr.observations(lm)) for lm in ids.tolist())


def test_local_ba_and_global_optimisation_recover_true_poses_from_perturbed_odometry():
    rng, poses, pts, fe = _scene()
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe)
    assert _max_errors(poses, fe)[0] > 0.09               # the start really is off
    be, stats = _run(seq, global_opt=False)
    assert all(isinstance(s, LocalBAStats) and s.ok for s in stats)
    assert stats[-1].n_keyframes_window == BackendConfig().window_size and stats[-1].n_fixed >= 1
    d, a = _max_errors(poses, be.keyframe_poses())        # local BA alone
    assert d < 1e-3 and a < 0.01
    be.optimize_global()
    d, a = _max_errors(poses, be.keyframe_poses())
    assert d < 1e-3 and a < 0.01
    m = be.metrics()
    assert m["removed_outliers"] == 0 and m["odometry_between_factors"] == 0 and m["keyframes"] == len(poses)


def _blurred_disparities(seq, every: int, bias_px: float) -> None:
    """Every `every`-th keyframe (the first, the gauge, excepted) reads a horizontal blur of 10 px
    and its disparities are `bias_px` too large (depths too near), as blur smears them at edges."""
    from frontend.types import BlurEstimate, StereoPoints

    for kf in seq.keyframes[1::every]:
        st = kf.stereo
        uv_r = st.uv_right.copy()
        uv_r[:, 0] -= bias_px
        kf.stereo = StereoPoints(uv_r, st.points_c, st.valid)
        kf.blur = BlurEstimate(10.0, 0.0, 0.5)


def test_blurred_keyframes_disparities_weigh_less_so_their_bias_does_not_shorten_the_path():
    rng, poses, pts, fe = _scene(n_kf=16, n_pts=500, seed=3)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=0.2)
    _blurred_disparities(seq, every=2, bias_px=1.0)
    errors = {}
    sigma = BackendConfig().blur_disparity_sigma
    for name, cfg in (("sharp model", BackendConfig(blur_disparity_sigma=0.0)),
                      ("uncapped", BackendConfig(blur_disparity_max_sigma_px=None)), ("default", BackendConfig())):
        be, stats = _run(seq, cfg, global_opt=False)
        errors[name] = _max_errors(poses, be.keyframe_poses())[0]
        if name == "uncapped":
            assert be.models.right_sigma(1) == pytest.approx(np.hypot(0.25, sigma * (10.0 - 2.0)))
        if name == "default":                                  # 10 px of row blur: at the cap
            assert be.models.right_sigma(1) == BackendConfig().blur_disparity_max_sigma_px
        assert be.models.right_sigma(2) == BackendConfig().pixel_sigma          # a sharp keyframe
    assert errors["sharp model"] > 0.02                        # the biased disparities pull the poses
    assert errors["uncapped"] < 0.5 * errors["sharp model"]
    assert errors["default"] < errors["sharp model"]


def test_the_guard_flags_links_where_ba_and_the_front_end_disagree_beyond_its_uncertainty():
    rng, poses, pts, fe = _scene()
    consistent = make_sequence(poses, pts, CAM, rng, pixel_noise=0.3)        # front end = truth
    be, stats = _run(consistent, global_opt=False)
    m = be.metrics()["ba_vs_odometry"]
    assert m["links"] == len(poses) - 1 and m["beyond"] == 0
    assert all(np.isfinite(s.odometry_chi2) for s in stats[1:]) and math.isnan(stats[0].odometry_chi2)
    drifted = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=0.3)   # 10 cm, 2 deg off
    be, _ = _run(drifted, global_opt=False)
    chi2 = be.odometry_disagreement()
    m = be.metrics()["ba_vs_odometry"]
    assert m["beyond"] == len(poses) - 1 and m["worst_keyframes"][0] == max(chi2, key=chi2.get)


def test_the_guard_acting_holds_ba_to_the_front_end_where_they_disagree():
    # biased disparities on every other keyframe, weighed as if sharp: local BA leaves the (true)
    # front-end motion; "guard" gives the links it leaves beyond their uncertainty a between factor
    rng, poses, pts, _ = _scene(n_kf=16, n_pts=500, seed=3)
    seq = make_sequence(poses, pts, CAM, rng, pixel_noise=0.2)               # front end = truth
    _blurred_disparities(seq, every=2, bias_px=1.0)
    err, m = {}, {}
    for mode in ("off", "guard", "all"):
        be, stats = _run(seq, BackendConfig(blur_disparity_sigma=0.0, odometry_factors=mode), global_opt=False)
        err[mode] = _max_errors(poses, be.keyframe_poses())[0]
        m[mode] = be.metrics()
    assert err["off"] > 0.02 and m["off"]["ba_vs_odometry"]["beyond"] > 0
    assert m["off"]["odometry_between_factors"] == 0
    assert m["guard"]["odometry_between_factors"] > 0
    assert m["guard"]["ba_vs_odometry"]["beyond"] < m["off"]["ba_vs_odometry"]["beyond"]
    assert err["guard"] < 0.5 * err["off"]
    assert m["all"]["odometry_between_factors"] == len(poses) - 1 and err["all"] < 0.5 * err["off"]
    # where they agree the guard adds nothing: the same poses as without it
    clean = make_sequence(poses, pts, CAM, np.random.default_rng(5), pixel_noise=0.2)
    runs = [_run(clean, BackendConfig(odometry_factors=mode), global_opt=False)[0] for mode in ("off", "guard")]
    assert runs[1].metrics()["odometry_between_factors"] == 0
    assert all(np.array_equal(runs[0].keyframe_poses()[k], T) for k, T in runs[1].keyframe_poses().items())


def test_the_guard_in_blurred_mode_acts_only_on_links_that_touch_a_blurred_keyframe():
    # keyframes 1, 5, 9, 13 read 10 px of row blur and have biased disparities (kept at the default
    # cap): "blurred" may add between factors only on links ending at them or starting from them
    rng, poses, pts, _ = _scene(n_kf=16, n_pts=500, seed=3)
    seq = make_sequence(poses, pts, CAM, rng, pixel_noise=0.2)               # front end = truth
    _blurred_disparities(seq, every=4, bias_px=1.5)
    blurred = {kf.id for kf in seq.keyframes if kf.blur is not None}
    assert blurred == {1, 5, 9, 13}
    off, _ = _run(seq, BackendConfig(odometry_factors="off"), global_opt=False)
    on, _ = _run(seq, BackendConfig(), global_opt=False)            # the default
    links = set(on._betweens) - set(off._betweens)                 # those the guard added
    assert links and all(k in blurred or k - 1 in blurred for k in links)
    assert _max_errors(poses, on.keyframe_poses())[0] <= _max_errors(poses, off.keyframe_poses())[0]
    # the same bias without a blur reading: nothing is guarded, the poses are those of "off"
    for kf in seq.keyframes:
        kf.blur = None
    off, _ = _run(seq, BackendConfig(odometry_factors="off"), global_opt=False)
    on, _ = _run(seq, BackendConfig(), global_opt=False)            # the default
    assert off.metrics()["ba_vs_odometry"]["beyond"] > 0 and set(on._betweens) == set(off._betweens)
    assert all(np.array_equal(off.keyframe_poses()[k], T) for k, T in on.keyframe_poses().items())


def test_robust_kernel_and_outlier_removal_survive_ten_percent_gross_outliers():
    rng, poses, pts, fe = _scene(seed=1)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, outlier_fraction=0.10)
    n_outl = sum(int(o.sum()) for o in seq.outlier)
    assert n_outl > 100
    be, _ = _run(seq)
    d, a = _max_errors(poses, be.keyframe_poses())
    assert d < 0.01 and a < 0.1
    assert be.metrics()["removed_outliers"] > 0.5 * n_outl
    tr = be.tracks
    left = [seq.outlier[k][o.kp_index] for lm in tr.ids() for k, o in tr.observations(lm).items()
            if tr.n_obs(lm) >= 2]
    assert np.mean(left) < 0.01                            # what stays in the map is (nearly) outlier-free


def test_a_second_lm_pass_follows_gross_outliers_not_the_noise_tail():
    # noise twice the modelled sigma (0.5 px): the chi-square test removes the tail of the
    # residuals, but no residual comes near reoptimize_error_px (7 px), so LM runs once
    rng, poses, pts, fe = _scene(seed=3)
    noisy = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=1.0)
    _, stats = _run(noisy, global_opt=False)
    assert sum(s.n_removed for s in stats) > 50
    assert max(s.passes for s in stats) == 1
    # gross outliers: LM runs again without them
    gross = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=1.0, outlier_fraction=0.10)
    _, stats = _run(gross, global_opt=False)
    assert sum(s.passes == 2 for s in stats) >= len(stats) // 2


def test_chi_square_quantiles_are_scipy_stats_own_values():
    from scipy.stats import chi2

    from backend.local_ba import chi2_isf, chi2_median

    dof = np.arange(1, 2000)
    assert np.array_equal(chi2_median(dof), chi2.median(dof))
    assert np.array_equal(chi2_median(np.array([3, 2, 2, 3])), chi2.median(np.array([3, 2, 2, 3])))
    for p in (1e-6, 1e-3, 0.05, 0.5):
        assert np.array_equal(chi2_isf(p, dof.astype(float)), chi2.isf(p, dof.astype(float)))
    assert len(chi2_median(np.zeros(0, int))) == 0


def test_swaying_landmarks_are_removed_whole_and_counted(monkeypatch):
    # 15 % of the landmarks oscillate 10 cm about their place (leaves in the wind): the landmarks
    # the dynamic test removes are nearly all moving ones, and a static scene loses (almost) none
    import backend.local_ba as local_ba
    from backend.tracks import Tracks

    flagged: set[int] = set()
    removed: list[int] = []
    test = local_ba.dynamic_landmarks
    remove = Tracks.remove_landmark
    seq = None

    def spy(*a, **k):
        ids = test(*a, **k)
        flagged.update(ids)
        return ids

    def remove_spy(self, lm):
        if lm in flagged:
            kf, o = next(iter(self.observations(lm).items()))
            removed.append(int(seq.landmark_ids[kf][o.kp_index]))
        remove(self, lm)

    monkeypatch.setattr(local_ba, "dynamic_landmarks", spy)
    monkeypatch.setattr(Tracks, "remove_landmark", remove_spy)
    rng, poses, pts, fe = _scene(seed=3)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=0.25, moving_fraction=0.15,
                        moving_amplitude_m=0.1)
    on = BackendConfig(dynamic_landmarks=True)
    be, stats = _run(seq, on, global_opt=False)
    n_dyn = sum(s.n_dynamic for s in stats)
    assert n_dyn == len(removed) == be.metrics()["dynamic_landmarks"] >= 10
    assert np.mean(seq.moving[removed]) >= 0.9
    monkeypatch.undo()
    rng, poses, pts, fe = _scene(seed=3)
    static = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=0.25)
    _, stats = _run(static, on, global_opt=False)
    assert sum(s.n_dynamic for s in stats) <= 2
    _, stats = _run(seq, global_opt=False)                     # the default: off
    assert sum(s.n_dynamic for s in stats) == 0


def test_monocular_reobservations_keep_tracks_alive():
    rng, poses, pts, fe = _scene(seed=2)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, mono_fraction=0.3)
    be, _ = _run(seq)
    d, a = _max_errors(poses, be.keyframe_poses())
    assert d < 1e-3 and a < 0.01
    tr = be.tracks
    n_mono = sum(not o.is_stereo for lm in tr.ids() for o in tr.observations(lm).values())
    assert n_mono > 100
    be_no = Backend(BackendConfig(use_mono_observations=False), CAM)
    for kf in seq.keyframes:
        be_no.add_keyframe(kf)
    assert be_no.metrics()["observations"] < be.metrics()["observations"] - n_mono // 2


def test_keyframe_sharing_no_landmark_gets_an_odometry_between_factor():
    rng, poses, pts, fe = _scene(n_kf=10, seed=3)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe)
    m = 5
    seq.keyframes[m].matches_prev = None                   # association lost: only new landmarks
    be, stats = _run(seq)
    assert stats[m].n_reobserved == 0 and stats[m].between_added == 1
    est = be.keyframe_poses()
    assert all(np.isfinite(T).all() for T in est.values())
    d, a = _max_errors(poses[:m], est)                     # before the break: exact
    assert d < 1e-3 and a < 0.01
    for k in range(m + 1, len(poses)):                     # after it: exact relative to keyframe m
        dd, aa = pose_error(inv_T(poses[m]) @ poses[k], inv_T(est[m]) @ est[k])
        assert dd < 1e-3 and aa < 0.01
    # the break itself is bridged by the front-end relative pose
    dd, _ = pose_error(inv_T(est[m - 1]) @ est[m], seq.keyframes[m].T_prev_c)
    assert dd < 1e-6


def test_keyframe_without_any_features_stays_finite():
    rng, poses, pts, fe = _scene(n_kf=6, seed=4)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe)
    empty = make_sequence(poses, np.zeros((0, 3)), CAM, rng, poses_frontend=fe).keyframes[3]
    empty.prev_kf_id = empty.T_prev_c = None               # tracking was lost: no front-end link either
    seq.keyframes[3] = empty
    seq.keyframes[4].matches_prev = None                   # nothing to associate with
    be, stats = _run(seq)
    assert stats[3].between_added == 1 and stats[4].between_added == 1
    est = be.keyframe_poses()
    assert all(np.isfinite(T).all() for T in est.values())
    # linked to the last keyframe through the front-end poses
    dd, aa = pose_error(inv_T(est[2]) @ est[3], inv_T(fe[2]) @ fe[3])
    assert dd < 1e-6 and aa < 1e-4


# --- loops and the pose graph ------------------------------------------------------------------
def _circle(n=24, radius=3.0):
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n
        R = Rotation.from_euler("y", -a).as_matrix()       # camera looks along the tangent
        poses.append(make_T(R, [radius * (1 - np.cos(a)), 0.0, radius * np.sin(a)]))
    return poses


def _drifted(poses, rng):
    fe = [poses[0]]
    bias = make_T(Rotation.from_euler("y", 0.8, degrees=True).as_matrix(), [0.01, 0.0, 0.0])
    for k in range(1, len(poses)):
        fe.append(fe[-1] @ perturb(inv_T(poses[k - 1]) @ poses[k] @ bias, rng, 0.002, 0.05))
    return fe


def _chain_backend(seed=5, cfg=None):
    rng = np.random.default_rng(seed)
    poses = _circle()
    fe = _drifted(poses, rng)
    seq = make_sequence(poses, np.zeros((0, 3)), CAM, rng, poses_frontend=fe)   # odometry only
    be, _ = _run(seq, cfg, global_opt=False)
    return be, poses


def test_loop_factor_pulls_a_drifted_chain_back():
    be, poses = _chain_backend()
    n = len(poses)
    before = be.keyframe_poses()
    err0 = [pose_error(poses[k], before[k])[0] for k in range(n)]
    assert err0[-1] > 0.3                                  # odometry alone has drifted
    be.add_loop(0, n - 1, inv_T(poses[0]) @ poses[-1])
    be.add_loop(n // 2, n - 1, inv_T(poses[n // 2]) @ poses[-1])
    be.optimize_global()
    after = be.keyframe_poses()
    err1 = [pose_error(poses[k], after[k])[0] for k in range(n)]
    assert err1[-1] < 0.1 * err0[-1]
    assert np.mean(err1) < 0.5 * np.mean(err0)
    assert be.metrics()["loops"] == 2 and be.metrics()["global_optimisations"] == 1


def test_a_gross_false_loop_is_down_weighted():
    be, poses = _chain_backend(seed=6)
    n = len(poses)
    before = be.keyframe_poses()
    wrong = inv_T(poses[0]) @ poses[n // 3] @ make_T(np.eye(3), [0.0, 0.0, 40.0])  # 40 m off
    be.add_loop(0, n // 3, wrong)
    be.optimize_global()
    after = be.keyframe_poses()
    assert max(pose_error(before[k], after[k])[0] for k in range(n)) < 0.05


@pytest.mark.parametrize("final_ba", [False, True])
def test_global_optimisation_moves_landmarks_with_their_anchor_keyframe(final_ba):
    """The pose graph alone (final_ba off, or skipped for this call as the pipeline does after a
    loop closure) moves every landmark rigidly with its anchor keyframe."""
    rng, poses, pts, fe = _scene(n_kf=8, seed=7)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe)
    be, _ = _run(seq, BackendConfig(final_ba=final_ba), global_opt=False)
    ids, P = be.landmarks()
    est = be.keyframe_poses()
    local = {lm: transform_points(inv_T(est[be.tracks.anchor(lm)]), p)[0] for lm, p in zip(ids.tolist(), P)}
    be.add_loop(0, 7, inv_T(poses[0]) @ poses[7] @ make_T(np.eye(3), [0.0, 0.0, 0.05]))  # a 5 cm-off loop
    be.optimize_global(full_ba=False) if final_ba else be.optimize_global()
    est2 = be.keyframe_poses()
    assert max(pose_error(est[k], est2[k])[0] for k in est) > 1e-3     # the loop did move poses
    ids2, P2 = be.landmarks()
    for lm, p in zip(ids2.tolist(), P2):
        np.testing.assert_allclose(transform_points(inv_T(est2[be.tracks.anchor(lm)]), p)[0], local[lm], atol=1e-9)


def test_final_full_ba_keeps_exact_solution():
    rng, poses, pts, fe = _scene(n_kf=8, seed=8)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe)
    be, _ = _run(seq, BackendConfig(final_ba=True))
    d, a = _max_errors(poses, be.keyframe_poses())
    assert d < 1e-3 and a < 0.01
    assert be.metrics()["final_ba"] is True


def test_metrics_and_api_errors():
    rng, poses, pts, fe = _scene(n_kf=4, seed=9)
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe)
    be, _ = _run(seq)
    m = be.metrics()
    for key in ("keyframes", "landmarks", "observations", "removed_outliers", "local_ba_ms", "global_opt_ms", "loops"):
        assert key in m
    ba = m["local_ba_ms"]
    assert set(ba) == {"n", "median", "p95", "mean", "max"}
    assert ba["n"] == 4 and 0 < ba["median"] <= ba["p95"] <= ba["max"]
    with pytest.raises(KeyError):
        be.add_loop(0, 99, np.eye(4))
    with pytest.raises(ValueError):
        be.add_keyframe(seq.keyframes[0])
    T = be.frame_pose(2, make_T(np.eye(3), [0.0, 0.0, 0.1]))
    np.testing.assert_allclose(T, be.keyframe_poses()[2] @ make_T(np.eye(3), [0.0, 0.0, 0.1]))
