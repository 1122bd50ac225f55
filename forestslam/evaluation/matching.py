"""Matching quality from ground-truth epipolar geometry (the original system's tables 4.1/4.2):
precision and matching score of a feature front end on pairs of nearby frames of a sequence.

For a pair (i, i + step) of rectified left images with ground-truth poses, the fundamental matrix
F = K^-T [t]x R K^-1 (R, t of T_c1_c0) gives each match (x0, x1) its symmetric epipolar error

    e = ( d(x1, F x0) + d(x0, F^T x1) ) / 2        (point-to-line distances, pixels)

and a match is *correct* when e < threshold_px (default 3 px). Per pair:

    precision      = correct / matches
    matching score = correct / min(#keypoints0, #keypoints1)

and a sequence reports the mean over its pairs (and the pooled totals); several sequences are
averaged with equal weight. The epipolar test cannot see errors along the epipolar line, so these
numbers are upper bounds of the true precision. Pairs whose ground-truth translation is below
`min_translation_m` (the robot standing still: F undefined) are skipped and counted.

The core (`fundamental_from_pose`, `epipolar_errors`, `evaluate_pair`) knows nothing of files;
`evaluate_sequence` reads a Sequence and `draw_matches` makes the pictures.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from frontend.geometry import fundamental_from_pose, inv_T, rotation_angle_deg
from frontend.types import Features, Matches

log = logging.getLogger(__name__)

DEFAULT_THRESHOLD_PX = 3.0
DEFAULT_MIN_TRANSLATION_M = 0.01


# -- core geometry -----------------------------------------------------------------------------

def epipolar_errors(F: np.ndarray, uv0: np.ndarray, uv1: np.ndarray) -> np.ndarray:
    """Symmetric epipolar error (pixels) of each correspondence: mean of the distance of x1 to the
    line F x0 and of x0 to the line F^T x1. (N,)"""
    uv0 = np.asarray(uv0, np.float64).reshape(-1, 2)
    uv1 = np.asarray(uv1, np.float64).reshape(-1, 2)
    if len(uv0) == 0:
        return np.zeros(0)
    x0 = np.c_[uv0, np.ones(len(uv0))]
    x1 = np.c_[uv1, np.ones(len(uv1))]
    l1 = x0 @ F.T                      # lines in image 1: F x0
    l0 = x1 @ F                        # lines in image 0: F^T x1
    alg = np.abs(np.sum(x1 * l1, axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = alg / np.hypot(l1[:, 0], l1[:, 1])
        d0 = alg / np.hypot(l0[:, 0], l0[:, 1])
    return 0.5 * (d0 + d1)


@dataclass
class PairResult:
    """Matching quality of one image pair."""

    frame0: int
    frame1: int
    n_keypoints0: int
    n_keypoints1: int
    n_matches: int
    n_correct: int
    precision: float                  # correct / matches (NaN without matches)
    matching_score: float             # correct / min(#kp0, #kp1)
    median_error_px: float
    translation_m: float
    rotation_deg: float


def evaluate_pair(f0: Features, f1: Features, matches: Matches, K: np.ndarray, T_c1_c0: np.ndarray,
                  threshold_px: float = DEFAULT_THRESHOLD_PX, frames: tuple[int, int] = (0, 1)
                  ) -> tuple[PairResult, np.ndarray]:
    """Score `matches` between f0 and f1 with the ground-truth relative pose; returns the result and
    the per-match epipolar errors."""
    F = fundamental_from_pose(K, K, T_c1_c0)
    err = epipolar_errors(F, f0.keypoints_uv[matches.idx0], f1.keypoints_uv[matches.idx1])
    n_m = len(matches)
    n_c = int(np.sum(err < threshold_px))
    denom = min(len(f0), len(f1))
    res = PairResult(int(frames[0]), int(frames[1]), len(f0), len(f1), n_m, n_c,
                     n_c / n_m if n_m else float("nan"), n_c / denom if denom else 0.0,
                     float(np.median(err)) if n_m else float("nan"),
                     float(np.linalg.norm(T_c1_c0[:3, 3])), rotation_angle_deg(T_c1_c0[:3, :3]))
    return res, err


@dataclass
class SequenceMatchEval:
    """Matching quality of one front end on one sequence."""

    sequence: str
    features: str
    threshold_px: float
    pairs: list[PairResult] = field(default_factory=list)
    skipped_static: int = 0           # candidate pairs skipped: ground-truth translation too small
    images: list[str] = field(default_factory=list)

    @property
    def precision(self) -> float:
        v = [p.precision for p in self.pairs if p.n_matches]
        return float(np.mean(v)) if v else float("nan")

    @property
    def matching_score(self) -> float:
        return float(np.mean([p.matching_score for p in self.pairs])) if self.pairs else float("nan")

    def summary(self) -> dict[str, Any]:
        tot_m = sum(p.n_matches for p in self.pairs)
        tot_c = sum(p.n_correct for p in self.pairs)
        return {
            "sequence": self.sequence, "features": self.features, "threshold_px": self.threshold_px,
            "n_pairs": len(self.pairs), "skipped_static_pairs": self.skipped_static,
            "precision": self.precision, "matching_score": self.matching_score,
            "pooled_precision": tot_c / tot_m if tot_m else float("nan"),
            "mean_keypoints": float(np.mean([(p.n_keypoints0 + p.n_keypoints1) / 2 for p in self.pairs])) if self.pairs else 0.0,
            "mean_matches": float(np.mean([p.n_matches for p in self.pairs])) if self.pairs else 0.0,
            "mean_correct": float(np.mean([p.n_correct for p in self.pairs])) if self.pairs else 0.0,
            "median_error_px": float(np.nanmedian([p.median_error_px for p in self.pairs])) if self.pairs else float("nan"),
            "images": list(self.images),
        }

    def to_dict(self) -> dict[str, Any]:
        d = self.summary()
        d["pairs"] = [asdict(p) for p in self.pairs]
        return d


def average(results: list[SequenceMatchEval]) -> dict[str, Any]:
    """Equal-weight mean over sequences of precision and matching score."""
    prec = [r.precision for r in results if np.isfinite(r.precision)]
    ms = [r.matching_score for r in results if np.isfinite(r.matching_score)]
    return {"n_sequences": len(results), "n_pairs": int(sum(len(r.pairs) for r in results)),
            "precision": float(np.mean(prec)) if prec else float("nan"),
            "matching_score": float(np.mean(ms)) if ms else float("nan")}


# -- pairs from a sequence ----------------------------------------------------------------------

def select_pairs(T_w_c: dict[int, np.ndarray], n_frames: int, n_pairs: int, step: int = 1,
                 min_translation_m: float = DEFAULT_MIN_TRANSLATION_M) -> tuple[list[tuple[int, int]], int]:
    """Up to `n_pairs` pairs (i, i + step), spread evenly over the frames that have ground truth at
    both ends and move at least `min_translation_m`; also returns how many were skipped as static."""
    cands, static = [], 0
    for i in range(n_frames - step):
        j = i + step
        if i in T_w_c and j in T_w_c:
            if np.linalg.norm(T_w_c[i][:3, 3] - T_w_c[j][:3, 3]) < min_translation_m:
                static += 1
                continue
            cands.append((i, j))
    if n_pairs > 0 and len(cands) > n_pairs:
        pick = np.unique(np.round(np.linspace(0, len(cands) - 1, n_pairs)).astype(int))
        cands = [cands[k] for k in pick]
    return cands, static


def _camera_poses(seq) -> dict[int, np.ndarray]:
    """Ground-truth T_w_rectleft by frame index (frames that ground truth covers)."""
    gt = seq.ground_truth
    if gt is None or len(gt) == 0:
        return {}
    T_l_r = seq.calibration.T_left_rectleft
    stamps = np.asarray(seq.stamps, np.float64)
    out = {}
    for t, T in zip(gt.stamps, gt.poses):
        k = int(np.searchsorted(stamps, t))
        for kk in (k - 1, k, k + 1):
            if 0 <= kk < len(stamps) and abs(stamps[kk] - t) < 1e-6:
                out[kk] = T @ T_l_r
                break
    return out


def evaluate_sequence(seq, frontend, n_pairs: int = 50, threshold_px: float = DEFAULT_THRESHOLD_PX,
                      step: int = 1, degradation=None, min_translation_m: float = DEFAULT_MIN_TRANSLATION_M,
                      n_images: int = 4, image_dir: str | Path | None = None, name: str | None = None,
                      progress: bool = True) -> SequenceMatchEval:
    """Precision and matching score of `frontend` on pairs of rectified left images of `seq`
    (a forestslam.datasets.sequence.Sequence with calibration and ground truth)."""
    from forestslam.errors import UserError
    from frontend.degrade import apply_degradation

    name = name or Path(str(seq.path)).name
    if seq.calibration is None:
        raise UserError(f"{seq.path}: match-eval needs the stereo calibration (rectification and K); "
                        f"give --calib or put <bag>.calib.yaml beside the sequence")
    poses = _camera_poses(seq)
    if len(poses) < 2:
        raise UserError(f"{seq.path}: match-eval needs ground-truth poses (the sequence has "
                        f"{len(poses)} frames with ground truth)")
    pairs, static = select_pairs(poses, len(seq), n_pairs, step, min_translation_m)
    if static:
        log.info("%s: %d adjacent pairs skipped, ground-truth translation < %.3f m", name, static, min_translation_m)
    if not pairs:
        raise UserError(f"{seq.path}: no frame pairs with ground truth that move at least {min_translation_m} m")
    K = seq.calibration.rectified_camera.K
    result = SequenceMatchEval(name, frontend.name, float(threshold_px), skipped_static=static)
    needed = {i for p in pairs for i in p}
    draw = {pairs[k] for k in np.unique(np.round(np.linspace(0, len(pairs) - 1, min(n_images, len(pairs)))).astype(int))} \
        if n_images > 0 and image_dir is not None else set()
    last = max(needed)
    feats: dict[int, Features] = {}
    imgs: dict[int, np.ndarray] = {}
    todo = {p[1]: [] for p in pairs}
    for p in pairs:
        todo[p[1]].append(p)
    bar = tqdm(total=len(pairs), desc=f"match-eval {name}", disable=not progress, leave=False)
    for frame in seq:
        i = frame.index
        if i > last:
            break
        if i not in needed:
            continue
        frame = seq.calibration.rectify(frame)
        frame = apply_degradation(frame, degradation)
        feats[i] = frontend.extract(frame.left)
        if any(i in p for p in draw):
            imgs[i] = frame.left
        for (a, b) in todo.get(i, []):
            T_b_a = inv_T(poses[b]) @ poses[a]
            m = frontend.match(feats[a], feats[b])
            res, err = evaluate_pair(feats[a], feats[b], m, K, T_b_a, threshold_px, (a, b))
            result.pairs.append(res)
            if (a, b) in draw:
                pic = draw_matches(imgs[a], imgs[b], feats[a].keypoints_uv[m.idx0], feats[b].keypoints_uv[m.idx1],
                                   err, threshold_px,
                                   f"{name} {frontend.name} frames {a}-{b}: precision {res.precision:.3f}, "
                                   f"MS {res.matching_score:.3f}")
                path = Path(image_dir) / f"matches_{_safe(name)}_{_safe(frontend.name)}_{a:05d}_{b:05d}.png"
                write_png(path, pic)
                result.images.append(str(path))
            bar.update(1)
        # forget frames no later pair needs
        for k in [k for k in feats if all(k not in p or p[1] <= i for p in pairs)]:
            feats.pop(k, None)
            imgs.pop(k, None)
    bar.close()
    result.pairs.sort(key=lambda r: r.frame0)
    return result


# -- pictures ------------------------------------------------------------------------------------

def _safe(s: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in s)


def error_colors(err: np.ndarray, threshold_px: float) -> np.ndarray:
    """RGB uint8 per match: green (0 px) through yellow (threshold) to red (>= 2x threshold)."""
    x = np.clip(np.nan_to_num(err, nan=2 * threshold_px) / (2.0 * threshold_px), 0.0, 1.0)
    r = np.clip(2.0 * x, 0, 1)
    g = np.clip(2.0 * (1.0 - x), 0, 1)
    return (np.stack([r, g, np.zeros_like(x)], axis=1) * 255).astype(np.uint8)


def draw_matches(img0: np.ndarray, img1: np.ndarray, uv0: np.ndarray, uv1: np.ndarray, err: np.ndarray,
                 threshold_px: float, title: str = "") -> np.ndarray:
    """The two images side by side with one line per match coloured by its epipolar error (RGB)."""
    def rgb(im):
        return cv2.cvtColor(im, cv2.COLOR_GRAY2RGB) if im.ndim == 2 else im.copy()

    a, b = rgb(img0), rgb(img1)
    h = max(a.shape[0], b.shape[0])
    bar_h = 34
    canvas = np.zeros((h + bar_h, a.shape[1] + b.shape[1], 3), np.uint8)
    canvas[bar_h:bar_h + a.shape[0], :a.shape[1]] = a
    canvas[bar_h:bar_h + b.shape[0], a.shape[1]:] = b
    cols = error_colors(err, threshold_px)
    order = np.argsort(np.nan_to_num(err, nan=np.inf))          # wrong matches drawn last (on top)
    for k in order:
        p0 = (int(round(uv0[k, 0])), int(round(uv0[k, 1])) + bar_h)
        p1 = (int(round(uv1[k, 0])) + a.shape[1], int(round(uv1[k, 1])) + bar_h)
        c = tuple(int(v) for v in cols[k])
        cv2.line(canvas, p0, p1, c, 1, cv2.LINE_AA)
        cv2.circle(canvas, p0, 2, c, -1, cv2.LINE_AA)
        cv2.circle(canvas, p1, 2, c, -1, cv2.LINE_AA)
    legend = f"epipolar error: green 0 px, yellow {threshold_px:g} px, red >= {2 * threshold_px:g} px"
    cv2.putText(canvas, title, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(canvas, legend, (4, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    from frontend.io import write_bytes_atomic

    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    write_bytes_atomic(path, buf.tobytes())
