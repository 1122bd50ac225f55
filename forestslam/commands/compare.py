"""`forest-slam compare`: other systems' trajectories (TUM, KITTI or EuRoC files) and our run's side by
side against one ground truth: a markdown table and a self-contained HTML page with the overlaid paths."""

from __future__ import annotations

import argparse
import json
import logging
import re
from pathlib import Path

log = logging.getLogger(__name__)

FORMATS = ("tum", "kitti", "euroc")
RUN_TRAJECTORIES = {"odometry": "trajectory_odometry.tum", "ba": "trajectory_ba.tum", "slam": "trajectory_slam.tum"}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare", help="compare trajectories of several systems (and our run) against a ground truth",
        description="One table (leaderboard median RPE, all-pairs median RPE, ATE RMSE, path length) for every "
                    "estimate, printed as markdown and written with an overlaid top-down plot into "
                    "OUT/compare.html. KITTI files have no stamps: a KITTI estimate takes the stamps of --stamps "
                    "FILE (one per line, as KITTI's times.txt), else those of the ground truth, and must then have "
                    "as many poses as the ground truth.")
    p.add_argument("--gt", required=True, type=Path, help="ground-truth trajectory")
    p.add_argument("--est", nargs="+", default=[], metavar="NAME=FILE", help="estimates, each named")
    p.add_argument("--run", type=Path, metavar="RUN_DIR",
                   help="a forest-slam run folder: adds its odometry, BA and SLAM trajectories")
    p.add_argument("--out", type=Path, help="folder for compare.md, compare.html, metrics.json and the pictures "
                                            "(written when complete; an earlier one there is refused)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier comparison in --out (as a whole)")
    p.add_argument("--format", choices=FORMATS, default="tum", help="format of the --est files (default tum)")
    p.add_argument("--gt-format", choices=("auto",) + FORMATS, default="auto",
                   help="format of the --gt file (default: from its first line: 8 numbers TUM, 12 KITTI, "
                        "comma-separated EuRoC)")
    p.add_argument("--stamps", type=Path, help="stamps in seconds, one per line, for KITTI files")
    p.add_argument("--segment", default="auto",
                   help="RPE segment length in metres, or 'auto' (20 m below a 300 m path, else 100 m)")
    p.add_argument("--mono", action="store_true", help="monocular: Sim(3) alignment (scale corrected)")
    p.set_defaults(func=run)


def _read_stamps(path: Path):
    import numpy as np

    from forestslam.datasets.trajectory import read_stamp_lines
    from forestslam.errors import UserError

    if not path.is_file():
        raise UserError(f"--stamps: file not found: {path}")
    vals = read_stamp_lines(path, UserError)
    if not vals:
        raise UserError(f"{path}: no stamps")
    return np.array(vals)


def detect_format(path: Path) -> str:
    """"tum", "kitti" or "euroc" from the first data line of a trajectory file (TUM when unsure)."""
    if not path.is_file():
        return "tum"   # read_tum names the missing file
    with path.open() as f:
        for line in f:
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            if "," in s and len(s.split(",")) >= 8:
                return "euroc"
            return "kitti" if len(s.split()) == 12 else "tum"
    return "tum"


def read_trajectory(path: Path, fmt: str, stamps=None, what: str = "--est"):
    """A trajectory file in `fmt`; KITTI poses get `stamps` (KITTI files have none)."""
    from forestslam.errors import UserError
    from forestslam.datasets.trajectory import Trajectory

    if fmt == "tum":
        return Trajectory.read_tum(path)
    if fmt == "euroc":
        return Trajectory.read_euroc(path)
    if stamps is None:
        raise UserError(f"{what} {path}: KITTI poses have no stamps; give --stamps FILE")
    return Trajectory.read_kitti(path, stamps)


def parse_estimates(items: list[str]) -> dict[str, Path]:
    from forestslam.errors import UserError

    out: dict[str, Path] = {}
    for it in items:
        name, sep, file = it.partition("=")
        if not sep or not name or not file:
            raise UserError(f"--est {it!r}: give NAME=FILE, e.g. orbslam3=CameraTrajectory.txt")
        if not _NAME.match(name):
            raise UserError(f"--est {it!r}: a name is letters, digits and _ . + - (it names files)")
        if name in out:
            raise UserError(f"--est: the name {name!r} is given twice")
        out[name] = Path(file)
    return out


def _segment(arg: str, gt) -> float:
    """The RPE segment length in metres: `auto` (the leaderboard's rule for the path) or a number."""
    from forestslam.errors import UserError
    from forestslam.evaluation.trajectory import segment_length

    if arg == "auto":
        return segment_length(gt.path_length())
    try:
        seg = float(arg)
    except ValueError:
        raise UserError(f"--segment must be a number of metres or 'auto', got {arg!r}") from None
    if seg <= 0:
        raise UserError(f"--segment must be positive, got {seg}")
    return seg


def _run_calibration(cfg_file: Path):
    """The calibration a run folder's config.yaml records (None: the run read it beside the bag).
    Only that section is validated, so a folder written by an older version, whose config has
    keys this version no longer knows, still compares."""
    from pydantic import ValidationError

    from forestslam.config import CalibrationConfig, read_yaml
    from forestslam.errors import UserError

    if not cfg_file.is_file():
        return None
    cal = read_yaml(cfg_file, "config", UserError).get("calibration")
    if cal is None:
        return None
    try:
        return CalibrationConfig.model_validate(cal)
    except ValidationError as e:
        raise UserError(f"{cfg_file}: calibration: {e.errors()[0]['msg']}") from None


def _add_run_trajectories(run_dir: Path, gt, ests: dict) -> None:
    """A run folder's trajectories (forestslam-odometry/ba/slam), in the ground truth's frame."""
    from forestslam.commands.eval import in_gt_frame
    from forestslam.errors import UserError
    from forestslam.datasets.trajectory import Trajectory

    if not run_dir.is_dir():
        raise UserError(f"--run: run folder not found: {run_dir}")
    cal = _run_calibration(run_dir / "config.yaml")
    found = 0
    for key, fname in RUN_TRAJECTORIES.items():
        f = run_dir / fname
        if f.is_file():
            name = f"forestslam-{key}"
            if name in ests:
                raise UserError(f"--est name {name!r} is taken by the --run trajectory of that name")
            ests[name] = in_gt_frame(Trajectory.read_tum(f), gt, cal, str(f))
            found += 1
    if not found:
        raise UserError(f"--run {run_dir}: no {', '.join(RUN_TRAJECTORIES.values())} in the folder")


def run(args: argparse.Namespace) -> int:
    from forestslam.errors import UserError
    from forestslam.evaluation.trajectory import COMPARE_COLUMNS, evaluate_many, metrics_table_markdown
    from forestslam.datasets.trajectory import Trajectory

    notes: list[str] = []
    if args.out:
        from forestslam.runfolder import check_output_folder

        check_output_folder(args.out, args.overwrite)
    est_files = parse_estimates(args.est)
    if not est_files and args.run is None:
        raise UserError("nothing to compare: give --est NAME=FILE ... and/or --run RUN_DIR")
    stamps = _read_stamps(args.stamps) if args.stamps else None
    gt_fmt = detect_format(args.gt) if args.gt_format == "auto" else args.gt_format
    if gt_fmt == "kitti" and stamps is None:
        raise UserError(f"--gt {args.gt}: KITTI poses have no stamps; give --stamps FILE")
    gt = read_trajectory(args.gt, gt_fmt, stamps, "--gt")
    if args.gt_format == "auto" and gt_fmt != "tum":
        notes.append(f"ground truth read as {gt_fmt.upper()} (from its first line)")
    if args.format == "kitti" and est_files:
        if stamps is not None:
            notes.append(f"KITTI estimates take their stamps from {args.stamps}")
        else:
            stamps = gt.stamps
            notes.append(f"KITTI estimates have no stamps: pose k is taken at the ground truth's k-th stamp "
                         f"({len(gt)} poses), so each must have exactly as many poses as {args.gt.name}")
    ests: dict[str, Trajectory] = {}
    for name, path in est_files.items():
        ests[name] = read_trajectory(path, args.format, stamps)
    if args.run is not None:
        _add_run_trajectories(args.run, gt, ests)
    seg = _segment(args.segment, gt)
    rows = evaluate_many(ests, gt, segment_m=seg, mono=args.mono)
    table = metrics_table_markdown(rows, COMPARE_COLUMNS)
    if notes:
        table += "".join(f"- {n}\n" for n in notes)
    print(table, end="")
    if args.out:
        from forestslam.reporting.plots import write_standard_plots
        from forestslam.reporting.report import build_compare_html
        from forestslam.runfolder import output_folder
        from frontend.io import write_text_atomic

        trajs = {r.name: r.to_dict() for r in rows}
        with output_folder(args.out, args.overwrite, "compare") as out:
            write_text_atomic(out / "metrics.json", json.dumps(
                {"ground_truth": str(args.gt), "rpe_segment_m": seg, "trajectories": trajs,
                 "files": {n: str(p) for n, p in est_files.items()}, "run": str(args.run) if args.run else None,
                 "notes": notes}, indent=2) + "\n")
            write_text_atomic(out / "compare.md", table)
            pics = write_standard_plots(out, rows)
            order = ["trajectory_topdown.png", "trajectory_xyz_speed.png", "rpe_along_path.png"]
            pics = sorted(pics, key=lambda p: (order.index(p.name) if p.name in order else len(order), p.name))
            write_text_atomic(out / "compare.html", build_compare_html(
                args.gt.name, trajs, pics, out, columns=COMPARE_COLUMNS, notes=notes + [f"ground truth: {args.gt}"]))
        print(f"report: {(args.out / 'compare.html').resolve()}")
    n_bad = sum(1 for r in rows if r.ate_rmse_m is None)
    if n_bad:
        log.warning("%d of %d trajectories could not be evaluated (see the notes under the table)", n_bad, len(rows))
    return 0
