"""Motion-blur degradation: a normalised line kernel, blur only along its direction, both images."""

from __future__ import annotations

import numpy as np
import pytest

from frontend.config import DegradationConfig
from frontend.degrade import apply_degradation, line_kernel, motion_blur
from frontend.types import StereoFrame


def _checker(h: int = 60, w: int = 80) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return (((u // 10) + (v // 10)) % 2 * 200 + 20).astype(np.uint8)


@pytest.mark.parametrize("k", [0, 1])
def test_kernel_zero_or_one_is_a_no_op(k):
    img = _checker()
    assert motion_blur(img, k) is img
    frame = StereoFrame(3, 0.3, img, img.copy())
    assert apply_degradation(frame, DegradationConfig(blur_kernel=k)) is frame


@pytest.mark.parametrize("k,angle", [(5, 0.0), (10, 0.0), (20, 0.0), (7, 30.0), (9, 90.0)])
def test_line_kernel_sums_to_one(k, angle):
    ker = line_kernel(k, angle)
    assert ker.shape == (k, k) and ker.sum() == pytest.approx(1.0, abs=1e-6) and (ker >= 0).all()


def test_horizontal_kernel_is_one_row_of_equal_weights():
    ker = line_kernel(5, 0.0)
    np.testing.assert_allclose(ker[2], np.full(5, 0.2))
    assert np.count_nonzero(ker) == 5


def test_horizontal_blur_averages_along_rows_only():
    img = np.zeros((40, 40), np.uint8)
    img[:, 20:] = 200                          # a vertical edge
    img2 = np.zeros((40, 40), np.uint8)
    img2[20:, :] = 200                         # a horizontal edge
    out = motion_blur(img, 5)
    np.testing.assert_array_equal(out[10, 16:25], [0, 0, 40, 80, 120, 160, 200, 200, 200])
    np.testing.assert_array_equal(motion_blur(img2, 5), img2)    # blur along the edge changes nothing
    out90 = motion_blur(img2, 5, angle_deg=90.0)
    assert out90[19, 10] == 80 and out90[20, 10] == 120


def test_apply_degradation_blurs_both_images_keeps_metadata():
    left, right = _checker(), _checker()[:, ::-1].copy()
    frame = StereoFrame(7, 1.5, np.repeat(left[..., None], 3, axis=2), right, rectified=True)
    out = apply_degradation(frame, DegradationConfig(blur_kernel=10))
    assert (out.index, out.stamp, out.rectified) == (7, 1.5, True)
    assert out.left.shape == frame.left.shape and out.left.dtype == np.uint8
    np.testing.assert_array_equal(out.left[..., 0], motion_blur(left, 10))
    np.testing.assert_array_equal(out.right, motion_blur(right, 10))
    assert not np.array_equal(out.right, right)
    assert frame.left is not out.left         # the input frame is not modified


@pytest.mark.parametrize("angle", [30.0, 45.0, 120.0])
def test_oblique_kernel_lies_along_its_angle(angle):
    """The kernel's principal axis makes `angle` with the x axis, counter-clockwise as seen (y down)."""
    ker = line_kernel(15, angle).astype(np.float64)
    v, u = np.mgrid[0:15, 0:15] - 7.0
    x, y = u, -v                                   # y up
    cov = np.array([[np.sum(ker * x * x), np.sum(ker * x * y)], [np.sum(ker * x * y), np.sum(ker * y * y)]])
    w, vec = np.linalg.eigh(cov)
    d = vec[:, np.argmax(w)]
    got = np.degrees(np.arctan2(d[1], d[0])) % 180.0
    assert got == pytest.approx(angle, abs=1.0)
    assert w.min() / w.max() < 0.05                # a line, not a blob
