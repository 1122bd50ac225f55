"""`forest-slam peer orbslam3`: run another SLAM system on a sequence with our reader and rectification,
writing its trajectories as TUM for `forest-slam compare` (see forestslam/peers); `forest-slam peer
orbslam3-vocab`: the ORB vocabulary it needs, trained from sequences."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("peer", help="run another SLAM system (ORB-SLAM3) on a sequence, for `compare`",
                       description="Run a peer system on the rectified pairs of a sequence and write its "
                                   "online and final trajectories (TUM, left camera) into --out.")
    s = p.add_subparsers(dest="peer", metavar="SYSTEM")
    o = s.add_parser("orbslam3", help="ORB-SLAM3 stereo through pyorbslam3 (GPL-3.0; `make peers`)")
    o.add_argument("--bag", "-b", type=Path, required=True, help="ROS1/ROS2 bag or image folder")
    o.add_argument("--out", "-o", type=Path, required=True,
                   help="output folder (written when complete; an earlier one there is refused)")
    o.add_argument("--overwrite", action="store_true", help="replace an earlier output in --out (as a whole)")
    o.add_argument("--config", "-c", type=Path, help="config YAML (dataset topics, calibration)")
    o.add_argument("--calib", type=Path, help="calibration YAML, ours or a Kalibr camchain")
    o.add_argument("--max-frames", type=int, help="read at most this many stereo pairs")
    o.add_argument("--blur", type=int, help="motion-blur kernel size applied to both images, as `run --blur`")
    o.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    o.add_argument("--vocabulary", type=Path, help="ORB-SLAM3's ORBvoc.txt (default: $PYORBSLAM3_VOCAB or "
                                                 "pyorbslam3's cache; else a 10 x 6 one is trained from 150 images of the "
                                                 "sequence)")
    o.add_argument("--orb-features", type=int, default=1200, help="ORB features per image (ORBextractor.nFeatures)")
    o.set_defaults(func=run_orbslam3)
    v = s.add_parser("orbslam3-vocab", help="train an ORB vocabulary (DBoW2 text, as ORBvoc.txt) from sequences",
                     description="Hierarchical k-majority clustering of the ORB descriptors of rectified left "
                                 "images into a DBoW2 text vocabulary for `peer orbslam3 --vocabulary`, for when "
                                 "ORB-SLAM3's own ORBvoc.txt cannot be had.")
    v.add_argument("--bags", "-b", type=Path, nargs="+", required=True, help="ROS1/ROS2 bags or image folders")
    v.add_argument("--out", "-o", type=Path, required=True, help="vocabulary file to write (.txt)")
    v.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    v.add_argument("--config", "-c", type=Path, help="config YAML (dataset topics, calibration)")
    v.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    v.add_argument("--step", type=int, default=10, help="use every STEP-th frame (default 10)")
    v.add_argument("--orb-features", type=int, default=1200, help="ORB features per image (default 1200)")
    # 10 x 6 as ORBvoc.txt: with fewer levels ORB-SLAM3's loop detector found no loop on a forest loop
    v.add_argument("--k", type=int, default=10, help="children per node (default 10)")
    v.add_argument("--levels", type=int, default=6, help="tree depth (default 6)")
    v.set_defaults(func=train_vocab)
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
    from forestslam.commands.run import overrides_from_args

    cfg = load_config(args.config, overrides_from_args(args))
    cal = cfg.calibration
    if args.calib is not None:
        from forestslam.datasets.kalibr import read_calibration

        cal = read_calibration(args.calib)
    with output_folder(args.out, args.overwrite, "peer") as tmp:
        res = peer.run_orbslam3(args.bag, tmp, dataset=cfg.dataset.model_dump(),
                                calibration=None if cal is None else cal.model_dump(), vocabulary=args.vocabulary,
                                n_features=args.orb_features, degradation=cfg.degradation.model_dump())
    traj = args.out / res.trajectory.name
    gt_file = None if res.ground_truth is None else args.out / res.ground_truth.name
    online = None if res.online is None else args.out / res.online.name
    ms = "n/a" if res.track_ms_median is None else f"{res.track_ms_median:.1f} ms"
    print(f"ORB-SLAM3: {res.frames} frames in {res.wall_s:.1f} s ({res.fps:.1f} frames/s; one track call "
          f"{ms} median), tracking states {res.states}")
    print(f"vocabulary: {res.vocabulary}")
    print(f"trajectory: {traj} (final){'' if online is None else f', {online} (online)'}")
    if gt_file is not None:
        from forestslam.evaluation.trajectory import COMPARE_COLUMNS, evaluate_many, metrics_table_markdown
        from forestslam.datasets.trajectory import Trajectory

        gt = Trajectory.read_tum(gt_file)
        ests = {"orbslam3": traj} if online is None else {"orbslam3-online": online, "orbslam3": traj}
        rows = evaluate_many({k: Trajectory.read_tum(v) for k, v in ests.items()}, gt)
        print(metrics_table_markdown(rows, COMPARE_COLUMNS), end="")
        est_args = " ".join(f"{k}={v}" for k, v in ests.items())
        print(f"compare with a run: forest-slam compare --gt {gt_file} --est {est_args} --run RUN_DIR --out DIR")
    return 0


def train_vocab(args: argparse.Namespace) -> int:
    """ORB descriptors of every --step-th rectified left image of each sequence -> a DBoW2 text vocabulary."""
    from forestslam.config import load_config
    from forestslam.errors import UserError
    from forestslam.peers import orbslam3 as peer

    if args.out.suffix != ".txt":
        raise UserError(f"--out {args.out}: ORB-SLAM3 reads a text vocabulary: give a .txt file")
    if args.out.exists() and not args.overwrite:
        raise UserError(f"{args.out} exists: give --overwrite to replace it")
    if args.step < 1:
        raise UserError(f"--step must be 1 or more, got {args.step}")
    for bag in args.bags:
        if not bag.exists():
            raise UserError(f"sequence not found: {bag}")
    cfg = load_config(args.config, list(args.set or []))
    descs = []
    for bag in args.bags:
        seq = peer.open_sequence_for_peer(bag, cfg.dataset.model_dump(),
                                          None if cfg.calibration is None else cfg.calibration.model_dump())
        descs += peer.sequence_descriptors(seq, args.step, args.orb_features)
    n_words = peer.train_vocabulary(descs, args.out, k=args.k, levels=args.levels)
    print(f"vocabulary: {args.out}: {n_words} words (k={args.k}, {args.levels} levels) from the ORB features "
          f"of {len(descs)} images of {len(args.bags)} sequence(s)")
    print(f"use it with: forest-slam peer orbslam3 --bag B --out DIR --vocabulary {args.out}")
    return 0
