"""MapFusion, the mapping stage: each keyframe packet becomes a coloured cloud in its own frame;
at the end the clouds are fused with any set of keyframe poses (mapping.fusion.MapBuilder)."""

from __future__ import annotations

import open3d as o3d
import numpy as np

from frontend.config import StereoConfig
from frontend.stereo import StereoMatcher
from frontend.types import Keyframe, StereoCamera
from mapping.cloud import DepthView, depth_view, fused_keyframe_cloud, keyframe_cloud
from mapping.config import MappingConfig
from mapping.fusion import MapBuilder
from mapping.voxel import VoxelAccumulator


class MapFusion:
    """Keyframe packets in (`insert`), fused maps out (`fuse`).

    With `cfg.fusion_views` = W > 0 a keyframe's cloud is made once the W keyframes after it have
    arrived (`fused_keyframe_cloud` over the W before and the W after it; the last ones at `fuse`),
    so MapFusion holds the disparity and left image of at most 2W + 1 keyframes."""

    def __init__(self, cfg: MappingConfig, stereo_cfg: StereoConfig, camera: StereoCamera) -> None:
        self.cfg = cfg
        self.camera = camera
        self.builder = MapBuilder(cfg)
        self._stereo_cfg = stereo_cfg
        self._stereo: StereoMatcher | None = None     # only for keyframes that arrive without a disparity map
        self._views: list[tuple[int, DepthView]] = []  # the window: built and pending keyframes, in order
        self._next = 0                                 # index in _views of the next keyframe to build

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
        if self.cfg.fusion_views == 0:
            self.builder.add(kf.id, keyframe_cloud(kf.image_left, disp, self.camera, self.cfg))
            return
        self._views.append((kf.id, depth_view(kf.image_left, disp, kf.T_w_c, self.camera, self.cfg)))
        self._build_ready(final=False)

    def _build_ready(self, final: bool) -> None:
        """Make the clouds of the keyframes whose window is complete (all pending ones when `final`)."""
        W = self.cfg.fusion_views
        while self._next < len(self._views) and (final or len(self._views) - 1 - self._next >= W):
            i = self._next
            kf_id, ref = self._views[i]
            nb = [v for _, v in self._views[max(0, i - W):i] + self._views[i + 1:i + 1 + W]]
            self.builder.add(kf_id, fused_keyframe_cloud(ref, nb, self.camera, self.cfg))
            ref.image = None                           # built: only its disparity serves later keyframes
            self._next += 1
        drop = max(0, self._next - W)
        self._views, self._next = self._views[drop:], self._next - drop

    def fuse(self, kf_poses: dict[int, np.ndarray]) -> o3d.geometry.PointCloud:
        """The map with these keyframe poses (T_w_c of each keyframe id)."""
        self._build_ready(final=True)
        return self.builder.fuse(kf_poses)

    def accumulate(self, kf_poses: dict[int, np.ndarray]) -> VoxelAccumulator:
        """Every keyframe cloud (the pending ones built now) with these poses in a voxel
        accumulator, to which other clouds (LiDAR sweeps) can be added before `finish_map`."""
        self._build_ready(final=True)
        return self.builder.accumulate(kf_poses)
