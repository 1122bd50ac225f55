"""Settings of loop closing: place recognition, geometric verification, consistency, loop factors."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class LoopConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
    # --- candidate window -----------------------------------------------------------------------
    exclude_recent_kf: int = Field(30, ge=1)    # skip this many most recent keyframes
    exclude_recent_s: float = 20.0              # ... and keyframes younger than this (both must hold)
    top_k: int = Field(5, ge=1)                 # appearance candidates verified per query
    min_score: float = 0.0                      # place-descriptor similarity (cosine) below: no candidate
    min_score_ratio: float = Field(0.1, ge=0.0)  # and below this fraction of the query's similarity to its
    #                                             previous keyframe (DBoW-style normalisation; 0 = off)
    group_radius_kf: int = Field(3, ge=0)       # candidates closer than this in keyframe id are one place
    # --- place recognition ------------------------------------------------------------------------
    place_method: Literal["vlad", "bow"] = "vlad"   # VLAD over the visual-word centres, or TF-IDF BoW
    vlad_clusters: int = Field(32, ge=2)
    bow_words: int = Field(512, ge=8)
    vocab_min_kf: int = Field(10, ge=1)         # build the vocabulary once this many keyframes are stored
    vocab_rebuild_factor: float = Field(2.0, gt=1.0)  # rebuild when the database grew by this factor ...
    vocab_max_kf: int = Field(320, ge=1)        # ... until it holds this many keyframes
    vocab_max_descriptors: int = Field(20000, ge=100)  # k-means sample size
    kmeans_iterations: int = Field(12, ge=1)
    seed: int = 0
    store_float16: bool = True                  # keep float descriptors as float16 (half the memory)
    # --- optional pose prior (a revisit within the drift radius) -------------------------------
    use_pose_prior: bool = True
    prior_top_k: int = Field(2, ge=0)           # extra candidates among keyframes inside the radius
    prior_radius_m: float = 5.0                 # radius = prior_radius_m + 3 * pose_sigma_m
    # --- geometric verification -----------------------------------------------------------------
    min_inliers: int = 40
    min_inlier_ratio: float = 0.3               # PnP inliers / matches with candidate depth
    max_reproj_error_px: float = 1.5            # RMSE of the inliers
    pnp_reprojection_px: float = Field(2.0, gt=0)  # RANSAC inlier threshold (px)
    pnp_iterations: int = 1000
    pnp_confidence: float = 0.999
    stereo_check: bool = True                   # 3D-3D check with the query's own stereo points
    stereo_check_disp_px: float = 1.0           # |predicted - measured| disparity of an inlier
    stereo_check_min_disp_px: float = 4.0       # only inliers this close (disparity) are informative
    stereo_check_min_ratio: float = Field(0.8, ge=0.0, le=1.0)  # of the informative inliers
    stereo_check_min_points: int = 10           # fewer informative inliers: rejected (few_stereo)
    min_inlier_spread: float = Field(0.1, ge=0.0, le=1.0)  # inlier bounding box / image area
    # only loops between nearby viewpoints (measured T_i_j): their transforms are accurate, and a
    # revisit is a place seen again from about the same spot (None = no limit)
    max_loop_distance_m: float | None = Field(2.5, gt=0)
    max_loop_angle_deg: float | None = Field(30.0, gt=0)
    # --- consistency ------------------------------------------------------------------------------
    require_consistency: bool = True            # a verified loop must be confirmed before acceptance
    confirm_neighbors: int = Field(1, ge=0)     # verify candidate neighbours i±n and the query's previous kf
    consistency_trans_m: float = 0.5            # tolerance between predicted and measured T_i_j
    consistency_rot_deg: float = 5.0
    consistency_window_kf: int = Field(10, ge=1)  # loops this close in i and j may confirm each other
    pending_max_age_kf: int = Field(6, ge=1)    # unconfirmed verified loops are dropped after this many kfs
    max_loops_per_query: int = Field(1, ge=1)
    # the loop factor's noise and robust kernel are the back end's (backend.loop_sigma_*, loop_kernel_*)
