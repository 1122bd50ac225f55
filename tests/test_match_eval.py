"""match-eval: epipolar error from a ground-truth pose, precision / matching score on a rendered
image-folder sequence, and the command's JSON and pictures."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from forestslam.evaluation.matching import (epipolar_errors, evaluate_pair, evaluate_sequence, fundamental_from_pose,
                                   select_pairs)
from forestslam.datasets.trajectory import Trajectory
from frontend.config import FeaturesConfig
from frontend.features import create_frontend
from frontend.geometry import inv_T, make_T, project, transform_points
from frontend.types import Features, Matches

from forestslam.testing.planar_scene import forest_like_scene, small_camera, trajectory

K = np.array([[200.0, 0, 120.0], [0, 200.0, 75.0], [0, 0, 1]])


def test_sideways_motion_gives_horizontal_epipolar_lines_and_the_vertical_offset_as_error():
    T_c1_c0 = make_T(np.eye(3), [-0.3, 0.0, 0.0])          # camera 1 is 0.3 m to the right
    F = fundamental_from_pose(K, K, T_c1_c0)
    uv0 = np.array([[50.0, 40.0], [100.0, 70.0], [10.0, 20.0]])
    uv1 = uv0 + np.array([[-12.0, 0.0], [-30.0, 2.0], [5.0, -0.5]])   # any u shift is on the line
    np.testing.assert_allclose(epipolar_errors(F, uv0, uv1), [0.0, 2.0, 0.5], atol=1e-9)


def test_true_correspondences_have_zero_error_under_general_motion():
    rng = np.random.default_rng(0)
    X0 = np.c_[rng.uniform(-3, 3, 50), rng.uniform(-2, 2, 50), rng.uniform(4, 20, 50)]
    from scipy.spatial.transform import Rotation

    T_c1_c0 = make_T(Rotation.from_euler("xyz", [2, -5, 1], degrees=True).as_matrix(), [0.1, -0.05, -0.4])
    uv0, uv1 = project(K, X0), project(K, transform_points(T_c1_c0, X0))
    F = fundamental_from_pose(K, K, T_c1_c0)
    assert np.abs(epipolar_errors(F, uv0, uv1)).max() < 1e-9
    # swapping the images needs the inverse pose
    assert np.abs(epipolar_errors(fundamental_from_pose(K, K, inv_T(T_c1_c0)), uv1, uv0)).max() < 1e-9
    # precision and matching score of 50 true matches plus 10 wrong ones, 80 and 70 keypoints
    f0 = Features(np.r_[uv0, rng.uniform(0, 200, (30, 2))].astype(np.float32), np.zeros((80, 1), np.float32),
                  np.ones(80, np.float32), (240, 150))
    f1 = Features(np.r_[uv1, rng.uniform(0, 200, (20, 2))].astype(np.float32), np.zeros((70, 1), np.float32),
                  np.ones(70, np.float32), (240, 150))
    wrong0, wrong1 = np.arange(50, 60), np.arange(60, 70)
    errs = epipolar_errors(F, f0.keypoints_uv[wrong0], f1.keypoints_uv[wrong1])
    n_bad = int((errs >= 3.0).sum())
    m = Matches(np.r_[np.arange(50), wrong0], np.r_[np.arange(50), wrong1], np.ones(60, np.float32))
    res, err = evaluate_pair(f0, f1, m, K, T_c1_c0, 3.0)
    assert res.n_matches == 60 and res.n_correct == 60 - n_bad and n_bad >= 5
    assert res.precision == pytest.approx((60 - n_bad) / 60)
    assert res.matching_score == pytest.approx((60 - n_bad) / 70)
    assert res.translation_m == pytest.approx(np.linalg.norm([0.1, -0.05, -0.4]))


def test_select_pairs_skips_static_pairs_and_spreads_evenly():
    poses = {i: make_T(np.eye(3), [0.0, 0.0, 0.1 * max(i - 3, 0)]) for i in range(20)}   # still for 4 frames
    del poses[10]
    pairs, static = select_pairs(poses, 20, 0)
    assert static == 3 and (3, 4) in pairs and (9, 10) not in pairs and (10, 11) not in pairs
    assert len(pairs) == 19 - 3 - 2
    pairs, _ = select_pairs(poses, 20, 3)
    assert pairs == [(3, 4), (11, 12), (18, 19)]


def _write_folder_sequence(root, n=3, w=240, h=150, f=180.0, wrong_gt=False):
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir()
    cam = small_camera(w, h, f, 0.25)
    scene = forest_like_scene(0, f)
    poses = trajectory(n)
    for i, T in enumerate(poses):
        fr, _ = scene.render_stereo(cam, T)
        cv2.imwrite(str(root / "left" / f"{i:04d}.png"), fr.left)
        cv2.imwrite(str(root / "right" / f"{i:04d}.png"), fr.right)
    (root / "times.txt").write_text("".join(f"{0.1 * i:.3f}\n" for i in range(n)))
    gt = np.stack(poses)
    if wrong_gt:   # downward instead of forward and sideways: vertical epipolar lines, horizontal image motion
        gt[:, :3, 3] = np.c_[np.zeros(n), np.arange(n) * 0.2, np.zeros(n)]
    Trajectory(np.arange(n) * 0.1, gt, "left_camera").write_tum(root / "groundtruth.tum")
    camd = dict(fx=f, fy=f, cx=cam.cx, cy=cam.cy, distortion=[0, 0, 0, 0], width=w, height=h)
    T = np.eye(4)
    T[0, 3] = 0.25
    (root / "calib.yaml").write_text(yaml.safe_dump({"calibration": {"left": camd, "right": camd,
                                                                     "T_left_right": T.tolist()}}))
    return root


def test_orb_on_a_rendered_sequence_is_precise_and_a_wrong_ground_truth_is_not(tmp_path):
    from forestslam.datasets.sequence import open_sequence

    fe = create_frontend(FeaturesConfig(name="orb+bf", max_keypoints=500))
    good = evaluate_sequence(open_sequence(_write_folder_sequence(tmp_path / "good")), fe, n_pairs=5,
                             image_dir=tmp_path / "pics", n_images=1, progress=False)
    assert [(p.frame0, p.frame1) for p in good.pairs] == [(0, 1), (1, 2)]
    assert good.precision > 0.85 and 0.2 < good.matching_score <= good.precision
    assert max(p.median_error_px for p in good.pairs) < 0.7
    assert len(good.images) == 1 and cv2.imread(good.images[0]).shape == (150 + 34, 480, 3)
    # the images move by a few pixels only, so the wrong geometry shows at a 1 px threshold
    seq_bad = open_sequence(_write_folder_sequence(tmp_path / "bad", wrong_gt=True))
    bad = evaluate_sequence(seq_bad, fe, n_pairs=5, threshold_px=1.0, progress=False)
    good1 = evaluate_sequence(open_sequence(tmp_path / "good"), fe, n_pairs=5, threshold_px=1.0, progress=False)
    assert bad.precision < 0.5 * good1.precision
    assert min(p.median_error_px for p in bad.pairs) > 1.5


def test_match_eval_command_writes_json_with_definitions(tmp_path, capsys):
    from forestslam.cli import main

    seq = _write_folder_sequence(tmp_path / "seq")
    rc = main(["match-eval", "--bag", str(seq), "--features", "orb+bf", "--out", str(tmp_path / "out"),
               "--images", "0", "--threshold-px", "2"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| seq | 2 |" in out
    data = json.loads((tmp_path / "out" / "match_eval.json").read_text())
    assert data["threshold_px"] == 2.0 and data["features"] == "orb+bf"
    s = data["sequences"][0]
    assert s["n_pairs"] == 2 and len(s["pairs"]) == 2 and 0 < s["precision"] <= 1
    assert data["average"]["precision"] == pytest.approx(s["precision"])
    assert "min(#keypoints0, #keypoints1)" in data["definition"]["matching_score"]
