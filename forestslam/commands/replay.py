"""`forest-slam replay`: the stages after Tracking (local BA, loop closing, map fusion, outputs)
from a record written by `forest-slam run --record FILE`."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_replay(args: argparse.Namespace) -> int:
    from forestslam.commands.run import overrides_from_args, print_summary
    from forestslam.pipeline import replay_record

    metrics = replay_record(args.record, args.out, config=args.config, overrides=overrides_from_args(args),
                            progress=not args.quiet, overwrite=args.overwrite)
    print_summary(metrics, args.out)
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run local BA, loop closing, map fusion and the outputs from a record "
                                      "(run --record)",
                       description="Run the stages after Tracking from a record written by `forest-slam run "
                                   "--record FILE` and write a run folder into --out. With the record's own "
                                   "settings the trajectories, maps and metrics (but timings) are those of the "
                                   "recording run; --config and --set change the later stages' settings "
                                   "(name, device, backend, loop, mapping, eval).")
    p.add_argument("record", type=Path, help="the record (.npz) written by run --record")
    p.add_argument("--out", "-o", type=Path, required=True,
                   help="output folder (written when the replay is complete; an earlier run there is refused)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out (as a whole)")
    p.add_argument("--config", "-c", type=Path,
                   help="YAML config whose backend, loop, mapping and eval sections (defaults included) replace "
                        "the record's")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a later stage's config key, e.g. --set backend.window_size=15 (repeatable)")
    p.add_argument("--loop", choices=["on", "off"], help="loop closing (off: odometry + BA only)")
    p.add_argument("--compare", choices=["ba"],
                   help="ba: also the BA-only trajectory (a second back end without loops; doubles the back end's cost)")
    p.add_argument("--device", help="auto | cpu | cuda (the loop verification's matcher)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_replay)
