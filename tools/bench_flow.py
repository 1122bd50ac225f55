#!/usr/bin/env python
"""Milliseconds of the tracker's frame-to-frame flow (`frontend.tracker.flow_track`, OpenCV's
pyramidal Lucas-Kanade) for each window width, on consecutive frames of a bag: the tracks of
ORB corners of every 6th frame followed over the next five, as the tracker follows a
keyframe's keypoints, with and without the backward check. It also prints how far each
window's tracks land from the first window's, and the share of tracks each keeps.

    .venv/bin/python tools/bench_flow.py --bag out/bench/data/loop400-s7-x0.5.bag
    .venv/bin/python tools/bench_flow.py --bag B --windows 21 24 25 --threads 1 --repeat 7

OpenCV's Lucas-Kanade vectorises each window row 8 pixels at a time and does the rest of the
row pixel by pixel, so a window whose width is a multiple of 8 (or one more) costs less than a
narrower one that leaves 5 or 7 pixels of every row to scalar code.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bag", type=Path, required=True)
    p.add_argument("--config", type=Path, default=ROOT / "configs" / "synthetic.yaml")
    p.add_argument("--windows", type=int, nargs="+", default=[21, 16, 17, 19, 23, 24, 25])
    p.add_argument("--frames", type=int, default=61, help="consecutive frames, from --skip")
    p.add_argument("--skip", type=int, default=40, help="frames skipped at the start (the camera at rest)")
    p.add_argument("--keypoints", type=int, default=500,
                   help="ORB corners tracked (orb+bf's tracker follows about 460 keyframe keypoints on loop400)")
    p.add_argument("--repeat", type=int, default=5, help="interleaved rounds over the windows (median shown)")
    p.add_argument("--threads", type=int, default=None, help="OpenCV threads (default: OpenCV's choice)")
    args = p.parse_args()

    from forestslam.config import load_config
    from forestslam.datasets.sequence import open_sequence
    from forestslam.pipeline import find_calibration
    from frontend.anchored import photometric_normalised
    from frontend.stereo import grey_image
    from frontend.tracker import flow_track

    from forestslam.errors import user_error_types

    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    frames = []
    try:
        cfg = load_config(args.config)
        seq = open_sequence(args.bag, cfg.dataset, calibration=find_calibration(cfg, args.bag, None))
        for i, f in enumerate(seq):
            if i >= args.skip:
                frames.append(photometric_normalised(grey_image(seq.calibration.rectify(f).left)))
            if len(frames) == args.frames:
                break
    except user_error_types() as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if len(frames) < 2:
        print(f"{args.bag}: fewer than 2 frames after --skip {args.skip}", file=sys.stderr)
        return 2
    orb = cv2.ORB_create(args.keypoints)
    starts = {a: np.array([k.pt for k in orb.detect(frames[a])], np.float64) for a in range(0, len(frames) - 1, 6)}
    c = cfg.odometry

    def run(w: int, fb: float | None) -> tuple[float, list[tuple[np.ndarray, np.ndarray]]]:
        spent, out, uv = 0.0, [], None
        for a in range(len(frames) - 1):
            uv = starts[a] if a in starts else uv
            t = time.perf_counter()
            q, ok = flow_track(frames[a], frames[a + 1], uv, w, c.flow_levels, fb, normalised=True)
            spent += time.perf_counter() - t
            out.append((q, ok))
            uv = q
        return spent / (len(frames) - 1) * 1e3, out

    h, wd = frames[0].shape
    print(f"{args.bag.name}: {wd}x{h}, {len(frames) - 1} flow steps, {c.flow_levels} pyramid levels above the "
          f"image, OpenCV {cv2.__version__} on {cv2.getNumThreads()} threads")
    print("| window px | backward check | ms per frame (median) | range | tracks kept | moved from "
          f"{args.windows[0]} px: median / p95 px |")
    print("| --- | --- | --- | --- | --- | --- |")
    for fb in (None, c.flow_fb_max_px):
        ms: dict[int, list[float]] = {w: [] for w in args.windows}
        tracks = {}
        for _ in range(args.repeat):
            for w in args.windows:
                t, tracks[w] = run(w, fb)
                ms[w].append(t)
        ref = tracks[args.windows[0]]
        for w in args.windows:
            kept = np.mean([ok.mean() for _, ok in tracks[w]])
            # positions after the first step from each set of corners (the same starting points)
            d = np.concatenate([np.linalg.norm(tracks[w][a][0] - ref[a][0], axis=1)[tracks[w][a][1] & ref[a][1]]
                                for a in starts if a < len(ref)])
            print(f"| {w} | {'yes' if fb else 'no'} | {np.median(ms[w]):.2f} | {min(ms[w]):.2f}-{max(ms[w]):.2f} | "
                  f"{kept:.3f} | {np.median(d):.3f} / {np.percentile(d, 95):.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
