#!/usr/bin/env python
"""Speed and accuracy of the whole pipeline in one table: for each front end and image scale,
`forest-slam run` (loop closing and mapping on) on a rendered forest sequence, then frames/s,
the real-time factor (frames/s over the camera rate), per-stage milliseconds (median / p95),
peak memory and the ATE of every trajectory. SLAM frames/s (and the real-time factor) count
from the run's start (the sequence's opening, as the peer's) to the fused map: the startup (the
sequence and the tracking process's imports and networks; startup s), tracking with local BA,
loop closing and map insertion beside it (tracking frames/s: from the first frame read to the
last frame through every stage), the final optimisation and map fusion; whole-run frames/s
also count what follows (evaluation against the ground truth, the map's comparison with the
scan, plots, the report); wall s is the command's whole wall-clock time (Python's imports and
the networks' loading included). The BA-only trajectory is computed only with --set
eval.compare_ba=true (it runs a second back end).

    .venv/bin/python tools/bench_pipeline.py                                  # aliked+lightglue, 480x300, loop 400
    .venv/bin/python tools/bench_pipeline.py --features orb+bf aliked+lightglue --scales 0.5 1.0
    .venv/bin/python tools/bench_pipeline.py --bag data/loop800.bag --set odometry.between_keyframes=match
    .venv/bin/python tools/bench_pipeline.py --frames 360 --conditions sharp exposure sway both --seeds 21 22 23
    .venv/bin/python tools/bench_pipeline.py --features aliked+lightglue orb+bf --peers   # and ORB-SLAM3
    .venv/bin/python tools/bench_pipeline.py --features orb+bf --peers --repeat 3         # median of 3 rounds

Sequences are rendered once into --data (`forest-slam synth`) and reused; with --conditions, one
loop per (condition, seed): sharp, exposure (--exposure-jitter 0.2), sway (--sway 0.3) or both, and
a second table gives each condition's mean ATE over the seeds. Each run is its own
process (peak RSS is that process's), writing into --out/<sequence>-<features>-<scale> (the
last round's).
Wall-clock numbers on a shared machine vary by +-20 %: run the benchmark alone, and with
--repeat N it runs every row N times in interleaved rounds (each round every front end, then the
peer) and shows the run with the median SLAM frames/s, with the range over the rounds. --peers adds a row
of ORB-SLAM3 stereo (`forest-slam peer orbslam3`, pyorbslam3: `make peers`) on each sequence,
measured over the same spans: its tracking frames/s over its tracking loop (local mapping and
loop closing in its own threads), its startup the sequence's opening and the vocabulary's
loading, its SLAM frames/s to its shutdown (its threads finished); its online trajectory in the
odometry column and its final one in the SLAM column.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = [("track_ms", "track"), ("frontend_flow_ms", "flow"), ("frontend_extract_ms", "extract"),
          ("frontend_match_ms", "match"), ("frontend_depth_ms", "depth"), ("local_ba_total_ms", "local BA"),
          ("loop_total_ms", "loop"), ("map_insert_ms", "map insert"), ("map_fusion_ms", "map fusion"),
          ("final_stage_ms", "final stage")]


def forest_slam() -> list[str]:
    exe = Path(sys.executable).with_name("forest-slam")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "forestslam.cli"]


def render(data: Path, name: str, args: argparse.Namespace, scale: float, seed: int | None = None,
           condition: str = "sharp") -> Path:
    from forestslam.datasets.synth import condition_kwargs

    bag = data / f"{name}.bag"
    if not (data / f"{name}.meta.json").is_file():
        seed = args.seed if seed is None else seed
        cmd = forest_slam() + ["synth", "--out", str(data), "--name", name, "--frames", str(args.frames),
                               "--trajectory", args.trajectory, "--seed", str(seed), "--scale", str(scale)]
        if args.blur:
            cmd += ["--blur", str(args.blur)]
        kw = condition_kwargs(condition)
        if condition != "sharp":
            cmd += ["--exposure-jitter", str(kw["exposure_jitter"]), "--sway", str(kw["sway"])]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return bag


def planned_sequences(args: argparse.Namespace) -> list[tuple[str, Path, str, int]]:
    """(name, bag, condition, seed) of every sequence the benchmark runs, rendered where needed."""
    if args.bag:
        return [(args.bag.stem, args.bag, "-", args.seed)]
    out = []
    for scale in args.scales:
        for condition in args.conditions or ["sharp"]:
            for seed in args.seeds or [args.seed]:
                name = f"{args.trajectory}{args.frames}-s{seed}-x{scale:g}" + (f"-blur{args.blur}" if args.blur else "")
                if args.conditions:
                    name += f"-{condition}"
                out.append((name, render(args.data, name, args, scale, seed, condition), condition, seed))
    return out


def condition_summary(rows: list[dict]) -> str:
    """Mean ATE of each trajectory over the seeds, per (condition, features)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["condition"], r["features"]), []).append(r)
    lines = ["| condition | features | seeds | ATE odo m | ATE BA m | ATE SLAM m |", "|" + " --- |" * 6]
    for (condition, features), rs in groups.items():
        means = []
        for key in ("ate_odometry_m", "ate_ba_m", "ate_slam_m"):
            vals = [r[key] for r in rs if r.get(key) is not None]
            means.append(f"{sum(vals) / len(vals):.4f}" if vals else "-")
        lines.append(f"| {condition} | {features} | {len(rs)} | " + " | ".join(means) + " |")
    return "\n".join(lines)


def run_one(bag: Path, out: Path, features: str, overrides: list[str]) -> tuple[dict, float]:
    if out.exists():
        shutil.rmtree(out)
    cmd = forest_slam() + ["run", "--config", str(ROOT / "configs" / "synthetic.yaml"), "--bag", str(bag),
                           "--out", str(out), "--features", features]
    for o in overrides:
        cmd += ["--set", o]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    return json.loads((out / "metrics.json").read_text()), wall


def run_peer(bag: Path, out: Path) -> dict:
    """ORB-SLAM3 on `bag` into `out` (its own process): a row like `row`'s."""
    from forestslam.datasets.trajectory import Trajectory
    from forestslam.evaluation.trajectory import evaluate
    from forestslam.peers import orbslam3 as peer

    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    subprocess.run(forest_slam() + ["peer", "orbslam3", "--bag", str(bag), "--out", str(out)], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    info = json.loads((out / peer.INFO_FILE).read_text())
    slam_s = info["startup_s"] + info["wall_s"] + info["shutdown_s"]      # to its final result, as ours
    r = {"features": "orbslam3", "frames": info["frames"], "slam_fps": info["frames"] / slam_s,
         "tracking_fps": info["fps"], "startup_s": info["startup_s"], "fps": info["frames"] / wall,
         "wall_s": wall, "track": (info["track_ms_median"], None)}
    gt = Trajectory.read_tum(out / peer.GT_FILE) if (out / peer.GT_FILE).is_file() else None
    for key, name in (("ate_odometry_m", peer.ONLINE_FILE), ("ate_slam_m", peer.TRAJECTORY_FILE)):
        if gt is not None and (out / name).is_file():
            r[key] = evaluate(Trajectory.read_tum(out / name), gt, segment_m=1.0).ate_rmse_m   # ATE only
    return r


def row(name: str, features: str, m: dict, wall: float, fps_camera: float) -> dict:
    t = m.get("timings", {})
    r = {"sequence": name, "features": features, "frames": m.get("frames"), "keyframes": m.get("keyframes"),
         "slam_fps": t.get("slam_fps"), "rt_factor": (t.get("slam_fps") or 0.0) / fps_camera,
         "tracking_fps": t.get("tracking_fps"), "startup_s": t.get("startup_s"), "fps": t.get("fps"), "wall_s": wall,
         "peak_rss_mb": m.get("peak_rss_mb")}
    for key, label in STAGES:
        s = t.get(key) or {}
        r[label] = (s.get("median"), s.get("p95"))
    for traj in ("odometry", "ba", "slam"):
        r[f"ate_{traj}_m"] = ((m.get("trajectories") or {}).get(traj) or {}).get("ate_rmse_m")
    lp = m.get("loop") or {}
    r["loops"] = lp.get("accepted")
    return r


def fmt(v, nd=1) -> str:
    if v is None:
        return "-"
    if isinstance(v, tuple):
        return "/".join(fmt(x, 0) for x in v)
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def median_rows(runs: list[list[dict]]) -> list[dict]:
    """Per row position, the round with the median SLAM frames/s (the lower middle of an even
    count), with `slam_fps_range` (min-max over the rounds) where there were several."""
    out = []
    for same in zip(*runs):
        ranked = sorted(same, key=lambda r: r.get("slam_fps") or 0.0)
        r = dict(ranked[(len(ranked) - 1) // 2])
        if len(ranked) > 1:
            r["slam_fps_range"] = f"{ranked[0].get('slam_fps') or 0.0:.2f}-{ranked[-1].get('slam_fps') or 0.0:.2f}"
        out.append(r)
    return out


def table(rows: list[dict]) -> str:
    ranges = any("slam_fps_range" in r for r in rows)
    cols = ["sequence", "condition", "seed", "features", "frames", "keyframes", "slam_fps"] + \
        (["slam_fps_range"] if ranges else []) + ["rt_factor", "tracking_fps", "startup_s", "fps"] + \
        [s for _, s in STAGES] + \
        ["wall_s", "peak_rss_mb", "ate_odometry_m", "ate_ba_m", "ate_slam_m", "loops"]
    head = ["sequence", "condition", "seed", "features", "frames", "kf", "SLAM frames/s"] + \
        (["SLAM frames/s range"] if ranges else []) + ["x real time", "tracking frames/s", "startup s",
                                                        "whole run frames/s"] + \
        [f"{s} ms (med/p95)" for _, s in STAGES] + ["wall s", "peak RSS MB", "ATE odo m", "ATE BA m", "ATE SLAM m", "loops"]
    from forestslam.reporting.tables import markdown_table

    two = ("fps", "slam_fps", "rt_factor", "tracking_fps")
    nd = {c: 4 if c.startswith("ate_") else (2 if c in two else (1 if c == "startup_s" else 0)) for c in cols}
    return markdown_table(head, [[fmt(r.get(c), nd[c]) for c in cols] for r in rows])


def run_round(sequences: list[tuple[str, Path, str, int]], args: argparse.Namespace, label: str) -> list[dict]:
    """One run of every front end (then the peer) on every sequence: a row each."""
    rows = []
    for name, bag, condition, seed in sequences:
        meta_file = bag.with_name(bag.stem + ".meta.json")
        fps_camera = json.loads(meta_file.read_text()).get("fps", 10.0) if meta_file.is_file() else 10.0
        for features in args.features:
            out = args.out / f"{name}-{features}"
            m, wall = run_one(bag, out, features, args.set)
            rows.append({**row(name, features, m, wall, fps_camera), "condition": condition, "seed": seed})
            print(f"{name} {features}{label}: {fmt(rows[-1]['slam_fps'], 2)} frames/s to the map "
                  f"({fmt(rows[-1]['tracking_fps'], 2)} while tracking, {rows[-1]['fps']:.2f} for the whole run), "
                  f"ATE SLAM {fmt(rows[-1]['ate_slam_m'], 4)} m",
                  file=sys.stderr)
        if args.peers:
            r = run_peer(bag, args.out / f"{name}-orbslam3")
            rows.append({**r, "sequence": name, "rt_factor": r["slam_fps"] / fps_camera, "condition": condition,
                         "seed": seed})
            print(f"{name} orbslam3{label}: {rows[-1]['slam_fps']:.2f} frames/s to its final result "
                  f"({r['tracking_fps']:.2f} while tracking), ATE final {fmt(r.get('ate_slam_m'), 4)} m",
                  file=sys.stderr)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--features", nargs="+", default=["aliked+lightglue"])
    p.add_argument("--scales", nargs="+", type=float, default=[0.5], help="0.5 = 480x300, 1.0 = 960x600")
    p.add_argument("--bag", type=Path, help="an existing bag instead of rendering (its own scale)")
    p.add_argument("--frames", type=int, default=400)
    p.add_argument("--trajectory", default="loop", choices=["loop", "figure8", "straight"])
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--seeds", nargs="+", type=int, help="several seeds (one sequence each; default: --seed)")
    p.add_argument("--conditions", nargs="+", choices=["sharp", "exposure", "sway", "both"],
                   help="forest conditions as rows: exposure jitter 0.2, 30 %% swaying foliage, both")
    p.add_argument("--blur", type=int, default=0)
    p.add_argument("--data", type=Path, default=Path("out/bench/data"))
    p.add_argument("--out", type=Path, default=Path("out/bench/runs"))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", type=Path, help="also write the rows as JSON")
    p.add_argument("--peers", action="store_true", help="also ORB-SLAM3 stereo on each sequence (make peers)")
    p.add_argument("--repeat", type=int, default=1, metavar="N", help="N interleaved rounds; the median run per row")
    args = p.parse_args()

    args.data.mkdir(parents=True, exist_ok=True)
    if args.peers:
        from forestslam.peers.orbslam3 import available

        if why := available():
            p.error(why)
    if args.repeat < 1:
        p.error("--repeat needs at least 1 round")
    sequences = planned_sequences(args)
    runs = []
    for round_no in range(args.repeat):
        runs.append(run_round(sequences, args, f" (round {round_no + 1} of {args.repeat})" if args.repeat > 1 else ""))
    rows = median_rows(runs)
    print(table(rows))
    if args.conditions:
        print()
        print(condition_summary(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
