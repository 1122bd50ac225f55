"""`forest-slam eval`: RPE/ATE of TUM trajectories against a ground truth (leaderboard protocol)."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval", help="RPE (evo point_distance_error_ratio, median) and ATE of trajectories against ground truth",
        description="Evaluate one or more TUM trajectories against a ground-truth TUM file by the BotanicGarden "
                    "leaderboard protocol; the numbers equal evo_rpe/evo_ape on the same files.")
    p.add_argument("--est", nargs="+", required=True, metavar="TUM", help="estimated trajectories (TUM)")
    p.add_argument("--gt", required=True, metavar="TUM", help="ground-truth trajectory (TUM)")
    p.add_argument("--segment", default="auto",
                   help="RPE segment length in metres, or 'auto' (20 m below a 300 m path, else 100 m)")
    p.add_argument("--mono", action="store_true", help="monocular: Sim(3) alignment (scale corrected)")
    p.add_argument("--names", nargs="+", help="row names (default: file names)")
    p.add_argument("--config", help="config YAML: eval settings, and calibration.T_body_cam to compare a "
                                    "left_camera trajectory with a body ground truth")
    p.add_argument("--out", help="folder for metrics.json, eval.md, the pictures and report.html")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier result in --out (as a whole)")
    p.add_argument("--json", action="store_true", help="print the table as JSON instead of markdown")
    p.set_defaults(func=run)


def _names(paths: list[str], given: list[str] | None) -> list[str]:
    from forestslam.errors import UserError

    if given:
        if len(given) != len(paths):
            raise UserError(f"--names gives {len(given)} names for {len(paths)} --est files")
        names = list(given)
    else:
        names = [Path(p).stem for p in paths]
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}_{seen[n]}")
    return out


def in_gt_frame(t, gt, calibration, source: str):
    """`t` (a Trajectory) moved to the ground truth's body: a left_camera trajectory against a
    ground truth of `calibration.body_name` goes through `calibration.T_body_cam`; other mismatches
    of the files' `# frame:` headers are warned about."""
    import numpy as np

    if calibration is not None and t.frame == "left_camera" and gt.frame == calibration.body_name:
        T_body_cam = np.asarray(calibration.T_body_cam, float)
        log.info("%s: left_camera poses moved to the %s frame with calibration.T_body_cam", source, gt.frame)
        return t.transformed(T_right=np.linalg.inv(T_body_cam), frame=gt.frame)
    if t.frame not in ("unknown", gt.frame) and gt.frame != "unknown":
        log.warning("%s describes %r but the ground truth describes %r (give a config with "
                    "calibration.T_body_cam to convert)", source, t.frame, gt.frame)
    return t


def run(args: argparse.Namespace) -> int:
    from forestslam.config import EvalConfig, load_config
    from forestslam.errors import UserError
    from forestslam.evaluation.trajectory import evaluate_many, metrics_table_json, metrics_table_markdown
    from forestslam.datasets.trajectory import Trajectory

    if args.out:
        from forestslam.runfolder import check_output_folder

        check_output_folder(args.out, args.overwrite)
    cfg = load_config(args.config) if args.config else None
    ecfg = cfg.eval if cfg else EvalConfig()
    gt = Trajectory.read_tum(args.gt)
    ests = {}
    for name, path in zip(_names(args.est, args.names), args.est):
        ests[name] = in_gt_frame(Trajectory.read_tum(path), gt, cfg.calibration if cfg else None, str(path))
    if args.segment == "auto":
        seg = None
    else:
        try:
            seg = float(args.segment)
        except ValueError:
            raise UserError(f"--segment must be a number of metres or 'auto', got {args.segment!r}") from None
        if seg <= 0:
            raise UserError(f"--segment must be positive, got {seg}")
    rows = evaluate_many(ests, gt, segment_m=seg, cfg=ecfg, mono=args.mono)
    print(metrics_table_json(rows) if args.json else metrics_table_markdown(rows), end="" if not args.json else "\n")
    if args.out:
        from forestslam.reporting.plots import write_standard_plots
        from forestslam.reporting.report import write_report
        from forestslam.runfolder import output_folder
        from frontend.io import write_text_atomic

        with output_folder(args.out, args.overwrite, "eval") as out:
            metrics = {"sequence": Path(args.gt).stem, "trajectories": {r.name: r.to_dict() for r in rows}}
            write_text_atomic(out / "metrics.json", json.dumps(metrics, indent=2))
            write_text_atomic(out / "eval.md", metrics_table_markdown(rows))
            write_standard_plots(out, rows)
            write_report(out)
        print(f"report: {Path(args.out) / 'report.html'}")
    return 0
