"""MapFusion, the mapping stage: each keyframe packet becomes a coloured cloud in its own frame,
each map view (a tracked frame between keyframes) one in its keyframe's frame; at the end the
clouds are fused with any set of keyframe poses (mapping.fusion.MapBuilder)."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from frontend.config import StereoConfig
from frontend.stereo import StereoMatcher
from frontend.types import Keyframe, MapView, StereoCamera
from mapping.cloud import DepthView, depth_view, fused_keyframe_cloud, keyframe_cloud
from mapping.config import MappingConfig
from mapping.fusion import MapBuilder
from mapping.voxel import VoxelAccumulator

log = logging.getLogger(__name__)


@dataclass
class _Entry:
    """One view in MapFusion's window: a keyframe (`T_kf_c` None) or a map view of keyframe `kf_id`."""

    kf_id: int
    T_kf_c: np.ndarray | None
    view: DepthView


class MapFusion:
    """Keyframe packets and map views in (`insert`, `insert_view`), fused maps out (`fuse`).

    With `cfg.fusion_views` = W > 0 a keyframe's or map view's cloud is made once the W keyframes
    after it have arrived (`fused_keyframe_cloud` over the W keyframes before and the W after it;
    the last ones at `fuse`), so MapFusion holds the disparity and left image of at most 2W + 1
    keyframes and the map views among them. The range model counts keyframes only (a map view is
    a few frames from a keyframe, its SGBM errors much like that keyframe's), and a map view's
    points meet the tighter depth-error cap `cfg.view_max_depth_std_m`."""

    def __init__(self, cfg: MappingConfig, stereo_cfg: StereoConfig, camera: StereoCamera) -> None:
        self.cfg = cfg
        self.camera = camera
        self.builder = MapBuilder(cfg)
        self._view_cfg = cfg if cfg.view_max_depth_std_m is None else cfg.model_copy(
            update={"max_depth_std_m": cfg.view_max_depth_std_m})
        self._stereo_cfg = stereo_cfg
        self._stereo: StereoMatcher | None = None     # keyframes without a disparity map, and map views
        self._window: list[_Entry] = []                # built and pending views, in order
        self._next = 0                                 # index in _window of the next view to build
        self._warned_unrefined = False

    def _matcher(self) -> StereoMatcher:
        if self._stereo is None:
            self._stereo = StereoMatcher(self._stereo_cfg, self.camera)
        return self._stereo

    def _disparity(self, left: np.ndarray, right: np.ndarray | None, disparity: np.ndarray | None,
                   what: str) -> np.ndarray:
        """The map's disparity of a pair: `disparity` (SGBM here when None), refined densely
        (`cfg.refine_window_px`) where the right image is at hand."""
        if disparity is None:
            if right is None:
                raise ValueError(f"{what} carries neither a disparity nor a right image: MapFusion needs one")
            disparity = self._matcher().compute_disparity(left, right)
        if self.cfg.refine_window_px is None:
            return disparity
        if right is None:
            if not self._warned_unrefined:
                log.warning("%s carries no right image: its disparity, and that of any later one without, "
                            "enters the map unrefined (mapping.refine_window_px needs the pair)", what)
                self._warned_unrefined = True
            return disparity
        return self._matcher().refine(left, right, disparity, self.cfg.refine_window_px)

    def insert(self, kf: Keyframe) -> None:
        """The keyframe's cloud from its rectified left image and disparity (SGBM here when the
        tracker computed none, as keypoint stereo does), refined with its right image."""
        if kf.image_left is None:
            raise ValueError(f"keyframe {kf.id} carries no image: MapFusion needs image_left (and a disparity)")
        disp = self._disparity(kf.image_left, kf.image_right, kf.disparity, f"keyframe {kf.id}")
        if self.cfg.fusion_views == 0:
            self.builder.add(kf.id, keyframe_cloud(kf.image_left, disp, self.camera, self.cfg))
            return
        self._window.append(_Entry(kf.id, None, depth_view(kf.image_left, disp, kf.T_w_c, self.camera, self.cfg)))
        self._build_ready(final=False)

    def insert_view(self, view: MapView) -> None:
        """A map view's cloud (SGBM on its pair), kept with its reference keyframe, which must have
        been inserted before it."""
        if view.image_left is None or view.image_right is None:
            raise ValueError(f"map view of frame {view.frame_index} carries no stereo pair")
        disp = self._disparity(view.image_left, view.image_right, None, f"map view of frame {view.frame_index}")
        if self.cfg.fusion_views == 0:
            self.builder.add_view(view.ref_kf_id, view.T_kf_c,
                                  keyframe_cloud(view.image_left, disp, self.camera, self._view_cfg))
            return
        self._window.append(_Entry(view.ref_kf_id, np.asarray(view.T_kf_c, float).copy(),
                                   depth_view(view.image_left, disp, view.T_w_c, self.camera, self.cfg)))
        self._build_ready(final=False)

    def _build_ready(self, final: bool) -> None:
        """Make the clouds of the views whose window is complete (all pending ones when `final`)."""
        W = self.cfg.fusion_views
        kf_at = [i for i, e in enumerate(self._window) if e.T_kf_c is None]   # window indices of the keyframes
        while self._next < len(self._window):
            i = self._next
            before = [j for j in kf_at if j < i][-W:]
            after = [j for j in kf_at if j > i][:W]
            if not final and len(after) < W:
                break
            e = self._window[i]
            cloud = fused_keyframe_cloud(e.view, [self._window[j].view for j in before + after], self.camera,
                                         self.cfg if e.T_kf_c is None else self._view_cfg)
            if e.T_kf_c is None:
                self.builder.add(e.kf_id, cloud)
            else:
                self.builder.add_view(e.kf_id, e.T_kf_c, cloud)
            e.view.image = None                        # built: only a keyframe's disparity serves later views
            self._next += 1
        # keep the W keyframes before the next view to build (a built map view serves no one)
        pending_kf_before = [j for j in kf_at if j < self._next][-W:]
        keep = [j for j in range(len(self._window)) if j >= self._next or j in pending_kf_before]
        self._window = [self._window[j] for j in keep]
        self._next = sum(1 for j in keep if j < self._next)

    def fuse(self, kf_poses: dict[int, np.ndarray]) -> o3d.geometry.PointCloud:
        """The map with these keyframe poses (T_w_c of each keyframe id)."""
        self._build_ready(final=True)
        return self.builder.fuse(kf_poses)

    def accumulate(self, kf_poses: dict[int, np.ndarray]) -> VoxelAccumulator:
        """Every keyframe cloud (the pending ones built now) with these poses in a voxel
        accumulator, to which other clouds (LiDAR sweeps) can be added before `finish_map`."""
        self._build_ready(final=True)
        return self.builder.accumulate(kf_poses)
