"""`forest-slam ablate`: features x motion blur grid on one or more bags (the original's Table 5.4)."""

from __future__ import annotations

import argparse
from pathlib import Path

DEFAULT_FEATURES = "orb+bf,superpoint+superglue,aliked+lightglue"


def add_sweep_args(p: argparse.ArgumentParser) -> None:
    """Arguments every study shares: config, overrides, output, where the Ray tasks run."""
    p.add_argument("--config", "-c", type=Path, help="YAML config for every run (default: built-in defaults)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key for every run (repeatable)")
    p.add_argument("--out", "-o", type=Path, required=True, help="output folder (one run folder per task)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier study in --out (as a whole)")
    p.add_argument("--ray-address", help="Ray cluster address (default: a local Ray instance)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (default: all)")
    p.add_argument("--serial", action="store_true", help="run the tasks one after the other in this process")
    p.add_argument("--no-peers", action="store_true",
                   help="no ORB-SLAM3 row, even where pyorbslam3 (the optional extra) is installed")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ablate", help="feature x motion-blur study: median RPE table (Table 5.4 layout) and ATE",
                       description="Run every (bag, features, blur K) combination as an independent Ray task and "
                                   "print median RPE % with rows = features and columns = K, then ATE RMSE.")
    p.add_argument("--bag", "-b", type=Path, help="sequence (bag or image folder)")
    p.add_argument("--bags", type=Path, nargs="+", default=[], help="more sequences")
    p.add_argument("--features", default=DEFAULT_FEATURES, help=f"comma list (default {DEFAULT_FEATURES})")
    p.add_argument("--blur", default="0,10,20", help="comma list of motion-blur kernel sizes (default 0,10,20)")
    p.add_argument("--trajectory", default="odometry,ba,slam",
                   help="comma list of trajectories in the tables: odometry (the original system), ba (BA only), "
                        "slam (with loop closure); default all three, then one whole-system ATE table")
    p.add_argument("--no-match-pictures", action="store_true", help="skip match pictures at the worst blur")
    add_sweep_args(p)
    p.set_defaults(func=run)


def _split(text: str, what: str) -> list[str]:
    from forestslam.errors import UserError

    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise UserError(f"--{what} is empty")
    if len(set(items)) != len(items):
        raise UserError(f"--{what} lists a value twice: {text}")
    return items


def run(args: argparse.Namespace) -> int:
    from forestslam.config import load_config
    from forestslam.errors import UserError
    from forestslam.runfolder import check_output_folder, output_folder
    from forestslam.sweep import (SweepTask, ablation_tables, peers_available, relocate_results, run_grid,
                                  task_config, write_study)

    bags = ([args.bag] if args.bag else []) + list(args.bags)
    if not bags:
        raise UserError("give a sequence with --bag (and more with --bags)")
    for b in bags:
        if not b.exists():
            raise UserError(f"sequence not found: {b}")
    stems = [b.stem for b in bags]
    if len(set(stems)) != len(stems):
        raise UserError(f"sequences must have distinct names, got {stems}")
    features = _split(args.features, "features")
    try:
        blurs = [int(x) for x in _split(args.blur, "blur")]
    except ValueError:
        raise UserError(f"--blur must be a comma list of integers, got {args.blur!r}") from None
    if any(k < 0 for k in blurs):
        raise UserError(f"--blur kernel sizes must be >= 0, got {blurs}")
    base = load_config(args.config, args.set).model_dump(mode="json")
    trajectories = _split(args.trajectory, "trajectory")
    if unknown := [t for t in trajectories if t not in ("odometry", "ba", "slam")]:
        raise UserError(f"--trajectory: unknown {', '.join(unknown)} (choose from odometry, ba, slam)")
    worst = max(blurs)
    peers = peers_available(args.no_peers)      # ORB-SLAM3 once per (bag, K), beside the first features' run
    check_output_folder(args.out, args.overwrite)
    with output_folder(args.out, args.overwrite, "ablate") as tmp:
        tasks = []
        for bag, stem in zip(bags, stems):
            for f in features:
                for k in blurs:
                    cfg = task_config(base, [f"features.name={f}", f"degradation.blur_kernel={k}"])
                    tasks.append(SweepTask(name=f"{stem}/{f}/K{k}", out_dir=str(tmp / stem / f / f"blur{k}"),
                                           params={"bag": stem, "features": f, "blur": k}, config=cfg,
                                           bag=str(bag.resolve()),
                                           kwargs={"match_pictures": k == worst and not args.no_match_pictures,
                                                   "peers": peers if f == features[0] else []}))
        results = run_grid(tasks, ray_address=args.ray_address, num_cpus=args.num_cpus, use_ray=not args.serial)
        results = relocate_results(results, tmp, args.out)
        md, data = ablation_tables(results, features=features, blurs=blurs, trajectories=trajectories)
        return write_study(tmp, "ablation", md, data, results, shown=args.out)
