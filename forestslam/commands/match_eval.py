"""`forest-slam match-eval`: precision and matching score of a feature front end on nearby frame
pairs, from ground-truth epipolar error (see forestslam/evaluation/matching.py for the definitions)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from forestslam.reporting.tables import markdown_table

JSON_NAME = "match_eval.json"


def add_parser(subparsers) -> None:
    from forestslam.evaluation.matching import DEFAULT_MIN_TRANSLATION_M, DEFAULT_THRESHOLD_PX

    p = subparsers.add_parser(
        "match-eval", help="precision and matching score of a front end from ground-truth epipolar error",
        description="For pairs (i, i+step) of rectified left images with ground-truth poses, a match is correct when "
                    "its symmetric epipolar error (mean point-to-line distance in both images) is below --threshold-px. "
                    "precision = correct / matches, matching score = correct / min(#keypoints0, #keypoints1), "
                    "both averaged over the pairs of a sequence, then over the sequences.")
    p.add_argument("--bag", nargs="+", required=True, type=Path, metavar="B",
                   help="sequences: ROS1 .bag, ROS2 bag folder or image folder (with ground truth)")
    p.add_argument("--features", default=None, help="front end name (default: the config's, aliked+lightglue)")
    p.add_argument("--config", "-c", type=Path, default=None, help="YAML config (dataset topics, features, ...)")
    p.add_argument("--calib", type=Path, default=None, help="calibration YAML (default: config, or <bag>.calib.yaml)")
    p.add_argument("--pairs", type=int, default=50, help="pairs per sequence, spread evenly (0: all)")
    p.add_argument("--step", type=int, default=1, help="frame gap within a pair (1: adjacent frames)")
    p.add_argument("--threshold-px", type=float, default=DEFAULT_THRESHOLD_PX,
                   help=f"epipolar error below which a match is correct (default {DEFAULT_THRESHOLD_PX:g} px)")
    p.add_argument("--min-translation", type=float, default=DEFAULT_MIN_TRANSLATION_M,
                   help="skip pairs whose ground-truth translation is smaller (m; F is undefined when still)")
    p.add_argument("--blur", type=int, default=None, help="motion-blur kernel size applied to both images")
    p.add_argument("--images", type=int, default=4, help="match pictures saved per sequence")
    p.add_argument("--device", default=None, help="auto | cpu | cuda")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    p.add_argument("--out", type=Path, default=None, help=f"folder for {JSON_NAME} and the PNGs (default: match_eval_<features>)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier result in --out (as a whole)")
    p.add_argument("--json", action="store_true", help="print the JSON instead of a table")
    p.set_defaults(func=run)


def _fmt(v: float, nd: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def run(args: argparse.Namespace) -> int:
    from forestslam.datasets.calibration import StereoCalibration
    from forestslam.config import load_config
    from forestslam.errors import UserError
    from forestslam.runfolder import check_output_folder, output_folder
    from forestslam.datasets.sequence import load_calibration_file, open_sequence
    from frontend.features import create_frontend

    overrides = list(args.set or [])
    if args.features:
        overrides.append(f"features.name={args.features}")
    if args.device:
        overrides.append(f"features.device={args.device}")
    if args.blur is not None:
        overrides.append(f"degradation.blur_kernel={args.blur}")
    cfg = load_config(args.config, overrides)
    if args.pairs < 0 or args.step < 1 or args.threshold_px <= 0:
        raise UserError("--pairs must be >= 0, --step >= 1 and --threshold-px > 0")
    calib = None
    if args.calib is not None:
        calib = load_calibration_file(args.calib)
    elif cfg.calibration is not None:
        calib = StereoCalibration.from_config(cfg.calibration)
    feat_cfg = cfg.features
    if feat_cfg.device == "auto" and cfg.device != "auto":
        feat_cfg = feat_cfg.model_copy(update={"device": cfg.device})
    fe = create_frontend(feat_cfg)
    out = args.out or Path(f"match_eval_{cfg.features.name.replace('+', '_')}")
    check_output_folder(out, args.overwrite)
    seqs = [open_sequence(bag, cfg.dataset, calib) for bag in args.bag]   # bad input fails before any writing
    with output_folder(out, args.overwrite, "match-eval") as tmp:
        report, results = _evaluate(args, cfg, fe, seqs, tmp, out)
    return _print(args, report, results, out)


def _evaluate(args, cfg, fe, seqs, out: Path, final: Path):
    """Evaluate every sequence, writing pictures and the JSON into `out` (named as `final` in the JSON)."""
    from forestslam.evaluation.matching import average, evaluate_sequence
    from frontend.io import write_text_atomic

    results = []
    for bag, seq in zip(args.bag, seqs):
        results.append(evaluate_sequence(seq, fe, n_pairs=args.pairs, threshold_px=args.threshold_px, step=args.step,
                                         degradation=cfg.degradation, min_translation_m=args.min_translation,
                                         n_images=args.images, image_dir=out, name=bag.name))
        results[-1].images = [str(final / Path(im).relative_to(out)) if Path(im).is_relative_to(out) else im
                              for im in results[-1].images]
    report = {"features": fe.name, "features_conf": {k: v for k, v in vars(fe.conf).items()},
              "device": fe.device, "threshold_px": args.threshold_px, "step": args.step,
              "blur_kernel": cfg.degradation.blur_kernel,
              "definition": {"error": "symmetric epipolar distance: mean of the point-to-epipolar-line distances "
                                      "in both images (pixels), F from the ground-truth relative pose of the "
                                      "rectified left cameras",
                             "precision": "correct / matches, mean over pairs",
                             "matching_score": "correct / min(#keypoints0, #keypoints1), mean over pairs",
                             "average": "equal-weight mean over sequences"},
              "sequences": [r.to_dict() for r in results], "average": average(results)}
    write_text_atomic(out / JSON_NAME, json.dumps(report, indent=2, default=str) + "\n")
    return report, results


def _print(args, report, results, out: Path) -> int:
    fe_name, fe_device = report["features"], report["device"]
    if args.json:
        print(json.dumps({k: v for k, v in report.items() if k != "sequences"} |
                         {"sequences": [r.summary() for r in results]}, indent=2, default=str))
        return 0
    print(f"features: {fe_name} ({fe_device})  threshold: {args.threshold_px:g} px  step: {args.step}"
          + (f"  blur: {report['blur_kernel']}" if report["blur_kernel"] > 1 else ""))
    rows = []
    for r in results:
        s = r.summary()
        rows.append([s["sequence"], s["n_pairs"], f"{s['mean_keypoints']:.0f}", f"{s['mean_matches']:.0f}",
                     f"{s['mean_correct']:.0f}", _fmt(s["precision"]), _fmt(s["matching_score"]),
                     _fmt(s["median_error_px"], 2)])
    a = report["average"]
    if len(results) > 1:
        rows.append([f"average ({a['n_sequences']} sequences)", a["n_pairs"], "", "", "", _fmt(a["precision"]),
                     _fmt(a["matching_score"]), ""])
    print(markdown_table(["sequence", "pairs", "keypoints", "matches", "correct", "precision", "matching score",
                          "median error px"], rows))
    print(f"wrote {out / JSON_NAME}" + (f" and {sum(len(r.images) for r in results)} match pictures" if args.images else ""))
    return 0
