"""`forest-slam leaderboard`: every sequence in a folder, per-sequence and average table (BotanicGarden layout)."""

from __future__ import annotations

import argparse
from pathlib import Path

from forestslam.commands.ablate import add_sweep_args


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("leaderboard", help="run every sequence in a folder: BotanicGarden leaderboard table",
                       description="Run each sequence (*.bag, ROS2 bag folders, image folders) in --bags as an "
                                   "independent Ray task with one config, and print median RPE per sequence and "
                                   "on average, with the published rows beside ours for real BotanicGarden "
                                   "sequences.")
    p.add_argument("--bags", type=Path, required=True, help="folder with the sequences")
    add_sweep_args(p)
    p.set_defaults(func=run)


def find_sequences(folder: Path) -> list[Path]:
    """ROS1 bags (*.bag), ROS2 bag folders (metadata.yaml) and image folders (times.txt) in `folder`."""
    out = []
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix == ".bag":
            out.append(p)
        elif p.is_dir() and ((p / "metadata.yaml").is_file() or (p / "times.txt").is_file()):
            out.append(p)
    return out


def run(args: argparse.Namespace) -> int:
    from forestslam.config import load_config
    from forestslam.errors import UserError
    from forestslam.runfolder import check_output_folder, output_folder
    from forestslam.sweep import (SweepTask, leaderboard_tables, peers_available, relocate_results, run_grid,
                                  task_config, write_study)

    if not args.bags.is_dir():
        raise UserError(f"--bags must be a folder of sequences: {args.bags}")
    seqs = find_sequences(args.bags)
    if not seqs:
        have = ", ".join(sorted(p.name for p in args.bags.iterdir())[:20]) or "nothing"
        raise UserError(f"no sequences (*.bag, ROS2 bag folders, image folders) in {args.bags}; it has: {have}")
    cfg = task_config(load_config(args.config, args.set).model_dump(mode="json"))
    check_output_folder(args.out, args.overwrite)
    peers = peers_available(args.no_peers)      # an ORB-SLAM3 column where pyorbslam3 is installed
    with output_folder(args.out, args.overwrite, "leaderboard") as tmp:
        tasks = [SweepTask(name=p.stem, out_dir=str(tmp / p.stem), params={"sequence": p.stem}, config=cfg,
                           bag=str(p.resolve()), kwargs={"peers": peers}) for p in seqs]
        results = run_grid(tasks, ray_address=args.ray_address, num_cpus=args.num_cpus, use_ray=not args.serial)
        results = relocate_results(results, tmp, args.out)
        md, data = leaderboard_tables(results)
        return write_study(tmp, "leaderboard", md, data, results, shown=args.out)
