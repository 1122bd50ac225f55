"""`forest-slam run`: one sequence (bag or image folder) to trajectories, map, metrics and report."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from forestslam.errors import UserError
from forestslam.reporting.tables import ba_only_note, markdown_table


def add_common_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", "-c", type=Path, help="YAML config (default: built-in defaults)")
    p.add_argument("--features", help="feature front end, e.g. aliked+lightglue, superpoint+superglue, orb+bf")
    p.add_argument("--mode", choices=["stereo", "mono"])
    p.add_argument("--loop", choices=["on", "off"], help="loop closing (off: odometry + BA only)")
    p.add_argument("--blur", type=int, help="motion-blur kernel size applied to both images (ablation)")
    p.add_argument("--max-frames", type=int, help="read at most this many stereo pairs")
    p.add_argument("--device", help="auto | cpu | cuda")
    p.add_argument("--calib", type=Path, help="calibration YAML, ours or a Kalibr camchain (default: config, or <bag>.calib.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set features.max_keypoints=2048 (repeatable)")
    p.add_argument("--compare", choices=["ba"],
                   help="ba: also the BA-only trajectory (a second back end without loops; doubles the back end's cost)")
    p.add_argument("--sequential", action="store_true",
                   help="all stages in one process, in order (default: Tracking in its own process ahead of the "
                        "others; the same results)")
    p.add_argument("--skip-corrupt", action="store_true",
                   help="skip unreadable (corrupt) bag chunks and count the frames lost, instead of stopping")


def overrides_from_args(args: argparse.Namespace) -> list[str]:
    """--set, then the config keys of the shortcut flags the command has (run: all of them,
    replay: --loop, --compare and --device)."""
    overrides = list(args.set or [])
    if getattr(args, "features", None):
        overrides.append(f"features.name={args.features}")
    if getattr(args, "mode", None):
        overrides.append(f"mode={args.mode}")
    if getattr(args, "loop", None):
        overrides.append(f"loop.enabled={'true' if args.loop == 'on' else 'false'}")
    if getattr(args, "blur", None) is not None:
        overrides.append(f"degradation.blur_kernel={args.blur}")
    if getattr(args, "max_frames", None) is not None:
        overrides.append(f"dataset.max_frames={args.max_frames}")
    if getattr(args, "device", None):
        overrides.append(f"device={args.device}")
    if getattr(args, "skip_corrupt", False):
        overrides.append("dataset.skip_corrupt=true")
    if getattr(args, "sequential", False):
        overrides.append("concurrent=false")
    if getattr(args, "compare", None) == "ba":
        overrides.append("eval.compare_ba=true")
    return overrides


def config_from_args(args: argparse.Namespace):
    from forestslam.config import load_config

    return load_config(args.config, overrides_from_args(args))


def _fmt(v: Any, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def summary_table(metrics: dict[str, Any]) -> str:
    """Markdown table, one row per trajectory (odometry-only, BA-only, full SLAM)."""
    labels = {"odometry": "odometry only (baseline)", "ba": "BA only", "slam": "full SLAM (BA + loops)"}
    rows = []
    trajs = metrics.get("trajectories") or {}
    for name in ("odometry", "ba", "slam"):
        m = trajs.get(name)
        if m is None:
            continue
        ate = m.get("ate_rmse_m")
        length = m.get("path_length_m") or 0.0
        pct = 100.0 * ate / length if (ate is not None and length) else None
        rows.append([labels[name], _fmt(m.get("rpe_median_pct")), _fmt(m.get("rpe_mean_pct")),
                     _fmt(m.get("rpe_all_pairs_median_pct")), _fmt(ate, 4), _fmt(pct)])
    return markdown_table(["trajectory", "median RPE %", "mean RPE %", "median RPE % all pairs", "ATE RMSE m",
                           "ATE % of path"], rows)


def print_summary(metrics: dict[str, Any], out: Path) -> None:
    print(f"sequence: {metrics.get('sequence')}  features: {metrics.get('features')}  mode: {metrics.get('mode')}")
    print(f"frames: {metrics.get('frames')}  keyframes: {metrics.get('keyframes')}  "
          f"tracking: {metrics.get('tracking')}")
    if "rpe_segment_m" in metrics:
        print(f"RPE segment: {metrics['rpe_segment_m']:g} m")
        print(summary_table(metrics))
        if note := ba_only_note(metrics.get("trajectories")):
            print(note)
    else:
        print("(no ground truth in this sequence: trajectories not evaluated)")
    lp = metrics.get("loop")
    if lp:
        keys = ("queries", "candidates", "verified", "accepted")
        print("loops: " + ", ".join(f"{k} {lp.get(k)}" for k in keys if k in lp))
        g = lp.get("ground_truth")
        if g:
            print(f"  against ground truth: {g['accepted_true']} true, {g['accepted_false']} false, "
                  f"{g['accepted_wrong_transform']} with a wrong transform; revisits found: "
                  f"{g['revisit_events_found']}/{g['revisit_events']} events, "
                  f"{g['true_revisit_keyframes_found']}/{g['true_revisit_keyframes']} keyframes")
    mp = (metrics.get("map") or {}).get("eval")
    source = (metrics.get("map") or {}).get("source", "stereo")
    if mp:
        for name, m in mp.items():
            print(f"map ({name}, {source}): accuracy median {_fmt(m.get('accuracy_median'), 4)} m "
                  f"({str(m.get('accuracy_method', '')).replace('_', '-')}), "
                  f"completeness median {_fmt(m.get('completeness_median'), 4)} m, "
                  f"F-score@10cm {_fmt((m.get('fscore') or {}).get('10'))}")
    t = metrics.get("timings", {})
    if "total_s" in t:
        print(f"time: {t['total_s']:.1f} s ({t.get('fps', 0):.2f} frames/s)")
    print(f"outputs: {out}")
    if (out / "report.html").is_file():
        print(f"report: {(out / 'report.html').resolve()}")


def calibration_from_args(cfg, args: argparse.Namespace):
    """The config with `--calib FILE` (ours or a Kalibr camchain) as its `calibration:` section, so
    the run folder's config.yaml records it, and `--body-from-cam FILE` as its T_body_cam."""
    from forestslam.datasets.kalibr import read_calibration, read_T_body_cam
    from forestslam.datasets.sequence import find_calibration_file

    cal = cfg.calibration
    if args.calib is not None:
        cal = read_calibration(args.calib)
    if getattr(args, "body_from_cam", None) is not None:
        if cal is None:
            beside = find_calibration_file(args.bag)
            if beside is None:
                raise UserError("--body-from-cam needs a calibration: give --calib FILE, a `calibration:` section "
                                f"in the config, or put {args.bag.stem}.calib.yaml beside the bag")
            cal = read_calibration(beside)
        T_body_cam, body = read_T_body_cam(args.body_from_cam)
        cal = cal.model_copy(update={"T_body_cam": T_body_cam.tolist(), "body_name": body})
    if cal is not cfg.calibration:
        cfg = cfg.model_copy(update={"calibration": cal})
    return cfg


def cmd_run(args: argparse.Namespace) -> int:
    from forestslam.pipeline import run_sequence
    from forestslam.reporting.rerun import VIEWER, display_problem    # no rerun import: only the recorder does

    if not args.bag.exists():
        raise UserError(f"sequence not found: {args.bag}")
    cfg = config_from_args(args)
    cfg = calibration_from_args(cfg, args)
    if args.rerun == VIEWER:
        problem = display_problem()
        if problem:
            raise UserError(f"--rerun without a file spawns the Rerun viewer, but {problem}; give --rerun FILE.rrd "
                            f"to write a recording and open it elsewhere with `rerun FILE.rrd`")
    elif args.rerun is not None and Path(args.rerun).suffix != ".rrd":
        raise UserError(f"--rerun {args.rerun}: a Rerun recording file ends in .rrd")
    metrics = run_sequence(cfg, args.bag, args.out, progress=not args.quiet, overwrite=args.overwrite,
                           rerun=args.rerun, record=args.record)
    print_summary(metrics, args.out)
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run SLAM on a bag or image folder: trajectories, map, metrics, report",
                       description="Run the pipeline on one sequence and write everything into --out.")
    p.add_argument("--bag", "-b", type=Path, required=True, help="ROS1/ROS2 bag or image folder")
    p.add_argument("--out", "-o", type=Path, required=True,
                   help="output folder (written when the run is complete; an earlier run there is refused)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out (as a whole)")
    add_common_run_args(p)
    p.add_argument("--body-from-cam", type=Path, metavar="FILE",
                   help="T_body_cam (left camera in the body frame) replacing the calibration's: a YAML 4x4 "
                        "matrix, a mapping with T_body_cam [and body_name], or a Kalibr camchain-imucam "
                        "(inverse of cam0.T_cam_imu)")
    p.add_argument("--rerun", nargs="?", const="viewer", metavar="FILE.rrd",
                   help="also write a Rerun recording: images with keypoints, trajectories, keyframes, loops, "
                        "map, per-frame scalars (open with `rerun FILE.rrd`); without FILE, stream them live to a "
                        "Rerun viewer spawned for the run (needs a display)")
    p.add_argument("--record", type=Path, metavar="FILE",
                   help="also write the Tracking stage's output (every frame and keyframe packet, calibration, "
                        "config, ground truth) into FILE, a versioned .npz that `forest-slam replay` runs the "
                        "later stages from")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_run)
