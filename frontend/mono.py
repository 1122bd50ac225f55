"""Monocular visual odometry (the original system's mono variant): essential matrix by RANSAC
and recoverPose between consecutive processed left images, unit-length steps chained.

The trajectory has no metric scale (every step has length 1), so it is evaluated after Sim(3)
alignment. Where the median image motion since the reference frame is below
`mono_min_parallax_px` the camera is taken as standing still (no step, the reference stays), as
an essential matrix needs a baseline. Every processed frame is a keyframe of the chain (with no stereo depth); a step with
too few inliers is bridged by repeating the last step, then the chain restarts from the
current frame ('lost').
"""

from __future__ import annotations

import logging
import time

import cv2
import numpy as np

from frontend.config import OdometryConfig
from frontend.geometry import inv_T, make_T
from frontend.stereo import empty_stereo
from frontend.tracker import FrameSkipper, thumbnail
from frontend.types import Features, FrameResult, Keyframe, Matches, StereoFrame

log = logging.getLogger(__name__)


def relative_pose_essential(uv0: np.ndarray, uv1: np.ndarray, K: np.ndarray, ransac_px: float, confidence: float
                            ) -> tuple[np.ndarray | None, np.ndarray]:
    """T_c1_c0 with a unit translation from matched pixels (essential matrix RANSAC + recoverPose),
    and the (N,) inlier mask (cheirality-checked). None when no pose is found."""
    n = len(uv0)
    if n < 5:
        return None, np.zeros(n, bool)
    p0 = np.ascontiguousarray(uv0, np.float64).reshape(-1, 1, 2)
    p1 = np.ascontiguousarray(uv1, np.float64).reshape(-1, 1, 2)
    try:
        E, mask = cv2.findEssentialMat(p0, p1, K, method=cv2.RANSAC, prob=confidence, threshold=ransac_px)
        if E is None or E.shape[0] < 3 or mask is None:
            return None, np.zeros(n, bool)
        E = E[:3]          # degenerate sets give several stacked solutions: take the first
        # distanceThresh: with a unit baseline, far points lie hundreds of units away; keep them
        n_good, R, t, mask_pose, _ = cv2.recoverPose(E, p0, p1, K, distanceThresh=1e4,
                                                           mask=mask.copy())
    except cv2.error as e:  # degenerate configurations (e.g. all points on a line, no motion)
        log.debug("essential matrix failed: %s", e)
        return None, np.zeros(n, bool)
    inl = (mask_pose.reshape(-1) > 0)
    if n_good <= 0:
        return None, inl
    return make_T(R, t.reshape(3) / max(np.linalg.norm(t), 1e-12)), inl


class MonoTracker(FrameSkipper):
    """Scale-free monocular odometry on the left images; same FrameResult packets as Tracker
    (every `frame_interval`-th frame is processed, the others give None)."""

    def __init__(self, features_frontend, K: np.ndarray, odo_cfg: OdometryConfig, T_w_c0: np.ndarray | None = None) -> None:
        super().__init__(odo_cfg.frame_interval)
        self.fe = features_frontend
        self.K = np.asarray(K, float)
        self.cfg = odo_cfg
        self.T_w_c0 = np.eye(4) if T_w_c0 is None else np.asarray(T_w_c0, float)
        self._prev: Keyframe | None = None
        self._step: np.ndarray | None = None      # last T_prev_cur (unit translation)
        self._n_bridged = 0
        self._next_id = 0

    def track(self, frame: StereoFrame) -> FrameResult | None:
        if not self._admit():
            return None
        timings: dict[str, float] = {}
        t_all = time.perf_counter()
        t0 = time.perf_counter()
        feats = self.fe.extract(frame.left)
        timings["extract"] = (time.perf_counter() - t0) * 1e3
        thumb = thumbnail(frame.left)
        prev = self._prev
        if prev is None:
            kf = self._keyframe(frame, feats, thumb, self.T_w_c0.copy(), None, None, None)
            res = FrameResult(frame.index, frame.stamp, kf.T_w_c.copy(), True, "init", ref_kf_id=kf.id,
                              T_kf_c=np.eye(4), keyframe=kf)
        else:
            res = self._step_from(prev, frame, feats, thumb, timings)
        timings["total"] = (time.perf_counter() - t_all) * 1e3
        res.timings_ms = timings
        return res

    def _step_from(self, prev: Keyframe, frame: StereoFrame, feats: Features, thumb: np.ndarray,
                   timings: dict[str, float]) -> FrameResult:
        t0 = time.perf_counter()
        m = self.fe.match(prev.features, feats) if len(prev.features) and len(feats) else Matches.empty()
        timings["match"] = (time.perf_counter() - t0) * 1e3
        if len(m) >= self.cfg.min_inliers:
            flow = np.linalg.norm(prev.features.keypoints_uv[m.idx0] - feats.keypoints_uv[m.idx1], axis=1)
            if np.median(flow) < self.cfg.mono_min_parallax_px:
                # standing still: no baseline, no essential matrix; the reference frame stays
                self.stats["stationary"] += 1
                return FrameResult(frame.index, frame.stamp, prev.T_w_c.copy(), True, "ok", len(m), len(m),
                                   ref_kf_id=prev.id, T_kf_c=np.eye(4))
        t0 = time.perf_counter()
        T_c1_c0, inl = relative_pose_essential(prev.features.keypoints_uv[m.idx0], feats.keypoints_uv[m.idx1], self.K,
                                               self.cfg.mono_ransac_px, self.cfg.mono_confidence)
        timings["pnp"] = (time.perf_counter() - t0) * 1e3      # the pose stage, named like the stereo one
        n_inl = int(inl.sum())
        if T_c1_c0 is not None and n_inl >= self.cfg.min_inliers:
            # after bridged frames the step spans several frame intervals: keep the speed constant
            T_prev_c = inv_T(T_c1_c0)
            self._step = T_prev_c.copy()
            T_prev_c[:3, 3] *= self._n_bridged + 1
            self._n_bridged = 0
            T_w_c = prev.T_w_c @ T_prev_c
            kf = self._keyframe(frame, feats, thumb, T_w_c, prev, m.select(inl), T_prev_c)
            return FrameResult(frame.index, frame.stamp, T_w_c.copy(), True, "ok", len(m), n_inl,
                               ref_kf_id=kf.id, T_kf_c=np.eye(4), keyframe=kf)
        self.stats["failures_few_inliers"] += 1
        log.warning("frame %d: monocular step failed (%d matches, %d inliers)", frame.index, len(m), n_inl)
        T_prev_c = self._step if self._step is not None else np.eye(4)
        T_w_c = prev.T_w_c @ T_prev_c
        if self._n_bridged < self.cfg.max_bridged_frames:
            # bridged: the pose is predicted, the reference stays the previous good frame
            self._n_bridged += 1
            self.stats["bridged"] += 1
            n_steps = self._n_bridged + 1
            T_w_c = prev.T_w_c @ _repeat(T_prev_c, n_steps)
            return FrameResult(frame.index, frame.stamp, T_w_c.copy(), False, "bridged", len(m), n_inl,
                               ref_kf_id=prev.id, T_kf_c=_repeat(T_prev_c, n_steps))
        self.stats["reinitialisations"] += 1
        T_w_c = prev.T_w_c @ _repeat(T_prev_c, self._n_bridged + 1)
        self._n_bridged = 0
        kf = self._keyframe(frame, feats, thumb, T_w_c, prev, Matches.empty(), inv_T(prev.T_w_c) @ T_w_c)
        log.warning("frame %d: monocular tracking lost; chain restarted from this frame", frame.index)
        return FrameResult(frame.index, frame.stamp, T_w_c.copy(), False, "lost", len(m), n_inl,
                           ref_kf_id=kf.id, T_kf_c=np.eye(4), keyframe=kf)

    def _keyframe(self, frame: StereoFrame, feats: Features, thumb: np.ndarray, T_w_c: np.ndarray,
                  prev: Keyframe | None, matches_prev: Matches | None, T_prev_c: np.ndarray | None) -> Keyframe:
        kf = Keyframe(self._next_id, frame.index, frame.stamp, T_w_c.copy(), feats, empty_stereo(len(feats)),
                      prev_kf_id=None if prev is None else prev.id, matches_prev=matches_prev,
                      T_prev_c=None if T_prev_c is None else T_prev_c.copy(), thumbnail=thumb)
        self._next_id += 1
        self.stats["keyframes"] += 1
        self._prev = kf
        return kf


def _repeat(T: np.ndarray, n: int) -> np.ndarray:
    out = np.eye(4)
    for _ in range(n):
        out = out @ T
    return out
