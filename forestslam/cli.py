"""The `forest-slam` command line: thin subcommands that parse, call the library and print.

Each subcommand lives in `forestslam/commands/<name>.py` with `add_parser(subparsers)`, which
registers its arguments and sets `func` to a function taking the parsed args and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import traceback

# Set before numpy loads OpenBLAS: the run's process shares the cores with the tracking process, and
# BLAS threads of its own (the local BA's products) wait on a busy core (docs/experiments.md)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# module name in forestslam.commands, in the order `--help` lists them
COMMANDS = ["synth", "run", "replay", "eval", "compare", "peer", "map_eval", "match_eval", "ablate", "leaderboard", "calib", "weights", "demo", "info"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="forest-slam",
        description="Stereo visual SLAM for forests: learned features, GTSAM bundle adjustment, "
                    "loop closure, Open3D maps, BotanicGarden-protocol evaluation.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error (default: one line)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"forestslam.commands.{name}").add_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from forestslam.errors import caused_by_interrupt, user_error_types

    try:
        return int(args.func(args) or 0)
    except user_error_types() as e:
        if args.debug:
            traceback.print_exc()
        print(f"forest-slam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file or folder the system refused (permissions, disk full, ...)
        if args.debug:
            traceback.print_exc()
        where = f"{e.filename}: " if e.filename else ""
        print(f"forest-slam {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Exception) as e:   # Ctrl-C, also when an extension re-raised it as its own error
        if not caused_by_interrupt(e):
            raise
        if args.debug:
            traceback.print_exc()
        print(f"forest-slam {args.command}: interrupted; no output folder was completed", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
