"""Stereo calibration and rectification on the BotanicGarden RGB pair."""

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from forestslam.datasets.calibration import CalibrationError, StereoCalibration
from forestslam.config import load_config
from frontend.geometry import inv_T, transform_points
from frontend.types import StereoFrame

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def calib():
    return StereoCalibration.from_config(load_config(REPO / "configs" / "botanic_garden.yaml").calibration)


def _raw_pixels(calib, points_left):
    """Project left-camera points into both raw (distorted) images."""
    pl, _ = cv2.projectPoints(points_left, np.zeros(3), np.zeros(3), calib.left.K, calib.left.dist)
    T_r_l = inv_T(calib.T_left_right)
    pr_c = transform_points(T_r_l, points_left)
    pr, _ = cv2.projectPoints(pr_c, np.zeros(3), np.zeros(3), calib.right.K, calib.right.dist)
    return pl.reshape(-1, 2), pr.reshape(-1, 2)


def test_known_point_projects_to_same_row_in_both_rectified_images(calib):
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-3, 3, 50), rng.uniform(-2, 2, 50), rng.uniform(2, 30, 50)])
    uvl, uvr = _raw_pixels(calib, pts)
    inside = (uvl[:, 0] > 0) & (uvl[:, 0] < 959) & (uvr[:, 0] > 0) & (uvr[:, 0] < 959) & \
             (uvl[:, 1] > 0) & (uvl[:, 1] < 599)
    rl = calib.rectify_points_left(uvl[inside])
    rr = calib.rectify_points_right(uvr[inside])
    assert inside.sum() > 20
    assert np.abs(rl[:, 1] - rr[:, 1]).max() < 0.1
    # disparity gives the depth in the rectified left frame: z = fx * b / d
    cam = calib.rectified_camera
    z_rect = transform_points(inv_T(calib.T_left_rectleft), pts[inside])[:, 2]
    np.testing.assert_allclose(cam.fx * cam.baseline / (rl[:, 0] - rr[:, 0]), z_rect, rtol=1e-4)


def test_rectified_camera_baseline_and_image_maps(calib):
    cam = calib.rectified_camera
    assert cam.baseline == pytest.approx(np.linalg.norm(calib.T_left_right[:3, 3]), rel=1e-6)
    assert (cam.width, cam.height) == (960, 600)
    # rectifying an image pair keeps the size and moves a raw dot to its rectified position
    uv_raw = np.array([[700.3, 200.6]])
    img = np.zeros((600, 960, 3), np.uint8)
    cv2.circle(img, (700, 201), 3, (255, 255, 255), -1)
    fr = calib.rectify(StereoFrame(0, 0.0, img, img))
    assert fr.rectified and fr.left.shape == img.shape
    ys, xs = np.nonzero(fr.left[..., 0] > 128)
    expected = calib.rectify_points_left(uv_raw)[0]
    assert abs(xs.mean() - expected[0]) < 1.0 and abs(ys.mean() - expected[1]) < 1.0


def test_a_right_image_on_demand_is_the_eager_one_made_once(calib, monkeypatch):
    rng = np.random.default_rng(1)
    left, right = (rng.integers(0, 256, (600, 960, 3), dtype=np.uint8) for _ in range(2))
    eager = calib.rectify(StereoFrame(4, 0.4, left, right))
    remaps = []
    real_remap = cv2.remap
    monkeypatch.setattr(cv2, "remap", lambda *a, **k: remaps.append(1) or real_remap(*a, **k))
    lazy = calib.rectify(StereoFrame(4, 0.4, left, right), right_on_demand=True)
    assert len(remaps) == 1 and lazy.rectified and np.array_equal(lazy.left, eager.left)   # the left one only
    assert np.array_equal(lazy.right, eager.right) and lazy.right is lazy.right and len(remaps) == 2
    back = pickle.loads(pickle.dumps(lazy))                    # e.g. through the tracking process's queue
    assert type(back) is StereoFrame
    assert np.array_equal(back.left, eager.left) and np.array_equal(back.right, eager.right)
    assert (back.index, back.stamp, back.rectified) == (4, 0.4, True)


def test_image_size_mismatch_names_both_sizes(calib):
    small = np.zeros((300, 480, 3), np.uint8)
    with pytest.raises(CalibrationError) as e:
        calib.rectify(StereoFrame(3, 0.0, small, small))
    assert "480x300" in str(e.value) and "960x600" in str(e.value)


def test_scaled_calibration_halves_intrinsics(calib):
    half = calib.scaled(0.5)
    assert (half.left.width, half.left.height) == (480, 300)
    assert half.left.K[0, 0] == pytest.approx(calib.left.K[0, 0] / 2)
    assert half.rectified_camera.baseline == pytest.approx(calib.rectified_camera.baseline)
