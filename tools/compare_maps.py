"""Compare the maps of several runs of one sequence over the same observed region.

Each run evaluates its own `map.ply` over what its cameras see within its map's range, which differs
between a stereo map (8 m at 480x300) and a LiDAR map (`mapping.lidar_max_range_m`). This puts every
run's `map.ply` into the ground-truth scan's frame (the SE(3) alignment of its SLAM trajectory, as the
run does) and counts completeness over one region: what 60 evenly spaced poses of the first run's
SLAM trajectory see within `--max-range`. Prints one markdown row per run.

    .venv/bin/python tools/compare_maps.py --bag data/loop400l.bag --max-range 8.2 \
        runs/loop400l-stereo runs/loop400l-lidar runs/loop400l-both
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    from forestslam.config import load_config
    from forestslam.datasets.sequence import open_sequence
    from forestslam.datasets.trajectory import Trajectory
    from forestslam.outputs import alignment_transform
    from forestslam.paths import config_path
    from mapping.evaluate import evaluate_map, ground_truth
    from mapping.fusion import read_ply

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders of the same sequence")
    ap.add_argument("--bag", type=Path, required=True, help="the sequence (its .gt_map.ply lies beside it)")
    ap.add_argument("--max-range", type=float, default=8.2, help="observed region: metres from the cameras")
    ap.add_argument("--poses", type=int, default=60, help="camera poses of the observed-region crop")
    args = ap.parse_args()

    seq = open_sequence(args.bag, load_config(config_path("synthetic.yaml")).dataset)
    gt, cam, T_left_rect = seq.ground_truth, seq.calibration.rectified_camera, seq.calibration.T_left_rectleft
    scan = ground_truth(np.asarray(read_ply(args.bag.with_suffix(".gt_map.ply")).points))   # once for every run
    first = Trajectory.read_tum(args.runs[0] / "trajectory_slam.tum")
    idx = np.linspace(0, len(first) - 1, args.poses).round().astype(int)
    print("| run | map points | accuracy median / p90 cm | completeness median / p90 cm | P / R / F @10 cm | F @5 cm |")
    print("| --- | --- | --- | --- | --- | --- |")
    for run in args.runs:
        traj = Trajectory.read_tum(run / "trajectory_slam.tum")
        T_gt_run = alignment_transform(traj, gt)
        # the crop's poses: the first run's, moved into this run's world through the ground truth
        views = np.linalg.inv(T_gt_run) @ alignment_transform(first, gt) @ first.poses[idx] @ T_left_rect
        m = evaluate_map(np.asarray(read_ply(run / "map.ply").points), scan, T_gt_world=T_gt_run,
                         observed_poses=views, camera=cam, max_range=args.max_range)
        print(f"| {run.name} | {m.n_map} | {100 * m.accuracy_median:.1f} / {100 * m.accuracy_p90:.1f} | "
              f"{100 * m.completeness_median:.1f} / {100 * m.completeness_p90:.1f} | {m.precision['10']:.3f} / "
              f"{m.recall['10']:.3f} / {m.fscore['10']:.3f} | {m.fscore['5']:.3f} |")


if __name__ == "__main__":
    main()
