"""`synthesize`: render a synthetic forest sequence and write it in the BotanicGarden layout.

Writes into `out_dir`: `<name>.bag` (ROS1: two `sensor_msgs/Image` RGB topics and `/gt_poses`
body poses at twice the image rate, z-up world), `<name>.gt.tum` (body) and `<name>.gt_cam.tum`
(left camera) at the image stamps, `<name>.calib.yaml` (the scaled BotanicGarden calibration),
`<name>.gt_map.ply` (dense ground-truth scan), `<name>.gt_mesh.ply` (the triangles the scan was
sampled from, for point-to-mesh map accuracy) and `<name>.meta.json` (path length, revisits),
the last one written last. With `lidar`, the bag also holds VLP16-like sweeps on
`/velodyne_points` (synth.lidar) and the calibration their extrinsic `T_cam_lidar`; without it the
files are what they were before the LiDAR existed. Same arguments, same bytes.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from forestslam.datasets.synth.path import KINDS
from forestslam.datasets.synth.world import CAMERA_HEIGHT_M, GT_RATE_FACTOR, ForestWorld
from forestslam.datasets.trajectory import Trajectory
from frontend.io import atomic_path, write_text_atomic

log = logging.getLogger(__name__)

GENERATOR = "forestslam.synth/1"

# the forest conditions the ablation and the benchmark compare (issue: real forests change exposure
# and move their leaves): synthesize() keyword arguments at the default strengths
CONDITION_NAMES = ("sharp", "exposure", "sway", "both")


def condition_kwargs(condition: str, exposure_jitter: float = 0.2, sway: float = 0.3) -> dict[str, float]:
    """`synthesize` keywords of a condition: sharp (none), exposure (jitter G), sway (share F), both."""
    if condition not in CONDITION_NAMES:
        raise ValueError(f"condition must be one of {', '.join(CONDITION_NAMES)}, got {condition!r}")
    return {"exposure_jitter": exposure_jitter if condition in ("exposure", "both") else 0.0,
            "sway": sway if condition in ("sway", "both") else 0.0}


SEQUENCE_FILES = (("bag", ".bag"), ("gt", ".gt.tum"), ("gt_cam", ".gt_cam.tum"), ("calib", ".calib.yaml"),
                  ("gt_map", ".gt_map.ply"), ("gt_mesh", ".gt_mesh.ply"), ("meta_file", ".meta.json"))


def sequence_files(out_dir: str | os.PathLike, name: str) -> dict[str, Path]:
    """The files `synthesize` writes for sequence `name` in `out_dir`, by key."""
    return {k: Path(out_dir) / f"{name}{ext}" for k, ext in SEQUENCE_FILES}


_worker_world: ForestWorld | None = None


def _init_render_worker(world_args: tuple, world_kwargs: dict) -> None:
    global _worker_world
    _worker_world = ForestWorld(*world_args, **world_kwargs)


def _render_in_worker(job: tuple[int, int, float]) -> tuple[np.ndarray, np.ndarray]:
    i, blur, exposure_jitter = job
    return _worker_world.render(i, blur=blur, exposure_jitter=exposure_jitter)


def _rendered_frames(world: ForestWorld, world_args: tuple, world_kwargs: dict, frames: int, blur: int,
                     exposure_jitter: float, workers: int):
    """(left, right) of every frame in order; with `workers` > 1 rendered by that many processes,
    each with its own copy of the world (a frame's noise is seeded by its index, so the images are
    the same bytes either way)."""
    if workers <= 1:
        for i in range(frames):
            yield world.render(i, blur=blur, exposure_jitter=exposure_jitter)
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")     # the parent may hold threads (Open3D, torch): never fork them
    kwargs = {**world_kwargs, "nthreads": 1}
    with ctx.Pool(workers, initializer=_init_render_worker, initargs=(world_args, kwargs)) as pool:
        yield from pool.imap(_render_in_worker, ((i, blur, exposure_jitter) for i in range(frames)), chunksize=2)


def write_point_cloud_ply(path: str | os.PathLike, points: np.ndarray, colors_u8: np.ndarray) -> None:
    """Binary PLY with colours via Open3D, written atomically."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64))
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors_u8, dtype=np.float64) / 255.0)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False, compressed=False, print_progress=False):
            raise OSError(f"Open3D could not write {path}")


def write_mesh_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary PLY triangle mesh (float32 vertices, no normals or colours) via Open3D, written atomically."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(faces, dtype=np.int32)))
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False,
                                          write_vertex_normals=False, write_vertex_colors=False,
                                          print_progress=False):
            raise OSError(f"Open3D could not write {path}")


def synthesize(out_dir: str | os.PathLike, name: str, frames: int, trajectory: str = "loop", seed: int = 0,
               scale: float = 0.5, blur: int = 0, exposure_jitter: float = 0.0, progress: bool = True, *,
               sway: float = 0.0, still_s: float = 1.0, map_spacing: float = 0.05, map_radius: float = 15.0,
               map_max_height: float = 8.0, nthreads: int = 0, workers: int = 1,
               lidar: bool = False) -> dict[str, Any]:
    """Render `frames` stereo pairs of a synthetic forest and write the sequence files (see module doc).

    `still_s` (stationary start), `map_*` (ground-truth scan density, reach and height)
    and `nthreads` (ray caster threads, 0 = all) are for tests and benchmarks; `exposure_jitter` G gives
    every frame the gains exp(G n + G/4 n_cam) (n shared by the cameras, n_cam per camera, standard
    normal), `sway` is the share of the foliage elements that sway (sway.py; the ground-truth scan
    leaves them out); `workers` > 1 renders
    the frames in that many processes (the shading is single-threaded numpy); `lidar` adds the
    LiDAR topic (forestslam.datasets.synth.lidar). Returns the written
    paths (`bag`, `gt`, `gt_cam`, `calib`, `gt_map`, `gt_mesh`, `meta_file`) and the metadata (`meta`)."""
    from forestslam.config import load_config
    from forestslam.paths import config_path

    _check_arguments(frames, trajectory, blur, exposure_jitter, sway)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dataset = load_config(config_path("botanic_garden.yaml")).dataset

    t_start = time.perf_counter()
    world_args = (frames, trajectory, seed, scale)
    world_kwargs = {"still_s": still_s, "nthreads": nthreads, "sway": sway}
    world = ForestWorld(*world_args, **world_kwargs)
    world.scene  # noqa: B018 -- build the scene now, for the timing below
    t_world = time.perf_counter() - t_start
    paths = sequence_files(out, name)
    sensor = None
    if lidar:
        from forestslam.datasets.synth.lidar import SyntheticLidar

        sensor = SyntheticLidar(world, still_s, nthreads=nthreads)
    _write_trajectories_and_calibration(world, paths, trajectory, seed, scale,
                                        None if sensor is None else sensor.T_cam_lidar)

    t0 = time.perf_counter()
    points, colors = world.ground_truth_scan(map_spacing, map_radius, map_max_height)
    write_point_cloud_ply(paths["gt_map"], points, colors)
    mesh_v, mesh_f, _ = world.ground_truth_mesh(map_radius, map_max_height)
    write_mesh_ply(paths["gt_mesh"], mesh_v, mesh_f)
    t_map = time.perf_counter() - t0

    images = _frame_stream(world, world_args, world_kwargs, frames, blur, exposure_jitter, workers, name, progress)
    t0 = time.perf_counter()
    counts = _write_bag(paths["bag"], world, images, dataset, None if sensor is None else sensor.messages())
    t_render = time.perf_counter() - t0

    gt_map = {"points": int(len(points)), "spacing_m": float(map_spacing), "radius_m": float(map_radius),
              "max_height_m": float(map_max_height), "mesh_triangles": int(len(mesh_f))}
    meta = _metadata(world, dataset, paths, counts, gt_map, name=name, frames=frames, trajectory=trajectory,
                     seed=seed, scale=scale, blur=blur, exposure_jitter=exposure_jitter, sway=sway, still_s=still_s)
    if sensor is not None:
        meta["lidar"] = sensor.description()
    write_text_atomic(paths["meta_file"], json.dumps(meta, indent=2) + "\n")
    log.info("synthetic %s: %d frames in %.1f s (%.3f s/frame; world %.1f s, scan %.1f s), path %.1f m, %s",
             name, frames, t_render, t_render / frames, t_world, t_map, world.path_length_m, paths["bag"])
    return {**paths, "meta": meta, "timing_s": {"world": t_world, "gt_map": t_map, "frames": t_render}}


def _check_arguments(frames: int, trajectory: str, blur: int, exposure_jitter: float, sway: float = 0.0) -> None:
    """ValueError for a trajectory kind, frame count, exposure jitter, sway share or blur kernel out of range."""
    if trajectory not in KINDS:
        raise ValueError(f"trajectory must be one of {', '.join(KINDS)}, got {trajectory!r}")
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if not 0.0 <= exposure_jitter < 1.0:
        raise ValueError(f"exposure jitter must be in [0, 1), got {exposure_jitter}")
    if blur < 0:
        raise ValueError(f"blur kernel size must be >= 0, got {blur}")
    if not 0.0 <= sway <= 1.0:
        raise ValueError(f"sway (share of the foliage that sways) must be in [0, 1], got {sway}")


def _write_trajectories_and_calibration(world: ForestWorld, paths: dict[str, Path], trajectory: str, seed: int,
                                        scale: float, T_cam_lidar: np.ndarray | None = None) -> None:
    """The body and left-camera ground truth (TUM) at the image stamps, and the calibration YAML
    (with the LiDAR's `T_cam_lidar` when there is one)."""
    comment = [f"synthetic forest {trajectory}, seed {seed}, scale {scale}; T_body_cam in {paths['calib'].name}"]
    Trajectory(world.stamps, world.T_w_body, "body", comment).write_tum(paths["gt"])
    Trajectory(world.stamps, world.T_w_left, "left_camera", comment).write_tum(paths["gt_cam"])
    calib_doc = {"calibration": world.calibration.to_config().model_dump(mode="json", exclude_none=True)}
    if T_cam_lidar is not None:
        calib_doc["calibration"]["T_cam_lidar"] = [[float(x) for x in row] for row in T_cam_lidar]
    write_text_atomic(paths["calib"], "# written by forest-slam synth\n" + yaml.safe_dump(calib_doc, sort_keys=False))


def _frame_stream(world: ForestWorld, world_args: tuple, world_kwargs: dict, frames: int, blur: int,
                  exposure_jitter: float, workers: int, name: str, progress: bool):
    """(stamp, left, right) of every frame in order, rendered on demand, with a progress bar."""
    from tqdm import tqdm

    images = _rendered_frames(world, world_args, world_kwargs, frames, blur, exposure_jitter, workers)
    for i, (left, right) in tqdm(enumerate(images), total=frames, desc=f"synth {name}", unit="frame",
                                 disable=not progress):
        yield float(world.stamps[i]), left, right


def _write_bag(path: Path, world: ForestWorld, images, dataset, extra_msgs=None) -> dict[str, int]:
    """The ROS1 bag of the stereo `images`, the body poses at the ground-truth rate and `extra_msgs`
    ((topic, type, stamp, message), e.g. LiDAR sweeps); message counts."""
    from forestslam.datasets.bagio import write_stereo_bag

    gt_stream = ((float(t), T) for t, T in zip(world.gt_stamps, world.gt_T_w_body))
    return write_stereo_bag(path, images, gt_stream, left_topic=dataset.left_topic,
                            right_topic=dataset.right_topic, gt_topic=dataset.gt_topic or "/gt_poses",
                            encoding="rgb8", version="ros1", extra_msgs=extra_msgs)


def _metadata(world: ForestWorld, dataset, paths: dict[str, Path], counts: dict[str, int], gt_map: dict, *,
              name: str, frames: int, trajectory: str, seed: int, scale: float, blur: int, exposure_jitter: float,
              sway: float, still_s: float) -> dict[str, Any]:
    """The contents of `<name>.meta.json`."""
    from forestslam.datasets.synth.sway import AMPLITUDE_M, FREQUENCY_HZ, foliage_objects

    w, h = world.calibration.image_size
    fs = world.foliage_sway
    return {
        "generator": GENERATOR,
        "name": name,
        "frames": int(frames),
        "fps": world.fps,
        "trajectory": trajectory,
        "seed": int(seed),
        "scale": float(scale),
        "image_size": [int(w), int(h)],
        "blur": int(blur),
        "exposure_jitter": float(exposure_jitter),
        "exposure_model": "gain exp(G n + G/4 n_cam) per frame, n shared by both cameras, n_cam per camera, N(0,1)",
        "sway": float(sway),
        "sway_elements": {"swaying": 0 if fs is None else fs.elements,
                          "foliage": int(len(foliage_objects(world.scene))),
                          "amplitude_m": list(AMPLITUDE_M), "frequency_hz": list(FREQUENCY_HZ)},
        "start_stamp_s": float(world.stamps[0]),
        "duration_s": float(world.stamps[-1] - world.stamps[0]),
        "still_s": float(still_s),
        "path_length_m": round(world.path_length_m, 6),                 # body (gt.tum)
        "camera_path_length_m": round(Trajectory(world.stamps, world.T_w_left).path_length(), 6),
        "circuit_m": None if not np.isfinite(world.path.circuit) else round(world.path.circuit, 6),
        "camera_height_m": CAMERA_HEIGHT_M,
        "revisits": world.revisit_ranges(),
        "topics": {"left": dataset.left_topic, "right": dataset.right_topic, "gt": dataset.gt_topic,
                   "gt_rate_hz": world.fps * GT_RATE_FACTOR},
        "messages": counts,
        "world": {**world.scene.counts, "extent_m": [round(float(x), 6) for x in world.scene.extent],
                  "sun_dir": [round(float(x), 6) for x in world.sun_dir]},
        "gt_map": gt_map,
        "files": {k: p.name for k, p in paths.items()},
    }
