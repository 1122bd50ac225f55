"""Settings of the front end: feature extractor/matcher, stereo depth, odometry and keyframes."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class FeaturesConfig(_Strict):
    name: str = "aliked+lightglue"          # a name from frontend.features.registry
    max_keypoints: int = Field(1024, gt=0)
    nms_radius: int | None = None           # SuperPoint / ALIKED NMS; None = the model's default
    keypoint_threshold: float | None = None
    match_threshold: float | None = None    # SuperGlue / LightGlue filter threshold
    sinkhorn_iterations: int = 20           # SuperGlue
    superglue_weights: Literal["outdoor", "indoor"] = "outdoor"
    preset: str | None = None               # e.g. "outdoor_recommended" for superpoint+superglue
    weights_dir: str | None = None          # else $FORESTSLAM_WEIGHTS, else ~/.cache/forestslam/weights
    device: str = "auto"                    # auto | cpu | cuda
    resize_max: int | None = None           # downscale the long side before extraction (None = full)


class StereoConfig(_Strict):
    method: Literal["sgbm", "keypoints"] = "sgbm"
    num_disparities: int = 96
    min_disparity: int = 0
    block_size: int = 7
    p1: int = 392
    p2: int = 1568
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    disp12_max_diff: int = 1
    min_depth_m: float = 0.3
    max_depth_m: float = 40.0
    row_tolerance_px: float = 2.0           # keypoint stereo: max |vL - vR| in rectified images


class OdometryConfig(_Strict):
    mode: Literal["keyframe", "frame_interval"] = "keyframe"
    frame_interval: int = Field(1, ge=1)    # the original system: frame-to-frame every k frames
    pnp_backend: Literal["opencv", "pycolmap"] = "opencv"
    pnp_confidence: float = 0.99
    pnp_iterations: int = 1000
    pnp_reprojection_px: float = 1.0
    pnp_refine: bool = True                  # LM refinement on the inliers
    min_points: int = 6
    min_inliers: int = 15
    # keyframe policy (no per-sequence tuning)
    kf_min_tracked_ratio: float = 0.5        # new keyframe when fewer than this fraction of the keyframe's points is tracked
    kf_min_inliers: int = 80
    kf_max_translation_m: float = 1.0
    kf_max_rotation_deg: float = 10.0
    kf_max_interval_s: float = 2.0
    max_speed_mps: float = 5.0               # implausible jump check
    max_angular_speed_dps: float = 90.0
    max_bridged_frames: int = 5              # motion model bridges at most this many frames
    mono_ransac_px: float = 1.0
    mono_confidence: float = 0.999


class DegradationConfig(_Strict):
    blur_kernel: int = Field(0, ge=0)        # horizontal line motion-blur kernel size, 0 = off
    blur_angle_deg: float = 0.0
