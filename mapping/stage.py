"""MapFusion, the mapping stage: each keyframe packet becomes a coloured cloud in its own frame;
at the end the clouds are fused with any set of keyframe poses (mapping.fusion.MapBuilder)."""

from __future__ import annotations

import open3d as o3d
import numpy as np

from frontend.config import StereoConfig
from frontend.stereo import StereoMatcher
from frontend.types import Keyframe, StereoCamera
from mapping.cloud import keyframe_cloud
from mapping.config import MappingConfig
from mapping.fusion import MapBuilder


class MapFusion:
    """Keyframe packets in (`insert`), fused maps out (`fuse`)."""

    def __init__(self, cfg: MappingConfig, stereo_cfg: StereoConfig, camera: StereoCamera) -> None:
        self.cfg = cfg
        self.camera = camera
        self.builder = MapBuilder(cfg)
        self._stereo_cfg = stereo_cfg
        self._stereo: StereoMatcher | None = None     # only for keyframes that arrive without a disparity map

    def insert(self, kf: Keyframe) -> None:
        """The keyframe's cloud from its rectified left image and disparity (SGBM here when the
        tracker computed none, as keypoint stereo does)."""
        if kf.image_left is None:
            raise ValueError(f"keyframe {kf.id} carries no image: MapFusion needs image_left (and a disparity)")
        disp = kf.disparity
        if disp is None:
            if self._stereo is None:
                self._stereo = StereoMatcher(self._stereo_cfg, self.camera)
            disp = self._stereo.compute_disparity(kf.image_left, kf.image_right)
        self.builder.add(kf.id, keyframe_cloud(kf.image_left, disp, self.camera, self.cfg))

    def fuse(self, kf_poses: dict[int, np.ndarray]) -> o3d.geometry.PointCloud:
        """The map with these keyframe poses (T_w_c of each keyframe id)."""
        return self.builder.fuse(kf_poses)
