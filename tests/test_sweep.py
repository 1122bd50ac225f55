"""A grid of independent runs on a local Ray: results in one table, a failing task reported with its log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from forestslam.evaluation.trajectory import evaluate
from forestslam.sweep import (SweepTask, evaluate_task, results_rows, results_table_markdown, run_grid)
from forestslam.datasets.trajectory import Trajectory
from frontend.geometry import make_T


def _line(n: int, step: float, wobble: float) -> Trajectory:
    s = np.arange(n) * step
    P = [make_T(np.eye(3), np.array([x, wobble * np.sin(x / 3.0), 0.05 * np.cos(x / 5.0)])) for x in s]
    return Trajectory(100.0 + np.arange(n) * 0.1, np.stack(P), "body")


@pytest.fixture()
def grid(tmp_path: Path):
    gt = _line(300, 0.1, 1.0)                      # ~31 m
    a = _line(300, 0.102, 1.0)                    # 2 % long
    b = _line(300, 0.095, 1.1)
    gt.write_tum(tmp_path / "gt.tum")
    a.write_tum(tmp_path / "a.tum")
    b.write_tum(tmp_path / "b.tum")
    (tmp_path / "bad.tum").write_text("1.0 2.0 3.0\n")          # a broken file: that task raises
    tasks = [SweepTask(name=n, out_dir=str(tmp_path / "runs" / n), params={"est": n},
                       kwargs={"est": str(tmp_path / f"{n}.tum"), "gt": str(tmp_path / "gt.tum"), "segment_m": 5.0})
             for n in ("a", "bad", "b")]
    return tmp_path, tasks


def test_local_ray_grid_collects_results_and_reports_the_failure(grid):
    import ray

    tmp, tasks = grid
    try:
        results = run_grid(tasks, num_cpus=2, func=evaluate_task, gpus_per_task=0)
        assert not ray.is_initialized()          # the instance started by run_grid is shut down
    finally:
        ray.shutdown()
    assert [r.name for r in results] == ["a", "bad", "b"]
    assert [r.ok for r in results] == [True, False, True]
    for r in (results[0], results[2]):
        want = evaluate(Trajectory.read_tum(tmp / f"{r.name}.tum"), Trajectory.read_tum(tmp / "gt.tum"),
                        segment_m=5.0, name="estimate")
        got = r.metrics["trajectories"]["estimate"]
        assert got["rpe_median_pct"] == pytest.approx(want.rpe_median_pct, rel=1e-12)
        assert got["ate_rmse_m"] == pytest.approx(want.ate_rmse_m, rel=1e-12)
        assert got["rpe_median_pct"] > 0.5
        assert (Path(r.out_dir) / "metrics.json").is_file()          # each task writes its own folder
        assert "RPE median" in Path(r.log_path).read_text()          # and its own log
    bad = results[1]
    assert bad.error.startswith("TrajectoryError:") and "bad.tum:1" in bad.error
    assert Path(bad.log_path).is_file() and Path(bad.log_path).parent == tmp / "runs" / "bad"
    assert "Traceback" in bad.log_tail and "expected 8 numbers" in bad.log_tail

    rows = results_rows(results)
    assert rows[0]["estimate.rpe_median_pct"] == results[0].metrics["trajectories"]["estimate"]["rpe_median_pct"]
    md = results_table_markdown(results)
    assert md.splitlines()[0].startswith("| task | est | ok |")
    assert "FAILED bad: TrajectoryError" in md


def test_serial_mode_gives_the_same_table(grid):
    _, tasks = grid
    results = run_grid(tasks, func=evaluate_task, use_ray=False)
    assert [r.ok for r in results] == [True, False, True]
    assert "expected 8 numbers" in results[1].log_tail


def test_task_names_must_be_unique(tmp_path: Path):
    t = SweepTask(name="x", out_dir=str(tmp_path))
    with pytest.raises(ValueError, match="unique"):
        run_grid([t, t], use_ray=False)


# --- the study commands, with a stand-in pipeline (serial mode: the stand-in is patched in-process) ---
_DRIFT = {"orb+bf": 0.004, "aliked+lightglue": 0.0005}


@pytest.fixture(autouse=True)
def _no_peer_unless_asked(monkeypatch):
    """The stand-in bags are empty: no real ORB-SLAM3 on them, even where pyorbslam3 is installed."""
    from forestslam.peers import orbslam3

    monkeypatch.setattr(orbslam3, "available", lambda: "pyorbslam3 is not used by these tests")


def _fake_peer(monkeypatch) -> list:
    """ORB-SLAM3 'installed': a stand-in that writes a 1 % long trajectory (blur makes it worse)."""
    from forestslam.peers import orbslam3

    calls: list = []

    def run(bag, out, *, dataset=None, calibration=None, degradation=None, **kw):
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        k = (degradation or {}).get("blur_kernel", 0)
        _line(300, 0.1 * (1.01 + 0.001 * k), 1.0).write_tum(out / orbslam3.TRAJECTORY_FILE)
        _line(300, 0.1, 1.0).write_tum(out / orbslam3.GT_FILE)
        calls.append((Path(bag).name, k))
        return orbslam3.PeerResult(out / orbslam3.TRAJECTORY_FILE, None, out / orbslam3.GT_FILE, "trained here", 300,
                                   {}, 10.0, 30.0)

    monkeypatch.setattr(orbslam3, "available", lambda: None)
    monkeypatch.setattr(orbslam3, "run_orbslam3", run)
    return calls


def _fake_run_sequence(cfg, bag, out, *, progress=False, atomic=True, shares=None):
    """A pipeline stand-in: drift grows with blur, faster for ORB; SuperPoint+SuperGlue has no weights.
    `shares`: trajectory name -> its share of the drift (default: the odometry alone)."""
    from forestslam.errors import UserError

    if cfg.features.name == "superpoint+superglue":
        raise UserError("SuperPoint weights not found in /nowhere/superpoint_v1.pth")
    gt = _line(300, 0.1, 1.0)
    trajs = {}
    for name, share in (shares or {"odometry": 1.0}).items():
        k = 1.0 + share * _DRIFT[cfg.features.name] * (1 + cfg.degradation.blur_kernel) * (2 if "loop" in str(bag) else 1)
        trajs[name] = evaluate(_line(300, 0.1 * k, 1.0), gt, segment_m=5.0, name=name).to_dict()
    Path(out).mkdir(parents=True, exist_ok=True)
    return {"sequence": str(bag), "rpe_segment_m": 5.0, "trajectories": trajs}


_SHARE = {"odometry": 1.0, "ba": 0.5, "slam": 0.25}     # the whole system: BA and SLAM remove drift


def _fake_run_whole_system(cfg, bag, out, *, progress=False, atomic=True):
    return _fake_run_sequence(cfg, bag, out, progress=progress, atomic=atomic, shares=_SHARE)


def test_ablate_prints_table_5_4_layout(tmp_path, monkeypatch, capsys):
    import forestslam.pipeline
    from forestslam.cli import main

    monkeypatch.setattr(forestslam.pipeline, "run_sequence", _fake_run_whole_system)
    bag = tmp_path / "BotanicGarden_1018-00.bag"
    bag.write_bytes(b"")
    rc = main(["ablate", "--bag", str(bag), "--features", "orb+bf,superpoint+superglue,aliked+lightglue",
               "--blur", "0,10,20", "--out", str(tmp_path / "abl"), "--serial", "--no-match-pictures"])
    out = capsys.readouterr().out
    assert rc == 1                                   # one feature failed: reported, the others finished
    lines = out.splitlines()
    i = lines.index("| features | K=0 | K=10 | K=20 |")
    assert lines[i + 2].startswith("| orb+bf | ") and lines[i + 3] == "| superpoint+superglue | failed | failed | failed |"
    orb = [float(x) for x in lines[i + 2].strip("| ").split(" | ")[1:]]
    ali = [float(x) for x in lines[i + 4].strip("| ").split(" | ")[1:]]
    want = [evaluate(_line(300, 0.1 * (1 + 0.004 * (1 + b)), 1.0), _line(300, 0.1, 1.0), segment_m=5.0).rpe_median_pct
            for b in (0, 10, 20)]
    assert orb == pytest.approx(want, abs=6e-4)       # printed with 3 decimals
    assert orb[2] > orb[0] + 5 and ali[2] < 2.0         # the stand-in's ORB degrades with blur
    assert lines[i + 5] == "| orb+bf (published, 1018-00) | 3.304 | 17.984 | 58.302 |"
    assert "ATE RMSE m by motion-blur kernel size K" in out
    assert "FAILED BotanicGarden_1018-00/superpoint+superglue/K0: UserError: SuperPoint weights" in out
    assert (tmp_path / "abl" / "BotanicGarden_1018-00" / "orb+bf" / "blur20" / "task.log").is_file()
    assert (tmp_path / "abl" / "ablation.md").is_file() and (tmp_path / "abl" / "ablation.json").is_file()
    # the whole system: BA-only and full-SLAM tables, and one table with all three ATEs per cell
    assert "median RPE % by motion-blur kernel size K (ba trajectory)" in out
    assert "ATE RMSE m by motion-blur kernel size K (slam trajectory)" in out
    j = lines.index("| sequence | features | K=0 | K=10 | K=20 |")
    row = lines[j + 4].strip("| ").split(" | ")
    assert row[:2] == ["BotanicGarden_1018-00", "aliked+lightglue"]
    gt = _line(300, 0.1, 1.0)
    for cell, b in zip(row[2:], (0, 10, 20)):
        want = [evaluate(_line(300, 0.1 * (1 + s * 0.0005 * (1 + b)), 1.0), gt, segment_m=5.0).ate_rmse_m
                for s in _SHARE.values()]
        assert [float(x) for x in cell.split(" / ")] == pytest.approx(want, abs=6e-5)
    assert lines[j + 3].endswith("| — / — / — | — / — / — | — / — / — |")     # superpoint+superglue failed


def test_leaderboard_puts_published_rows_beside_real_sequences(tmp_path, monkeypatch, capsys):
    import forestslam.pipeline
    from forestslam.cli import main

    monkeypatch.setattr(forestslam.pipeline, "run_sequence", _fake_run_sequence)
    bags = tmp_path / "bags"
    bags.mkdir()
    for n in ("BotanicGarden_1018_00.bag", "forest_loop.bag", "notes.txt"):
        (bags / n).write_bytes(b"")
    rc = main(["leaderboard", "--bags", str(bags), "--out", str(tmp_path / "lb"), "--serial",
               "--set", "features.name=orb+bf"])
    out = capsys.readouterr().out
    assert rc == 0
    lines = out.splitlines()
    h = next(k for k, line in enumerate(lines) if line.startswith("| sequence | path m | segment m | ours odometry |"))
    assert "Forest SLAM stereo (SP+SG, odometry only)" in lines[h] and "VINS-Mono" in lines[h]
    real, synth, avg, avg_bg = lines[h + 2], lines[h + 3], lines[h + 4], lines[h + 5]
    length = _line(300, 0.1, 1.0).path_length()
    assert real.startswith(f"| BotanicGarden_1018_00 (1018-00) | {length:.1f} | 5 | ")
    assert real.endswith("| 0.823 | 5.823 | 5.220 | 4.118 | 3.859 |")
    assert synth.startswith("| forest_loop | ") and synth.endswith("|  |  |  |  |  |")
    ours = [float(row.split(" | ")[3]) for row in (real, synth)]
    assert ours[1] > ours[0] > 0
    assert avg.startswith("| average (2) |  |  | ") and avg.endswith("|  |  |  |  |  |")
    assert float(avg.split(" | ")[3]) == pytest.approx(np.mean(ours), abs=1.1e-3)
    # the comparable average: ours and the published ones over the same (real) sequences
    assert avg_bg == f"| average (1 BotanicGarden) |  |  | {ours[0]:.3f} | 0.823 | 5.823 | 5.220 | 4.118 | 3.859 |"
    assert "ATE RMSE m" in out and (tmp_path / "lb" / "leaderboard.json").is_file()



def _fake_synthesize(out_dir, name, frames, trajectory="loop", seed=0, scale=0.5, blur=0, exposure_jitter=0.0,
                     progress=True, *, sway=0.0, workers=1, **_):
    """A renderer stand-in: an empty bag and the metadata of the conditions it was asked for."""
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.bag").write_bytes(b"")
    meta = {"frames": frames, "seed": seed, "scale": scale, "exposure_jitter": exposure_jitter, "sway": sway}
    (out / f"{name}.meta.json").write_text(json.dumps(meta))
    return {"meta": meta}


def _fake_run_conditions(cfg, bag, out, *, progress=False, atomic=True):
    """A pipeline stand-in whose drift grows with the sequence's exposure jitter and sway (its meta.json)."""
    import json

    meta = json.loads(Path(bag).with_suffix(".meta.json").read_text())
    gt = _line(300, 0.1, 1.0)
    k = 1.0 + 0.002 * (1 + 10 * meta["exposure_jitter"] + 10 * meta["sway"] + 0.1 * meta["seed"])
    m = {name: evaluate(_line(300, 0.1 * (1 + f * (k - 1)), 1.0), gt, segment_m=5.0, name=name).to_dict()
         for name, f in (("odometry", 1.0), ("slam", 0.5))}
    Path(out).mkdir(parents=True, exist_ok=True)
    return {"sequence": str(bag), "rpe_segment_m": 5.0, "trajectories": m}


def test_ablate_renders_the_forest_conditions_and_tables_them_by_seed_means(tmp_path, monkeypatch, capsys):
    import forestslam.datasets.synth
    import forestslam.pipeline
    from forestslam.cli import main

    monkeypatch.setattr(forestslam.pipeline, "run_sequence", _fake_run_conditions)
    monkeypatch.setattr(forestslam.datasets.synth, "synthesize", _fake_synthesize)
    data = tmp_path / "loops"
    rc = main(["ablate", "--conditions", "sharp,exposure,sway,both", "--seeds", "4,5", "--frames", "6",
               "--scale", "0.25", "--features", "orb+bf", "--blur", "0,4", "--data", str(data),
               "--out", str(tmp_path / "abl"), "--serial", "--no-match-pictures"])
    out = capsys.readouterr().out
    assert rc == 0
    metas = {p.stem.split(".")[0]: __import__("json").loads(p.read_text()) for p in data.glob("*.meta.json")}
    assert len(metas) == 8
    assert metas["sharp-s4"]["exposure_jitter"] == 0 and metas["sharp-s4"]["sway"] == 0
    assert metas["exposure-s5"]["exposure_jitter"] == 0.2 and metas["exposure-s5"]["sway"] == 0
    assert metas["sway-s4"]["sway"] == 0.3 and metas["both-s5"] == {**metas["both-s5"], "exposure_jitter": 0.2,
                                                                      "sway": 0.3}
    lines = out.splitlines()
    for k in (0, 4):
        i = lines.index(f"forest conditions, motion blur K={k}: mean over seeds (worst seed)")
        assert lines[i + 2] == "| condition | features | odometry ATE m | slam ATE m | slam RPE % | seeds ok |"
        rows = lines[i + 4:i + 8]
        assert [r.split(" | ")[0] for r in rows] == ["| sharp", "| exposure", "| sway", "| both"]
        assert all(r.endswith("| 2/2 |") for r in rows)
        ate = [float(r.split(" | ")[2].split()[0]) for r in rows]
        assert ate[0] < ate[1] < ate[3] and ate[0] < ate[2] < ate[3]
    # a second study reuses the rendered loops
    monkeypatch.setattr(forestslam.datasets.synth, "synthesize", None)
    assert main(["ablate", "--conditions", "both", "--seeds", "4", "--features", "orb+bf", "--blur", "0",
                 "--data", str(data), "--out", str(tmp_path / "abl2"), "--serial", "--no-match-pictures"]) == 0
    assert main(["ablate", "--conditions", "windy", "--out", str(tmp_path / "abl3"), "--serial"]) == 2


def test_bench_pipeline_has_a_row_per_condition_and_seed(tmp_path, monkeypatch, capsys):
    """tools/bench_pipeline.py --conditions: one sequence per (condition, seed), rendered with the
    condition's synth flags, a row each, and the mean ATE per condition (stand-ins for synth and run)."""
    import importlib.util
    import json
    import sys

    tool = Path(__file__).parents[1] / "tools" / "bench_pipeline.py"
    spec = importlib.util.spec_from_file_location("bench_pipeline", tool)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    calls = []

    def fake_run(cmd, check=True, **_):
        calls.append(cmd)
        args = dict(zip(cmd, cmd[1:]))
        if "synth" in cmd:
            (Path(args["--out"]) / f"{args['--name']}.meta.json").write_text(json.dumps({"fps": 10.0}))
        else:
            out = Path(args["--out"])
            out.mkdir(parents=True)
            ate = 0.01 if "sharp" in args["--bag"] else 0.02
            traj = {k: {"ate_rmse_m": ate * f} for k, f in (("odometry", 2), ("ba", 1), ("slam", 1))}
            (out / "metrics.json").write_text(json.dumps({"frames": 6, "keyframes": 2, "timings": {"fps": 1.0},
                                                          "trajectories": traj, "loop": {"accepted": 0}}))

    monkeypatch.setattr(bench.subprocess, "run", fake_run)
    monkeypatch.setattr(sys, "argv", ["bench_pipeline.py", "--frames", "6", "--scales", "0.25", "--features", "orb+bf",
                                      "--conditions", "sharp", "both", "--seeds", "1", "2",
                                      "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r")])
    assert bench.main() == 0
    out = capsys.readouterr().out.splitlines()
    synth = [c for c in calls if "synth" in c]
    assert len(synth) == 4 and len(calls) == 8
    both = [c for c in synth if "-both" in c[c.index("--name") + 1]]
    assert all(c[c.index("--sway") + 1] == "0.3" and c[c.index("--exposure-jitter") + 1] == "0.2" for c in both)
    assert all("--sway" not in c for c in synth if c not in both)
    rows = [r for r in out if r.startswith("| loop6-")]
    assert len(rows) == 4 and {r.split(" | ")[1:3] == ["both", "2"] for r in rows} == {True, False}
    assert "| sharp | orb+bf | 2 | 0.0200 | 0.0100 | 0.0100 |" in out
    assert "| both | orb+bf | 2 | 0.0400 | 0.0200 | 0.0200 |" in out


def test_bench_pipeline_repeat_shows_the_median_round_and_the_range(tmp_path, monkeypatch, capsys):
    """--repeat 3: every row runs three times, round after round, and the table shows the run with
    the median SLAM frames/s (its ATE beside it) and the range over the rounds."""
    import importlib.util
    import json
    import sys

    tool = Path(__file__).parents[1] / "tools" / "bench_pipeline.py"
    spec = importlib.util.spec_from_file_location("bench_pipeline", tool)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    fps = iter([3.0, 30.0, 1.0, 10.0, 2.0, 20.0])          # rounds of (orb+bf, aliked+lightglue)
    order = []

    def fake_run(cmd, check=True, **_):
        args = dict(zip(cmd, cmd[1:]))
        if "synth" in cmd:
            (Path(args["--out"]) / f"{args['--name']}.meta.json").write_text(json.dumps({"fps": 10.0}))
            return
        out = Path(args["--out"])
        out.mkdir(parents=True)
        order.append(args["--features"])
        f = next(fps)
        (out / "metrics.json").write_text(json.dumps({
            "frames": 6, "keyframes": 2, "timings": {"fps": 1.0, "slam_fps": f},
            "trajectories": {"slam": {"ate_rmse_m": f / 1000}}, "loop": {"accepted": 0}}))

    monkeypatch.setattr(bench.subprocess, "run", fake_run)
    monkeypatch.setattr(sys, "argv", ["bench_pipeline.py", "--frames", "6", "--scales", "0.25", "--repeat", "3",
                                      "--features", "orb+bf", "aliked+lightglue",
                                      "--data", str(tmp_path / "d"), "--out", str(tmp_path / "r")])
    assert bench.main() == 0
    assert order == ["orb+bf", "aliked+lightglue"] * 3
    lines = capsys.readouterr().out.splitlines()
    assert "SLAM frames/s range" in lines[0]
    rows = {r.split(" | ")[3]: r for r in lines if r.startswith("| loop6-")}
    assert " | 2.00 | 1.00-3.00 | " in rows["orb+bf"] and " | 0.0020 | " in rows["orb+bf"]
    assert " | 20.00 | 10.00-30.00 | " in rows["aliked+lightglue"] and " | 0.0200 | " in rows["aliked+lightglue"]


def test_leaderboard_and_ablation_get_an_orbslam3_row_where_pyorbslam3_is_installed(tmp_path, monkeypatch, capsys):
    import forestslam.pipeline
    from forestslam.cli import main

    monkeypatch.setattr(forestslam.pipeline, "run_sequence", _fake_run_sequence)
    calls = _fake_peer(monkeypatch)
    bags = tmp_path / "bags"
    bags.mkdir()
    (bags / "forest_loop.bag").write_bytes(b"")
    assert main(["leaderboard", "--bags", str(bags), "--out", str(tmp_path / "lb"), "--serial",
                 "--set", "features.name=orb+bf"]) == 0
    lines = capsys.readouterr().out.splitlines()
    h = next(k for k, line in enumerate(lines) if line.startswith("| sequence | path m | segment m |"))
    assert lines[h].endswith("| ours odometry | ORB-SLAM3 stereo (pyorbslam3) |")
    want = evaluate(_line(300, 0.101, 1.0), _line(300, 0.1, 1.0), segment_m=5.0).rpe_median_pct
    assert float(lines[h + 2].strip("| ").split(" | ")[-1]) == pytest.approx(want, abs=6e-4)
    assert calls == [("forest_loop.bag", 0)]

    bag = tmp_path / "seq.bag"
    bag.write_bytes(b"")
    assert main(["ablate", "--bag", str(bag), "--features", "orb+bf,aliked+lightglue", "--blur", "0,10",
                 "--out", str(tmp_path / "abl"), "--serial", "--no-match-pictures"]) == 0
    lines = capsys.readouterr().out.splitlines()
    i = lines.index("| features | K=0 | K=10 |")
    assert lines[i + 2].startswith("| orb+bf | ") and lines[i + 3].startswith("| aliked+lightglue | ")
    row = lines[i + 4].strip("| ").split(" | ")
    assert row[0] == "ORB-SLAM3 stereo (pyorbslam3)" and float(row[2]) > float(row[1])   # the blur reached it
    assert calls[1:] == [("seq.bag", 0), ("seq.bag", 10)]                  # once per blur, not per features
    assert main(["ablate", "--bag", str(bag), "--features", "orb+bf", "--blur", "0", "--out", str(tmp_path / "ab2"),
                 "--serial", "--no-match-pictures", "--no-peers"]) == 0
    assert "ORB-SLAM3" not in capsys.readouterr().out and len(calls) == 3
