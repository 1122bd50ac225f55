"""Our RPE/ATE equal evo's command-line programs on the same TUM files (leaderboard protocol)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forestslam.config import EvalConfig
from forestslam.evaluation.trajectory import (TrajectoryMetrics, evaluate, evaluate_many, metrics_table_json,
                                   metrics_table_markdown, segment_length)
from forestslam.datasets.trajectory import Trajectory
from frontend.geometry import make_T


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _curve(n: int = 601, rate_hz: float = 10.0) -> Trajectory:
    """A ~60 m ground-truth curve in a z-up world: 1 m/s, turning, gentle slope."""
    t = 1000.0 + np.arange(n) / rate_hz
    s = np.arange(n) / rate_hz                      # ~1 m/s
    heading = 0.6 * np.sin(s / 12.0) + s / 25.0
    dxy = np.stack([np.cos(heading), np.sin(heading)], 1) / rate_hz
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(dxy[:-1], 0)])
    z = 0.3 * np.sin(s / 8.0)
    P = np.stack([make_T(_rot_z(h), np.array([x, y, zz])) for h, (x, y), zz in zip(heading, xy, z)])
    return Trajectory(t, P, "body")


def _drifting_estimate(gt: Trajectory, scale: float = 1.0, seed: int = 3) -> Trajectory:
    """Drift (yaw and scale), noise, a different world frame, dropped poses and stamp jitter < 10 ms."""
    rng = np.random.default_rng(seed)
    keep = np.ones(len(gt), bool)
    keep[rng.choice(len(gt), 40, replace=False)] = False
    keep[0] = True
    P_rel = [np.linalg.inv(a) @ b for a, b in zip(gt.poses[:-1], gt.poses[1:])]
    T = make_T(_rot_z(0.7), np.array([5.0, -2.0, 1.0]))
    out = [T.copy()]
    for k, D in enumerate(P_rel):
        D = D.copy()
        D[:3, 3] *= 1.03 + 0.002 * np.sin(k / 30.0)
        D[:3, 3] += rng.normal(0, 0.004, 3)
        D[:3, :3] = D[:3, :3] @ _rot_z(0.0015 + rng.normal(0, 0.0005))
        out.append(out[-1] @ D)
    P = np.stack(out)
    P[:, :3, 3] *= scale
    stamps = gt.stamps + rng.uniform(-0.004, 0.004, len(gt))
    return Trajectory(stamps[keep], P[keep], "body")


def _evo_bin(name: str) -> str:
    p = Path(sys.executable).parent / name
    if not p.exists():
        pytest.fail(f"{p} not found: evo's command-line programs must be installed next to the interpreter")
    return str(p)


def _run_evo(tmp: Path, args: list[str], zip_name: str):
    from evo.tools import file_interface

    env = dict(os.environ, MPLBACKEND="Agg", HOME=str(tmp))  # HOME: evo's default settings, not the user's
    out = tmp / zip_name
    r = subprocess.run([*args, "--save_results", str(out), "--no_warnings"], env=env, cwd=tmp,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    return file_interface.load_res_file(str(out))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("evo")
    gt = _curve()
    est = _drifting_estimate(gt)
    mono = _drifting_estimate(gt, scale=0.37, seed=5)
    gt.write_tum(tmp / "gt.tum")
    est.write_tum(tmp / "est.tum")
    mono.write_tum(tmp / "mono.tum")
    return tmp


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


def test_stereo_rpe_and_ate_equal_evo_cli(files):
    tmp = files
    gt = Trajectory.read_tum(tmp / "gt.tum")
    est = Trajectory.read_tum(tmp / "est.tum")
    assert 55.0 < gt.path_length() < 65.0
    m = evaluate(est, gt, segment_m=20.0, name="odometry")

    rpe = _run_evo(tmp, [_evo_bin("evo_rpe"), "tum", str(tmp / "gt.tum"), str(tmp / "est.tum"),
                         "--pose_relation", "point_distance_error_ratio", "--delta", "20", "--delta_unit", "m"],
                   "rpe.zip")
    ape = _run_evo(tmp, [_evo_bin("evo_ape"), "tum", str(tmp / "gt.tum"), str(tmp / "est.tum"), "-a"], "ape.zip")

    assert m.reason is None
    assert m.alignment == "se3" and m.scale == 1.0
    assert m.rpe_n_segments == len(rpe.np_arrays["error_array"]) >= 2
    for ours, key in [(m.rpe_median_pct, "median"), (m.rpe_rmse_pct, "rmse"), (m.rpe_mean_pct, "mean")]:
        assert _rel(ours, rpe.stats[key]) < 1e-9, (key, ours, rpe.stats[key])
    np.testing.assert_allclose(m.detail.rpe_errors_pct, rpe.np_arrays["error_array"], rtol=1e-9)
    for ours, key in [(m.ate_rmse_m, "rmse"), (m.ate_median_m, "median"), (m.ate_mean_m, "mean"),
                      (m.ate_max_m, "max")]:
        assert _rel(ours, ape.stats[key]) < 1e-9, (key, ours, ape.stats[key])
    np.testing.assert_allclose(m.detail.ape_errors_m, ape.np_arrays["error_array"], rtol=1e-9)
    # the estimate drifts: the numbers are not trivially zero
    assert m.rpe_median_pct > 1.0 and m.ate_rmse_m > 0.1
    assert m.n_matched == len(est)              # every estimate pose found its ground truth
    assert m.detail.rpe_pairs.shape == (m.rpe_n_segments, 2)
    # the all-pairs median equals evo_rpe --all_pairs and rests on many more pairs
    rpe_all = _run_evo(tmp, [_evo_bin("evo_rpe"), "tum", str(tmp / "gt.tum"), str(tmp / "est.tum"),
                             "--pose_relation", "point_distance_error_ratio", "--delta", "20", "--delta_unit", "m",
                             "--all_pairs"], "rpe_all.zip")
    assert _rel(m.rpe_all_pairs_median_pct, rpe_all.stats["median"]) < 1e-9
    assert m.rpe_all_pairs_n == len(rpe_all.np_arrays["error_array"]) > 10 * m.rpe_n_segments


def test_mono_sim3_equals_evo_cli(files):
    tmp = files
    gt = Trajectory.read_tum(tmp / "gt.tum")
    est = Trajectory.read_tum(tmp / "mono.tum")
    m = evaluate(est, gt, segment_m=20.0, mono=True, name="mono")
    ape = _run_evo(tmp, [_evo_bin("evo_ape"), "tum", str(tmp / "gt.tum"), str(tmp / "mono.tum"), "-as"], "apes.zip")
    rpe = _run_evo(tmp, [_evo_bin("evo_rpe"), "tum", str(tmp / "gt.tum"), str(tmp / "mono.tum"), "-as",
                         "--pose_relation", "point_distance_error_ratio", "--delta", "20", "--delta_unit", "m"],
                   "rpes.zip")
    assert m.alignment == "sim3"
    assert abs(m.scale * 0.37 * 1.03 - 1) < 0.05             # Umeyama recovers the missing scale
    assert _rel(m.ate_rmse_m, ape.stats["rmse"]) < 1e-9
    assert _rel(m.ate_median_m, ape.stats["median"]) < 1e-9
    assert _rel(m.rpe_median_pct, rpe.stats["median"]) < 1e-9
    assert _rel(m.rpe_rmse_pct, rpe.stats["rmse"]) < 1e-9
    # without scale correction the same trajectory is far worse
    se3 = evaluate(est, gt, segment_m=20.0, mono=False)
    assert se3.ate_rmse_m > 3 * m.ate_rmse_m


def test_segment_length_rule():
    assert segment_length(115.2, EvalConfig()) == 20.0
    assert segment_length(299.9, EvalConfig()) == 20.0
    assert segment_length(300.0, EvalConfig()) == 100.0
    assert segment_length(765.8) == 100.0
    assert segment_length(765.8, EvalConfig(rpe_segment_m=50)) == 50.0


def test_too_short_for_one_segment_gives_none_and_reason():
    gt = _curve(n=101)                     # 10 m
    m = evaluate(gt, gt, segment_m=20.0, name="short")
    assert m.rpe_median_pct is None and m.rpe_n_segments == 0
    assert "too short" in m.reason and "20 m" in m.reason
    assert m.ate_rmse_m == pytest.approx(0.0, abs=1e-9)   # ATE still computed
    none = evaluate(Trajectory(np.array([1.0]), np.eye(4)[None]), gt, segment_m=20.0)
    assert none.ate_rmse_m is None and none.rpe_median_pct is None and none.reason


def test_no_common_stamps_is_reported():
    gt = _curve(n=101)
    late = Trajectory(gt.stamps + 1000.0, gt.poses)
    m = evaluate(late, gt, segment_m=5.0)
    assert m.n_matched == 0 and m.ate_rmse_m is None and "associated" in m.reason


def test_exact_trajectory_has_zero_error_and_tables():
    gt = _curve()
    rows = evaluate_many({"slam": gt, "odometry": _drifting_estimate(gt)}, gt)   # auto: 20 m (< 300 m)
    assert [r.name for r in rows] == ["slam", "odometry"]
    assert rows[0].segment_m == 20.0
    assert rows[0].rpe_median_pct == pytest.approx(0.0, abs=1e-9)
    assert rows[0].ate_rmse_m == pytest.approx(0.0, abs=1e-9)
    md = metrics_table_markdown(rows)
    lines = md.splitlines()
    assert lines[0].startswith("| trajectory | RPE median % |")
    assert lines[2].startswith("| slam | 0.000 |")
    assert lines[3].startswith(f"| odometry | {rows[1].rpe_median_pct:.3f} |")
    data = json.loads(metrics_table_json(rows))
    assert data[1]["rpe_median_pct"] == rows[1].rpe_median_pct
    assert "detail" not in data[1]
    assert "detail" not in dataclasses.asdict(rows[1]) and rows[1].detail is not None   # plots only
    back = TrajectoryMetrics.from_dict(data[1])
    assert back.ate_rmse_m == rows[1].ate_rmse_m and back.detail is None
    # rows from dicts (as read back from metrics.json) render identically
    assert metrics_table_markdown(data) == md
