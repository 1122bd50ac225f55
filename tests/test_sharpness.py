"""Motion blur read from an image: its length and direction (frontend.sharpness)."""

import cv2
import numpy as np
import pytest

from frontend.degrade import motion_blur
from frontend.sharpness import estimate_blur


def _texture(seed=0, size=(300, 480)):
    """Isotropic random texture with forest-like scales (fine and coarse), 8-bit range."""
    rng = np.random.default_rng(seed)
    img = sum(cv2.GaussianBlur(rng.normal(0, 1, size).astype(np.float32), (0, 0), s) * s for s in (1.0, 3.0))
    img = 128 + 40 * img / img.std()
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_sharp_texture_reads_almost_no_blur(seed):
    assert estimate_blur(_texture(seed)).length_px < 1.0


@pytest.mark.parametrize("k", [10, 20])
def test_a_horizontal_line_blur_reads_its_direction_and_length(k):
    b = estimate_blur(motion_blur(_texture(), k, 0.0))
    assert abs(b.angle_deg) < 3.0
    assert 0.5 * k < b.length_px < 1.8 * k          # the reading depends on the texture's spectrum
    assert b.horizontal_px == pytest.approx(b.length_px, rel=0.01)
    assert estimate_blur(motion_blur(_texture(), 20, 0.0)).length_px > estimate_blur(motion_blur(_texture(), 10, 0.0)).length_px


def test_a_vertical_blur_does_not_smear_the_rows():
    b = estimate_blur(motion_blur(_texture(), 10, 90.0))
    assert abs(abs(b.angle_deg) - 90.0) < 3.0 and b.length_px > 5.0
    assert b.horizontal_px < 0.1 * b.length_px


def test_a_flat_image_reads_no_blur():
    b = estimate_blur(np.full((40, 60), 90, np.uint8))
    assert b.length_px == 0.0 and b.anisotropy == 1.0
