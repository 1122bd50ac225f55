"""Synthetic forest: same seed same bytes (one render process or two), BotanicGarden bag layout, self-consistent ground truth
(scan points land at the ray-cast depth of the rendered frames), textured images, revisits."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pytest

from forestslam.datasets.calibration import StereoCalibration
from forestslam.config import load_config
from forestslam.datasets.synth import ForestWorld, synthesize
from forestslam.datasets.synth.path import RobotPath
from forestslam.datasets.trajectory import Trajectory
from frontend.geometry import inv_T, make_T, pose_error, transform_points

# a tiny sequence: 240x150, 8 frames, moving from the third frame on
ARGS = dict(frames=8, trajectory="loop", seed=3, scale=0.25)
OPTS = dict(still_s=0.2, map_spacing=0.1, map_radius=8.0, progress=False)
FILES = ("bag", "gt", "gt_cam", "calib", "gt_map", "gt_mesh", "meta_file")


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    a = synthesize(tmp_path_factory.mktemp("a"), "forest", **ARGS, **OPTS)
    b = synthesize(tmp_path_factory.mktemp("b"), "forest", **ARGS, **OPTS, workers=2)   # two render processes
    return a, b


@pytest.fixture(scope="module")
def world():
    return ForestWorld(ARGS["frames"], ARGS["trajectory"], ARGS["seed"], ARGS["scale"], still_s=OPTS["still_s"])


def _calib(res) -> StereoCalibration:
    return StereoCalibration.from_config(load_config(calibration=res["calib"]).calibration)


def _read_bag(path):
    from rosbags.highlevel import AnyReader

    from forestslam.datasets.bagio import decode_image, header_stamp_s, pose_from_msg

    out: dict[str, list] = {}
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype.endswith("Image"):
                item = (header_stamp_s(msg.header), msg.encoding, decode_image(msg, conn.topic))
            else:
                item = (header_stamp_s(msg.header), pose_from_msg(msg))
            out.setdefault(conn.topic, []).append(item)
    return types, out


def test_same_seed_gives_the_same_bytes(runs):
    a, b = runs
    for key in FILES:
        assert a[key].stat().st_size > 0
        assert _sha(a[key]) == _sha(b[key]), key


def test_bag_has_the_botanic_garden_layout_and_holds_the_rendered_frames(runs, world):
    res = runs[0]
    types, msgs = _read_bag(res["bag"])
    left, right, gt = "/dalsa_rgb/left/image_raw", "/dalsa_rgb/right/image_raw", "/gt_poses"
    assert types == {left: "sensor_msgs/msg/Image", right: "sensor_msgs/msg/Image",
                     gt: "geometry_msgs/msg/PoseStamped"}
    n = ARGS["frames"]
    assert len(msgs[left]) == len(msgs[right]) == n
    assert len(msgs[gt]) == 2 * n - 1                     # ground truth at twice the image rate
    stamps = np.array([m[0] for m in msgs[left]])
    np.testing.assert_allclose(stamps, 1000.0 + 0.1 * np.arange(n), atol=1e-9)
    np.testing.assert_allclose([m[0] for m in msgs[right]], stamps, atol=1e-9)
    assert {m[1] for m in msgs[left] + msgs[right]} == {"rgb8"}
    assert msgs[left][0][2].shape == (150, 240, 3)
    # every second pose is at an image stamp and equals the body ground truth there
    body = Trajectory.read_tum(res["gt"])
    for k in range(n):
        t, T = msgs[gt][2 * k]
        assert abs(t - body.stamps[k]) < 1e-9
        dt, dr = pose_error(T, body.poses[k])
        assert dt < 1e-6 and dr < 1e-4
    # the bag holds exactly what the world renders (so a rebuilt world can serve as ground truth)
    for i in (0, n - 1):
        L, R = world.render(i)
        assert np.array_equal(msgs[left][i][2], L)
        assert np.array_equal(msgs[right][i][2], R)


def test_camera_ground_truth_is_body_ground_truth_times_T_body_cam(runs):
    res = runs[0]
    body = Trajectory.read_tum(res["gt"])
    cam = Trajectory.read_tum(res["gt_cam"])
    assert body.frame == "body" and cam.frame == "left_camera"
    calib = _calib(res)
    np.testing.assert_allclose(cam.stamps, body.stamps)
    for Tb, Tc in zip(body.poses, cam.poses):
        dt, dr = pose_error(Tb @ calib.T_body_cam, Tc)
        assert dt < 1e-6 and dr < 1e-4
    meta = json.loads(res["meta_file"].read_text())
    assert meta["frames"] == ARGS["frames"] and meta["seed"] == ARGS["seed"] and meta["trajectory"] == "loop"
    assert meta["image_size"] == [240, 150] and calib.image_size == (240, 150)
    assert abs(meta["path_length_m"] - body.path_length()) < 1e-3
    assert meta["path_length_m"] > 0.02                                  # it starts to move
    # a stationary start, then ~1 m/s at most
    steps = np.linalg.norm(np.diff(body.positions, axis=0), axis=1)
    assert steps[0] == 0.0 and steps.max() < 0.1 + 1e-6


def _sample_bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    d = np.where(np.isfinite(img), img, 1e4).astype(np.float32)
    m = uv.astype(np.float32).reshape(1, -1, 2)
    return cv2.remap(d, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1)


def _depth_agreement(points_w, T_w_c, K, dist, depth):
    """(share of in-view points that are visible, median |render depth - z| of those, share of
    in-view points within 2 cm)."""
    h, w = depth.shape
    pc = transform_points(inv_T(T_w_c), points_w)
    pc = pc[(pc[:, 2] > 0.5) & (pc[:, 2] < 12.0)]
    uv, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), K, dist)
    uv = uv.reshape(-1, 2)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    err = _sample_bilinear(depth, uv[inside]) - pc[inside, 2]
    visible = err > -0.05                       # nothing in front of the point
    assert inside.sum() > 500
    return visible.mean(), float(np.median(np.abs(err[visible]))), float(np.mean(np.abs(err) < 0.02))


def test_scan_points_land_at_the_ray_cast_depth_of_the_frames(runs, world):
    import open3d as o3d

    res = runs[0]
    pcd = o3d.io.read_point_cloud(str(res["gt_map"]))
    pts = np.asarray(pcd.points)
    assert len(pts) > 10_000 and pcd.has_colors()
    calib = _calib(res)
    cam = Trajectory.read_tum(res["gt_cam"])
    for i in (0, ARGS["frames"] - 1):
        for name, pin, T_w_c in (("left", calib.left, cam.poses[i]),
                                 ("right", calib.right, cam.poses[i] @ calib.T_left_right)):
            depth = world.depth(i, name)
            vis, med, close = _depth_agreement(pts, T_w_c, pin.K, pin.dist, depth)
            assert vis > 0.25, (i, name, vis)
            assert med < 0.005, (i, name, med)
            # the check can fail: 5 cm off in the pose, and most points no longer agree
            _, med_off, close_off = _depth_agreement(pts, T_w_c @ make_T(np.eye(3), [0.05, 0.0, 0.0]),
                                                     pin.K, pin.dist, depth)
            assert close_off < 0.6 * close and med_off > 2 * med, (i, name, close, close_off)


def test_mesh_holds_the_scan_and_what_the_cameras_see(runs, world):
    import open3d as o3d

    res = runs[0]
    mesh = o3d.io.read_triangle_mesh(str(res["gt_mesh"]))
    assert len(mesh.triangles) > 1000 and res["meta"]["gt_map"]["mesh_triangles"] == len(mesh.triangles)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    pts = np.asarray(o3d.io.read_point_cloud(str(res["gt_map"])).points)
    d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.percentile(d, 99.9) < 1e-3, np.percentile(d, 99.9)      # every scan point lies on the mesh
    # the mesh is the rendered geometry: its ray-cast depth is the renderer's (near the path)
    cam = world.calibration.left
    T = world.T_w_cam(0)
    v, u = np.mgrid[0:cam.height:5, 0:cam.width:5]
    rays_c = np.stack([(u.ravel() - cam.K[0, 2]) / cam.K[0, 0], (v.ravel() - cam.K[1, 2]) / cam.K[1, 1],
                       np.ones(u.size)], axis=1)
    want = world.ray_depth(T, rays_c)
    rays = np.concatenate([np.broadcast_to(T[:3, 3], rays_c.shape), rays_c @ T[:3, :3].T], axis=1)
    got = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
    near = want < 6.0
    assert near.sum() > 200 and np.allclose(got[near], want[near], atol=1e-3)
    # a different world's mesh does not hold this scan
    other = ForestWorld(ARGS["frames"], ARGS["trajectory"], ARGS["seed"] + 1, ARGS["scale"])
    V, F, _ = other.ground_truth_mesh(OPTS["map_radius"])
    s2 = o3d.t.geometry.RaycastingScene()
    s2.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    assert np.median(s2.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()) > 0.01


def test_images_are_textured_everywhere_but_the_sky(world):
    L, R = world.render(5)
    for img in (L, R):
        g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        kps = cv2.ORB_create(nfeatures=1000, edgeThreshold=8, patchSize=15).detect(g, None)
        assert len(kps) > 300
        cells = {(int(k.pt[0] * 4 / g.shape[1]), int(k.pt[1] * 4 / g.shape[0])) for k in kps}
        assert len(cells) >= 13                                           # of 16
        blocks = g[: g.shape[0] // 10 * 10, :].reshape(g.shape[0] // 10, 10, -1, 10).std(axis=(1, 3))
        depth = world.depth(5)
        sky = ~np.isfinite(depth[: blocks.shape[0] * 10]).reshape(blocks.shape[0], 10, -1, 10).any(axis=(1, 3))
        flat = (blocks < 2.0) & ~sky
        assert flat.mean() < 0.05
    assert not np.array_equal(world.render(0)[0], L)                     # the camera moved


def test_nothing_stands_in_the_corridor_and_the_camera_rides_at_1_3_m(world):
    from scipy.spatial import cKDTree

    scene = world.scene
    path = cKDTree(world.path.samples(0.05))
    obj_v = np.unique(scene.faces[scene.material != 0].ravel())
    V = scene.vertices[obj_v]
    low = V[:, 2] < scene.ground_height(V[:, 0], V[:, 1]) + 3.0
    assert path.query(V[low, :2])[0].min() > 1.0
    cam = world.T_w_left[:, :3, 3]
    height = cam[:, 2] - scene.ground_height(cam[:, 0], cam[:, 1])
    assert np.all((height > 1.1) & (height < 1.5))


def test_loop_and_figure8_revisit_their_places():
    rng = np.random.default_rng(0)
    loop = RobotPath.make("loop", 60.0, rng)
    (rv,) = loop.revisits
    assert rv.kind == "retraverse" and rv.b[0] == pytest.approx(loop.circuit)
    s = np.linspace(*rv.a, 50)
    np.testing.assert_allclose(loop.xy(s), loop.xy(s + loop.circuit), atol=1e-6)
    dyaw = np.angle(np.exp(1j * (loop.heading(s) - loop.heading(s + loop.circuit))))
    assert np.abs(dyaw).max() < 1e-6
    assert np.linalg.norm(loop.xy(np.array([0.5 * loop.circuit]))) > 10.0   # it does go somewhere

    f8 = RobotPath.make("figure8", 60.0, rng)
    cross = [r for r in f8.revisits if r.kind == "crossing"]
    assert len(cross) == 1
    s1, s2 = np.mean(cross[0].a), np.mean(cross[0].b)
    assert s2 - s1 > 20.0
    np.testing.assert_allclose(f8.xy(np.array([s1])), f8.xy(np.array([s2])), atol=1e-3)
    dyaw = np.degrees(np.angle(np.exp(1j * (f8.heading(np.array([s1])) - f8.heading(np.array([s2]))))))
    assert 80.0 < abs(dyaw[0]) < 100.0

    # frame ranges of a longer world (no rendering needed): the re-traversal sees the start again
    w = ForestWorld(400, "loop", seed=1, scale=0.25)
    (r,) = w.revisit_ranges()
    a = w.T_w_left[r["a"][0]:r["a"][1] + 1]
    b = w.T_w_left[r["b"][0]:r["b"][1] + 1]
    near = np.linalg.norm(b[:, None, :3, 3] - a[None, :, :3, 3], axis=2).min(axis=1)
    assert r["a"][0] == 0 and r["b"][1] == 399 and near.max() < 0.06


def test_synth_refuses_to_overwrite_a_sequence_unless_asked(tmp_path, capsys):
    """A second `synth` of the same name into the same folder is refused (exit 2, one line naming
    the sequence); other files that share the name's prefix are not the sequence's; --overwrite
    replaces it."""
    from forestslam.cli import main

    args = ["synth", "--out", str(tmp_path), "--name", "s", "--frames", "3", "--scale", "0.25", "--seed", "1",
            "--workers", "1", "--no-progress"]
    (tmp_path / "s.log").write_text("a note of the user's\n")
    assert main(args) == 0
    meta = (tmp_path / "s.meta.json").read_bytes()
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sequence 's' is already there" in err[0] and "s.log" not in err[0]
    assert main(args[:-5] + ["--seed", "2", "--workers", "1", "--no-progress", "--overwrite"]) == 0
    assert (tmp_path / "s.meta.json").read_bytes() != meta and (tmp_path / "s.log").exists()


# sha256 of frames 0 and 5 (blur 3) of `world` (ARGS, still_s 0.2), left then right, as rendered before
# exposure jitter was remodelled and foliage could sway: without these conditions not one byte may change
GOLDEN_IMAGES_SHA256 = "885de37e4429f0fcae34b8e06fd24dbf0d81ba750691db2a29938f00494cf8c9"


def test_a_render_without_sway_or_jitter_is_unchanged(world):
    h = hashlib.sha256()
    for i in (0, 5):
        left, right = world.render(i, blur=3 if i == 5 else 0)
        h.update(left.tobytes())
        h.update(right.tobytes())
    assert h.hexdigest() == GOLDEN_IMAGES_SHA256
    assert world.foliage_sway is None


def _swaying_mask(world, hits, shape) -> np.ndarray:
    m = np.zeros(len(hits.hit), bool)
    m[hits.hit] = np.isin(hits.tri, world.foliage_sway.tri)
    return m.reshape(shape)


def test_sway_moves_pixels_over_time_only_where_foliage_is(monkeypatch):
    """At a fixed camera pose, the depth changes between two times exactly where swaying foliage is
    seen at one of them, and, leaving its moving shadows aside, so does the image (plus one pixel of
    anti-aliased silhouette); a still world does not change with time."""
    still = ForestWorld(ARGS["frames"], ARGS["trajectory"], ARGS["seed"], ARGS["scale"], still_s=0.2)
    moving = ForestWorld(ARGS["frames"], ARGS["trajectory"], ARGS["seed"], ARGS["scale"], still_s=0.2, sway=1.0)
    fs = moving.foliage_sway
    assert fs.elements == fs.foliage > 10
    assert np.all((fs.amplitude >= 0) & (fs.amplitude <= 0.15)) and fs.amplitude.max() > 0.04
    assert np.all((fs.omega >= 2 * np.pi * 0.3) & (fs.omega <= 2 * np.pi * 1.2))
    half = ForestWorld(ARGS["frames"], ARGS["trajectory"], ARGS["seed"], ARGS["scale"], sway=0.5).foliage_sway
    assert 0.2 * fs.foliage < half.elements < 0.8 * fs.foliage and np.isin(half.tri, fs.tri).all()
    T = moving.T_w_cam(6)
    shape = (150, 240)
    a, _ = still.render_linear(T, "left", 0.0)
    b, _ = still.render_linear(T, "left", 0.7)
    assert np.array_equal(a, b)
    ha, hb = moving.cast(T, "left", 0.0), moving.cast(T, "left", 0.7)
    foliage = _swaying_mask(moving, ha, shape) | _swaying_mask(moving, hb, shape)
    assert 0.02 < foliage.mean() < 0.9
    depth_changed = (ha.depth != hb.depth).reshape(shape)
    assert depth_changed.sum() > 0.2 * foliage.sum()
    assert not (depth_changed & ~foliage).any()
    # no moving shadows: the sun test sees the static scene only
    caster = moving._caster
    monkeypatch.setattr(caster, "test_occlusions", lambda rays, t, moving_only=False: (
        np.zeros(len(rays), bool) if moving_only else caster.static.test_occlusions(
            __import__("open3d").core.Tensor(np.ascontiguousarray(rays, np.float32))).numpy()))
    a, _ = moving.render_linear(T, "left", 0.0)
    b, _ = moving.render_linear(T, "left", 0.7)
    changed = np.abs(a - b).max(axis=2) > 1e-6
    near = cv2.dilate(foliage.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # a silhouette pixel's sub-pixel rays may catch a sliver of swaying foliage no pixel centre sees
    silhouette = np.zeros(foliage.size, bool)
    for h in (ha, hb):
        silhouette[moving._edge_pixels(h, shape)] = True
    assert changed.sum() > 0.2 * foliage.sum()
    assert not (changed & ~near & ~silhouette.reshape(shape)).any()
    assert (changed & ~near).sum() < 0.01 * changed.sum()


def test_exposure_jitter_gains_have_the_stated_statistics(world):
    """log gain = G n + G/4 n_cam: both cameras' log gains have std sqrt(G^2 + G^2/16), their
    difference G/4 sqrt(2), mean 0; G = 0 is gain 1; the rendered images follow the gain."""
    G = 0.2
    lg = np.log(np.array([world.exposure_gains(i, G) for i in range(4000)]))
    assert world.exposure_gains(3, 0.0) == (1.0, 1.0)
    assert np.abs(lg.mean(axis=0)).max() < 0.015
    np.testing.assert_allclose(lg.std(axis=0), np.hypot(G, G / 4), rtol=0.05)
    assert abs(np.std(lg[:, 0] - lg[:, 1]) - G / 4 * np.sqrt(2)) < 0.05 * G / 4 * np.sqrt(2)
    assert lg[:, 0].std() > 2.5 * (lg[:, 0] - lg[:, 1]).std()              # mostly shared
    i = 5
    gains = world.exposure_gains(i, G)
    plain = world.render(i, noise_dn=0.0)
    jit = world.render(i, exposure_jitter=G, noise_dn=0.0)
    for cam in range(2):
        p, j = plain[cam].astype(np.float64), jit[cam].astype(np.float64)
        mid = (p > 30) & (p < 120) & (j > 30) & (j < 200)            # away from the highlight roll-off
        assert mid.mean() > 0.2
        # 8-bit ~ (gain x linear)^(1/2.2)
        assert abs(np.median(np.log(j[mid] / p[mid])) - np.log(gains[cam]) / 2.2) < 0.02, (cam, gains)


def test_sway_and_jitter_are_recorded_and_the_scan_leaves_the_moving_foliage_out(tmp_path, runs):
    import open3d as o3d

    res = synthesize(tmp_path, "dyn", **ARGS, **OPTS, sway=1.0, exposure_jitter=0.2)
    meta = json.loads(res["meta_file"].read_text())
    assert meta["sway"] == 1.0 and meta["exposure_jitter"] == 0.2
    assert meta["sway_elements"]["swaying"] == meta["sway_elements"]["foliage"] > 0
    still_meta = json.loads(runs[0]["meta_file"].read_text())
    assert still_meta["sway"] == 0.0 and still_meta["sway_elements"]["swaying"] == 0
    world = ForestWorld(ARGS["frames"], ARGS["trajectory"], ARGS["seed"], ARGS["scale"], sway=1.0)
    fs = world.foliage_sway
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(fs.rest.astype(np.float32)), o3d.core.Tensor(fs.faces.astype(np.uint32)))

    def on_foliage(path) -> int:
        pts = np.asarray(o3d.io.read_point_cloud(str(path)).points, np.float32)
        return int((rc.compute_distance(o3d.core.Tensor(pts)).numpy() < 0.002).sum())

    still_on, dyn_on = on_foliage(runs[0]["gt_map"]), on_foliage(res["gt_map"])
    assert still_on > 300 and dyn_on < 0.02 * still_on, (still_on, dyn_on)
