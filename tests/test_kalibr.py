"""Kalibr camchains read as our calibration: same rectification as our own layout of the same rig,
T_cn_cnm1 taken as the inverse of T_left_right, T_cam_imu as the body, fisheye refused by name."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from forestslam.datasets.calibration import StereoCalibration
from forestslam.cli import main
from forestslam.config import load_config
from forestslam.errors import UserError
from forestslam.datasets.kalibr import read_calibration, read_T_body_cam
from frontend.geometry import inv_T, make_T
from frontend.types import StereoFrame

REPO = Path(__file__).resolve().parents[1]
T_IMU_CAM0 = make_T(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]]), np.array([0.18, 0.15, -0.01]))


@pytest.fixture(scope="module")
def ours():
    return load_config(REPO / "configs" / "botanic_garden.yaml").calibration


def camchain(cal, *, imu: bool = False) -> dict:
    """The Kalibr camchain of our calibration `cal` (cam0 = left, cam1 = right)."""
    def cam(c):
        return {"camera_model": "pinhole", "intrinsics": [c.fx, c.fy, c.cx, c.cy], "distortion_model": "radtan",
                "distortion_coeffs": list(c.distortion), "resolution": [c.width, c.height],
                "rostopic": "/cam/image_raw"}

    d = {"cam0": cam(cal.left), "cam1": cam(cal.right)}
    d["cam1"]["T_cn_cnm1"] = inv_T(np.asarray(cal.T_left_right)).tolist()   # cam0 points into cam1
    if imu:
        T_cam0_imu = inv_T(T_IMU_CAM0)
        d["cam0"]["T_cam_imu"] = T_cam0_imu.tolist()
        d["cam1"]["T_cam_imu"] = (inv_T(np.asarray(cal.T_left_right)) @ T_cam0_imu).tolist()
    return d


def write(path: Path, data) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def test_kalibr_and_our_layout_give_identical_rectification(tmp_path, ours):
    ours_file = write(tmp_path / "ours.yaml", {"calibration": ours.model_dump(mode="json")})
    kal_file = write(tmp_path / "camchain.yaml", camchain(ours))
    a = StereoCalibration.from_config(read_calibration(ours_file))
    b = StereoCalibration.from_config(read_calibration(kal_file))
    ca, cb = a.rectified_camera, b.rectified_camera   # T_cn_cnm1 inverted twice: equal to ~1e-15
    for k in ("fx", "fy", "cx", "cy", "baseline", "width", "height"):
        assert getattr(ca, k) == pytest.approx(getattr(cb, k), rel=1e-12), k
    np.testing.assert_allclose(a.T_left_rectleft, b.T_left_rectleft, atol=1e-12)
    # the rectification maps: the same raw pixels land on the same rectified pixels, images alike
    uv = np.random.default_rng(1).uniform([0, 0], [959, 599], (200, 2))
    np.testing.assert_allclose(a.rectify_points_left(uv), b.rectify_points_left(uv), atol=1e-9)
    np.testing.assert_allclose(a.rectify_points_right(uv), b.rectify_points_right(uv), atol=1e-9)
    img = np.random.default_rng(2).integers(0, 256, (600, 960, 3), dtype=np.uint8)
    fa, fb = a.rectify(StereoFrame(0, 0.0, img, img)), b.rectify(StereoFrame(0, 0.0, img, img))
    np.testing.assert_array_equal(fa.left, fb.left)
    np.testing.assert_array_equal(fa.right, fb.right)


def test_T_cn_cnm1_is_the_inverse_of_T_left_right(tmp_path, ours):
    cal = read_calibration(write(tmp_path / "camchain.yaml", camchain(ours)))
    T = np.asarray(cal.T_left_right)
    np.testing.assert_allclose(T, np.asarray(ours.T_left_right), atol=1e-12)
    assert T[0, 3] == pytest.approx(0.2537, abs=1e-3)          # the right camera sits 25 cm right of the left
    sc = StereoCalibration.from_config(cal)
    assert sc.rectified_camera.baseline == pytest.approx(0.2537, abs=1e-3)   # positive baseline
    # a point 10 m ahead of the left camera lies 25 cm to the left of the right camera's axis
    p_right = inv_T(T) @ np.array([0.0, 0.0, 10.0, 1.0])
    assert p_right[0] == pytest.approx(-0.2537, abs=1e-2)
    # T_left_right written where T_cn_cnm1 belongs (the inverse error) puts cam1 left of cam0: refused
    wrong = camchain(ours)
    wrong["cam1"]["T_cn_cnm1"] = ours.T_left_right
    with pytest.raises(UserError, match=r"cam1.T_cn_cnm1 .*x = -0.254"):
        read_calibration(write(tmp_path / "wrong.yaml", wrong))


def test_T_cam_imu_gives_the_body_transform(tmp_path, ours):
    f = write(tmp_path / "camchain-imucam.yaml", camchain(ours, imu=True))
    cal = read_calibration(f)
    assert cal.body_name == "imu"
    np.testing.assert_allclose(np.asarray(cal.T_body_cam), T_IMU_CAM0, atol=1e-12)
    T, body = read_T_body_cam(f)
    np.testing.assert_allclose(T, T_IMU_CAM0, atol=1e-12)
    assert body == "imu"
    T2, body2 = read_T_body_cam(write(tmp_path / "body.yaml", {"T_body_cam": T_IMU_CAM0.tolist(), "body_name": "x"}))
    np.testing.assert_allclose(T2, T_IMU_CAM0)
    assert body2 == "x"


def test_equidistant_is_refused_with_file_and_key(tmp_path, ours, capsys):
    d = camchain(ours)
    d["cam1"]["distortion_model"] = "equidistant"
    d["cam1"]["distortion_coeffs"] = [0.01, -0.002, 0.0003, 0.0]
    f = write(tmp_path / "fisheye.yaml", d)
    with pytest.raises(UserError, match=r"fisheye.yaml: cam1.distortion_model: 'equidistant' is not supported"):
        read_calibration(f)
    assert main(["calib", "show", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fisheye.yaml" in err[0] and "cam1.distortion_model" in err[0]


def test_missing_key_is_named(tmp_path, ours):
    d = camchain(ours)
    del d["cam0"]["resolution"]
    with pytest.raises(UserError, match=r"missing key cam0.resolution"):
        read_calibration(write(tmp_path / "c.yaml", d))


def test_describe_gives_opencv_rectification_rotations(ours):
    import cv2

    from forestslam.datasets.kalibr import describe

    sc = StereoCalibration.from_config(ours)
    T_rl = inv_T(sc.T_left_right)
    R1, R2, *_ = cv2.stereoRectify(sc.left.K, sc.left.dist, sc.right.K, sc.right.dist, sc.image_size,
                                   T_rl[:3, :3].copy(), T_rl[:3, 3].reshape(3, 1).copy(),
                                   flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    d = describe(ours)
    for R, key in ((R1, "rectification_left"), (R2, "rectification_right")):
        rv = np.degrees(cv2.Rodrigues(R)[0].reshape(3))
        np.testing.assert_allclose([d[key]["x_deg"], d[key]["y_deg"], d[key]["z_deg"]], rv, atol=1e-6)


def test_calib_show_prints_what_was_read(tmp_path, ours, capsys):
    f = write(tmp_path / "camchain.yaml", camchain(ours, imu=True))
    assert main(["calib", "show", str(f)]) == 0
    out = capsys.readouterr().out
    assert "Kalibr camchain" in out and "image size: 960x600" in out
    assert "baseline: 0.2537 m" in out
    assert "right camera in the left frame: [0.2537," in out
    assert "rectification rotation left" in out and "rectification rotation right" in out
    assert "body: imu" in out
    f2 = write(tmp_path / "ours.yaml", {"calibration": ours.model_dump(mode="json")})
    assert main(["calib", "show", str(f2)]) == 0
    out2 = capsys.readouterr().out
    assert "forest-slam calibration" in out2
    # identical numbers from both layouts (apart from the first line and the body)
    assert out.splitlines()[1:-1] == out2.splitlines()[1:-1]


def test_run_takes_a_kalibr_camchain_and_a_body_transform(tmp_path):
    from forestslam.datasets.synth import synthesize

    res = synthesize(tmp_path / "seq", "k", frames=8, trajectory="loop", seed=3, scale=0.25, progress=False,
                     still_s=0.2, map_spacing=0.1, map_radius=8.0)
    synth_cal = load_config(None, calibration=res["calib"]).calibration
    res["calib"].unlink()                        # only the camchain describes the rig now
    kal = write(tmp_path / "camchain.yaml", camchain(synth_cal))
    body = write(tmp_path / "body.yaml", {"T_body_cam": synth_cal.T_body_cam, "body_name": synth_cal.body_name})
    out = tmp_path / "run"
    rc = main(["run", "--bag", str(res["bag"]), "--out", str(out), "--calib", str(kal), "--body-from-cam", str(body),
               "--features", "orb+bf", "--loop", "off", "--set", "mapping.enabled=false", "--quiet"])
    assert rc == 0
    used = load_config(out / "config.yaml").calibration          # the run folder records what was used
    np.testing.assert_allclose(used.T_left_right, synth_cal.T_left_right, atol=1e-12)
    np.testing.assert_allclose(used.T_body_cam, synth_cal.T_body_cam, atol=1e-12)
    assert (out / "trajectory_odometry.tum").is_file()
    m = yaml.safe_load((out / "metrics.json").read_text())
    assert m["trajectories"]["odometry"]["ate_rmse_m"] < 0.05      # ground truth mapped with the right body


def test_a_bad_matrix_is_named_by_its_kalibr_key(tmp_path, ours):
    d = camchain(ours, imu=True)
    d["cam0"]["T_cam_imu"][0][0] = 2.0                                   # not a rotation any more
    with pytest.raises(UserError, match=r"c.yaml: cam0.T_cam_imu: rotation is not orthonormal"):
        read_calibration(write(tmp_path / "c.yaml", d))
