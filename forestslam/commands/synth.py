"""`forest-slam synth`: render a synthetic forest sequence (bag, ground truth, calibration, scan)."""

from __future__ import annotations

import argparse
import os


def _synthesize_atomic(args: argparse.Namespace) -> dict:
    """`synthesize` into a temporary folder beside --out; the sequence's files (NAME.bag, NAME.gt.tum,
    ...) are moved into --out only when all are written. Existing ones are refused unless --overwrite."""
    import shutil
    from pathlib import Path

    from forestslam.errors import UserError
    from forestslam.runfolder import output_folder
    from forestslam.datasets.synth import synthesize
    from forestslam.datasets.synth.writer import sequence_files

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder (choose a folder name)")
    old = [p for p in sequence_files(out, args.name).values() if p.exists()] if out.is_dir() else []
    if old and not args.overwrite:
        raise UserError(f"--out {out}: sequence {args.name!r} is already there ({', '.join(p.name for p in old)}); "
                        f"give --overwrite to replace it, or choose another --name")
    staging = out.parent / f".{out.name}.{args.name}"
    with output_folder(staging, overwrite=True, command="synth") as tmp:
        res = synthesize(tmp, args.name, args.frames, args.trajectory, args.seed, args.scale,
                         blur=args.blur, exposure_jitter=args.exposure_jitter, sway=args.sway,
                         progress=not args.no_progress, workers=args.workers, lidar=args.lidar)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"--out {out}: cannot create the folder: {e.strerror or e}") from None
        for p in old:
            p.unlink()
        for f in sorted(tmp.iterdir()):
            if not f.name.startswith("."):
                os.replace(f, out / f.name)
    shutil.rmtree(staging, ignore_errors=True)
    return {k: (out / Path(v).name if isinstance(v, (str, Path)) and Path(v).parent == tmp else v)
            for k, v in res.items()}


def cmd_synth(args: argparse.Namespace) -> int:
    res = _synthesize_atomic(args)
    meta = res["meta"]
    w, h = meta["image_size"]
    t = res["timing_s"]["frames"] / max(meta["frames"], 1)
    print(f"{meta['frames']} frames {w}x{h} ({meta['trajectory']}, seed {meta['seed']}), "
          f"path {meta['path_length_m']:.1f} m, {t:.3f} s/frame")
    for r in meta["revisits"]:
        print(f"revisit ({r['kind']}, heading diff {r['heading_diff_deg']:.0f} deg): frames "
              f"{r['a'][0]}-{r['a'][1]} and {r['b'][0]}-{r['b'][1]}")
    for key in ("bag", "gt", "gt_cam", "calib", "gt_map", "gt_mesh", "meta_file"):
        print(f"  {res[key]}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="render a synthetic forest sequence as a BotanicGarden-layout bag",
                       description="Ray-cast a synthetic forest (uneven ground, trunks, bushes, logs) seen by the "
                                   "BotanicGarden RGB stereo rig on a ground robot at ~1 m/s, and write "
                                   "DIR/N.bag, N.gt.tum, N.gt_cam.tum, N.calib.yaml, N.gt_map.ply (scan), "
                                   "N.gt_mesh.ply (its surfaces), N.meta.json. "
                                   "The same arguments give the same bytes.")
    p.add_argument("--out", "-o", required=True, help="output folder")
    p.add_argument("--name", "-n", default="forest", help="file name stem (default forest)")
    p.add_argument("--frames", "-f", type=int, default=400, help="stereo pairs at 10 Hz (default 400)")
    p.add_argument("--trajectory", "-t", default="loop", choices=["loop", "figure8", "straight"],
                   help="loop: closed circuit that re-traverses its start; figure8: crosses itself; straight")
    p.add_argument("--seed", "-s", type=int, default=0, help="world and noise seed (default 0)")
    p.add_argument("--scale", type=float, default=0.5, choices=[1.0, 0.5, 0.25],
                   help="image scale of the 960x600 calibration (default 0.5 = 480x300)")
    p.add_argument("--blur", type=int, default=0, metavar="K",
                   help="horizontal motion blur kernel size applied to both images (default 0 = none)")
    p.add_argument("--exposure-jitter", type=float, default=0.0, metavar="G",
                   help="per-frame exposure gain exp(G n + G/4 n_cam): n shared by both cameras, n_cam per "
                        "camera, standard normal (default 0 = none)")
    p.add_argument("--sway", type=float, default=0.0, metavar="F",
                   help="share F of the foliage (bushes, crown clumps) that sways 4-15 cm at 0.3-1.2 Hz; the "
                        "ground-truth scan leaves it out (default 0 = still)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="processes rendering frames (default: one per CPU core); the bytes do not depend on it")
    p.add_argument("--lidar", action="store_true",
                   help="also a VLP16-like LiDAR on /velodyne_points (16 rings, 10 Hz, 0.2 deg, 2.5 cm range "
                        "noise, per-point times) and its T_cam_lidar in N.calib.yaml")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--overwrite", action="store_true", help="replace the files of an earlier sequence NAME in --out")
    p.set_defaults(func=cmd_synth)
