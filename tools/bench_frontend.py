#!/usr/bin/env python
"""Per-stage milliseconds per frame of the stereo front end, for each feature front end, image
size and device: extract (left image; and the batched left+right pair), match (current vs
previous left), depth (SGBM disparity + depth at the keypoints) and PnP (RANSAC + LM).

    .venv/bin/python tools/bench_frontend.py                       # all front ends, 480x300 and 960x600, cpu (+cuda)
    .venv/bin/python tools/bench_frontend.py --features orb+bf aliked+lightglue --sizes 480x300 --frames 5
    .venv/bin/python tools/bench_frontend.py --json > bench.json

The frames are a synthetic stereo sequence made here (a multi-scale random texture seen as a
tilted plane by a stereo camera moving forward and sideways), or the first frames of --bag.
`superpoint+superglue` runs on the official weights when they are found, else (with
--random-superglue, the default) on random weights with the official layout (same run time).
The 20 Hz target at 960x600 means total <= 50 ms per frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from frontend.config import FeaturesConfig, OdometryConfig, StereoConfig  # noqa: E402
from frontend.types import StereoCamera  # noqa: E402

log = logging.getLogger("bench_frontend")


def texture(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Multi-scale smooth noise in [0, 255] (grey float32)."""
    acc = np.zeros((h, w), np.float32)
    for cell, weight in ((64, 1.0), (16, 0.8), (5, 0.6), (2, 0.35)):
        small = rng.random((h // cell + 3, w // cell + 3)).astype(np.float32)
        big = cv2.resize(small, ((w // cell + 3) * cell, (h // cell + 3) * cell), interpolation=cv2.INTER_CUBIC)
        acc += weight * big[cell:cell + h, cell:cell + w]
    acc = (acc - acc.min()) / (acc.max() - acc.min() + 1e-9)
    return (acc * 255).astype(np.float32)


def synthetic_frames(n: int, w: int, h: int, seed: int = 0) -> tuple[list[tuple[np.ndarray, np.ndarray]], StereoCamera]:
    """n rectified stereo pairs (RGB uint8) of a textured plane z = 6 + 0.3 x seen while moving."""
    rng = np.random.default_rng(seed)
    tex = np.dstack([texture(rng, 2048, 2048) for _ in range(3)])
    f = 0.9 * w
    cam = StereoCamera(f, f, (w - 1) / 2, (h - 1) / 2, 0.25, w, h)
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    xr, yr = (u - cam.cx) / f, (v - cam.cy) / f
    frames = []
    for i in range(n):
        views = []
        for dx in (0.0, cam.baseline):
            cx_w, cz_w = 0.05 * i + dx, 0.15 * i                  # camera centre (world), looking along +z
            # ray (xr, yr, 1) from the centre hits z_w = 6 + 0.3 x_w: z = (6 + 0.3 cx - cz) / (1 - 0.3 xr)
            z = (6.0 + 0.3 * cx_w - cz_w) / (1.0 - 0.3 * xr)
            X, Y = cx_w + xr * z, yr * z
            mx = np.mod(X * 200.0 + 1024, 2048).astype(np.float32)
            my = np.mod(Y * 200.0 + 1024, 2048).astype(np.float32)
            views.append(np.clip(cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP), 0, 255).astype(np.uint8))
        frames.append((views[0], views[1]))
    return frames, cam


def bag_frames(path: str, n: int, w: int, h: int):
    from forestslam.datasets.sequence import open_sequence

    seq = open_sequence(path)
    if seq.calibration is None:
        raise SystemExit(f"{path}: no calibration beside the sequence")
    frames = []
    for fr in seq:
        fr = seq.calibration.rectify(fr)
        frames.append((cv2.resize(fr.left, (w, h), interpolation=cv2.INTER_AREA),
                       cv2.resize(fr.right, (w, h), interpolation=cv2.INTER_AREA)))
        if len(frames) >= n:
            break
    s = w / seq.calibration.image_size[0]
    cam0 = seq.calibration.rectified_camera
    cam = StereoCamera(cam0.fx * s, cam0.fy * (h / seq.calibration.image_size[1]), (cam0.cx + 0.5) * s - 0.5,
                       (cam0.cy + 0.5) * (h / seq.calibration.image_size[1]) - 0.5, cam0.baseline, w, h)
    return frames, cam


def random_superglue_dir() -> str:
    import torch

    from frontend.features.superglue import SuperGlue
    from frontend.features.superpoint import SuperPoint

    d = tempfile.mkdtemp(prefix="bench_sg_weights_")
    g = torch.Generator().manual_seed(0)
    for name, model in (("superpoint_v1.pth", SuperPoint()), ("superglue_outdoor.pth", SuperGlue())):
        sd = {}
        for k, v in model.state_dict().items():
            if not v.is_floating_point():
                sd[k] = v
            elif k.endswith("running_var"):
                sd[k] = 1.0 + torch.rand(v.shape, generator=g)
            else:
                sd[k] = 0.05 * torch.randn(v.shape, generator=g)
        torch.save(sd, os.path.join(d, name))
    return d


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


def bench_one(name: str, device: str, frames, cam: StereoCamera, warmup: int, max_keypoints: int,
              weights_dir: str | None) -> dict:
    from frontend.features import create_frontend
    from frontend.pnp import solve_pnp
    from frontend.stereo import StereoMatcher

    fe = create_frontend(FeaturesConfig(name=name, device=device, max_keypoints=max_keypoints, weights_dir=weights_dir))
    stereo = StereoMatcher(StereoConfig(), cam)
    odo = OdometryConfig()
    times: dict[str, list[float]] = {k: [] for k in ("extract", "extract_pair", "match", "depth", "pnp")}
    counts: dict[str, list[float]] = {"keypoints": [], "matches": [], "stereo_points": [], "pnp_inliers": []}
    prev = None
    for i, (left, right) in enumerate(frames):
        rec = i >= warmup

        def timed(key, fn):
            _sync(device)
            t0 = time.perf_counter()
            out = fn()
            _sync(device)
            if rec:
                times[key].append(1e3 * (time.perf_counter() - t0))
            return out

        f_left = timed("extract", lambda: fe.extract(left))
        timed("extract_pair", lambda: fe.extract_pair(left, right))
        pts = timed("depth", lambda: stereo.points_from_disparity(f_left, stereo.compute_disparity(left, right)))
        if prev is not None:
            f_prev, pts_prev = prev
            m = timed("match", lambda: fe.match(f_prev, f_left))
            ok = pts_prev.valid[m.idx0]
            P, uv = pts_prev.points_c[m.idx0[ok]], f_left.keypoints_uv[m.idx1[ok]]
            res = timed("pnp", lambda: solve_pnp(P, uv, cam.K, odo))
            if rec:
                counts["matches"].append(len(m))
                counts["pnp_inliers"].append(res.n_inliers)
        if rec:
            counts["keypoints"].append(len(f_left))
            counts["stereo_points"].append(int(pts.valid.sum()))
        prev = (f_left, pts)
    ms = {k: float(np.mean(v)) if v else float("nan") for k, v in times.items()}
    total = ms["extract"] + ms["match"] + ms["depth"] + ms["pnp"]
    return {"features": name, "device": fe.device, "size": f"{cam.width}x{cam.height}",
            "frames_timed": len(times["extract"]), "ms": ms, "total_ms": total,
            "fps": 1000.0 / total if total > 0 else float("nan"),
            "counts": {k: float(np.mean(v)) if v else 0.0 for k, v in counts.items()}}


def main(argv: list[str] | None = None) -> int:
    import torch

    from frontend.features import available
    from frontend.weights import WeightsMissingError, find_weights

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--features", nargs="+", default=None, help=f"front ends (default: {', '.join(available())})")
    p.add_argument("--sizes", nargs="+", default=["480x300", "960x600"], help="WxH image sizes")
    p.add_argument("--devices", nargs="+", default=None, help="cpu and/or cuda (default: cpu, and cuda when present)")
    p.add_argument("--frames", type=int, default=8, help="frames per run (the first --warmup are not timed)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--max-keypoints", type=int, default=1024)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--bag", default=None, help="use the first frames of this sequence instead of synthetic ones")
    p.add_argument("--weights-dir", default=None, help="SuperPoint/SuperGlue weights folder")
    p.add_argument("--no-random-superglue", action="store_true",
                   help="skip superpoint+superglue when the official weights are missing (default: random weights)")
    p.add_argument("--json", action="store_true", help="print JSON (one object with all runs)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    names = args.features or [n for n in available() if "+" in n and not n.startswith("dummy")]
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    weights_dir, sg_note = args.weights_dir, "official"
    if "superpoint+superglue" in names:
        try:
            find_weights("superpoint_v1.pth", weights_dir)
            find_weights("superglue_outdoor.pth", weights_dir)
        except WeightsMissingError:
            if args.no_random_superglue:
                names.remove("superpoint+superglue")
                sg_note = "skipped (weights missing)"
            else:
                weights_dir, sg_note = random_superglue_dir(), "random weights, official layout"
    env = {"python": platform.python_version(), "torch": torch.__version__, "opencv": cv2.__version__,
           "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
           "torch_threads": torch.get_num_threads(),
           "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
           "superpoint+superglue weights": sg_note, "frames": args.frames, "warmup": args.warmup,
           "max_keypoints": args.max_keypoints, "source": args.bag or "synthetic plane"}
    runs = []
    for size in args.sizes:
        w, h = (int(x) for x in size.lower().split("x"))
        frames, cam = (bag_frames(args.bag, args.frames, w, h) if args.bag else synthetic_frames(args.frames, w, h))
        for dev in devices:
            for name in names:
                r = bench_one(name, dev, frames, cam, args.warmup, args.max_keypoints, weights_dir)
                runs.append(r)
                if not args.json:
                    ms = r["ms"]
                    print(f"{name:22s} {r['device']:5s} {r['size']:8s} extract {ms['extract']:8.1f}  pair {ms['extract_pair']:8.1f}  "
                          f"match {ms['match']:7.1f}  depth {ms['depth']:6.1f}  pnp {ms['pnp']:5.1f}  total {r['total_ms']:8.1f} ms"
                          f"  ({r['fps']:5.1f} fps)  kp {r['counts']['keypoints']:.0f} matches {r['counts']['matches']:.0f}"
                          f" inliers {r['counts']['pnp_inliers']:.0f}", flush=True)
    if args.json:
        print(json.dumps({"environment": env, "runs": runs}, indent=2))
    else:
        print("environment: " + ", ".join(f"{k}={v}" for k, v in env.items()))
        print("ms per frame; total = extract (left) + match + depth + pnp; 20 Hz needs total <= 50 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
