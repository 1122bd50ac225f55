"""`forest-slam demo`: render the embedded synthetic forest, run the whole pipeline, print the comparison."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path


def cmd_demo(args: argparse.Namespace) -> int:
    from forestslam.commands.run import print_summary
    from forestslam.config import load_config
    from forestslam.paths import config_path
    from forestslam.pipeline import run_sequence
    from forestslam.datasets.synth import synthesize

    t_start = time.perf_counter()
    out = Path(args.out)
    data = out / "data"
    bag = data / f"{args.name}.bag"
    meta = data / f"{args.name}.meta.json"
    want = {"frames": args.frames, "trajectory": args.trajectory, "seed": args.seed, "scale": args.scale}
    have = json.loads(meta.read_text()) if meta.is_file() else {}
    if not bag.exists() or any(have.get(k) != v for k, v in want.items()):
        print(f"rendering the synthetic forest: {args.frames} frames, {args.trajectory}, scale {args.scale} ...")
        synthesize(data, args.name, args.frames, args.trajectory, args.seed, args.scale, progress=True,
                   workers=os.cpu_count() or 1)
    else:
        print(f"using the rendered sequence {bag}")
    overrides = list(args.set or [])
    if args.features:
        overrides.append(f"features.name={args.features}")
    cfg = load_config(config_path("synthetic.yaml"), overrides)
    run_dir = out / "run"
    metrics = run_sequence(cfg, bag, run_dir, progress=True, overwrite=True)   # the demo replaces its own run
    print()
    print_summary(metrics, run_dir)
    print(f"demo finished in {time.perf_counter() - t_start:.0f} s")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="render the embedded synthetic forest and run the full pipeline on it")
    p.add_argument("--out", "-o", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--name", default="forest_loop")
    # 380 frames: one 30 m circuit and 6 m of it again, so that loop closing has a revisit to find
    p.add_argument("--frames", type=int, default=380)
    p.add_argument("--trajectory", default="loop", choices=["loop", "figure8", "straight"])
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--scale", type=float, default=0.5)
    p.add_argument("--features", help="feature front end (default from configs/synthetic.yaml)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=cmd_demo)
