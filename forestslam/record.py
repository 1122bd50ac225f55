"""The record of a run's Tracking output: every packet LocalMapping, LoopClosing and MapFusion
take, in a versioned file that `forest-slam replay` runs the later stages from
(`forest-slam run --record FILE` writes it). A back-end change is then measured without the front end.

The file is a zip archive readable with `numpy.load` (an .npz): plain `.npy` arrays (no
pickles), 16-bit PNG disparities, PNG images and one `header.json`:

    header.json                  format, version, config, calibration, sequence, its statistics
                                 (unpaired frames, stamp gaps), the tracker's statistics, keyframe table
                                 (with each keyframe's blur estimate, frontend.sharpness)
    frames/<field>.npy           one row per tracked frame (FrameResult without images)
    gt/stamps.npy, gt/poses.npy  ground truth of the left camera, when the sequence has one
    kf/<id>/<field>.npy          one Keyframe: T_w_c, T_prev_c, keypoints, descriptors, scores,
                                 stereo points, matches to the previous keyframe
    kf/<id>/image_left.png       its rectified left image, and image_right.png (version 2 records
                                 written before the map's disparities were refined: only without one)
    kf/<id>/disparity.png        its disparity x16 as 16-bit PNG (0 = none), exact for SGBM's 1/16 px;
                                 any other disparity map is stored as disparity.npy (float32)
    view/<frame>/T_kf_c.npy, T_w_c.npy, image_left.png, image_right.png
                                 one map view (frontend.types.MapView; version 2): its pose relative
                                 to its keyframe, its odometry pose and its rectified pair

Descriptors are stored as LoopClosing keeps them (float16 with `loop.store_float16`). Keyframes
and map views are written as they arrive and read back one at a time (`packets()`, in the order
Tracking made them), so neither side holds every keyframe's images. Version 1 records (no map
views) are read too; a file of another format or version is refused with one line (RecordError).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from forestslam.datasets.trajectory import Trajectory
from forestslam.errors import UserError
from frontend.types import BlurEstimate, Features, FrameResult, Keyframe, MapView, Matches, StereoPoints

FORMAT = "forest-slam-record"
VERSION = 2
_READS = (1, 2)          # version 1: the same without map views
_FRAME_FIELDS = ("index", "stamp", "T_w_c", "ok", "status", "ref_kf_id", "T_kf_c", "has_T_kf_c")


class RecordError(UserError):
    """A file that is not a record this version can read (named in the message)."""


@dataclass
class FrameRecord:
    """What the later stages keep of one tracked frame (a FrameResult without images)."""

    index: int
    stamp: float
    T_w_c: np.ndarray       # odometry pose (rectified left camera)
    ref_kf_id: int | None
    T_kf_c: np.ndarray | None
    status: str
    ok: bool = True

    @classmethod
    def from_result(cls, res: FrameResult) -> "FrameRecord":
        return cls(res.index, res.stamp, res.T_w_c.copy(), res.ref_kf_id,
                   None if res.T_kf_c is None else res.T_kf_c.copy(), res.status, bool(res.ok))


@dataclass
class RecordHeader:
    """The JSON header: what the record was made from and what it holds."""

    config: dict[str, Any]                 # the resolved config of the recording run
    calibration: dict[str, Any]            # forestslam.config.CalibrationConfig of the sequence
    sequence: str                          # the recorded sequence as it was given
    sequence_path: str                     # its absolute path (files beside it: the ground-truth scan)
    camera: dict[str, Any]                 # the rectified StereoCamera (fx fy cx cy baseline width height)
    T_left_rect: list[list[float]]         # the rectified left camera in the raw left camera
    sequence_stats: dict[str, Any] = field(default_factory=dict)   # unpaired frames etc. (metrics "unpaired")
    stamp_gaps: list[dict[str, Any]] = field(default_factory=list)
    tracking: dict[str, Any] = field(default_factory=dict)         # the tracker's statistics
    gt_frame: str | None = None            # frame of the ground truth, None without one
    keyframes: list[dict[str, Any]] = field(default_factory=list)  # id, frame_index, stamp, prev_kf_id, ...
    views: list[dict[str, Any]] = field(default_factory=list)      # map views: frame_index, stamp, ref_kf_id
    n_frames: int = 0
    format: str = FORMAT
    version: int = VERSION
    written_by: str = ""


def _plain(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
    return buf.getvalue()


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"cannot encode a {img.dtype} {img.shape} image as PNG")
    return buf.tobytes()


def _disparity_x16(disp: np.ndarray) -> np.ndarray | None:
    """The disparity as uint16 (x16, 0 where NaN) when that is exact, else None."""
    ok = np.isfinite(disp)
    d16 = np.where(ok, disp, 0.0).astype(np.float64) * 16.0
    if not ((d16[ok] > 0) & (d16[ok] < 65536) & (d16[ok] == np.round(d16[ok]))).all():
        return None
    return d16.astype(np.uint16)


def _keyframe_arrays(kf: Keyframe, float16: bool) -> dict[str, np.ndarray]:
    f, s = kf.features, kf.stereo
    desc = f.descriptors
    if float16 and desc.dtype.kind == "f":
        desc = desc.astype(np.float16)
    arrays = {"T_w_c": kf.T_w_c, "keypoints_uv": f.keypoints_uv, "descriptors": desc, "scores": f.scores,
              "uv_right": s.uv_right, "points_c": s.points_c, "valid": s.valid}
    if kf.T_prev_c is not None:
        arrays["T_prev_c"] = kf.T_prev_c
    if kf.matches_prev is not None:
        m = kf.matches_prev
        arrays.update(match_idx0=m.idx0, match_idx1=m.idx1, match_confidence=m.confidence)
    return arrays


class RecordWriter:
    """Writes a record as the run goes: `add_keyframe` per keyframe, `close(header, ...)` at the end.

    The file appears under its name only when closed; until then it is `<name>.partial-<pid>`."""

    def __init__(self, path: str | os.PathLike, descriptors_float16: bool = True) -> None:
        self.path = Path(path)
        self.tmp = self.path.with_name(f"{self.path.name}.partial-{os.getpid()}")
        self.float16 = descriptors_float16
        self.zip = zipfile.ZipFile(self.tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1)
        self.keyframes: list[dict[str, Any]] = []
        self.views: list[dict[str, Any]] = []

    def _put(self, name: str, data: bytes, compress: bool = True) -> None:
        self.zip.writestr(name, data, compress_type=zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED)

    def add_keyframe(self, kf: Keyframe) -> None:
        """Store one keyframe packet (with its images and disparity: MapFusion's input)."""
        base = f"kf/{kf.id:06d}/"
        for name, arr in _keyframe_arrays(kf, self.float16).items():
            self._put(base + name + ".npy", _npy(arr))
        disparity = None
        if kf.image_left is not None:
            self._put(base + "image_left.png", _png(kf.image_left), compress=False)
        if kf.disparity is not None:
            d16 = _disparity_x16(kf.disparity)
            disparity = "png_x16" if d16 is not None else "npy"
            if d16 is not None:
                self._put(base + "disparity.png", _png(d16), compress=False)
            else:
                self._put(base + "disparity.npy", _npy(kf.disparity.astype(np.float32)))
        if kf.image_right is not None:      # MapFusion refines the disparity with it
            self._put(base + "image_right.png", _png(kf.image_right), compress=False)
        self.keyframes.append({"id": int(kf.id), "frame_index": int(kf.frame_index), "stamp": float(kf.stamp),
                               "prev_kf_id": None if kf.prev_kf_id is None else int(kf.prev_kf_id),
                               "image_size": [int(v) for v in kf.features.image_size], "disparity": disparity,
                               "image_left": kf.image_left is not None,
                               "image_right": kf.image_right is not None,
                               "blur": None if kf.blur is None else [float(kf.blur.length_px), float(kf.blur.angle_deg),
                                                                     float(kf.blur.anisotropy)]})

    def add_view(self, view: MapView) -> None:
        """Store one map view packet (its pair: MapFusion computes its disparity)."""
        base = f"view/{view.frame_index:06d}/"
        self._put(base + "T_kf_c.npy", _npy(view.T_kf_c))
        self._put(base + "T_w_c.npy", _npy(view.T_w_c))
        self._put(base + "image_left.png", _png(view.image_left), compress=False)
        self._put(base + "image_right.png", _png(view.image_right), compress=False)
        self.views.append({"frame_index": int(view.frame_index), "stamp": float(view.stamp),
                           "ref_kf_id": int(view.ref_kf_id)})

    def close(self, header: RecordHeader, frames: list[FrameRecord], ground_truth: Trajectory | None) -> Path:
        """Write the frame table, the ground truth and the header; rename the file into place."""
        n = len(frames)
        cols = {"index": np.array([f.index for f in frames], np.int64),
                "stamp": np.array([f.stamp for f in frames], np.float64),
                "T_w_c": np.stack([f.T_w_c for f in frames]) if n else np.zeros((0, 4, 4)),
                "ok": np.array([f.ok for f in frames], bool),
                "status": np.array([f.status for f in frames], dtype="U16"),
                "ref_kf_id": np.array([-1 if f.ref_kf_id is None else f.ref_kf_id for f in frames], np.int64),
                "T_kf_c": np.stack([np.full((4, 4), np.nan) if f.T_kf_c is None else f.T_kf_c for f in frames])
                if n else np.zeros((0, 4, 4)),
                "has_T_kf_c": np.array([f.T_kf_c is not None for f in frames], bool)}
        for name in _FRAME_FIELDS:
            self._put(f"frames/{name}.npy", _npy(cols[name]))
        if ground_truth is not None:
            self._put("gt/stamps.npy", _npy(ground_truth.stamps))
            self._put("gt/poses.npy", _npy(ground_truth.poses))
            header.gt_frame = ground_truth.frame
        header.keyframes = self.keyframes
        header.views = self.views
        header.n_frames = n
        self._put("header.json", json.dumps(header.__dict__, indent=1, default=_plain).encode())
        self.zip.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        """Close and delete the unfinished file."""
        self.zip.close()
        self.tmp.unlink(missing_ok=True)


class Record:
    """A record opened for reading: `header`, `frames`, `ground_truth`, and `keyframes()` (or
    `packets()`: keyframes and map views) one at a time."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordError(f"record not found: {self.path}")
        try:
            self.zip = zipfile.ZipFile(self.path)
            raw = json.loads(self.zip.read("header.json"))
        except (zipfile.BadZipFile, KeyError, ValueError) as e:
            raise RecordError(f"{self.path}: not a forest-slam record ({type(e).__name__}: {e}); "
                              f"write one with `forest-slam run --record FILE`") from None
        fmt, version = raw.get("format"), raw.get("version")
        if fmt != FORMAT or version not in _READS:
            raise RecordError(f"{self.path}: record format {fmt!r} version {version!r}; this forest-slam reads "
                              f"{FORMAT!r} versions {', '.join(map(str, _READS))}: record it again with "
                              f"`forest-slam run --record FILE`")
        try:
            self.header = RecordHeader(**raw)
        except TypeError as e:
            raise RecordError(f"{self.path}: damaged record header: {e}") from None
        self._members: dict[str, list[str]] = {}
        for n in self.zip.namelist():
            if n.startswith("kf/"):
                self._members.setdefault(n.rsplit("/", 1)[0] + "/", []).append(n)
        self.frames = self._read_frames()
        self.ground_truth = None
        if self.header.gt_frame is not None:
            self.ground_truth = Trajectory(self._array("gt/stamps.npy"), self._array("gt/poses.npy"),
                                           self.header.gt_frame)

    def _array(self, name: str) -> np.ndarray:
        try:
            return np.lib.format.read_array(io.BytesIO(self.zip.read(name)), allow_pickle=False)
        except (KeyError, ValueError, zipfile.BadZipFile) as e:
            raise RecordError(f"{self.path}: damaged record: {name}: {e}") from None

    def _image(self, name: str) -> np.ndarray:
        img = cv2.imdecode(np.frombuffer(self.zip.read(name), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise RecordError(f"{self.path}: damaged record: {name} is not a PNG image")
        return img

    def _read_frames(self) -> list[FrameRecord]:
        c = {name: self._array(f"frames/{name}.npy") for name in _FRAME_FIELDS}
        return [FrameRecord(int(c["index"][k]), float(c["stamp"][k]), c["T_w_c"][k].copy(),
                            None if c["ref_kf_id"][k] < 0 else int(c["ref_kf_id"][k]),
                            c["T_kf_c"][k].copy() if c["has_T_kf_c"][k] else None, str(c["status"][k]),
                            bool(c["ok"][k])) for k in range(len(c["index"]))]

    def keyframes(self) -> Iterator[Keyframe]:
        """The keyframe packets in the order Tracking made them, each with its images and disparity."""
        for meta in self.header.keyframes:
            yield self._keyframe(meta)

    def packets(self) -> Iterator[Keyframe | MapView]:
        """Keyframes and map views in the order Tracking made them (a map view after its keyframe)."""
        kfs, views = self.header.keyframes, self.header.views
        k = v = 0
        while k < len(kfs) or v < len(views):
            if v == len(views) or (k < len(kfs) and kfs[k]["frame_index"] <= views[v]["frame_index"]):
                yield self._keyframe(kfs[k])
                k += 1
            else:
                yield self._view(views[v])
                v += 1

    def _view(self, meta: dict[str, Any]) -> MapView:
        base = f"view/{meta['frame_index']:06d}/"
        return MapView(int(meta["frame_index"]), float(meta["stamp"]), int(meta["ref_kf_id"]),
                       self._array(base + "T_kf_c.npy"), self._array(base + "T_w_c.npy"),
                       self._image(base + "image_left.png"), self._image(base + "image_right.png"))

    def _keyframe(self, meta: dict[str, Any]) -> Keyframe:
        base = f"kf/{meta['id']:06d}/"
        a = {n[len(base):-4]: self._array(n) for n in self._members.get(base, []) if n.endswith(".npy")}
        matches = (Matches(a["match_idx0"], a["match_idx1"], a["match_confidence"]) if "match_idx0" in a else None)
        disparity = None
        if meta["disparity"] == "png_x16":
            d16 = self._image(base + "disparity.png")
            disparity = np.where(d16 > 0, d16.astype(np.float32) / 16.0, np.float32(np.nan)).astype(np.float32)
        elif meta["disparity"] == "npy":
            disparity = a["disparity"]
        return Keyframe(
            id=int(meta["id"]), frame_index=int(meta["frame_index"]), stamp=float(meta["stamp"]), T_w_c=a["T_w_c"],
            features=Features(a["keypoints_uv"], a["descriptors"], a["scores"], tuple(meta["image_size"])),
            stereo=StereoPoints(a["uv_right"], a["points_c"], a["valid"]), prev_kf_id=meta["prev_kf_id"],
            matches_prev=matches, T_prev_c=a.get("T_prev_c"),
            image_left=self._image(base + "image_left.png") if meta["image_left"] else None,
            image_right=self._image(base + "image_right.png") if meta["image_right"] else None,
            disparity=disparity, blur=None if meta.get("blur") is None else BlurEstimate(*meta["blur"]))

    def close(self) -> None:
        self.zip.close()
