"""Settings of the front end: feature extractor/matcher, stereo depth, odometry and keyframes."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class FeaturesConfig(_Strict):
    """Feature front end (frontend.features). None means the front end's own default; a preset
    replaces the settings left at their defaults, and a setting changed here overrides the preset."""

    name: str = "aliked+lightglue"          # a name from frontend.features.available()
    max_keypoints: int = Field(1024, gt=0)  # ORB: nfeatures
    nms_radius: int | None = None           # SuperPoint (4) / ALIKED (2) / DISK (window 2r+1) NMS radius
    keypoint_threshold: float | None = None  # SuperPoint 0.005, ALIKED 0.2 (<= 0: top max_keypoints), DISK 0
    min_keypoints: int | None = Field(None, ge=0)  # ALIKED, ORB: fewer pass the threshold -> a lower one (blur)
    match_threshold: float | None = None    # SuperGlue 0.2 / LightGlue 0.1 filter; ORB minimum confidence (0)
    sinkhorn_iterations: int = 20           # SuperGlue
    superglue_weights: Literal["outdoor", "indoor"] = "outdoor"
    preset: str | None = None               # e.g. "outdoor_recommended" for superpoint+superglue
    weights_dir: str | None = None          # else $FORESTSLAM_WEIGHTS, else ~/.cache/forestslam/weights
    device: str = "auto"                    # auto | cpu | cuda
    # ALIKED's dense network; openvino: same outputs, 15 % faster runs at 960x600 but 10 % slower at 480x300, more memory
    runtime: Literal["torch", "openvino"] = "torch"
    resize_max: int | None = None           # downscale the long side before extraction (None = full)


class StereoConfig(_Strict):
    # "sgbm": more keypoints with depth and smaller disparity errors than "keypoints" (docs/experiments.md)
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
    min_texture: float = 1.5                # SGBM: invalid where the grey std in the block is below this (0 = off)
    pad_left: bool = True                   # SGBM: pad the images on the left so the left border gets disparities
    subpixel_max_spread_px: float = 1.0     # SGBM at keypoints: max spread of the 4 disparities interpolated
    refine_subpixel: bool = True            # SGBM at keypoints: refine the disparity by 1-D Lucas-Kanade
    refine_window_px: int = Field(11, ge=3) # Lucas-Kanade window (odd)
    # SGBM at keypoints: refine again with the left patch sheared by the local disparity plane (unbiased on ground)
    refine_plane: bool = True
    plane_window_px: int = Field(13, ge=3)  # disparity-plane fit window (odd)
    # SGBM at keypoints: no depth below this same-surface share of the window (depth edges); 0.8 starves loop checks
    min_surface_share: float = Field(0.7, ge=0, le=1)


class OdometryConfig(_Strict):
    mode: Literal["keyframe", "frame_interval"] = "keyframe"   # frame_interval: frame-to-frame, each a keyframe
    # between keyframes: "flow" (LK of the keyframe's keypoints, a few ms) or "match" (learned features every frame)
    between_keyframes: Literal["flow", "match"] = "flow"
    # pyramidal LK window between consecutive frames (px); None: the front end's (orb+bf 24, a width
    # OpenCV's LK vectorises whole: 0.8x the flow time of 21, its ATE held; the learned ones 21: docs)
    flow_window_px: int | None = Field(None, ge=5)
    flow_levels: int = Field(3, ge=0)        # pyramid levels above the full image
    # track back too (half the flow's time); None: the front end's choice, off for orb+bf (no gain
    # over ten sequences), on for the learned ones (without it -9 to +15 % SLAM ATE: docs)
    flow_fb_check: bool | None = None
    flow_fb_max_px: float = Field(1.0, gt=0)  # forward-backward disagreement above this: track dropped
    frame_interval: int = Field(1, ge=1)    # process every k-th frame (the original system: frame_interval mode, k per sequence)
    pnp_backend: Literal["opencv", "pycolmap"] = "opencv"
    pnp_confidence: float = 0.99
    pnp_iterations: int = 1000
    pnp_reprojection_px: float = 1.0
    pnp_refine: bool = True                  # LM refinement on the inliers
    min_points: int = 6
    # a new keyframe's matches to the previous keyframe that reach the back end: PnP inliers plus
    # the matches within this many pixels of the tracked pose (0 = PnP inliers only)
    kf_assoc_gate_px: float = Field(3.0, ge=0)
    # LK-track matched keypoints from the reference patch: detector positions slide and shortened PnP translations
    refine_tracks: bool = True
    track_refine_window_px: int = Field(11, ge=3)   # Lucas-Kanade window (odd)
    track_refine_max_px: float = Field(2.0, gt=0)   # a refinement moving the keypoint further is discarded
    # re-measure continued tracks on the first keyframe's plane-warped patch: errors do not chain (needs refine_tracks)
    anchor_refine: bool = True
    # failed anchored re-measurement: "end" its track (new landmark) or "keep" its chained, biased position
    anchor_failed: Literal["keep", "end"] = "end"
    anchor_plane_window_px: int = Field(13, ge=3)   # disparity-plane fit window (odd)
    # a run in which more than this share of the frames failed (not tracked: bridged or lost) is an error
    max_failed_fraction: float = Field(0.5, ge=0.0, le=1.0)
    min_inliers: int = 10                    # fewer PnP inliers: not chained (measured: blur 20 tracks better at 10 than 15)
    # keyframe policy (no per-sequence tuning)
    kf_min_tracked_ratio: float = 0.5        # new keyframe when the inliers fall below this fraction of the most this keyframe had
    kf_min_inliers: int = 80
    kf_max_parallax: float = 0.1             # median keypoint displacement since the keyframe, fraction of image width
    kf_max_translation_m: float = 1.0
    kf_max_rotation_deg: float = 10.0
    kf_max_interval_s: float = 2.0
    max_speed_mps: float = 5.0               # implausible jump check
    max_angular_speed_dps: float = 90.0
    max_bridged_frames: int = 5              # motion model bridges at most this many frames
    mono_ransac_px: float = 1.0
    mono_confidence: float = 0.999
    mono_min_parallax_px: float = 1.0        # median match displacement below this: standing still (no step)


class DegradationConfig(_Strict):
    blur_kernel: int = Field(0, ge=0)        # horizontal line motion-blur kernel size, 0 = off
    blur_angle_deg: float = 0.0
