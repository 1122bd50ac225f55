"""Dense disparity error of the map's stereo by depth band: SGBM as the front end computes it, and
refined for the map (mapping.refine_window_px, frontend.stereo.refine_disparity) at each
--windows, against the disparity ray-cast from the sequence's ground-truth mesh at ground-truth
poses. Over the pixels the map would use (mapping.cloud.confident_mask up to mapping.max_depth_m)
of every --every-th frame: their share of the band's surface pixels, the signed median error, a
robust standard deviation (1.4826 MAD), the median |error| and the shares above 0.5 and 1 px.

    .venv/bin/python tools/map_disparity_error.py --bag data/loop150-s7-x1.bag --every 8 --windows 5 7 9

The sequence needs NAME.gt_mesh.ply beside the bag (forest-slam synth, tools/synth_mesh.py).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

BANDS_M = (0.0, 4.0, 8.0, 11.0, 15.0, 20.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bag", type=Path, required=True)
    ap.add_argument("--every", type=int, default=8, help="every this many frames")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--windows", type=int, nargs="*", default=[7], help="refinement windows (odd, pixels)")
    a = ap.parse_args()

    import cv2
    from tqdm import tqdm

    from forestslam.config import load_config
    from forestslam.datasets.sequence import open_sequence
    from forestslam.paths import config_path
    from frontend.stereo import StereoMatcher
    from mapping.cloud import confident_mask
    from mapping.evaluate import MeshSurface
    from mapping.fusion import read_mesh
    from map_reach import _mesh_disparity

    cfg = load_config(config_path("synthetic.yaml"))
    if a.max_frames:
        cfg.dataset.max_frames = a.max_frames
    seq = open_sequence(a.bag, cfg.dataset)
    calib, gt = seq.calibration, seq.ground_truth
    camera = calib.rectified_camera
    mesh = MeshSurface(read_mesh(a.bag.with_suffix(".gt_mesh.ply")))
    poses = dict(zip(np.round(gt.stamps, 6), gt.poses @ calib.T_left_rectleft))
    stereo = StereoMatcher(cfg.stereo, camera)
    variants = ["SGBM"] + [f"refined, window {w}" for w in a.windows]
    n_band = np.zeros(len(BANDS_M) - 1, np.int64)
    errors: dict[tuple[str, int], list[np.ndarray]] = {(v, b): [] for v in variants for b in range(len(n_band))}
    seconds = dict.fromkeys(variants, 0.0)
    for k, frame in enumerate(tqdm(seq, total=len(seq), desc=a.bag.stem, unit="frame")):
        if k % a.every:
            continue
        f = calib.rectify(frame)
        truth = _mesh_disparity(mesh, poses[round(f.stamp, 6)], camera)
        with np.errstate(divide="ignore"):
            z = camera.fx * camera.baseline / truth
        gl, gr = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (f.left, f.right))
        t0 = time.perf_counter()
        sgbm = stereo.compute_disparity(gl, gr)
        seconds["SGBM"] += time.perf_counter() - t0
        for name, w in zip(variants, [None] + list(a.windows)):
            t0 = time.perf_counter()
            d = sgbm if w is None else stereo.refine(gl, gr, sgbm, w)
            if w is not None:
                seconds[name] += time.perf_counter() - t0
            used = confident_mask(d, camera, cfg.mapping, left=f.left, max_depth=cfg.mapping.max_depth_m)
            for b in range(len(n_band)):
                band = np.isfinite(z) & (z >= BANDS_M[b]) & (z < BANDS_M[b + 1])
                if w is None:
                    n_band[b] += band.sum()
                errors[(name, b)].append((d - truth)[band & used])
    n_frames = len(range(0, len(seq), a.every))
    print(f"| {a.bag.stem}: disparity | depth | share used | signed median px | robust std px | "
          f"median abs px | > 0.5 px | > 1 px |")
    print("| --- " * 8 + "|")
    for name in variants:
        for b in range(len(n_band)):
            e = np.concatenate(errors[(name, b)])
            if not len(e) or not n_band[b]:
                continue
            med = float(np.median(e))
            print(f"| {name} | {BANDS_M[b]:g}-{BANDS_M[b + 1]:g} m | {len(e) / n_band[b]:.2f} | {med:+.3f} | "
                  f"{1.4826 * np.median(np.abs(e - med)):.3f} | {np.median(np.abs(e)):.3f} | "
                  f"{np.mean(np.abs(e) > 0.5):.3f} | {np.mean(np.abs(e) > 1.0):.3f} |")
    print("\n" + ", ".join(f"{name} {1e3 * s / max(n_frames, 1):.0f} ms a frame" for name, s in seconds.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
