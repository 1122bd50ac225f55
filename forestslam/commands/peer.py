"""`forest-slam peer orbslam3`: run another SLAM system on a sequence with our reader and rectification,
writing its trajectory as TUM for `forest-slam compare` (see forestslam/peers)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("peer", help="run another SLAM system (ORB-SLAM3) on a sequence, for `compare`",
                       description="Run a peer system on the rectified pairs of a sequence and write its "
                                   "trajectory (TUM, left camera) into --out.")
    s = p.add_subparsers(dest="peer", metavar="SYSTEM")
    o = s.add_parser("orbslam3", help="ORB-SLAM3 stereo through pyorbslam3 (GPL-3.0; installed separately)")
    o.add_argument("--bag", "-b", type=Path, required=True, help="ROS1/ROS2 bag or image folder")
    o.add_argument("--out", "-o", type=Path, required=True,
                   help="output folder (written when complete; an earlier one there is refused)")
    o.add_argument("--overwrite", action="store_true", help="replace an earlier output in --out (as a whole)")
    o.add_argument("--config", "-c", type=Path, help="config YAML (dataset topics, calibration)")
    o.add_argument("--calib", type=Path, help="calibration YAML, ours or a Kalibr camchain")
    o.add_argument("--max-frames", type=int, help="read at most this many stereo pairs")
    o.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    o.add_argument("--vocabulary", type=Path, help="ORB-SLAM3's ORBvoc.txt (default: $PYORBSLAM3_VOCAB or "
                                                 "pyorbslam3's cache; else a small one is trained from the sequence)")
    o.add_argument("--orb-features", type=int, default=1200, help="ORB features per image (ORBextractor.nFeatures)")
    o.set_defaults(func=run_orbslam3)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_orbslam3(args: argparse.Namespace) -> int:
    from forestslam.config import load_config
    from forestslam.errors import UserError
    from forestslam.peers import orbslam3 as peer
    from forestslam.runfolder import check_output_folder, output_folder

    if not args.bag.exists():
        raise UserError(f"sequence not found: {args.bag}")
    why = peer.available()
    if why:
        raise UserError(why)
    check_output_folder(args.out, args.overwrite)
    overrides = list(args.set or [])
    if args.max_frames is not None:
        overrides.append(f"dataset.max_frames={args.max_frames}")
    cfg = load_config(args.config, overrides)
    cal = cfg.calibration
    if args.calib is not None:
        from forestslam.datasets.kalibr import read_calibration

        cal = read_calibration(args.calib)
    with output_folder(args.out, args.overwrite, "peer") as tmp:
        res = peer.run_orbslam3(args.bag, tmp, dataset=cfg.dataset.model_dump(),
                                calibration=None if cal is None else cal.model_dump(), vocabulary=args.vocabulary,
                                n_features=args.orb_features)
    traj = args.out / res.trajectory.name
    gt_file = None if res.ground_truth is None else args.out / res.ground_truth.name
    print(f"ORB-SLAM3: {res.frames} frames, tracking states {res.states}")
    print(f"vocabulary: {res.vocabulary}")
    print(f"trajectory: {traj}")
    if gt_file is not None:
        from forestslam.evaluation.trajectory import COMPARE_COLUMNS, evaluate_many, metrics_table_markdown
        from forestslam.datasets.trajectory import Trajectory

        gt = Trajectory.read_tum(gt_file)
        rows = evaluate_many({"orbslam3": Trajectory.read_tum(traj)}, gt)
        print(metrics_table_markdown(rows, COMPARE_COLUMNS), end="")
        print(f"compare with a run: forest-slam compare --gt {gt_file} --est orbslam3={traj} "
              f"--run RUN_DIR --out DIR")
    return 0
