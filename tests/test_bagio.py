"""Bag writing and image decoding: every encoding survives a write -> read round trip, row
padding is honoured, Bayer mosaics demosaic to the right colours, writes are atomic."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from forestslam.datasets.bagio import (
    WRITABLE_ENCODINGS,
    BagError,
    BagWriter,
    decode_image,
    image_msg,
    pose_from_msg,
    pose_stamped_msg,
    rgb_to_encoding,
    stamp_to_sec_nsec,
    write_stereo_bag,
)
from forestslam.errors import UserError
from frontend.geometry import make_T
from scipy.spatial.transform import Rotation

H, W = 40, 64
LEFT, RIGHT = "/dalsa_rgb/left/image_raw", "/dalsa_rgb/right/image_raw"


def random_rgb(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def smooth_rgb() -> np.ndarray:
    """Slow, different ramps per channel: demosaicing is nearly exact and a channel swap is not."""
    y, x = np.mgrid[0:H, 0:W].astype(float)
    r = 40 + 2.0 * x
    g = 200 - 2.5 * y
    b = 220 - 1.5 * x + 0.5 * y
    return np.clip(np.stack([r, g, b], axis=2), 0, 255).round().astype(np.uint8)


def read_all(path):
    """[(topic, log_ns, msg)] of a bag, in bag order."""
    out = []
    with AnyReader([path]) as r:
        for c, t, raw in r.messages():
            out.append((c.topic, t, r.deserialize(raw, c.msgtype)))
    return out


def expected_decoded(rgb: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == "mono8":
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        return np.repeat(g[:, :, None], 3, axis=2)
    return rgb


@pytest.mark.parametrize("version", ["ros1", "ros2"])
@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
def test_exact_encodings_round_trip_pixel_exact(tmp_path, version, encoding):
    name = "s.bag" if version == "ros1" else "s"
    imgs = [(random_rgb(2 * k), random_rgb(2 * k + 1)) for k in range(3)]
    counts = write_stereo_bag(tmp_path / name, ((10.0 + 0.1 * k, l, r) for k, (l, r) in enumerate(imgs)),
                              encoding=encoding, version=version)
    assert counts == {LEFT: 3, RIGHT: 3}
    msgs = read_all(tmp_path / name)
    left = [m for t, _, m in msgs if t == LEFT]
    right = [m for t, _, m in msgs if t == RIGHT]
    for k, (l, r) in enumerate(imgs):
        assert left[k].encoding == encoding
        assert (left[k].width, left[k].height) == (W, H)
        np.testing.assert_array_equal(decode_image(left[k], "test"), expected_decoded(l, encoding))
        np.testing.assert_array_equal(decode_image(right[k], "test"), expected_decoded(r, encoding))
        sec, nsec = stamp_to_sec_nsec(10.0 + 0.1 * k)
        assert (left[k].header.stamp.sec, left[k].header.stamp.nanosec) == (sec, nsec)


def test_bgr8_is_stored_blue_first():
    rgb = random_rgb(3)
    msg = image_msg(0.0, rgb, "bgr8")
    data = np.asarray(msg.data).reshape(H, W, 3)
    np.testing.assert_array_equal(data[..., 0], rgb[..., 2])
    np.testing.assert_array_equal(data[..., 2], rgb[..., 0])


@pytest.mark.parametrize("encoding", ["bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8"])
def test_bayer_round_trip_close_on_smooth_image(tmp_path, encoding):
    rgb = smooth_rgb()
    write_stereo_bag(tmp_path / "b.bag", iter([(1.0, rgb, rgb)]), encoding=encoding)
    msg = [m for t, _, m in read_all(tmp_path / "b.bag") if t == LEFT][0]
    assert msg.encoding == encoding
    assert msg.step == W  # one byte per pixel
    out = decode_image(msg, "test").astype(int)
    assert out.shape == (H, W, 3)
    inner = np.abs(out - rgb.astype(int))[2:-2, 2:-2]
    assert inner.max() <= 3, inner.max()
    # swapped R/B (a wrong pattern) would be off by tens of levels
    assert np.abs(out[..., ::-1] - rgb.astype(int))[2:-2, 2:-2].mean() > 20


def test_bayer_mosaic_keeps_each_sites_colour():
    rgb = random_rgb(5)
    mosaic = rgb_to_encoding(rgb, "bayer_gbrg8")
    assert mosaic[0, 0] == rgb[0, 0, 1] and mosaic[0, 1] == rgb[0, 1, 2]
    assert mosaic[1, 0] == rgb[1, 0, 0] and mosaic[1, 1] == rgb[1, 1, 1]


def test_bayer_pattern_override_demosaics_mono8():
    rgb = smooth_rgb()
    msg = image_msg(0.0, rgb, "bayer_rggb8")
    msg.encoding = "mono8"
    grey = decode_image(msg, "test")
    assert np.array_equal(grey[..., 0], grey[..., 2])  # plain mono: replicated
    out = decode_image(msg, "test", bayer_pattern="RG").astype(int)
    assert np.abs(out - rgb.astype(int))[2:-2, 2:-2].max() <= 3


@pytest.mark.parametrize("encoding", WRITABLE_ENCODINGS)
def test_row_padding_is_removed(encoding):
    rgb = smooth_rgb() if encoding.startswith("bayer") else random_rgb(7)
    plain = decode_image(image_msg(0.0, rgb, encoding), "test")
    padded_msg = image_msg(0.0, rgb, encoding, pad_bytes=5)
    assert padded_msg.step == (W * (3 if encoding in ("rgb8", "bgr8") else 1)) + 5
    np.testing.assert_array_equal(decode_image(padded_msg, "test"), plain)


def test_unknown_encoding_names_source_encoding_and_supported_list():
    msg = image_msg(0.0, random_rgb(1), "rgb8")
    msg.encoding = "yuv422"
    with pytest.raises(BagError) as ei:
        decode_image(msg, "/data/x.bag topic /cam/left")
    text = str(ei.value)
    assert "/data/x.bag topic /cam/left" in text and "yuv422" in text
    assert "rgb8" in text and "bayer_rggb8" in text and "mono8" in text
    assert isinstance(ei.value, UserError)


def test_short_image_data_is_an_error():
    msg = image_msg(0.0, random_rgb(1), "rgb8")
    msg.data = np.asarray(msg.data)[: W * 3 * 10]
    with pytest.raises(BagError, match="too short"):
        decode_image(msg, "src")


def test_compressed_png_decodes_to_rgb(tmp_path):
    from forestslam.datasets.bagio import typestore_for

    rgb = random_rgb(9)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    ts = typestore_for("ros1")
    msg = ts.types["sensor_msgs/msg/CompressedImage"](header=image_msg(0.0, rgb).header, format="png",
                                                       data=buf.reshape(-1))
    np.testing.assert_array_equal(decode_image(msg, "src"), rgb)


def test_pose_stamped_round_trip_and_time_order(tmp_path):
    R = Rotation.from_euler("zyx", [0.3, -0.2, 0.1]).as_matrix()
    gt = [(0.05 * k, make_T(R, [k, 2.0 * k, -0.5])) for k in range(8)]
    frames = ((0.1 * k + 0.01, random_rgb(k), random_rgb(k)) for k in range(4))
    write_stereo_bag(tmp_path / "g.bag", frames, gt)
    msgs = read_all(tmp_path / "g.bag")
    log_ns = [t for _, t, _ in msgs]
    assert log_ns == sorted(log_ns)  # frames and poses merged by stamp
    poses = [m for t, _, m in msgs if t == "/gt_poses"]
    assert len(poses) == 8 and poses[3].header.frame_id == "world"
    for (t, T), m in zip(gt, poses):
        np.testing.assert_allclose(pose_from_msg(m), T, atol=1e-12)


def test_extra_messages_are_written(tmp_path):
    extra = [("/odom_pose", "geometry_msgs/PoseStamped", 0.5, pose_stamped_msg(0.5, np.eye(4), "odom"))]
    counts = write_stereo_bag(tmp_path / "e.bag", iter([(0.0, random_rgb(0), random_rgb(1))]), extra_msgs=extra)
    assert counts["/odom_pose"] == 1
    assert [m.header.frame_id for t, _, m in read_all(tmp_path / "e.bag") if t == "/odom_pose"] == ["odom"]


@pytest.mark.parametrize("version", ["ros1", "ros2"])
def test_failed_write_leaves_nothing_and_keeps_old_bag(tmp_path, version):
    name = "a.bag" if version == "ros1" else "a"
    path = tmp_path / name
    write_stereo_bag(path, iter([(0.0, random_rgb(0), random_rgb(0))]), version=version)

    def broken():
        yield 1.0, random_rgb(1), random_rgb(1)
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_stereo_bag(path, broken(), version=version)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temporary left over
    assert len([1 for t, _, _ in read_all(path) if t == LEFT]) == 1  # the old bag is intact

    # a successful write replaces it
    write_stereo_bag(path, ((k, random_rgb(k), random_rgb(k)) for k in range(3)), version=version)
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
    assert len([1 for t, _, _ in read_all(path) if t == LEFT]) == 3


def test_bag_writer_registers_connections_lazily_and_rejects_type_change(tmp_path):
    with BagWriter(tmp_path / "w.bag") as bag:
        bag.write("/p", bag.pose_stamped_msg(1.0, np.eye(4)))
        with pytest.raises(BagError, match="/p already holds"):
            bag.write("/p", bag.image_msg(1.0, random_rgb(0)))
        bag.write("/p", bag.pose_stamped_msg(2.0, np.eye(4)))
    assert bag.counts == {"/p": 2}
    msgs = read_all(tmp_path / "w.bag")
    assert [t for _, t, _ in msgs] == [1_000_000_000, 2_000_000_000]  # bag time = header stamp


def test_ros1_name_must_end_in_bag(tmp_path):
    with pytest.raises(BagError, match=r"\.bag"):
        BagWriter(tmp_path / "x.db", "ros1")


def test_stamp_conversion_keeps_nanoseconds_at_epoch_scale():
    assert stamp_to_sec_nsec(1.6e9 + 3 / 512) == (1_600_000_000, 5_859_375)
    assert stamp_to_sec_nsec(12.0) == (12, 0)
