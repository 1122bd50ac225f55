"""Settings of map building."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class MappingConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
    voxel_size: float = Field(0.05, gt=0)
    keyframe_voxel_size: float = 0.05            # voxelise each keyframe cloud at insertion
    max_depth_m: float = 12.0
    pixel_stride: int = Field(2, ge=1)
    outlier_removal: str = "statistical"          # statistical | radius | none
    estimate_normals: bool = False
    write_bag: bool = True
