"""The batch run: one sequence in, an optimised trajectory, a map, metrics and a report out.

The pipeline only connects the stages (DESIGN.md), each of which takes one packet:
  Tracking      frontend.Tracker       StereoFrame -> FrameResult (+ Keyframe)
  LocalMapping  backend.Backend        Keyframe -> local BA of the keyframe window
  LoopClosing   loop.LoopCloser        Keyframe -> LoopConstraint (-> loop factors, global optimisation)
  MapFusion     mapping.MapFusion      Keyframe, MapView -> clouds; keyframe poses -> fused map
  Outputs       forestslam.outputs     trajectories, maps, RunMetrics (forestslam.metrics) -> files
At the end the back end's poses re-anchor every frame (`anchored_trajectory`), and the
trajectories are evaluated against the ground truth. `run_sequence(record=FILE)` also writes
Tracking's packets into a record (forestslam.record), from which `replay_record` runs every stage
after Tracking again. Tracking runs in a process of its own ahead of the other stages
(forestslam.tracking_process; `concurrent: false` runs everything here, in order, with the same
results).

Every run computes, from the same front-end output, the odometry-only baseline (the original
Forest SLAM system) and, with loop closing on, the full SLAM trajectory; with `eval.compare_ba`
also the BA-only trajectory (a second back end that never sees loops).
"""

from __future__ import annotations

import contextlib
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

from forestslam.datasets.calibration import StereoCalibration
from forestslam.config import Config, dump_config
from forestslam.metrics import RunMetrics, RunTimings
from forestslam.errors import UserError, caused_by_interrupt
from forestslam.datasets.trajectory import Trajectory
from frontend.geometry import inv_T
from forestslam import outputs
from frontend.io import write_text_atomic
from forestslam.record import FrameRecord, Record, RecordHeader, RecordWriter
from forestslam.tracking_process import current_rss_mb
from frontend.types import FrameResult, Keyframe, MapView, StereoCamera

log = logging.getLogger("forestslam.pipeline")

def find_calibration(cfg: Config, sequence_path: Path, calibration_file: Path | None = None) -> StereoCalibration | None:
    """Calibration from an explicit file, else the config, else `<stem>.calib.yaml` beside the sequence."""
    if calibration_file is not None:
        from forestslam.datasets.kalibr import read_calibration   # our layout or a Kalibr camchain

        return StereoCalibration.from_config(read_calibration(calibration_file))
    if cfg.calibration is not None:
        return StereoCalibration.from_config(cfg.calibration)
    return None  # the sequence reader looks beside the bag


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
class RunState:
    frames: list[FrameRecord] = field(default_factory=list)
    kf_stamps: dict[int, float] = field(default_factory=dict)
    kf_frame_index: dict[int, int] = field(default_factory=dict)
    kf_odometry: dict[int, np.ndarray] = field(default_factory=dict)
    timings: dict[str, list[float]] = field(default_factory=dict)
    loops: list[dict[str, Any]] = field(default_factory=list)
    tracking_rss_mb: float = 0.0            # memory of both processes while tracking (concurrent runs)
    # time.monotonic() at the run's start (the sequence's opening), when Tracking had read its first
    # frame, and when the last frame had been through every stage (LocalMapping, LoopClosing,
    # MapFusion's insertion); None in a replay
    started_at: float | None = None
    first_read_at: float | None = None
    last_done_at: float | None = None

    def startup_and_tracking_s(self) -> tuple[float | None, float | None]:
        """(the run's start to the first frame read, the tracking span), or Nones without Tracking."""
        if self.started_at is None or self.first_read_at is None or self.last_done_at is None:
            return None, None
        return self.first_read_at - self.started_at, self.last_done_at - self.first_read_at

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
                 atomic: bool = True, rerun: str | os.PathLike | None = None,
                 record: str | os.PathLike | None = None) -> dict[str, Any]:
    """Run the whole pipeline on one sequence; returns the metrics written to `out/metrics.json`.

    With `atomic` (the default) the run is written into a temporary folder beside `out` and
    renamed onto it when complete (forestslam.runfolder): a folder holding an earlier run is
    refused unless `overwrite`; a failed or interrupted run leaves `out` as it was. `atomic=False`
    writes straight into `out` (for sweeps, whose study folder is atomic as a whole).
    `rerun`: also write a Rerun recording (.rrd) there, or stream it to a spawned viewer when it is
    `forestslam.reporting.rerun.VIEWER`. `record`: also write the Tracking stage's output there
    (forestslam.record), for `replay_record`."""
    from forestslam.runfolder import check_output_folder, output_folder
    from forestslam.datasets.sequence import open_sequence

    bag = Path(bag)
    out = Path(out)
    # bad input (sequence, calibration, weights) fails here, before anything in `out` is touched
    calib = find_calibration(cfg, bag, Path(calibration_file) if calibration_file else None)
    with contextlib.ExitStack() as stack:
        tracking = None
        # Tracking in a process of its own (forestslam.tracking_process), except where it would gain
        # nothing (monocular: no later stage to overlap) or must show the images (the Rerun recording);
        # started first, so that its imports and networks load while this process checks the input
        # and loads its own (it is stopped at once when the input is refused)
        if cfg.concurrent and cfg.mode == "stereo" and rerun is None:
            from forestslam.tracking_process import TrackingProcess

            tracking = stack.enter_context(TrackingProcess(cfg, bag, calib))
        # the run's clock starts here, at the sequence's opening (as the ORB-SLAM3 peer's does)
        clock = (time.perf_counter(), time.monotonic())
        seq = open_sequence(bag, cfg.dataset, calibration=calib)
        if seq.calibration is None:
            raise UserError(f"{bag}: no calibration: give --calib FILE, a `calibration:` section in the config, "
                            f"or put {bag.stem}.calib.yaml beside the bag")
        if tracking is not None:
            tracking.hand_over(seq)     # its index and ground truth: the tracker does not read the bag twice
        if record is not None:
            _check_record_path(Path(record), overwrite)
        lidar_request(cfg, seq)     # a LiDAR map asked for without its topic or extrinsic fails here
        # LoopClosing's matcher: the tracking process's front end when it runs a network (this process
        # then loads none), else one here (without a network, orb+bf: no wait for a process busy
        # tracking), which also tracks when there is no tracking process
        fe = tracking.matcher() if tracking is not None and _matches_remotely(cfg) else _make_frontend(cfg)
        if atomic:
            check_output_folder(out, overwrite)

        def body(folder: Path) -> dict[str, Any]:
            return _run(cfg, seq, fe, bag, folder, progress, _inside(rerun, out, folder), _inside(record, out, folder),
                        tracking, clock)

        if not atomic:
            return _run_logged(cfg, out, out, body)
        with output_folder(out, overwrite, "run") as tmp:
            metrics = _run_logged(cfg, tmp, out, body)
    log.info("run written: %s", out)
    return metrics


def replay_record(record: str | os.PathLike, out: str | os.PathLike, *, config: str | os.PathLike | None = None,
                  overrides: list[str] | None = None, progress: bool = True, overwrite: bool = False) -> dict[str, Any]:
    """LocalMapping, LoopClosing, MapFusion and Outputs from a record of the Tracking stage
    (`run_sequence(record=...)`) into the run folder `out`; returns the metrics.

    The front end's settings are the record's; the later stages' (`REPLAY_SECTIONS`) are the
    record's too, or those of `config` when given, with `overrides` on top. With the record's own
    settings the trajectories, maps and metrics (but timings) are those of the recording run."""
    from forestslam.runfolder import check_output_folder, output_folder

    rec = Record(record)
    cfg = replay_config(rec, config, overrides)
    if cfg.mapping.enabled and cfg.mapping.source != "stereo":
        raise UserError(f"{rec.path}: mapping.source {cfg.mapping.source} reads the LiDAR sweeps from the bag, which "
                        f"a record does not hold: replay with mapping.source=stereo, or run the sequence")
    fe = _make_frontend(cfg) if cfg.mode == "stereo" and cfg.backend.enabled and cfg.loop.enabled else None
    out = check_output_folder(out, overwrite)
    with output_folder(out, overwrite, "replay") as tmp:
        metrics = _run_logged(cfg, tmp, out, lambda folder: _replay(cfg, rec, fe, folder, progress))
    rec.close()
    log.info("replay written: %s", out)
    return metrics


#: Config sections a replay may change: the stages after Tracking (the front end's are the record's).
REPLAY_SECTIONS = ("name", "device", "backend", "loop", "mapping", "eval")


def replay_config(rec: Record, config: str | os.PathLike | None, overrides: list[str] | None) -> Config:
    """The record's config with the later stages' sections of `config` (all of them, defaults
    included) and `overrides` on top; an override of a front-end key is refused."""
    from forestslam.config import apply_overrides, config_from_dict, load_config

    data = _known_settings(rec)
    if config is not None:
        later = load_config(config).model_dump(mode="json")
        front = [k for k in later if k not in REPLAY_SECTIONS and k != "calibration" and later[k] != data.get(k)]
        if front:
            log.info("replay: %s of %s are not used (the front end's settings are the record's)",
                     ", ".join(front), config)
        data.update({k: later[k] for k in REPLAY_SECTIONS})
    for ov in overrides or []:
        if ov.split("=", 1)[0].split(".", 1)[0].strip() not in REPLAY_SECTIONS:
            raise UserError(f"--set {ov}: a replay can change only {', '.join(REPLAY_SECTIONS)} settings; the "
                            f"front end's are those of the record {rec.path}")
    return config_from_dict(apply_overrides(data, overrides), f"{rec.path} (recorded config"
                            f"{' + ' + str(config) if config else ''}{' + --set' if overrides else ''})")


def _known_settings(rec: Record) -> dict[str, Any]:
    """The record's config without the keys this version no longer has (a record outlives them);
    any other problem with it is a RecordError."""
    from pydantic import ValidationError

    from forestslam.record import RecordError

    data = json.loads(json.dumps(rec.header.config))
    try:
        Config.model_validate(data)
        return data
    except ValidationError as e:
        errors = e.errors()
    if any(err["type"] != "extra_forbidden" for err in errors):
        raise RecordError(f"{rec.path}: the recorded config is not valid here: "
                          f"{'; '.join('.'.join(map(str, err['loc'])) + ': ' + err['msg'] for err in errors)}")
    for err in errors:
        *parents, key = err["loc"]
        node = data
        for p in parents:
            node = node[p]
        node.pop(key, None)
    log.warning("replay: the record's settings %s are not settings of this version (ignored)",
                ", ".join(".".join(map(str, err["loc"])) for err in errors))
    return data


def _check_record_path(path: Path, overwrite: bool) -> None:
    if path.exists() and (path.is_dir() or not overwrite):
        raise UserError(f"--record {path}: exists; give --overwrite to replace it, or choose another file")
    if not path.parent.is_dir():
        raise UserError(f"--record {path}: the folder {path.parent} does not exist")


def _inside(path: str | os.PathLike | None, out: Path, folder: Path) -> Path | None:
    """`path`, moved into the folder being written when it lies inside `out` (e.g. `--rerun OUT/run.rrd`)."""
    from forestslam.reporting.rerun import VIEWER

    if path is None or str(path) == VIEWER:
        return path
    p = Path(path).absolute()
    try:
        return folder / p.relative_to(out.absolute())
    except ValueError:
        return p


def _run_logged(cfg: Config, folder: Path, out: Path, body) -> dict[str, Any]:
    """`body(folder)` with config.yaml and run.log in `folder`; failures and interruptions are logged."""
    folder.mkdir(parents=True, exist_ok=True)
    write_text_atomic(folder / "config.yaml", dump_config(cfg))
    with _RunLog(folder / "run.log"):
        try:
            return body(folder)
        except KeyboardInterrupt:
            log.error("run interrupted (SIGINT/KeyboardInterrupt); %s was not written, the partial outputs "
                      "in %s are incomplete", out, folder)
            raise
        except UserError as e:
            log.error("run failed: %s", e)
            raise
        except Exception as e:
            if caused_by_interrupt(e):
                log.error("run interrupted (SIGINT while %s); %s was not written, the partial outputs in %s are "
                          "incomplete", type(e).__name__, out, folder)
                raise KeyboardInterrupt from e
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


def _matches_remotely(cfg: Config) -> bool:
    """In a concurrent run, does LoopClosing match in the tracking process (a front end with a network)?"""
    from frontend.features import uses_torch

    return uses_torch(cfg.features.name)


def _make_frontend(cfg: Config):
    from frontend.features import create_frontend

    fcfg = cfg.features
    if cfg.device != "auto" and fcfg.device == "auto":
        fcfg = fcfg.model_copy(update={"device": cfg.device})
    return create_frontend(fcfg)


@dataclass
class Stages:
    """The stages of one run, connected by the pipeline (None: off in this run)."""

    tracking: Any                           # frontend.Tracker | frontend.mono.MonoTracker (None: a replay)
    local_mapping: Any = None               # backend.Backend: local BA, sees the loops
    ba_only: Any = None                     # backend.Backend for the BA-only comparison: never sees a loop
    loop_closing: Any = None                # loop.LoopCloser
    map_fusion: Any = None                  # mapping.MapFusion: stereo keyframe clouds
    lidar_map: Any = None                   # mapping.lidar.LidarMapper: LiDAR sweeps, de-skewed at the end
    map_skipped: str | None = None          # why this run has no map


def lidar_request(cfg: Config, seq) -> tuple[np.ndarray | None, str | None]:
    """(T_cam_lidar, None) when this run builds a LiDAR map, else (None, why not, or None when no
    LiDAR map was wanted). A LiDAR map is wanted by `mapping.source: lidar | both`, and by a
    monocular run (which has no stereo depth); when the config asks for it and the topic or the
    extrinsic is missing that is a UserError naming the topic or the key."""
    m = cfg.mapping
    wanted = m.source in ("lidar", "both")
    if not m.enabled or (cfg.mode == "stereo" and not wanted):
        return None, None
    problem = seq.lidar_topic_problem()
    T = m.T_cam_lidar if m.T_cam_lidar is not None else getattr(seq.calibration, "T_cam_lidar", None)
    if problem is None and T is None:
        problem = (f"{seq.path}: no LiDAR extrinsic: set mapping.T_cam_lidar (the LiDAR frame in the left camera "
                   f"frame, a 4x4 matrix) or T_cam_lidar in the calibration file")
    if problem is None:
        return np.asarray(T, float), None
    if wanted:
        raise UserError(f"mapping.source {m.source}: {problem}")
    return None, f"monocular mode has no stereo depth and no LiDAR map ({problem}): no map.ply for this run"


def build_stages(cfg: Config, fe, camera, lidar: tuple[np.ndarray | None, str | None] = (None, None), *,
                 tracking: bool = True) -> Stages:
    """The stages the config asks for (stereo: all of them; mono: tracking alone, and the LiDAR
    map when there is one). `lidar`: what `lidar_request` said; `tracking` False: all but Tracking
    (a replay of a record)."""
    stereo_mode = cfg.mode == "stereo"
    st = Stages(None)
    if tracking and stereo_mode:
        from frontend.tracker import Tracker

        st.tracking = Tracker(fe, camera, cfg.stereo, cfg.odometry)
    elif tracking:
        from frontend.mono import MonoTracker

        st.tracking = MonoTracker(fe, camera.K, cfg.odometry)
    if stereo_mode and cfg.backend.enabled:
        from backend import Backend, schur_kernels

        st.local_mapping = Backend(cfg.backend, camera)
        if cfg.backend.local_ba_solver == "schur" or cfg.backend.final_ba_solver != "gtsam":
            schur_kernels.load()    # the BAs' compiled loops now, not at the first keyframe (numba: about 0.3 s)
        if cfg.loop.enabled:
            from loop.closer import LoopCloser

            if cfg.eval.compare_ba:
                st.ba_only = Backend(cfg.backend, camera)
            st.loop_closing = LoopCloser(cfg.loop, fe, camera)
    if stereo_mode and cfg.mapping.enabled and cfg.mapping.source in ("stereo", "both"):
        from mapping.stage import MapFusion

        st.map_fusion = MapFusion(cfg.mapping, cfg.stereo, camera)
    T_cam_lidar, why_not = lidar
    if T_cam_lidar is not None:
        from mapping.lidar import LidarMapper

        st.lidar_map = LidarMapper(cfg.mapping, T_cam_lidar)
    elif why_not:
        st.map_skipped = why_not
        log.warning(st.map_skipped)
    return st


def _log_stamp_gaps(seq, cfg: Config) -> None:
    gaps = list(getattr(seq, "stamp_gaps", []))
    if gaps:  # the tracker's motion model scales its prediction by each gap's length (Tracker._predict)
        log.warning("%d stamp gap(s) longer than %.1f frame periods, about %d frames missing: %s", len(gaps),
                    cfg.dataset.max_gap_periods, sum(g["frames_missing"] for g in gaps),
                    ", ".join(f"after frame {g['after_frame']} ({g['gap_s']:.3f} s)" for g in gaps[:10]))


def _on_keyframe(st: Stages, kf: Keyframe, state: RunState) -> None:
    """Hand a new keyframe to MapFusion, LocalMapping (and the BA-only back end) and LoopClosing;
    accepted loops go into LocalMapping's graph and trigger a global optimisation."""
    state.kf_stamps[kf.id] = kf.stamp
    state.kf_frame_index[kf.id] = kf.frame_index
    state.kf_odometry[kf.id] = kf.T_w_c.copy()
    if st.map_fusion is not None:
        t0 = time.perf_counter()
        st.map_fusion.insert(kf)
        state.time("map_insert_ms", (time.perf_counter() - t0) * 1e3)
    kf.image_left = kf.image_right = kf.disparity = None      # no stage keeps keyframe images
    if st.local_mapping is not None:
        t0 = time.perf_counter()
        st.local_mapping.add_keyframe(kf)
        state.time("local_ba_total_ms", (time.perf_counter() - t0) * 1e3)
    if st.ba_only is not None:
        st.ba_only.add_keyframe(kf)
    if st.loop_closing is not None:
        _close_loops(st, kf, state)


def _on_map_view(st: Stages, view: MapView, state: RunState) -> None:
    """Hand a map view (a tracked frame between keyframes) to MapFusion."""
    t0 = time.perf_counter()
    st.map_fusion.insert_view(view)
    state.time("map_view_ms", (time.perf_counter() - t0) * 1e3)
    view.image_left = view.image_right = None


def _close_loops(st: Stages, kf: Keyframe, state: RunState) -> None:
    lc, be = st.loop_closing, st.local_mapping
    t0 = time.perf_counter()
    constraints = lc.process(kf, be.keyframe_pose(kf.id))
    state.time("loop_total_ms", (time.perf_counter() - t0) * 1e3)
    for c in constraints:
        be.add_loop(c.i, c.j, c.T_i_j)          # with the back end's loop noise (backend.loop_sigma_*)
        state.loops.append({"i": c.i, "j": c.j, "n_inliers": c.n_inliers, "inlier_ratio": c.inlier_ratio,
                            "reproj_error_px": c.reproj_error_px, "T_i_j": c.T_i_j.tolist()})
    if constraints:
        t0 = time.perf_counter()
        be.optimize_global(full_ba=False)   # the final BA runs once, at the end
        lc.update_poses(be.keyframe_poses())
        state.time("global_opt_ms", (time.perf_counter() - t0) * 1e3)


def _track_sequence(seq, st: Stages, state: RunState, frames, progress: bool, recorder=None,
                    writer: RecordWriter | None = None) -> None:
    """Every frame's Tracking result (`frames`: `Tracked` in order, from this process or the
    tracking process) on; every keyframe through the other stages (and both, when asked, into the
    Rerun recording; keyframes into the record)."""
    bar = tqdm(total=len(seq), desc="forest-slam", unit="frame", disable=not progress, dynamic_ncols=True)
    for t in frames:
        if state.first_read_at is None:
            state.first_read_at = t.read_at
        state.time("rectify_ms", t.rectify_ms)
        res: FrameResult | None = t.result
        if res is None:  # skipped by odometry.frame_interval (the original system's fixed interval)
            bar.update(1)
            continue
        state.time("track_ms", t.track_ms)
        for k, v in res.timings_ms.items():
            state.time(f"frontend_{k}_ms", v)
        state.frames.append(FrameRecord.from_result(res))
        if recorder is not None:
            recorder.log_frame(res, t.frame, {"rectify": t.rectify_ms, "track": t.track_ms})
        if res.keyframe is not None:
            if writer is not None:
                writer.add_keyframe(res.keyframe)
            _on_keyframe(st, res.keyframe, state)
            if recorder is not None:
                recorder.log_keyframe(res.keyframe, len(state.loops), {k[:-3]: state.timings[k][-1] for k in (
                    "map_insert_ms", "local_ba_total_ms", "loop_total_ms") if k in state.timings})
        if t.map_view is not None and st.map_fusion is not None:
            if writer is not None:
                writer.add_view(t.map_view)
            _on_map_view(st, t.map_view, state)
        res.disparity = None
        bar.update(1)
        bar.set_postfix(kf=len(state.kf_stamps), loops=len(state.loops), status=res.status, refresh=False)
    state.last_done_at = time.monotonic()
    bar.close()


def _final_trajectories(st: Stages, state: RunState, T_rect_left: np.ndarray
                        ) -> tuple[dict[str, Trajectory], dict[str, dict[int, np.ndarray]]]:
    """The final optimisations, then every frame's pose per trajectory (odometry, BA only, SLAM),
    of the physical left camera, and the keyframe poses each trajectory rests on."""
    trajectories: dict[str, Trajectory] = {}
    stamps = np.array([f.stamp for f in state.frames])
    trajectories["odometry"] = Trajectory(stamps, np.stack([f.T_w_c for f in state.frames]), "left_camera")
    kf_poses_by_name: dict[str, dict[int, np.ndarray]] = {"odometry": dict(state.kf_odometry)}
    use_loop = st.loop_closing is not None
    for name, be in (("ba", st.ba_only if use_loop else st.local_mapping),  # ba_only: None unless eval.compare_ba
                     ("slam", st.local_mapping if use_loop else None)):
        if be is None:
            continue
        t0 = time.perf_counter()
        be.optimize_global()
        state.time(f"final_global_opt_{name}_ms", (time.perf_counter() - t0) * 1e3)
        kf_poses_by_name[name] = be.keyframe_poses()
        s, P = anchored_trajectory(state, kf_poses_by_name[name])
        trajectories[name] = Trajectory(s, P, "left_camera")
    # report the physical (raw) left camera: T_w_left = T_w_rect @ T_rect_left, world = first rectified frame
    cam_traj = {k: t.transformed(T_right=T_rect_left, frame="left_camera") for k, t in trajectories.items()}
    return cam_traj, kf_poses_by_name


def _stage_metrics(cfg: Config, inputs: RunInputs, st: Stages, state: RunState, best: str, out: Path) -> RunMetrics:
    """The run's metrics from Tracking and the stages' own statistics (without evaluation and timings)."""
    m = RunMetrics(inputs.sequence, cfg.features.name, cfg.mode, len(state.frames), len(state.kf_stamps),
                   dict(inputs.tracking), best, dict(inputs.unpaired), list(inputs.stamp_gaps))
    if st.local_mapping is not None:
        m.backend = st.local_mapping.metrics()
        if st.ba_only is not None:
            m.backend_ba_only = st.ba_only.metrics()
        _log_disagreement(m.backend["ba_vs_odometry"])
    if st.loop_closing is not None:
        m.loop = st.loop_closing.metrics()
        m.loop["accepted_loops"] = state.loops
        outputs.write_json(out / "loop_diagnostics.json", st.loop_closing.diagnostics())
    return m


def _log_disagreement(g: dict[str, Any]) -> None:
    """run.log: where the optimised trajectory left the front end's beyond its uncertainty."""
    if g["links"]:
        log.info("guard: BA and the front end disagree beyond the front end's uncertainty (chi2 > %.1f) on %d of %d "
                 "keyframe links%s (metrics.json backend.ba_vs_odometry, local_ba.csv odometry_chi2)",
                 g["chi2_threshold"], g["beyond"], g["links"],
                 f"; worst keyframes {', '.join(map(str, g['worst_keyframes'][:5]))}" if g["beyond"] else "")


def _evaluate_trajectories(cfg: Config, gt: Trajectory, cam_traj: dict[str, Trajectory], st: Stages,
                           state: RunState, T_left_rect: np.ndarray, metrics: RunMetrics) -> None:
    from forestslam.evaluation.trajectory import evaluate, segment_length

    seg = segment_length(gt.path_length(), cfg.eval)
    metrics.rpe_segment_m = seg
    metrics.trajectories = {name: evaluate(traj, gt, segment_m=seg, mono=cfg.mode == "mono", name=name)
                            for name, traj in cam_traj.items()}
    if st.loop_closing is not None:
        metrics.loop["ground_truth"] = _loop_ground_truth(state, gt.transformed(T_right=T_left_rect),
                                                           st.loop_closing, cfg)


@dataclass
class RunInputs:
    """What the stages after Tracking and the Outputs know of the sequence and of Tracking
    (from the live run, or from its record)."""

    sequence: str                           # the sequence as given (metrics.json)
    sequence_path: Path                     # where files beside it (the ground-truth scan) are looked for
    camera: StereoCamera                    # the rectified stereo camera
    T_left_rect: np.ndarray                 # rectified left camera in the raw left camera
    ground_truth: Trajectory | None         # of the raw left camera
    unpaired: dict[str, Any]                # the sequence reader's statistics
    stamp_gaps: list[dict[str, Any]]
    tracking: dict[str, Any]                # the tracker's statistics
    seq: Any = None                         # the open sequence (None in a replay): LiDAR sweeps come from it


@dataclass
class FusedMaps:
    """The maps of a run by trajectory name (best first), the trajectories and keyframe poses they
    were built on (a monocular trajectory given metric steps for the LiDAR map), what went in."""

    maps: dict[str, Any]
    trajectories: dict[str, Trajectory]
    keyframe_poses: dict[str, dict[int, np.ndarray]]
    info: dict[str, Any]


def _finish_map(cfg: Config, acc, kf_poses: dict[int, np.ndarray], stats=None):
    """`mapping.fusion.finish_map` of `acc`, with the camera centres of these keyframe poses."""
    from mapping.fusion import finish_map

    centres = np.stack([T[:3, 3] for T in kf_poses.values()]) if kf_poses else None
    return finish_map(acc, cfg.mapping, centres, stats)


def _fuse_maps(cfg: Config, st: Stages, seq, best: str, kf_poses_by_name: dict[str, dict[int, np.ndarray]],
               cam_traj: dict[str, Trajectory]) -> FusedMaps:
    """The maps of the best and the odometry-only trajectories: the stereo keyframe clouds with
    each trajectory's keyframe poses, and/or every LiDAR sweep de-skewed with that trajectory
    (one pass over the bag for both), one after the other in this thread: each map's outlier
    removal searches on every core, and a thread beside the final optimisation cost more in
    Python's lock than it overlapped (docs/experiments.md)."""
    names = [best] + (["odometry"] if best != "odometry" else [])
    fused = FusedMaps({}, {n: cam_traj[n] for n in names}, {n: kf_poses_by_name[n] for n in names},
                      {"source": "lidar" if st.map_fusion is None else
                       ("both" if st.lidar_map is not None else "stereo")})
    accs: dict[str, Any] = {}
    stats: dict[str, Any] = {}      # each map's keyframe counts (mapping.fusion.FusionStats), for its log line
    if st.map_fusion is not None:
        for name in names:
            accs[name] = st.map_fusion.accumulate(kf_poses_by_name[name])
            stats[name] = st.map_fusion.builder.stats
        b = st.map_fusion.builder
        fused.info["stereo_clouds"] = {"keyframes": len(b), "map_views": b.n_views}   # mapping.view_interval
    if st.lidar_map is not None:
        if cfg.mode == "mono":
            _metric_mono(cfg, st, seq, fused)
        trajs = {n: (t.stamps, t.poses) for n, t in fused.trajectories.items()}
        accs = st.lidar_map.accumulate(_lidar_scans(seq, "LiDAR map"), trajs, accs)
        ls = st.lidar_map.stats
        fused.info["lidar"] = {"topic": cfg.dataset.lidar_topic, "sweeps": ls.scans, "points": ls.points_in,
                               "sweeps_without_point_times": ls.scans_without_times, "points_used": ls.points_used}
        if ls.scans == 0:
            log.warning("LiDAR map: no sweeps on %s over the frames of this run", cfg.dataset.lidar_topic)
    for name in names:
        fused.maps[name] = _finish_map(cfg, accs[name], fused.keyframe_poses[name], stats.get(name))
    return fused


def _lidar_scans(seq, what: str):
    """The sequence's LiDAR sweeps as `mapping.lidar.LidarScan`s, with a progress bar."""
    from mapping.lidar import scan_from_msg

    for m in tqdm(seq.lidar_messages(), desc=what, unit="sweep", disable=None, leave=False):
        yield scan_from_msg(m)


def _metric_mono(cfg: Config, st: Stages, seq, fused: FusedMaps) -> None:
    """A monocular trajectory has no metric scale: give its steps the lengths that registering the
    LiDAR sweeps measures (mapping.lidar.scale_from_lidar), for the map and its comparison (the
    written trajectory stays as tracked); keyframe poses for the observed region follow."""
    from mapping.lidar import scale_from_lidar

    T_left_rect = seq.calibration.T_left_rectleft
    fused.info["lidar_scale"] = {}
    for name, traj in list(fused.trajectories.items()):
        sc = scale_from_lidar(_lidar_scans(seq, "LiDAR scale"), traj.stamps, traj.poses, st.lidar_map.T_cam_lidar,
                              cfg.mapping)
        fused.trajectories[name] = Trajectory(traj.stamps, sc.poses, traj.frame, list(traj.comment))
        fused.keyframe_poses[name] = {i: T @ T_left_rect for i, T in enumerate(sc.poses)}
        fused.info["lidar_scale"][name] = {"sweep_pairs": sc.pairs, "pairs_used": sc.pairs_used,
                                           "median_m_per_unit": sc.scale_median}


def _map_range(cfg: Config, st: Stages, camera) -> float:
    """How far from the cameras the map reaches (the observed region of the map comparison)."""
    from mapping.cloud import effective_max_depth

    r = [effective_max_depth(camera, cfg.mapping)] if st.map_fusion is not None else []
    if st.lidar_map is not None:
        r.append(cfg.mapping.lidar_max_range_m)
    return max(r)


def _run(cfg: Config, seq, fe, bag: Path, out: Path, progress: bool, rerun=None, record=None,
         tracking=None, clock: tuple[float, float] | None = None) -> dict[str, Any]:
    """The run in `out`; `tracking`: a started TrackingProcess (else Tracking runs here);
    `clock`: (time.perf_counter(), time.monotonic()) when the run began (None: now)."""
    t_start, started_at = clock if clock is not None else (time.perf_counter(), time.monotonic())
    calib = seq.calibration
    camera = calib.rectified_camera
    log.info("sequence %s: %d stereo pairs, %dx%d, features %s, mode %s", bag, len(seq), camera.width,
             camera.height, cfg.features.name, cfg.mode)
    _log_stamp_gaps(seq, cfg)
    st = build_stages(cfg, fe, camera, lidar_request(cfg, seq), tracking=tracking is None)
    recorder = None
    if rerun is not None:
        from forestslam.reporting.rerun import RerunRecorder

        recorder = RerunRecorder(rerun, camera)
    state = RunState(started_at=started_at)
    writer = None if record is None else RecordWriter(record, cfg.loop.store_float16)
    try:
        if tracking is not None:
            log.info("Tracking runs in its own process, ahead of the other stages%s (concurrent: false for one "
                     "process)", ", and matches for LoopClosing there" if _matches_remotely(cfg) else "")
            _track_sequence(seq, st, state, tracking, progress, recorder, writer)
            tracking_stats = dict(tracking.summary.stats)
            seq.stats.update(tracking.summary.sequence_stats)
            seq.metadata.update(tracking.summary.sequence_metadata)
            # both processes at once: this one's memory now (it grows over the run) + the tracker's peak
            # (asked now: it matched for LoopClosing after its last frame); then the tracker ends, so
            # this process's peak after it is the run's
            state.tracking_rss_mb = current_rss_mb() + tracking.matcher().peak_rss_mb()
            tracking.stop()
        else:
            from forestslam.tracking_process import track_frames

            _track_sequence(seq, st, state, track_frames(cfg, seq, st.tracking), progress, recorder, writer)
            tracking_stats = dict(getattr(st.tracking, "stats", {}))
        if not state.frames:
            raise UserError(f"{bag}: no frames were read (check dataset.start/end/max_frames)")
        check_tracking_health(tracking_stats, len(state.frames), sum(1 for f in state.frames if not f.ok), cfg, bag)
        inputs = RunInputs(str(bag), bag.absolute(), camera, calib.T_left_rectleft, seq.ground_truth,
                           dict(getattr(seq, "stats", {})), list(getattr(seq, "stamp_gaps", [])),
                           tracking_stats, seq)
        if writer is not None:
            path = writer.close(_record_header(cfg, calib, inputs), state.frames, seq.ground_truth)
            log.info("record of the front end's output written: %s (%.1f MB)", path, path.stat().st_size / 1e6)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    return _finish(cfg, st, state, inputs, out, t_start, recorder)


def _record_header(cfg: Config, calib: StereoCalibration, inputs: RunInputs) -> RecordHeader:
    from importlib.metadata import version

    cam = inputs.camera
    return RecordHeader(config=cfg.model_dump(mode="json"), calibration=calib.to_config().model_dump(mode="json"),
                        sequence=inputs.sequence, sequence_path=str(inputs.sequence_path),
                        camera={**{k: float(getattr(cam, k)) for k in ("fx", "fy", "cx", "cy", "baseline")},
                                "width": int(cam.width), "height": int(cam.height)},
                        T_left_rect=np.asarray(inputs.T_left_rect, float).tolist(),
                        sequence_stats=inputs.unpaired, stamp_gaps=inputs.stamp_gaps, tracking=inputs.tracking,
                        written_by=f"forest-slam {version('forest-slam')}")


def _replay(cfg: Config, rec: Record, fe, out: Path, progress: bool) -> dict[str, Any]:
    """The stages after Tracking on the record's keyframes, then the Outputs."""
    t_start = time.perf_counter()
    h = rec.header
    camera = StereoCamera(**h.camera)
    log.info("replay of %s: %d frames, %d keyframes of %s", rec.path, h.n_frames, len(h.keyframes), h.sequence)
    st = build_stages(cfg, fe, camera, tracking=False)
    state = RunState(frames=list(rec.frames))
    bar = tqdm(total=len(h.keyframes), desc="replay", unit="keyframe", disable=not progress, dynamic_ncols=True)
    for packet in rec.packets():
        if isinstance(packet, MapView):      # the recording's map views, unless this config has none
            if st.map_fusion is not None and cfg.mapping.view_interval is not None:
                _on_map_view(st, packet, state)
            continue
        _on_keyframe(st, packet, state)
        bar.update(1)
        bar.set_postfix(loops=len(state.loops), refresh=False)
    bar.close()
    inputs = RunInputs(h.sequence, Path(h.sequence_path), camera, np.asarray(h.T_left_rect, float),
                       rec.ground_truth, h.sequence_stats, h.stamp_gaps, h.tracking)
    return _finish(cfg, st, state, inputs, out, t_start, None)


def _peak_rss_mb(state: RunState) -> float:
    """This process's peak memory so far, or both processes' while tracking where that was more."""
    return max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, state.tracking_rss_mb)


def _finish(cfg: Config, st: Stages, state: RunState, inputs: RunInputs, out: Path, t_start: float,
            recorder=None) -> dict[str, Any]:
    """After the last frame: the final optimisations, the trajectories and their evaluation, the
    maps, metrics and every other output."""
    T_left_rect, camera, gt = inputs.T_left_rect, inputs.camera, inputs.ground_truth
    t0 = time.perf_counter()
    cam_traj, kf_poses_by_name = _final_trajectories(st, state, inv_T(T_left_rect))
    best = outputs.write_trajectories(out, cam_traj, inputs.sequence_path.name, cfg.features.name, cfg.mode)
    metrics = _stage_metrics(cfg, inputs, st, state, best, out)
    fused = None
    if st.map_fusion is not None or st.lidar_map is not None:
        t1 = time.perf_counter()
        fused = _fuse_maps(cfg, st, inputs.seq, best, kf_poses_by_name, cam_traj)
        state.time("map_fusion_ms", (time.perf_counter() - t1) * 1e3)     # the maps, after the final optimisation
    slam_s = time.perf_counter() - t_start          # the SLAM result is complete: evaluation and outputs follow
    state.time("final_stage_ms", (time.perf_counter() - t0) * 1e3)
    metrics.peak_rss_slam_mb = _peak_rss_mb(state)
    if gt is not None:
        _evaluate_trajectories(cfg, gt, cam_traj, st, state, T_left_rect, metrics)
    if fused is not None:
        t0 = time.perf_counter()
        metrics.map = outputs.write_maps(cfg, fused.maps, {**kf_poses_by_name, **fused.keyframe_poses}, best,
                                         out, inputs.sequence_path, {**cam_traj, **fused.trajectories}, gt, camera,
                                         max_range=_map_range(cfg, st, camera))
        metrics.map.update(fused.info)
        state.time("map_output_ms", (time.perf_counter() - t0) * 1e3)   # PLYs, slam.bag, picture, map evaluation
    if st.map_skipped:
        metrics.map = {"skipped": st.map_skipped}
    metrics.timings = RunTimings.from_samples(state.timings, len(state.frames), time.perf_counter() - t_start,
                                              slam_s, *state.startup_and_tracking_s())
    metrics.peak_rss_mb = _peak_rss_mb(state)
    if st.local_mapping is not None and st.local_mapping.stats:
        outputs.write_local_ba(out, st.local_mapping.stats)
    outputs.write_plots(out, cam_traj, gt, [(lp["i"], lp["j"]) for lp in state.loops], state.kf_frame_index,
                        metrics.to_dict())
    if recorder is not None:
        gt_w = None if gt is None else gt.transformed(T_left=inv_T(outputs.alignment_transform(cam_traj[best], gt)))
        recorder.log_final(cam_traj, ground_truth=gt_w, keyframe_poses=kf_poses_by_name, best=best,
                           loops=[(lp["i"], lp["j"]) for lp in state.loops], map_ply=out / "map.ply")
    outputs.write_json(out / "metrics.json", metrics.to_dict())
    outputs.write_report(out)
    log.info("run finished in %.1f s", metrics.timings.total_s)
    return outputs.plain(metrics.to_dict())
