"""The batch run end to end on a tiny synthetic forest: every output a user relies on is there,
the baselines are computed side by side, and bad input fails without touching the output folder."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forestslam.config import load_config
from forestslam.paths import config_path
from forestslam.pipeline import run_sequence
from forestslam.datasets.synth import synthesize
from forestslam.datasets.trajectory import Trajectory


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    d = tmp_path_factory.mktemp("seq")
    res = synthesize(d, "tiny", 36, "straight", seed=2, scale=0.25, progress=False,
                     still_s=0.3, map_spacing=0.08, map_radius=8.0)
    return res["bag"]


@pytest.fixture(scope="module")
def run(tiny_bag, tmp_path_factory):
    """The tiny run, which also records its front end's output (`run --record`) beside its folder,
    with the BA-only comparison (`--compare ba`) and map views (`mapping.view_interval`)."""
    out = tmp_path_factory.mktemp("run")
    cfg = load_config(config_path("synthetic.yaml"), ["features.name=orb+bf", "features.max_keypoints=800",
                                                      "eval.compare_ba=true", "mapping.view_interval=4"])
    metrics = run_sequence(cfg, tiny_bag, out, progress=False, record=out.parent / "tiny.record.npz", overwrite=True)
    return out, metrics


def test_run_writes_every_output(run):
    out, metrics = run
    for name in ("config.yaml", "run.log", "trajectory_odometry.tum", "trajectory_ba.tum", "trajectory_slam.tum",
                 "trajectory_optimised.tum", "map.ply", "map_odometry.ply", "slam.bag", "metrics.json",
                 "report.html", "map_topdown.png"):
        assert (out / name).is_file(), name
    assert not list(out.glob(".*tmp*")), "temporary files left behind"
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["frames"] == metrics["frames"] == 36
    assert metrics["keyframes"] >= 2
    # frames between keyframes made map views too (mapping.view_interval), and the replay tests redo them
    assert metrics["map"]["stereo_clouds"]["keyframes"] == metrics["keyframes"]
    assert metrics["map"]["stereo_clouds"]["map_views"] > 0
    assert f"map fusion: {metrics['keyframes']} keyframes" in (out / "run.log").read_text()   # both maps' lines
    assert (out / "trajectory_odometry.tum").read_text().startswith("# frame: left_camera")
    t = metrics["timings"]       # the SLAM result (to the fused map) comes before evaluation and outputs
    assert 0 < t["slam_s"] < t["total_s"] and t["slam_fps"] > t["fps"] and t["map_fusion_ms"]["n"] == 1
    # the tracking span (a peer's frames/s) lies inside the SLAM span: after the startup, before the fusion
    assert t["startup_s"] > 0 and t["startup_s"] + t["tracking_s"] + t["map_fusion_ms"]["median"] / 1e3 < t["slam_s"]
    assert t["tracking_fps"] == pytest.approx(metrics["frames"] / t["tracking_s"]) and t["tracking_fps"] > t["slam_fps"]
    assert 100 < metrics["peak_rss_slam_mb"] <= metrics["peak_rss_mb"]     # memory to the SLAM result, and in all


def test_sequential_mode_gives_the_concurrent_runs_results_to_the_last_digit(run, tiny_bag, tmp_path):
    # the default run tracks in a process of its own; --sequential runs every stage in this one
    out, metrics = run
    assert "Tracking runs in its own process" in (out / "run.log").read_text()
    # orb+bf runs no network: LoopClosing matches in the run's process (a learned front end's in the tracker's)
    assert "matches for LoopClosing there" not in (out / "run.log").read_text()
    assert "frame 0: initialised" in (out / "run.log").read_text()        # the tracker's log reaches run.log
    cfg = load_config(config_path("synthetic.yaml"), ["features.name=orb+bf", "features.max_keypoints=800",
                                                      "eval.compare_ba=true", "mapping.view_interval=4",
                                                      "concurrent=false"])
    seq_metrics = run_sequence(cfg, tiny_bag, tmp_path / "seq", progress=False)
    for name in ("trajectory_odometry.tum", "trajectory_ba.tum", "trajectory_slam.tum", "map.ply",
                 "loop_diagnostics.json"):
        assert (tmp_path / "seq" / name).read_bytes() == (out / name).read_bytes(), name

    def local_ba(folder):                 # local_ba.csv without its time columns
        rows = [ln.split(",") for ln in (folder / "local_ba.csv").read_text().splitlines()]
        keep = [i for i, c in enumerate(rows[0]) if not c.endswith("_ms")]
        return [[r[i] for i in keep] for r in rows]

    assert local_ba(tmp_path / "seq") == local_ba(out)
    assert _without_timings(seq_metrics) == _without_timings(metrics)


def test_loop_closings_matches_come_from_the_tracking_process(tiny_bag, monkeypatch):
    """In a concurrent run LoopClosing matches through the tracking process (RemoteMatcher): the
    same matches as the front end gives here, asked while it tracks and after its last frame,
    and no network is loaded in the run's process for it. Its OpenMP threads sleep when idle
    (OMP_WAIT_POLICY=PASSIVE in its environment only)."""
    from forestslam.datasets.sequence import open_sequence
    from forestslam.pipeline import _make_frontend
    from forestslam.tracking_process import TrackingProcess

    cfg = load_config(config_path("synthetic.yaml"), ["features.name=orb+bf", "features.max_keypoints=800"])
    seq = open_sequence(tiny_bag, cfg.dataset)
    local = _make_frontend(cfg)
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    with TrackingProcess(cfg, tiny_bag, seq.calibration) as tracking:
        assert "OMP_WAIT_POLICY" not in os.environ
        remote = tracking.matcher()
        assert remote.descriptor_kind == local.descriptor_kind == "binary"
        keyframes, during = [], None
        for t in tracking:
            if t.result is not None and t.result.keyframe is not None:
                keyframes.append(t.result.keyframe.features)
            if len(keyframes) == 2 and during is None:
                during = remote.match(keyframes[0], keyframes[1])
                rss_during = remote.peak_rss_mb()
        after = remote.match(keyframes[0], keyframes[-1])
        # read while the child runs Python for certain (just after its start it may not have exec'd yet)
        child_env = Path(f"/proc/{tracking._proc.pid}/environ").read_bytes().split(b"\0")
        assert b"OMP_WAIT_POLICY=PASSIVE" in child_env
        assert tracking.matcher() is remote
        assert tracking.summary is not None
        assert remote.peak_rss_mb() >= rss_during > 100          # a peak, asked during and after tracking
        tracking.stop()                                          # no more matches wanted: it ends now
        assert not tracking._proc.is_alive()
        with pytest.raises(RuntimeError, match="tracking process ended"):
            remote.match(keyframes[0], keyframes[1])
    assert len(keyframes) >= 3 and len(during) > 50
    for got, (a, b) in ((during, (0, 1)), (after, (0, -1))):
        want = local.match(keyframes[a], keyframes[b])
        np.testing.assert_array_equal(got.idx0, want.idx0)
        np.testing.assert_array_equal(got.idx1, want.idx1)
        np.testing.assert_array_equal(got.confidence, want.confidence)


def test_the_run_ends_the_tracking_process_before_its_final_stages(tiny_bag, tmp_path, monkeypatch):
    """A concurrent run stops the tracking process once its last frame is in and LoopClosing has
    matched (`TrackingProcess.stop`), so its memory is back before the final optimisation, maps
    and evaluation: no tracking process is alive when they start."""
    import multiprocessing as mp

    from forestslam import pipeline
    from forestslam.tracking_process import TrackingProcess

    events = []
    stop, finish = TrackingProcess.stop, pipeline._finish

    def spy_stop(self):
        events.append(("stop", self._proc.is_alive()))
        stop(self)

    def spy_finish(*args, **kwargs):
        events.append(("finish", [p.name for p in mp.active_children()]))
        return finish(*args, **kwargs)

    monkeypatch.setattr(TrackingProcess, "stop", spy_stop)
    monkeypatch.setattr(pipeline, "_finish", spy_finish)
    cfg = load_config(config_path("synthetic.yaml"), ["features.name=orb+bf", "features.max_keypoints=800"])
    run_sequence(cfg, tiny_bag, tmp_path / "out", progress=False)
    assert events[:2] == [("stop", True), ("finish", [])]


def test_both_maps_are_fused_after_the_final_optimisation_in_the_runs_thread(tiny_bag, tmp_path, monkeypatch):
    """The final optimisation first, then the SLAM map and the odometry-only map one after the
    other in the run's thread (each outlier removal searches on every core; a thread beside the
    final optimisation cost more in Python's lock than it overlapped)."""
    import threading

    from backend import Backend
    from mapping.stage import MapFusion

    events = []
    accumulate, optimize = MapFusion.accumulate, Backend.optimize_global

    def spy_accumulate(self, poses):
        events.append(("fuse", threading.current_thread().name))
        return accumulate(self, poses)

    def spy_optimize(self, full_ba=None):
        if full_ba is None:                                      # the final one
            events.append(("final optimisation", threading.current_thread().name))
        return optimize(self, full_ba)

    monkeypatch.setattr(MapFusion, "accumulate", spy_accumulate)
    monkeypatch.setattr(Backend, "optimize_global", spy_optimize)
    cfg = load_config(config_path("synthetic.yaml"), ["features.name=orb+bf", "features.max_keypoints=800"])
    m = run_sequence(cfg, tiny_bag, tmp_path / "out", progress=False)
    assert events == [("final optimisation", "MainThread"), ("fuse", "MainThread"), ("fuse", "MainThread")]
    assert (tmp_path / "out" / "map.ply").is_file() and (tmp_path / "out" / "map_odometry.ply").is_file()
    assert m["map"]["slam_points"] > 0 and m["map"]["odometry_points"] > 0


def test_the_tracking_process_tracks_the_sequence_handed_to_it(tiny_bag):
    """The run's process opens the sequence and hands it over (`hand_over`): the tracking process
    reads those frames and does not index the bag again; without it, it opens the bag itself."""
    from forestslam.datasets.sequence import open_sequence
    from forestslam.tracking_process import TrackingProcess

    cfg = load_config(config_path("synthetic.yaml"), ["features.name=orb+bf"])
    first = load_config(config_path("synthetic.yaml"), ["features.name=orb+bf", "dataset.max_frames=5"])
    handed = open_sequence(tiny_bag, first.dataset)          # five frames where the tracker's config has 36
    with TrackingProcess(cfg, tiny_bag, handed.calibration) as tracking:
        tracking.hand_over(handed)
        stamps = [t.result.stamp for t in tracking]
    np.testing.assert_array_equal(stamps, handed.stamps)
    with TrackingProcess(cfg, tiny_bag, handed.calibration) as tracking:
        assert len(list(tracking)) == len(open_sequence(tiny_bag, cfg.dataset)) == 36


def test_the_tracking_process_keeps_freed_memory_for_the_next_block():
    """keep_freed_memory (called first in the tracking process): a 64 MB block freed and asked for
    again comes back without page faults; with glibc's defaults every such block is mapped afresh."""
    script = (
        "import ctypes, resource, sys\n"
        "libc = ctypes.CDLL('libc.so.6')\n"
        "libc.malloc.restype = ctypes.c_void_p\n"
        "libc.free.argtypes = [ctypes.c_void_p]\n"
        "libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]\n"
        "if sys.argv[1] == 'keep':\n"
        "    from forestslam.tracking_process import keep_freed_memory\n"
        "    assert keep_freed_memory()\n"
        "def faults(n=64 * 2**20):\n"
        "    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "    p = libc.malloc(n); libc.memset(p, 1, n); libc.free(p)\n"
        "    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0\n"
        "print(faults(), faults(), faults())\n")
    pages = 64 * 2**20 // os.sysconf("SC_PAGE_SIZE")
    default, keep = (list(map(int, subprocess.run([sys.executable, "-c", script, mode], capture_output=True, text=True,
                                                  check=True).stdout.split())) for mode in ("default", "keep"))
    thp = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    if not (thp.is_file() and "[always]" in thp.read_text()):     # else a block faults in 2 MB pages
        assert min(default) > pages // 2 and keep[0] > pages // 2    # each block mapped and faulted in again
    assert max(keep[1:]) < 100


def test_the_tracking_process_releases_the_free_memory_its_heap_holds():
    """MemoryRelease: the pages of a 200 MB block freed inside the kept heap (a block after it
    holds the heap's top) stay resident while the process has grown less than the slack since the
    release was made, and go back to the kernel once it has grown more."""
    script = (
        "import ctypes\n"
        "from forestslam.tracking_process import MemoryRelease, current_rss_mb, keep_freed_memory\n"
        "libc = ctypes.CDLL('libc.so.6')\n"
        "libc.malloc.restype = ctypes.c_void_p\n"
        "libc.free.argtypes = [ctypes.c_void_p]\n"
        "libc.memset.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_size_t]\n"
        "assert keep_freed_memory()\n"
        "above, below = MemoryRelease(256), MemoryRelease(128)\n"
        "n = 200 * 2**20\n"
        "big = libc.malloc(n); libc.memset(big, 1, n); top = libc.malloc(64); libc.free(big)\n"
        "kept = current_rss_mb(); a = above(); still = current_rss_mb(); b = below()\n"
        "print(kept, a, still, b, current_rss_mb(), below())\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.split()
    kept, still, after = float(out[0]), float(out[2]), float(out[4])
    assert (out[1], out[3], out[5]) == ("False", "True", "False")   # the second look: no growth since
    assert abs(still - kept) < 20          # under the slack nothing is given back
    assert kept - after > 150              # over it the freed block's pages are


def _killed_run_leaves_no_tracker(tiny_bag, tmp_path, before_kill: str) -> None:
    """Start a tracking process on `tiny_bag` from a script, take one frame, run `before_kill`
    (script lines), SIGKILL the script; the tracking process must be gone within 60 s."""
    import signal
    import time

    script = tmp_path / "killed.py"
    script.write_text(
        "import os, signal, struct, sys\n"
        "from forestslam.config import load_config\n"
        "from forestslam.paths import config_path\n"
        "from forestslam.datasets.sequence import open_sequence\n"
        "from forestslam.tracking_process import TrackingProcess\n"
        "if __name__ == '__main__':\n"          # the spawned child imports this file again
        "    cfg = load_config(config_path('synthetic.yaml'), ['features.name=orb+bf'])\n"
        "    bag = sys.argv[1]\n"
        "    tp = TrackingProcess(cfg, bag, open_sequence(bag, cfg.dataset).calibration).__enter__()\n"
        "    next(iter(tp))\n"                   # it tracks; nobody takes its frames from now on
        + before_kill +
        "    open(sys.argv[2], 'w').write(str(tp._proc.pid))\n"
        "    os.kill(os.getpid(), signal.SIGKILL)\n")
    pid_file, log_file = tmp_path / "child.pid", tmp_path / "killed.log"
    with open(log_file, "w") as log:      # not a pipe: the child would hold it open
        res = subprocess.run([sys.executable, str(script), str(tiny_bag), str(pid_file)], stdout=log, stderr=log,
                             timeout=300)
    assert res.returncode == -signal.SIGKILL, log_file.read_text()
    child = int(pid_file.read_text())
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            os.kill(child, 0)
        except ProcessLookupError:
            return
        time.sleep(0.5)
    os.kill(child, signal.SIGKILL)
    pytest.fail(f"the tracking process {child} outlived its killed run by 60 s")


def test_the_tracking_process_ends_when_the_run_is_killed(tiny_bag, tmp_path):
    """A run killed outright (SIGKILL: no chance to say so) leaves no tracking process behind,
    here while the tracker waits to hand over a frame."""
    _killed_run_leaves_no_tracker(tiny_bag, tmp_path, "")


def test_the_tracking_process_ends_when_the_run_is_killed_mid_message(tiny_bag, tmp_path):
    """A run killed while it sends the tracking process a request (half a message in the pipe, the
    tracker blocked reading the rest, which never comes) leaves no tracking process behind."""
    _killed_run_leaves_no_tracker(
        tiny_bag, tmp_path, "    os.write(tp._requests._writer.fileno(), struct.pack('!i', 1 << 20) + bytes(1000))\n")


def test_a_run_refused_after_a_long_hand_over_exits(tiny_bag, tmp_path):
    """Input refused after the sequence was handed over (an earlier run in --out), while the
    tracking process still loads: the run's process exits, although what it handed over (a long
    bag's index, here 8 MB) is more than the pipe holds and nobody will read the rest."""
    script = tmp_path / "refused.py"
    script.write_text(
        "import sys\n"
        "import numpy as np\n"
        "from forestslam.config import load_config\n"
        "from forestslam.paths import config_path\n"
        "from forestslam.datasets.sequence import open_sequence\n"
        "from forestslam.tracking_process import TrackingProcess\n"
        "if __name__ == '__main__':\n"
        "    cfg = load_config(config_path('synthetic.yaml'), ['features.name=orb+bf'])\n"
        "    bag = sys.argv[1]\n"
        "    with TrackingProcess(cfg, bag, open_sequence(bag, cfg.dataset).calibration) as tp:\n"
        "        tp.hand_over(np.zeros(8 * 2**20, np.uint8))\n"
        "        raise SystemExit(2)\n")
    log_file = tmp_path / "refused.log"
    with open(log_file, "w") as log:
        try:
            res = subprocess.run([sys.executable, str(script), str(tiny_bag)], stdout=log, stderr=log, timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail("the refused run did not exit within 120 s")
    assert res.returncode == 2, log_file.read_text()


def test_local_ba_is_written_per_keyframe(run):
    out, metrics = run
    lines = (out / "local_ba.csv").read_text().splitlines()
    cols = lines[0].split(",")
    rows = [dict(zip(cols, ln.split(","))) for ln in lines[1:]]
    assert len(rows) == metrics["keyframes"] == metrics["backend"]["keyframes"]
    assert [int(r["kf_id"]) for r in rows] == list(range(len(rows)))
    assert all(float(r["time_ms"]) > 0 for r in rows)
    assert sum(int(r["n_reobserved"]) for r in rows) > 0
    assert (out / "local_ba.png").stat().st_size > 1000
    assert "Local bundle adjustment per keyframe" in (out / "report.html").read_text()   # its caption


def test_three_trajectories_are_evaluated_and_accurate(run):
    out, metrics = run
    trajs = metrics["trajectories"]
    assert set(trajs) == {"odometry", "ba", "slam"}
    for name, m in trajs.items():
        # a 2.5 m straight drive: every estimate within a few centimetres of the ground truth
        assert m["n_matched"] == 36, name
        assert m["ate_rmse_m"] < 0.05, (name, m["ate_rmse_m"])
    est = Trajectory.read_tum(out / "trajectory_optimised.tum")
    assert len(est) == 36 and np.isfinite(est.poses).all()


def test_map_is_compared_with_the_ground_truth_scan(run):
    _, metrics = run
    ev = metrics["map"]["eval"]
    assert set(ev) == {"slam", "odometry"}
    for name, m in ev.items():
        assert m["n_map"] > 1000
        assert m["accuracy_median"] < 0.15, (name, m["accuracy_median"])
        # synth writes the scan's mesh beside it: the run scores point-to-mesh, the others beside it
        assert m["accuracy_method"] == "point_to_mesh"
        assert set(m["accuracy_by_method"]) == {"point_to_point", "point_to_plane", "point_to_mesh"}
        assert m["gt_spacing_m"] == pytest.approx(0.08, rel=0.2) and 0 < m["n_map_evaluated"] <= m["n_map"]


def _without_timings(m):
    if isinstance(m, dict):
        return {k: _without_timings(v) for k, v in m.items()
                if k not in ("timings", "peak_rss_mb", "peak_rss_slam_mb") and not k.endswith("_ms")}
    return m


def test_replay_of_the_record_gives_the_recording_runs_results(run, tmp_path):
    from forestslam.pipeline import replay_record

    out, metrics = run
    replayed = replay_record(out.parent / "tiny.record.npz", tmp_path / "replay", progress=False)
    for name in ("trajectory_odometry.tum", "trajectory_ba.tum", "trajectory_slam.tum", "trajectory_optimised.tum",
                 "map.ply", "map_odometry.ply", "slam.bag"):
        assert (tmp_path / "replay" / name).read_bytes() == (out / name).read_bytes(), name
    assert _without_timings(replayed) == _without_timings(metrics)
    assert replayed["frames"] == 36 and replayed["keyframes"] == metrics["keyframes"]


def test_ba_only_comparison_is_opt_in_and_leaves_the_slam_result_alone(run, tmp_path):
    from forestslam.pipeline import replay_record

    out, metrics = run
    m = replay_record(out.parent / "tiny.record.npz", tmp_path / "plain", overrides=["eval.compare_ba=false",
                                                                                     "mapping.enabled=false"],
                      progress=False)
    assert set(m["trajectories"]) == {"odometry", "slam"} and "backend_ba_only" not in m
    assert not (tmp_path / "plain" / "trajectory_ba.tum").exists()
    for name in ("trajectory_slam.tum", "trajectory_optimised.tum"):     # the second back end is independent
        assert (tmp_path / "plain" / name).read_bytes() == (out / name).read_bytes(), name
    assert "run with --compare ba" in (tmp_path / "plain" / "report.html").read_text()


def test_replay_changes_only_the_later_stages(run, tmp_path):
    from forestslam.errors import UserError
    from forestslam.pipeline import replay_record

    out, metrics = run
    rec = out.parent / "tiny.record.npz"
    m = replay_record(rec, tmp_path / "off", overrides=["loop.enabled=false", "mapping.enabled=false"], progress=False)
    assert set(m["trajectories"]) == {"odometry", "ba"} and "map" not in m
    assert (tmp_path / "off" / "trajectory_odometry.tum").read_bytes() == (out / "trajectory_odometry.tum").read_bytes()
    with pytest.raises(UserError, match="features.max_keypoints=5.*front end"):
        replay_record(rec, tmp_path / "no", overrides=["features.max_keypoints=5"], progress=False)
    assert not (tmp_path / "no").exists()
    with pytest.raises(UserError, match="mapping.source lidar reads the LiDAR sweeps from the bag"):
        replay_record(rec, tmp_path / "lidar", overrides=["mapping.source=lidar"], progress=False)
    assert not (tmp_path / "lidar").exists()


def test_a_record_outlives_a_setting_removed_since(run, tmp_path):
    import zipfile

    from forestslam.pipeline import replay_config
    from forestslam.record import Record

    out, _ = run
    old = tmp_path / "old.npz"
    with zipfile.ZipFile(out.parent / "tiny.record.npz") as zin, zipfile.ZipFile(old, "w") as zout:
        for name in zin.namelist():
            data = zin.read(name)
            if name == "header.json":
                h = json.loads(data)
                h["config"]["backend"]["retired_setting"] = 1
                data = json.dumps(h).encode()
            zout.writestr(name, data)
    cfg = replay_config(Record(old), None, ["backend.window_size=4"])
    assert cfg.backend.window_size == 4 and cfg.features.name == "orb+bf"


def test_a_file_that_is_not_a_record_of_this_version_is_one_line_and_exit_2(tmp_path):
    import zipfile

    old = tmp_path / "old.npz"
    with zipfile.ZipFile(old, "w") as z:
        z.writestr("header.json", json.dumps({"format": "forest-slam-record", "version": 0}))
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    for path, what in ((old, "version 0"), (other, "not a forest-slam record"), (tmp_path / "nope.npz", "not found")):
        r = subprocess.run([sys.executable, "-m", "forestslam.cli", "replay", str(path), "--out", str(tmp_path / "o")],
                           capture_output=True, text=True)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and what in lines[0] and str(path) in lines[0], r.stderr
    assert not (tmp_path / "o").exists()


def test_loop_off_gives_odometry_and_ba_only(tiny_bag, tmp_path):
    cfg = load_config(config_path("synthetic.yaml"),
                      ["features.name=orb+bf", "loop.enabled=false", "mapping.enabled=false"])
    metrics = run_sequence(cfg, tiny_bag, tmp_path, progress=False)
    assert set(metrics["trajectories"]) == {"odometry", "ba"}
    assert not (tmp_path / "trajectory_slam.tum").exists()
    assert "loop" not in metrics


def test_bad_input_fails_before_touching_the_output_folder(tiny_bag, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text('{"earlier": "run"}')
    (out / "config.yaml").write_text("name: earlier\n")
    broken = tmp_path / "broken.bag"
    broken.write_bytes(tiny_bag.read_bytes()[:5000])
    (tmp_path / "broken.calib.yaml").write_text(tiny_bag.with_suffix(".calib.yaml").read_text())
    r = subprocess.run([sys.executable, "-m", "forestslam.cli", "run", "--bag", str(broken), "--out", str(out),
                        "--features", "orb+bf", "-q"], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert "broken.bag" in r.stderr and "Traceback" not in r.stderr
    assert (out / "metrics.json").read_text() == '{"earlier": "run"}'
    assert (out / "config.yaml").read_text() == "name: earlier\n"
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "metrics.json"]


def test_refused_input_stops_the_tracking_process_started_before_the_check(tiny_bag, tmp_path):
    import multiprocessing as mp

    from forestslam.errors import UserError

    broken = tmp_path / "broken.bag"
    broken.write_bytes(tiny_bag.read_bytes()[:5000])
    (tmp_path / "broken.calib.yaml").write_text(tiny_bag.with_suffix(".calib.yaml").read_text())
    cfg = load_config(config_path("synthetic.yaml"), ["features.name=orb+bf"])
    assert cfg.concurrent
    with pytest.raises(UserError, match="broken.bag"):
        run_sequence(cfg, broken, tmp_path / "out", progress=False)
    assert not [p for p in mp.active_children() if p.name == "forest-slam-tracking"]
    assert not (tmp_path / "out").exists()


def test_cli_names_missing_bag_and_bad_override(tmp_path):
    r = subprocess.run([sys.executable, "-m", "forestslam.cli", "run", "--bag", str(tmp_path / "nope.bag"),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and "nope.bag" in r.stderr
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    r = subprocess.run([sys.executable, "-m", "forestslam.cli", "run", "--bag", str(bag), "--out", str(tmp_path / "o"),
                        "--set", "features.max_keypoints=lots"], capture_output=True, text=True)
    assert r.returncode == 2 and "features.max_keypoints" in r.stderr


def test_superpoint_superglue_runs_the_whole_run_path_on_official_layout_weights(tiny_bag, tmp_path):
    """The original system's front end, on random weights laid out as Magic Leap's files: the run
    completes and writes its outputs; tracking on random weights is meaningless and is not scored."""
    import torch
    from test_superglue import official_superglue_shapes, official_superpoint_shapes, random_state_dict

    weights = tmp_path / "weights"
    weights.mkdir()
    torch.save(random_state_dict(official_superpoint_shapes(), 1), weights / "superpoint_v1.pth")
    torch.save(random_state_dict(official_superglue_shapes(), 2), weights / "superglue_outdoor.pth")
    cfg = load_config(config_path("synthetic.yaml"),
                      ["features.name=superpoint+superglue", f"features.weights_dir={weights}",
                       "features.max_keypoints=256", "dataset.max_frames=6", "mapping.enabled=false",
                       "odometry.max_failed_fraction=1.0"])   # random weights: tracking health is not the point
    out = tmp_path / "run"
    metrics = run_sequence(cfg, tiny_bag, out, progress=False)
    assert metrics["features"] == "superpoint+superglue" and metrics["frames"] == 6
    assert (out / "trajectory_odometry.tum").is_file() and (out / "metrics.json").is_file()
    assert metrics["tracking"]["frames"] == 6


def test_missing_superpoint_weights_is_a_clear_error_before_anything_is_written(tiny_bag, tmp_path):
    r = subprocess.run([sys.executable, "-m", "forestslam.cli", "run", "--bag", str(tiny_bag), "--out",
                        str(tmp_path / "o"), "--features", "superpoint+superglue",
                        "--set", f"features.weights_dir={tmp_path / 'empty'}"],
                       capture_output=True, text=True,
                       env={**os.environ, "FORESTSLAM_WEIGHTS": str(tmp_path / "none"), "HOME": str(tmp_path)})
    assert r.returncode == 2, r.stderr
    assert "superpoint_v1.pth" in r.stderr and "non-commercial" in r.stderr
    assert not (tmp_path / "o").exists()
