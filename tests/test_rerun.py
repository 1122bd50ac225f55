"""`forest-slam run --rerun FILE.rrd`: the recording reads back with rerun's own reader and holds
the images, keypoints, trajectories, keyframes, loops, map and per-frame scalars; without the
option rerun is not imported."""

import subprocess
import sys

import pytest

from forestslam.cli import main
from forestslam.datasets.synth import synthesize


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("rr")
    res = synthesize(d / "seq", "r", frames=8, trajectory="loop", seed=3, scale=0.25, progress=False,
                     still_s=0.2, map_spacing=0.1, map_radius=8.0)
    rrd = d / "run" / "run.rrd"          # inside --out: written into the run's temporary folder, moved with it
    rc = main(["run", "--bag", str(res["bag"]), "--out", str(d / "run"), "--features", "orb+bf", "--rerun", str(rrd),
               "--set", "mapping.bag_format=mcap", "--compare", "ba", "--quiet"])
    assert rc == 0
    return d, rrd


def test_recording_holds_the_expected_entities(recorded):
    import rerun as rr

    d, rrd = recorded
    assert [p.name for p in rrd.parent.glob("*.rrd")] == ["run.rrd"] and not list(rrd.parent.glob(".*tmp*"))
    assert (rrd.parent / "metrics.json").is_file() and not list(d.glob(".run.partial-*"))
    reader = rr.chunk.RrdReader(rrd)
    assert len(reader.recordings()) == 1
    timelines: dict[str, set] = {}
    rows: dict[str, int] = {}
    scalars: dict[str, list] = {}
    for ch in reader.stream():
        p = ch.entity_path
        timelines.setdefault(p, set()).update(ch.timeline_names)
        rows[p] = rows.get(p, 0) + ch.num_rows
        if p.startswith("/stats/"):
            b = ch.to_record_batch().to_pydict()
            scalars.setdefault(p, []).extend(zip(b["frame"], [v[0] for v in b["Scalars:scalars"]]))
    expected = {"/world", "/world/camera", "/world/camera/image", "/world/camera/image/keypoints",
                "/world/trajectory/odometry", "/world/trajectory/ba", "/world/trajectory/slam",
                "/world/trajectory/ground_truth", "/world/keyframes/odometry", "/world/keyframes/slam",
                "/world/loops", "/world/map", "/stats/inliers", "/stats/matches", "/stats/keyframes",
                "/timings/track_ms", "/timings/rectify_ms", "/timings/local_ba_total_ms"}
    assert expected <= set(timelines), expected - set(timelines)
    for p in ("/world/camera", "/stats/inliers", "/timings/track_ms"):
        assert "frame" in timelines[p]
    # one image and one inlier count per frame of the 8, in frame order
    frames = [f for f, _ in sorted(scalars["/stats/inliers"])]
    assert frames == list(range(8))
    assert rows["/world/camera/image/keypoints"] == 8                  # keyframe features and flow tracks
    assert all(v >= 0 for _, v in scalars["/stats/inliers"])
    assert (d / "run" / "slam_bag" / "slam_bag.mcap").is_file()     # mapping.bag_format reaches the run


def test_rerun_is_not_imported_without_the_option():
    code = ("import sys; import forestslam.pipeline, forestslam.commands.run, forestslam.cli; "
            "forestslam.cli.build_parser(); print('rerun' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_rerun_file_must_end_in_rrd(tmp_path, capsys):
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    assert main(["run", "--bag", str(bag), "--out", str(tmp_path / "o"), "--rerun", str(tmp_path / "a.txt")]) == 2
    assert "ends in .rrd" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_rerun_without_a_file_needs_a_display(tmp_path, capsys, monkeypatch):
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert main(["run", "--bag", str(bag), "--out", str(tmp_path / "o"), "--rerun"]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(lines) == 1 and "no display" in lines[0] and "--rerun FILE.rrd" in lines[0], err
    assert not (tmp_path / "o").exists()


def test_rerun_without_a_file_streams_to_a_spawned_viewer(recorded, monkeypatch):
    import rerun as rr

    d, _ = recorded
    spawned = []
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.setattr(rr.RecordingStream, "spawn", lambda self, *a, **k: spawned.append(self))
    rc = main(["run", "--bag", str(d / "seq" / "r.bag"), "--out", str(d / "live"), "--features", "orb+bf",
               "--rerun", "--quiet"])
    assert rc == 0 and len(spawned) == 1
    assert (d / "live" / "metrics.json").is_file()
    assert [str(p.relative_to(d)) for p in d.rglob("*.rrd")] == ["run/run.rrd"]     # the file run's, no other
