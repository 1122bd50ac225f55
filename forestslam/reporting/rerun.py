"""A Rerun recording of a run (`forest-slam run --rerun FILE.rrd`): rectified left images with the
tracked keypoints, per-frame scalars on a `frame` timeline, keyframe poses, every trajectory, loop
edges and the fused map, for replay in the Rerun viewer; with `--rerun` alone (VIEWER) the same
goes live to a Rerun viewer spawned for the run, where there is a display. rerun is imported only
when a recorder is made.

Entity paths (world = the run's world, the first rectified left camera, OpenCV axes: RDF):

    world/camera                  Transform3D, the odometry pose of the current frame
    world/camera/image            Pinhole (static) and the rectified left image (JPEG)
    world/camera/image/keypoints  Points2D, the keypoints tracked in this frame
    world/keyframes/<name>        Arrows3D, keyframe positions and viewing directions (odometry, ba, slam)
    world/trajectory/<name>       LineStrips3D, odometry / ba / slam / ground_truth
    world/loops                   LineStrips3D, one segment per accepted loop (in the best trajectory)
    world/map                     Points3D, the fused map (map.ply)
    stats/<name>                  Scalars: matches, inliers, keyframes, loops
    timings/<stage>_ms            Scalars: the front end's and the pipeline's stage timings
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

log = logging.getLogger(__name__)

APP_ID = "forest_slam"
FRAME_TIMELINE = "frame"
STAMP_TIMELINE = "stamp"
COLORS = {"odometry": (31, 119, 180), "ba": (255, 127, 14), "slam": (44, 160, 44), "ground_truth": (60, 60, 60)}
KEYFRAME_ARROW_M = 0.3
VIEWER = "viewer"             # RerunRecorder's path for "stream to a spawned viewer, write no file"


def display_problem() -> str | None:
    """Why no viewer window can be opened here (None: a display is there)."""
    import sys

    if sys.platform in ("darwin", "win32") or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    return "there is no display (DISPLAY and WAYLAND_DISPLAY are not set)"


def tracked_keypoints(res) -> np.ndarray | None:
    """(N,2) rectified-left pixels tracked in the frame of `res`: a keyframe's features, else the
    keypoints its pose rests on (FrameResult.uv_tracked); None when the tracker gave none."""
    if res.keyframe is not None:
        return np.asarray(res.keyframe.features.keypoints_uv, np.float32)
    return None if res.uv_tracked is None else np.asarray(res.uv_tracked, np.float32)


class RerunRecorder:
    """Writes one .rrd file, or streams to a spawned viewer when `path` is VIEWER. Call `log_frame`
    for each tracked frame, `log_keyframe` for each keyframe, `log_final` once at the end (which
    closes the file)."""

    def __init__(self, path: str | os.PathLike, camera, *, jpeg_quality: int = 80):
        import rerun as rr

        self.rr = rr
        self.camera = camera
        self.jpeg_quality = int(jpeg_quality)
        self.n_keyframes = 0
        self.rec = rr.RecordingStream(APP_ID, send_properties=False)
        if str(path) == VIEWER:
            self.path = self.tmp = None
            self.rec.spawn()              # starts the `rerun` viewer (shipped with rerun-sdk) and connects
        else:
            self.path = Path(path)
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.tmp = self.path.with_name(f".{self.path.stem}.tmp{self.path.suffix}")   # renamed at close
            self.rec.save(self.tmp)
        K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1.0]])
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        self.rec.log("world/camera/image", rr.Pinhole(image_from_camera=K, resolution=[camera.width, camera.height],
                                                      camera_xyz=rr.ViewCoordinates.RDF), static=True)
        log.info("rerun recording: %s", self.path or "streamed to a spawned Rerun viewer")

    def _time(self, index: int, stamp: float) -> None:
        self.rec.set_time(FRAME_TIMELINE, sequence=int(index))
        self.rec.set_time(STAMP_TIMELINE, duration=float(stamp))

    def _transform(self, T: np.ndarray):
        return self.rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])

    def log_frame(self, result, frame, timings_ms: Mapping[str, float] | None = None) -> None:
        """One tracked frame: its rectified left image, tracked keypoints, pose and scalars."""
        rr, rec = self.rr, self.rec
        self._time(result.index, result.stamp)
        rec.log("world/camera", self._transform(np.asarray(result.T_w_c, float)))
        img = np.ascontiguousarray(frame.left)
        image = rr.Image(img, color_model="RGB" if img.ndim == 3 else "L")
        rec.log("world/camera/image", image.compress(jpeg_quality=self.jpeg_quality) if self.jpeg_quality else image)
        uv = tracked_keypoints(result)
        if uv is not None:
            color = (0, 200, 255) if result.keyframe is not None else (255, 200, 0)
            rec.log("world/camera/image/keypoints", rr.Points2D(uv, radii=1.5, colors=color))
        rec.log("stats/matches", rr.Scalars(float(result.n_matches)))
        rec.log("stats/inliers", rr.Scalars(float(result.n_inliers)))
        rec.log("stats/tracking_ok", rr.Scalars(1.0 if result.ok else 0.0))
        for k, v in {**(result.timings_ms or {}), **(timings_ms or {})}.items():
            rec.log(f"timings/{k}_ms", rr.Scalars(float(v)))

    def log_keyframe(self, kf, n_loops: int = 0, timings_ms: Mapping[str, float] | None = None) -> None:
        """A new keyframe (at its frame's time): counts of keyframes, its keypoints and stereo points,
        loops accepted so far, and the keyframe stages' timings (mapping, local BA, loop closing)."""
        rr, rec = self.rr, self.rec
        self.n_keyframes += 1
        self._time(kf.frame_index, kf.stamp)
        rec.log("stats/keyframes", rr.Scalars(float(self.n_keyframes)))
        rec.log("stats/keyframe_keypoints", rr.Scalars(float(len(kf.features))))
        rec.log("stats/keyframe_stereo_points", rr.Scalars(float(np.count_nonzero(kf.stereo.valid))))
        rec.log("stats/loops_accepted", rr.Scalars(float(n_loops)))
        for k, v in (timings_ms or {}).items():
            rec.log(f"timings/{k}_ms", rr.Scalars(float(v)))

    def log_final(self, trajectories: Mapping[str, Any], *, ground_truth=None,
                  keyframe_poses: Mapping[str, Mapping[int, np.ndarray]] | None = None,
                  loops: list[tuple[int, int]] | None = None, best: str | None = None,
                  map_ply: str | os.PathLike | None = None) -> Path | None:
        """Trajectories (name -> Trajectory, in the run's world), the ground truth (already in that
        world), keyframe poses per trajectory, loop edges (i, j) between keyframes of `best`, and the
        fused map read from `map_ply`; static. Closes the recording and returns its path (None: a viewer)."""
        rr, rec = self.rr, self.rec
        for name, t in trajectories.items():
            rec.log(f"world/trajectory/{name}", rr.LineStrips3D([np.asarray(t.positions, np.float32)],
                                                                  colors=COLORS.get(name, (200, 0, 200)), radii=0.02),
                    static=True)
        if ground_truth is not None and len(ground_truth):
            rec.log("world/trajectory/ground_truth", rr.LineStrips3D(
                [np.asarray(ground_truth.positions, np.float32)], colors=COLORS["ground_truth"], radii=0.02),
                static=True)
        for name, poses in (keyframe_poses or {}).items():
            if not poses:
                continue
            P = np.stack([poses[k] for k in sorted(poses)])
            rec.log(f"world/keyframes/{name}", rr.Arrows3D(origins=P[:, :3, 3], vectors=P[:, :3, 2] * KEYFRAME_ARROW_M,
                                                           colors=COLORS.get(name, (200, 0, 200))), static=True)
        kp = (keyframe_poses or {}).get(best or "", {})
        edges = [np.stack([kp[i][:3, 3], kp[j][:3, 3]]) for i, j in (loops or []) if i in kp and j in kp]
        rec.log("world/loops", rr.LineStrips3D(edges, colors=(220, 30, 30), radii=0.03), static=True)
        if map_ply is not None and Path(map_ply).is_file():
            import open3d as o3d

            pcd = o3d.io.read_point_cloud(str(map_ply))
            pts = np.asarray(pcd.points, np.float32)
            cols = (np.asarray(pcd.colors) * 255).round().astype(np.uint8) if pcd.has_colors() else None
            rec.log("world/map", rr.Points3D(pts, colors=cols, radii=0.02), static=True)
        self.close()
        return self.path

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()
            self.rec = None
            if self.tmp is not None:
                os.replace(self.tmp, self.path)
                log.info("rerun recording written: %s", self.path)
