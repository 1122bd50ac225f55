"""Comparison of a map with a ground-truth scan: accuracy, completeness, F-score, Chamfer, optional ICP.

Accuracy is map -> ground-truth surface, over the map points within `max_range` of a camera
position (all of them without a crop): the distance to the ground-truth mesh when one is given
(`point_to_mesh`), else to the scan's local surface (`point_to_plane`: the small disk of the
nearest scan sample, perpendicular to its normal, with a radius that covers the scan's gaps). A scan is a
point sample; the distance to the nearest scan point (`point_to_point`, the published tables'
figure, kept beside the others) counts the scan's spacing as error: a perfect map on a scan of
5 cm spacing scores about 2 cm. Completeness is ground truth -> map over the GT points the cameras
observed, so unvisited parts of the scan do not count: those some camera sees within `max_range`
(given camera poses and intrinsics: ray-cast against the mesh when there is one, else an
occlusion test among the scan's own points) or, more roughly, those within `max_range` of a
camera position. Knows nothing of files or plots (see mapping.plots and `forest-slam map-eval`).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from frontend.geometry import inv_T, project, rotation_angle_deg, transform_points
from frontend.types import StereoCamera
from mapping.cloud import to_o3d

log = logging.getLogger(__name__)

DEFAULT_THRESHOLDS = (0.05, 0.10, 0.20)


@dataclass
class IcpReport:
    """ICP refinement of the map -> GT alignment: `T_correction` maps the (already aligned) map
    onto the GT; fitness / RMSE over correspondences within `max_distance`, before and after."""

    method: str
    max_distance: float
    fitness_before: float
    rmse_before: float
    fitness_after: float
    rmse_after: float
    T_correction: list[list[float]]
    correction_translation_m: float
    correction_rotation_deg: float
    accuracy_mean_before: float
    accuracy_median_before: float
    completeness_median_before: float
    fscore_before: dict[str, float]


# what each crop counts as the ground truth's observed part, in the metrics' table
CROP_NAMES = {"raycast": "seen by a camera (ray-cast against the mesh)",
              "visibility": "seen by a camera (occlusion among the scan's points)",
              "distance": "near a camera", "none": "the whole scan"}


@dataclass
class MapMetrics:
    """Map quality against a ground-truth scan (metres). Dicts are keyed by threshold in cm ("5", "10", "20")."""

    n_map: int
    n_gt: int
    n_gt_observed: int
    accuracy_mean: float
    accuracy_median: float
    accuracy_p90: float
    completeness_mean: float
    completeness_median: float
    completeness_p90: float
    chamfer: float                                  # mean of accuracy_mean and completeness_mean
    precision: dict[str, float]
    recall: dict[str, float]
    fscore: dict[str, float]
    max_range: float | None
    crop: str = "none"                              # which GT points count for completeness: raycast | visibility | distance | none
    icp: IcpReport | None = None
    # accuracy_*, precision and fscore are measured by this distance: point_to_mesh | point_to_plane
    accuracy_method: str = "point_to_plane"
    n_map_evaluated: int = 0                        # map points within max_range of a camera (all without a crop)
    gt_spacing_m: float = float("nan")              # the scan's spacing: sqrt of its surface area per point
    # every accuracy measure, mean / median / p90 (m); point_to_mesh only with a mesh
    accuracy_by_method: dict[str, dict[str, float]] = field(default_factory=dict)
    fscore_point_to_point: dict[str, float] = field(default_factory=dict)  # F-score with point-to-point precision
    warnings: list[str] = field(default_factory=list)
    # per-point results for pictures, not part of the summary
    points_eval: np.ndarray | None = field(default=None, repr=False, compare=False)   # (N,3) map in the GT frame
    map_errors: np.ndarray | None = field(default=None, repr=False, compare=False)    # (N,) accuracy distances

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("points_eval")
        d.pop("map_errors")
        return d

    def table(self) -> str:
        """A plain-text table for the terminal and reports."""
        rows = [
            ("points (map / map evaluated / GT / GT observed)",
             f"{self.n_map} / {self.n_map_evaluated} / {self.n_gt} / {self.n_gt_observed}"),
            ("observed region", CROP_NAMES.get(self.crop, self.crop)
             + ("" if self.max_range is None else f", {self.max_range:.1f} m")),
            ("ground-truth spacing (m)", f"{self.gt_spacing_m:.4f}"),
        ]
        rows.append(("accuracy mean / median / p90 (m)",
                     f"{self.accuracy_mean:.4f} / {self.accuracy_median:.4f} / {self.accuracy_p90:.4f}"
                     f"  ({self.accuracy_method.replace('_', '-')}; precision and F-score use it)"))
        for name, a in self.accuracy_by_method.items():
            if name != self.accuracy_method:
                rows.append((f"  {name.replace('_', '-')} mean / median / p90 (m)",
                             f"{a['mean']:.4f} / {a['median']:.4f} / {a['p90']:.4f}"))
        rows += [
            ("completeness mean / median / p90 (m)",
             f"{self.completeness_mean:.4f} / {self.completeness_median:.4f} / {self.completeness_p90:.4f}"),
            ("chamfer (m)", f"{self.chamfer:.4f}"),
        ]
        for k in self.fscore:
            pp = self.fscore_point_to_point.get(k)
            rows.append((f"P / R / F @ {k} cm", f"{self.precision[k]:.3f} / {self.recall[k]:.3f} / {self.fscore[k]:.3f}"
                         + ("" if pp is None else f"  (point-to-point F {pp:.3f})")))
        if self.icp is not None:
            i = self.icp
            rows += [
                (f"ICP {i.method} fitness before -> after", f"{i.fitness_before:.3f} -> {i.fitness_after:.3f}"),
                ("ICP inlier RMSE before -> after (m)", f"{i.rmse_before:.4f} -> {i.rmse_after:.4f}"),
                ("ICP accuracy median before -> after (m)", f"{i.accuracy_median_before:.4f} -> {self.accuracy_median:.4f}"),
                ("ICP correction (m / deg)", f"{i.correction_translation_m:.4f} / {i.correction_rotation_deg:.3f}"),
            ]
        rows += [("warning", w) for w in self.warnings]
        w = max(len(r[0]) for r in rows)
        return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def _thr_key(t: float) -> str:
    return f"{t * 100:g}"


def _nn_distances(src: np.ndarray, dst_pcd: o3d.geometry.PointCloud) -> np.ndarray:
    if len(src) == 0:
        return np.zeros(0)
    if len(dst_pcd.points) == 0:
        return np.full(len(src), np.inf)
    return np.asarray(to_o3d(src).compute_point_cloud_distance(dst_pcd))


SPACING_NEIGHBOURS = 12       # the k-th neighbour's disk holds k points: area per point = pi r_k^2 / k
NORMAL_RADIUS_SPACINGS = 3.0  # normals of a scan without them: local planes over this many spacings
DISK_RADIUS_SPACINGS = 1.25   # a sample's disk: 99 % of a uniformly random scan's surface lies this near a sample


def scan_spacing(points: np.ndarray, *, k: int = SPACING_NEIGHBOURS, n_sample: int = 4000, seed: int = 0) -> float:
    """A scan's spacing: the square root of its surface area per point, median over `n_sample` samples
    of sqrt(pi r_k^2 / k) with r_k the distance to the k-th nearest point. One point per s x s
    (random or on a grid) gives about s; the median nearest-neighbour distance of a random sampling
    is about half of it."""
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(P) <= k:
        return float("nan")
    sample = P[np.random.default_rng(seed).choice(len(P), size=min(len(P), n_sample), replace=False)]
    r = cKDTree(P).query(sample, k=k + 1)[0][:, k]
    return float(np.median(np.sqrt(np.pi * r * r / k)))


def scan_normals(points: np.ndarray, spacing: float) -> np.ndarray:
    """(N,3) unit normals of a scan from local planes (Open3D, radius NORMAL_RADIUS_SPACINGS x spacing, at
    most 30 neighbours); the sign is arbitrary, point-to-plane uses |n . d|."""
    pcd = to_o3d(points)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=NORMAL_RADIUS_SPACINGS * spacing, max_nn=30))
    return np.asarray(pcd.normals)


def point_to_plane_distances(src: np.ndarray, gt_points: np.ndarray, gt_normals: np.ndarray, spacing: float, *,
                             tree: cKDTree | None = None, chunk: int = 500_000) -> np.ndarray:
    """(N,) distance of each point to the scan's surface near its nearest sample: the disk centred on
    that sample, perpendicular to its normal, of radius DISK_RADIUS_SPACINGS x `spacing`. On a flat
    surface the distance is the offset along the normal whatever the spacing; on a curved one of
    radius R it adds about t^2 / 2R for a nearest sample t away (a few millimetres on a 30 cm trunk
    scanned at 10 cm); beside the scan (past its border, across a gap) it grows like the distance
    to the disk's rim."""
    P = np.asarray(src, dtype=float).reshape(-1, 3)
    if len(P) == 0:
        return np.zeros(0)
    G = np.asarray(gt_points, dtype=float)
    if len(G) == 0:
        return np.full(len(P), np.inf)
    tree = cKDTree(G) if tree is None else tree
    radius = DISK_RADIUS_SPACINGS * spacing
    out = np.empty(len(P))
    for s in range(0, len(P), chunk):
        p = P[s:s + chunk]
        dist, idx = tree.query(p, k=1)
        dn = np.abs(np.einsum("nj,nj->n", p - G[idx], gt_normals[idx]))
        dt = np.sqrt(np.maximum(dist * dist - dn * dn, 0.0))
        out[s:s + chunk] = np.sqrt(dn * dn + np.maximum(dt - radius, 0.0) ** 2)
    return out


class MeshSurface:
    """A ground-truth triangle mesh for exact point-to-mesh distances (Open3D RaycastingScene).

    Kept in float32 about its centre (subtracted from mesh and queries): float32 world coordinates
    of a scan far from its origin would cost millimetres."""

    def __init__(self, mesh) -> None:
        """`mesh`: an Open3D TriangleMesh, or (vertices (V,3), faces (F,3))."""
        if isinstance(mesh, o3d.geometry.TriangleMesh):
            V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
        else:
            V, F = mesh
        V, F = np.asarray(V, dtype=np.float64).reshape(-1, 3), np.asarray(F, dtype=np.int64).reshape(-1, 3)
        if len(F) == 0:
            raise ValueError("ground-truth mesh has no triangles")
        if F.min() < 0 or F.max() >= len(V):
            raise ValueError(f"ground-truth mesh: faces index {F.max()} of {len(V)} vertices")
        self.n_triangles = len(F)
        self.origin = V.mean(axis=0)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor((V - self.origin).astype(np.float32)),
                                  o3d.core.Tensor(F.astype(np.uint32)))

    def distances(self, points: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
        """(N,) distance of each point to the nearest triangle."""
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.empty(len(P))
        for s in range(0, len(P), chunk):
            q = (P[s:s + chunk] - self.origin).astype(np.float32)
            out[s:s + chunk] = self._scene.compute_distance(o3d.core.Tensor(q)).numpy()
        return out

    def first_hit(self, origin: np.ndarray, targets: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
        """(N,) distance from `origin` (3,) along the ray towards each of `targets` (N,3) to the first
        triangle it hits (inf where none)."""
        Q = np.asarray(targets, dtype=float).reshape(-1, 3) - self.origin
        o = np.asarray(origin, dtype=float).reshape(3) - self.origin
        out = np.empty(len(Q))
        for s in range(0, len(Q), chunk):
            d = Q[s:s + chunk] - o
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            rays = np.hstack([np.broadcast_to(o, d.shape), d]).astype(np.float32)
            out[s:s + chunk] = self._scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return out


def observed_mask(points: np.ndarray, observed_positions: np.ndarray, max_range: float) -> np.ndarray:
    """(N,) bool: points within `max_range` of any of the (K,3) camera positions."""
    pos = np.asarray(observed_positions, float).reshape(-1, 3)
    if len(pos) == 0 or len(points) == 0:
        return np.zeros(len(points), bool)
    d, _ = cKDTree(pos).query(np.asarray(points, float), k=1, distance_upper_bound=max_range)
    return np.isfinite(d)


def _points_in_front(points: np.ndarray, poses_T_w_c: np.ndarray, max_range: float, min_depth_m: float,
                     tree: cKDTree | None, skip: np.ndarray | None = None):
    """The scan as (N,3) float64, its cKDTree (`tree`, or built; None for an empty scan) and, per
    camera pose T_w_c, (pose, indices of the scan points within `max_range` of it and more than
    `min_depth_m` in front of it, those points in its frame); the points `skip` (N,) marks when a
    pose is reached are left out (it may change between poses)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    poses = np.asarray(poses_T_w_c, dtype=float).reshape(-1, 4, 4)
    if len(P) == 0:
        return P, None, iter(())
    tree = cKDTree(P) if tree is None else tree

    def per_pose():
        for T in poses:
            idx = np.asarray(tree.query_ball_point(T[:3, 3], r=max_range), dtype=np.int64)
            if skip is not None:
                idx = idx[~skip[idx]]
            if len(idx) == 0:
                continue
            pc = transform_points(inv_T(T), P[idx])
            front = pc[:, 2] > min_depth_m
            yield T, idx[front], pc[front]
    return P, tree, per_pose()


# a scan point is seen when the ray to it hits nothing more than this before it (float32 about the
# mesh's centre rounds to micrometres; any occluder that matters is centimetres in front)
RAYCAST_TOLERANCE_M = 0.01


def raycast_visibility_mask(points: np.ndarray, poses_T_w_c: np.ndarray, camera: StereoCamera, max_range: float,
                            mesh: MeshSurface, *, min_depth_m: float = 0.2,
                            tree: cKDTree | None = None) -> np.ndarray:
    """(N,) bool: scan points that some camera (poses T_w_c (K,4,4), pinhole `camera`) sees within
    `max_range` metres, exactly: inside its image, and the ray from the camera to the point meets
    no triangle of the scan's `mesh` more than RAYCAST_TOLERANCE_M before it. The points must lie
    on the mesh (a scan sampled from it, as `forest-slam synth` writes them)."""
    vis = np.zeros(len(np.asarray(points).reshape(-1, 3)), bool)
    # points seen from an earlier pose are not cast again
    P, _, in_front = _points_in_front(points, poses_T_w_c, max_range, min_depth_m, tree, skip=vis)
    for T, idx, pc in in_front:
        uv = project(camera.K, pc)
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < camera.width - 0.5) & \
                 (uv[:, 1] >= -0.5) & (uv[:, 1] < camera.height - 0.5)
        idx, pc = idx[inside], pc[inside]
        if len(idx) == 0:
            continue
        hit = mesh.first_hit(T[:3, 3], P[idx])
        vis[idx[hit >= np.linalg.norm(pc, axis=1) - RAYCAST_TOLERANCE_M]] = True
    return vis


def visibility_mask(points: np.ndarray, poses_T_w_c: np.ndarray, camera: StereoCamera, max_range: float, *,
                    downscale: int = 4, gap_m: float = 0.2, gap_rel: float = 0.02, min_depth_m: float = 0.2,
                    gt_spacing_m: float | None = None, max_splat_px: int = 6,
                    tree: cKDTree | None = None) -> np.ndarray:
    """(N,) bool: scan points that some camera (poses T_w_c (K,4,4), pinhole `camera`) sees within
    `max_range` metres: inside its image and not hidden behind other scan points. For a scan without
    a mesh; `raycast_visibility_mask` is exact where there is one.

    Per pose the scan is projected at 1/`downscale` of the image resolution, each sample as a disk
    of its spacing (`gt_spacing_m`, estimated when None) so near surfaces have no holes. In each
    pixel only the first depth layer is visible: the samples before the first depth gap larger than
    `max(gap_m, 4 * spacing) + gap_rel * z` (a surface seen at a grazing angle has no such gap, an
    occluder has). An approximation: against ray-cast truth on the synthetic forest (480x300,
    8 m) it keeps 96-98 % of the visible samples, and 2-20 % of what it keeps is hidden ground just
    behind an object's foot (within a pixel's depth span). Cost: about a second per pose with
    100k scan points in range (2 shared cores). `tree`: a cKDTree of `points` already built (a scan
    of millions of points is not indexed twice).
    """
    P, tree, in_front = _points_in_front(points, poses_T_w_c, max_range, min_depth_m, tree)
    vis = np.zeros(len(P), bool)
    if len(P) == 0:
        return vis
    if gt_spacing_m is None:
        sample = P[np.random.default_rng(0).choice(len(P), size=min(len(P), 2000), replace=False)]
        gt_spacing_m = float(np.median(tree.query(sample, k=2)[0][:, 1]))
    gap0 = max(gap_m, 4.0 * gt_spacing_m)
    s = float(downscale)
    fx, fy, cx, cy = camera.fx / s, camera.fy / s, (camera.cx + 0.5) / s - 0.5, (camera.cy + 0.5) / s - 0.5
    W, H = int(np.ceil(camera.width / s)), int(np.ceil(camera.height / s))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    for T, idx, pc in in_front:
        z = pc[:, 2]
        uv = project(K, pc)
        uf, vf = uv[:, 0], uv[:, 1]
        u, v = np.floor(uf + 0.5).astype(np.int64), np.floor(vf + 0.5).astype(np.int64)
        r = np.minimum(np.floor(gt_spacing_m * fx / (2 * z) + 0.5).astype(np.int64), max_splat_px)
        inside = (u >= -r) & (u < W + r) & (v >= -r) & (v < H + r)
        idx, z, u, v, r = idx[inside], z[inside], u[inside], v[inside], r[inside]
        if len(idx) == 0:
            continue
        # entries (pixel, depth, sample): the sample's own pixel plus its disk of radius r
        ent_u, ent_v, ent_z, ent_i = [u], [v], [z], [np.arange(len(idx))]
        for rad in range(1, int(r.max()) + 1 if len(r) else 1):
            sel = np.nonzero(r >= rad)[0]
            ring = [(du, dv) for du in range(-rad, rad + 1) for dv in range(-rad, rad + 1)
                    if max(abs(du), abs(dv)) == rad and du * du + dv * dv <= (rad + 0.5) ** 2]
            for du, dv in ring:
                ent_u.append(u[sel] + du)
                ent_v.append(v[sel] + dv)
                ent_z.append(z[sel])
                ent_i.append(sel)
        eu, ev, ez, ei = (np.concatenate(a) for a in (ent_u, ent_v, ent_z, ent_i))
        ok = (eu >= 0) & (eu < W) & (ev >= 0) & (ev < H)
        pix, ez, ei = (ev * W + eu)[ok], ez[ok], ei[ok]
        # first depth layer per pixel
        order = np.lexsort((ez, pix))
        zs, ps = ez[order], pix[order]
        same = np.r_[False, ps[1:] == ps[:-1]]
        gap = same & (np.r_[0.0, np.diff(zs)] > gap0 + gap_rel * np.r_[zs[0], zs[:-1]])
        n_gaps = np.cumsum(gap)
        start = np.maximum.accumulate(np.where(~same, np.arange(len(zs)), 0))
        first = (n_gaps - n_gaps[start]) == 0
        vis[idx[ei[order[first]]]] = True
    return vis


def _stats(d: np.ndarray) -> tuple[float, float, float]:
    if len(d) == 0:
        return float("nan"), float("nan"), float("nan")
    if not np.isfinite(d).all():          # nothing to measure against (empty map)
        return float("inf"), float("inf"), float("inf")
    return float(np.mean(d)), float(np.median(d)), float(np.percentile(d, 90))


def _summary(acc: np.ndarray, comp: np.ndarray, thresholds) -> dict:
    am, amed, a90 = _stats(acc)
    cm, cmed, c90 = _stats(comp)
    P, R, F = {}, {}, {}
    for t in thresholds:
        k = _thr_key(t)
        p = float(np.mean(acc < t)) if len(acc) else 0.0
        r = float(np.mean(comp < t)) if len(comp) else 0.0
        P[k], R[k], F[k] = p, r, (2 * p * r / (p + r) if p + r > 0 else 0.0)
    return dict(accuracy_mean=am, accuracy_median=amed, accuracy_p90=a90,
                completeness_mean=cm, completeness_median=cmed, completeness_p90=c90,
                chamfer=0.5 * (am + cm), precision=P, recall=R, fscore=F)


class GroundTruth:
    """The ground truth that maps are measured against: the scan (points, normals, spacing, its
    KD-tree) and optionally its mesh. Build it once with `ground_truth` to compare several maps
    with one scan (`evaluate_map` builds one per call when given the scan's points)."""

    def __init__(self, G: np.ndarray, normals: np.ndarray | None, mesh) -> None:
        self.points = G
        self.pcd = to_o3d(G)
        self.spacing = scan_spacing(G)
        sp = self.spacing if np.isfinite(self.spacing) else 0.05
        self.normals = scan_normals(G, sp) if normals is None else normals
        self.disk_spacing = sp
        self.tree = cKDTree(G)
        self.mesh = mesh if (mesh is None or isinstance(mesh, MeshSurface)) else MeshSurface(mesh)

    def distances(self, P: np.ndarray) -> tuple[str, dict[str, np.ndarray]]:
        """The primary method's name and every method's (N,) map -> ground-truth distances."""
        d = {"point_to_point": _nn_distances(P, self.pcd),
             "point_to_plane": point_to_plane_distances(P, self.points, self.normals, self.disk_spacing,
                                                        tree=self.tree)}
        if self.mesh is not None:
            d["point_to_mesh"] = self.mesh.distances(P)
        return ("point_to_mesh" if self.mesh is not None else "point_to_plane"), d


def ground_truth(gt_points: np.ndarray, gt_normals: np.ndarray | None = None, gt_voxel_size: float | None = None,
                 gt_mesh=None) -> GroundTruth:
    """The scan (M,3) with its normals (estimated when None), voxelised at `gt_voxel_size` first
    when given, and its mesh (see `evaluate_map`), ready for `evaluate_map`."""
    G = np.asarray(gt_points, dtype=float).reshape(-1, 3)
    N = None if gt_normals is None else np.asarray(gt_normals, dtype=float).reshape(-1, 3)
    if N is not None and len(N) != len(G):
        raise ValueError(f"ground truth has {len(G)} points but {len(N)} normals")
    ok = np.isfinite(G).all(axis=1) & (True if N is None else np.isfinite(N).all(axis=1))
    if not ok.all():                 # no copy of a scan of millions of points that needs none
        G, N = G[ok], (None if N is None else N[ok])
    if len(G) == 0:
        raise ValueError("ground-truth cloud has no points")
    if gt_voxel_size:
        pcd = to_o3d(G)
        if N is not None:
            pcd.normals = o3d.utility.Vector3dVector(N)
        pcd = pcd.voxel_down_sample(float(gt_voxel_size))
        G, N = np.asarray(pcd.points), (np.asarray(pcd.normals) if N is not None else None)
    if N is not None:
        norm = np.linalg.norm(N, axis=1, keepdims=True)
        if not np.allclose(norm, 1.0, atol=1e-6):       # a scan's normals are mostly unit already: no copy
            N = N / np.maximum(norm, 1e-12)
    return GroundTruth(G, N, gt_mesh)


def _observed(G: np.ndarray, T: np.ndarray, positions, poses, camera, max_range: float, tree=None, mesh=None):
    """(GT observed mask or None, crop name, range or None, camera positions in the GT frame or None);
    `tree`: the cKDTree of G, `mesh`: its MeshSurface or None."""
    if poses is not None:
        poses = np.einsum("ij,njk->nik", T, np.asarray(poses, float).reshape(-1, 4, 4))
    pos = None
    if positions is not None:
        pos = transform_points(T, np.asarray(positions, float).reshape(-1, 3))
    elif poses is not None:
        pos = poses[:, :3, 3]
    if poses is not None and camera is not None and mesh is not None:
        return raycast_visibility_mask(G, poses, camera, max_range, mesh, tree=tree), "raycast", float(max_range), pos
    if poses is not None and camera is not None:
        return visibility_mask(G, poses, camera, max_range, tree=tree), "visibility", float(max_range), pos
    if pos is not None:
        return observed_mask(G, pos, max_range), "distance", float(max_range), pos
    return None, "none", None, None


def _spacing_warnings(thresholds, spacing: float) -> list[str]:
    out = []
    for t in thresholds:
        if np.isfinite(spacing) and t < 2 * spacing:
            msg = (f"F-score threshold {t * 100:g} cm is below twice the ground truth's spacing "
                   f"({spacing * 100:.1f} cm): its point-to-point precision and its recall measure the scan's "
                   f"sampling as much as the map")
            log.warning(msg)
            out.append(msg)
    return out


def evaluate_map(map_points: np.ndarray, gt_points: np.ndarray | GroundTruth, *, T_gt_world: np.ndarray | None = None,
                 observed_positions: np.ndarray | None = None, max_range: float = 15.0, icp: bool = False,
                 icp_method: Literal["point_to_point", "point_to_plane"] = "point_to_plane",
                 icp_max_distance: float = 0.5, icp_iterations: int = 50,
                 thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS,
                 gt_voxel_size: float | None = None, observed_poses: np.ndarray | None = None,
                 camera: StereoCamera | None = None, gt_normals: np.ndarray | None = None,
                 gt_mesh=None) -> MapMetrics:
    """Compare a map (N,3, world frame) with a ground-truth scan (M,3, GT frame), or with a
    `GroundTruth` built from one (`ground_truth`: its normals, mesh and voxel size are its own).

    `T_gt_world` (4x4) maps world points (map, camera positions and poses) into the GT frame
    (identity when None). Which GT points count for completeness (`crop` in the result):
    - `observed_poses` (K,4,4 camera poses T_w_c, world frame) with their `camera`: the points
      some camera sees within `max_range`: "raycast" with `gt_mesh` (`raycast_visibility_mask`: in
      its image, the ray to the point meets no triangle before it), else "visibility"
      (`visibility_mask`: in its image, not occluded by other scan points);
    - else `observed_positions` (K,3 camera positions, world frame; or the poses' positions):
      "distance", the points within `max_range` of a camera position;
    - else "none": the whole scan.
    With a crop, accuracy counts the map points within `max_range` of a camera position
    (`observed_positions`, else the poses'). Accuracy is point-to-mesh against `gt_mesh` (a
    `MeshSurface`, an Open3D TriangleMesh or (V, F), GT frame) when given, else point-to-plane
    with `gt_normals` (M,3; estimated from the scan when None); see the module doc.
    `icp` refines the alignment (map -> scan, `icp_method`, correspondences within
    `icp_max_distance`) before the final numbers; the numbers before ICP are in `.icp`.
    `gt_voxel_size` voxelises the scan first, so dense patches near the scanner do not dominate
    completeness.
    """
    T = np.eye(4) if T_gt_world is None else np.asarray(T_gt_world, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"T_gt_world must be 4x4, got {T.shape}")
    P = np.asarray(map_points, dtype=float).reshape(-1, 3)
    P = transform_points(T, P[np.isfinite(P).all(axis=1)])
    if isinstance(gt_points, GroundTruth):
        if gt_normals is not None or gt_voxel_size or gt_mesh is not None:
            raise ValueError("evaluate_map: a GroundTruth carries its own normals, mesh and voxel size; "
                             "give gt_normals, gt_voxel_size and gt_mesh to `ground_truth` instead")
        gt = gt_points
    else:
        gt = ground_truth(gt_points, gt_normals, gt_voxel_size, gt_mesh)
    G = gt.points
    obs, crop, rng, pos = _observed(G, T, observed_positions, observed_poses, camera, max_range, gt.tree, gt.mesh)
    G_obs = G if obs is None else G[obs]
    if len(G_obs) == 0:
        log.warning("no ground-truth point is observed (%s crop, %.1f m): completeness is undefined", crop, max_range)
    in_range = np.ones(len(P), bool) if pos is None else observed_mask(P, pos, max_range)

    icp_report = None
    if icp and len(P) >= 3 and len(G_obs) >= 3:
        method, acc0 = gt.distances(P[in_range])
        before = _summary(acc0[method], _nn_distances(G_obs, to_o3d(P)), thresholds)
        # target: the scan around the map (not the observed crop, whose border would pull the map)
        lo, hi = P.min(axis=0) - icp_max_distance, P.max(axis=0) + icp_max_distance
        target = gt.pcd.crop(o3d.geometry.AxisAlignedBoundingBox(lo, hi))
        T_corr, icp_report = _icp(P, target, icp_method, icp_max_distance, icp_iterations, before)
        P = transform_points(T_corr, P)

    method, acc = gt.distances(P[in_range])
    comp = _nn_distances(G_obs, to_o3d(P))
    s = _summary(acc[method], comp, thresholds)
    by_method = {k: dict(zip(("mean", "median", "p90"), _stats(v))) for k, v in acc.items()}
    f_pp = _summary(acc["point_to_point"], comp, thresholds)["fscore"]
    return MapMetrics(n_map=len(P), n_gt=len(G), n_gt_observed=len(G_obs), max_range=rng, crop=crop, icp=icp_report,
                      accuracy_method=method, n_map_evaluated=int(in_range.sum()), gt_spacing_m=gt.spacing,
                      accuracy_by_method=by_method, fscore_point_to_point=f_pp,
                      warnings=_spacing_warnings(thresholds, gt.spacing),
                      points_eval=P[in_range].astype(np.float32), map_errors=acc[method].astype(np.float32), **s)


def _icp(P: np.ndarray, target: o3d.geometry.PointCloud, method: str, max_dist: float, iterations: int,
         before: dict) -> tuple[np.ndarray, IcpReport]:
    reg = o3d.pipelines.registration
    src = to_o3d(P)
    if method == "point_to_plane":
        target = o3d.geometry.PointCloud(target)
        target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(3 * max_dist, 0.1), max_nn=30))
        est = reg.TransformationEstimationPointToPlane()
    elif method == "point_to_point":
        est = reg.TransformationEstimationPointToPoint()
    else:
        raise ValueError(f"icp_method must be point_to_point or point_to_plane, got {method!r}")
    e0 = reg.evaluate_registration(src, target, max_dist, np.eye(4))
    res = reg.registration_icp(src, target, max_dist, np.eye(4), est,
                               reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                                          max_iteration=iterations))
    Tc = np.asarray(res.transformation, dtype=float)
    log.info("ICP %s: fitness %.3f -> %.3f, RMSE %.4f -> %.4f m, correction %.4f m",
             method, e0.fitness, res.fitness, e0.inlier_rmse, res.inlier_rmse, np.linalg.norm(Tc[:3, 3]))
    rep = IcpReport(method=method, max_distance=float(max_dist),
                    fitness_before=float(e0.fitness), rmse_before=float(e0.inlier_rmse),
                    fitness_after=float(res.fitness), rmse_after=float(res.inlier_rmse),
                    T_correction=Tc.tolist(), correction_translation_m=float(np.linalg.norm(Tc[:3, 3])),
                    correction_rotation_deg=rotation_angle_deg(Tc[:3, :3]),
                    accuracy_mean_before=before["accuracy_mean"], accuracy_median_before=before["accuracy_median"],
                    completeness_median_before=before["completeness_median"], fscore_before=before["fscore"])
    return Tc, rep


def error_image(path, metrics: MapMetrics, **kwargs) -> None:
    """PNG of the map (top-down, GT frame) coloured by accuracy error; see `mapping.plots.error_image`."""
    from mapping import plots

    if metrics.points_eval is None or metrics.map_errors is None:
        raise ValueError("metrics carry no per-point errors")
    plots.error_image(path, metrics.points_eval, metrics.map_errors, **kwargs)
