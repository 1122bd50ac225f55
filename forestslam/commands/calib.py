"""`forest-slam calib show FILE`: what a calibration file (ours or a Kalibr camchain) gives the pipeline,
to sanity-check it before a run: image size, baseline, rectified camera, rectification rotations."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "calib", help="show what a calibration file (ours or a Kalibr camchain) is read as",
        description="Read a stereo calibration the way `run --calib` does (our calibration YAML, or a Kalibr "
                    "camchain.yaml / camchain-imucam.yaml: cam0 = left, cam1 = right) and print it.")
    sub = p.add_subparsers(dest="calib_command", metavar="ACTION")
    s = sub.add_parser("show", help="image size, baseline, rectified focal length, rectification angles")
    s.add_argument("file", type=Path, help="calibration YAML or Kalibr camchain")
    s.add_argument("--body-from-cam", type=Path, metavar="FILE",
                   help="T_body_cam to use instead of the file's (see `run --body-from-cam`)")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=run_show)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _vec(v, nd: int = 4) -> str:
    return "[" + ", ".join(f"{x:.{nd}f}" for x in v) + "]"


def run_show(args: argparse.Namespace) -> int:
    from forestslam.datasets.kalibr import describe, file_layout, read_calibration, read_T_body_cam

    layout = "Kalibr camchain" if file_layout(args.file) == "kalibr" else "forest-slam calibration"
    cal = read_calibration(args.file)
    if args.body_from_cam is not None:
        T, body = read_T_body_cam(args.body_from_cam)
        cal = cal.model_copy(update={"T_body_cam": T.tolist(), "body_name": body})
    d = describe(cal)
    if args.json:
        print(json.dumps({"file": str(args.file), "layout": layout, **d}, indent=2))
        return 0
    w, h = d["image_size"]
    r = d["rectified"]
    print(f"file: {args.file} ({layout}; left = {'cam0' if 'Kalibr' in layout else 'left'}, "
          f"right = {'cam1' if 'Kalibr' in layout else 'right'})")
    print(f"image size: {w}x{h}")
    for side in ("left", "right"):
        K = d[side]["K"]
        print(f"{side:5s} camera: fx {K[0][0]:.3f} fy {K[1][1]:.3f} cx {K[0][2]:.3f} cy {K[1][2]:.3f} "
              f"distortion {_vec(d[side]['distortion'], 5)}")
    print(f"right camera in the left frame: {_vec(d['right_camera_in_left_m'])} m, rotated "
          f"{d['right_rotation_deg']:.3f} deg (T_left_right)")
    print(f"baseline: {d['baseline_m']:.4f} m")
    print(f"rectified: focal {r['fx']:.3f} px, principal point ({r['cx']:.2f}, {r['cy']:.2f}), "
          f"baseline {r['baseline_m']:.4f} m")
    for side in ("left", "right"):
        a = d[f"rectification_{side}"]
        print(f"rectification rotation {side + ':':6s} {a['angle_deg']:.3f} deg (about x {a['x_deg']:+.3f}, "
              f"y {a['y_deg']:+.3f}, z {a['z_deg']:+.3f})")
    T = d["T_body_cam"]
    print(f"body: {d['body_name']}; left camera in the body frame at {_vec([T[0][3], T[1][3], T[2][3]])} m")
    return 0
