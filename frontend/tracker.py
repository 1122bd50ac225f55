"""Stereo visual odometry (Tracking, in ORB-SLAM's words): each rectified pair becomes a pose,
and some pairs become keyframes.

Per frame: left features (and right ones for keypoint stereo) are extracted once, stereo depth
gives 3D points at the left keypoints, the current left features are matched to the reference
frame's, the matched current keypoints are refined by Lucas-Kanade tracking of the reference's
patches (`refine_tracks`), and PnP-RANSAC on the reference's 3D points gives the relative pose.
When a frame becomes a keyframe, the keypoints it hands on for a track are measured once more,
against the patch of the track's first keyframe warped by the local surface plane
(`anchor_refine`, frontend/anchored.py), so a landmark's observations do not drift.

Between keyframes (`between_keyframes: flow`, the default) a frame is not given learned
features: the keyframe's keypoints with depth are followed from frame to frame by pyramidal
Lucas-Kanade flow (forward-backward checked), refined against the keyframe's patches as above,
and PnP on the keyframe's 3D points gives the pose. Only a frame that is to become a keyframe,
or one whose flow fails, is measured in full (features, stereo, matching to the keyframe), so
every keyframe and every association the back end sees comes from the learned matcher.

Two modes:
- "keyframe" (default): every frame is tracked against the last keyframe; a new keyframe is made
  (from the current frame) when the tracked share of the keyframe's points falls, the inliers
  get few, the image parallax, translation or rotation since the keyframe grows, or too much
  time has passed.
- "frame_interval" (the original system): every processed frame is tracked against the
  previous processed one and is a keyframe of the chain.
In both modes only every `frame_interval`-th frame is processed (1: all); the others are skipped
(`track` returns None, no features are extracted).

A frame with too few inliers or an implausible jump against the keyframe is never chained
blindly: it is re-tried against the previous frame (when that is newer than the keyframe and
was tracked; success is counted as 'recovered' and renews the keyframe); failing that it is
counted as a failure (few inliers / jump) and bridged by the constant-velocity motion model
for at most `max_bridged_frames` frames, after which the keyframe is renewed from the current
frame at the motion-model pose ('lost', counted as a reinitialisation).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from frontend.anchored import disparity_planes, photometric_normalised, plane_affines, track_patches, track_warped
from frontend.config import OdometryConfig, StereoConfig
from frontend.features.base import FeatureFrontend
from frontend.geometry import back_project, fundamental_from_pose, inv_T, make_T, rotation_angle_deg
from frontend.pnp import reprojection_errors, solve_pnp
from frontend.sharpness import estimate_blur
from frontend.stereo import StereoMatcher, grey_image as _grey
from frontend.types import Features, FrameResult, Keyframe, Matches, StereoCamera, StereoFrame, StereoPoints

log = logging.getLogger(__name__)

# tracker.stats: frames processed / skipped by the stride, keyframes made, frames that could not
# initialise (too few stereo points), failures by kind (not recovered), recoveries against the
# previous frame, frames bridged by the motion model, frames declared lost (the keyframe is renewed
# from them when they have enough stereo points), and (mono) frames taken as standing still
STAT_KEYS = ("frames", "skipped", "keyframes", "not_initialised", "failures_few_inliers", "failures_jump",
             "recovered", "bridged", "reinitialisations", "stationary", "anchor_measured", "anchor_failed")


def thumbnail(image: np.ndarray, factor: int = 4) -> np.ndarray:
    """Grey uint8 image downscaled by `factor` (area averaging)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape[:2]
    return cv2.resize(grey, (max(1, w // factor), max(1, h // factor)), interpolation=cv2.INTER_AREA)


def scale_motion(T: np.ndarray, factor: float) -> np.ndarray:
    """The relative motion T repeated `factor` times (rotation vector and translation scaled)."""
    from scipy.spatial.transform import Rotation      # here: a bridged frame is rare, scipy's import is not cheap

    rv = Rotation.from_matrix(T[:3, :3]).as_rotvec() * factor
    return make_T(Rotation.from_rotvec(rv).as_matrix(), T[:3, 3] * factor)


class FrameSkipper:
    """Shared by the stereo and monocular trackers: `stats` and the `frame_interval` stride (only
    every k-th frame given to `track` is processed; the others are counted as skipped)."""

    def __init__(self, frame_interval: int) -> None:
        self.frame_interval = int(frame_interval)
        self.stats: dict[str, int] = {k: 0 for k in STAT_KEYS}
        self._calls = 0

    def _admit(self) -> bool:
        """True when this call's frame is processed (and counted in stats['frames'])."""
        call = self._calls
        self._calls += 1
        if call % self.frame_interval != 0:
            self.stats["skipped"] += 1
            return False
        self.stats["frames"] += 1
        return True


@dataclass
class _Frame:
    """What the tracker keeps of a processed frame: the thumbnail, and the grey rectified images
    while it is the current or the previous frame (for the track refinement)."""

    index: int
    stamp: float
    features: Features
    stereo: StereoPoints
    thumbnail: np.ndarray | None          # (None for a frame tracked by flow: it never becomes a keyframe)
    T_w_c: np.ndarray = field(default_factory=lambda: np.eye(4))
    ok: bool = True
    grey: np.ndarray | None = None          # rectified left, uint8
    grey_right: np.ndarray | None = None    # rectified right, uint8
    frame: StereoFrame | None = None        # the rectified pair itself (handed on when it becomes a keyframe)


def _sampson_px(T_c_ref: np.ndarray, uv_ref: np.ndarray, uv_cur: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) Sampson distance in pixels of pixel pairs to the epipolar geometry of T_c_ref."""
    F = fundamental_from_pose(K, K, T_c_ref)     # its scale cancels in the ratio below
    x0 = np.column_stack([uv_ref, np.ones(len(uv_ref))])
    x1 = np.column_stack([uv_cur, np.ones(len(uv_cur))])
    Fx0 = x0 @ F.T
    Ftx1 = x1 @ F
    num = np.sum(x1 * Fx0, axis=1)
    den = Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.abs(num) / np.sqrt(den)
    d[~np.isfinite(d)] = np.inf
    return d


def refine_tracks(ref_grey: np.ndarray, cur_grey: np.ndarray, uv_ref: np.ndarray, uv_cur: np.ndarray,
                  window_px: int = 11, max_px: float = 2.0) -> np.ndarray:
    """(N,2) current positions of matched keypoints refined by Lucas-Kanade tracking of each
    reference keypoint's patch, started at the matcher's position, with the patch's gain and bias
    estimated along (frontend.anchored.track_patches: exposure changes do not move a track).

    A detector puts a keypoint where its response peaks, and that peak moves on the surface as the
    viewpoint changes; the tracked patch centre stays on the surface point the reference's depth
    was measured at. A track that fails or moves more than `max_px` keeps the detected position."""
    uv_cur = np.asarray(uv_cur, np.float64)
    if len(uv_cur) == 0:
        return uv_cur.reshape(0, 2).copy()
    q, _ = track_patches(ref_grey, cur_grey, uv_ref, uv_cur, int(window_px), max_px)
    return q


@dataclass
class _Anchors:
    """Per keypoint of the current keyframe: the keyframe its track began in (-1: none, the keypoint
    has no depth there), its position and its disparity plane (a, b, c) in that keyframe."""

    kf_id: np.ndarray     # (N,) int64
    uv: np.ndarray        # (N,2)
    plane: np.ndarray     # (N,3)


@dataclass
class _Flow:
    """The current keyframe's keypoints followed by optical flow: their indices in the keyframe's
    features, their positions in the previous frame, and that frame's grey image normalised for
    the flow (`photometric_normalised`, once per frame)."""

    idx: np.ndarray            # (M,) int64 keyframe keypoint indices (with depth)
    uv: np.ndarray             # (M,2) float32 positions in `normalised`
    normalised: np.ndarray     # previous frame's rectified left image, photometric_normalised (uint8)
    best_inliers: int = 0      # most PnP inliers a flow frame had against this keyframe


def flow_track(prev_grey: np.ndarray, cur_grey: np.ndarray, uv_prev: np.ndarray, window_px: int, levels: int,
               fb_max_px: float | None, normalised: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(M,2) positions in `cur_grey` of points `uv_prev` of `prev_grey` by pyramidal Lucas-Kanade,
    and (M,) bool: tracked both ways and back within `fb_max_px` of where it started (None: no
    backward pass, only the forward status and the border). OpenCV's Lucas-Kanade compares raw
    intensities (an exposure jump of 1.5x loses half the tracks), so both images are first
    normalised to the same mean and contrast (`photometric_normalised`; `normalised`: the
    caller has done so)."""
    if len(uv_prev) == 0:
        return np.zeros((0, 2), np.float64), np.zeros(0, bool)
    if not normalised:
        prev_grey, cur_grey = photometric_normalised(prev_grey), photometric_normalised(cur_grey)
    p0 = np.asarray(uv_prev, np.float32).reshape(-1, 1, 2)
    w = int(window_px)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-2)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev_grey, cur_grey, p0, None, winSize=(w, w), maxLevel=levels,
                                          criteria=crit)
    q = p1.reshape(-1, 2).astype(np.float64)
    h, wd = cur_grey.shape[:2]
    ok = st1.reshape(-1).astype(bool) & np.all(np.isfinite(q), axis=1)
    ok &= (q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] <= wd - 1) & (q[:, 1] <= h - 1)
    if fb_max_px is not None:
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(cur_grey, prev_grey, p1, None, winSize=(w, w), maxLevel=levels,
                                               criteria=crit)
        fb = np.linalg.norm(p0b.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        ok &= st2.reshape(-1).astype(bool) & (fb <= fb_max_px)
    return q, ok


@dataclass
class _Attempt:
    ok: bool
    reason: str                   # "" | "few_inliers" | "jump"
    T_ref_c: np.ndarray
    n_matches: int
    n_inliers: int
    inlier_matches: Matches       # idx0 in the reference's features, idx1 in the current's
    candidate_matches: Matches    # all matches whose reference keypoint has depth
    parallax_px: float = 0.0      # median image displacement of the inliers
    all_matches: Matches = field(default_factory=Matches.empty)   # everything the matcher returned
    uv_cur: np.ndarray | None = None  # (N,2) current keypoints, the matched ones refined (refine_tracks)


class Tracker(FrameSkipper):
    """Stereo odometry over rectified StereoFrames (see the module docstring).

    `stats` counts frames, keyframes and every failure kind; `track` returns a FrameResult for
    every processed frame and None for frames skipped by the `frame_interval` stride."""

    def __init__(self, features_frontend, camera: StereoCamera, stereo_cfg: StereoConfig, odo_cfg: OdometryConfig,
                 T_w_c0: np.ndarray | None = None) -> None:
        super().__init__(odo_cfg.frame_interval)
        self.fe = features_frontend
        self.camera = camera
        self.K = camera.K
        self.stereo_cfg = stereo_cfg
        self.cfg = odo_cfg
        # None: the front end's choice (a front end without one gets FeatureFrontend's)
        fb, w = odo_cfg.flow_fb_check, odo_cfg.flow_window_px
        self.flow_fb_check = bool(getattr(features_frontend, "flow_fb_check", FeatureFrontend.flow_fb_check)
                                  if fb is None else fb)
        self.flow_window_px = int(getattr(features_frontend, "flow_window_px", FeatureFrontend.flow_window_px)
                                  if w is None else w)
        self.stereo = StereoMatcher(stereo_cfg, camera)
        self.T_w_c0 = np.eye(4) if T_w_c0 is None else np.asarray(T_w_c0, float)
        self._kf: Keyframe | None = None
        self._kf_grey: np.ndarray | None = None   # the keyframe's rectified left image (grey)
        self._kf_best_inliers = 0
        self._last: _Frame | None = None
        self._velocity: tuple[np.ndarray, float] | None = None    # (T_prev_cur, dt) of the last tracked step
        self._n_bridged = 0
        self._next_kf_id = 0
        self._anchors: _Anchors | None = None       # of the current keyframe's keypoints
        self._anchor_images: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # kf id -> (grey float32, T_w_c)
        self._flow: _Flow | None = None             # the keyframe's keypoints followed between keyframes

    # --- public ---------------------------------------------------------------------------
    @property
    def keyframe(self) -> Keyframe | None:
        """The current reference keyframe."""
        return self._kf

    def track(self, frame: StereoFrame) -> FrameResult | None:
        if not frame.rectified:
            raise ValueError(f"frame {frame.index}: the tracker needs rectified frames (calibration.rectify)")
        if not self._admit():
            return None
        timings: dict[str, float] = {}
        t_all = time.perf_counter()
        res = None
        use_flow = self._flow is not None and self.cfg.between_keyframes == "flow" and self.cfg.mode == "keyframe"
        if use_flow:
            res = self._track_by_flow(frame, timings)
        if res is None:
            cur, disparity = self._measure(frame, timings)
            if self._kf is None:
                res = self._initialise(cur, disparity)
            else:
                res = self._track_frame(cur, disparity, timings, force_keyframe=use_flow)
        timings["total"] = (time.perf_counter() - t_all) * 1e3
        res.timings_ms = timings
        return res

    # --- per-frame measurements -----------------------------------------------------------
    def _measure(self, frame: StereoFrame, timings: dict[str, float]) -> tuple[_Frame, np.ndarray | None]:
        t0 = time.perf_counter()
        keypoint_stereo = self.stereo_cfg.method == "keypoints"
        if keypoint_stereo:
            fl, fr = self.fe.extract_pair(frame.left, frame.right)
        else:
            fl, fr = self.fe.extract(frame.left), None
        timings["extract"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        gl, gr = _grey(frame.left), _grey(frame.right)     # once: SGBM, LK and the thumbnail take grey
        disparity = None
        if keypoint_stereo:
            lr = self.fe.match(fl, fr) if len(fl) and len(fr) else Matches.empty()
            stereo = self.stereo.points_from_matches(fl, fr, lr)
        else:
            disparity = self.stereo.compute_disparity(gl, gr)
            stereo = self.stereo.points_from_disparity(fl, disparity, gl, gr)
        timings["depth"] = (time.perf_counter() - t0) * 1e3
        return _Frame(frame.index, frame.stamp, fl, stereo, thumbnail(gl), grey=gl, grey_right=gr, frame=frame), disparity

    # --- states -----------------------------------------------------------------------------
    def _initialise(self, cur: _Frame, disparity: np.ndarray | None) -> FrameResult:
        n_valid = int(cur.stereo.valid.sum())
        cur.T_w_c = self.T_w_c0.copy()
        if n_valid < self.cfg.min_inliers:
            self.stats["not_initialised"] += 1
            log.warning("frame %d: only %d stereo points, waiting for a better frame to initialise", cur.index, n_valid)
            self._last = None
            return FrameResult(cur.index, cur.stamp, cur.T_w_c.copy(), False, "lost", disparity=disparity)
        kf = self._make_keyframe(cur, None, None, None, disparity)
        self._last = cur
        log.info("frame %d: initialised with %d stereo points (keyframe %d)", cur.index, n_valid, kf.id)
        return FrameResult(cur.index, cur.stamp, cur.T_w_c.copy(), True, "init", ref_kf_id=kf.id, T_kf_c=np.eye(4),
                           keyframe=kf, disparity=disparity)

    def _track_by_flow(self, frame: StereoFrame, timings: dict[str, float]) -> FrameResult | None:
        """Track the frame by optical flow of the keyframe's keypoints (see the module docstring).
        None when the frame is to become a keyframe or the flow failed: it is then measured in full."""
        t0 = time.perf_counter()
        kf, fl, c = self._kf, self._flow, self.cfg
        grey = _grey(frame.left)
        normalised = photometric_normalised(grey)      # this frame's, and the next flow frame's previous one
        uv, ok = flow_track(fl.normalised, normalised, fl.uv, self.flow_window_px, c.flow_levels,
                            c.flow_fb_max_px if self.flow_fb_check else None, normalised=True)
        idx, uv = fl.idx[ok], uv[ok]
        if c.refine_tracks and len(idx) and self._kf_grey is not None:
            uv = refine_tracks(self._kf_grey, grey, kf.features.keypoints_uv[idx], uv, c.track_refine_window_px,
                               c.track_refine_max_px)
        pnp = solve_pnp(kf.stereo.points_c[idx], uv, self.K, c)
        timings["flow"] = (time.perf_counter() - t0) * 1e3
        if not pnp.ok or pnp.n_inliers < c.min_inliers:
            log.debug("frame %d: flow tracking failed (%d of %d tracks inliers)", frame.index, pnp.n_inliers,
                      len(idx))
            return None
        T_kf_c = inv_T(pnp.T_cur_ref)
        T_w_c = kf.T_w_c @ T_kf_c
        if self._implausible_jump(frame.index, frame.stamp, T_w_c):
            return None
        inl = np.asarray(pnp.inliers, bool)
        n_inl = int(inl.sum())
        fl.best_inliers = max(fl.best_inliers, n_inl)
        parallax = float(np.median(np.linalg.norm(kf.features.keypoints_uv[idx[inl]] - uv[inl], axis=1)))
        none = np.zeros(0, np.int64)
        no_stereo = StereoPoints(np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, bool))
        cur = _Frame(frame.index, frame.stamp, kf.features.subset(none), no_stereo, None, T_w_c, True, grey)
        if self._wants_keyframe(cur, T_kf_c, n_inl, parallax, fl.best_inliers):
            return None
        self._update_velocity(T_w_c, frame.stamp)
        self._n_bridged = 0
        self._last = cur
        self._flow = _Flow(idx[inl], uv[inl].astype(np.float32), normalised, fl.best_inliers)
        return FrameResult(frame.index, frame.stamp, T_w_c.copy(), True, "ok", len(idx), n_inl, ref_kf_id=kf.id,
                           T_kf_c=T_kf_c.copy(), uv_tracked=uv[inl].astype(np.float32))

    def _track_frame(self, cur: _Frame, disparity: np.ndarray | None, timings: dict[str, float],
                     force_keyframe: bool = False) -> FrameResult:
        kf = self._kf
        att = self._attempt(kf.features, kf.stereo, kf.T_w_c, self._kf_grey, cur, timings)
        if att.ok:
            T_w_c = kf.T_w_c @ att.T_ref_c
            kf_matches, T_kf_c = att.inlier_matches, att.T_ref_c
        else:
            log.warning("frame %d: tracking against keyframe %d failed (%s: %d matches, %d inliers)",
                        cur.index, kf.id, att.reason, att.n_matches, att.n_inliers)
            rec = self._recover(cur, att, timings)
            if rec is None:
                self.stats["failures_" + att.reason] += 1
                return self._bridge_or_reinitialise(cur, disparity, att)
            T_w_c, T_kf_c, kf_matches = rec
        cur.T_w_c = T_w_c
        cur.ok = True
        self._update_velocity(T_w_c, cur.stamp)
        self._n_bridged = 0
        self._kf_best_inliers = max(self._kf_best_inliers, len(kf_matches))
        new_kf = (force_keyframe or not att.ok
                  or self._wants_keyframe(cur, T_kf_c, len(kf_matches), att.parallax_px, self._kf_best_inliers))
        self._last = cur
        uv_tracked = None if att.uv_cur is None else att.uv_cur[kf_matches.idx1].astype(np.float32)
        if new_kf:
            assoc = self._association_matches(kf, cur, att, T_kf_c) if att.ok else kf_matches
            assoc = self._refine_against_anchors(cur, att, assoc, T_kf_c, timings)
            self._adopt_refined(cur, att, assoc, disparity)
            k = self._make_keyframe(cur, kf, assoc, T_kf_c, disparity)
            return FrameResult(cur.index, cur.stamp, T_w_c.copy(), True, "ok", att.n_matches, len(kf_matches),
                               ref_kf_id=k.id, T_kf_c=np.eye(4), keyframe=k, disparity=disparity,
                               uv_tracked=uv_tracked)
        return FrameResult(cur.index, cur.stamp, T_w_c.copy(), True, "ok", att.n_matches, len(kf_matches),
                           ref_kf_id=kf.id, T_kf_c=T_kf_c.copy(), disparity=disparity, uv_tracked=uv_tracked)

    def _recover(self, cur: _Frame, att: _Attempt, timings: dict[str, float]
                 ) -> tuple[np.ndarray, np.ndarray, Matches] | None:
        """Track against the previous frame when it is newer than the keyframe and was tracked.

        On success the current frame will become a keyframe; its matches to the old keyframe are
        those of the failed attempt that agree with the recovered pose."""
        last, kf = self._last, self._kf
        if last is None or not last.ok or last.index == kf.frame_index or not len(last.features):
            return None     # (a frame tracked by flow has no features of its own)
        a2 = self._attempt(last.features, last.stereo, last.T_w_c, last.grey, cur, timings)
        if not a2.ok:
            log.warning("frame %d: tracking against the previous frame %d failed too (%s, %d inliers)",
                        cur.index, last.index, a2.reason, a2.n_inliers)
            return None
        T_w_c = last.T_w_c @ a2.T_ref_c
        T_kf_c = inv_T(kf.T_w_c) @ T_w_c
        m = att.candidate_matches
        keep = Matches.empty()
        if len(m):
            pts = kf.stereo.points_c[m.idx0]
            err = reprojection_errors(inv_T(T_kf_c), np.nan_to_num(pts, nan=0.0), att.uv_cur[m.idx1], self.K)
            good = kf.stereo.valid[m.idx0] & (err <= self.cfg.pnp_reprojection_px)
            keep = m.select(good)
        self.stats["recovered"] += 1
        log.info("frame %d: recovered against the previous frame %d (%d inliers); renewing the keyframe",
                 cur.index, last.index, a2.n_inliers)
        return T_w_c, T_kf_c, keep

    def _bridge_or_reinitialise(self, cur: _Frame, disparity: np.ndarray | None, att: _Attempt) -> FrameResult:
        kf = self._kf
        T_w_c = self._predict(cur.stamp)
        cur.T_w_c = T_w_c
        cur.ok = False
        if self._n_bridged < self.cfg.max_bridged_frames:
            self._n_bridged += 1
            self.stats["bridged"] += 1
            log.warning("frame %d: bridged by the motion model (%d/%d)", cur.index, self._n_bridged,
                        self.cfg.max_bridged_frames)
            self._last = cur
            return FrameResult(cur.index, cur.stamp, T_w_c.copy(), False, "bridged", att.n_matches, att.n_inliers,
                               ref_kf_id=kf.id, T_kf_c=inv_T(kf.T_w_c) @ T_w_c, disparity=disparity)
        # lost: renew the keyframe from this frame at the motion-model pose
        self.stats["reinitialisations"] += 1
        self._last = cur
        if int(cur.stereo.valid.sum()) < self.cfg.min_inliers:
            log.warning("frame %d: lost, and too few stereo points (%d) to renew the keyframe", cur.index,
                        int(cur.stereo.valid.sum()))
            return FrameResult(cur.index, cur.stamp, T_w_c.copy(), False, "lost", att.n_matches, att.n_inliers,
                               ref_kf_id=kf.id, T_kf_c=inv_T(kf.T_w_c) @ T_w_c, disparity=disparity)
        self._n_bridged = 0
        k = self._make_keyframe(cur, kf, Matches.empty(), inv_T(kf.T_w_c) @ T_w_c, disparity)
        log.warning("frame %d: lost after %d bridged frames; keyframe renewed (keyframe %d at the motion-model pose)",
                    cur.index, self.cfg.max_bridged_frames, k.id)
        return FrameResult(cur.index, cur.stamp, T_w_c.copy(), False, "lost", att.n_matches, att.n_inliers,
                           ref_kf_id=k.id, T_kf_c=np.eye(4), keyframe=k, disparity=disparity)

    # --- pieces -----------------------------------------------------------------------------
    def _attempt(self, ref_features: Features, ref_stereo: StereoPoints, T_w_ref: np.ndarray,
                 ref_grey: np.ndarray | None, cur: _Frame, timings: dict[str, float]) -> _Attempt:
        """Match the reference's features to the current ones, refine the matched current
        keypoints (refine_tracks) and solve PnP on the reference's 3D points."""
        t0 = time.perf_counter()
        if len(ref_features) and len(cur.features):
            m = self.fe.match(ref_features, cur.features)
        else:
            m = Matches.empty()
        timings["match"] = timings.get("match", 0.0) + (time.perf_counter() - t0) * 1e3
        uv_cur = np.asarray(cur.features.keypoints_uv, np.float64).copy()
        if self.cfg.refine_tracks and len(m) and ref_grey is not None and cur.grey is not None:
            t0 = time.perf_counter()
            uv_cur[m.idx1] = refine_tracks(ref_grey, cur.grey, ref_features.keypoints_uv[m.idx0], uv_cur[m.idx1],
                                           self.cfg.track_refine_window_px, self.cfg.track_refine_max_px)
            timings["refine"] = timings.get("refine", 0.0) + (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        m3 = m.select(ref_stereo.valid[m.idx0]) if len(m) else m
        pnp = solve_pnp(ref_stereo.points_c[m3.idx0], uv_cur[m3.idx1], self.K, self.cfg)
        timings["pnp"] = timings.get("pnp", 0.0) + (time.perf_counter() - t0) * 1e3
        inl = m3.select(pnp.inliers) if len(m3) else m3
        T_ref_c = inv_T(pnp.T_cur_ref)
        att = _Attempt(False, "few_inliers", T_ref_c, len(m), pnp.n_inliers, inl, m3, all_matches=m, uv_cur=uv_cur)
        if len(inl):
            d = ref_features.keypoints_uv[inl.idx0] - uv_cur[inl.idx1]
            att.parallax_px = float(np.median(np.linalg.norm(d, axis=1)))
        if not pnp.ok or pnp.n_inliers < self.cfg.min_inliers:
            return att
        if self._implausible_jump(cur.index, cur.stamp, T_w_ref @ T_ref_c):
            att.reason = "jump"
            return att
        att.ok = True
        att.reason = ""
        return att

    def _implausible_jump(self, index: int, stamp: float, T_w_c: np.ndarray) -> bool:
        """Faster than `max_speed_mps` / `max_angular_speed_dps` since the previous processed frame
        (tracked or bridged)?"""
        if self._last is None:
            return False
        dt = stamp - self._last.stamp
        T_last_c = inv_T(self._last.T_w_c) @ T_w_c
        dist = float(np.linalg.norm(T_last_c[:3, 3]))
        ang = rotation_angle_deg(T_last_c[:3, :3])
        if dt > 0 and (dist / dt > self.cfg.max_speed_mps or ang / dt > self.cfg.max_angular_speed_dps):
            log.debug("frame %d: jump of %.2f m / %.1f deg in %.3f s", index, dist, ang, dt)
            return True
        return False

    def _pose_errors(self, kf: Keyframe, T_kf_c: np.ndarray, idx0: np.ndarray, uv1: np.ndarray) -> np.ndarray:
        """(N,) disagreement in pixels of current positions uv1 of keyframe keypoints idx0 with the
        pose T_kf_c: reprojection error of the keyframe's stereo point, or where the keypoint has
        no depth the Sampson distance to the epipolar geometry."""
        idx0 = np.asarray(idx0, np.int64)
        T_c_kf = inv_T(T_kf_c)
        valid = np.asarray(kf.stereo.valid, bool)[idx0]
        err = np.full(len(idx0), np.inf)
        if valid.any():
            err[valid] = reprojection_errors(T_c_kf, kf.stereo.points_c[idx0[valid]], uv1[valid], self.K)
        mono = ~valid
        if mono.any():
            err[mono] = _sampson_px(T_c_kf, kf.features.keypoints_uv[idx0[mono]].astype(float), uv1[mono], self.K)
        return err

    def _association_matches(self, kf: Keyframe, cur: _Frame, att: _Attempt, T_kf_c: np.ndarray) -> Matches:
        """The matches a new keyframe hands to the back end for data association: the PnP inliers
        plus every other match that agrees with the tracked pose within `kf_assoc_gate_px`
        (reprojection of the keyframe's stereo point, or, where the keyframe's keypoint has no
        depth, the Sampson distance: the first-order estimate of the smallest correction of both
        points onto the epipolar geometry). PnP's 1 px inliers alone would give bundle
        adjustment only what PnP already fitted; the wider gate lets it weigh more observations
        (its own chi-square test removes the bad ones)."""
        gate = self.cfg.kf_assoc_gate_px
        m = att.all_matches
        if gate <= 0 or not len(m):
            return att.inlier_matches
        keep = self._pose_errors(kf, T_kf_c, m.idx0, att.uv_cur[m.idx1]) <= gate
        inl = set(zip(att.inlier_matches.idx0.tolist(), att.inlier_matches.idx1.tolist()))
        if inl:                                      # the PnP inliers always stay
            keep |= np.array([(a, b) in inl for a, b in zip(m.idx0.tolist(), m.idx1.tolist())])
        return m.select(keep)

    def _refine_against_anchors(self, cur: _Frame, att: _Attempt, assoc: Matches, T_kf_c: np.ndarray,
                                timings: dict[str, float]) -> Matches:
        """Re-measure the associated current keypoints (att.uv_cur) against the first patch of their
        tracks, warped by the plane homography (frontend/anchored.py), so a landmark's
        observations do not inherit each other's errors. A keypoint whose warped track fails, or
        lands where it disagrees with the tracked pose by more than the association gate, keeps
        its position; with `anchor_failed: end` its association is also dropped, so its track
        ends at the previous keyframe and the keypoint starts a new one. Returns the associations."""
        an = self._anchors
        if not (self.cfg.refine_tracks and self.cfg.anchor_refine):
            return assoc
        if an is None or att.uv_cur is None or not len(assoc) or cur.grey is None:
            return assoc
        gate = max(self.cfg.kf_assoc_gate_px, self.cfg.pnp_reprojection_px)
        t0 = time.perf_counter()
        i0 = np.asarray(assoc.idx0, np.int64)
        i1 = np.asarray(assoc.idx1, np.int64)
        a_ids = an.kf_id[i0]
        failed = np.zeros(len(assoc), bool)
        cur_f = cur.grey.astype(np.float32)
        for a in np.unique(a_ids[a_ids >= 0]).tolist():
            if a not in self._anchor_images:
                continue
            grey_a, T_w_a = self._anchor_images[a]
            sel = np.flatnonzero(a_ids == a)
            uv_a = an.uv[i0[sel]]
            _, J, ok = plane_affines(self.K, inv_T(cur.T_w_c) @ T_w_a, an.plane[i0[sel]], self.stereo.fb, uv_a)
            failed[sel[~ok]] = True
            if not ok.any():
                continue
            sel, uv_a, J = sel[ok], uv_a[ok], J[ok]
            init = att.uv_cur[i1[sel]]
            uv, good = track_warped(grey_a, cur_f, uv_a, init, J, self.cfg.track_refine_window_px,
                                    max_px=self.cfg.track_refine_max_px)
            good &= self._pose_errors(self._kf, T_kf_c, i0[sel], uv) <= gate
            att.uv_cur[i1[sel[good]]] = uv[good]
            failed[sel[~good]] = True
        timings["anchor"] = timings.get("anchor", 0.0) + (time.perf_counter() - t0) * 1e3
        self.stats["anchor_measured"] += int((a_ids >= 0).sum())
        self.stats["anchor_failed"] += int(failed.sum())
        if self.cfg.anchor_failed == "end" and failed.any():
            return assoc.select(~failed)
        return assoc

    def _new_anchors(self, cur: _Frame, kf_id: int, assoc: Matches | None, disparity: np.ndarray | None) -> _Anchors:
        """Anchors of a new keyframe's keypoints: inherited through `assoc` from the previous
        keyframe's where that track has one, else the keypoint itself where it has depth."""
        uv = np.asarray(cur.features.keypoints_uv, np.float64).reshape(-1, 2)
        st = cur.stereo
        n = len(uv)
        valid = np.asarray(st.valid, bool).reshape(-1)
        d = np.full(n, np.nan)
        d[valid] = uv[valid, 0] - np.asarray(st.uv_right, np.float64)[valid, 0]
        plane = np.full((n, 3), np.nan)
        if valid.any():
            plane[valid] = disparity_planes(disparity, uv[valid], d[valid], self.cfg.anchor_plane_window_px // 2)[0]
        out = _Anchors(np.where(valid, kf_id, -1).astype(np.int64), uv.copy(), plane)
        prev = self._anchors
        if prev is not None and assoc is not None and len(assoc):
            i0 = np.asarray(assoc.idx0, np.int64)
            i1 = np.asarray(assoc.idx1, np.int64)
            inh = prev.kf_id[i0] >= 0
            i0, i1 = i0[inh], i1[inh]
            out.kf_id[i1], out.uv[i1], out.plane[i1] = prev.kf_id[i0], prev.uv[i0], prev.plane[i0]
        return out

    def _adopt_refined(self, cur: _Frame, att: _Attempt, assoc: Matches, disparity: np.ndarray | None) -> None:
        """A new keyframe takes the refined positions of the keypoints it hands to the back end
        (so the landmark's next observation is tracked from the same patch), with their stereo
        recomputed there: from the disparity map, or, for keypoint stereo, by moving the right
        keypoint along with the left one at the same disparity."""
        if att.uv_cur is None or not len(assoc):
            return
        idx = np.asarray(assoc.idx1, np.int64)
        old = np.asarray(cur.features.keypoints_uv, np.float64)
        idx = idx[np.any(att.uv_cur[idx] != old[idx], axis=1)]
        if idx.size == 0:
            return
        uv = cur.features.keypoints_uv.copy()
        uv[idx] = att.uv_cur[idx]
        f = cur.features
        cur.features = Features(uv, f.descriptors, f.scores, f.image_size)
        st = StereoPoints(cur.stereo.uv_right.copy(), cur.stereo.points_c.copy(), cur.stereo.valid.copy())
        if disparity is not None:
            sub = self.stereo.points_from_disparity(cur.features.subset(idx), disparity, cur.grey, cur.grey_right)
            st.uv_right[idx], st.points_c[idx], st.valid[idx] = sub.uv_right, sub.points_c, sub.valid
        else:
            v = idx[st.valid[idx]]
            d = old[v, 0] - st.uv_right[v, 0]
            shift = att.uv_cur[v] - old[v]
            st.uv_right[v] = st.uv_right[v] + shift
            st.points_c[v] = back_project(self.K, att.uv_cur[v], self.stereo.fb / d)
        cur.stereo = st

    def _wants_keyframe(self, cur: _Frame, T_kf_c: np.ndarray, n_inliers: int, parallax_px: float,
                        best_inliers: int) -> bool:
        """`best_inliers`: the most inliers a frame tracked the same way had against this keyframe."""
        c = self.cfg
        if c.mode == "frame_interval":
            return True
        kf = self._kf
        ratio = n_inliers / max(1, best_inliers)
        reasons = []
        if ratio < c.kf_min_tracked_ratio:
            reasons.append(f"tracked ratio {ratio:.2f}")
        if n_inliers < c.kf_min_inliers:
            reasons.append(f"{n_inliers} inliers")
        if parallax_px > c.kf_max_parallax * self.camera.width:
            reasons.append(f"parallax {parallax_px:.1f} px")
        if np.linalg.norm(T_kf_c[:3, 3]) > c.kf_max_translation_m:
            reasons.append("translation")
        if rotation_angle_deg(T_kf_c[:3, :3]) > c.kf_max_rotation_deg:
            reasons.append("rotation")
        if cur.stamp - kf.stamp > c.kf_max_interval_s:
            reasons.append("time")
        if reasons:
            log.debug("frame %d: new keyframe (%s)", cur.index, ", ".join(reasons))
        return bool(reasons)

    def _make_keyframe(self, cur: _Frame, prev: Keyframe | None, matches_prev: Matches | None,
                       T_prev_c: np.ndarray | None, disparity: np.ndarray | None = None) -> Keyframe:
        kf = Keyframe(self._next_kf_id, cur.index, cur.stamp, cur.T_w_c.copy(), cur.features, cur.stereo,
                      prev_kf_id=None if prev is None else prev.id, matches_prev=matches_prev,
                      T_prev_c=None if T_prev_c is None else T_prev_c.copy(), thumbnail=cur.thumbnail,
                      image_left=None if cur.frame is None else cur.frame.left,
                      image_right=None if cur.frame is None else cur.frame.right, disparity=disparity,
                      blur=None if cur.grey is None else estimate_blur(cur.grey))
        self._next_kf_id += 1
        self.stats["keyframes"] += 1
        if self.cfg.refine_tracks and self.cfg.anchor_refine and cur.grey is not None:
            self._anchors = self._new_anchors(cur, kf.id, matches_prev, disparity)
            live = set(np.unique(self._anchors.kf_id[self._anchors.kf_id >= 0]).tolist())
            self._anchor_images = {k: v for k, v in self._anchor_images.items() if k in live}
            if kf.id in live:
                self._anchor_images[kf.id] = (cur.grey.astype(np.float32), cur.T_w_c.copy())
        self._kf = kf
        self._kf_grey = cur.grey
        self._kf_best_inliers = 0
        self._flow = None
        if cur.grey is not None:
            idx = np.flatnonzero(np.asarray(cur.stereo.valid, bool))
            self._flow = _Flow(idx, np.asarray(cur.features.keypoints_uv, np.float32)[idx],
                               photometric_normalised(cur.grey))
        return kf

    def _update_velocity(self, T_w_c: np.ndarray, stamp: float) -> None:
        if self._last is not None and self._last.ok:
            self._velocity = (inv_T(self._last.T_w_c) @ T_w_c, stamp - self._last.stamp)

    def _predict(self, stamp: float) -> np.ndarray:
        """Constant-velocity prediction from the last processed frame."""
        last = self._last
        if last is None:
            return self._kf.T_w_c.copy()
        if self._velocity is None:
            return last.T_w_c.copy()
        T_rel, dt = self._velocity
        factor = (stamp - last.stamp) / dt if dt > 0 else 1.0
        return last.T_w_c @ scale_motion(T_rel, float(np.clip(factor, 0.0, 10.0)))
