"""`forest-slam ablate`: features x motion blur grid on one or more bags (the original's Table 5.4),
or on rendered forest loops under the conditions of a real forest (sharp / exposure / sway / both,
several seeds each: `--conditions`)."""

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
    p.add_argument("--conditions", help="instead of bags: render synthetic loops under these conditions, comma list "
                                        "of sharp,exposure,sway,both (rows of the table, averaged over --seeds)")
    p.add_argument("--seeds", default="1,2,3", help="with --conditions: world seeds, one loop each (default 1,2,3)")
    p.add_argument("--frames", type=int, default=360, help="with --conditions: frames per loop (default 360)")
    p.add_argument("--scale", type=float, default=0.5, choices=[1.0, 0.5, 0.25],
                   help="with --conditions: image scale (default 0.5 = 480x300)")
    p.add_argument("--exposure-jitter", type=float, default=0.2, metavar="G",
                   help="with --conditions: exposure jitter of 'exposure' and 'both' (default 0.2)")
    p.add_argument("--sway", type=float, default=0.3, metavar="F",
                   help="with --conditions: swaying share of the foliage of 'sway' and 'both' (default 0.3)")
    p.add_argument("--data", type=Path, help="with --conditions: folder of the rendered loops, reused when "
                                             "already there (default: OUT/sequences)")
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


def _conditions(args: argparse.Namespace) -> list[tuple[str, int]]:
    """(condition, seed) of every loop --conditions asks for ([] without it)."""
    from forestslam.datasets.synth import CONDITION_NAMES
    from forestslam.errors import UserError

    if not args.conditions:
        return []
    if args.bag or args.bags:
        raise UserError("give either sequences (--bag/--bags) or --conditions (rendered loops), not both")
    conditions = _split(args.conditions, "conditions")
    bad = [c for c in conditions if c not in CONDITION_NAMES]
    if bad:
        raise UserError(f"--conditions: unknown {', '.join(bad)} (choose from {', '.join(CONDITION_NAMES)})")
    try:
        seeds = [int(x) for x in _split(args.seeds, "seeds")]
    except ValueError:
        raise UserError(f"--seeds must be a comma list of integers, got {args.seeds!r}") from None
    if args.frames < 2:
        raise UserError(f"--frames must be at least 2, got {args.frames}")
    return [(c, s) for c in conditions for s in seeds]


def _render_conditions(args: argparse.Namespace, loops: list[tuple[str, int]], data: Path) -> list[Path]:
    """The bags of `loops` in `data`, rendered (`forest-slam synth`) where not there yet."""
    import os

    from forestslam.datasets.synth import condition_kwargs, synthesize

    bags = []
    for condition, seed in loops:
        name = f"{condition}-s{seed}"
        if not (data / f"{name}.meta.json").is_file():
            synthesize(data, name, args.frames, "loop", seed, args.scale,
                       workers=os.cpu_count() or 1, **condition_kwargs(condition, args.exposure_jitter, args.sway))
        bags.append(data / f"{name}.bag")
    return bags


def run(args: argparse.Namespace) -> int:
    from forestslam.config import load_config
    from forestslam.errors import UserError
    from forestslam.runfolder import check_output_folder, output_folder
    from forestslam.sweep import (SweepTask, ablation_tables, condition_tables, peers_available, relocate_results,
                                  run_grid, task_config, write_study)

    loops = _conditions(args)
    bags = ([args.bag] if args.bag else []) + list(args.bags)
    if not bags and not loops:
        raise UserError("give a sequence with --bag (and more with --bags), or --conditions")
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
    trajectories = _split(args.trajectory, "trajectory")
    if unknown := [t for t in trajectories if t not in ("odometry", "ba", "slam")]:
        raise UserError(f"--trajectory: unknown {', '.join(unknown)} (choose from odometry, ba, slam)")
    # a BA-only row needs the second back end of every run
    base = load_config(args.config, list(args.set) + (["eval.compare_ba=true"] if "ba" in trajectories else [])
                       ).model_dump(mode="json")
    worst = max(blurs)
    peers = peers_available(args.no_peers)      # ORB-SLAM3 once per (bag, K), beside the first features' run
    check_output_folder(args.out, args.overwrite)
    with output_folder(args.out, args.overwrite, "ablate") as tmp:
        if loops:
            bags = _render_conditions(args, loops, args.data or tmp / "sequences")
            stems = [b.stem for b in bags]
        tasks = []
        for i, (bag, stem) in enumerate(zip(bags, stems)):
            extra = {"condition": loops[i][0], "seed": loops[i][1]} if loops else {}
            for f in features:
                for k in blurs:
                    cfg = task_config(base, [f"features.name={f}", f"degradation.blur_kernel={k}"])
                    tasks.append(SweepTask(name=f"{stem}/{f}/K{k}", out_dir=str(tmp / stem / f / f"blur{k}"),
                                           params={"bag": stem, "features": f, "blur": k, **extra}, config=cfg,
                                           bag=str(bag.resolve()),
                                           kwargs={"match_pictures": k == worst and not args.no_match_pictures,
                                                   "peers": peers if f == features[0] else []}))
        results = run_grid(tasks, ray_address=args.ray_address, num_cpus=args.num_cpus, use_ray=not args.serial)
        results = relocate_results(results, tmp, args.out)
        if loops:
            md, data = condition_tables(results, conditions=list(dict.fromkeys(c for c, _ in loops)),
                                        features=features, blurs=blurs)
        else:
            md, data = ablation_tables(results, features=features, blurs=blurs, trajectories=trajectories)
        return write_study(tmp, "ablation", md, data, results, shown=args.out)
