"""Settings of the GTSAM back end."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class BackendConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
    # --- local bundle adjustment (ORB-SLAM3 LocalMapping style) ---
    window_size: int = Field(10, ge=2)          # local BA: last N keyframes
    # stereo observation noise (px), near the anchored observations' errors: best BA on loop800 (docs/experiments.md)
    pixel_sigma: float = Field(0.25, gt=0)
    # uR sigma hypot(pixel_sigma, blur_disparity_sigma (K - sharp_blur_px)) at K px of row blur: smeared disparities
    blur_disparity_sigma: float = Field(0.4, ge=0)   # shortened the path under blur; 0 = off (docs/experiments.md)
    sharp_blur_px: float = Field(2.0, ge=0)          # sharp forest images read up to this along the rows
    # the uR sigma at most: looser, heavy blur (K = 20) leaves BA too few disparities to hold the scale (docs/experiments.md)
    blur_disparity_max_sigma_px: float | None = Field(0.5, gt=0)    # None = no cap
    # Huber kernel on stereo/projection factors (sigmas): low, so skewed error tails do not shorten the path
    huber_k: float = Field(0.5, gt=0)
    chi2_threshold: float = 7.815               # stereo observation outlier test, 3 dof, 95 %
    chi2_threshold_mono: float = 5.991          # monocular observation outlier test, 2 dof, 95 %
    # remove a landmark whole when its observations jointly fail the chi-square test at this p (swaying leaves)
    dynamic_landmarks: bool = False             # off: neutral under sway, up to 34 % worse SLAM under blur (docs)
    dynamic_p_value: float = Field(1e-3, gt=0, lt=1)
    use_mono_observations: bool = True          # a re-observation without a stereo match -> projection factor
    min_observations_between: int = 20          # fewer shared landmarks -> add an odometry between factor
    odometry_sigma_rot_deg: float = Field(1.0, gt=0)
    odometry_sigma_trans_m: float = Field(0.05, gt=0)
    # "guard": links BA leaves beyond the front end's uncertainty get a between factor with it (costs sharp runs
    # 13-43 % ATE); "blurred": only links touching a blurred keyframe, where BA alone went above the odometry (docs)
    odometry_factors: Literal["off", "blurred", "guard", "all"] = "blurred"
    odometry_information_scale: float = Field(0.25, gt=0)     # pose_information is about twice too confident
    local_ba_iterations: int = Field(10, ge=1)  # LM iterations per pass (a second pass follows outlier removal)
    # "schur": GTSAM's LM step for step with the landmarks eliminated in numpy, the same result (docs)
    local_ba_solver: Literal["schur", "gtsam"] = "schur"
    # LM stops below this relative error decrease; 1e-3 saves a third of local BA, blur cells' SLAM ATE +2 % (docs)
    local_ba_relative_tol: float = Field(1e-5, gt=0)
    # re-run LM after outlier removal only if a removed error exceeded this (px, not sigmas); 0 = always
    reoptimize_error_px: float = Field(7.0, ge=0)
    fixed_sigma: float = Field(1e-6, gt=0)      # prior sigma (rad, m) that holds fixed keyframes / the gauge
    min_landmark_depth_m: float = 0.1
    max_landmark_depth_m: float = 40.0
    # --- global optimisation (pose graph over all keyframes + loops) ---
    # Consecutive keyframes, relative pose from local BA. Loose on purpose: the sigmas stand for
    # odometry drift, and a chain that is more confident than its drift would make the robust
    # loop kernel reject a true loop after a long drift.
    pose_graph_sigma_rot_deg: float = Field(0.5, gt=0)
    pose_graph_sigma_trans_m: float = Field(0.05, gt=0)
    loop_sigma_rot_deg: float = Field(0.5, gt=0)          # noise of a verified loop's relative pose
    loop_sigma_trans_m: float = Field(0.05, gt=0)
    loop_kernel: Literal["cauchy", "huber"] = "cauchy"
    loop_kernel_k: float = Field(3.0, gt=0)               # in sigmas (measured: 1 rejects true loops after strong drift)
    # The loop kernel's scale is annealed from k*a0 down to k (GNC-style): a true loop with a
    # large initial residual still pulls the graph, a false one is down-weighted at the end.
    loop_kernel_annealing: list[float] = Field(default_factory=lambda: [100.0, 10.0, 1.0], min_length=1)
    global_iterations: int = Field(100, ge=1)
    # full BA over all keyframes and landmarks after the pose graph: seconds per run, narrower chord scatter
    final_ba: bool = True
    final_ba_iterations: int = Field(20, ge=1)
    # LM stops below this relative error decrease: 5-16 iterations, SLAM ATE the same to 1e-5 m (docs)
    final_ba_relative_tol: float = Field(1e-5, gt=0)
    # "auto": Schur up to SCHUR_MAX_KEYFRAMES (400; its dense pose system costs (6K)^3), GTSAM beyond (docs)
    final_ba_solver: Literal["auto", "schur", "gtsam"] = "auto"
