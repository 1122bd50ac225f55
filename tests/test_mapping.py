"""Mapping: keyframe clouds from disparity, fusion with poses, PLY/bag outputs, map-vs-scan metrics, map-eval CLI."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from frontend.geometry import inv_T, make_T, transform_points
from frontend.types import DenseCloud, StereoCamera
from mapping.cloud import keyframe_cloud
from mapping.config import MappingConfig
from mapping.evaluate import evaluate_map
from mapping.fusion import MapBuilder, MapFileError, read_ply, write_ply
from scipy.spatial.transform import Rotation

CAM = StereoCamera(fx=200.0, fy=200.0, cx=119.5, cy=74.5, baseline=0.25, width=240, height=150)


def _textured(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (CAM.height, CAM.width, 3), dtype=np.uint8)


def _nn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each row of a to the nearest row of b."""
    return cKDTree(b).query(a, k=1)[0]


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return Rotation.from_euler("xyz", [rx, ry, rz], degrees=True).as_matrix()


# --- keyframe clouds ----------------------------------------------------------------------------

def test_keyframe_cloud_of_a_fronto_parallel_plane_lies_at_its_depth():
    z0 = 4.0
    disp = np.full((CAM.height, CAM.width), CAM.fx * CAM.baseline / z0, np.float32)
    cfg = MappingConfig(pixel_stride=2, keyframe_voxel_size=0.05, max_points_per_keyframe=None)
    c = keyframe_cloud(_textured(), disp, CAM, cfg)
    assert c.points_c.dtype == np.float32 and c.colors.dtype == np.uint8
    assert c.points_c.shape == c.colors.shape and len(c.points_c) > 1000
    np.testing.assert_allclose(c.points_c[:, 2], z0, atol=1e-5)
    # the points cover the image's footprint at that depth (within a voxel), nothing outside it
    x_lo, x_hi = (0 - CAM.cx) / CAM.fx * z0, (CAM.width - 1 - CAM.cx) / CAM.fx * z0
    y_lo, y_hi = (0 - CAM.cy) / CAM.fy * z0, (CAM.height - 1 - CAM.cy) / CAM.fy * z0
    x, y = c.points_c[:, 0], c.points_c[:, 1]
    assert x.min() >= x_lo - 1e-4 and x.max() <= x_hi + 1e-4 and y.min() >= y_lo - 1e-4 and y.max() <= y_hi + 1e-4
    assert x.min() < x_lo + 0.05 and x.max() > x_hi - 0.05 and y.min() < y_lo + 0.05 and y.max() > y_hi - 0.05
    # voxelised: one point per cell of the 5 cm grid, fewer points than strided pixels
    keys = np.floor(c.points_c / 0.05).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(keys) < (CAM.width // 2) * (CAM.height // 2)


def test_keyframe_cloud_keeps_only_confident_pixels_in_range():
    h, w = CAM.height, CAM.width
    d_near, d_far = CAM.fx * CAM.baseline / 3.0, CAM.fx * CAM.baseline / 30.0   # 3 m and 30 m
    disp = np.full((h, w), d_near, np.float32)
    disp[:, w // 2:] = d_far                       # right half beyond max_depth (12 m)
    disp[:20, :] = np.nan                          # invalid rows
    img = _textured()
    img[h - 40:, :] = 90                           # untextured bottom band
    cfg = MappingConfig(max_depth_m=12.0, pixel_stride=1, keyframe_voxel_size=0.01, max_points_per_keyframe=None)
    c = keyframe_cloud(img, disp, CAM, cfg)
    u = c.points_c[:, 0] / c.points_c[:, 2] * CAM.fx + CAM.cx
    v = c.points_c[:, 1] / c.points_c[:, 2] * CAM.fy + CAM.cy
    np.testing.assert_allclose(c.points_c[:, 2], 3.0, atol=1e-5)       # no 30 m points
    assert u.max() < w // 2 and v.min() >= 20 - 0.5                      # only the near, valid part
    assert v.max() < h - 40 + 2.5                                         # not the flat band (5x5 window)
    assert len(c.points_c) >= (w // 2) * (h - 60)                        # 1.5 cm pixels > 1 cm voxels: all kept


def test_keyframe_cloud_range_follows_the_expected_depth_error():
    from mapping.cloud import effective_max_depth

    # one keyframe alone (tests/test_map_range.py: the range of depths fused over several)
    cfg = MappingConfig(max_depth_m=12.0, max_depth_std_m=0.2, disparity_std_px=0.25, fusion_views=0)
    z_max = effective_max_depth(CAM, cfg)                          # sqrt(0.2 * 200 * 0.25 / 0.25)
    assert z_max == pytest.approx(np.sqrt(0.2 * CAM.fx * CAM.baseline / 0.25))
    assert effective_max_depth(CAM, cfg.model_copy(update={"max_depth_std_m": None})) == 12.0
    disp = np.full((CAM.height, CAM.width), CAM.fx * CAM.baseline / (z_max + 0.5), np.float32)
    assert len(keyframe_cloud(_textured(), disp, CAM, cfg).points_c) == 0
    assert len(keyframe_cloud(_textured(), disp, CAM, cfg.model_copy(update={"max_depth_std_m": None})).points_c) > 0
    # keyframe_cloud is the single-keyframe rule whatever fusion_views says
    assert len(keyframe_cloud(_textured(), disp, CAM, cfg.model_copy(update={"fusion_views": 8})).points_c) == 0


def test_keyframe_cloud_drops_depth_edges_and_left_right_outliers():
    h, w = CAM.height, CAM.width
    d1, d2 = CAM.fx * CAM.baseline / 3.0, CAM.fx * CAM.baseline / 6.0
    disp = np.full((h, w), d2, np.float32)
    disp[:, : w // 2] = d1                         # a step at the middle column
    cfg = MappingConfig(pixel_stride=1, keyframe_voxel_size=0.005, max_points_per_keyframe=None,
                        max_disparity_step_px=1.5, max_depth_std_m=None)
    c = keyframe_cloud(_textured(), disp, CAM, cfg)
    u = np.rint(c.points_c[:, 0] / c.points_c[:, 2] * CAM.fx + CAM.cx)
    assert not np.isin(u, [w // 2 - 1, w // 2]).any()                  # the two edge columns are gone
    assert set(np.round(c.points_c[:, 2], 4)) == {3.0, 6.0}             # no flying points in between
    # the far side beyond the range (6 m > one keyframe's 5.5 m at 0.15 m): still an edge
    c_near = keyframe_cloud(_textured(), disp, CAM, cfg.model_copy(update={"max_depth_std_m": 0.15}))
    u = np.rint(c_near.points_c[:, 0] / c_near.points_c[:, 2] * CAM.fx + CAM.cx)
    assert set(np.round(c_near.points_c[:, 2], 4)) == {3.0} and not np.isin(u, [w // 2 - 1]).any()
    # left-right check: a right disparity that agrees on the top half only
    disp_plane = np.full((h, w), d1, np.float32)
    disp_right = disp_plane.copy()
    disp_right[h // 2:] += 5.0
    c2 = keyframe_cloud(_textured(), disp_plane, CAM, cfg, disparity_right=disp_right)
    v2 = c2.points_c[:, 1] / c2.points_c[:, 2] * CAM.fy + CAM.cy
    assert len(c2.points_c) > 0 and v2.max() < h // 2


def test_keyframe_cloud_colours_come_from_the_left_image():
    img = np.zeros((CAM.height, CAM.width, 3), np.uint8)
    rng = np.random.default_rng(1)
    img[: CAM.height // 2] = (200, 20, 20)
    img[CAM.height // 2:] = (20, 20, 200)
    img = np.clip(img.astype(int) + rng.integers(-10, 11, img.shape), 0, 255).astype(np.uint8)  # texture
    disp = np.full((CAM.height, CAM.width), CAM.fx * CAM.baseline / 4.0, np.float32)
    c = keyframe_cloud(img, disp, CAM, MappingConfig(min_texture=1.0, max_points_per_keyframe=None))
    top = c.points_c[:, 1] < -0.1
    bottom = c.points_c[:, 1] > 0.1
    assert (c.colors[top, 0] > 150).all() and (c.colors[top, 2] < 50).all()
    assert (c.colors[bottom, 2] > 150).all() and (c.colors[bottom, 0] < 50).all()


# --- voxel grid ---------------------------------------------------------------------------------

def test_voxel_grid_averages_per_cell_and_streams_exactly():
    from mapping.voxel import VoxelAccumulator, voxel_downsample

    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.04, 0.02], [0.06, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    col = np.array([[0, 0, 0], [100, 50, 255], [7, 7, 7], [1, 2, 3]], np.uint8)
    p, c = voxel_downsample(pts, col, 0.05)
    order = np.argsort(p[:, 0])
    np.testing.assert_allclose(p[order], [[-0.01, 0, 0], [0.02, 0.025, 0.015], [0.06, 0, 0]], atol=1e-7)
    np.testing.assert_array_equal(c[order], [[1, 2, 3], [50, 25, 128], [7, 7, 7]])
    rng = np.random.default_rng(0)
    many = rng.uniform(-3, 3, (30000, 3))
    mcol = rng.integers(0, 256, (30000, 3), dtype=np.uint8)
    once = voxel_downsample(many, mcol, 0.2)
    acc = VoxelAccumulator(0.2)
    for part in np.array_split(np.arange(30000), 7):
        acc.add(many[part], mcol[part])
    streamed = acc.result()
    np.testing.assert_allclose(streamed[0], once[0], atol=1e-6)
    assert np.abs(streamed[1].astype(int) - once[1].astype(int)).max() <= 1 and streamed[2].sum() == 30000


# --- fusion ---------------------------------------------------------------------------------------

def _grid_cloud(n: int, spacing: float, z: float, color) -> DenseCloud:
    g = (np.arange(n) - n / 2) * spacing
    x, y = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1).astype(np.float32)
    return DenseCloud(pts, np.tile(np.array(color, np.uint8), (len(pts), 1)))


def test_fusing_two_known_clouds_with_known_poses():
    a = _grid_cloud(20, 0.1, 3.0, (255, 0, 0))
    b = _grid_cloud(15, 0.1, 5.0, (0, 0, 255))
    T_a = make_T(_rot(5, -10, 30), [1.0, 2.0, 0.5])
    T_b = make_T(_rot(-20, 40, 0), [-3.0, 0.0, 1.0])
    mb = MapBuilder(MappingConfig(voxel_size=0.05, outlier_removal="none"))
    mb.add(7, a)
    mb.add(9, b)
    pcd = mb.fuse({7: T_a, 9: T_b})
    got = np.asarray(pcd.points)
    col = np.asarray(pcd.colors)
    exp = np.concatenate([transform_points(T_a, a.points_c), transform_points(T_b, b.points_c)])
    exp_col = np.concatenate([a.colors, b.colors]) / 255.0
    # spacing 0.1 m > voxel diagonal: every point keeps its own voxel, so the map is exactly the union
    assert len(got) == len(exp)
    d, j = cKDTree(got).query(exp, k=1)
    assert d.max() < 1e-5
    np.testing.assert_allclose(col[j], exp_col, atol=1e-6)
    assert mb.stats.n_keyframes == 2 and mb.stats.n_input_points == len(exp)


def test_fusion_merges_overlapping_views_and_follows_new_poses():
    # the same wall seen from two keyframes 1 m apart: fused once, at voxel resolution
    wall_w = _grid_cloud(60, 0.01, 0.025, (128, 128, 128)).points_c      # 0.6 m square, 1 cm grid, mid-voxel
    T1 = make_T(np.eye(3), [0.0, 0.0, -4.0])
    T2 = make_T(_rot(0, 10, 0), [1.0, 0.0, -4.0])
    col = np.full((len(wall_w), 3), 128, np.uint8)
    c1 = DenseCloud(transform_points(inv_T(T1), wall_w).astype(np.float32), col)
    c2 = DenseCloud(transform_points(inv_T(T2), wall_w).astype(np.float32), col)
    cfg = MappingConfig(voxel_size=0.05, outlier_removal="none", max_points_per_keyframe=None)
    mb = MapBuilder(cfg)
    mb.add(0, c1)
    mb.add(1, c2)
    fused = np.asarray(mb.fuse({0: T1, 1: T2}).points)
    assert len(fused) <= (0.6 / 0.05 + 1) ** 2 * 1.2                  # one point per voxel, not two copies
    assert _nn(fused, wall_w).max() < 0.05 * np.sqrt(3)
    assert _nn(wall_w, fused).max() < 0.05 * np.sqrt(3)
    # chunked fusion (bounded memory) gives the same map within a voxel
    mb.cfg = cfg.model_copy(update={"fusion_chunk_points": 1000})
    chunked = np.asarray(mb.fuse({0: T1, 1: T2}).points)
    assert _nn(chunked, fused).max() < 0.05 * np.sqrt(3) and _nn(fused, chunked).max() < 0.05 * np.sqrt(3)
    # a corrected pose (loop closure) moves that keyframe's points; a keyframe without pose is left out
    shift = make_T(np.eye(3), [0.0, 0.0, 2.0])
    moved = np.asarray(mb.fuse({1: shift @ T2}).points)
    assert mb.stats.n_skipped == 1
    assert _nn(moved, wall_w + [0, 0, 2.0]).max() < 0.05 * np.sqrt(3)


def test_outlier_removal_drops_isolated_points():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 2, (20000, 2)), np.zeros(20000)]
    far = np.array([[1.0, 1.0, 3.0], [5.0, 5.0, 5.0], [-2.0, 1.0, 1.0]])
    cloud = DenseCloud(np.r_[plane, far].astype(np.float32), np.full((20003, 3), 100, np.uint8))
    for method in ("statistical", "radius"):
        mb = MapBuilder(MappingConfig(outlier_removal=method, max_points_per_keyframe=None))
        mb.add(0, cloud)
        pts = np.asarray(mb.fuse({0: np.eye(4)}).points)
        assert _nn(far, pts).min() > 0.5, method                        # the isolated points are gone
        assert len(pts) > 0.9 * (2 / 0.05) ** 2, method                 # the plane stays


def test_normals_face_the_camera():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-1, 1, (5000, 2)), np.full(5000, 3.0)].astype(np.float32)  # z = 3 in front of the camera
    mb = MapBuilder(MappingConfig(estimate_normals=True, outlier_removal="none"))
    mb.add(0, DenseCloud(plane, np.zeros((5000, 3), np.uint8)))
    pcd = mb.fuse({0: np.eye(4)})
    n = np.asarray(pcd.normals)
    assert pcd.has_normals() and (n[:, 2] < -0.99).all()


def test_builder_memory_is_bounded_per_keyframe():
    cfg = MappingConfig(max_points_per_keyframe=1000)
    mb = MapBuilder(cfg)
    big = DenseCloud(np.random.default_rng(0).normal(size=(5000, 3)).astype(np.float32), np.zeros((5000, 3), np.uint8))
    mb.add(0, big)
    mb.add(1, big)
    assert mb.n_points == 2000 and mb.nbytes == 2000 * 15


# --- PLY ------------------------------------------------------------------------------------------

def test_ply_is_written_atomically_with_colours(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-5, 5, (3000, 3))
    col = rng.integers(0, 256, (3000, 3), dtype=np.uint8)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(col / 255.0)
    out = tmp_path / "run" / "map.ply"
    write_ply(out, pcd)
    assert sorted(p.name for p in out.parent.iterdir()) == ["map.ply"]      # no temp files left
    assert out.read_bytes().startswith(b"ply\nformat binary_little_endian")
    back = o3d.io.read_point_cloud(str(out))
    assert back.has_colors() and len(back.points) == 3000
    np.testing.assert_allclose(np.asarray(back.points), pts, atol=1e-9)
    np.testing.assert_array_equal(np.rint(np.asarray(back.colors) * 255).astype(np.uint8), col)
    # an empty map is still a valid PLY, which read_ply reports as empty
    write_ply(tmp_path / "empty.ply", o3d.geometry.PointCloud())
    assert len(read_ply(tmp_path / "empty.ply", allow_empty=True).points) == 0
    with pytest.raises(MapFileError, match="empty.ply"):
        read_ply(tmp_path / "empty.ply")


def test_failed_ply_write_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(o3d.io, "write_point_cloud", lambda *a, **k: False)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.zeros((5, 3))))
    with pytest.raises(OSError):
        write_ply(tmp_path / "map.ply", pcd)
    assert list(tmp_path.iterdir()) == []


# --- map vs ground-truth scan ------------------------------------------------------------------

def _scene(n: int, seed: int) -> np.ndarray:
    """Points sampled on a ground plane, two walls and a trunk: constrains all six ICP degrees of freedom."""
    rng = np.random.default_rng(seed)
    k = n // 4
    ground = np.c_[rng.uniform(0, 4, (k, 2)), np.zeros(k)]
    wall_x = np.c_[np.full(k, 4.0), rng.uniform(0, 4, k), rng.uniform(0, 2, k)]
    wall_y = np.c_[rng.uniform(0, 4, k), np.full(k, 4.0), rng.uniform(0, 2, k)]
    a = rng.uniform(0, 2 * np.pi, k)
    trunk = np.c_[1.5 + 0.2 * np.cos(a), 2.0 + 0.2 * np.sin(a), rng.uniform(0, 2, k)]
    return np.concatenate([ground, wall_x, wall_y, trunk])


def test_map_against_itself_has_zero_error_and_full_fscore():
    pts = _scene(8000, 0)
    m = evaluate_map(pts, pts)
    assert m.accuracy_mean == 0 and m.accuracy_p90 == 0 and m.completeness_mean == 0 and m.chamfer == 0
    assert m.fscore == {"5": 1.0, "10": 1.0, "20": 1.0}
    assert m.n_map == m.n_gt == m.n_gt_observed == 8000


def test_map_shifted_by_10cm():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(0, 5, (40000, 2)), np.zeros(40000)]   # dense plane, ~2.5 cm spacing
    m = evaluate_map(ground + [0, 0, 0.10], ground)
    assert abs(m.accuracy_mean - 0.10) < 0.01 and abs(m.accuracy_median - 0.10) < 0.01
    assert abs(m.completeness_median - 0.10) < 0.01
    assert m.fscore["5"] < 0.01 and m.precision["5"] == 0.0
    assert m.fscore["20"] == 1.0
    assert abs(m.chamfer - 0.10) < 0.01


def test_T_gt_world_brings_the_map_into_the_scan_frame():
    gt = _scene(4000, 1)
    T_gt_world = make_T(_rot(0, 0, 80), [-103.0, -106.1, -2.95])
    map_w = transform_points(inv_T(T_gt_world), gt)
    assert evaluate_map(map_w, gt).accuracy_median > 50
    m = evaluate_map(map_w, gt, T_gt_world=T_gt_world)
    assert m.accuracy_p90 < 1e-6 and m.fscore["5"] == 1.0


def test_completeness_counts_only_the_observed_region():
    rng = np.random.default_rng(0)
    near = np.c_[rng.uniform(0, 10, (20000, 2)), np.zeros(20000)]
    far = np.c_[rng.uniform(60, 70, (20000, 2)), np.zeros(20000)]       # a part of the scan nobody visited
    gt = np.concatenate([near, far])
    traj = np.c_[np.linspace(0, 10, 20), np.full(20, 5.0), np.full(20, 1.5)]
    whole = evaluate_map(near, gt)
    cropped = evaluate_map(near, gt, observed_positions=traj, max_range=15.0)
    assert whole.recall["10"] == pytest.approx(0.5, abs=0.01)
    assert cropped.n_gt_observed == 20000 and cropped.recall["10"] == 1.0 and cropped.fscore["10"] == 1.0
    assert cropped.accuracy_mean == 0.0


def _corridor(spacing: float = 0.05) -> np.ndarray:
    """A z-up world: ground z = 0 over x in [-6, 14], y in [-4, 4], and a wall x = 5, |y| <= 1, z <= 2."""
    gx, gy = np.meshgrid(np.arange(-6, 14, spacing), np.arange(-4, 4, spacing))
    wy, wz = np.meshgrid(np.arange(-1, 1, spacing), np.arange(0, 2, spacing))
    return np.concatenate([np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)],
                           np.c_[np.full(wy.size, 5.0), wy.ravel(), wz.ravel()]])


# a camera 1 m above the ground at the origin looking along +x (OpenCV axes: z forward, y down)
T_W_CAM = make_T(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]), [0.0, 0.0, 1.0])


def _quad_mesh(quads) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, triangles) of planar quads given by their four corners in order, two triangles each."""
    V = np.array([v for q in quads for v in q], float)
    F = np.array([f for i in range(len(quads)) for f in ((4 * i, 4 * i + 1, 4 * i + 2), (4 * i, 4 * i + 2, 4 * i + 3))])
    return V, F


def test_raycast_visibility_is_exact_behind_a_thin_post():
    """The corridor as triangles with a post 10 cm wide at x = 3 (under 2 px at 1/4 scale from 3 m):
    ray-cast against the mesh, every scan point is seen exactly when the geometry says it is."""
    from mapping.evaluate import MeshSurface, raycast_visibility_mask

    quads = [[(-6, -4, 0), (14, -4, 0), (14, 4, 0), (-6, 4, 0)],           # ground
             [(5, -1, 0), (5, 1, 0), (5, 1, 2), (5, -1, 2)],               # wall
             [(3, -0.05, 0), (3, 0.05, 0), (3, 0.05, 2), (3, -0.05, 2)]]   # post
    V, F = _quad_mesh(quads)
    py, pz = np.meshgrid(np.arange(-0.04, 0.05, 0.02), np.arange(0.05, 2, 0.05))
    gt = np.concatenate([_corridor(), np.c_[np.full(py.size, 3.0), py.ravel(), pz.ravel()]])
    vis = raycast_visibility_mask(gt, T_W_CAM[None], CAM, 12.0, MeshSurface((V, F)))

    x, y, z = gt.T
    pc = transform_points(inv_T(T_W_CAM), gt)
    u, v = CAM.fx * pc[:, 0] / pc[:, 2] + CAM.cx, CAM.fy * pc[:, 1] / pc[:, 2] + CAM.cy
    in_view = (pc[:, 2] > 0.2) & (u >= -0.5) & (u < CAM.width - 0.5) & (v >= -0.5) & (v < CAM.height - 0.5) & \
        (np.linalg.norm(gt - T_W_CAM[:3, 3], axis=1) <= 12.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        # where the ray from the camera (0, 0, 1) crosses the planes x = 5 and x = 3
        y5, z5, y3 = y * 5 / x, 1 + (z - 1) * 5 / x, y * 3 / x
        behind_wall = (x > 5) & (np.abs(y5) < 1) & (z5 < 2)
        behind_post = (x > 3) & (np.abs(y3) < 0.05)
        border = (np.abs(x - 5) < 0.02) | (np.abs(x - 3) < 0.02) | (np.abs(np.abs(y5) - 1) < 0.01) | \
            (np.abs(np.abs(y3) - 0.05) < 0.005) | (np.abs(u + 0.5) < 0.01) | (np.abs(u - CAM.width + 0.5) < 0.01) | \
            (np.abs(v + 0.5) < 0.01) | (np.abs(v - CAM.height + 0.5) < 0.01)
    expected = in_view & ~behind_wall & ~behind_post
    assert (behind_post & in_view & (x == 5.0)).sum() >= 60           # the wall has a post's shadow to find
    np.testing.assert_array_equal(vis[~border], expected[~border])
    # a perfect map of what was seen: full recall under the ray-cast crop, which evaluate_map takes with a mesh
    m = evaluate_map(gt[vis], gt, observed_poses=T_W_CAM[None], camera=CAM, max_range=12.0, gt_mesh=(V, F))
    assert m.crop == "raycast" and m.n_gt_observed == vis.sum() and m.recall["5"] == 1.0
    assert m.accuracy_median < 1e-4


def test_maps_compared_with_one_prepared_ground_truth_score_as_alone():
    """`ground_truth` once for several maps (the run's SLAM and odometry maps): each map's metrics
    are those of its own `evaluate_map` call on the scan; a GroundTruth with its own normals or
    mesh given again is refused."""
    from mapping.evaluate import ground_truth

    quads = [[(-6, -4, 0), (14, -4, 0), (14, 4, 0), (-6, 4, 0)], [(5, -1, 0), (5, 1, 0), (5, 1, 2), (5, -1, 2)]]
    V, F = _quad_mesh(quads)
    gt = _corridor()
    rng = np.random.default_rng(4)
    maps = [gt[::3] + rng.normal(0, 0.01, (len(gt[::3]), 3)), gt[1::2] + [0.0, 0.0, 0.03]]
    shared = ground_truth(gt, gt_mesh=(V, F))
    for P, T in zip(maps, (np.eye(4), make_T(np.eye(3), [0.0, 0.02, 0.0]))):
        kw = dict(T_gt_world=T, observed_poses=T_W_CAM[None], camera=CAM, max_range=12.0)
        alone = evaluate_map(P, gt, gt_mesh=(V, F), **kw).to_dict()
        assert evaluate_map(P, shared, **kw).to_dict() == alone
        assert alone["crop"] == "raycast" and alone["n_gt_observed"] > 100
    with pytest.raises(ValueError, match="GroundTruth carries its own"):
        evaluate_map(maps[0], shared, gt_mesh=(V, F))


def test_visibility_mask_keeps_what_a_camera_sees():
    from mapping.evaluate import visibility_mask

    gt = _corridor()
    vis = visibility_mask(gt, T_W_CAM[None], CAM, max_range=12.0)
    x, y, z = gt.T
    ground = z == 0
    def frac(sel):
        return vis[sel].mean()
    assert frac(ground & (x < -0.5)) == 0.0                                       # behind the camera
    assert frac(ground & (x > 3) & (x < 4.5) & (np.abs(y) < 0.5)) > 0.99          # in front of the wall
    assert frac((x == 5.0) & (z > 0.2)) > 0.99                                    # the wall's face
    # in the wall's shadow (but for the ground right behind its foot, which joins the wall within a pixel)
    assert frac(ground & (x > 5.5) & (x < 9) & (np.abs(y) < 0.5)) == 0.0
    assert frac(ground & (x > 6) & (x < 9) & (np.abs(y) > 2.5) & (np.abs(y) < 3.5)) > 0.95  # beside the shadow
    assert frac(np.linalg.norm(gt - T_W_CAM[:3, 3], axis=1) > 12.5) == 0.0        # out of range
    # the map of exactly what was seen scores full completeness under the visibility crop only
    m = evaluate_map(gt[vis], gt, observed_poses=T_W_CAM[None], camera=CAM, max_range=12.0)
    assert m.crop == "visibility" and m.n_gt_observed == vis.sum() and m.recall["5"] == 1.0
    m_dist = evaluate_map(gt[vis], gt, observed_poses=T_W_CAM[None], max_range=12.0)
    assert m_dist.crop == "distance" and m_dist.recall["5"] < 0.5


@pytest.mark.parametrize("method,cropped", [("point_to_point", False), ("point_to_plane", False),
                                            ("point_to_plane", True)])
def test_icp_recovers_a_small_known_offset(method, cropped):
    gt = _scene(40000, 2)
    truth = _scene(12000, 3)                                            # an independent sampling of the scene
    offset = make_T(_rot(0.5, -0.3, 1.0), [0.04, -0.03, 0.02])
    # cropped: the observed region covers only part of the map; ICP must still align against the whole scan
    crop = dict(observed_positions=np.array([[1.0, 1.0, 1.0]]), max_range=2.5) if cropped else {}
    m = evaluate_map(transform_points(offset, truth), gt, icp=True, icp_method=method, icp_max_distance=0.3, **crop)
    i = m.icp
    assert i is not None and i.method == method
    assert m.accuracy_mean < i.accuracy_mean_before and m.accuracy_median < 0.5 * i.accuracy_median_before
    assert i.rmse_after < i.rmse_before
    T_corr = np.asarray(i.T_correction)
    resid = T_corr @ offset                                              # identity when ICP undid the offset
    assert np.linalg.norm(resid[:3, 3]) < 0.01
    assert abs(i.correction_translation_m - np.linalg.norm((T_corr)[:3, 3])) < 1e-12
    assert m.fscore["5"] > 0.95 and i.fscore_before["5"] < m.fscore["5"]


def test_empty_map_scores_zero():
    m = evaluate_map(np.zeros((0, 3)), _scene(400, 0))
    assert m.n_map == 0 and m.fscore["10"] == 0.0 and m.recall["10"] == 0.0 and m.completeness_median == np.inf


def test_metrics_serialise_without_the_per_point_arrays():
    pts = _scene(800, 0)
    m = evaluate_map(pts + [0.01, 0, 0], pts)
    d = json.loads(json.dumps(m.to_dict()))
    assert "map_errors" not in d and d["fscore"]["5"] == 1.0 and len(m.map_errors) == 800
    assert "accuracy mean" in m.table()


# --- ROS bag --------------------------------------------------------------------------------------

def test_slam_bag_reads_back_with_paths_and_the_map(tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from mapping.lidar import pointcloud2_fields
    from forestslam.reporting.slambag import write_slam_bag

    def traj(n, dz):
        stamps = 100.0 + 0.1 * np.arange(n)
        poses = np.stack([make_T(_rot(0, 3 * k, 0), [0.2 * k, 0.0, dz]) for k in range(n)])
        return stamps, poses

    rng = np.random.default_rng(0)
    pts = rng.uniform(-10, 10, (1234, 3)).astype(np.float32)
    col = rng.integers(0, 256, (1234, 3), dtype=np.uint8)
    trajs = {"optimised": traj(20, 0.0), "odometry": traj(20, 0.5)}
    out = tmp_path / "slam.bag"
    counts = write_slam_bag(out, trajs, pts, col, path_snapshots=4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["slam.bag"]
    assert counts == {"/forest_slam/path_optimised": 4, "/forest_slam/path_odometry": 4, "/forest_slam/map": 1}

    ts = get_typestore(Stores.ROS1_NOETIC)
    with AnyReader([out], default_typestore=ts) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        assert types == {"/forest_slam/path_optimised": "nav_msgs/msg/Path",
                         "/forest_slam/path_odometry": "nav_msgs/msg/Path",
                         "/forest_slam/map": "sensor_msgs/msg/PointCloud2"}
        msgs: dict[str, list] = {}
        for c, t, raw in r.messages():
            msgs.setdefault(c.topic, []).append((t, r.deserialize(raw, c.msgtype)))
    paths = msgs["/forest_slam/path_optimised"]
    assert [len(m.poses) for _, m in paths] == [5, 10, 15, 20]          # growing, the last one complete
    last = paths[-1][1]
    got = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in last.poses])
    np.testing.assert_allclose(got, trajs["optimised"][1][:, :3, 3], atol=1e-9)
    q = last.poses[7].pose.orientation
    np.testing.assert_allclose(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(),
                               trajs["optimised"][1][7][:3, :3], atol=1e-9)
    assert last.header.frame_id == "world" and last.header.stamp.sec == 101
    (t_map, cloud), = msgs["/forest_slam/map"]
    assert cloud.width * cloud.height == 1234 and t_map == int(round(101.9 * 1e9))
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"] and cloud.point_step == 16
    xyz, extra = pointcloud2_fields(cloud)
    np.testing.assert_array_equal(xyz.astype(np.float32), pts)
    rgb = extra["rgb"].astype(np.float32).view(np.uint32)
    np.testing.assert_array_equal(np.stack([(rgb >> 16) & 255, (rgb >> 8) & 255, rgb & 255], 1), col)


def test_lidar_scan_becomes_a_camera_frame_cloud():
    from mapping.lidar import lidar_cloud

    pts_l = np.array([[5.0, 0.0, 0.0], [0.5, 0.0, 0.0], [50.0, 0.0, 0.0], [0.0, 8.0, 1.0]])
    T_cam_lidar = make_T(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float), [0.0, -0.1, 0.2])  # x fwd -> z fwd
    c = lidar_cloud(pts_l, T_cam_lidar, MappingConfig(lidar_min_range_m=1.0, lidar_max_range_m=30.0),
                    intensity=np.array([10.0, 1.0, 1.0, 20.0]))
    exp = transform_points(T_cam_lidar, pts_l[[0, 3]])
    assert len(c.points_c) == 2 and _nn(exp, c.points_c).max() < 1e-5
    assert np.isclose(c.points_c[:, 2], 5.2).any()


# --- pictures and CLI ----------------------------------------------------------------------------

def test_top_down_picture(tmp_path):
    from mapping.plots import plan_axes, top_down

    pts = _scene(2000, 0)
    traj = np.c_[np.linspace(0, 4, 10), np.full(10, 2.0), np.full(10, 1.0)]
    top_down(tmp_path / "map.png", pts, np.full((2000, 3), 90, np.uint8),
             {"optimised": traj, "odometry": traj + 0.1}, gt=traj - 0.1, up="z")
    assert (tmp_path / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plan_axes(pts, "-y")[:2] == (0, 2)                           # x right, z forward for y-down worlds
    flat = np.c_[np.random.default_rng(0).uniform(0, 10, (500, 2)), np.zeros(500)]
    assert plan_axes(flat[:, [0, 2, 1]], "auto")[4] == "-y"


def test_transform_files_in_text_matlab_yaml_and_json(tmp_path):
    from forestslam.commands.map_eval import read_transform
    from forestslam.errors import UserError

    T = make_T(_rot(1, 2, 93), [-103.0, -106.1, -2.95])
    rows = [" ".join(f"{x:.15g}" for x in r) for r in T]
    files = {"t.txt": "\n".join(rows), "t3x4.txt": "\n".join(rows[:3]),
             "t.m": "[" + "; ".join(rows) + "]", "t.yaml": f"T_gt_world: {T.tolist()}",
             "t.json": json.dumps({"T_1008_01_1018_00": T.tolist()})}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
        np.testing.assert_allclose(read_transform(tmp_path / name), T, atol=1e-12, err_msg=name)
    (tmp_path / "bad.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(UserError, match="bad.txt.*not a rotation"):
        read_transform(tmp_path / "bad.txt")


def _write_cloud(path, pts):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(np.full((len(pts), 3), 0.5))
    write_ply(path, pcd)


def test_map_eval_cli(tmp_path, capsys):
    from forestslam.cli import main
    from forestslam.datasets.trajectory import Trajectory

    gt = _scene(6000, 0)
    T_gt_world = make_T(_rot(0, 0, 90), [10.0, 0.0, 0.0])
    _write_cloud(tmp_path / "gt.ply", gt)
    _write_cloud(tmp_path / "map.ply", transform_points(inv_T(T_gt_world), gt[::2]) + [0.0, 0.0, 0.01])
    (tmp_path / "T.txt").write_text("\n".join(" ".join(f"{x:.12g}" for x in r) for r in T_gt_world) + "\n")
    cams = transform_points(inv_T(T_gt_world), np.c_[np.linspace(0, 4, 5), np.full(5, 2.0), np.full(5, 1.0)])
    Trajectory(np.arange(5.0), np.stack([make_T(np.eye(3), c) for c in cams])).write_tum(tmp_path / "traj.tum")
    rc = main(["map-eval", "--map", str(tmp_path / "map.ply"), "--gt", str(tmp_path / "gt.ply"),
               "--T-gt-world", str(tmp_path / "T.txt"), "--trajectory", str(tmp_path / "traj.tum"),
               "--icp", "--out", str(tmp_path / "ev")])
    assert rc == 0
    assert "accuracy mean" in capsys.readouterr().out
    d = json.loads((tmp_path / "ev" / "map_eval.json").read_text())
    assert d["accuracy_median"] < 0.005 and d["precision"]["5"] == 1.0 and d["icp"]["rmse_after"] < d["icp"]["rmse_before"]
    assert (tmp_path / "ev" / "map_error.png").read_bytes()[:4] == b"\x89PNG"


def test_map_eval_cli_visibility_crop(tmp_path):
    import yaml

    from forestslam.cli import main
    from forestslam.datasets.trajectory import Trajectory

    cam = dict(fx=CAM.fx, fy=CAM.fy, cx=CAM.cx, cy=CAM.cy, width=CAM.width, height=CAM.height)
    calib = {"calibration": {"left": cam, "right": cam,
                             "T_left_right": make_T(np.eye(3), [CAM.baseline, 0, 0]).tolist()}}
    (tmp_path / "calib.yaml").write_text(yaml.safe_dump(calib))
    Trajectory(np.array([0.0]), T_W_CAM[None], "left_camera").write_tum(tmp_path / "traj.tum")
    gt = _corridor(0.1)
    _write_cloud(tmp_path / "gt.ply", gt)
    from mapping.evaluate import visibility_mask

    seen = visibility_mask(gt, T_W_CAM[None], CAM, 12.0)
    _write_cloud(tmp_path / "map.ply", gt[seen])                      # a map of exactly what the camera saw
    base = ["map-eval", "--map", str(tmp_path / "map.ply"), "--gt", str(tmp_path / "gt.ply"), "--max-range", "12",
            "--trajectory", str(tmp_path / "traj.tum")]
    assert main(base + ["--out", str(tmp_path / "dist")]) == 0
    assert main(base + ["--calib", str(tmp_path / "calib.yaml"), "--out", str(tmp_path / "vis")]) == 0
    dist = json.loads((tmp_path / "dist" / "map_eval.json").read_text())
    vis = json.loads((tmp_path / "vis" / "map_eval.json").read_text())
    assert dist["crop"] == "distance" and vis["crop"] == "visibility"
    assert vis["n_gt_observed"] == seen.sum() < 0.5 * dist["n_gt_observed"]
    assert vis["recall"]["5"] == 1.0 and dist["recall"]["5"] < 0.5


@pytest.mark.parametrize("case", ["missing", "garbage", "empty", "bad_transform"])
def test_map_eval_cli_names_the_bad_file(tmp_path, capsys, case):
    from forestslam.cli import main

    _write_cloud(tmp_path / "gt.ply", _scene(400, 0))
    args = ["map-eval", "--map", str(tmp_path / "map.ply"), "--gt", str(tmp_path / "gt.ply")]
    if case == "garbage":
        (tmp_path / "map.ply").write_text("not a point cloud\n")
    elif case == "empty":
        write_ply(tmp_path / "map.ply", o3d.geometry.PointCloud())
    elif case == "bad_transform":
        _write_cloud(tmp_path / "map.ply", _scene(400, 0))
        (tmp_path / "T.yaml").write_text("T_gt_world: [[1, 0, 0], [0, 1, 0]]\n")
        args += ["--T-gt-world", str(tmp_path / "T.yaml")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert ("T.yaml" if case == "bad_transform" else "map.ply") in err


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3", "mcap"])
def test_slam_bag_in_each_format_reads_back_with_anyreader(tmp_path, fmt):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from forestslam.reporting.slambag import bag_name, write_slam_bag

    stamps = 100.0 + 0.1 * np.arange(12)
    poses = np.stack([make_T(_rot(0, 3 * k, 0), [0.2 * k, 0.0, 0.1]) for k in range(12)])
    pts = np.random.default_rng(1).uniform(-5, 5, (321, 3)).astype(np.float32)
    out = tmp_path / bag_name(fmt)
    counts = write_slam_bag(out, {"slam": (stamps, poses), "odometry": (stamps, poses)}, pts, None,
                            path_snapshots=3, fmt=fmt)
    assert counts == {"/forest_slam/path_slam": 3, "/forest_slam/path_odometry": 3, "/forest_slam/map": 1}
    assert [p.name for p in tmp_path.iterdir()] == [out.name]            # no temporary left behind
    if fmt != "ros1":
        assert out.is_dir() and (out / "metadata.yaml").is_file()
        assert (out / f"slam_bag.{'mcap' if fmt == 'mcap' else 'db3'}").is_file()
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        assert {c.topic: c.msgtype for c in r.connections} == {
            "/forest_slam/path_slam": "nav_msgs/msg/Path", "/forest_slam/path_odometry": "nav_msgs/msg/Path",
            "/forest_slam/map": "sensor_msgs/msg/PointCloud2"}
        msgs: dict[str, list] = {}
        for c, t, raw in r.messages():
            msgs.setdefault(c.topic, []).append(r.deserialize(raw, c.msgtype))
    assert [len(m.poses) for m in msgs["/forest_slam/path_slam"]] == [4, 8, 12]
    got = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                    for p in msgs["/forest_slam/path_slam"][-1].poses])
    np.testing.assert_allclose(got, poses[:, :3, 3], atol=1e-9)
    (cloud,) = msgs["/forest_slam/map"]
    assert cloud.width == 321 and [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"]
    xyz = np.frombuffer(bytes(cloud.data), dtype=np.float32).reshape(-1, 4)[:, :3]
    np.testing.assert_allclose(xyz, pts)


def test_statistical_outlier_removal_keeps_far_sparse_surfaces_and_drops_isolated_points():
    """A near wall sampled at 1 cm and a far one at 15 cm (the spacing of one pixel grid at 1 m and
    15 m) with 5 points floating between them: neighbour distances over the range to the camera
    keep both walls whole and drop the 5; plain distances call the far wall's points outliers
    (measured: 31 % of them dropped)."""
    from mapping.fusion import inlier_indices

    def wall(z, n, spacing):
        g = (np.arange(n) - n / 2) * spacing
        x, y = np.meshgrid(g, g)
        return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])

    near, far = wall(1.0, 80, 0.01), wall(15.0, 12, 0.15)
    rng = np.random.default_rng(0)
    floating = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 5), rng.uniform(5, 9, 5)])
    P = np.vstack([near, far, floating])
    is_far = np.arange(len(P)) >= len(near)
    is_far[-5:] = False

    def kept(cameras):
        k = np.zeros(len(P), bool)
        k[inlier_indices(P, MappingConfig(), cameras)] = True
        return k

    by_range = kept(np.zeros((1, 3)))
    assert by_range[:-5].all() and not by_range[-5:].any()
    plain = kept(None)
    assert plain[:len(near)].all() and not plain[-5:].any()
    assert plain[is_far].mean() < 0.8
    assert inlier_indices(P, MappingConfig(outlier_removal="none"), None) is None


def test_statistical_outlier_removal_is_its_rule_on_exact_neighbour_distances(monkeypatch):
    """The spread (mean distance to the 20 nearest other points over the range to the nearest
    camera) is SciPy's exact k-NN's to the last bit, in chunks of any size, and inlier_indices
    keeps exactly the points within two standard deviations of its mean."""
    from scipy.spatial import cKDTree

    import mapping.fusion as fusion

    rng = np.random.default_rng(3)
    surface = np.column_stack([rng.uniform(-2, 2, 3000), rng.uniform(-2, 2, 3000), rng.normal(5, 0.02, 3000)])
    P = np.vstack([surface, rng.uniform(-3, 3, (60, 3)) + [0, 0, 5]])
    cameras = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.5]])
    d, _ = cKDTree(P).query(P, 21)
    plain = d[:, 1:].mean(axis=1)
    spread = plain / np.maximum(cKDTree(cameras).query(P)[0], fusion._MIN_RANGE_M)
    expected = np.flatnonzero(spread <= spread.mean() + 2.0 * spread.std())
    assert 3000 < len(expected) < len(P)
    for chunk in (fusion._KNN_CHUNK, 1000):
        monkeypatch.setattr(fusion, "_KNN_CHUNK", chunk)
        np.testing.assert_array_equal(fusion.neighbour_spread(P, 20, cameras), spread)
        np.testing.assert_array_equal(fusion.neighbour_spread(P, 20), plain)
        np.testing.assert_array_equal(fusion.inlier_indices(P, MappingConfig(), cameras), expected)
