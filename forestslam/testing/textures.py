"""A smooth random texture and two crops of it a known shift apart: the image pair the feature
front ends' tests match."""

from __future__ import annotations

import cv2
import numpy as np

SHIFT = (7.0, 4.0)   # the second crop starts this many pixels right and down of the first


def textured_rgb(seed: int = 0, w: int = 320, h: int = 200) -> np.ndarray:
    """Smooth random texture (blobs at several scales), RGB uint8."""
    rng = np.random.default_rng(seed)
    chans = []
    for _ in range(3):
        acc = np.zeros((h, w), np.float32)
        for cell, weight in ((24, 1.0), (8, 0.7), (3, 0.4)):
            small = rng.random((h // cell + 2, w // cell + 2)).astype(np.float32)
            acc += weight * cv2.resize(small, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_CUBIC)[cell:cell + h, cell:cell + w]
        acc = (acc - acc.min()) / (acc.max() - acc.min())
        chans.append((acc * 255).astype(np.uint8))
    return np.dstack(chans)


def shifted_crops() -> tuple[np.ndarray, np.ndarray]:
    """Two 240 x 150 crops of `textured_rgb()`, the second SHIFT pixels right and down."""
    img = textured_rgb()
    dx, dy = int(SHIFT[0]), int(SHIFT[1])
    a = img[20:170, 30:270].copy()
    b = img[20 + dy:170 + dy, 30 + dx:270 + dx].copy()
    return a, b
