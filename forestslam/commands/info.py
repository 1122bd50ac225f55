"""`forest-slam info`: what a sequence holds (topics, pairs, size, ground truth) without running anything."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_info(args: argparse.Namespace) -> int:
    from forestslam.config import load_config
    from forestslam.datasets.sequence import open_sequence

    cfg = load_config(args.config, list(args.set) + (["dataset.skip_corrupt=true"] if args.skip_corrupt else []))
    seq = open_sequence(args.bag, cfg.dataset)
    for k, v in seq.metadata.items():
        print(f"{k}: {v}")
    if seq.stats:
        print(f"pairing: {seq.stats}")
    gt = seq.ground_truth
    print(f"ground truth: {'none' if gt is None else f'{len(gt)} poses, path length {gt.path_length():.1f} m'}")
    if seq.calibration is not None:
        print(f"rectified camera: {seq.calibration.rectified_camera}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("info", help="describe a bag or image folder (pairs, topics, ground truth)")
    p.add_argument("--bag", "-b", type=Path, required=True)
    p.add_argument("--config", "-c", type=Path)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--skip-corrupt", action="store_true",
                   help="skip unreadable (corrupt) bag chunks and count the frames lost, instead of stopping")
    p.set_defaults(func=cmd_info)
