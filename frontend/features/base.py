"""The interface every feature front end implements (extract, extract_pair, match) and the
shared plumbing: image conversion, optional downscaling, keypoint rescaling, device choice.

Subclasses implement `_detect(images)` on images that are already converted and resized (one
list of equally sized arrays) and return keypoints in those images' pixels; the base class maps
them back to full-image pixels. Torch tensors stay inside the subclasses: every value that
crosses this boundary is numpy.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, ClassVar

import cv2
import numpy as np

from frontend.types import Features, Matches

log = logging.getLogger(__name__)


class FeatureFrontendError(ValueError):
    """A front-end name, preset or setting that cannot be used (user-facing)."""


@dataclass
class RawFeatures:
    """What a detector returns for one (possibly resized) image, in that image's pixels."""

    keypoints_uv: np.ndarray   # (N,2) float32
    descriptors: np.ndarray    # (N,D)
    scores: np.ndarray         # (N,) float32


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when torch sees a GPU, else 'cpu'; 'cuda' without a GPU is an error."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise FeatureFrontendError(f"features.device is {device!r} but torch sees no CUDA device "
                                   f"(use 'auto' or 'cpu')")
    if device not in ("cpu",) and not device.startswith("cuda"):
        raise FeatureFrontendError(f"features.device must be auto, cpu or cuda[:i], not {device!r}")
    return device


def to_grey(image: np.ndarray) -> np.ndarray:
    """HxW uint8 grey from HxWx3 RGB uint8 (or a grey image, returned as is)."""
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    raise FeatureFrontendError(f"expected an HxW or HxWx3 image, got shape {image.shape}")


def to_rgb(image: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 RGB from a grey or RGB image."""
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    raise FeatureFrontendError(f"expected an HxW or HxWx3 image, got shape {image.shape}")


def resize_long_side(image: np.ndarray, resize_max: int | None) -> tuple[np.ndarray, tuple[float, float]]:
    """Downscale so that the long side is at most `resize_max` (never upscale).

    Returns the image and the scale (sx, sy) = (new_w / w, new_h / h)."""
    h, w = image.shape[:2]
    if not resize_max or max(h, w) <= resize_max:
        return image, (1.0, 1.0)
    s = resize_max / max(h, w)
    nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
    out = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, (nw / w, nh / h)


def rescale_keypoints(uv: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Keypoints of a resized image back to full-image pixels (pixel centres at integers)."""
    if scale == (1.0, 1.0):
        return uv.astype(np.float32, copy=False)
    s = np.asarray(scale, np.float64)
    return ((uv.astype(np.float64) + 0.5) / s - 0.5).astype(np.float32)


class FeatureFrontend:
    """A named detector/descriptor + matcher pair.

    `conf` is the resolved settings namespace (class `default_conf`, then the preset, then the
    fields the user set explicitly in FeaturesConfig). Subclasses set `descriptor_kind` and
    `batchable` and implement `_detect` and `match`.
    """

    name: str = ""
    descriptor_kind: ClassVar[str] = "float"   # "float" | "binary"
    batchable: ClassVar[bool] = False          # can _detect take both images of a pair at once
    uses_torch: ClassVar[bool] = True
    color: ClassVar[str] = "grey"              # the image the detector wants: "grey" | "rgb"
    flow_fb_check: ClassVar[bool] = True       # the tracker's flow checked backwards (odometry.flow_fb_check: None)
    flow_window_px: ClassVar[int] = 21         # the tracker's flow window (odometry.flow_window_px: None)

    def __init__(self, name: str, conf: dict[str, Any], device: str) -> None:
        self.name = name
        self.conf = SimpleNamespace(**conf)
        self.device = device

    # -- what stages call -------------------------------------------------------------------
    def extract(self, image: np.ndarray) -> Features:
        """Keypoints, descriptors and scores of one image (HxWx3 RGB uint8 or HxW uint8)."""
        return self._extract_many([image])[0]

    def extract_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[Features, Features]:
        """Both images of a stereo pair; one batched forward where the model allows it."""
        if self.batchable and left.shape[:2] == right.shape[:2]:
            f = self._extract_many([left, right])
        else:
            f = self._extract_many([left]) + self._extract_many([right])
        return f[0], f[1]

    def match(self, f0: Features, f1: Features) -> Matches:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- what subclasses implement ----------------------------------------------------------
    def _detect(self, images: list[np.ndarray]) -> list[RawFeatures]:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- plumbing -----------------------------------------------------------------------------
    def _extract_many(self, images: list[np.ndarray]) -> list[Features]:
        convert = to_grey if self.color == "grey" else to_rgb
        prepared, scales, sizes = [], [], []
        for im in images:
            if im.dtype != np.uint8:
                raise FeatureFrontendError(f"expected a uint8 image, got {im.dtype}")
            sizes.append((int(im.shape[1]), int(im.shape[0])))
            small, s = resize_long_side(convert(im), getattr(self.conf, "resize_max", None))
            prepared.append(np.ascontiguousarray(small))
            scales.append(s)
        raws = self._detect(prepared)
        out = []
        for raw, s, size in zip(raws, scales, sizes):
            out.append(Features(rescale_keypoints(raw.keypoints_uv, s).reshape(-1, 2),
                                raw.descriptors, raw.scores.astype(np.float32, copy=False).reshape(-1),
                                size))
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, device={self.device!r}, conf={vars(self.conf)})"


def empty_matches() -> Matches:
    return Matches.empty()


def matches_from_pairs(idx0: np.ndarray, idx1: np.ndarray, conf: np.ndarray) -> Matches:
    return Matches(np.asarray(idx0, np.int64).reshape(-1), np.asarray(idx1, np.int64).reshape(-1),
                   np.clip(np.asarray(conf, np.float32).reshape(-1), 0.0, 1.0))


_MODEL_CACHE: dict[tuple, Any] = {}


def cached_model(name: str, path: str, device: str, factory) -> Any:
    """Load a network once per process: `factory()` builds it (on the CPU) the first time a
    (name, weights path, device) key is asked for; it is then moved to `device`, set to eval mode
    and kept."""
    key = (name, str(path), str(device))
    model = _MODEL_CACHE.get(key)
    if model is None:
        log.debug("loading %s from %s onto %s", name, path, device)
        model = factory().eval().to(device)
        for p in model.parameters():
            p.requires_grad_(False)
        _MODEL_CACHE[key] = model
    return model


def clear_model_cache() -> None:
    _MODEL_CACHE.clear()
