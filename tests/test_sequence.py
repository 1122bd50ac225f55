"""Sequences: bags and image folders read back as the frames, pairs, calibration and ground
truth that were written; bad input is one clear SequenceError naming the file."""

from __future__ import annotations

import logging
import os
import shutil

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from forestslam.datasets.bagio import BagWriter, write_stereo_bag
from forestslam.datasets.calibration import CalibrationError, PinholeCamera, StereoCalibration
from forestslam.config import DatasetConfig, load_config
from forestslam.errors import UserError
from forestslam.datasets.sequence import (
    BagSequence,
    FolderSequence,
    SequenceError,
    open_sequence,
    pair_by_stamp,
    select_indices,
)
from forestslam.datasets.trajectory import Trajectory
from frontend.geometry import inv_T, make_T

H, W = 40, 64
LEFT, RIGHT = "/dalsa_rgb/left/image_raw", "/dalsa_rgb/right/image_raw"
EPOCH = 1.6e9  # realistic stamps: float64 seconds since 1970


def frame_imgs(k: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(k)
    return (rng.integers(0, 256, (H, W, 3), dtype=np.uint8), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))


def small_calibration(w: int = W, h: int = H) -> StereoCalibration:
    K = np.array([[50.0, 0, w / 2 - 0.5], [0, 50.0, h / 2 - 0.5], [0, 0, 1]])
    R_bc = Rotation.from_euler("xyz", [-90.0, 0.5, -90.0], degrees=True).as_matrix()  # z-forward cam on x-forward body
    T_body_cam = make_T(R_bc, [0.18, 0.15, -0.01])
    return StereoCalibration(PinholeCamera(K, np.zeros(4), w, h), PinholeCamera(K.copy(), np.zeros(4), w, h),
                             make_T(np.eye(3), [0.25, 0, 0]), T_body_cam, "xsens")


def write_calib_yaml(path, cal: StereoCalibration) -> None:
    path.write_text(yaml.safe_dump({"calibration": cal.to_config().model_dump(mode="json")}))


# analytic body motion: constant velocity + constant yaw rate
V = np.array([0.8, -0.3, 0.05])
P0 = np.array([1.0, 2.0, 0.3])
YAW0, YAW_RATE = 0.2, 0.7  # rad, rad/s


def T_w_body(t: float) -> np.ndarray:
    return make_T(Rotation.from_euler("z", YAW0 + YAW_RATE * t).as_matrix(), P0 + V * t)


def write_bag(path, n=6, version="ros1", gt=None, **kw):
    frames = ((EPOCH + 0.1 * k, *frame_imgs(k)) for k in range(n))
    write_stereo_bag(path, frames, gt, version=version, **kw)
    return path


def listing(folder):
    return sorted(os.listdir(folder))


@pytest.mark.parametrize("version", ["ros1", "ros2"])
def test_bag_round_trip_frames_stamps_metadata(tmp_path, version):
    path = write_bag(tmp_path / ("s.bag" if version == "ros1" else "s"), n=5, version=version)
    before = listing(tmp_path)
    seq = open_sequence(path, DatasetConfig(gt_topic=None))
    assert isinstance(seq, BagSequence) and len(seq) == 5
    frames = list(seq)
    assert [f.index for f in frames] == list(range(5))
    for k, f in enumerate(frames):
        l, r = frame_imgs(k)
        np.testing.assert_array_equal(f.left, l)
        np.testing.assert_array_equal(f.right, r)
        assert f.rectified is False
        assert abs(f.stamp - (EPOCH + 0.1 * k)) < 1e-6
    np.testing.assert_array_equal(seq.stamps, [f.stamp for f in frames])
    assert seq.metadata["format"] == version
    assert seq.metadata["n_pairs"] == 5 and seq.metadata["image_size"] == [W, H]
    assert seq.metadata["topics"][LEFT]["count"] == 5
    assert abs(seq.metadata["duration_s"] - 0.4) < 1e-6
    assert seq.ground_truth is None and seq.ground_truth_body is None and seq.calibration is None
    assert seq.stats["dropped"] == 0
    assert listing(tmp_path) == before  # reading writes nothing
    # iterating again (or stopping early) works: each iteration reads the bag afresh
    it = iter(seq)
    np.testing.assert_array_equal(next(it).left, frame_imgs(0)[0])
    it.close()
    assert len(list(seq)) == 5


@pytest.mark.parametrize("encoding", ["bgr8", "mono8", "bayer_grbg8"])
def test_bag_sequence_decodes_encodings_to_rgb(tmp_path, encoding):
    path = write_bag(tmp_path / "e.bag", n=2, encoding=encoding)
    seq = open_sequence(path)
    f = next(iter(seq))
    assert f.left.shape == (H, W, 3) and f.left.dtype == np.uint8
    if encoding == "bgr8":
        np.testing.assert_array_equal(f.left, frame_imgs(0)[0])
    elif encoding == "mono8":
        grey = cv2.cvtColor(frame_imgs(0)[0], cv2.COLOR_RGB2GRAY)
        np.testing.assert_array_equal(f.left, np.repeat(grey[:, :, None], 3, axis=2))
    assert seq.metadata["left_encoding"] == encoding


def test_pairing_with_a_dropped_right_frame(tmp_path, caplog):
    n, dropped = 8, 3

    def frames():
        for k in range(n):
            yield EPOCH + 0.1 * k, *frame_imgs(k)

    # right images 1 ms late (within the 5 ms tolerance), right image 3 missing
    with BagWriter(tmp_path / "d.bag") as bag:
        for t, l, r in frames():
            k = round((t - EPOCH) / 0.1)
            bag.write(LEFT, bag.image_msg(t, l, "rgb8"))
            if k != dropped:
                bag.write(RIGHT, bag.image_msg(t + 0.001, r, "rgb8"))
    with caplog.at_level(logging.WARNING, logger="forestslam.datasets.sequence"):
        seq = open_sequence(tmp_path / "d.bag", DatasetConfig(gt_topic=None, pair_tolerance_s=0.005))
    assert len(seq) == n - 1
    assert seq.stats["unpaired_left"] == 1 and seq.stats["unpaired_right"] == 0
    assert seq.stats["dropped"] == 1 and seq.stats["pairs"] == n - 1
    assert "1 left and 0 right images have no partner" in caplog.text
    kept = [k for k in range(n) if k != dropped]
    for f, k in zip(seq, kept):
        l, r = frame_imgs(k)
        np.testing.assert_array_equal(f.left, l)
        np.testing.assert_array_equal(f.right, r)  # right k, never its neighbour
        assert abs(f.stamp - (EPOCH + 0.1 * k)) < 1e-6
    np.testing.assert_array_equal(seq.pair_indices, np.arange(n - 1))


def test_pair_by_stamp_prefers_the_nearer_left_image():
    # left 0 and 100, right 55: right belongs to left 100 (45 away), not left 0 (55 away)
    il, ir = pair_by_stamp(np.array([0, 100, 200]), np.array([55, 200]), tol_ns=60)
    assert il.tolist() == [1, 2] and ir.tolist() == [0, 1]
    il, ir = pair_by_stamp(np.array([0, 100, 200]), np.array([45, 200]), tol_ns=60)
    assert il.tolist() == [0, 2] and ir.tolist() == [0, 1]
    il, ir = pair_by_stamp(np.array([0, 100]), np.array([300, 400]), tol_ns=60)
    assert il.tolist() == [] and ir.tolist() == []


def test_ground_truth_interpolation_matches_analytic_motion(tmp_path):
    # GT at 128 Hz for 1 s; images every 45/512 s starting at 1/512 s, i.e. mostly between GT stamps
    gt_t = [i / 128 for i in range(129)]
    img_t = [(45 * k + 1) / 512 for k in range(10)]
    assert sum(1 for t in img_t if (t * 128) % 1 != 0) >= 7
    with BagWriter(tmp_path / "gt.bag") as bag:
        frames = iter(img_t)
        for t in gt_t:
            bag.write("/gt_poses", bag.pose_stamped_msg(EPOCH + t, T_w_body(t)))
        for k, t in enumerate(img_t):
            l, r = frame_imgs(k)
            bag.write(LEFT, bag.image_msg(EPOCH + t, l))
            bag.write(RIGHT, bag.image_msg(EPOCH + t, r))
    cal = small_calibration()
    write_calib_yaml(tmp_path / "gt.calib.yaml", cal)  # found beside the bag
    seq = open_sequence(tmp_path / "gt.bag")
    assert seq.calibration is not None
    np.testing.assert_allclose(seq.calibration.T_body_cam, cal.T_body_cam, atol=1e-15)
    body, cam = seq.ground_truth_body, seq.ground_truth
    assert cam.frame == "left_camera" and body.frame == "xsens"
    assert len(body) == len(cam) == 10
    np.testing.assert_array_equal(cam.stamps, seq.stamps)
    for k, t in enumerate(img_t):
        for got, want in ((body.poses[k], T_w_body(t)), (cam.poses[k], T_w_body(t) @ cal.T_body_cam)):
            assert np.linalg.norm(got[:3, 3] - want[:3, 3]) < 1e-6
            dR = Rotation.from_matrix(got[:3, :3].T @ want[:3, :3]).magnitude()
            assert dR < 1e-6
    assert abs(seq.metadata["path_length_m"] - cam.path_length()) < 1e-12
    cam_xyz = np.stack([(T_w_body(t) @ cal.T_body_cam)[:3, 3] for t in img_t])
    assert abs(cam.path_length() - np.linalg.norm(np.diff(cam_xyz, axis=0), axis=1).sum()) < 1e-5


def test_frames_outside_ground_truth_are_counted(tmp_path):
    gt = [(EPOCH + 0.05 + 0.01 * i, T_w_body(0.05 + 0.01 * i)) for i in range(41)]  # covers 0.05 .. 0.45 s
    write_bag(tmp_path / "p.bag", n=6, gt=gt)
    seq = open_sequence(tmp_path / "p.bag", calibration=small_calibration())
    assert seq.stats["frames_without_gt"] == 2  # stamps 0.0 and 0.5
    assert len(seq.ground_truth) == 4
    assert np.allclose(seq.ground_truth.stamps - EPOCH, [0.1, 0.2, 0.3, 0.4], atol=1e-6)


def test_start_end_stride_max_frames(tmp_path):
    gt = [(EPOCH + 0.01 * i, T_w_body(0.01 * i)) for i in range(101)]
    path = write_bag(tmp_path / "c.bag", n=10, gt=gt)
    cal = small_calibration()
    seq = open_sequence(path, DatasetConfig(start=2, stride=3, max_frames=2), cal)
    assert len(seq) == 2
    frames = list(seq)
    assert [f.index for f in frames] == [0, 1]
    assert seq.pair_indices.tolist() == [2, 5]
    for f, k in zip(frames, (2, 5)):
        np.testing.assert_array_equal(f.left, frame_imgs(k)[0])
        assert abs(f.stamp - (EPOCH + 0.1 * k)) < 1e-6
    np.testing.assert_array_equal(seq.ground_truth.stamps, seq.stamps)
    assert seq.metadata["n_pairs"] == 10 and seq.metadata["n_frames"] == 2
    seq = open_sequence(path, DatasetConfig(start=1, end=4), cal)
    assert seq.pair_indices.tolist() == [1, 2, 3]
    assert [np.array_equal(f.right, frame_imgs(k)[1]) for f, k in zip(seq, (1, 2, 3))] == [True] * 3
    with pytest.raises(SequenceError, match="select no frames of the 10 stereo pairs"):
        open_sequence(path, DatasetConfig(start=20), cal)


def test_select_indices_rules():
    assert select_indices(10, DatasetConfig()).tolist() == list(range(10))
    assert select_indices(10, DatasetConfig(start=8, max_frames=5)).tolist() == [8, 9]
    assert select_indices(10, DatasetConfig(end=3, stride=2)).tolist() == [0, 2]


def test_missing_topic_lists_the_topics_of_the_bag(tmp_path):
    path = write_bag(tmp_path / "m.bag", n=2, gt=[(EPOCH, np.eye(4))])
    with pytest.raises(SequenceError) as ei:
        open_sequence(path, DatasetConfig(left_topic="/camera/left/image_raw"))
    text = str(ei.value)
    assert str(path) in text and "/camera/left/image_raw" in text
    assert LEFT in text and RIGHT in text and "/gt_poses" in text and "sensor_msgs/msg/Image" in text


def test_missing_gt_topic_is_only_a_warning(tmp_path, caplog):
    path = write_bag(tmp_path / "n.bag", n=2)
    with caplog.at_level(logging.WARNING):
        seq = open_sequence(path, DatasetConfig(gt_topic="/gt_poses"))
    assert seq.ground_truth is None and "/gt_poses is not in the bag" in caplog.text


@pytest.mark.parametrize("version", ["ros1", "ros2"])
def test_truncated_bag_is_a_sequence_error_naming_the_file(tmp_path, version):
    src = write_bag(tmp_path / ("full.bag" if version == "ros1" else "full"), n=6, version=version)
    data_file = src if version == "ros1" else next(src.glob("*.db3"))
    data = data_file.read_bytes()
    for cut in (10, len(data) // 2, len(data) - 30):
        if version == "ros1":
            bad = tmp_path / f"cut{cut}.bag"
            bad.write_bytes(data[:cut])
        else:
            bad = tmp_path / f"cut{cut}"
            shutil.copytree(src, bad)
            (bad / data_file.name).write_bytes(data[:cut])
        with pytest.raises(SequenceError) as ei:
            list(open_sequence(bad, DatasetConfig(gt_topic=None)))
        assert str(bad) in str(ei.value)


def test_empty_bag_and_bag_without_pairs(tmp_path):
    with BagWriter(tmp_path / "empty.bag"):
        pass
    with pytest.raises(SequenceError, match="empty") as ei:
        open_sequence(tmp_path / "empty.bag")
    assert str(tmp_path / "empty.bag") in str(ei.value)

    with BagWriter(tmp_path / "far.bag") as bag:  # right images 50 ms after the left ones
        for k in range(3):
            l, r = frame_imgs(k)
            bag.write(LEFT, bag.image_msg(EPOCH + k, l))
            bag.write(RIGHT, bag.image_msg(EPOCH + k + 0.05, r))
    with pytest.raises(SequenceError, match="no stereo pairs.*pair_tolerance_s=0.005") as ei:
        open_sequence(tmp_path / "far.bag", DatasetConfig(gt_topic=None))
    assert str(tmp_path / "far.bag") in str(ei.value)


def test_calibration_size_mismatch_says_both_sizes(tmp_path):
    path = write_bag(tmp_path / "z.bag", n=2)
    cfg = load_config("configs/botanic_garden.yaml")
    cal = StereoCalibration.from_config(cfg.calibration)
    with pytest.raises(CalibrationError) as ei:
        open_sequence(path, cfg.dataset, cal)
    assert "64x40" in str(ei.value) and "960x600" in str(ei.value) and str(path) in str(ei.value)


def test_inconsistent_image_size_names_file_topic_and_frame(tmp_path):
    with BagWriter(tmp_path / "i.bag") as bag:
        for k in range(4):
            l, r = frame_imgs(k)
            if k == 2:
                r = np.zeros((H + 2, W, 3), np.uint8)
            bag.write(LEFT, bag.image_msg(EPOCH + k * 0.1, l))
            bag.write(RIGHT, bag.image_msg(EPOCH + k * 0.1, r))
    seq = open_sequence(tmp_path / "i.bag", DatasetConfig(gt_topic=None))
    got = []
    with pytest.raises(SequenceError) as ei:
        for f in seq:
            got.append(f.index)
    assert got == [0, 1]
    text = str(ei.value)
    assert str(tmp_path / "i.bag") in text and RIGHT in text and "frame 2" in text and "64x42" in text


def test_unknown_encoding_is_a_sequence_error(tmp_path):
    with BagWriter(tmp_path / "u.bag") as bag:
        for k in range(2):
            l, r = frame_imgs(k)
            for topic, img in ((LEFT, l), (RIGHT, r)):
                msg = bag.image_msg(EPOCH + k, img)
                msg.encoding = "yuv422"
                bag.write(topic, msg)
    with pytest.raises(SequenceError) as ei:
        open_sequence(tmp_path / "u.bag")
    text = str(ei.value)
    assert "yuv422" in text and str(tmp_path / "u.bag") in text and LEFT in text and "rgb8" in text
    assert isinstance(ei.value, UserError)


def test_open_sequence_dispatch_and_errors(tmp_path):
    r2 = write_bag(tmp_path / "r2", n=2, version="ros2")
    assert open_sequence(next(r2.glob("*.db3")), DatasetConfig(gt_topic=None)).metadata["format"] == "ros2"
    with pytest.raises(SequenceError, match="not found"):
        open_sequence(tmp_path / "nothing.bag")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(SequenceError, match="not a sequence"):
        open_sequence(tmp_path / "notes.txt")
    shutil.copy(write_bag(tmp_path / "x.bag", n=2), tmp_path / "renamed.dat")
    with pytest.raises(SequenceError, match="rename it to end in .bag"):
        open_sequence(tmp_path / "renamed.dat")
    (tmp_path / "plain").mkdir()
    with pytest.raises(SequenceError, match="neither a ROS2 bag"):
        open_sequence(tmp_path / "plain")


# --- image folders -------------------------------------------------------------------------
def make_folder(root, n=5, gt_frame: str | None = "body", cal: StereoCalibration | None = None):
    (root / "left").mkdir(parents=True)
    (root / "right").mkdir()
    stamps = [EPOCH + 0.1 * k for k in range(n)]
    for k in range(n):
        l, r = frame_imgs(k)
        cv2.imwrite(str(root / "left" / f"{k}.png"), cv2.cvtColor(l, cv2.COLOR_RGB2BGR))  # 0..n: natural sort
        cv2.imwrite(str(root / "right" / f"{k}.png"), cv2.cvtColor(r, cv2.COLOR_RGB2BGR))
    (root / "times.txt").write_text("# stamps\n" + "\n".join(f"{t:.6f}" for t in stamps) + "\n")
    if gt_frame is not None:
        t = np.arange(0, 0.5 * n, 0.01)
        tr = Trajectory(EPOCH + t, np.stack([T_w_body(x) for x in t]), gt_frame)
        tr.write_tum(root / "groundtruth.tum")
    if cal is not None:
        write_calib_yaml(root / "calib.yaml", cal)
    return root


def test_folder_sequence_with_body_ground_truth(tmp_path):
    cal = small_calibration()
    root = make_folder(tmp_path / "seq", n=12, gt_frame="body", cal=cal)
    before = listing(root)
    seq = open_sequence(root, DatasetConfig(stride=5))
    assert isinstance(seq, FolderSequence) and len(seq) == 3
    assert seq.pair_indices.tolist() == [0, 5, 10]  # "10.png" after "5.png"
    for f, k in zip(seq, (0, 5, 10)):
        l, r = frame_imgs(k)
        np.testing.assert_array_equal(f.left, l)
        np.testing.assert_array_equal(f.right, r)
    for k, stamp in enumerate(seq.stamps):
        t = stamp - EPOCH
        want = T_w_body(t) @ cal.T_body_cam
        assert np.linalg.norm(seq.ground_truth.poses[k][:3, 3] - want[:3, 3]) < 1e-5  # TUM text: 9 decimals
        np.testing.assert_allclose(seq.ground_truth_body.poses[k], T_w_body(t), atol=1e-5)
    assert listing(root) == before


def test_folder_sequence_with_camera_ground_truth(tmp_path):
    cal = small_calibration()
    root = make_folder(tmp_path / "seq", n=3, gt_frame="left_camera", cal=cal)
    seq = open_sequence(root)
    # the file's poses are taken as left-camera poses; the body is derived with T_body_cam
    np.testing.assert_allclose(seq.ground_truth.poses[1], T_w_body(0.1), atol=1e-5)
    np.testing.assert_allclose(seq.ground_truth_body.poses[1], T_w_body(0.1) @ inv_T(cal.T_body_cam), atol=1e-5)


def test_folder_errors(tmp_path):
    root = make_folder(tmp_path / "a", n=3, gt_frame=None)
    (root / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(SequenceError, match="2 stamps for 3 image pairs"):
        open_sequence(root)
    root = make_folder(tmp_path / "b", n=3, gt_frame=None)
    os.remove(root / "right" / "2.png")
    with pytest.raises(SequenceError, match="3 images in left/ but 2 in right/"):
        open_sequence(root)
    root = make_folder(tmp_path / "c", n=3, gt_frame=None)
    cv2.imwrite(str(root / "right" / "1.png"), np.zeros((H, W + 4, 3), np.uint8))
    with pytest.raises(SequenceError, match=r"1\.png.*68x40"):
        list(open_sequence(root))
    root = make_folder(tmp_path / "d", n=3, gt_frame=None, cal=small_calibration(W * 2, H * 2))
    with pytest.raises(CalibrationError, match="64x40.*128x80"):
        open_sequence(root)
