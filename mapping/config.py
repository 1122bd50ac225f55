"""Settings of map building: per-keyframe dense clouds, fusion into the voxel map, outputs."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator


class MappingConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    enabled: bool = True
    # what the map is built from: stereo keyframe clouds, LiDAR sweeps (dataset.lidar_topic,
    # de-skewed with the trajectory), or both in one map; monocular runs use the LiDAR when there is one
    source: Literal["stereo", "lidar", "both"] = "stereo"
    # --- per-keyframe dense cloud (mapping.cloud.keyframe_cloud) -----------------------------
    pixel_stride: int = Field(2, ge=1)               # use every n-th pixel in u and v
    min_disparity_px: float = Field(1.0, gt=0)       # below: too far / unreliable
    min_depth_m: float = Field(0.3, ge=0)
    max_depth_m: float = Field(20.0, gt=0)           # hard range limit of the map (trunks 15-20 m away)
    # and the expected depth error of a map point must stay below max_depth_std_m: one keyframe's
    # z^2 * disparity_std / (fx * baseline), or that fused over the neighbouring keyframes that agree
    # (fusion_views): up to 14.3 m at the 480x300 BotanicGarden rig (one keyframe: 7.1 m), 20 m at
    # 960x600 (one: 10 m); 0.15 raised F@10cm within 15 m and kept the accuracy median
    # (docs/experiments.md); None = off
    max_depth_std_m: float | None = Field(0.15, gt=0)
    disparity_std_px: float = Field(0.25, gt=0)      # assumed disparity noise (SGBM, sub-pixel)
    # range model (mapping.cloud.fused_keyframe_cloud): each keyframe's depths are fitted to the
    # disparities of this many keyframes before and after it that agree; 0 = one keyframe alone.
    # 8 reached further than 4 at the same accuracy (docs/experiments.md)
    fusion_views: int = Field(8, ge=0)
    fusion_max_disparity_diff_px: float = Field(1.0, gt=0)  # a neighbour agrees within this disparity
    # map views: a frame tracked against its keyframe this many frames after the last keyframe or
    # map view is made a cloud too (SGBM in MapFusion), fused over the keyframes around it. Off: at
    # 960x600 4 raised F@10cm within 15 m 0.804 -> 0.812 but the accuracy median 1.53 -> 1.75 cm and
    # cost 3.1 -> 2.7 frames/s (docs/experiments.md)
    view_interval: int | None = Field(None, ge=1)
    # a map view's points meet this depth-error cap instead of max_depth_std_m (None: the same);
    # with the keyframes' 0.15 views cost loop800 F@10cm within 8 m, with 0.1 they add (docs/experiments.md)
    view_max_depth_std_m: float | None = Field(0.1, gt=0)
    # the map's disparities refined by Lucas-Kanade over this odd window (frontend.stereo.refine_disparity;
    # None = SGBM's): 7 removed SGBM's -0.1 px bias and lowered the accuracy median at 480x300 and
    # 960x600, where 5 and 9 each lost at one resolution (docs/experiments.md)
    refine_window_px: int | None = Field(7, ge=3)
    max_disparity_step_px: float | None = Field(1.5, gt=0)  # reject pixels at depth edges (flying pixels); None = off
    min_texture: float | None = Field(2.0, ge=0)     # min grey-level std (0-255) in a 5x5 window; None = off
    lr_max_diff_px: float = Field(1.0, gt=0)         # left-right check, when a right disparity is given
    keyframe_voxel_size: float = Field(0.05, gt=0)   # voxelise each keyframe cloud at insertion
    max_points_per_keyframe: int | None = Field(40000, gt=0)  # memory bound per keyframe (15 bytes a point)
    # --- fusion (mapping.fusion.MapBuilder.fuse) ----------------------------------------------
    voxel_size: float = Field(0.05, gt=0)
    # statistical: neighbour distances over the range to the nearest keyframe (far surfaces are sparse,
    # not outliers: F@10cm within 15 m rose at both resolutions, docs/experiments.md)
    outlier_removal: Literal["statistical", "radius", "none"] = "statistical"
    statistical_nb_neighbors: int = Field(20, ge=1)
    statistical_std_ratio: float = Field(2.0, gt=0)
    radius_nb_points: int = Field(4, ge=1)
    radius_m: float = Field(0.15, gt=0)
    estimate_normals: bool = False
    normals_radius_m: float = Field(0.15, gt=0)
    normals_max_nn: int = Field(30, ge=3)
    fusion_chunk_points: int = Field(2_000_000, ge=1000)  # points voxelised at once during fusion (memory bound)
    # --- LiDAR map (mapping.lidar) ------------------------------------------------------------
    # the LiDAR frame in the (raw) left camera frame; None: the calibration's T_cam_lidar
    T_cam_lidar: list[list[float]] | None = None
    lidar_min_range_m: float = Field(1.0, ge=0)      # nearer returns are the robot itself
    lidar_max_range_m: float = Field(30.0, gt=0)     # a VLP16's rings are 1 m apart there
    # --- outputs ------------------------------------------------------------------------------
    write_bag: bool = True
    # slam.bag as ROS1, or a ROS 2 bag folder slam_bag/ (sqlite3 .db3 or .mcap storage); forestslam.reporting.slambag
    bag_format: Literal["ros1", "ros2-sqlite3", "mcap"] = "ros1"
    bag_path_snapshots: int = Field(1, ge=1)         # Path messages per trajectory in slam.bag (growing)

    @field_validator("refine_window_px")
    @classmethod
    def _check_odd(cls, v: int | None) -> int | None:
        if v is not None and v % 2 == 0:
            raise ValueError(f"must be odd (a window centred on its pixel), got {v}")
        return v

    @field_validator("T_cam_lidar")
    @classmethod
    def _check_4x4(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None and (len(v) != 4 or any(len(r) != 4 for r in v)):
            raise ValueError("must be a 4x4 matrix (4 rows of 4 numbers)")
        return v
