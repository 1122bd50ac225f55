"""Settings of the GTSAM back end."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class BackendConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
    window_size: int = Field(10, ge=2)          # local BA: last N keyframes
    pixel_sigma: float = 1.0                    # stereo observation noise (px)
    huber_k: float = 1.345                      # robust kernel on stereo factors (in sigmas)
    chi2_threshold: float = 7.815               # 3 dof, 95 %
    min_observations_between: int = 20          # fewer shared landmarks -> add an odometry between factor
    odometry_sigma_rot_deg: float = 1.0
    odometry_sigma_trans_m: float = 0.05
    local_ba_iterations: int = 10
    solver: Literal["lm"] = "lm"
    final_ba: bool = False
    max_landmark_depth_m: float = 40.0
