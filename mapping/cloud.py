"""Per-keyframe dense clouds: confident stereo-disparity pixels back-projected into the keyframe frame.

A keyframe's cloud stays in its own (left rectified camera) frame; fusion moves it into the
world with the final poses, so bundle adjustment and loop closures re-shape the map without
re-reading images (DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from frontend.geometry import back_project, inv_T
from frontend.types import DenseCloud, StereoCamera
from mapping.config import MappingConfig
from mapping.fusion_kernels import add_agreeing_view
from mapping.voxel import voxel_downsample

_TEXTURE_WINDOW = 5  # pixels, side of the window of the local grey-level std
_DZ_REL = 1e-3       # relative depth step of the numerical derivative of a neighbour's disparity


def empty_cloud() -> DenseCloud:
    return DenseCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8))


def to_o3d(points: np.ndarray, colors: np.ndarray | None = None) -> o3d.geometry.PointCloud:
    """(N,3) points and optional (N,3) uint8 RGB (or float in [0,1]) to an Open3D cloud."""
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if colors is not None and len(colors):
        c = np.asarray(colors)
        c = c.astype(np.float64) / 255.0 if c.dtype == np.uint8 else c.astype(np.float64)
        pcd.colors = o3d.utility.Vector3dVector(c.reshape(-1, 3))
    return pcd


def from_o3d(pcd: o3d.geometry.PointCloud) -> tuple[np.ndarray, np.ndarray]:
    """Open3D cloud to ((N,3) float32 points, (N,3) uint8 RGB); grey 128 where it has no colours."""
    pts = np.asarray(pcd.points, dtype=np.float32)
    if pcd.has_colors():
        col = np.clip(np.rint(np.asarray(pcd.colors) * 255.0), 0, 255).astype(np.uint8)
    else:
        col = np.full((len(pts), 3), 128, np.uint8)
    return pts, col


def cap_points(points: np.ndarray, colors: np.ndarray, max_points: int | None,
               seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Keep at most `max_points` (a deterministic uniform random subset, original order kept)."""
    if max_points is None or len(points) <= max_points:
        return points, colors
    keep = np.sort(np.random.default_rng(seed).choice(len(points), size=max_points, replace=False))
    return points[keep], colors[keep]


def _grey(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        return img.astype(np.float32)
    return img.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)


def _local_std(grey: np.ndarray, k: int = _TEXTURE_WINDOW) -> np.ndarray:
    m = cv2.blur(grey, (k, k), borderType=cv2.BORDER_REFLECT)
    m2 = cv2.blur(grey * grey, (k, k), borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def _disparity_step(disp: np.ndarray) -> np.ndarray:
    """Largest |disparity difference| to the 4 neighbours (NaN neighbours ignored), HxW."""
    step = np.zeros(disp.shape, np.float32)
    for axis in (0, 1):
        d = np.abs(np.diff(disp, axis=axis))
        d = np.nan_to_num(d, nan=0.0)
        if axis == 0:
            step[1:, :] = np.maximum(step[1:, :], d)
            step[:-1, :] = np.maximum(step[:-1, :], d)
        else:
            step[:, 1:] = np.maximum(step[:, 1:], d)
            step[:, :-1] = np.maximum(step[:, :-1], d)
    return step


def _left_right_consistent(disp: np.ndarray, disp_right: np.ndarray, max_diff: float) -> np.ndarray:
    """Left pixel (u, v) with disparity d is kept where the right disparity at (u - d, v) agrees."""
    h, w = disp.shape
    v, u = np.mgrid[0:h, 0:w]
    ur = np.rint(u - np.nan_to_num(disp, nan=-1e6)).astype(np.int64)
    inside = (ur >= 0) & (ur < w)
    dr = np.full(disp.shape, np.nan, np.float32)
    dr[inside] = disp_right[v[inside], ur[inside]]
    with np.errstate(invalid="ignore"):
        return inside & (np.abs(disp - dr) <= max_diff)


def effective_max_depth(camera: StereoCamera, cfg: MappingConfig, views: int | None = None) -> float:
    """Range of the keyframe clouds: `cfg.max_depth_m`, shortened to where the expected depth error
    of a map point reaches `cfg.max_depth_std_m`: z^2 * disparity_std_px / (fx * baseline) seen by
    one keyframe, that over sqrt(n) where n `views` agree on it (default 2 * fusion_views + 1, the
    most `fused_keyframe_cloud` can gather, at about the same distance).
    Use it as the evaluation range (`evaluate_map(max_range=...)`)."""
    z = cfg.max_depth_m
    if cfg.max_depth_std_m is not None:
        n = 2 * cfg.fusion_views + 1 if views is None else views
        z = min(z, float(np.sqrt(cfg.max_depth_std_m * np.sqrt(n) * camera.fx * camera.baseline
                                 / cfg.disparity_std_px)))
    return z


def confident_mask(disparity: np.ndarray, camera: StereoCamera, cfg: MappingConfig,
                   left: np.ndarray | None = None, disparity_right: np.ndarray | None = None, *,
                   max_depth: float | None = None) -> np.ndarray:
    """HxW bool: finite disparity >= min, depth in [min_depth, `max_depth` (default: the range of
    one keyframe alone, effective_max_depth with one view)], not at a depth edge, textured (when
    `left` is given) and left-right consistent (when `disparity_right` is given)."""
    disp = np.asarray(disparity, dtype=np.float32)
    z_max = effective_max_depth(camera, cfg, views=1) if max_depth is None else max_depth
    with np.errstate(invalid="ignore", divide="ignore"):
        valid = np.isfinite(disp) & (disp >= cfg.min_disparity_px)
        z = camera.fx * camera.baseline / np.where(valid, disp, np.nan)
        ok = valid & (z >= cfg.min_depth_m) & (z <= z_max)
    if cfg.max_disparity_step_px is not None:
        # steps over every valid disparity: a silhouette against background beyond the range is an edge too
        ok &= _disparity_step(np.where(valid, disp, np.nan)) <= cfg.max_disparity_step_px
    if left is not None and cfg.min_texture is not None and cfg.min_texture > 0:
        ok &= _local_std(_grey(left)) >= cfg.min_texture
    if disparity_right is not None:
        if disparity_right.shape != disp.shape:
            raise ValueError(f"right disparity {disparity_right.shape} and left {disp.shape} differ")
        ok &= _left_right_consistent(disp, np.asarray(disparity_right, np.float32), cfg.lr_max_diff_px)
    return ok


def keyframe_cloud(left_rgb: np.ndarray, disparity: np.ndarray, camera: StereoCamera, cfg: MappingConfig,
                   *, disparity_right: np.ndarray | None = None) -> DenseCloud:
    """Dense coloured cloud of one keyframe in its left rectified camera frame.

    `left_rgb` HxWx3 uint8 (or HxW grey) rectified left image, `disparity` HxW float32 left
    disparity in pixels (NaN = invalid), `disparity_right` optional right-image disparity for a
    left-right check. Confident pixels (see `confident_mask`) on a `cfg.pixel_stride` grid are
    back-projected with z = fx * baseline / d (up to `effective_max_depth`), voxelised at `cfg.keyframe_voxel_size` and capped at
    `cfg.max_points_per_keyframe` points. Returns float32 points and uint8 RGB.
    """
    disp = np.asarray(disparity, dtype=np.float32)
    if disp.ndim != 2:
        raise ValueError(f"disparity must be HxW, got shape {disp.shape}")
    img = np.asarray(left_rgb)
    if img.shape[:2] != disp.shape:
        raise ValueError(f"image {img.shape[:2]} and disparity {disp.shape} sizes differ")
    ok = confident_mask(disp, camera, cfg, left=img, disparity_right=disparity_right)
    s = cfg.pixel_stride
    grid = np.zeros_like(ok)
    grid[s // 2::s, s // 2::s] = True
    v, u = np.nonzero(ok & grid)
    if len(u) == 0:
        return empty_cloud()
    d = disp[v, u].astype(np.float64)
    z = camera.fx * camera.baseline / d
    pts = back_project(camera.K, np.stack([u, v], axis=1).astype(np.float64), z)
    if img.ndim == 2:
        col = np.repeat(img[v, u][:, None], 3, axis=1)
    else:
        col = img[v, u, :3]
    col = col.astype(np.uint8)
    pts, col = voxel_downsample(pts, col, cfg.keyframe_voxel_size)
    pts, col = cap_points(pts, col, cfg.max_points_per_keyframe)
    return DenseCloud(np.ascontiguousarray(pts, np.float32), np.ascontiguousarray(col, np.uint8))


@dataclass
class DepthView:
    """One keyframe's confident disparity (HxW float32, NaN elsewhere, no range cut), its left image
    (for the colours) and its pose T_w_c at insertion (odometry: only poses relative to its
    neighbours are used, and those are accurate over a few keyframes)."""

    T_w_c: np.ndarray
    disparity: np.ndarray
    image: np.ndarray | None = None


def depth_view(left_rgb: np.ndarray, disparity: np.ndarray, T_w_c: np.ndarray, camera: StereoCamera,
               cfg: MappingConfig, keep_image: bool = True) -> DepthView:
    """The DepthView of a keyframe: its disparity where `confident_mask` holds up to `cfg.max_depth_m`."""
    disp = np.asarray(disparity, dtype=np.float32)
    ok = confident_mask(disp, camera, cfg, left=left_rgb, max_depth=cfg.max_depth_m)
    return DepthView(np.asarray(T_w_c, float).copy(), np.where(ok, disp, np.float32(np.nan)).astype(np.float32),
                     np.asarray(left_rgb) if keep_image else None)


def fused_keyframe_cloud(ref: DepthView, neighbours: list[DepthView], camera: StereoCamera,
                         cfg: MappingConfig) -> DenseCloud:
    """The cloud of keyframe `ref` (its frame) with each pixel's depth fused over the neighbouring
    keyframes that agree on it: the range model of the map.

    Each confident pixel on the `cfg.pixel_stride` grid is a point on its ray at z = fx * b / d.
    A neighbour agrees where its (bilinear) disparity at the point's projection differs from the
    predicted one by at most `cfg.fusion_max_disparity_diff_px`. With the same disparity noise
    `cfg.disparity_std_px` in every view, the depth on the ray is the least-squares fit of all
    agreeing disparities (one Gauss-Newton step from the reference's own), and its expected error
    is disparity_std / sqrt(sum g_j^2), g_j the change of view j's disparity per metre of depth:
    z^2 * disparity_std / (fx * b) for the reference alone, about that over sqrt(n) for n views at a
    similar distance. A pixel enters the map when that error is at most `cfg.max_depth_std_m`
    (always, when None) and its depth within [min_depth_m, max_depth_m]; far surfaces enter when
    enough keyframes agree, near ones gain accuracy. With no neighbours this is `keyframe_cloud`'s
    rule. Points are voxelised at `cfg.keyframe_voxel_size` and capped like `keyframe_cloud`'s."""
    disp = ref.disparity
    s = cfg.pixel_stride
    grid = np.zeros(disp.shape, bool)
    grid[s // 2::s, s // 2::s] = True
    v, u = np.nonzero(np.isfinite(disp) & grid)
    if len(u) == 0:
        return empty_cloud()
    fb = camera.fx * camera.baseline
    z = fb / disp[v, u].astype(np.float64)
    uv = np.stack([u, v], axis=1).astype(np.float64)
    X = back_project(camera.K, uv, z)
    g_ref = -fb / (z * z)
    S, num = g_ref * g_ref, np.zeros(len(z))
    for view in neighbours:        # S += g^2, num += g r where the view agrees (mapping.fusion_kernels)
        add_agreeing_view(X, inv_T(view.T_w_c) @ ref.T_w_c, view.disparity, camera.fx, camera.fy, camera.cx,
                          camera.cy, fb, cfg.min_depth_m, _DZ_REL, cfg.fusion_max_disparity_diff_px, S, num)
    z_f = z + num / S
    ok = (z_f >= cfg.min_depth_m) & (z_f <= cfg.max_depth_m)
    if cfg.max_depth_std_m is not None:
        ok &= cfg.disparity_std_px / np.sqrt(S) <= cfg.max_depth_std_m
    pts = back_project(camera.K, uv[ok], z_f[ok])
    img = np.asarray(ref.image)
    col = (np.repeat(img[v[ok], u[ok]][:, None], 3, axis=1) if img.ndim == 2 else img[v[ok], u[ok], :3]).astype(np.uint8)
    pts, col = voxel_downsample(pts, col, cfg.keyframe_voxel_size)
    pts, col = cap_points(pts, col, cfg.max_points_per_keyframe)
    return DenseCloud(np.ascontiguousarray(pts, np.float32), np.ascontiguousarray(col, np.uint8))
