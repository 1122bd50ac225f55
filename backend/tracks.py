"""Landmark tracks (ORB-SLAM3's MapPoints): the one place that knows which keypoint of which
keyframe observes which landmark, and where each landmark is.

A landmark has a world position and observations keyed by keyframe id; each observation keeps the
keypoint index and the rectified measurement (uL, uR, v), with uR = NaN for a monocular
re-observation (a keypoint without a stereo match). The reverse map keyframe -> keypoint ->
landmark is what data association of the next keyframe looks up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Observation:
    """One keypoint of one keyframe measuring a landmark (rectified pixels; uR NaN = monocular)."""

    kf_id: int
    kp_index: int
    uL: float
    uR: float
    v: float

    @property
    def is_stereo(self) -> bool:
        return not math.isnan(self.uR)


class Tracks:
    """Landmarks and their observations, with keyframe -> keypoint -> landmark lookup."""

    def __init__(self) -> None:
        self._points_w: dict[int, np.ndarray] = {}
        self._obs: dict[int, dict[int, Observation]] = {}     # landmark -> kf id -> observation
        self._n_stereo: dict[int, int] = {}                   # landmark -> its stereo observations
        self._kf_kp: dict[int, dict[int, int]] = {}           # kf id -> keypoint index -> landmark
        self._next_id = 0
        self.n_observations = 0

    # --- creation and association -----------------------------------------------------------
    def new_landmark(self, point_w: np.ndarray, obs: Observation) -> int:
        """Create a landmark at `point_w` (3,) first seen by `obs`; returns its id."""
        lm = self._next_id
        self._next_id += 1
        self._points_w[lm] = np.asarray(point_w, dtype=float).reshape(3).copy()
        self._obs[lm] = {}
        self._n_stereo[lm] = 0
        self.add_observation(lm, obs)
        return lm

    def add_observation(self, lm: int, obs: Observation) -> bool:
        """Add a re-observation; False (nothing changed) when the keyframe already observes `lm`
        or the keypoint already observes another landmark."""
        per_lm = self._obs[lm]
        kf_map = self._kf_kp.setdefault(obs.kf_id, {})
        if obs.kf_id in per_lm or obs.kp_index in kf_map:
            return False
        per_lm[obs.kf_id] = obs
        kf_map[obs.kp_index] = lm
        self._n_stereo[lm] += obs.is_stereo
        self.n_observations += 1
        return True

    def landmark_of(self, kf_id: int, kp_index: int) -> int | None:
        """The landmark keypoint `kp_index` of keyframe `kf_id` observes, if any."""
        return self._kf_kp.get(kf_id, {}).get(kp_index)

    # --- removal ------------------------------------------------------------------------------
    def remove_observation(self, lm: int, kf_id: int) -> None:
        obs = self._obs[lm].pop(kf_id, None)
        if obs is None:
            return
        del self._kf_kp[kf_id][obs.kp_index]
        self._n_stereo[lm] -= obs.is_stereo
        self.n_observations -= 1

    def remove_landmark(self, lm: int) -> None:
        for kf_id in list(self._obs[lm]):
            self.remove_observation(lm, kf_id)
        del self._obs[lm]
        del self._n_stereo[lm]
        del self._points_w[lm]

    # --- queries ------------------------------------------------------------------------------
    def __contains__(self, lm: int) -> bool:
        return lm in self._obs

    def __len__(self) -> int:
        return len(self._obs)

    def observations(self, lm: int) -> dict[int, Observation]:
        """kf id -> observation of landmark `lm` (do not modify)."""
        return self._obs[lm]

    def n_obs(self, lm: int) -> int:
        return len(self._obs[lm])

    def has_stereo(self, lm: int) -> bool:
        return self._n_stereo[lm] > 0

    def landmarks_of_keyframe(self, kf_id: int) -> list[int]:
        """Landmarks keyframe `kf_id` observes."""
        return list(self._kf_kp.get(kf_id, {}).values())

    def anchor(self, lm: int) -> int:
        """The landmark's anchor keyframe: the earliest keyframe still observing it."""
        return min(self._obs[lm])

    def point_w(self, lm: int) -> np.ndarray:
        return self._points_w[lm]

    def set_point_w(self, lm: int, point_w: np.ndarray) -> None:
        self._points_w[lm] = np.asarray(point_w, dtype=float).reshape(3)

    def ids(self) -> list[int]:
        return list(self._obs)

    def as_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (M,) int64, points_w (M,3)) of all landmarks."""
        ids = np.fromiter(self._obs.keys(), dtype=np.int64, count=len(self._obs))
        if len(ids) == 0:
            return ids, np.zeros((0, 3))
        return ids, np.stack([self._points_w[int(i)] for i in ids])
