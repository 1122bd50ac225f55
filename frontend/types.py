"""Typed packets passed between the stages (Kimera-style: one small dataclass per boundary).

Shapes and frames are in the field names; numpy arrays inside. This module imports
nothing heavy, so dataset readers and every stage can use it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class BlurEstimate:
    """`length_px` of a line blur along `angle_deg` (image x right, y down; 0 = horizontal)."""

    length_px: float = 0.0
    angle_deg: float = 0.0
    anisotropy: float = 1.0      # sqrt(lambda_min / lambda_max) of the mean gradient structure tensor

    @property
    def horizontal_px(self) -> float:
        """The blur's extent along the image rows, where it smears stereo disparities."""
        return self.length_px * abs(float(np.cos(np.radians(self.angle_deg))))


@dataclass(frozen=True)
class StereoCamera:
    """A rectified stereo pair: shared pinhole intrinsics, horizontal baseline (metres).

    In the rectified frames a point (x, y, z) in the left camera projects to
    uL = fx*x/z + cx, v = fy*y/z + cy, and uR = uL - fx*baseline/z.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, s: float) -> "StereoCamera":
        return StereoCamera(self.fx * s, self.fy * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5,
                            self.baseline, int(round(self.width * s)), int(round(self.height * s)))


@dataclass
class StereoFrame:
    """One stereo pair. Images are HxWx3 uint8 RGB (or HxW uint8 grey).

    `rectified` says whether undistortion/rectification has been applied (sequences yield raw
    frames; the pipeline rectifies them once with the calibration's maps).
    """

    index: int
    stamp: float
    left: np.ndarray
    right: np.ndarray
    rectified: bool = False


@dataclass
class Features:
    """Keypoints of one image. `keypoints_uv` (N,2) float32 pixels, `descriptors` (N,D)
    (float32 for learned features, uint8 for ORB), `scores` (N,) float32."""

    keypoints_uv: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]  # (width, height)

    def __len__(self) -> int:
        return int(self.keypoints_uv.shape[0])

    def subset(self, idx: np.ndarray) -> "Features":
        return Features(self.keypoints_uv[idx], self.descriptors[idx], self.scores[idx], self.image_size)


@dataclass
class Matches:
    """Correspondences between two Features sets: `idx0[k]` in the first matches `idx1[k]` in the
    second, with confidence `confidence[k]` in [0, 1]."""

    idx0: np.ndarray
    idx1: np.ndarray
    confidence: np.ndarray

    def __len__(self) -> int:
        return int(self.idx0.shape[0])

    @staticmethod
    def empty() -> "Matches":
        return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))

    def select(self, mask: np.ndarray) -> "Matches":
        return Matches(self.idx0[mask], self.idx1[mask], self.confidence[mask])


@dataclass
class StereoPoints:
    """Stereo depth at the left keypoints of one frame (rectified coordinates).

    `uv_right` (N,2): right-image position (NaN where no stereo match), `points_c` (N,3) in the
    left camera frame (NaN rows where depth is invalid), `valid` (N,) bool."""

    uv_right: np.ndarray
    points_c: np.ndarray
    valid: np.ndarray


@dataclass
class DenseCloud:
    """A coloured point set in the frame of the keyframe that produced it (points_c (M,3) float32,
    colors (M,3) uint8 RGB)."""

    points_c: np.ndarray
    colors: np.ndarray


@dataclass
class Keyframe:
    """A keyframe as the back end, loop closing and mapping see it.

    `features` are the left-image features (rectified), `stereo` their stereo depth.
    `T_w_c` is the front-end (odometry) pose of the left camera.
    `prev_kf_id` / `matches_prev` associate keypoints of the previous keyframe (idx0) with
    this one's (idx1); `T_prev_c` is the front-end relative pose from the previous keyframe.
    `thumbnail` is a small grey image (for place recognition and pictures only).
    `image_left` / `image_right` (rectified RGB) and `disparity` (the left disparity map, None
    where the tracker computed none) travel with the packet only until MapFusion has made the
    keyframe's cloud from them; it then drops them, so no stage keeps keyframe images.
    `blur` is the motion blur read from the left image (frontend.sharpness); the back end
    weighs the keyframe's stereo disparities by it.
    """

    id: int
    frame_index: int
    stamp: float
    T_w_c: np.ndarray
    features: Features
    stereo: StereoPoints
    prev_kf_id: int | None = None
    matches_prev: Matches | None = None
    T_prev_c: np.ndarray | None = None
    thumbnail: np.ndarray | None = None
    image_left: np.ndarray | None = None
    image_right: np.ndarray | None = None
    disparity: np.ndarray | None = None
    blur: BlurEstimate | None = None


@dataclass
class MapView:
    """A tracked frame between keyframes that MapFusion also makes a cloud of (mapping.view_interval):
    more viewpoints fill the map where the keyframes' disparities have holes or cannot see.

    `T_kf_c` is its pose relative to its reference keyframe `ref_kf_id` (the tracker's), by which its
    cloud follows that keyframe's optimised pose; `T_w_c` its odometry pose (for the range model's
    neighbours); `image_left` / `image_right` the rectified pair, from which MapFusion computes its
    disparity and then drops them."""

    frame_index: int
    stamp: float
    ref_kf_id: int
    T_kf_c: np.ndarray
    T_w_c: np.ndarray
    image_left: np.ndarray | None = None
    image_right: np.ndarray | None = None


@dataclass
class FrameResult:
    """What the tracker says about one frame.

    `T_w_c` odometry pose of the left camera; `ref_kf_id` the keyframe it was tracked against
    and `T_kf_c` the pose relative to it (for re-anchoring after optimisation). `status` is one of
    'ok', 'init', 'bridged' (motion model used over a failure), 'lost'."""

    index: int
    stamp: float
    T_w_c: np.ndarray
    ok: bool
    status: str
    n_matches: int = 0
    n_inliers: int = 0
    ref_kf_id: int | None = None
    T_kf_c: np.ndarray | None = None
    keyframe: Keyframe | None = None
    disparity: np.ndarray | None = None   # HxW float32 (NaN invalid) of this frame, when computed; transient
    timings_ms: dict[str, float] = field(default_factory=dict)
    uv_tracked: np.ndarray | None = None  # (N,2) rectified-left pixels of the keypoints the pose rests on


@dataclass
class LoopCandidate:
    """A place-recognition hit: query keyframe `query_id` may revisit `match_id` (score higher is better)."""

    query_id: int
    match_id: int
    score: float


@dataclass
class LoopConstraint:
    """A verified loop: `T_i_j` maps points of keyframe j (query) into keyframe i (the earlier one)."""

    i: int
    j: int
    T_i_j: np.ndarray
    n_inliers: int
    inlier_ratio: float
    reproj_error_px: float
    accepted: bool = True
    reason: str = ""
