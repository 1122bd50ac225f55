"""The record of the Tracking stage's output: every keyframe packet comes back exactly."""

from __future__ import annotations

import dataclasses

import numpy as np

from forestslam.datasets.trajectory import Trajectory
from forestslam.record import FrameRecord, Record, RecordHeader, RecordWriter
from frontend.types import BlurEstimate, Features, Keyframe, MapView, Matches, StereoPoints


def _keyframe(rng, kf_id: int, prev: int | None, disparity: str) -> Keyframe:
    n = 50
    uv = rng.uniform(0, 100, (n, 2)).astype(np.float32)
    valid = rng.random(n) > 0.3
    P = np.where(valid[:, None], rng.uniform(1, 9, (n, 3)), np.nan)
    img = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    disp = None
    if disparity == "sgbm":      # SGBM's 1/16 px steps, NaN where invalid: stored exactly as 16-bit PNG
        disp = (rng.integers(20, 1000, (30, 40)) / 16.0).astype(np.float32)
        disp[rng.random((30, 40)) < 0.2] = np.nan
    elif disparity == "float":   # anything else: stored as float32
        disp = rng.uniform(1, 60, (30, 40)).astype(np.float32)
    m = None if prev is None else Matches(np.arange(10), np.arange(10)[::-1].copy(), rng.random(10).astype(np.float32))
    return Keyframe(kf_id, 3 * kf_id, 0.1 * kf_id, np.eye(4) + 0.01 * kf_id,
                    Features(uv, rng.standard_normal((n, 8)).astype(np.float32), rng.random(n).astype(np.float32),
                             (40, 30)),
                    StereoPoints(np.where(valid[:, None], uv - 3, np.nan).astype(np.float32), P, valid),
                    prev_kf_id=prev, matches_prev=m, T_prev_c=None if prev is None else np.eye(4) * 1.5,
                    image_left=img, image_right=img[..., ::-1].copy() if disparity == "none" else None, disparity=disp)


def _header() -> RecordHeader:
    return RecordHeader(config={"name": "t"}, calibration={}, sequence="s.bag", sequence_path="/x/s.bag",
                        camera={"fx": 50.0, "fy": 50.0, "cx": 20.0, "cy": 15.0, "baseline": 0.1, "width": 40,
                                "height": 30}, T_left_rect=np.eye(4).tolist(), tracking={"frames": np.int64(3)})


def test_keyframes_frames_and_ground_truth_come_back_exactly(tmp_path):
    rng = np.random.default_rng(0)
    kfs = [_keyframe(rng, 0, None, "sgbm"), _keyframe(rng, 1, 0, "float"), _keyframe(rng, 2, 1, "none")]
    kfs[1] = dataclasses.replace(kfs[1], blur=BlurEstimate(7.25, -3.5, 0.4))   # what the back end weighs by
    frames = [FrameRecord(0, 0.0, np.eye(4), 0, np.eye(4), "init"), FrameRecord(1, 0.05, np.eye(4) * 2, None, None,
                                                                                 "lost", False)]
    gt = Trajectory(np.array([0.0, 0.05]), np.stack([np.eye(4)] * 2), "left_camera")
    w = RecordWriter(tmp_path / "r.npz", descriptors_float16=True)
    # map views between the keyframes (frame indices 0, 3, 6): two after keyframe 0, one after keyframe 1
    views = [MapView(f, 0.05 * f, kf, np.eye(4) * (1 + f), np.eye(4) * (2 + f),
                     rng.integers(0, 256, (30, 40, 3), dtype=np.uint8), rng.integers(0, 256, (30, 40, 3), dtype=np.uint8))
             for f, kf in ((1, 0), (2, 0), (4, 1))]
    for kf in kfs:
        w.add_keyframe(kf)
        for v in views:
            if v.ref_kf_id == kf.id:
                w.add_view(v)
    w.close(_header(), frames, gt)
    assert [p.name for p in tmp_path.iterdir()] == ["r.npz"]          # no partial file left

    rec = Record(tmp_path / "r.npz")
    assert rec.header.tracking == {"frames": 3} and rec.header.n_frames == 2
    assert len(rec.frames) == 2 and all(
        (a.index, a.stamp, a.status, a.ok, a.ref_kf_id) == (b.index, b.stamp, b.status, b.ok, b.ref_kf_id)
        and np.array_equal(a.T_w_c, b.T_w_c) for a, b in zip(rec.frames, frames))
    assert rec.frames[1].T_kf_c is None and np.array_equal(rec.frames[0].T_kf_c, np.eye(4))
    assert np.array_equal(rec.ground_truth.poses, gt.poses) and rec.ground_truth.frame == "left_camera"
    packets = list(rec.packets())                    # in the order Tracking made them
    assert [(type(p).__name__, p.frame_index) for p in packets] == [
        ("Keyframe", 0), ("MapView", 1), ("MapView", 2), ("Keyframe", 3), ("MapView", 4), ("Keyframe", 6)]
    for a, b in zip(views, [p for p in packets if isinstance(p, MapView)]):
        assert (a.frame_index, a.stamp, a.ref_kf_id) == (b.frame_index, b.stamp, b.ref_kf_id)
        for x, y in ((a.T_kf_c, b.T_kf_c), (a.T_w_c, b.T_w_c), (a.image_left, b.image_left),
                     (a.image_right, b.image_right)):
            assert x.dtype == y.dtype and np.array_equal(x, y)
    back = list(rec.keyframes())
    assert [k.id for k in back] == [0, 1, 2]
    for a, b in zip(kfs, back):
        assert (a.frame_index, a.stamp, a.prev_kf_id, a.features.image_size, a.blur) == \
               (b.frame_index, b.stamp, b.prev_kf_id, b.features.image_size, b.blur)
        for x, y in ((a.T_w_c, b.T_w_c), (a.features.keypoints_uv, b.features.keypoints_uv),
                     (a.features.scores, b.features.scores), (a.stereo.uv_right, b.stereo.uv_right),
                     (a.stereo.points_c, b.stereo.points_c), (a.stereo.valid, b.stereo.valid),
                     (a.image_left, b.image_left), (a.image_right, b.image_right), (a.disparity, b.disparity),
                     (a.T_prev_c, b.T_prev_c)):
            assert (x is None and y is None) or (x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True))
        # as loop closing keeps them with loop.store_float16
        assert b.features.descriptors.dtype == np.float16
        assert np.array_equal(b.features.descriptors, a.features.descriptors.astype(np.float16))
        if a.matches_prev is None:
            assert b.matches_prev is None
        else:
            assert np.array_equal(a.matches_prev.idx1, b.matches_prev.idx1)
            assert np.array_equal(a.matches_prev.confidence, b.matches_prev.confidence)
    rec.close()


def test_an_unfinished_record_leaves_no_file(tmp_path):
    w = RecordWriter(tmp_path / "r.npz")
    w.add_keyframe(_keyframe(np.random.default_rng(1), 0, None, "sgbm"))
    w.abort()
    assert list(tmp_path.iterdir()) == []


def test_a_version_1_record_without_map_views_is_still_read(tmp_path):
    import json
    import zipfile

    w = RecordWriter(tmp_path / "r.npz")
    w.add_keyframe(_keyframe(np.random.default_rng(2), 0, None, "sgbm"))
    w.close(_header(), [FrameRecord(0, 0.0, np.eye(4), 0, np.eye(4), "init")], None)
    with zipfile.ZipFile(tmp_path / "r.npz") as src, zipfile.ZipFile(tmp_path / "v1.npz", "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "header.json":                 # what version 1 wrote: no map views
                h = json.loads(data)
                h["version"] = 1
                del h["views"]
                data = json.dumps(h).encode()
            dst.writestr(name, data)
    rec = Record(tmp_path / "v1.npz")
    assert rec.header.views == [] and [type(p).__name__ for p in rec.packets()] == ["Keyframe"]
    rec.close()
