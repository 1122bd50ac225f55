"""Trajectory evaluation by the BotanicGarden leaderboard protocol, with evo's own metric classes.

Like evo's `core`, this module knows nothing of files or plots: it takes `Trajectory` objects and
returns numbers. The steps replicate the command-line programs exactly, so that our numbers equal

    evo_rpe tum gt.tum est.tum --pose_relation point_distance_error_ratio --delta D --delta_unit m
    evo_ape tum gt.tum est.tum -a          (stereo, SE(3) Umeyama)
    evo_ape tum gt.tum est.tum -as         (monocular, Sim(3) Umeyama)

on the same files:

- association: `evo.core.sync.associate_trajectories(gt, est, max_diff=0.01)` (nearest stamp, the
  CLI default `--t_max_diff 0.01`, no offset);
- RPE: `metrics.RPE(point_distance_error_ratio, delta=segment_m, delta_unit=meters,
  rel_delta_tol=0.1, all_pairs=False, pairs_from_reference=False)`: consecutive segments of
  `segment_m` metres of travelled path measured on the *estimate* (evo's default), error = |length of
  the ground-truth chord - length of the estimated chord| / ground-truth chord, in percent. Stereo
  RPE is computed without alignment (the evo_rpe default; the ratio is invariant to a rigid
  alignment anyway); monocular RPE after Sim(3) Umeyama alignment (`evo_rpe -as`), since a
  monocular trajectory has no metric scale;
- ATE: `metrics.APE(translation_part)` after `est.align(gt, correct_scale=mono)`.

Besides the leaderboard's consecutive segments, `rpe_all_pairs_median_pct` is the median of the
same error over all pose pairs `segment_m` apart (`evo_rpe ... --all_pairs`, `--delta_tol 0.1`).

Statistics come from `get_all_statistics()`. A trajectory too short for one segment (or with too
few matched poses) gets `None` metrics and a `reason`.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from dataclasses import dataclass, fields
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from forestslam.config import EvalConfig
from forestslam.datasets.trajectory import Trajectory
from forestslam.reporting.tables import markdown_table

log = logging.getLogger(__name__)

MAX_DIFF_S = 0.01          # evo's --t_max_diff default
REL_DELTA_TOL = 0.1        # evo's --delta_tol default (only used in all_pairs mode)


def segment_length(path_length_m: float, cfg: EvalConfig | None = None) -> float:
    """RPE segment length in metres: the fixed `cfg.rpe_segment_m`, or with "auto" the leaderboard
    rule (20 m for paths shorter than 300 m, else 100 m; both thresholds from the config)."""
    cfg = cfg or EvalConfig()
    if cfg.rpe_segment_m != "auto":
        return float(cfg.rpe_segment_m)
    return float(cfg.rpe_short_segment_m if path_length_m < cfg.rpe_short_path_m else cfg.rpe_long_segment_m)


@dataclass
class EvalDetail:
    """Per-pose and per-segment values behind one `TrajectoryMetrics`, for plots (never serialised).

    Index k runs over the matched poses (ground truth and estimate associated by stamp)."""

    stamps: np.ndarray                  # (N,) estimate stamps of the matched poses
    gt_positions: np.ndarray            # (N,3) ground-truth positions
    est_positions: np.ndarray           # (N,3) estimate positions after the ATE alignment
    ape_errors_m: np.ndarray | None     # (N,) translation error per pose, None when ATE failed
    rpe_pairs: np.ndarray               # (M,2) index pairs (i, j) into the matched poses
    rpe_errors_pct: np.ndarray          # (M,) RPE of each segment, percent
    rpe_distances_m: np.ndarray         # (M,) ground-truth distance travelled at the segment end j
    T_align: np.ndarray                 # (4,4) Sim(3)/SE(3) applied to the estimate for ATE

    @property
    def gt(self) -> Trajectory:
        P = np.tile(np.eye(4), (len(self.stamps), 1, 1))
        P[:, :3, 3] = self.gt_positions
        return Trajectory(self.stamps, P, "ground_truth")

    @property
    def est(self) -> Trajectory:
        P = np.tile(np.eye(4), (len(self.stamps), 1, 1))
        P[:, :3, 3] = self.est_positions
        return Trajectory(self.stamps, P, "aligned")


@dataclass
class TrajectoryMetrics:
    """RPE (leaderboard protocol) and ATE of one trajectory against the ground truth."""

    name: str = ""
    segment_m: float = 0.0
    rpe_median_pct: float | None = None
    rpe_mean_pct: float | None = None
    rpe_rmse_pct: float | None = None
    rpe_n_segments: int = 0
    # the same error over all pose pairs `segment_m` apart (evo_rpe --all_pairs): on short paths,
    # where the leaderboard median rests on a handful of segments, a steadier number
    rpe_all_pairs_median_pct: float | None = None
    rpe_all_pairs_n: int = 0
    ate_rmse_m: float | None = None
    ate_mean_m: float | None = None
    ate_median_m: float | None = None
    ate_max_m: float | None = None
    path_length_m: float = 0.0          # ground truth over the matched poses
    est_path_length_m: float = 0.0      # estimate over the matched poses (after alignment)
    n_matched: int = 0
    n_est: int = 0
    n_gt: int = 0
    alignment: str = "se3"              # "se3" | "sim3"
    scale: float = 1.0                  # Umeyama scale (1 for se3)
    reason: str | None = None           # why some metric is None

    # Per-pose arrays for plots, set by `evaluate()`. Deliberately not a dataclass field, so that
    # `dataclasses.asdict`, `to_dict` and JSON dumps of the metrics never carry them.
    detail = None                       # EvalDetail | None

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> "TrajectoryMetrics":
        known = {f.name for f in fields(TrajectoryMetrics)}
        return TrajectoryMetrics(**{k: v for k, v in d.items() if k in known})


def _stats(metric) -> dict[str, float]:
    return {k: float(v) for k, v in metric.get_all_statistics().items()}


def evaluate(est: Trajectory, gt: Trajectory, *, segment_m: float, mono: bool = False, name: str = "",
             max_diff: float = MAX_DIFF_S) -> TrajectoryMetrics:
    """Median/mean/RMSE RPE over `segment_m` segments and ATE of `est` against `gt` (see module doc)."""
    from evo import EvoException
    from evo.core import sync

    m = TrajectoryMetrics(name=name, segment_m=float(segment_m), n_est=len(est), n_gt=len(gt),
                          alignment="sim3" if mono else "se3")
    reasons: list[str] = []
    if len(est) == 0 or len(gt) == 0:
        m.reason = "empty trajectory" if len(est) == 0 else "empty ground truth"
        return m
    try:
        gt_s, est_s = sync.associate_trajectories(gt.to_evo(), est.to_evo(), max_diff=max_diff)
    except EvoException as e:
        m.reason = f"no poses associated within {max_diff} s: {e}"
        return m
    m.n_matched = int(est_s.num_poses)
    m.path_length_m = float(gt_s.path_length) if gt_s.num_poses > 1 else 0.0

    est_a, T_align, ape_err = _ate(m, gt_s, est_s, mono, reasons)
    m.est_path_length_m = float(est_a.path_length) if est_a.num_poses > 1 else 0.0
    # evo_rpe: no alignment for stereo; Sim(3) alignment (-as) for mono.
    if mono:
        est_r = est_a if m.ate_rmse_m is not None else None
    else:
        est_r = est_s
    pairs, rpe_err = _rpe(m, gt_s, est_r, segment_m, reasons)

    m.detail = _detail(gt_s, est_s, est_a, ape_err, pairs, rpe_err, T_align)
    m.reason = "; ".join(reasons) or None
    if m.reason:
        log.warning("%s: %s", name or "trajectory", m.reason)
    return m


def _ate(m: TrajectoryMetrics, gt_s, est_s, mono: bool, reasons: list[str]):
    """ATE of the associated estimate into `m` (`reasons` gets why not): returns the aligned
    estimate (a copy of `est_s` when alignment failed), the alignment and the per-pose errors."""
    from evo import EvoException
    from evo.core import metrics

    est_a = copy.deepcopy(est_s)
    T_align = np.eye(4)
    ape_err = None
    if m.n_matched < 3:
        reasons.append(f"ATE needs >= 3 matched poses, got {m.n_matched}")
        return est_a, T_align, ape_err
    try:
        R, t, s = est_a.align(gt_s, correct_scale=mono)
        m.scale = float(s)
        T_align[:3, :3], T_align[:3, 3] = s * R, t
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((gt_s, est_a))
        st = _stats(ape)
        m.ate_rmse_m, m.ate_mean_m, m.ate_median_m, m.ate_max_m = st["rmse"], st["mean"], st["median"], st["max"]
        ape_err = np.asarray(ape.error, dtype=float)
    except EvoException as e:
        reasons.append(f"ATE alignment failed: {e}")
        est_a = copy.deepcopy(est_s)
    return est_a, T_align, ape_err


def _rpe_metric(gt_s, est_r, segment_m: float, all_pairs: bool):
    """evo's RPE (point distance error ratio over `segment_m` m of estimated path), processed."""
    from evo.core import metrics

    rpe = metrics.RPE(metrics.PoseRelation.point_distance_error_ratio, delta=float(segment_m),
                      delta_unit=metrics.Unit.meters, rel_delta_tol=REL_DELTA_TOL,
                      all_pairs=all_pairs, pairs_from_reference=False)
    rpe.process_data((gt_s, est_r))
    return rpe


def _segment_pairs(est_r, segment_m: float, delta_ids) -> np.ndarray:
    """(M,2) start and end indices of the consecutive RPE segments whose ends are `delta_ids`."""
    ids = list(delta_ids)
    # evo keeps only the end index j of each consecutive pair; starts are the previous ends.
    from evo.core.filters import filter_pairs_by_path

    all_pairs = filter_pairs_by_path(est_r.poses_se3, float(segment_m), float(segment_m) * REL_DELTA_TOL)
    kept = set(ids)
    return np.array([p for p in all_pairs if p[1] in kept], dtype=int).reshape(-1, 2)


def _rpe(m: TrajectoryMetrics, gt_s, est_r, segment_m: float, reasons: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """RPE of `est_r` (None: the mono alignment failed) into `m` (`reasons` gets why not):
    returns the segments' index pairs and errors."""
    from evo import EvoException
    from evo.core import metrics

    pairs = np.zeros((0, 2), dtype=int)
    rpe_err = np.zeros(0)
    if est_r is None:
        reasons.append("RPE (mono) needs the Sim(3) alignment, which failed")
        return pairs, rpe_err
    if m.n_matched < 2:
        reasons.append(f"RPE needs >= 2 matched poses, got {m.n_matched}")
        return pairs, rpe_err
    try:
        rpe = _rpe_metric(gt_s, est_r, segment_m, all_pairs=False)
        if len(rpe.error) == 0:
            raise metrics.MetricsException("no segment with a non-zero ground-truth length")
        st = _stats(rpe)
        m.rpe_median_pct, m.rpe_mean_pct, m.rpe_rmse_pct = st["median"], st["mean"], st["rmse"]
        m.rpe_n_segments = int(len(rpe.error))
        rpe_err = np.asarray(rpe.error, dtype=float)
        pairs = _segment_pairs(est_r, segment_m, rpe.delta_ids)
        rpe_all = _rpe_metric(gt_s, est_r, segment_m, all_pairs=True)
        if len(rpe_all.error):
            m.rpe_all_pairs_median_pct = float(np.median(rpe_all.error))
            m.rpe_all_pairs_n = int(len(rpe_all.error))
    except EvoException as e:
        est_len = float(est_r.path_length)
        reasons.append(f"too short for one {segment_m:g} m RPE segment "
                       f"(estimate path {est_len:.1f} m over {m.n_matched} matched poses)"
                       if "empty index list" in str(e) else f"RPE failed: {e}")
    return pairs, rpe_err


def _detail(gt_s, est_s, est_a, ape_err, pairs: np.ndarray, rpe_err: np.ndarray, T_align: np.ndarray) -> EvalDetail:
    """The per-pose and per-segment arrays behind the metrics, for plots."""
    gt_dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt_s.positions_xyz, axis=0), axis=1))])
    return EvalDetail(
        stamps=np.asarray(est_s.timestamps, dtype=float),
        gt_positions=np.asarray(gt_s.positions_xyz, dtype=float),
        est_positions=np.asarray(est_a.positions_xyz, dtype=float),
        ape_errors_m=ape_err,
        rpe_pairs=pairs,
        rpe_errors_pct=rpe_err,
        rpe_distances_m=gt_dist[pairs[:, 1]] if len(pairs) else np.zeros(0),
        T_align=T_align,
    )


def evaluate_many(trajectories: Mapping[str, Trajectory], gt: Trajectory, *, segment_m: float | None = None,
                  cfg: EvalConfig | None = None, mono: bool = False) -> list[TrajectoryMetrics]:
    """Evaluate several trajectories against one ground truth: one row per trajectory, in order.

    `segment_m` None: from the ground-truth path length by `segment_length(..., cfg)`."""
    seg = float(segment_m) if segment_m is not None else segment_length(gt.path_length(), cfg)
    return [evaluate(t, gt, segment_m=seg, mono=mono, name=n) for n, t in trajectories.items()]


# --- tables --------------------------------------------------------------------------------------
_COLUMNS = [  # (header, key, format)
    ("trajectory", "name", "{}"),
    ("RPE median %", "rpe_median_pct", "{:.3f}"),
    ("RPE mean %", "rpe_mean_pct", "{:.3f}"),
    ("RPE RMSE %", "rpe_rmse_pct", "{:.3f}"),
    ("segments", "rpe_n_segments", "{}"),
    ("RPE median % all pairs", "rpe_all_pairs_median_pct", "{:.3f}"),
    ("ATE RMSE m", "ate_rmse_m", "{:.3f}"),
    ("ATE mean m", "ate_mean_m", "{:.3f}"),
    ("ATE median m", "ate_median_m", "{:.3f}"),
    ("ATE max m", "ate_max_m", "{:.3f}"),
    ("path m", "path_length_m", "{:.1f}"),
    ("matched", "n_matched", "{}"),
    ("align", "alignment", "{}"),
    ("scale", "scale", "{:.4f}"),
]


def _as_dict(row: TrajectoryMetrics | Mapping[str, Any]) -> dict[str, Any]:
    return row.to_dict() if isinstance(row, TrajectoryMetrics) else dict(row)


# the short table of `forest-slam compare`: leaderboard RPE, all-pairs RPE, ATE, path length
COMPARE_COLUMNS = ("name", "rpe_median_pct", "rpe_all_pairs_median_pct", "ate_rmse_m", "path_length_m",
                   "est_path_length_m", "n_matched")
_EXTRA_COLUMNS = {"est_path_length_m": ("estimate path m", "{:.1f}")}


def _columns(keys: Sequence[str] | None) -> list[tuple[str, str, str]]:
    if keys is None:
        return list(_COLUMNS)
    known = {k: (h, k, f) for h, k, f in _COLUMNS} | {k: (h, k, f) for k, (h, f) in _EXTRA_COLUMNS.items()}
    return [known[k] for k in keys]


def table_cells(rows: Iterable[TrajectoryMetrics | Mapping[str, Any]], columns: Sequence[str] | None = None
                ) -> tuple[list[str], list[list[str]], list[str]]:
    """(headers, cell strings per row, notes) of the metrics table; notes give each row's `reason`.

    `columns`: `TrajectoryMetrics` field names to show, in order (default: the full table)."""
    cols = _columns(columns)
    body, notes = [], []
    for r in rows:
        d = _as_dict(r)
        cells = []
        for _, key, fmt in cols:
            v = d.get(key)
            cells.append("—" if v is None else fmt.format(v))
        body.append(cells)
        if d.get("reason"):
            notes.append(f"{d.get('name') or 'trajectory'}: {d['reason']}")
    return [h for h, _, _ in cols], body, notes


def metrics_table_markdown(rows: Iterable[TrajectoryMetrics | Mapping[str, Any]],
                           columns: Sequence[str] | None = None) -> str:
    """A GitHub-markdown table with one row per trajectory (accepts metrics objects or their dicts);
    `columns` as in `table_cells`."""
    rows = list(rows)
    headers, body, notes = table_cells(rows, columns)
    seg = {_as_dict(r).get("segment_m") for r in rows} - {None}
    lines = [markdown_table(headers, body)]
    if seg:
        lines.append("")
        lines.append("RPE: point_distance_error_ratio over " + ", ".join(f"{s:g}" for s in sorted(seg))
                     + " m segments; ATE: translation RMSE after Umeyama alignment.")
    for n in notes:
        lines.append(f"- {n}")
    return "\n".join(lines) + "\n"


def metrics_table_json(rows: Iterable[TrajectoryMetrics | Mapping[str, Any]]) -> str:
    """The rows as a JSON list of dicts (the `TrajectoryMetrics` fields, without the plot detail)."""
    return json.dumps([_as_dict(r) for r in rows], indent=2)


__all__ = ["segment_length", "evaluate", "evaluate_many", "TrajectoryMetrics", "EvalDetail",
           "metrics_table_markdown", "metrics_table_json", "table_cells", "COMPARE_COLUMNS"]
