"""Fusion of per-keyframe clouds into the map: transform with final poses, voxelise, clean, export PLY.

`MapBuilder` keeps each keyframe's (already voxelised) cloud in the keyframe frame; `fuse(poses)`
builds the map for any set of poses, so the same builder gives the optimised map and the
odometry-only baseline map.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
from pykdtree.kdtree import KDTree
from scipy.spatial import cKDTree

from frontend.geometry import transform_points
from frontend.io import atomic_path
from frontend.types import DenseCloud
from mapping.cloud import cap_points, to_o3d
from mapping.config import MappingConfig
from mapping.voxel import VoxelAccumulator

log = logging.getLogger(__name__)

_KNN_CHUNK = 1 << 18        # points whose neighbours are searched at once (statistical outlier removal)
_MIN_RANGE_M = 0.1          # ranges below this count as this (points at a camera)


class MapFileError(ValueError):
    """A map file that is missing, empty or unreadable (the message names the file)."""


@dataclass
class FusionStats:
    """What the last `fuse` did: keyframes used / skipped (no pose), points at each step."""

    n_keyframes: int = 0
    n_skipped: int = 0
    n_views: int = 0            # map views among the clouds (mapping.view_interval)
    n_input_points: int = 0
    n_voxel_points: int = 0
    n_output_points: int = 0


class MapBuilder:
    """Per-keyframe clouds (keyframe frame, float32 + uint8 RGB) and their fusion into one map.

    Memory is about 15 bytes per stored point; clouds from `mapping.cloud.keyframe_cloud` are
    already voxelised and capped at `cfg.max_points_per_keyframe`, which `add` enforces again.
    """

    def __init__(self, cfg: MappingConfig | None = None):
        self.cfg = cfg or MappingConfig()
        self._clouds: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._views: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}   # map views' clouds, by keyframe
        self.stats = FusionStats()

    # --- storage -----------------------------------------------------------------------------
    def add(self, kf_id: int, cloud: DenseCloud) -> None:
        """Store (or replace) keyframe `kf_id`'s cloud, points in that keyframe's frame."""
        self._clouds[int(kf_id)] = self._stored(kf_id, cloud)

    def add_view(self, kf_id: int, T_kf_c: np.ndarray, cloud: DenseCloud) -> None:
        """Add the cloud of a map view (mapping.view_interval), points in the view's frame, to
        keyframe `kf_id`: it is kept in that keyframe's frame (moved by `T_kf_c`, the view's pose
        relative to the keyframe) and follows the keyframe's pose in `fuse`."""
        pts, col = self._stored(kf_id, cloud)
        T = np.asarray(T_kf_c, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"map view of keyframe {kf_id}: T_kf_c must be a finite 4x4 matrix, got shape {T.shape}")
        self._views.setdefault(int(kf_id), []).append((transform_points(T, pts).astype(np.float32), col))

    def _stored(self, kf_id: int, cloud: DenseCloud) -> tuple[np.ndarray, np.ndarray]:
        pts = np.asarray(cloud.points_c, dtype=np.float32).reshape(-1, 3)
        col = np.asarray(cloud.colors).reshape(-1, 3)
        if len(col) != len(pts):
            raise ValueError(f"keyframe {kf_id}: {len(pts)} points but {len(col)} colours")
        if col.dtype != np.uint8:
            col = np.clip(np.rint(col * 255.0 if col.dtype.kind == "f" else col), 0, 255).astype(np.uint8)
        finite = np.isfinite(pts).all(axis=1)
        if not finite.all():
            pts, col = pts[finite], col[finite]
        pts, col = cap_points(pts, col, self.cfg.max_points_per_keyframe, seed=int(kf_id))
        # copies, so the builder never pins a caller's larger arrays in memory
        return np.array(pts, np.float32, order="C"), np.array(col, np.uint8, order="C")

    def remove(self, kf_id: int) -> None:
        """Drop keyframe `kf_id`'s cloud and those of its map views."""
        self._clouds.pop(int(kf_id), None)
        self._views.pop(int(kf_id), None)

    def _parts(self, kf_id: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """The keyframe's own cloud and its map views' clouds, all in the keyframe's frame."""
        own = [self._clouds[kf_id]] if kf_id in self._clouds else []
        return own + self._views.get(kf_id, [])

    def __len__(self) -> int:
        return len(self.keyframe_ids)

    def __contains__(self, kf_id: object) -> bool:
        return kf_id in self._clouds or kf_id in self._views

    @property
    def keyframe_ids(self) -> list[int]:
        return sorted(set(self._clouds) | set(self._views))

    @property
    def n_views(self) -> int:
        return sum(len(v) for v in self._views.values())

    @property
    def n_points(self) -> int:
        return sum(len(p) for k in self.keyframe_ids for p, _ in self._parts(k))

    @property
    def nbytes(self) -> int:
        return sum(p.nbytes + c.nbytes for k in self.keyframe_ids for p, c in self._parts(k))

    # --- fusion ------------------------------------------------------------------------------
    def fuse(self, poses: dict[int, np.ndarray]) -> o3d.geometry.PointCloud:
        """The map in the world frame: every stored keyframe cloud moved by its pose `T_w_c`,
        voxel-downsampled at `cfg.voxel_size`, outliers removed (`cfg.outlier_removal`), normals
        estimated and oriented towards the nearest camera when `cfg.estimate_normals`.

        Keyframes without a pose are skipped (logged). Points stream into a fixed world voxel grid
        in chunks of at most `cfg.fusion_chunk_points` (exact per-voxel means, the same map as one
        pass), so peak memory follows the map size rather than the sum of all keyframe clouds.
        """
        acc = self.accumulate(poses)
        ids = [k for k in self.keyframe_ids if k in poses]
        centres = np.stack([np.asarray(poses[k], float)[:3, 3] for k in ids]) if ids else None
        return finish_map(acc, self.cfg, centres, self.stats)

    def accumulate(self, poses: dict[int, np.ndarray], acc: VoxelAccumulator | None = None) -> VoxelAccumulator:
        """Every stored keyframe cloud with a pose, moved into the world and added to `acc` (a new
        accumulator at `cfg.voxel_size` when None); sets `stats` (keyframes used and skipped)."""
        cfg = self.cfg
        all_ids = self.keyframe_ids
        ids = [k for k in all_ids if k in poses]
        skipped = len(all_ids) - len(ids)
        if skipped:
            log.warning("map fusion: %d of %d keyframe clouds have no pose and are left out",
                        skipped, len(all_ids))
        self.stats = FusionStats(n_keyframes=len(ids), n_skipped=skipped,
                                 n_views=sum(len(self._views.get(k, [])) for k in ids))
        acc = VoxelAccumulator(cfg.voxel_size) if acc is None else acc
        chunks = ChunkedAdd(acc, cfg.fusion_chunk_points)
        for k in ids:
            T = np.asarray(poses[k], dtype=float)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise ValueError(f"pose of keyframe {k} must be a finite 4x4 matrix, got shape {T.shape}")
            for pts, col in self._parts(k):
                if len(pts):
                    chunks.add(transform_points(T, pts), col)
        chunks.flush()
        return acc


class ChunkedAdd:
    """Points into a VoxelAccumulator in chunks of at least `chunk_points` (fewer, larger merges)."""

    def __init__(self, acc: VoxelAccumulator, chunk_points: int) -> None:
        self.acc, self.chunk_points = acc, int(chunk_points)
        self._pts: list[np.ndarray] = []
        self._col: list[np.ndarray] = []
        self._n = 0

    def add(self, points: np.ndarray, colors: np.ndarray) -> None:
        self._pts.append(points)
        self._col.append(colors)
        self._n += len(points)
        if self._n >= self.chunk_points:
            self.flush()

    def flush(self) -> None:
        if self._n:
            self.acc.add(np.concatenate(self._pts), np.concatenate(self._col))
        self._pts, self._col, self._n = [], [], 0


def finish_map(acc: VoxelAccumulator, cfg: MappingConfig, camera_positions: np.ndarray | None = None,
               stats: FusionStats | None = None) -> o3d.geometry.PointCloud:
    """The voxel means of `acc` as a map: outliers removed (`cfg.outlier_removal`), normals when
    `cfg.estimate_normals` (facing the nearest of `camera_positions`); counts into `stats`."""
    stats = stats if stats is not None else FusionStats()
    stats.n_input_points = acc.n_points
    pts_w, col_w, _ = acc.result()
    stats.n_voxel_points = len(pts_w)
    keep = inlier_indices(pts_w, cfg, camera_positions)   # on positions only: colours join afterwards (memory)
    if keep is not None:
        pts_w, col_w = pts_w[keep], col_w[keep]
    pcd = to_o3d(pts_w, col_w)
    del pts_w, col_w
    if cfg.estimate_normals and len(pcd.points) >= 3 and camera_positions is not None:
        estimate_normals(pcd, cfg, camera_positions)
    stats.n_output_points = len(pcd.points)
    log.info("map fusion: %d keyframes, %d points -> %d voxels (%.3f m) -> %d after outlier removal (%s)",
             stats.n_keyframes, stats.n_input_points, stats.n_voxel_points, cfg.voxel_size,
             stats.n_output_points, cfg.outlier_removal)
    return pcd


def neighbour_spread(points: np.ndarray, k: int, camera_positions: np.ndarray | None = None) -> np.ndarray:
    """(N,) each point's mean distance to its `k` nearest other points (N > k), divided by its
    range to the nearest of `camera_positions` when given."""
    P = np.ascontiguousarray(points, np.float64)
    # pykdtree (every core, without the GIL): Open3D's and SciPy's distances to the last bit,
    # about a fifth faster than Open3D's
    tree = KDTree(P)
    cams = None if camera_positions is None or len(camera_positions) == 0 else \
        cKDTree(np.asarray(camera_positions, float).reshape(-1, 3))
    spread = np.empty(len(P))
    for a in range(0, len(P), _KNN_CHUNK):              # bounded memory: k distances a point
        chunk = P[a:a + _KNN_CHUNK]
        spread[a:a + len(chunk)] = tree.query(chunk, k=k + 1)[0][:, 1:].mean(axis=1)   # the point itself first
        if cams is not None:
            spread[a:a + len(chunk)] /= np.maximum(cams.query(chunk, workers=-1)[0], _MIN_RANGE_M)
    return spread


def inlier_indices(points: np.ndarray, cfg: MappingConfig,
                   camera_positions: np.ndarray | None = None) -> np.ndarray | None:
    """Indices of the points that survive `cfg.outlier_removal` (None: keep all).

    statistical: each point's mean distance to its `statistical_nb_neighbors` nearest points,
    divided by its range to the nearest of `camera_positions` (a stereo map's point spacing grows
    with range, so a far surface is not an outlier for being sparse; plain distances without
    camera positions), within `statistical_std_ratio` standard deviations of the cloud's average;
    radius: at least `radius_nb_points` neighbours within `radius_m` (Open3D)."""
    n = len(points)
    if cfg.outlier_removal == "none" or n == 0:
        return None
    if cfg.outlier_removal == "statistical":
        if n <= cfg.statistical_nb_neighbors:
            return None
        spread = neighbour_spread(points, cfg.statistical_nb_neighbors, camera_positions)
        keep = spread <= spread.mean() + cfg.statistical_std_ratio * spread.std()
        return np.flatnonzero(keep).astype(np.int64)
    if cfg.outlier_removal == "radius":
        _, ind = to_o3d(points).remove_radius_outlier(nb_points=cfg.radius_nb_points, radius=cfg.radius_m)
        return np.asarray(ind, dtype=np.int64)
    raise ValueError(f"unknown mapping.outlier_removal {cfg.outlier_removal!r}")   # guarded by the config's Literal


def remove_outliers(pcd: o3d.geometry.PointCloud, cfg: MappingConfig) -> o3d.geometry.PointCloud:
    """`pcd` without the outliers of `cfg.outlier_removal` (a new cloud; colours and normals kept)."""
    keep = inlier_indices(np.asarray(pcd.points), cfg)
    return pcd if keep is None else pcd.select_by_index(keep.tolist())


def estimate_normals(pcd: o3d.geometry.PointCloud, cfg: MappingConfig,
                     camera_positions: np.ndarray | None = None) -> None:
    """Normals from local planes (hybrid radius / k-NN search), each flipped to face the nearest camera."""
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normals_radius_m, max_nn=cfg.normals_max_nn))
    if camera_positions is None or len(camera_positions) == 0:
        return
    pts = np.asarray(pcd.points)
    nrm = np.asarray(pcd.normals)
    _, idx = cKDTree(np.asarray(camera_positions, float)).query(pts, k=1)
    flip = np.einsum("ij,ij->i", nrm, np.asarray(camera_positions, float)[idx] - pts) < 0
    nrm[flip] *= -1.0
    pcd.normals = o3d.utility.Vector3dVector(nrm)


def _empty_ply_bytes() -> bytes:
    return (b"ply\nformat binary_little_endian 1.0\ncomment Created by forest-slam (empty map)\n"
            b"element vertex 0\nproperty double x\nproperty double y\nproperty double z\n"
            b"property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")


def write_ply(path: str | os.PathLike, pcd: o3d.geometry.PointCloud) -> None:
    """Binary PLY with colours (and normals when present) by Open3D's writer, written atomically.

    An empty cloud gives a valid PLY with zero vertices (Open3D refuses to write one)."""
    with atomic_path(path) as tmp:
        if len(pcd.points) == 0:
            log.warning("writing an empty map to %s", path)
            tmp.write_bytes(_empty_ply_bytes())
        elif not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False, compressed=False):
            raise OSError(f"Open3D could not write the map {path}")


def read_ply(path: str | os.PathLike, *, allow_empty: bool = False, what: str = "map") -> o3d.geometry.PointCloud:
    """Read a point cloud file (PLY, or another format Open3D knows by its extension).

    Raises `MapFileError` naming the file when it is missing, not a point cloud, or empty."""
    p = Path(path)
    if not p.exists():
        raise MapFileError(f"{what} file not found: {p}")
    if not p.is_file():
        raise MapFileError(f"{what} path is not a file: {p}")
    if p.stat().st_size == 0:
        raise MapFileError(f"{what} file is empty (0 bytes): {p}")
    if p.suffix.lower() == ".ply":
        with open(p, "rb") as f:
            head = f.read(4)
        if head != b"ply\n" and head[:3] != b"ply":
            raise MapFileError(f"{what} file is not a PLY file (no 'ply' header): {p}")
        if _ply_vertex_count(p) == 0:
            if allow_empty:
                return o3d.geometry.PointCloud()
            raise MapFileError(f"{what} file has no points: {p}")
    pcd = o3d.io.read_point_cloud(str(p))
    if len(pcd.points) == 0:
        if allow_empty:
            return pcd
        raise MapFileError(f"{what} file has no points or could not be parsed as a point cloud: {p}")
    if not np.isfinite(np.asarray(pcd.points)).all():
        pcd.remove_non_finite_points()
        log.warning("%s file %s: dropped non-finite points", what, p)
    return pcd


def read_mesh(path: str | os.PathLike, what: str = "ground-truth mesh") -> o3d.geometry.TriangleMesh:
    """Read a triangle mesh (PLY, OBJ, ... by extension); `MapFileError` naming the file when it is
    missing, unreadable or has no triangles."""
    p = Path(path)
    if not p.is_file():
        raise MapFileError(f"{what} file not found: {p}")
    mesh = o3d.io.read_triangle_mesh(str(p))
    if len(mesh.triangles) == 0:
        raise MapFileError(f"{what} file has no triangles (or could not be parsed as a mesh): {p}")
    V = np.asarray(mesh.vertices)
    if not np.isfinite(V).all():
        raise MapFileError(f"{what} file has non-finite vertices: {p}")
    return mesh


def read_gt(scan_path: str | os.PathLike, mesh_path: str | os.PathLike | None = None):
    """A ground truth for `mapping.evaluate.evaluate_map`: the scan's (M,3) points, its (M,3)
    normals (the file's, else estimated once here from its measured spacing) and the
    `MeshSurface` of `mesh_path` (None without one)."""
    from mapping.evaluate import MeshSurface, scan_normals, scan_spacing

    pcd = read_ply(scan_path, what="ground-truth map")
    G = np.asarray(pcd.points)
    spacing = scan_spacing(G)
    N = np.asarray(pcd.normals) if pcd.has_normals() else (scan_normals(G, spacing) if np.isfinite(spacing) else None)
    mesh = None if mesh_path is None else MeshSurface(read_mesh(mesh_path))
    return G, N, mesh


def _ply_vertex_count(p: Path) -> int | None:
    """Vertex count from a PLY header (None when the header cannot be read)."""
    try:
        with open(p, "rb") as f:
            head = f.read(65536)
    except OSError:
        return None
    end = head.find(b"end_header")
    if end < 0:
        return None
    for line in head[:end].splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"vertex":
            try:
                return int(parts[2])
            except ValueError:
                return None
    return None

