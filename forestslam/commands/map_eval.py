"""`forest-slam map-eval`: compare a map (PLY) with a ground-truth scan; print the metrics, write JSON and a PNG."""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

import numpy as np

from forestslam.errors import UserError

log = logging.getLogger(__name__)

JSON_NAME = "map_eval.json"
PNG_NAME = "map_error.png"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "map-eval", help="compare a map with a ground-truth scan (accuracy, completeness, F-score, Chamfer)",
        description="Accuracy (map -> GT), completeness (GT -> map, within --max-range of the trajectory), "
                    "precision/recall/F-score at thresholds and Chamfer distance; optional ICP refinement.")
    p.add_argument("--map", required=True, type=Path, help="the map (PLY) in the world frame")
    p.add_argument("--gt", required=True, type=Path, help="the ground-truth scan (PLY)")
    p.add_argument("--gt-mesh", dest="gt_mesh", type=Path, default=None,
                   help="the ground truth's surface mesh (PLY, OBJ): accuracy point-to-mesh (default: "
                        "NAME.gt_mesh.ply beside NAME.gt_map.ply when there, as synth writes it; else "
                        "point-to-plane with the scan's normals)")
    p.add_argument("--T-gt-world", dest="T_gt_world", type=Path, default=None,
                   help="4x4 transform world -> GT frame: text (16 numbers, MATLAB [..;..] accepted), YAML or JSON")
    p.add_argument("--icp", action="store_true", help="refine the alignment with ICP (reports before and after)")
    p.add_argument("--icp-method", choices=["point_to_plane", "point_to_point"], default="point_to_plane")
    p.add_argument("--icp-max-distance", type=float, default=0.5, help="ICP correspondence distance (m)")
    p.add_argument("--max-range", type=float, default=15.0,
                   help="GT points farther than this from every camera are not counted for completeness (m); "
                        "use the map's range (forest-slam run logs it: 8 m for 480x300 BotanicGarden images)")
    p.add_argument("--trajectory", type=Path, default=None,
                   help="TUM trajectory (world frame) of the cameras, for the observed-region crop of the GT: "
                        "GT points within --max-range of a camera position (and map points within it count "
                        "for accuracy)")
    p.add_argument("--gt-trajectory", dest="gt_trajectory", type=Path, default=None,
                   help="ground-truth TUM trajectory of the same camera: the map's world is aligned to it by "
                        "the SE(3) alignment of --trajectory (as `forest-slam run` does), before --T-gt-world")
    p.add_argument("--calib", type=Path, default=None,
                   help="stereo calibration YAML; with --trajectory the crop keeps only the GT points some camera "
                        "sees (in its image, not occluded: ray-cast against the mesh when there is one) within "
                        "--max-range")
    p.add_argument("--max-views", type=int, default=300,
                   help="at most this many (evenly spaced) trajectory poses for the visibility crop (default 300)")
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.05, 0.10, 0.20], help="F-score thresholds (m)")
    p.add_argument("--gt-voxel", type=float, default=None, help="voxelise the GT scan first (m)")
    p.add_argument("--no-mesh", dest="no_mesh", action="store_true",
                   help="ignore a mesh beside the scan: accuracy point-to-plane, the observed region by the "
                        "scan-only occlusion test")
    p.add_argument("--out", type=Path, default=None, help=f"folder for {JSON_NAME} and {PNG_NAME} (default: the map's folder)")
    p.set_defaults(func=run)


def read_transform(path: Path) -> np.ndarray:
    """A 4x4 rigid transform from a text, YAML or JSON file; UserError naming the file otherwise."""
    if not path.is_file():
        raise UserError(f"transform file not found: {path}")
    text = path.read_text()
    data = None
    if path.suffix.lower() in (".yaml", ".yml", ".json"):
        import yaml  # JSON is YAML

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise UserError(f"transform file {path} is not valid YAML/JSON: {e}") from None
        if isinstance(data, dict):
            for key in ("T_gt_world", "T", "transform", "matrix", "data"):
                if key in data:
                    data = data[key]
                    break
            else:
                if len(data) == 1:
                    data = next(iter(data.values()))
                else:
                    raise UserError(f"transform file {path}: expected a key T_gt_world (or a single 4x4 matrix), "
                                    f"found keys {sorted(data)}")
        try:
            vals = np.asarray(data, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise UserError(f"transform file {path}: the matrix is not a list of numbers") from None
    else:
        cleaned = text
        for ch in "[],;":
            cleaned = cleaned.replace(ch, " ")
        try:
            vals = np.array([float(x) for line in cleaned.splitlines()
                             if not line.strip().startswith("#") for x in line.split()])
        except ValueError:
            raise UserError(f"transform file {path}: not a list of numbers") from None
    if vals.size == 12:
        vals = np.concatenate([vals, [0, 0, 0, 1]])
    if vals.size != 16:
        raise UserError(f"transform file {path}: expected a 4x4 matrix (16 numbers, or 12 for 3x4), got {vals.size}")
    T = vals.reshape(4, 4)
    if not np.isfinite(T).all():
        raise UserError(f"transform file {path}: matrix has non-finite entries")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise UserError(f"transform file {path}: last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise UserError(f"transform file {path}: the 3x3 block is not a rotation (rigid transform expected)")
    return T


def _camera_poses(traj, calib_path: Path, max_views: int):
    """Rectified-left-camera poses (at most `max_views`, evenly spaced) and camera for the visibility crop."""
    from forestslam.datasets.calibration import StereoCalibration
    from forestslam.config import load_config

    cal_cfg = load_config(None, calibration=calib_path).calibration
    calib = StereoCalibration.from_config(cal_cfg)
    if traj.frame in ("body", calib.body_name):
        T_x_rect = calib.T_body_rectleft
    else:
        if traj.frame not in ("left_camera", "left", "camera"):
            log.warning("trajectory %s describes %r: taken as the left camera", traj.frame, traj.frame)
        T_x_rect = calib.T_left_rectleft
    idx = np.unique(np.linspace(0, len(traj) - 1, min(len(traj), max(1, max_views))).round().astype(int))
    return traj.poses[idx] @ T_x_rect, calib.rectified_camera


def _clean(o):
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    return o


def _read_inputs(args: argparse.Namespace):
    """The map's points and the ground truth (scan points, normals, mesh or None, the mesh's path)."""
    from mapping.fusion import MapFileError, read_gt, read_ply

    mesh_path = args.gt_mesh
    if mesh_path is None and not args.no_mesh:
        name = args.gt.name
        if name.endswith("gt_map.ply"):
            cand = args.gt.with_name(name[: -len("gt_map.ply")] + "gt_mesh.ply")
            mesh_path = cand if cand.is_file() else None
    try:
        map_pcd = read_ply(args.map, what="map")
        G, N, mesh = read_gt(args.gt, mesh_path)
    except MapFileError as e:
        raise UserError(str(e)) from None
    return np.asarray(map_pcd.points), G, N, mesh, mesh_path


def _transform(args: argparse.Namespace, traj) -> np.ndarray | None:
    """World -> GT frame: --T-gt-world after the trajectory's alignment to --gt-trajectory."""
    T = read_transform(args.T_gt_world) if args.T_gt_world else None
    if args.gt_trajectory is None:
        return T
    from forestslam.datasets.trajectory import Trajectory
    from forestslam.outputs import alignment_transform

    if traj is None:
        raise UserError("--gt-trajectory needs --trajectory (the map's trajectory, to align with it)")
    gt = Trajectory.read_tum(args.gt_trajectory)
    if gt.frame and traj.frame and gt.frame != traj.frame:
        log.warning("--trajectory describes %r, --gt-trajectory %r: aligned as they are", traj.frame, gt.frame)
    A = alignment_transform(traj, gt)
    return A if T is None else T @ A


def run(args: argparse.Namespace) -> int:
    from frontend.io import write_text_atomic
    from mapping.evaluate import error_image, evaluate_map

    if args.max_range <= 0:
        raise UserError(f"--max-range must be positive, got {args.max_range}")
    if any(t <= 0 for t in args.thresholds):
        raise UserError(f"--thresholds must be positive, got {args.thresholds}")
    map_pts, G, N, mesh, mesh_path = _read_inputs(args)
    positions = poses = camera = traj = None
    if args.trajectory:
        from forestslam.datasets.trajectory import Trajectory

        traj = Trajectory.read_tum(args.trajectory)
        positions = traj.positions
        if args.calib:
            poses, camera = _camera_poses(traj, args.calib, args.max_views)
    else:
        if args.calib:
            raise UserError("--calib needs --trajectory (the camera poses for the visibility crop)")
        log.warning("no --trajectory: completeness counts the whole ground-truth scan (no observed-region crop)")
    T = _transform(args, traj)

    m = evaluate_map(map_pts, G, T_gt_world=T, gt_normals=N, gt_mesh=mesh,
                     observed_positions=positions, max_range=args.max_range, icp=args.icp,
                     icp_method=args.icp_method, icp_max_distance=args.icp_max_distance,
                     thresholds=tuple(args.thresholds), gt_voxel_size=args.gt_voxel,
                     observed_poses=poses, camera=camera)
    out = args.out if args.out is not None else args.map.parent
    out.mkdir(parents=True, exist_ok=True)
    report = {"map": str(args.map), "gt": str(args.gt), "gt_mesh": None if mesh_path is None else str(mesh_path),
              "T_gt_world": None if T is None else T.tolist(),
              "trajectory": str(args.trajectory) if args.trajectory else None, **m.to_dict()}
    write_text_atomic(out / JSON_NAME, json.dumps(_clean(report), indent=2) + "\n")
    traj_plot = None
    if positions is not None:
        from frontend.geometry import transform_points

        pos = positions if T is None else transform_points(T, positions)
        if m.icp is not None:
            pos = transform_points(np.asarray(m.icp.T_correction), pos)
        traj_plot = {"trajectory": pos}
    error_image(out / PNG_NAME, m, max_error=max(args.thresholds), trajectories=traj_plot)
    print(m.table())
    print(f"wrote {out / JSON_NAME} and {out / PNG_NAME}")
    return 0
