"""Image degradations for ablations: a linear motion blur applied to both images of a pair.

The original system's blur ablation (its table 5.4) convolved both images with a horizontal
line kernel of size K before depth and features; `apply_degradation` does the same for any
angle. K = 0 or 1 leaves the images untouched.
"""

from __future__ import annotations

import cv2
import numpy as np

from frontend.config import DegradationConfig
from frontend.types import StereoFrame


def line_kernel(kernel_size: int, angle_deg: float = 0.0) -> np.ndarray:
    """A KxK float32 kernel that averages along a line through the centre, summing to 1.

    `angle_deg` 0 is horizontal (the original ablation), 90 vertical; positive angles turn
    counter-clockwise as the image is seen. Multiples of 90 degrees are exact rows/columns; other
    angles rotate the horizontal line with bilinear interpolation (the usual construction)."""
    k = int(kernel_size)
    if k < 1:
        raise ValueError(f"kernel size must be >= 1, got {kernel_size}")
    kernel = np.zeros((k, k), np.float32)
    a = float(angle_deg) % 180.0
    if a == 0.0:
        kernel[(k - 1) // 2, :] = 1.0
    elif a == 90.0:
        kernel[:, (k - 1) // 2] = 1.0
    else:
        kernel[(k - 1) // 2, :] = 1.0
        c = (k - 1) / 2.0
        M = cv2.getRotationMatrix2D((c, c), a, 1.0)
        kernel = cv2.warpAffine(kernel, M, (k, k), flags=cv2.INTER_LINEAR)
    return kernel / kernel.sum()


def motion_blur(image: np.ndarray, kernel_size: int, angle_deg: float = 0.0) -> np.ndarray:
    """Linear motion blur of size `kernel_size` pixels along `angle_deg`; 0 or 1 returns the image.

    Works on HxW or HxWxC uint8 (or float) images and keeps the dtype; borders are reflected."""
    if kernel_size is None or int(kernel_size) <= 1:
        return image
    kernel = line_kernel(int(kernel_size), angle_deg)
    out = cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REFLECT101)
    return out.reshape(image.shape)


def apply_degradation(frame: StereoFrame, cfg: DegradationConfig | None) -> StereoFrame:
    """The frame with both images degraded as `cfg` says (the same frame object when nothing applies)."""
    if cfg is None or cfg.blur_kernel <= 1:
        return frame
    return StereoFrame(frame.index, frame.stamp,
                       motion_blur(frame.left, cfg.blur_kernel, cfg.blur_angle_deg),
                       motion_blur(frame.right, cfg.blur_kernel, cfg.blur_angle_deg),
                       rectified=frame.rectified)
