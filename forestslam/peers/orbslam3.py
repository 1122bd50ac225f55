"""ORB-SLAM3 (stereo, through the `pyorbslam3` bindings) on one of our sequences: the rectified pairs our
reader gives, an ORB-SLAM3 settings file written from our rectified camera, and its online and final
trajectories back as TUM files of the left camera in our run's world, for `forest-slam compare`.

ORB-SLAM3 needs a DBoW2 ORB vocabulary. The official `ORBvoc.txt` (139 MB, ORB-SLAM3's repository) is
used when given (or found by pyorbslam3 through `$PYORBSLAM3_VOCAB` or its cache); without it one of the
same shape is trained here from the sequence's own ORB descriptors (`train_vocabulary`; `forest-slam
peer orbslam3-vocab` trains one from other sequences). Such numbers are not ORB-SLAM3's published
behaviour with ORBvoc.txt; the output says which vocabulary was used.
ORB-SLAM3 runs in a child process: a crash inside it becomes an error message, not a lost session.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from forestslam.errors import UserError

log = logging.getLogger(__name__)

TRAJECTORY_FILE = "trajectory_orbslam3.tum"            # final: after ORB-SLAM3's loop closing and global BA
ONLINE_FILE = "trajectory_orbslam3_online.tum"          # each frame's pose as tracking returned it
GT_FILE = "ground_truth_left_camera.tum"
LOG_FILE = "orbslam3.log"
INFO_FILE = "orbslam3.json"                             # frames, states, frames/s, vocabulary of the run


def available() -> str | None:
    """None when pyorbslam3 imports, else why not (with how to install it)."""
    try:
        import pyorbslam3  # noqa: F401
    except ImportError as e:
        return (f"the ORB-SLAM3 peer needs the pyorbslam3 package (GPL-3.0, not installed by `make demo`): "
                f"`make peers` installs the locked version ({e})")
    return None


def find_vocabulary(given: str | os.PathLike | None) -> Path | None:
    """The ORB vocabulary: `given`, else `$PYORBSLAM3_VOCAB`, else pyorbslam3's cache; never downloads."""
    if given is not None:
        p = Path(given)
        if not p.is_file():
            raise UserError(f"--vocabulary: file not found: {p}")
        return p
    try:
        import pyorbslam3

        return Path(pyorbslam3.vocabulary_path(download=False))
    except (ImportError, FileNotFoundError):
        return None


# --- a small DBoW2 vocabulary ---------------------------------------------------------------------
def _k_majority(bits: np.ndarray, k: int, rng: np.random.Generator, iters: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """k-majority clustering of binary descriptors (N,256) bits: (centres (k,256), labels (N,))."""
    centres = bits[rng.choice(len(bits), k, replace=False)]
    labels = np.zeros(len(bits), np.int64)
    for _ in range(iters):
        d = np.stack([np.count_nonzero(bits != c, axis=1) for c in centres], axis=1)   # (N,k) Hamming
        labels = d.argmin(1)
        centres = np.stack([(bits[labels == j].mean(0) >= 0.5).astype(np.uint8) if np.any(labels == j) else centres[j]
                            for j in range(k)])
    return centres, labels


def train_vocabulary(descriptors_per_image: list[np.ndarray], path: str | os.PathLike, *, k: int = 10,
                     levels: int = 6, seed: int = 0) -> int:
    """Write a DBoW2 text vocabulary (ORB-SLAM3's `ORBvoc.txt` layout: header `k L scoring weighting`,
    then one node per line `parent is_leaf d0 .. d31 weight`) trained by hierarchical k-majority on the
    ORB descriptors of some images, with IDF leaf weights. Returns the number of words. Six levels as
    ORBvoc.txt: ORB-SLAM3 groups features for matching at four levels above the leaves, and with a
    shallower tree its loop detector found no loop on a forest loop it closes with six levels."""
    rng = np.random.default_rng(seed)
    descs = [np.asarray(d, np.uint8).reshape(-1, 32) for d in descriptors_per_image if d is not None and len(d)]
    if not descs:
        raise UserError("no ORB features in the images: cannot train a vocabulary")
    bits = np.unpackbits(np.concatenate(descs), axis=1)
    image_of = np.concatenate([np.full(len(d), i) for i, d in enumerate(descs)])
    nodes: list[list[Any]] = []            # [parent, is_leaf, packed descriptor, members]

    def split(members: np.ndarray, parent: int, level: int) -> None:
        c, lab = _k_majority(bits[members], k, rng)
        first = len(nodes) + 1
        for j in range(k):
            sub = members[lab == j]
            leaf = level == levels - 1 or len(sub) < k
            nodes.append([parent, leaf, np.packbits(c[j]), sub])
        for j in range(k):
            nid = first + j
            if not nodes[nid - 1][1]:
                split(nodes[nid - 1][3], nid, level + 1)

    if len(bits) < k:
        raise UserError(f"only {len(bits)} ORB features in the images: too few to train a vocabulary")
    split(np.arange(len(bits)), 0, 0)
    n_images = len(descs)
    lines = [f"{k} {levels} 0 0"]          # TF_IDF weighting, L1 scoring (as ORBvoc.txt)
    n_words = 0
    for parent, leaf, d, members in nodes:
        w = 0.0
        if leaf:
            n_words += 1
            seen = len(np.unique(image_of[members])) if len(members) else 0
            w = float(np.log(n_images / seen)) if seen else 0.0
        lines.append(f"{parent} {int(leaf)} " + " ".join(str(int(x)) for x in d) + f" {w:.6f}")
    from frontend.io import write_text_atomic

    write_text_atomic(path, "\n".join(lines))     # no final newline: DBoW2 would read an empty node
    return n_words


def settings_yaml(camera, *, n_features: int = 1200, fps: float = 10.0, th_depth: float = 40.0) -> str:
    """ORB-SLAM3 settings (its legacy stereo layout, as its KITTI examples) for rectified images of `camera`."""
    return f"""%YAML:1.0
# written by forest-slam peer orbslam3: the rectified camera of the sequence (no distortion)
Camera.type: "PinHole"
Camera.fx: {camera.fx!r}
Camera.fy: {camera.fy!r}
Camera.cx: {camera.cx!r}
Camera.cy: {camera.cy!r}
Camera.k1: 0.0
Camera.k2: 0.0
Camera.p1: 0.0
Camera.p2: 0.0
Camera.width: {camera.width}
Camera.height: {camera.height}
Camera.fps: {fps!r}
Camera.bf: {camera.fx * camera.baseline!r}
Camera.RGB: 1
ThDepth: {th_depth!r}
ORBextractor.nFeatures: {n_features}
ORBextractor.scaleFactor: 1.2
ORBextractor.nLevels: 8
ORBextractor.iniThFAST: 20
ORBextractor.minThFAST: 7
Viewer.KeyFrameSize: 0.05
Viewer.KeyFrameLineWidth: 1.0
Viewer.GraphLineWidth: 0.9
Viewer.PointSize: 2.0
Viewer.CameraSize: 0.08
Viewer.CameraLineWidth: 3.0
Viewer.ViewpointX: 0.0
Viewer.ViewpointY: -0.7
Viewer.ViewpointZ: -1.8
Viewer.ViewpointF: 500.0
"""


# --- the run -------------------------------------------------------------------------------------
@dataclass
class PeerResult:
    trajectory: Path               # final
    online: Path | None            # per-frame tracking poses (None: tracking never had a valid pose)
    ground_truth: Path | None
    vocabulary: str                # "given (PATH)" or "trained here from ... (N words)"
    frames: int
    states: dict[str, int]
    wall_s: float                  # rectification + tracking of every frame (local mapping runs beside it)
    track_ms_median: float | None  # one track_stereo call
    startup_s: float | None = None   # opening the sequence, loading the vocabulary and settings
    shutdown_s: float | None = None  # after the last frame, until local mapping and loop closing end

    @property
    def fps(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else float("nan")


def open_sequence_for_peer(bag: Path, dataset: dict, calibration: dict | None):
    """The sequence with its calibration (ours, given, or beside the bag); one line when there is none."""
    from forestslam.datasets.calibration import StereoCalibration
    from forestslam.config import CalibrationConfig, DatasetConfig
    from forestslam.datasets.sequence import open_sequence

    calib = None if calibration is None else StereoCalibration.from_config(CalibrationConfig.model_validate(calibration))
    seq = open_sequence(bag, DatasetConfig.model_validate(dataset), calibration=calib)
    if seq.calibration is None:
        raise UserError(f"{bag}: no calibration: give --calib FILE or put {bag.stem}.calib.yaml beside the bag")
    return seq


def sequence_descriptors(seq, step: int, n_features: int) -> list[np.ndarray]:
    """ORB descriptors (up to `n_features` an image) of every `step`-th rectified left image, for a vocabulary."""
    import cv2

    orb = cv2.ORB_create(n_features)
    return [orb.detectAndCompute(grey(seq.calibration.rectify(frame).left), None)[1]
            for frame in seq if frame.index % step == 0]


def grey(img: np.ndarray) -> np.ndarray:
    import cv2

    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


def _child(bag: str, dataset: dict, calibration: dict | None, vocab: str, settings: str, tum: str, online: str,
           log_path: str, queue, degradation: dict | None = None) -> None:
    """In the child process: run ORB-SLAM3 on every rectified pair (degraded first as `degradation`,
    a DegradationConfig dict, says: the ablation's blur); save its final trajectory to `tum` and the
    pose each track call returned (where valid) to `online`, both in ORB-SLAM3's world."""
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)                            # ORB-SLAM3 talks on stdout: into the log
    import time

    import pyorbslam3 as pos

    from forestslam.config import DegradationConfig
    from forestslam.datasets.trajectory import Trajectory
    from frontend.degrade import apply_degradation

    degrade = None if degradation is None else DegradationConfig.model_validate(degradation)
    t_open = time.perf_counter()
    seq = open_sequence_for_peer(Path(bag), dataset, calibration)
    states: dict[str, int] = {}
    stamps, poses, track_ms = [], [], []
    slam = pos.Slam(vocab_file=vocab, settings_file=settings, sensor=pos.Sensor.STEREO, use_viewer=False)
    t0 = time.perf_counter()
    try:
        for frame in seq:
            f = seq.calibration.rectify(apply_degradation(frame, degrade))
            t1 = time.perf_counter()
            res = slam.track_stereo(grey(f.left), grey(f.right), float(f.stamp))
            track_ms.append(1e3 * (time.perf_counter() - t1))
            s = str(res.state).split(".")[-1]
            states[s] = states.get(s, 0) + 1
            if res.pose_valid:
                stamps.append(float(f.stamp))
                poses.append(np.asarray(res.pose_wc, float))
    finally:
        wall = time.perf_counter() - t0
        t_end = time.perf_counter()
        if not slam.is_shutdown():
            slam.shutdown()                   # waits for local mapping and loop closing to finish
        shutdown = time.perf_counter() - t_end
    slam.save_trajectory_tum(tum)
    if poses:
        Trajectory(np.array(stamps), np.stack(poses)).write_tum(online)
    queue.put({"frames": len(track_ms), "states": states, "wall_s": wall,
               "track_ms_median": float(np.median(track_ms)) if track_ms else None,
               "startup_s": t0 - t_open, "shutdown_s": shutdown})


def _in_our_world(raw: Path, T_rect_left: np.ndarray, comment: str, dst: Path) -> None:
    """An ORB-SLAM3 TUM file of the rectified left camera as our TUM file of the left camera."""
    from forestslam.datasets.trajectory import Trajectory

    est = Trajectory.read_tum(raw, frame="left_camera")
    raw.unlink()
    traj = est.transformed(T_right=T_rect_left, frame="left_camera")
    traj.comment = [comment]
    traj.write_tum(dst)


def run_orbslam3(bag: str | os.PathLike, out: str | os.PathLike, *, dataset: dict | None = None,
                 calibration: dict | None = None, vocabulary: str | os.PathLike | None = None,
                 n_features: int = 1200, vocab_images: int = 150, degradation: dict | None = None) -> PeerResult:
    """ORB-SLAM3 stereo on `bag`; writes `out/trajectory_orbslam3.tum` (left camera, our world: the first
    rectified left camera), the settings, the log, the ground truth of the left camera when the sequence
    has one, and the trained vocabulary when no official one is found. `degradation` (DegradationConfig
    dict) blurs the images as in an ablation run."""
    why = available()
    if why:
        raise UserError(why)
    from forestslam.config import DatasetConfig
    from frontend.geometry import inv_T

    bag, out = Path(bag), Path(out)
    dataset = dataset or DatasetConfig().model_dump()
    seq = open_sequence_for_peer(bag, dataset, calibration)
    out.mkdir(parents=True, exist_ok=True)
    cam = seq.calibration.rectified_camera
    vocab = find_vocabulary(vocabulary)
    if vocab is not None:
        vocab_note = f"given ({vocab})"
    else:
        descs = sequence_descriptors(seq, max(1, len(seq) // max(1, vocab_images)), n_features)
        vocab = out / "orb_vocabulary.txt"
        n_words = train_vocabulary(descs, vocab)
        vocab_note = f"trained here from {len(descs)} images of the sequence ({n_words} words; not ORBvoc.txt)"
        log.warning("no ORBvoc.txt given or cached: using a vocabulary %s", vocab_note)
    settings = out / "orbslam3_settings.yaml"
    from frontend.io import write_text_atomic

    dt = float(np.median(np.diff(seq.stamps))) if len(seq) > 1 else 0.0
    fps = 1.0 / dt if dt > 0 else 10.0             # ORB-SLAM3 spaces its keyframes in frames of this rate
    write_text_atomic(settings, settings_yaml(cam, n_features=n_features, fps=fps))
    raw, raw_online = out / ".orbslam3_raw.tum", out / ".orbslam3_online_raw.tum"
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(str(bag), dataset, calibration, str(vocab), str(settings), str(raw),
                                         str(raw_online), str(out / LOG_FILE), q, degradation))
    p.start()
    p.join()
    if p.exitcode != 0 or not raw.is_file():
        raise UserError(f"ORB-SLAM3 failed on {bag} (exit code {p.exitcode}); see {out / LOG_FILE}")
    info = q.get(timeout=10)
    T_rect_left = inv_T(seq.calibration.T_left_rectleft)
    what = (f"left camera (OpenCV frame) in the world of its first rectified left camera; sequence {bag.name}; "
            f"vocabulary {vocab_note}")
    _in_our_world(raw, T_rect_left, f"ORB-SLAM3 (pyorbslam3, stereo) final trajectory of the {what}",
                  out / TRAJECTORY_FILE)
    online = None
    if raw_online.is_file():
        online = out / ONLINE_FILE
        _in_our_world(raw_online, T_rect_left, f"ORB-SLAM3 (pyorbslam3, stereo) online tracking poses of the {what}",
                      online)
    gt_path = None
    if seq.ground_truth is not None:
        gt_path = out / GT_FILE
        seq.ground_truth.write_tum(gt_path)
    res = PeerResult(out / TRAJECTORY_FILE, online, gt_path, vocab_note, int(info["frames"]), dict(info["states"]),
                     float(info["wall_s"]), info["track_ms_median"], info["startup_s"], info["shutdown_s"])
    write_text_atomic(out / INFO_FILE, json.dumps({"frames": res.frames, "states": res.states, "wall_s": res.wall_s,
                                                   "fps": res.fps, "track_ms_median": res.track_ms_median,
                                                   "startup_s": res.startup_s, "shutdown_s": res.shutdown_s,
                                                   "vocabulary": res.vocabulary}, indent=2) + "\n")
    return res
