"""Loop-closure diagnostics against ground truth: true revisits vs accepted loops, per revisit event.

Two modes:

1. A finished run (`forest-slam run` output folder) and its ground truth:

    .venv/bin/python tools/loop_diagnostics.py run OUT_DIR --gt SEQ.gt_cam.tum [--calib SEQ.calib.yaml]

   Reads `OUT_DIR/metrics.json` (loop.accepted_loops) and, when the pipeline wrote it,
   `OUT_DIR/loop_diagnostics.json` (LoopCloser.diagnostics(): keyframe stamps, the candidate log,
   accepted loops with T_i_j). Without it, keyframe stamps come from `--keyframes FILE` (a TUM file
   or "id stamp" lines). With `--calib`, ground truth is moved to the rectified left camera (the
   frame of T_i_j) so the constraint error is exact; without, it is approximate.

2. A self-contained synthetic benchmark (renders keyframes with ground-truth poses, runs the
   place database and the full LoopCloser, no tracker or back end):

    .venv/bin/python tools/loop_diagnostics.py synthetic --trajectory loop --frames 900 --step 5 \\
        --features orb+bf --scale 0.333 [--place vlad:32,bow:512]

   prints place-recognition recall@1/@5 for each place descriptor and the closer's outcome
   (accepted true/false/wrong, revisit events found, detect/verify ms median and p95).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def _print_report(rep: dict) -> None:
    keys = ("accepted", "accepted_true", "accepted_false", "accepted_wrong_transform", "true_revisit_keyframes",
            "true_revisit_keyframes_found", "revisit_events", "revisit_events_found",
            "constraint_err_m_median", "constraint_err_deg_median")
    for k in keys:
        print(f"  {k:32s} {rep[k]}")
    for e in rep["events"]:
        extra = ""
        if "true_candidates_proposed" in e:
            extra = (f" true candidates proposed {e['true_candidates_proposed']},"
                     f" outcomes {e['true_candidate_outcomes']}")
        t0, t1 = e["stamps"]
        print(f"  event kf {e['first_kf']}..{e['last_kf']} ({e['n_kf']} kf, t {t0:.1f}..{t1:.1f}):"
              f" found {e['found']} ({e['n_kf_found']} kf){extra}")
    for r in rep["loops"]:
        if r.get("true") is False or r.get("wrong"):
            print(f"  NOT A TRUE REVISIT / WRONG: {r}")


def _read_keyframes(path: Path) -> dict[int, float]:
    out: dict[int, float] = {}
    for n, line in enumerate(path.read_text().splitlines()):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) == 8:            # TUM: ids are the row order
            out[len(out)] = float(parts[0])
        else:
            out[int(parts[0])] = float(parts[1])
    return out


def cmd_run(args: argparse.Namespace) -> int:
    from forestslam.datasets.trajectory import Trajectory
    from loop.evaluation import Thresholds, evaluate_loops

    run = Path(args.out_dir)
    metrics = json.loads((run / "metrics.json").read_text())
    loop = metrics.get("loop") or {}
    diag_path = run / "loop_diagnostics.json"
    diag = json.loads(diag_path.read_text()) if diag_path.is_file() else None
    if diag is not None:
        stamps = {int(k): float(s) for k, s in diag["keyframe_stamps"]}
        accepted = diag["accepted"]
        candidates = diag.get("candidates")
    elif args.keyframes:
        stamps = _read_keyframes(Path(args.keyframes))
        accepted = loop.get("accepted_loops", [])
        candidates = None
    else:
        print("need loop_diagnostics.json in the run folder or --keyframes FILE", file=sys.stderr)
        return 2
    gt = Trajectory.read_tum(args.gt)
    if args.calib:
        from forestslam.datasets.calibration import StereoCalibration
        from forestslam.config import load_config

        calib = StereoCalibration.from_config(load_config(calibration=args.calib).calibration)
        gt = gt.transformed(T_right=calib.T_left_rectleft)
    ids = sorted(stamps)
    gt_kf, covered = gt.interpolate(np.array([stamps[i] for i in ids]))
    gt_by_id = {i: T for i, T, c in zip(ids, gt_kf.poses, covered) if c}
    cfg = metrics.get("config", {}).get("loop", {}) if isinstance(metrics.get("config"), dict) else {}
    th = Thresholds(max_dist_m=args.max_dist, max_angle_deg=args.max_angle,
                    exclude_kf=int(cfg.get("exclude_recent_kf", args.exclude_kf)),
                    exclude_s=float(cfg.get("exclude_recent_s", args.exclude_s)))
    rep = evaluate_loops(stamps, gt_by_id, accepted, th, candidates)
    print(f"{run}: {len(ids)} keyframes, {len(accepted)} accepted loops"
          + ("" if args.calib else " (constraint errors approximate: no --calib)"))
    for k in ("queries", "candidates", "verified", "accepted", "rejected_by_reason", "detect_ms", "verify_ms"):
        if k in loop:
            print(f"  closer {k}: {loop[k]}")
    _print_report(rep)
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=1))
    return 0


def cmd_synthetic(args: argparse.Namespace) -> int:
    import torch

    from forestslam.datasets.synth import ForestWorld
    from frontend.config import FeaturesConfig, StereoConfig
    from frontend.features import create_frontend
    from frontend.stereo import StereoMatcher
    from frontend.types import Keyframe, StereoFrame
    from loop.closer import LoopCloser
    from loop.config import LoopConfig
    from loop.database import KeyframeDatabase
    from loop.evaluation import Thresholds, evaluate_loops, true_revisits

    torch.set_num_threads(args.threads)
    world = ForestWorld(args.frames, args.trajectory, args.seed, args.scale)
    calib = world.calibration
    cam = calib.rectified_camera
    fe = create_frontend(FeaturesConfig(name=args.features, max_keypoints=args.max_keypoints))
    sm = StereoMatcher(StereoConfig(), cam)
    T_l_rl = calib.T_left_rectleft
    kfs = []
    t0 = time.perf_counter()
    for kid, i in enumerate(range(0, args.frames, args.step)):
        left, right = world.render(i)
        fr = calib.rectify(StereoFrame(i, float(world.stamps[i]), left, right))
        f = fe.extract(fr.left)
        st = sm.points_from_disparity(f, sm.compute_disparity(fr.left, fr.right))
        kfs.append(Keyframe(kid, i, float(world.stamps[i]), world.T_w_cam(i) @ T_l_rl, f, st))
    print(f"{len(kfs)} keyframes of a {args.trajectory} forest ({cam.width}x{cam.height}, {args.features}) "
          f"rendered in {time.perf_counter() - t0:.0f} s")
    base = LoopConfig()
    gt = {k.id: k.T_w_c for k in kfs}
    stamps = {k.id: k.stamp for k in kfs}
    th = Thresholds(exclude_kf=base.exclude_recent_kf, exclude_s=base.exclude_recent_s)
    rev = true_revisits([k.id for k in kfs], np.array([k.stamp for k in kfs]), gt, th)
    print(f"true revisit keyframes: {len(rev)}")
    for spec in args.place.split(","):
        method, _, k = spec.partition(":")
        upd = {"place_method": method}
        if k:
            upd["vlad_clusters" if method == "vlad" else "bow_words"] = int(k)
        cfg = base.model_copy(update=upd)
        db = KeyframeDatabase(cfg, fe.descriptor_kind)
        r1 = r5 = 0
        margins = []
        for kf in kfs:
            db.add(kf)
            if kf.id not in rev:
                continue
            ids = db.eligible(kf.id)
            s = db.scores(kf.id, ids)
            true = np.isin(ids, rev[kf.id])
            rank = int(np.flatnonzero(true[np.argsort(-s)])[0])
            r1 += rank < 1
            r5 += rank < 5
            margins.append(float(s[true].max() - (s[~true].max() if (~true).any() else 0.0)))
        n = max(1, len(rev))
        builds = [round(b["ms"]) for b in db.vocab_builds]
        print(f"place {spec:10s}: recall@1 {r1 / n:.2f} recall@5 {r5 / n:.2f}  margin median "
              f"{np.median(margins) if margins else float('nan'):+.3f}  vocabulary builds ms {builds}")
    method, _, k = args.place.split(",")[0].partition(":")
    upd = {"place_method": method}
    if k:
        upd["vlad_clusters" if method == "vlad" else "bow_words"] = int(k)
    lc = LoopCloser(base.model_copy(update=upd), fe, cam)
    accepted = []
    for kf in kfs:
        accepted += [{"i": c.i, "j": c.j, "T_i_j": c.T_i_j} for c in lc.process(kf)]
    m = lc.metrics()
    print(f"closer ({args.place.split(',')[0]}): queries {m['queries']} candidates {m['candidates']} verified "
          f"{m['verified']} accepted {m['accepted']} rejected {m['rejected_by_reason']}")
    print(f"  detect ms median {m['detect_ms']['median']:.1f} p95 {m['detect_ms']['p95']:.1f} | verify ms median "
          f"{m['verify_ms']['median']:.1f} p95 {m['verify_ms']['p95']:.1f}")
    _print_report(evaluate_loops(stamps, gt, accepted, th, lc.candidate_log()))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("run", help="analyse a finished run against ground truth")
    r.add_argument("out_dir")
    r.add_argument("--gt", required=True, help="ground-truth TUM of the left camera (e.g. <name>.gt_cam.tum)")
    r.add_argument("--calib", help="calibration YAML (moves the ground truth to the rectified left camera)")
    r.add_argument("--keyframes", help="keyframe stamps (TUM or 'id stamp' lines) when no loop_diagnostics.json")
    r.add_argument("--max-dist", type=float, default=3.0)
    r.add_argument("--max-angle", type=float, default=30.0)
    r.add_argument("--exclude-kf", type=int, default=30)
    r.add_argument("--exclude-s", type=float, default=20.0)
    r.add_argument("--json", help="write the full report here")
    r.set_defaults(func=cmd_run)
    s = sub.add_parser("synthetic", help="render a synthetic forest and benchmark place recognition + closer")
    s.add_argument("--trajectory", default="loop", choices=["loop", "figure8", "straight"])
    s.add_argument("--frames", type=int, default=900)
    s.add_argument("--step", type=int, default=5, help="a keyframe every this many frames")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--scale", type=float, default=1 / 3)
    s.add_argument("--features", default="orb+bf")
    s.add_argument("--max-keypoints", type=int, default=1000)
    s.add_argument("--place", default="vlad:32,bow:512", help="comma list of method[:size]; the first runs the closer")
    s.add_argument("--threads", type=int, default=1)
    s.set_defaults(func=cmd_synthetic)
    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
