"""RunMetrics: what one run measured, the packet the pipeline hands the Outputs (metrics.json).

The stages report their own statistics (`Backend.metrics`, `LoopCloser.metrics`, the map's
numbers) as JSON-ready dicts; this packet types the run's level above them and keeps the order
of metrics.json's keys.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from frontend.stats import summary


@dataclass
class LocalBAFirstLast:
    """Median local-BA time of the first and the last `n_each` keyframes (does BA time grow?)."""

    n_each: int
    first_median_ms: float
    last_median_ms: float


@dataclass
class RunTimings:
    """Timing summaries ({n, median, p95, mean, max}, ms) per timed step, and the run's total."""

    steps: dict[str, dict[str, Any]]          # e.g. "track_ms", "local_ba_total_ms", "map_fusion_ms"
    total_s: float
    fps: float                                # tracked frames per second of the whole run
    local_ba_first_last: LocalBAFirstLast | None = None
    # from the run's start (the sequence's opening) to the fused map (the startup, tracking, local
    # BA, loops, the final optimisation, map fusion): what a user without ground truth waits for;
    # the rest is evaluation
    slam_s: float | None = None
    slam_fps: float | None = None
    # the same span as a peer's frames/s (ORB-SLAM3's tracking loop): from the first frame read
    # (startup_s after the run's start; a concurrent run's tracking process loads its networks in
    # it) to the last frame through every stage, local mapping and loop closing running beside it
    startup_s: float | None = None
    tracking_s: float | None = None
    tracking_fps: float | None = None

    @classmethod
    def from_samples(cls, samples: dict[str, list[float]], n_frames: int, total_s: float,
                     slam_s: float | None = None, startup_s: float | None = None,
                     tracking_s: float | None = None) -> "RunTimings":
        """The summaries of every step's samples (ms); the first and last 100 keyframes' local BA
        (halves of shorter runs)."""
        first_last = None
        ba_ms = samples.get("local_ba_total_ms", [])
        if ba_ms:
            n = min(100, max(1, len(ba_ms) // 2))
            first_last = LocalBAFirstLast(n, float(np.median(ba_ms[:n])), float(np.median(ba_ms[-n:])))
        return cls({k: summary(v) for k, v in samples.items()}, total_s, n_frames / max(total_s, 1e-9), first_last,
                   slam_s, None if slam_s is None else n_frames / max(slam_s, 1e-9), startup_s, tracking_s,
                   None if tracking_s is None else n_frames / max(tracking_s, 1e-9))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.steps)
        if self.local_ba_first_last is not None:
            out["local_ba_first_last"] = dict(self.local_ba_first_last.__dict__)
        out["total_s"] = self.total_s
        out["fps"] = self.fps
        if self.slam_s is not None:
            out["slam_s"] = self.slam_s
            out["slam_fps"] = self.slam_fps
        if self.tracking_s is not None:
            out["startup_s"] = self.startup_s
            out["tracking_s"] = self.tracking_s
            out["tracking_fps"] = self.tracking_fps
        return out


@dataclass
class RunMetrics:
    """One run's numbers; `to_dict` is metrics.json (fields that are None are left out)."""

    sequence: str
    features: str
    mode: str
    frames: int
    keyframes: int
    tracking: dict[str, Any]                  # the tracker's counters
    best_trajectory: str                      # slam, ba or odometry: what trajectory_optimised.tum holds
    unpaired: dict[str, Any]                  # the sequence reader's counters
    stamp_gaps: list[dict[str, Any]] = field(default_factory=list)
    backend: dict[str, Any] | None = None             # LocalMapping (backend.Backend.metrics)
    backend_ba_only: dict[str, Any] | None = None     # the BA-only back end, which never sees a loop
    loop: dict[str, Any] | None = None                # LoopClosing, + accepted_loops and ground_truth
    rpe_segment_m: float | None = None                # with ground truth
    trajectories: dict[str, Any] | None = None        # name -> evaluation.trajectory.TrajectoryMetrics
    map: dict[str, Any] | None = None                 # point counts and evaluation, or why skipped
    timings: RunTimings | None = None
    peak_rss_mb: float | None = None                  # the whole run, evaluation against ground truth included
    peak_rss_slam_mb: float | None = None             # until the SLAM result (trajectories, fused map) is complete

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None:
                out[f.name] = v.to_dict() if isinstance(v, RunTimings) else v
        return out
