"""Outputs, the last stage of a run: trajectories (TUM), maps (PLY) and their comparison with a
ground-truth scan, slam.bag, local_ba.csv, plots, metrics.json and the report, all written into
the run's folder (atomically, file by file)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from forestslam.config import Config
from forestslam.errors import UserError
from forestslam.datasets.trajectory import Trajectory
from frontend.geometry import inv_T
from frontend.io import write_text_atomic

log = logging.getLogger("forestslam.outputs")

TRAJECTORY_FILES = {
    "odometry": "trajectory_odometry.tum",
    "ba": "trajectory_ba.tum",
    "slam": "trajectory_slam.tum",
}


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if hasattr(o, "__dataclass_fields__"):
        from dataclasses import asdict

        return asdict(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: Path, data: dict[str, Any]) -> None:
    text = json.dumps(data, indent=2, default=_json_default, allow_nan=True)
    write_text_atomic(path, text + "\n")


def plain(metrics: dict[str, Any]) -> dict[str, Any]:
    """The metrics as plain JSON types (what metrics.json holds)."""
    return json.loads(json.dumps(metrics, default=_json_default))


def find_gt_map(cfg: Config, sequence_path: Path) -> Path | None:
    if cfg.eval.gt_map:
        p = Path(cfg.eval.gt_map)
        if not p.is_file():
            raise UserError(f"eval.gt_map: ground-truth map not found: {p}")
        return p
    p = sequence_path
    cand = p.with_name(p.stem + ".gt_map.ply") if p.suffix else p / "gt_map.ply"
    return cand if cand.is_file() else None


def find_gt_mesh(cfg: Config, gt_map: Path) -> Path | None:
    """`eval.gt_mesh`, else the surface mesh beside the scan (NAME.gt_mesh.ply beside NAME.gt_map.ply,
    gt_mesh.ply beside gt_map.ply, as `forest-slam synth` writes them); None when there is none."""
    if cfg.eval.gt_mesh:
        p = Path(cfg.eval.gt_mesh)
        if not p.is_file():
            raise UserError(f"eval.gt_mesh: ground-truth mesh not found: {p}")
        return p
    name = gt_map.name
    stem = name[: -len("gt_map.ply")] if name.endswith("gt_map.ply") else None
    cand = None if stem is None else gt_map.with_name(stem + "gt_mesh.ply")
    return cand if cand is not None and cand.is_file() else None


def write_trajectories(out: Path, cam_traj: dict[str, Trajectory], sequence: str, features: str,
                       mode: str) -> str:
    """One TUM file per trajectory, plus trajectory_optimised.tum (the best one); returns its name."""
    for name, traj in cam_traj.items():
        traj.comment = [f"forest-slam {name} trajectory of the left camera (OpenCV frame) in the world of the "
                        f"first rectified left camera; sequence {sequence}, features {features}, mode {mode}"]
        traj.write_tum(out / TRAJECTORY_FILES[name])
    best = "slam" if "slam" in cam_traj else ("ba" if "ba" in cam_traj else "odometry")
    if best != "odometry":
        cam_traj[best].write_tum(out / "trajectory_optimised.tum")
    return best


def write_report(out: Path) -> None:
    try:
        from forestslam.reporting.report import write_report as _write

        _write(out)
    except Exception:  # the report is a view of what is written; a failure there must not lose the run
        log.exception("writing report.html failed")


def alignment_transform(est: Trajectory, gt: Trajectory) -> np.ndarray:
    """SE(3) Umeyama alignment T_gt_est of the estimate onto the ground truth at common stamps.

    Positions alone leave the rotation about a straight path undetermined, so each pose also
    contributes the tips of its unit x and y axes: the alignment uses orientation as well."""
    from evo.core.geometry import umeyama_alignment

    gt_i, covered = gt.interpolate(est.stamps)
    if covered.sum() < 2:
        return np.eye(4)
    Pe, Pg = est.poses[covered], gt_i.poses

    def pts(P: np.ndarray) -> np.ndarray:
        return np.concatenate([P[:, :3, 3], P[:, :3, 3] + P[:, :3, 0], P[:, :3, 3] + P[:, :3, 1]])

    r, t, _ = umeyama_alignment(pts(Pe).T, pts(Pg).T, False)
    T = np.eye(4)
    T[:3, :3] = r
    T[:3, 3] = t
    return T


def write_maps(cfg: Config, maps: dict[str, Any], kf_poses_by_name: dict[str, dict[int, np.ndarray]], best: str,
               out: Path, bag: Path, cam_traj: dict[str, Trajectory], gt: Trajectory | None, camera, *,
               max_range: float) -> dict[str, Any]:
    """Write the maps of the best and the odometry-only trajectories (`maps` by trajectory name,
    in the run's world: the first rectified left camera, the world of the trajectories) as PLYs,
    slam.bag and the top-down picture, and compare them with the ground-truth scan when there is
    one, over what the keyframe cameras could see within `max_range` m."""
    from mapping.fusion import write_ply

    result: dict[str, Any] = {}
    for name, pcd in maps.items():
        write_ply(out / ("map.ply" if name == best else f"map_{name}.ply"), pcd)
        result[f"{name}_points"] = len(pcd.points)
    best_pcd = maps[best]
    best_pts = np.asarray(best_pcd.points)
    best_rgb = (np.asarray(best_pcd.colors) * 255).round().astype(np.uint8)
    if cfg.mapping.write_bag:
        from forestslam.reporting.slambag import bag_name, write_slam_bag

        fmt = cfg.mapping.bag_format
        write_slam_bag(out / bag_name(fmt), {k: (t.stamps, t.poses) for k, t in cam_traj.items()}, best_pts, best_rgb,
                       path_snapshots=cfg.mapping.bag_path_snapshots, fmt=fmt)
    T_gt_est = alignment_transform(cam_traj[best], gt) if gt is not None else None
    try:
        from mapping.plots import top_down

        gt_est = None if gt is None else gt.transformed(T_left=inv_T(T_gt_est)).positions
        top_down(out / "map_topdown.png", best_pts, best_rgb, {k: t.positions for k, t in cam_traj.items()},
                 gt=gt_est)
    except Exception:
        log.exception("map picture failed")
    gt_map = find_gt_map(cfg, bag)
    if gt_map is not None and gt is not None:
        result["eval"] = _evaluate_maps(cfg, maps, gt_map, cam_traj, kf_poses_by_name, camera, gt, out, best,
                                        max_range)
    elif gt_map is None:
        log.info("no ground-truth map for %s (set eval.gt_map): map not evaluated", bag)
    return result


MAX_VISIBILITY_POSES = 60


def _evaluate_maps(cfg: Config, maps, gt_map: Path, cam_traj, kf_poses_by_name, camera, gt: Trajectory,
                   out: Path, best: str, max_range: float) -> dict[str, Any]:
    """Compare maps with the ground-truth scan. Each map lives in its estimate's world; the
    transform into the scan's world is the SE(3) alignment of that trajectory to the ground truth
    (then `eval.T_gt_world` where the scan has a world of its own, as BotanicGarden's T_1008_01_<seq>).
    Completeness counts the scan points the keyframe cameras could see within the map's range,
    accuracy the map points within that range of a keyframe; point-to-mesh where the scan has a
    mesh (`find_gt_mesh`), else point-to-plane."""
    from mapping.evaluate import error_image, evaluate_map, ground_truth

    from mapping.fusion import read_gt

    gt_pts, gt_normals, gt_mesh = read_gt(gt_map, find_gt_mesh(cfg, gt_map))
    surface = ground_truth(gt_pts, gt_normals, gt_mesh=gt_mesh)     # one spacing and KD-tree for every map
    res = {}
    for name, pcd in maps.items():
        traj = cam_traj[name]
        T_gt_est = alignment_transform(traj, gt)
        if cfg.eval.T_gt_world is not None:
            T_gt_est = np.asarray(cfg.eval.T_gt_world) @ T_gt_est
        kf = kf_poses_by_name[name]
        ids = sorted(kf)
        if len(ids) > MAX_VISIBILITY_POSES:  # about 1 s each; an even subset sees the same region
            ids = [ids[k] for k in np.linspace(0, len(ids) - 1, MAX_VISIBILITY_POSES).round().astype(int)]
        m = evaluate_map(np.asarray(pcd.points), surface, T_gt_world=T_gt_est,
                         observed_poses=np.stack([kf[i] for i in ids]), camera=camera,
                         observed_positions=np.stack([kf[i][:3, 3] for i in sorted(kf)]), max_range=max_range)
        res[name] = m.to_dict()
        if name == best:
            try:
                error_image(out / "map_error.png", m)
            except Exception:
                log.exception("map error picture failed")
    return res


def write_local_ba(out: Path, stats: list) -> None:
    """local_ba.csv: what local BA did at each keyframe (backend.LocalBAStats), and its picture."""
    from dataclasses import asdict

    rows = [asdict(st) for st in stats]
    cols = list(rows[0])
    lines = [",".join(cols)] + [",".join(f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c]) for c in cols)
                                for r in rows]
    write_text_atomic(out / "local_ba.csv", "\n".join(lines) + "\n")
    try:
        from forestslam.reporting.plots import plot_local_ba

        plot_local_ba(np.array([r["kf_id"] for r in rows]), np.array([r["time_ms"] for r in rows]),
                      np.array([r["n_observations"] for r in rows]), out / "local_ba.png")
    except Exception:
        log.exception("local BA plot failed")


def write_plots(out: Path, cam_traj: dict[str, Trajectory], gt: Trajectory | None, loops: list[tuple[int, int]],
                kf_frame_index: dict[int, int], metrics: dict[str, Any]) -> None:
    try:
        from forestslam.reporting import plots
    except ImportError:
        return
    try:
        plots.plot_run(out, cam_traj, gt, loops=loops, kf_frame_index=kf_frame_index, metrics=metrics)
    except Exception:
        log.exception("plots failed")
