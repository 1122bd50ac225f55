"""Settings of the GTSAM back end."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class BackendConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
    # --- local bundle adjustment (ORB-SLAM3 LocalMapping style) ---
    window_size: int = Field(10, ge=2)          # local BA: last N keyframes
    # stereo observation noise (px). With the anchored re-observations (odometry.anchor_refine) and
    # the sheared disparities (stereo.refine_plane) the observations are 0.17 px off the truth one
    # keyframe later; replaying a loop800 recording, BA-only median RPE / ATE: sigma 0.7 0.071 % /
    # 0.026 m, 0.5 0.054 % / 0.021 m, 0.3 0.009 % / 0.017 m, 0.25 0.008 % / 0.014 m, 0.2 0.025 % /
    # 0.019 m (with patch-to-patch tracks, 0.5 had been best)
    pixel_sigma: float = Field(0.25, gt=0)
    # Huber kernel on stereo and projection factors (in sigmas). The tails of the observation
    # errors are skewed along the image flow, and a kernel that lets them pull shortens the
    # trajectory: replaying loop800 (odometry.anchor_failed end), BA-only signed 20 m chord error
    # / ATE at k 1.345 -0.057 % / 0.0127 m, 1.0 -0.043 % / 0.0112 m, 0.7 -0.030 % / 0.0092 m,
    # 0.5 -0.019 % / 0.0077 m, 0.3 -0.013 % / 0.0078 m, 0.2 -0.014 % / 0.0078 m. At 0.5 the
    # loop2000 recording went from 0.0675 to 0.0545 m ATE (tools/backend_replay.py)
    huber_k: float = Field(0.5, gt=0)
    chi2_threshold: float = 7.815               # stereo observation outlier test, 3 dof, 95 %
    chi2_threshold_mono: float = 5.991          # monocular observation outlier test, 2 dof, 95 %
    use_mono_observations: bool = True          # a re-observation without a stereo match -> projection factor
    min_observations_between: int = 20          # fewer shared landmarks -> add an odometry between factor
    odometry_sigma_rot_deg: float = Field(1.0, gt=0)
    odometry_sigma_trans_m: float = Field(0.05, gt=0)
    local_ba_iterations: int = Field(10, ge=1)  # LM iterations per pass (a second pass follows outlier removal)
    # LM stops when the error decreases by less than this fraction. The tail of the convergence is
    # slow (about 0.1 % per iteration after 4-5 iterations), so at 1e-5 a pass runs all
    # local_ba_iterations. 1e-3 stops after 4-5 and halves the cost, but the 2000-frame loop's
    # BA-only ATE went from 0.149 to 0.157 m (tools/backend_replay.py); accuracy first.
    local_ba_relative_tol: float = Field(1e-5, gt=0)
    # Re-run LM after outlier removal when a removed observation's reprojection error was above
    # this (pixels): a gross outlier, whose (Huber-bounded) pull still biases the solution. The
    # tail of well-modelled noise that the 95 % test also removes hardly changes it. In pixels, not
    # in sigmas, so that a smaller pixel_sigma does not turn ordinary residuals into "gross" ones
    # (a chi2 of 50 at pixel_sigma 0.5 is 3.5 px and made second passes frequent; 7 px is the old
    # 50 at 1 px). 0 = re-run whenever anything was removed (ORB-SLAM3), which doubles the cost.
    reoptimize_error_px: float = Field(7.0, ge=0)
    fixed_sigma: float = Field(1e-6, gt=0)      # prior sigma (rad, m) that holds fixed keyframes / the gauge
    solver: Literal["lm"] = "lm"                # measured against iSAM2 in tools/bench_backend.py
    min_landmark_depth_m: float = 0.1
    max_landmark_depth_m: float = 40.0
    # --- global optimisation (pose graph over all keyframes + loops) ---
    # Consecutive keyframes, relative pose from local BA. Loose on purpose: the sigmas stand for
    # odometry drift, and a chain that is more confident than its drift would make the robust
    # loop kernel reject a true loop after a long drift.
    pose_graph_sigma_rot_deg: float = Field(0.5, gt=0)
    pose_graph_sigma_trans_m: float = Field(0.05, gt=0)
    loop_sigma_rot_deg: float = Field(0.5, gt=0)          # default loop noise when add_loop gets none
    loop_sigma_trans_m: float = Field(0.05, gt=0)
    loop_kernel: Literal["cauchy", "huber"] = "cauchy"
    loop_kernel_k: float = Field(3.0, gt=0)               # in sigmas (measured: 1 rejects true loops after strong drift)
    # The loop kernel's scale is annealed from k*a0 down to k (GNC-style): a true loop with a
    # large initial residual still pulls the graph, a false one is down-weighted at the end.
    loop_kernel_annealing: list[float] = Field(default_factory=lambda: [100.0, 10.0, 1.0], min_length=1)
    global_iterations: int = Field(100, ge=1)
    # full BA over all keyframes and landmarks after the pose graph (loop800: 2 s for 90 keyframes;
    # BA-only chord scatter 20 m apart 0.075 -> 0.067 %)
    final_ba: bool = True
    final_ba_iterations: int = Field(20, ge=1)
