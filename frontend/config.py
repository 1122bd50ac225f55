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
    match_threshold: float | None = None    # SuperGlue 0.2 / LightGlue 0.1 filter; ORB minimum confidence (0)
    sinkhorn_iterations: int = 20           # SuperGlue
    superglue_weights: Literal["outdoor", "indoor"] = "outdoor"
    preset: str | None = None               # e.g. "outdoor_recommended" for superpoint+superglue
    weights_dir: str | None = None          # else $FORESTSLAM_WEIGHTS, else ~/.cache/forestslam/weights
    device: str = "auto"                    # auto | cpu | cuda
    resize_max: int | None = None           # downscale the long side before extraction (None = full)


class StereoConfig(_Strict):
    # "sgbm" measured better than "keypoints" on the synthetic forest (tools/eval_stereo_depth.py,
    # loop seed 0, 480x300, 6 frames, aliked+lightglue): 90 % vs 67 % of keypoints with depth,
    # median disparity error 0.21 vs 0.31 px (orb+bf: 79 % vs 33 %, 0.28 vs 0.63 px)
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
    # SGBM at keypoints: then refine it once more with the left patch sheared by the disparity plane
    # fitted around the keypoint (a square window on the ground, whose disparity grows downwards,
    # came out 0.04 px too near at 3-6 m on the synthetic forest; sheared: 0.001 px, and the
    # median |error| fell from 0.15 to 0.06 px; frontend/anchored.py)
    refine_plane: bool = True
    plane_window_px: int = Field(13, ge=3)  # disparity-plane fit window (odd)
    # SGBM at keypoints: no depth where less than this share of the plane window's disparities lie
    # on the keypoint's surface: a window across a depth edge (trunk against background) mixes two
    # surfaces: on loop800, keypoints with a share of 0.3-0.6 / 0.6-0.8 / 0.8-0.95 / above had
    # disparities off by 0.84 / 0.46 / 0.23 / 0.06 px (median |error|). 0.8 left the loop test's
    # verification too few near stereo inliers (6-18 where 0 gives 18-31); 0.7 gives 12-24.
    # 0 = keep them all
    min_surface_share: float = Field(0.7, ge=0, le=1)


class OdometryConfig(_Strict):
    mode: Literal["keyframe", "frame_interval"] = "keyframe"   # frame_interval: frame-to-frame, each a keyframe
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
    # refine each matched keypoint of the current frame by Lucas-Kanade tracking of the reference
    # keypoint's patch (the detector's position moves on the surface with the viewpoint: PnP
    # translations came out about 0.25 % short, see tools/track_bias.py); a new keyframe keeps the
    # refined positions of its associated keypoints, so a landmark's observations follow one patch
    refine_tracks: bool = True
    track_refine_window_px: int = Field(11, ge=3)   # Lucas-Kanade window (odd)
    track_refine_max_px: float = Field(2.0, gt=0)   # a refinement moving the keypoint further is discarded
    # a new keyframe's keypoints that continue a track are measured against the track's first
    # keyframe patch, warped by the homography of the surface plane fitted to that keyframe's
    # disparity map (frontend/anchored.py): the observations of a landmark then have independent
    # errors instead of the drift of a chain of patch-to-patch tracks (needs refine_tracks)
    anchor_refine: bool = True
    # a keypoint whose anchored re-measurement fails: "keep" its chained position as the track's
    # next observation, or "end" the track there (the keypoint starts a new landmark and anchor).
    # loop800 (tools/backend_replay.py --truth): with "keep" the observations five or more
    # keyframes into a track were -0.19 px off along the flow, with "end" -0.05 px; local BA
    # removed 11 instead of 36 outliers per keyframe and the BA-only ATE fell from 0.021 to 0.013 m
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
