#!/usr/bin/env python
"""The Tracking stage alone on a bag, in this process, as the tracking process runs it (the same
front end, tracker and frames; no other stage beside it): its wall-clock and CPU time, kernel
time and page faults, and optionally Python's profile of it.

    .venv/bin/python tools/profile_tracking.py --bag out/bench/data/loop400-s7-x0.5.bag
    .venv/bin/python tools/profile_tracking.py --bag B --features orb+bf --profile 30 --sort tottime
    .venv/bin/python tools/profile_tracking.py --bag B --glibc-defaults     # as before keep_freed_memory

By default the allocator keeps freed memory as the tracking process's does
(`forestslam.tracking_process.keep_freed_memory`); `--glibc-defaults` leaves glibc's defaults.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bag", type=Path, required=True)
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "synthetic.yaml")
    p.add_argument("--features", help="features.name (default: the config's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--glibc-defaults", action="store_true", help="do not keep freed memory")
    p.add_argument("--profile", type=int, default=0, metavar="N", help="print the N costliest functions")
    p.add_argument("--sort", default="cumulative", choices=["cumulative", "tottime"])
    args = p.parse_args()

    if not args.glibc_defaults:
        from forestslam.tracking_process import keep_freed_memory

        keep_freed_memory()
    t0 = time.perf_counter()
    from forestslam.config import load_config
    from forestslam.datasets.sequence import open_sequence
    from forestslam.pipeline import _make_frontend, find_calibration
    from forestslam.tracking_process import track_frames
    from frontend import patch_kernels
    from frontend.tracker import Tracker

    overrides = list(args.set) + ([f"features.name={args.features}"] if args.features else [])
    cfg = load_config(args.config, overrides)
    seq = open_sequence(args.bag, cfg.dataset, calibration=find_calibration(cfg, args.bag, None))
    tracker = Tracker(_make_frontend(cfg), seq.calibration.rectified_camera, cfg.stereo, cfg.odometry)
    patch_kernels.load()
    t1 = time.perf_counter()
    prof = cProfile.Profile() if args.profile else None
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t2 = time.perf_counter()
    if prof is not None:
        prof.enable()
    n = sum(1 for _ in track_frames(cfg, seq, tracker))
    if prof is not None:
        prof.disable()
    t3 = time.perf_counter()
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    wall = t3 - t2
    print(f"{args.bag.name} {cfg.features.name}: setup {t1 - t0:.2f} s (imports, sequence, networks, kernels); "
          f"tracking {n} frames in {wall:.2f} s ({n / wall:.2f} frames/s), {tracker.stats['keyframes']} keyframes; "
          f"CPU user {r1.ru_utime - r0.ru_utime:.2f} s, kernel {r1.ru_stime - r0.ru_stime:.2f} s, "
          f"{r1.ru_minflt - r0.ru_minflt} page faults"
          + (" (glibc defaults)" if args.glibc_defaults else ""))
    if prof is not None:
        pstats.Stats(prof, stream=sys.stdout).sort_stats(args.sort).print_stats(args.profile)
    return 0


if __name__ == "__main__":
    sys.exit(main())
