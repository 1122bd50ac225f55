"""`orb+bf`: OpenCV ORB keypoints with brute-force Hamming matching and cross-check, as in the
original system's ablation. No weights, no torch.

Confidence of a match is 1 - d/128 clipped to [0, 1] for Hamming distance d between the 256-bit
descriptors (identical descriptors 1, unrelated ones, about 128 bits apart, 0).
"""

from __future__ import annotations

import cv2
import numpy as np

from frontend.features.base import FeatureFrontend, RawFeatures, matches_from_pairs
from frontend.types import Features, Matches


class OrbBruteForce(FeatureFrontend):
    descriptor_kind = "binary"
    batchable = False
    uses_torch = False
    color = "grey"
    flow_fb_check = False      # without: SLAM ATE -15..+2.5 % over ten sequences, its tracker a fifth faster
    flow_window_px = 24        # whole 8-pixel SIMD rows in OpenCV's LK: 0.8x 21's flow time, ATE -14..+5 % over 11 runs
    default_conf = {
        "max_keypoints": 1024,
        "scale_factor": 1.2,
        "n_levels": 8,
        "edge_threshold": 31,
        "fast_threshold": 20,
        # fewer keypoints than min_keypoints at fast_threshold (480x300: 2-43 at K = 20 blur, 608-977
        # sharp): detect again at min_fast_threshold, as ORB-SLAM3 falls back from FAST 20 to 7
        "min_keypoints": 256,
        "min_fast_threshold": 7,
        "match_threshold": 0.0,     # minimum confidence kept (0: every cross-checked match)
    }

    def __init__(self, name, conf, device) -> None:
        super().__init__(name, conf, device)
        c = self.conf
        self._orb, self._orb_low = (
            cv2.ORB_create(nfeatures=int(c.max_keypoints), scaleFactor=float(c.scale_factor), nlevels=int(c.n_levels),
                           edgeThreshold=int(c.edge_threshold), patchSize=int(c.edge_threshold), fastThreshold=int(th))
            for th in (c.fast_threshold, c.min_fast_threshold))
        self._n_min = min(int(c.min_keypoints or 0), int(c.max_keypoints))
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

    def _detect(self, images: list[np.ndarray]) -> list[RawFeatures]:
        out = []
        for im in images:
            kps, desc = self._orb.detectAndCompute(im, None)
            if len(kps) < self._n_min:
                kps, desc = self._orb_low.detectAndCompute(im, None)
            if desc is None or not kps:
                out.append(RawFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8),
                                       np.zeros(0, np.float32)))
                continue
            uv = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
            scores = np.array([k.response for k in kps], np.float32)
            out.append(RawFeatures(uv, desc.astype(np.uint8, copy=False), scores))
        return out

    def match(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return Matches.empty()
        ms = self._bf.match(f0.descriptors, f1.descriptors)
        if not ms:
            return Matches.empty()
        idx0 = np.array([m.queryIdx for m in ms], np.int64)
        idx1 = np.array([m.trainIdx for m in ms], np.int64)
        dist = np.array([m.distance for m in ms], np.float32)
        conf = np.clip(1.0 - dist / 128.0, 0.0, 1.0)
        keep = conf >= float(self.conf.match_threshold)
        order = np.argsort(idx0[keep], kind="stable")
        return matches_from_pairs(idx0[keep][order], idx1[keep][order], conf[keep][order])
