"""Settings of loop closing."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class LoopConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
    exclude_recent_kf: int = Field(30, ge=1)    # skip this many most recent keyframes
    exclude_recent_s: float = 20.0
    top_k: int = 5
    min_score: float = 0.0
    min_inliers: int = 40
    min_inlier_ratio: float = 0.3
    max_reproj_error_px: float = 1.5
    robust_kernel: str = "cauchy"
    kernel_param: float = 1.0
    sigma_rot_deg: float = 2.0
    sigma_trans_m: float = 0.1
