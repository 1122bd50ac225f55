"""The batch run: one sequence in, an optimised trajectory, a map, metrics and a report out.

Data flow (DESIGN.md): raw StereoFrame -> degradation (ablations) -> rectification -> Tracker
-> keyframes -> {back end (local BA), loop closing (-> loop factors, global optimisation),
mapping (per-keyframe clouds)}; at the end the back end's poses re-anchor every frame, the
map is fused, trajectories are evaluated against the ground truth and a report is written.

Every run computes, from the same front-end output, the odometry-only baseline (the original
Forest SLAM system), the BA-only trajectory (a second back end that never sees loops) and, with
loop closing on, the full SLAM trajectory.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from forestslam.calibration import StereoCalibration
from forestslam.config import Config, dump_config
from forestslam.errors import UserError
from forestslam.trajectory import Trajectory
from frontend.geometry import inv_T
from frontend.io import write_text_atomic
from frontend.stats import summary
from frontend.types import FrameResult, Keyframe

log = logging.getLogger("forestslam.pipeline")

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


def find_calibration(cfg: Config, sequence_path: Path, calibration_file: Path | None = None) -> StereoCalibration | None:
    """Calibration from an explicit file, else the config, else `<stem>.calib.yaml` beside the sequence."""
    if calibration_file is not None:
        from forestslam.kalibr import read_calibration   # our layout or a Kalibr camchain

        return StereoCalibration.from_config(read_calibration(calibration_file))
    if cfg.calibration is not None:
        return StereoCalibration.from_config(cfg.calibration)
    return None  # the sequence reader looks beside the bag


def find_gt_map(cfg: Config, sequence_path: Path) -> Path | None:
    if cfg.eval.gt_map:
        p = Path(cfg.eval.gt_map)
        if not p.is_file():
            raise UserError(f"eval.gt_map: ground-truth map not found: {p}")
        return p
    p = sequence_path
    cand = p.with_name(p.stem + ".gt_map.ply") if p.suffix else p / "gt_map.ply"
    return cand if cand.is_file() else None


class _RunLog:
    """Attach a file handler writing the run's log into the output folder for the run's duration."""

    def __init__(self, path: Path):
        self.path = path
        self.handler = logging.FileHandler(path, mode="w")
        self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        self.handler.setLevel(logging.DEBUG)

    def __enter__(self):
        root = logging.getLogger()
        root.addHandler(self.handler)
        if root.level > logging.INFO or root.level == logging.NOTSET:
            root.setLevel(logging.INFO)
        return self

    def __exit__(self, *exc):
        logging.getLogger().removeHandler(self.handler)
        self.handler.close()


@dataclass
class _FrameRecord:
    index: int
    stamp: float
    T_w_c: np.ndarray       # odometry pose (rectified left camera)
    ref_kf_id: int | None
    T_kf_c: np.ndarray | None
    status: str
    ok: bool = True

    @classmethod
    def from_result(cls, res: FrameResult) -> "_FrameRecord":
        return cls(res.index, res.stamp, res.T_w_c.copy(), res.ref_kf_id,
                   None if res.T_kf_c is None else res.T_kf_c.copy(), res.status, bool(res.ok))


@dataclass
class RunState:
    frames: list[_FrameRecord] = field(default_factory=list)
    kf_stamps: dict[int, float] = field(default_factory=dict)
    kf_frame_index: dict[int, int] = field(default_factory=dict)
    kf_odometry: dict[int, np.ndarray] = field(default_factory=dict)
    timings: dict[str, list[float]] = field(default_factory=dict)
    loops: list[dict[str, Any]] = field(default_factory=list)

    def time(self, key: str, ms: float) -> None:
        self.timings.setdefault(key, []).append(ms)


def anchored_trajectory(state: RunState, kf_poses: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's pose from its reference keyframe's optimised pose and the front-end relative pose."""
    stamps, poses = [], []
    for fr in state.frames:
        if fr.ref_kf_id is not None and fr.ref_kf_id in kf_poses and fr.T_kf_c is not None:
            T = kf_poses[fr.ref_kf_id] @ fr.T_kf_c
        elif fr.ref_kf_id is not None and fr.ref_kf_id in kf_poses and fr.ref_kf_id in state.kf_odometry:
            T = kf_poses[fr.ref_kf_id] @ inv_T(state.kf_odometry[fr.ref_kf_id]) @ fr.T_w_c
        else:
            T = fr.T_w_c
        stamps.append(fr.stamp)
        poses.append(T)
    return np.asarray(stamps), np.stack(poses) if poses else np.zeros((0, 4, 4))


def _loop_ground_truth(state: RunState, gt_cam: Trajectory | None, closer, cfg: Config) -> dict[str, Any] | None:
    """Which accepted loops are true revisits, how many true revisits were found (loop.evaluation).

    `gt_cam`: ground truth of the camera the keyframes are in (the rectified left camera)."""
    from loop.evaluation import Thresholds, evaluate_loops

    if gt_cam is None or not state.kf_stamps:
        return None
    ids = sorted(state.kf_stamps)
    gt_kf, covered = gt_cam.interpolate(np.array([state.kf_stamps[i] for i in ids]))
    gt = {i: T for i, T in zip([i for i, c in zip(ids, covered) if c], gt_kf.poses)}
    th = Thresholds(max_dist_m=cfg.eval.revisit_max_dist_m, max_angle_deg=cfg.eval.revisit_max_angle_deg,
                    exclude_kf=cfg.loop.exclude_recent_kf, exclude_s=cfg.loop.exclude_recent_s)
    res = evaluate_loops(state.kf_stamps, gt, state.loops, th, candidates=closer.candidate_log())
    res.pop("loops", None)  # per-loop rows are in loop_diagnostics.json
    return res


def run_sequence(cfg: Config, bag: str | os.PathLike, out: str | os.PathLike, *, progress: bool = True,
                 calibration_file: str | os.PathLike | None = None, overwrite: bool = False,
                 atomic: bool = True, rerun: str | os.PathLike | None = None) -> dict[str, Any]:
    """Run the whole pipeline on one sequence; returns the metrics written to `out/metrics.json`.

    With `atomic` (the default) the run is written into a temporary folder beside `out` and
    renamed onto it when complete (forestslam.runfolder): a folder holding an earlier run is
    refused unless `overwrite`; a failed or interrupted run leaves `out` as it was. `atomic=False`
    writes straight into `out` (for sweeps, whose study folder is atomic as a whole).
    `rerun`: also write a Rerun recording (.rrd) there (forestslam.rerun_out)."""
    from forestslam.runfolder import check_output_folder, output_folder
    from forestslam.sequence import open_sequence

    bag = Path(bag)
    out = Path(out)
    # bad input (sequence, calibration, weights) fails here, before anything in `out` is touched
    calib = find_calibration(cfg, bag, Path(calibration_file) if calibration_file else None)
    seq = open_sequence(bag, cfg.dataset, calibration=calib)
    if seq.calibration is None:
        raise UserError(f"{bag}: no calibration: give --calib FILE, a `calibration:` section in the config, "
                        f"or put {bag.stem}.calib.yaml beside the bag")
    fe = _make_frontend(cfg)
    if atomic:
        check_output_folder(out, overwrite)
    if not atomic:
        return _run_logged(cfg, seq, fe, bag, out, progress, out, rerun)
    with output_folder(out, overwrite, "run") as tmp:
        metrics = _run_logged(cfg, seq, fe, bag, tmp, progress, out, rerun)
    log.info("run written: %s", out)
    return metrics


def _inside(path: str | os.PathLike | None, out: Path, folder: Path) -> Path | None:
    """`path`, moved into the folder being written when it lies inside `out` (e.g. `--rerun OUT/run.rrd`)."""
    if path is None:
        return None
    p = Path(path).absolute()
    try:
        return folder / p.relative_to(out.absolute())
    except ValueError:
        return p


def _run_logged(cfg: Config, seq, fe, bag: Path, folder: Path, progress: bool, out: Path,
                rerun=None) -> dict[str, Any]:
    """`_run` into `folder` with config.yaml and run.log there; failures and interruptions are logged."""
    folder.mkdir(parents=True, exist_ok=True)
    write_text_atomic(folder / "config.yaml", dump_config(cfg))
    with _RunLog(folder / "run.log"):
        try:
            return _run(cfg, seq, fe, bag, folder, progress, _inside(rerun, out, folder))
        except KeyboardInterrupt:
            log.error("run interrupted (SIGINT/KeyboardInterrupt); %s was not written, the partial outputs "
                      "in %s are incomplete", out, folder)
            raise
        except UserError as e:
            log.error("run failed: %s", e)
            raise
        except Exception:
            log.exception("run failed")
            raise


def check_tracking_health(stats: dict[str, Any], n_frames: int, n_failed: int, cfg: Config, bag: Path) -> None:
    """A run whose tracking never initialised, or failed on more than `odometry.max_failed_fraction`
    of its frames, is an error (UserError with the reason): its trajectory would not be a result."""
    if n_frames == 0:
        return
    n_noinit = int(stats.get("not_initialised", 0))
    if n_noinit >= n_frames:
        raise UserError(f"{bag}: tracking never initialised: {n_noinit} of {n_frames} frames had fewer than "
                        f"{cfg.odometry.min_inliers} stereo points (odometry.min_inliers); are the images "
                        f"dark, blank or of the wrong topic?")
    limit = cfg.odometry.max_failed_fraction
    if n_failed > limit * n_frames:
        raise UserError(f"{bag}: tracking failed on {n_failed} of {n_frames} frames ({100.0 * n_failed / n_frames:.0f} %, "
                        f"more than odometry.max_failed_fraction = {limit:g}); the trajectory is not usable")


def _make_frontend(cfg: Config):
    from frontend.features import create_frontend

    fcfg = cfg.features
    if cfg.device != "auto" and fcfg.device == "auto":
        fcfg = fcfg.model_copy(update={"device": cfg.device})
    return create_frontend(fcfg)


def _run(cfg: Config, seq, fe, bag: Path, out: Path, progress: bool, rerun=None) -> dict[str, Any]:
    from frontend.degrade import apply_degradation

    t_start = time.perf_counter()
    calib = seq.calibration
    camera = calib.rectified_camera
    T_left_rect = calib.T_left_rectleft          # rectified left camera in the raw left camera
    T_rect_left = inv_T(T_left_rect)
    log.info("sequence %s: %d stereo pairs, %dx%d, features %s, mode %s", bag, len(seq), camera.width,
             camera.height, cfg.features.name, cfg.mode)

    gaps = list(getattr(seq, "stamp_gaps", []))
    if gaps:  # the tracker's motion model scales its prediction by each gap's length (Tracker._predict)
        log.warning("%d stamp gap(s) longer than %.1f frame periods, about %d frames missing: %s", len(gaps),
                    cfg.dataset.max_gap_periods, sum(g["frames_missing"] for g in gaps),
                    ", ".join(f"after frame {g['after_frame']} ({g['gap_s']:.3f} s)" for g in gaps[:10]))

    stereo_mode = cfg.mode == "stereo"
    if stereo_mode:
        from frontend.tracker import Tracker

        tracker = Tracker(fe, camera, cfg.stereo, cfg.odometry)
    else:
        from frontend.mono import MonoTracker

        tracker = MonoTracker(fe, camera.K, cfg.odometry)
    recorder = None
    if rerun is not None:
        from forestslam.rerun_out import RerunRecorder

        recorder = RerunRecorder(rerun, camera, tracker=tracker)

    use_backend = stereo_mode and cfg.backend.enabled
    use_loop = use_backend and cfg.loop.enabled
    use_map = stereo_mode and cfg.mapping.enabled
    map_skipped = None
    if cfg.mapping.enabled and not stereo_mode:
        map_skipped = ("monocular mode has no stereo depth, and building the map from a LiDAR topic "
                       "is not implemented yet: no map.ply for this run")
        log.warning(map_skipped)
    backend = backend_ba = closer = builder = stereo_for_map = None
    if use_backend:
        from backend import Backend

        backend = Backend(cfg.backend, camera)
        if use_loop:
            backend_ba = Backend(cfg.backend, camera)   # the BA-only comparison: never sees a loop
            from loop.closer import LoopCloser

            closer = LoopCloser(cfg.loop, fe, camera, cfg.odometry)
    if use_map:
        from mapping.cloud import keyframe_cloud
        from mapping.fusion import MapBuilder
        from frontend.stereo import StereoMatcher

        builder = MapBuilder(cfg.mapping)
        stereo_for_map = StereoMatcher(cfg.stereo, camera)

    state = RunState()
    n_total = len(seq)
    bar = tqdm(total=n_total, desc="forest-slam", unit="frame", disable=not progress, dynamic_ncols=True)
    for frame in seq:
        t0 = time.perf_counter()
        frame = apply_degradation(frame, cfg.degradation)
        frame = calib.rectify(frame)
        state.time("rectify_ms", (time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        res: FrameResult | None = tracker.track(frame)
        if res is None:  # skipped by odometry.frame_interval (the original system's fixed interval)
            bar.update(1)
            continue
        state.time("track_ms", (time.perf_counter() - t0) * 1e3)
        for k, v in res.timings_ms.items():
            state.time(f"frontend_{k}_ms", v)
        state.frames.append(_FrameRecord.from_result(res))
        if recorder is not None:
            recorder.log_frame(res, frame, {"rectify": state.timings["rectify_ms"][-1],
                                            "track": state.timings["track_ms"][-1]})
        kf: Keyframe | None = res.keyframe
        if kf is not None:
            state.kf_stamps[kf.id] = kf.stamp
            state.kf_frame_index[kf.id] = kf.frame_index
            state.kf_odometry[kf.id] = kf.T_w_c.copy()
            if builder is not None:
                t0 = time.perf_counter()
                disp = res.disparity
                if disp is None:
                    disp = stereo_for_map.compute_disparity(frame.left, frame.right)
                builder.add(kf.id, keyframe_cloud(frame.left, disp, camera, cfg.mapping))
                state.time("map_insert_ms", (time.perf_counter() - t0) * 1e3)
            if backend is not None:
                t0 = time.perf_counter()
                backend.add_keyframe(kf)
                state.time("local_ba_total_ms", (time.perf_counter() - t0) * 1e3)
            if backend_ba is not None:
                backend_ba.add_keyframe(kf)
            if closer is not None:
                t0 = time.perf_counter()
                est = backend.keyframe_pose(kf.id)
                constraints = closer.process(kf, est)
                state.time("loop_total_ms", (time.perf_counter() - t0) * 1e3)
                for c in constraints:
                    backend.add_loop(c.i, c.j, c.T_i_j, closer.noise_sigmas())
                    state.loops.append({"i": c.i, "j": c.j, "n_inliers": c.n_inliers,
                                        "inlier_ratio": c.inlier_ratio, "reproj_error_px": c.reproj_error_px,
                                        "T_i_j": c.T_i_j.tolist()})
                if constraints:
                    t0 = time.perf_counter()
                    backend.optimize_global(full_ba=False)   # the final BA runs once, at the end
                    closer.update_poses(backend.keyframe_poses())
                    state.time("global_opt_ms", (time.perf_counter() - t0) * 1e3)
            if recorder is not None:
                recorder.log_keyframe(kf, len(state.loops), {k[:-3]: state.timings[k][-1] for k in (
                    "map_insert_ms", "local_ba_total_ms", "loop_total_ms") if k in state.timings})
            # the keyframe packet is owned by the stages now; drop image-sized data
        res.disparity = None
        bar.update(1)
        bar.set_postfix(kf=len(state.kf_stamps), loops=len(state.loops), status=res.status, refresh=False)
    bar.close()
    if not state.frames:
        raise UserError(f"{bag}: no frames were read (check dataset.start/end/max_frames)")
    check_tracking_health(dict(getattr(tracker, "stats", {})), len(state.frames),
                          sum(1 for f in state.frames if not f.ok), cfg, bag)

    # --- final optimisation and trajectories ------------------------------------------------
    trajectories: dict[str, Trajectory] = {}
    stamps = np.array([f.stamp for f in state.frames])
    odo = np.stack([f.T_w_c for f in state.frames])
    trajectories["odometry"] = Trajectory(stamps, odo, "left_camera")
    kf_poses_by_name: dict[str, dict[int, np.ndarray]] = {"odometry": dict(state.kf_odometry)}
    for name, be in (("ba", backend_ba if use_loop else backend), ("slam", backend if use_loop else None)):
        if be is None:
            continue
        t0 = time.perf_counter()
        be.optimize_global()
        state.time(f"final_global_opt_{name}_ms", (time.perf_counter() - t0) * 1e3)
        kf_poses = be.keyframe_poses()
        kf_poses_by_name[name] = kf_poses
        s, P = anchored_trajectory(state, kf_poses)
        trajectories[name] = Trajectory(s, P, "left_camera")
    # report the physical (raw) left camera: T_w_left = T_w_rect @ T_rect_left, world = first rectified frame
    cam_traj = {k: t.transformed(T_right=T_rect_left, frame="left_camera") for k, t in trajectories.items()}
    for name, traj in cam_traj.items():
        traj.comment = [f"forest-slam {name} trajectory of the left camera (OpenCV frame) in the world of the "
                        f"first rectified left camera; sequence {bag.name}, features {cfg.features.name}, "
                        f"mode {cfg.mode}"]
        traj.write_tum(out / TRAJECTORY_FILES[name])
    best = "slam" if "slam" in cam_traj else ("ba" if "ba" in cam_traj else "odometry")
    if best != "odometry":
        cam_traj[best].write_tum(out / "trajectory_optimised.tum")

    # --- metrics ------------------------------------------------------------------------------
    metrics: dict[str, Any] = {
        "sequence": str(bag), "features": cfg.features.name, "mode": cfg.mode,
        "frames": len(state.frames), "keyframes": len(state.kf_stamps),
        "tracking": dict(getattr(tracker, "stats", {})),
        "best_trajectory": best,
        "unpaired": dict(getattr(seq, "stats", {})),
        "stamp_gaps": list(getattr(seq, "stamp_gaps", [])),
    }
    if backend is not None:
        metrics["backend"] = backend.metrics()
        if backend_ba is not None:
            metrics["backend_ba_only"] = backend_ba.metrics()
    if closer is not None:
        lm = closer.metrics()
        lm["accepted_loops"] = state.loops
        metrics["loop"] = lm
        write_json(out / "loop_diagnostics.json", closer.diagnostics())
    gt = seq.ground_truth
    if gt is not None:
        from forestslam.evaluation import evaluate, segment_length

        seg = segment_length(gt.path_length(), cfg.eval)
        metrics["rpe_segment_m"] = seg
        metrics["trajectories"] = {}
        for name, traj in cam_traj.items():
            m = evaluate(traj, gt, segment_m=seg, mono=cfg.mode == "mono", name=name)
            metrics["trajectories"][name] = m
        if closer is not None:
            metrics["loop"]["ground_truth"] = _loop_ground_truth(state, gt.transformed(T_right=T_left_rect),
                                                                  closer, cfg)
    # --- map -----------------------------------------------------------------------------------
    if builder is not None:
        t0 = time.perf_counter()
        metrics["map"] = _write_maps(cfg, builder, kf_poses_by_name, best, out, bag, cam_traj, gt, camera)
        state.time("mapping_ms", (time.perf_counter() - t0) * 1e3)
    if map_skipped:
        metrics["map"] = {"skipped": map_skipped}
    metrics["timings"] = {k: summary(v) for k, v in state.timings.items()}
    ba_ms = state.timings.get("local_ba_total_ms", [])
    if ba_ms:
        n = min(100, max(1, len(ba_ms) // 2))   # the first and last 100 keyframes (halves of shorter runs)
        metrics["timings"]["local_ba_first_last"] = {
            "n_each": n, "first_median_ms": float(np.median(ba_ms[:n])), "last_median_ms": float(np.median(ba_ms[-n:]))}
    metrics["timings"]["total_s"] = time.perf_counter() - t_start
    metrics["timings"]["fps"] = len(state.frames) / max(metrics["timings"]["total_s"], 1e-9)
    metrics["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if backend is not None and backend.stats:
        _write_local_ba(out, backend.stats)
    _write_plots(out, cam_traj, gt, state, metrics)
    if recorder is not None:
        gt_w = None if gt is None else gt.transformed(T_left=inv_T(alignment_transform(cam_traj[best], gt)))
        recorder.log_final(cam_traj, ground_truth=gt_w, keyframe_poses=kf_poses_by_name, best=best,
                           loops=[(lp["i"], lp["j"]) for lp in state.loops], map_ply=out / "map.ply")
    write_json(out / "metrics.json", metrics)
    try:
        from forestslam.report import write_report

        write_report(out)
    except Exception:  # the report is a view of what is written; a failure there must not lose the run
        log.exception("writing report.html failed")
    log.info("run finished in %.1f s", metrics["timings"]["total_s"])
    return json.loads(json.dumps(metrics, default=_json_default))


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


def _write_maps(cfg: Config, builder, kf_poses_by_name: dict[str, dict[int, np.ndarray]], best: str, out: Path,
                bag: Path, cam_traj: dict[str, Trajectory], gt: Trajectory | None, camera) -> dict[str, Any]:
    """Fuse the keyframe clouds with the best and the odometry-only poses; write PLYs, slam.bag,
    the top-down picture, and compare with the ground-truth scan when there is one.

    Keyframe clouds are in their rectified left camera frame and keyframe poses map that frame into
    the run's world (the first rectified left camera), the same world as the trajectories."""
    from mapping.fusion import write_ply

    result: dict[str, Any] = {}
    maps = {}
    names = [(best, "map.ply")] + ([("odometry", "map_odometry.ply")] if best != "odometry" else [])
    for name, fname in names:
        pcd = builder.fuse(kf_poses_by_name[name])
        write_ply(out / fname, pcd)
        maps[name] = pcd
        result[f"{name}_points"] = len(pcd.points)
    best_pcd = maps[best]
    best_pts = np.asarray(best_pcd.points)
    best_rgb = (np.asarray(best_pcd.colors) * 255).round().astype(np.uint8)
    if cfg.mapping.write_bag:
        from mapping.rosout import bag_name, write_slam_bag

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
        result["eval"] = _evaluate_maps(cfg, maps, gt_map, cam_traj, kf_poses_by_name, camera, gt, out, best)
    elif gt_map is None:
        log.info("no ground-truth map for %s (set eval.gt_map): map not evaluated", bag)
    return result


MAX_VISIBILITY_POSES = 60


def _evaluate_maps(cfg: Config, maps, gt_map: Path, cam_traj, kf_poses_by_name, camera, gt: Trajectory,
                   out: Path, best: str) -> dict[str, Any]:
    """Compare maps with the ground-truth scan. Each map lives in its estimate's world; the
    transform into the scan's world is the SE(3) alignment of that trajectory to the ground truth
    (then `eval.T_gt_world` where the scan has a world of its own, as BotanicGarden's T_1008_01_<seq>).
    Completeness counts the scan points the keyframe cameras could see within the map's range."""
    import open3d as o3d
    from mapping.cloud import effective_max_depth
    from mapping.evaluate import evaluate_map, error_image

    from mapping.fusion import read_ply

    gt_pts = np.asarray(read_ply(gt_map, what="ground-truth map").points)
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
        m = evaluate_map(np.asarray(pcd.points), gt_pts, T_gt_world=T_gt_est,
                         observed_poses=np.stack([kf[i] for i in ids]), camera=camera,
                         max_range=effective_max_depth(camera, cfg.mapping))
        res[name] = m.to_dict()
        if name == best:
            try:
                error_image(out / "map_error.png", m)
            except Exception:
                log.exception("map error picture failed")
    return res


def _write_local_ba(out: Path, stats: list) -> None:
    """local_ba.csv: what local BA did at each keyframe (backend.LocalBAStats), and its picture."""
    from dataclasses import asdict

    rows = [asdict(st) for st in stats]
    cols = list(rows[0])
    lines = [",".join(cols)] + [",".join(f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c]) for c in cols)
                                for r in rows]
    write_text_atomic(out / "local_ba.csv", "\n".join(lines) + "\n")
    try:
        from forestslam.plots import plot_local_ba

        plot_local_ba(np.array([r["kf_id"] for r in rows]), np.array([r["time_ms"] for r in rows]),
                      np.array([r["n_observations"] for r in rows]), out / "local_ba.png")
    except Exception:
        log.exception("local BA plot failed")


def _write_plots(out: Path, cam_traj: dict[str, Trajectory], gt: Trajectory | None, state: RunState,
                 metrics: dict[str, Any]) -> None:
    try:
        from forestslam import plots
    except ImportError:
        return
    try:
        plots.plot_run(out, cam_traj, gt, loops=[(lp["i"], lp["j"]) for lp in state.loops],
                       kf_frame_index=state.kf_frame_index, metrics=metrics)
    except Exception:
        log.exception("plots failed")
