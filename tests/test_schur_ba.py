"""The local BA's Schur-complement solver against GTSAM's Levenberg-Marquardt on the same factors."""

import numpy as np
import pytest

import backend.local_ba as local_ba
import backend.pose_graph as pose_graph
from backend import Backend
from backend.config import BackendConfig
from backend.graph import Between, FactorModels, build_ba_problem, run_lm
from backend.schur_ba import ba_arrays, levenberg_marquardt
from backend.tracks import Observation, Tracks
from forestslam.testing.backend_scenes import default_camera, forward_trajectory, landmarks_ahead, make_sequence, perturb
from frontend.geometry import inv_T, project_stereo, transform_points

CAM = default_camera()


def _window(seed: int, n_kf: int = 6, n_lm: int = 200):
    """Tracks seen by `n_kf` keyframes (pixel noise, a fifth monocular, a few gross outliers, one
    landmark starting behind the first camera), perturbed poses; keyframe 0 held, 2 blurred; an
    odometry between factor and a robust loop factor."""
    rng = np.random.default_rng(seed)
    poses = forward_trajectory(n_kf)
    pts = landmarks_ahead(poses[-1], CAM, n_lm, rng, depth_m=(4.0, 12.0))
    tracks = Tracks()
    lms = []
    for j, p in enumerate(pts):
        lm = None
        for k, T in enumerate(poses):
            uL, v, uR = (float(a[0]) for a in project_stereo(CAM, transform_points(inv_T(T), p)))
            uL, v, uR = uL + rng.normal(0, 0.3), v + rng.normal(0, 0.3), uR + rng.normal(0, 0.3)
            if rng.random() < 0.03:
                uL += rng.uniform(-30, 30)
            obs = Observation(k, j, uL, float("nan") if (k and rng.random() < 0.2) else uR, v)
            if lm is None:
                start = transform_points(poses[0], [0.3, 0.1, -2.0])[0] if j == 0 else p + rng.normal(0, 0.05, 3)
                lm = tracks.new_landmark(start, obs)
            else:
                tracks.add_observation(lm, obs)
        lms.append(lm)
    est = {k: (T if k == 0 else perturb(T, rng, 0.03, 0.5)) for k, T in enumerate(poses)}
    models = FactorModels(BackendConfig(), CAM)
    models.set_keyframe_blur(2, 10.0)
    betweens = [Between(2, 3, perturb(inv_T(poses[2]) @ poses[3], rng, 0.01, 0.2), models.odometry),
                Between(0, 4, perturb(inv_T(poses[0]) @ poses[4], rng, 0.05, 1.0),
                        models.loop_noise(models.loop_sigmas))]          # a robust (Cauchy) one
    return tracks, est, models, list(range(1, n_kf)), [0], lms, betweens


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_schur_solver_takes_gtsams_steps(seed):
    tracks, est, models, variable, fixed, lms, betweens = _window(seed)
    cfg = models.cfg
    prob = build_ba_problem(tracks, est, models, variable, fixed, lms, betweens)
    result, e0, e1, iters = run_lm(prob.graph, prob.values, cfg.local_ba_iterations, cfg.local_ba_relative_tol)
    arrays, obs = ba_arrays(tracks, est, models, variable, fixed, lms, betweens)
    assert len(arrays.pose_factors) == 3                               # the held keyframe's prior, both betweens
    T, P, f0, f1, n = levenberg_marquardt(arrays, CAM, cfg.huber_k, cfg.local_ba_iterations, cfg.local_ba_relative_tol)
    assert obs == prob.obs
    assert arrays.sigma[:, 1].max() > cfg.pixel_sigma                 # the blurred keyframe's uR sigma is in
    assert f0 == pytest.approx(e0, rel=1e-12) and e1 < 0.7 * e0      # it starts where GTSAM does and moves
    assert n == iters and f1 == pytest.approx(e1, rel=1e-9)
    for i, k in enumerate(variable + fixed):
        assert np.abs(T[i] - result.atPose3(local_ba.X(k)).matrix()).max() < 1e-9
    for i, lm in enumerate(lms):
        assert np.abs(P[i] - result.atPoint3(local_ba.L(lm))).max() < 1e-8


def test_the_schur_solver_refuses_rows_not_grouped_by_landmark():
    tracks, est, models, variable, fixed, lms, _ = _window(0, n_lm=20)
    arrays, _ = ba_arrays(tracks, est, models, variable, fixed, lms)
    arrays.lm = arrays.lm[::-1].copy()
    with pytest.raises(ValueError, match="grouped by landmark"):
        levenberg_marquardt(arrays, CAM, models.cfg.huber_k, 10, 1e-5)


def test_a_window_without_observations_is_left_as_it_is():
    tracks, est, models, variable, fixed, _, _ = _window(0, n_lm=5)
    arrays, obs = ba_arrays(tracks, est, models, variable, fixed, [])
    T, P, e0, e1, n = levenberg_marquardt(arrays, CAM, models.cfg.huber_k, 10, 1e-5)
    assert obs == [] and P.shape == (0, 3) and n == 0 and e0 == e1 == 0.0
    assert np.array_equal(T, np.stack([est[k] for k in variable + fixed]))


def _with_each_solver(seq, stat):
    """Keyframe poses and `stat(LocalBAStats)` of every keyframe, with the GTSAM and the Schur solver."""
    runs = []
    for solver in ("gtsam", "schur"):
        be = Backend(BackendConfig(local_ba_solver=solver), CAM)
        stats = [be.add_keyframe(kf) for kf in seq.keyframes]
        runs.append((be.keyframe_poses(), [stat(s) for s in stats]))
    return runs


def test_local_ba_gives_the_same_keyframes_with_either_solver():
    rng = np.random.default_rng(1)
    poses = forward_trajectory(14)
    pts = np.concatenate([landmarks_ahead(T, CAM, 150, rng) for T in poses[::3]])
    fe = [poses[0]] + [perturb(T, rng, 0.05, 1.0) for T in poses[1:]]
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=0.5, mono_fraction=0.3)
    (pa, sa), (pb, sb) = _with_each_solver(seq, lambda s: (s.iterations, s.n_removed, s.passes))
    assert sa == sb and sum(r for _, r, _ in sa) > 0                  # outliers were removed, alike
    assert max(np.abs(pa[k] - pb[k]).max() for k in pa) < 1e-9


def test_windows_with_an_odometry_between_factor_take_gtsams_steps_too():
    rng = np.random.default_rng(3)
    poses = forward_trajectory(10)
    pts = landmarks_ahead(poses[0], CAM, 300, rng)
    fe = [poses[0]] + [perturb(T, rng, 0.03, 0.5) for T in poses[1:]]
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=0.3)
    seq.keyframes[5].matches_prev = None           # association lost: keyframe 5 shares no landmark
    (pa, sa), (pb, sb) = _with_each_solver(seq, lambda s: (s.iterations, s.n_removed, s.between_added))
    assert sa == sb and sum(b for _, _, b in sa) >= 1
    assert max(np.abs(pa[k] - pb[k]).max() for k in pa) < 1e-9


def test_the_final_ba_gives_the_same_keyframes_with_either_solver(monkeypatch):
    rng = np.random.default_rng(2)
    poses = forward_trajectory(12)
    pts = np.concatenate([landmarks_ahead(T, CAM, 120, rng) for T in poses[::3]])
    fe = [poses[0]] + [perturb(T, rng, 0.05, 1.0) for T in poses[1:]]
    seq = make_sequence(poses, pts, CAM, rng, poses_frontend=fe, pixel_noise=0.5, mono_fraction=0.2)
    schur_calls = []
    monkeypatch.setattr(pose_graph, "levenberg_marquardt", lambda *a: schur_calls.append(1) or levenberg_marquardt(*a))
    runs = []
    for solver in ("gtsam", "schur", "auto"):
        if solver == "auto":
            monkeypatch.setattr(pose_graph, "SCHUR_MAX_KEYFRAMES", 11)       # one fewer than the run's
        be = Backend(BackendConfig(final_ba_solver=solver), CAM)
        for kf in seq.keyframes:
            be.add_keyframe(kf)
        be.add_loop(0, 11, inv_T(poses[0]) @ poses[11])
        be.optimize_global(full_ba=False)
        graph_only = be.keyframe_poses()
        be.optimize_global(full_ba=True)
        runs.append((graph_only, be.keyframe_poses(), be.landmarks()))
    (ga, pa, (ia, la)), (gb, pb, (ib, lb)), (_, pc, (_, lc)) = runs
    assert len(schur_calls) == 1                     # the schur run's; auto beyond its limit took GTSAM's
    assert max(np.abs(pa[k] - ga[k]).max() for k in pa) > 1e-4          # the full BA moved the keyframes
    assert max(np.abs(pa[k] - pb[k]).max() for k in pa) < 1e-9
    assert np.array_equal(ia, ib) and len(ia) > 300 and np.abs(la - lb).max() < 1e-8
    assert all(np.array_equal(pa[k], pc[k]) for k in pa) and np.array_equal(la, lc)
