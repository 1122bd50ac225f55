"""The LiDAR map end to end: `synth --lidar` writes VLP16-like sweeps, a run with
`mapping.source: lidar` (or a monocular run) builds its map from them, de-skewed with the
trajectory; a skewed sweep of a plane becomes flat; bad input is one line and exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from forestslam.cli import main
from forestslam.config import load_config
from forestslam.datasets.bagio import pointcloud2_msg
from forestslam.paths import config_path
from frontend.geometry import make_T
from mapping.config import MappingConfig

NOISE_M = 0.025          # the simulated VLP16's range noise (synth.lidar.LidarSpec)
FAST = ["features.name=orb+bf", "features.max_keypoints=800", "mapping.lidar_max_range_m=7.0"]


@pytest.fixture(scope="module")
def lidar_bag(tmp_path_factory):
    """24 frames (240x150, a 1.5 m straight drive) with the LiDAR; the scan reaches 8 m from the path."""
    from forestslam.datasets.synth import synthesize

    d = tmp_path_factory.mktemp("lidar")
    res = synthesize(d, "l", 24, "straight", seed=2, scale=0.25, progress=False, still_s=0.3,
                     map_spacing=0.05, map_radius=8.0, lidar=True)
    return Path(res["bag"]), res["meta"]


def _sweeps(bag: Path):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic == "/velodyne_points"]
        return [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns)]


def test_synth_lidar_sweeps_lie_on_the_scene_and_carry_their_times(lidar_bag):
    import open3d as o3d

    from forestslam.datasets.synth.lidar import SyntheticLidar
    from forestslam.datasets.synth.world import ForestWorld
    from mapping.lidar import scan_from_msg

    bag, meta = lidar_bag
    msgs = _sweeps(bag)
    assert len(msgs) == meta["lidar"]["sweeps"] == meta["messages"]["/velodyne_points"] == 23
    m = msgs[5]
    assert [f.name for f in m.fields] == ["x", "y", "z", "intensity", "ring", "time"] and m.header.frame_id == "velodyne"
    world = ForestWorld(24, "straight", 2, 0.25, still_s=0.3)
    lidar = SyntheticLidar(world, still_s=0.3)
    cal = yaml.safe_load(bag.with_suffix(".calib.yaml").read_text())["calibration"]
    np.testing.assert_allclose(cal["T_cam_lidar"], lidar.T_cam_lidar, atol=1e-12)
    scan = scan_from_msg(m)
    dt = scan.times - scan.stamp
    assert dt.min() >= 0 and 0.099 < dt.max() < 0.1 and len(np.unique(dt)) > 1500      # 0.2 deg columns
    assert np.isclose(scan.stamp, world.stamps[5])
    T = lidar.T_w_lidar(scan.times)                       # each point placed with its own pose
    pw = np.einsum("nab,nb->na", T[:, :3, :3], scan.points_l) + T[:, :3, 3]
    rc = world.scene.raycasting_scene()
    d = rc.compute_distance(o3d.core.Tensor(pw.astype(np.float32))).numpy()
    assert np.median(d) < NOISE_M and np.percentile(d, 90) < 2.5 * NOISE_M


def test_the_lidar_changes_nothing_else(tmp_path):
    """Without --lidar the sequence is what it was; with it, the same images, poses and
    calibration plus a topic and one key."""
    from forestslam.datasets.synth import synthesize

    a = synthesize(tmp_path / "a", "s", 4, "loop", seed=1, scale=0.25, progress=False, map_spacing=0.2,
                   map_radius=3.0)
    b = synthesize(tmp_path / "b", "s", 4, "loop", seed=1, scale=0.25, progress=False, map_spacing=0.2,
                   map_radius=3.0, lidar=True)
    for key in ("gt", "gt_cam", "gt_map"):
        assert Path(a[key]).read_bytes() == Path(b[key]).read_bytes(), key
    ca = yaml.safe_load(Path(a["calib"]).read_text())["calibration"]
    cb = yaml.safe_load(Path(b["calib"]).read_text())["calibration"]
    assert "T_cam_lidar" not in ca and cb.pop("T_cam_lidar") and ca == cb
    assert "lidar" not in a["meta"] and "/velodyne_points" not in a["meta"]["messages"]
    from rosbags.highlevel import AnyReader

    def messages(bag):
        with AnyReader([Path(bag)]) as r:
            return [(c.topic, t, bytes(raw)) for c, t, raw in r.messages() if c.topic != "/velodyne_points"]

    assert messages(a["bag"]) == messages(b["bag"])


def test_a_skewed_sweep_of_a_plane_becomes_flat():
    """A sensor pitching at 60 deg/s and driving at 3 m/s over flat ground: its sweep, put into the
    world with one pose, is bent by centimetres; with each point's own pose it is flat."""
    from scipy.spatial.transform import Rotation

    from mapping.lidar import deskew_scan, scan_from_msg

    def pose(t):
        R = Rotation.from_euler("y", 60.0 * t, degrees=True).as_matrix()
        return make_T(R, [3.0 * t, 0.0, 1.5])

    stamps = np.arange(-0.1, 0.3, 0.01)
    poses = np.stack([pose(t) for t in stamps])
    el = np.radians(np.linspace(-15, -3, 7))
    az = np.radians(np.arange(0, 360, 1.0))
    times = np.repeat(np.arange(len(az)) / (len(az) * 10.0), len(el))
    d = np.stack([np.outer(np.cos(az), np.cos(el)), np.outer(np.sin(az), np.cos(el)),
                  np.broadcast_to(np.sin(el), (len(az), len(el)))], -1).reshape(-1, 3)
    r = np.array([-pose(t)[2, 3] / (pose(t)[:3, :3] @ di)[2] for t, di in zip(times, d)])  # onto z = 0
    hit = (r > 0) & (r < 50.0)
    pts, times = d[hit] * r[hit, None], times[hit]
    fields = {"x": pts[:, 0].astype(np.float32), "y": pts[:, 1].astype(np.float32),
              "z": pts[:, 2].astype(np.float32), "t": np.round(times * 1e9).astype(np.uint32)}  # Ouster's ns
    scan = scan_from_msg(pointcloud2_msg(0.0, fields, "os_sensor"))
    cfg = MappingConfig(lidar_min_range_m=0.5, lidar_max_range_m=60.0)
    flat, _ = deskew_scan(scan, stamps, poses, np.eye(4), cfg)
    assert len(flat) == hit.sum() > 1500
    assert np.abs(flat[:, 2]).max() < 2e-3                  # float32 coordinates: millimetres
    scan.times[:] = scan.stamp                              # one pose for the whole sweep
    bent, _ = deskew_scan(scan, stamps, poses, np.eye(4), cfg)
    assert np.abs(bent[:, 2]).max() > 0.5 and np.percentile(np.abs(bent[:, 2]), 50) > 0.05


def test_lidar_registration_gives_a_scale_free_trajectory_its_metres(lidar_bag):
    from forestslam.datasets.sequence import open_sequence
    from mapping.lidar import scale_from_lidar, scan_from_msg

    bag, _ = lidar_bag
    seq = open_sequence(bag, load_config(config_path("synthetic.yaml")).dataset)
    gt = seq.ground_truth
    shrunk = gt.poses.copy()
    shrunk[:, :3, 3] = (shrunk[:, :3, 3] - shrunk[0, :3, 3]) / 7.0        # unit-free, 7 times too short
    res = scale_from_lidar((scan_from_msg(m) for m in seq.lidar_messages()), gt.stamps, shrunk,
                           seq.calibration.T_cam_lidar, MappingConfig(lidar_max_range_m=7.0))
    # ICP between sparse 16-ring sweeps comes out a few per cent short (the rings move with the sensor)
    assert res.pairs_used >= 10 and res.scale_median == pytest.approx(7.0, rel=0.06)
    moved = np.linalg.norm(res.poses[:, :3, 3] - res.poses[0, :3, 3], axis=1)
    truth = np.linalg.norm(gt.poses[:, :3, 3] - gt.poses[0, :3, 3], axis=1)
    assert np.abs(moved - truth).max() < 0.08 * truth.max()


@pytest.mark.parametrize("mode", ["stereo", "mono"])
def test_a_run_builds_its_map_from_the_lidar(lidar_bag, tmp_path, mode):
    from forestslam.pipeline import run_sequence

    bag, _ = lidar_bag
    over = FAST + (["mapping.source=lidar"] if mode == "stereo" else ["mode=mono"])
    metrics = run_sequence(load_config(config_path("synthetic.yaml"), over), bag, tmp_path / "run", progress=False)
    mp = metrics["map"]
    assert "skipped" not in mp and mp["source"] == "lidar" and mp["lidar"]["sweeps"] == 23
    assert (tmp_path / "run" / "map.ply").is_file()
    acc = mp["eval"]["slam" if mode == "stereo" else "odometry"]["accuracy_median"]
    if mode == "stereo":
        # the scan's sampling (5 cm) and the range noise, not the trajectory, set this
        assert acc < 2 * NOISE_M, acc
    else:
        assert mp["lidar_scale"]["odometry"]["pairs_used"] >= 10 and acc < 0.3, acc


def test_a_lidar_map_without_its_topic_or_extrinsic_is_one_line(lidar_bag, tmp_path, capsys):
    bag, _ = lidar_bag
    base = ["run", "--bag", bag, "--config", config_path("synthetic.yaml"), "--features", "orb+bf", "-q",
            "--set", "mapping.source=lidar"]
    code = main([str(a) for a in base + ["--out", tmp_path / "a", "--set", "dataset.lidar_topic=/ouster/points"]])
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if ": error: " in ln]
    assert code == 2 and len(line) == 1 and "/ouster/points" in line[0] and "dataset.lidar_topic" in line[0]
    cal = yaml.safe_load(bag.with_suffix(".calib.yaml").read_text())
    del cal["calibration"]["T_cam_lidar"]
    (tmp_path / "nolidar.yaml").write_text(yaml.safe_dump(cal))
    code = main([str(a) for a in base + ["--out", tmp_path / "b", "--calib", tmp_path / "nolidar.yaml"]])
    err = capsys.readouterr().err
    line = [ln for ln in err.splitlines() if ": error: " in ln]
    assert code == 2 and len(line) == 1 and "mapping.T_cam_lidar" in line[0], err
    assert "Traceback" not in err and not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    json.dumps(line)  # one printable line
