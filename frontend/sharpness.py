"""How blurred an image is, and along which direction, from the image alone.

Motion blur of length K along a direction removes image gradient energy along that direction and
leaves the other one: the mean gradient structure tensor of the image, M = mean(g g^T), turns
anisotropic. With lambda_min <= lambda_max its eigenvalues, a = sqrt(lambda_min / lambda_max)
and the blur length is estimated as K = BLUR_SCALE_PX * (1 / a^2 - 1), the eigenvector of
lambda_min being the blur direction. BLUR_SCALE_PX is fitted on synthetic forests (three seeds,
line blur K = 0, 4, 10, 20, docs/experiments.md "Bundle adjustment under motion blur"); a sharp
forest image reads 0 to 4 px, nearly vertical (trunks give more horizontal than vertical gradient).
The reading depends on the texture's spectrum (an isotropic random texture reads K = 20 as 32):
it ranks frames by blur, it does not measure a kernel. The estimate stands for one frame pair:
blur comes from the exposure, which both cameras share.
"""

from __future__ import annotations

import cv2
import numpy as np

from frontend.types import BlurEstimate

BLUR_SCALE_PX = 4.0        # K = BLUR_SCALE_PX * (1/a^2 - 1): line blur K = 10 reads 4-12 px, K = 20 reads 9-32 px


def estimate_blur(grey: np.ndarray) -> BlurEstimate:
    """Blur of a grey (H, W) image; a flat image (no gradients) reads no blur."""
    g = np.asarray(grey, np.float32)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    M = np.array([[np.mean(gx * gx), np.mean(gx * gy)], [np.mean(gx * gy), np.mean(gy * gy)]], np.float64)
    lam, vec = np.linalg.eigh(M)          # ascending: lam[0] is along the blur
    if not lam[1] > 1e-9:
        return BlurEstimate()
    a = float(np.sqrt(max(lam[0], 0.0) / lam[1]))
    length = BLUR_SCALE_PX * (1.0 / max(a, 1e-3) ** 2 - 1.0)
    angle = float(np.degrees(np.arctan2(vec[1, 0], vec[0, 0])))
    angle = (angle + 90.0) % 180.0 - 90.0       # an orientation: [-90, 90)
    return BlurEstimate(float(length), angle, a)
