"""Recorded stereo sequences: ROS1/ROS2 bags and image folders, read lazily as `StereoFrame`s.

A `Sequence` knows, once opened, which left/right images form pairs (by header stamp, within a
tolerance), which of them are selected (`start`, `end`, `stride`, `max_frames`), the calibration
and the ground truth interpolated at the image stamps; iterating it reads and decodes one pair
at a time, so a bag of tens of GB is never held in memory. Bad input is a `SequenceError` that
names the file and the problem. Readers never write anything.
"""

from __future__ import annotations

import abc
import heapq
import logging
import os
import re
import sqlite3
import struct
from collections import defaultdict
from io import BytesIO
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from forestslam.datasets.bagio import (
    COMPRESSED_IMAGE_TYPE,
    IMAGE_TYPE,
    POINTCLOUD2_TYPE,
    BagError,
    check_encoding,
    decode_image,
    normalize_msgtype,
    pose_from_msg,
)
from forestslam.datasets.calibration import StereoCalibration
from forestslam.config import DatasetConfig
from forestslam.errors import UserError
from forestslam.datasets.trajectory import Trajectory, TrajectoryError, read_stamp_lines
from frontend.geometry import inv_T
from frontend.types import StereoFrame

log = logging.getLogger(__name__)

#: Ground truth is interpolated only between poses at most this far apart (seconds).
GT_MAX_GAP_S = 1.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")


class SequenceError(UserError):
    """A sequence that cannot be read: names the file (and topic/frame) and what is wrong."""


def select_indices(n: int, cfg: DatasetConfig) -> np.ndarray:
    """Indices of the pairs a config selects from `n`: [start, end) with `stride`, at most `max_frames`."""
    start = cfg.start if cfg.start >= 0 else max(n + cfg.start, 0)
    end = n if cfg.end is None else (cfg.end if cfg.end >= 0 else n + cfg.end)
    idx = np.arange(min(start, n), min(max(end, 0), n), cfg.stride, dtype=np.int64)
    if cfg.max_frames is not None:
        idx = idx[: max(cfg.max_frames, 0)]
    return idx


def find_calibration_file(path: Path) -> Path | None:
    """`<stem>.calib.yaml` beside a bag file / bag or image folder, or `calib.yaml` inside a folder."""
    path = Path(path)
    name = path.stem if path.is_file() else path.name
    candidates = [path.with_name(f"{name}.calib.yaml")]
    if path.is_dir():
        candidates += [path / "calib.yaml", path / f"{name}.calib.yaml"]
    return next((c for c in candidates if c.is_file()), None)


def load_calibration_file(path: Path) -> StereoCalibration:
    """A calibration YAML (top-level `calibration:` mapping, or the mapping itself), or a Kalibr camchain."""
    from forestslam.datasets.kalibr import read_calibration

    return StereoCalibration.from_config(read_calibration(path))


def _size_of(shape_wh: tuple[int, int]) -> np.ndarray:
    """A zero-byte array of the given (width, height), for StereoCalibration.check_image_size."""
    w, h = shape_wh
    return np.broadcast_to(np.uint8(0), (h, w))


class Sequence(abc.ABC):
    """A stereo sequence, iterated lazily as `StereoFrame(index, stamp, left, right)`.

    Images are HxWx3 uint8 RGB (grey and Bayer sources are converted, see `bagio.decode_image`),
    raw (not rectified). `index` runs 0..len-1 over the selected pairs; `pair_indices[index]` is
    the pair's position among all pairs of the source. Attributes:

    - `calibration`: `StereoCalibration` or None;
    - `ground_truth`: `Trajectory` of the left camera (frame "left_camera") at the stamps of the
      selected frames that ground truth covers, or None (no ground truth, or no calibration to
      map body poses to the camera); `ground_truth_body`: the same for the body;
    - `stamps`: (len,) float64 seconds of the selected frames (left image header stamps);
    - `metadata`: path, format, n_pairs (all pairs), n_frames (selected), topics, image_size
      (width, height), duration_s, path_length_m (camera ground truth of the selected frames);
    - `stats`: counts of left/right images, unpaired_left, unpaired_right, duplicates, dropped
      (= unpaired + duplicates: images in the source that no frame uses), frames_without_gt.
    """

    path: Path
    calibration: StereoCalibration | None
    ground_truth: Trajectory | None
    ground_truth_body: Trajectory | None
    stamps: np.ndarray
    pair_indices: np.ndarray
    metadata: dict[str, Any]
    stats: dict[str, int]

    def __len__(self) -> int:
        return int(len(self.stamps))

    def __iter__(self) -> Iterator[StereoFrame]:
        return self._iter_frames()

    @abc.abstractmethod
    def _iter_frames(self) -> Iterator[StereoFrame]:
        """Read, decode and yield the selected frames in order."""

    def lidar_topic_problem(self) -> str | None:
        """Why `lidar_messages` cannot give sweeps of `dataset.lidar_topic` (None: it can)."""
        return f"{self.path}: an image folder has no LiDAR topic"

    def lidar_messages(self) -> Iterator[Any]:
        """The `sensor_msgs/PointCloud2` messages on `dataset.lidar_topic` over the selected frames."""
        raise SequenceError(self.lidar_topic_problem() or f"{self.path}: no LiDAR messages")

    # --- shared set-up ----------------------------------------------------------------------
    def _init_common(self, path: Path, cfg: DatasetConfig, calibration: StereoCalibration | None) -> None:
        self.path = Path(path)
        self.cfg = cfg
        self.calibration = calibration
        self.ground_truth = None
        self.ground_truth_body = None
        self.metadata = {"path": str(self.path)}
        self.stats = {}

    def _load_calibration_beside(self) -> None:
        if self.calibration is not None:
            return
        f = find_calibration_file(self.path)
        if f is not None:
            self.calibration = load_calibration_file(f)
            self.metadata["calibration_file"] = str(f)
            log.info("%s: calibration from %s", self.path, f)

    def _check_calibration_size(self, size_wh: tuple[int, int], source: str) -> None:
        if self.calibration is not None:
            self.calibration.check_image_size(_size_of(size_wh), source)

    def _set_ground_truth(self, gt: Trajectory | None, is_body: bool, query: np.ndarray | None = None) -> None:
        """Interpolate `gt` (body or left-camera poses) at the selected stamps.

        `query` are the frame stamps in `gt`'s time base when that is shifted (bags interpolate
        relative to the first ground-truth stamp, in exact nanoseconds, so that float64 seconds
        since 1970 do not cost precision); the result carries the frames' own `stamps`.
        """
        self.stats["frames_without_gt"] = 0
        if gt is None or len(gt) == 0 or len(self) == 0:
            return
        order = np.argsort(gt.stamps, kind="stable")
        gt = Trajectory(gt.stamps[order], gt.poses[order], gt.frame)
        T_body_cam = self.calibration.T_body_cam if self.calibration is not None else None
        body_name = self.calibration.body_name if self.calibration is not None else "body"
        interp, covered = gt.interpolate(self.stamps if query is None else query, max_gap_s=GT_MAX_GAP_S)
        interp = Trajectory(self.stamps[covered], interp.poses, interp.frame)
        n_miss = int((~covered).sum())
        self.stats["frames_without_gt"] = n_miss
        if n_miss:
            log.warning("%s: ground truth does not cover %d of %d frames (outside its time span or in "
                        "gaps over %.1f s); they have no ground-truth pose", self.path, n_miss, len(self),
                        GT_MAX_GAP_S)
        if len(interp) == 0:
            return
        if is_body:
            self.ground_truth_body = Trajectory(interp.stamps, interp.poses, body_name)
            if T_body_cam is not None:
                self.ground_truth = self.ground_truth_body.transformed(T_right=T_body_cam, frame="left_camera")
            else:
                log.warning("%s: no calibration, so the body ground truth cannot be mapped to the camera "
                            "(T_body_cam); ground_truth is None, ground_truth_body is set", self.path)
        else:
            self.ground_truth = Trajectory(interp.stamps, interp.poses, "left_camera")
            if T_body_cam is not None:
                self.ground_truth_body = self.ground_truth.transformed(T_right=inv_T(T_body_cam), frame=body_name)
        ref = self.ground_truth if self.ground_truth is not None else self.ground_truth_body
        self.metadata["path_length_m"] = ref.path_length()
        self.metadata["gt_frames"] = len(ref)

    def _find_stamp_gaps(self) -> None:
        """Steps between selected frames longer than `max_gap_periods` frame periods (the median
        step): logged, counted in `stats` (stamp_gaps, frames_in_gaps) and listed in `stamp_gaps`.
        The tracker's motion model scales its prediction by the actual time step over a gap."""
        self.stamp_gaps: list[dict[str, Any]] = []
        self.stats["stamp_gaps"] = 0
        self.stats["frames_in_gaps"] = 0
        if len(self.stamps) < 3:
            return
        dt = np.diff(self.stamps)
        period = float(np.median(dt))
        if not period > 0:
            return
        for k in np.flatnonzero(dt > self.cfg.max_gap_periods * period):
            missing = int(round(dt[k] / period)) - 1
            self.stamp_gaps.append({"after_frame": int(k), "from_stamp": float(self.stamps[k]),
                                    "to_stamp": float(self.stamps[k + 1]), "gap_s": float(dt[k]),
                                    "periods": float(dt[k] / period), "frames_missing": missing})
        if self.stamp_gaps:
            self.stats["stamp_gaps"] = len(self.stamp_gaps)
            self.stats["frames_in_gaps"] = sum(g["frames_missing"] for g in self.stamp_gaps)
            log.warning("%s: %d stamp gap(s) longer than %.1f frame periods (%.4f s), about %d frames missing: %s",
                        self.path, len(self.stamp_gaps), self.cfg.max_gap_periods, period,
                        self.stats["frames_in_gaps"],
                        ", ".join(f"after frame {g['after_frame']} ({g['gap_s']:.3f} s)" for g in self.stamp_gaps[:10]))

    def _finish_metadata(self, n_pairs: int) -> None:
        self._find_stamp_gaps()
        self.metadata["n_pairs"] = int(n_pairs)
        self.metadata["n_frames"] = len(self)
        self.metadata["duration_s"] = float(self.stamps[-1] - self.stamps[0]) if len(self) else 0.0
        if len(self):
            self.metadata["start_stamp"] = float(self.stamps[0])
            self.metadata["end_stamp"] = float(self.stamps[-1])
        self.stats["selected"] = len(self)
        unpaired = self.stats.get("unpaired_left", 0) + self.stats.get("unpaired_right", 0)
        if unpaired:
            log.warning("%s: %d left and %d right images have no partner within %.4f s and are skipped",
                        self.path, self.stats.get("unpaired_left", 0), self.stats.get("unpaired_right", 0),
                        self.cfg.pair_tolerance_s)
        dup = self.stats.get("duplicates", 0)
        if dup:
            log.warning("%s: %d images repeat the header stamp of an earlier image on their topic and are "
                        "skipped", self.path, dup)

    def _select_or_fail(self, n_pairs: int) -> np.ndarray:
        idx = select_indices(n_pairs, self.cfg)
        if len(idx) == 0:
            c = self.cfg
            raise SequenceError(f"{self.path}: start={c.start}, end={c.end}, stride={c.stride}, "
                                f"max_frames={c.max_frames} select no frames of the {n_pairs} stereo pairs")
        return idx


# --- ROS bags --------------------------------------------------------------------------------
def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    errs: tuple[type[BaseException], ...] = (AnyReaderError, ReaderError1, ReaderError2, SerdeError, TypesysError,
                                             sqlite3.DatabaseError, struct.error, EOFError, OSError)
    try:  # rosbags reads ROS2 sqlite3 storage through apsw when it is installed
        import apsw

        errs += (apsw.Error,)
    except ImportError:
        pass
    return errs


def _own_errors() -> tuple[type[BaseException], ...]:
    """Errors that already say what is wrong (passed on as they are, not as a damaged bag)."""
    from forestslam.errors import user_error_types

    return (SequenceError, *user_error_types())


class CorruptChunk(Exception):
    """A chunk of a ROS1 bag that cannot be read: its byte offset and why."""

    def __init__(self, pos: int, reason: str) -> None:
        super().__init__(f"corrupt chunk at byte {pos} ({reason})")
        self.pos = pos
        self.reason = reason


def _why(err: BaseException) -> str:
    text = str(err).strip()
    return f"{type(err).__name__}: {text}" if text else f"malformed record, {type(err).__name__}"


class _TolerantReader1Mixin:
    """What `TolerantReader1` changes in rosbags' ROS1 `Reader` (see `_tolerant_reader1_class`)."""

    skip = False

    def _bad(self, pos: int, err: BaseException) -> None:
        """Chunk `pos` cannot be read: raise `CorruptChunk`, or with `skip` record it (once)."""
        if not self.skip:
            raise CorruptChunk(pos, _why(err)) from None
        if pos not in self.damaged:
            self.damaged[pos] = _why(err)
            log.warning("%s: skipping corrupt chunk at byte %d (%s)", self.path, pos, _why(err))

    def open(self) -> None:  # as rosbags' Reader.open, with the per-chunk part guarded
        self.damaged: dict[int, str] = {}
        self.lost: dict[int, int] = defaultdict(int)
        infos_ok = False
        try:
            self._read_bag_index()
            infos_ok = True
            self._read_chunk_indexes()
        except CorruptChunk:
            self._close_quietly()
            raise
        except Exception as e:
            self._close_quietly()
            where = "bag index (connections and chunk infos at the end of the file)" if not infos_ok else "bag"
            from rosbags.rosbag1 import ReaderError

            raise ReaderError(f"{where} is damaged: {_why(e)}") from None

    def _read_bag_index(self) -> None:
        """Open the file, check its magic and bag header, read the connections and chunk infos."""
        from rosbags.rosbag1.reader import Header, RecordType

        self.bio = self.path.open("rb")
        magic = self.bio.readline().decode(errors="replace")
        if not re.match(r"#ROSBAG V2.0\n", magic):
            from rosbags.rosbag1 import ReaderError

            raise ReaderError("not a ROS1 bag v2.0 (file magic is invalid)")
        header = Header.read(self.bio, RecordType.BAGHEADER)
        index_pos = header.get_uint64("index_pos")
        conn_count = header.get_uint32("conn_count")
        chunk_count = header.get_uint32("chunk_count")
        if index_pos == 0:
            from rosbags.rosbag1 import ReaderError

            raise ReaderError("Bag is not indexed, reindex before reading.")
        self.bio.seek(index_pos)
        self.connections = [self.read_connection() for _ in range(conn_count)]
        self.chunk_infos = [self.read_chunk_info() for _ in range(chunk_count)]

    def _read_chunk_indexes(self) -> None:
        """Read every chunk's header and index (`_bad` for those that fail); set `indexes` and the
        connections' message counts from the chunks that were read."""
        from rosbags.interfaces import Connection

        self.chunks = {}
        indexes: dict[int, list] = defaultdict(list)
        for info in self.chunk_infos:
            part = self._read_chunk_index(info)
            if part is None:
                continue
            for cid, entries in part.items():
                indexes[cid] += entries
        self.indexes = {x.id: sorted(indexes[x.id]) for x in self.connections}
        self.connections = [Connection(*x[0:5], len(self.indexes[x.id]), *x[6:]) for x in self.connections]

    def _read_chunk_index(self, info) -> dict[int, list] | None:
        """The index entries ({connection id: entries}) of the chunk `info` describes, checked
        against its message counts; None when it is corrupt (`_bad`, its messages counted `lost`)."""
        part: dict[int, list] = defaultdict(list)
        try:
            self.bio.seek(info.pos)
            self.chunks[info.pos] = self.read_chunk()
            for _ in range(len(info.connection_counts)):
                self.read_index_data(info.pos, part)
            for cid, n in info.connection_counts.items():
                if len(part.get(cid, ())) != n:
                    raise ValueError(f"index lists {len(part.get(cid, ()))} messages of "
                                     f"connection {cid}, chunk info {n}")
        except Exception as e:  # noqa: BLE001 - any parse failure is a corrupt chunk
            self.chunks.pop(info.pos, None)
            self._bad(info.pos, e)
            for cid, n in info.connection_counts.items():
                self.lost[cid] += n
            return None
        return part

    def _close_quietly(self) -> None:
        bio, self.bio = self.bio, None
        if bio is not None:
            bio.close()

    def messages(self, connections=(), start=None, stop=None):
        """As rosbags' `Reader.messages`; a message that cannot be read makes its chunk `_bad`
        (with `skip`, the rest of that chunk is skipped)."""
        assert self.bio
        if not connections:
            connections = self.connections
        connmap = {x.id: x for x in self.connections}
        indexes = [self.indexes[x.id] for x in connections]
        bad: set[int] = set(self.damaged)
        for entry in heapq.merge(*indexes):
            if start is not None and entry.time < start:
                continue
            if stop is not None and entry.time >= stop:
                return
            if entry.chunk_pos in bad:
                continue
            try:
                connection, data = self._read_message(entry, connmap)
            except Exception as e:  # noqa: BLE001
                self._bad(entry.chunk_pos, e)
                bad.add(entry.chunk_pos)
                continue
            yield connection, entry.time, data

    def _read_message(self, entry, connmap: dict):
        """(connection, serialised message) of index `entry`, checked against the entry."""
        from rosbags.rosbag1.reader import Header, RecordType, read_bytes, read_uint32

        if self.current_chunk[0] != entry.chunk_pos:
            self.current_chunk[1].close()
            self.current_chunk = (-1, BytesIO())
            ch = self.chunks[entry.chunk_pos]
            self.bio.seek(ch.datapos)
            raw = read_bytes(self.bio, ch.datasize)
            self.current_chunk = (entry.chunk_pos, BytesIO(ch.decompressor(raw)))
        chunk = self.current_chunk[1]
        chunk.seek(entry.offset)
        while True:
            header = Header.read(chunk)
            have = header.get_uint8("op")
            if have != RecordType.CONNECTION:
                break
            chunk.seek(read_uint32(chunk), 1)
        if have != RecordType.MSGDATA:
            raise ValueError(f"expected a message record at offset {entry.offset}, found op {have}")
        data = read_bytes(chunk, read_uint32(chunk))
        connection = connmap[header.get_uint32("conn")]
        t = header.get_time("time")
        if t != entry.time or connection.id not in connmap:
            raise ValueError(f"message at offset {entry.offset} does not match the index")
        return connection, data


def _tolerant_reader1_class():
    """A rosbags ROS1 reader that checks each chunk separately: an unreadable chunk (record
    header, index or data) raises `CorruptChunk` naming its byte offset, or, with `skip`, is
    recorded in `damaged` ({offset: reason}) with `lost` ({connection id: messages}) and skipped."""
    from rosbags.rosbag1 import Reader

    class TolerantReader1(_TolerantReader1Mixin, Reader):
        pass

    return TolerantReader1


def _damaged(path: Path, err: BaseException, doing: str) -> SequenceError:
    if isinstance(err, CorruptChunk):
        return SequenceError(f"{path}: {err}; the file is damaged: copy it again from its source, or try "
                             f"`rosbag reindex`; --skip-corrupt reads the rest and counts the frames lost")
    hint = ""
    if path.suffix == ".bag":
        hint = (" (a ROS1 recording that was cut off or damaged can often be repaired with `rosbag reindex`, "
                "or copy it again from its source)")
    return SequenceError(f"{path}: cannot {doing} this bag, it is truncated or corrupt: {_why(err)}{hint}")


def _raw_header_stamp_ns(raw: bytes | memoryview, is2: bool) -> int:
    """Header stamp of a serialised message whose first field is std_msgs/Header, in nanoseconds.

    ROS1: uint32 seq, uint32 sec, uint32 nsec. CDR: 4-byte encapsulation (byte 1: 1 little-, 0
    big-endian), int32 sec, uint32 nanosec. Reading it avoids deserialising whole images.
    """
    if is2:
        endian = "<" if raw[1] == 1 else ">"
        sec, nsec = struct.unpack_from(endian + "iI", raw, 4)
    else:
        _, sec, nsec = struct.unpack_from("<III", raw, 0)
    return int(sec) * 1_000_000_000 + int(nsec)


def pair_by_stamp(left_ns: np.ndarray, right_ns: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Pair two sorted stamp arrays: each left with the nearest unused right within `tol_ns`.

    Returns (i_left, i_right) index arrays of the pairs (increasing). A left image whose nearest
    right is closer to another left image loses it (so one dropped frame never shifts the pairing).
    """
    pl, pr = [], []
    j = 0
    nl, nr = len(left_ns), len(right_ns)
    for i in range(nl):
        t = left_ns[i]
        while j < nr and right_ns[j] < t - tol_ns:
            j += 1
        if j >= nr:
            break
        # best right candidate at or after j within tolerance
        best = None
        k = j
        while k < nr and right_ns[k] <= t + tol_ns:
            if best is None or abs(int(right_ns[k]) - int(t)) < abs(int(right_ns[best]) - int(t)):
                best = k
            k += 1
        if best is None:
            continue
        # does the next left image want this right one more?
        if i + 1 < nl and abs(int(left_ns[i + 1]) - int(right_ns[best])) < abs(int(t) - int(right_ns[best])):
            continue
        pl.append(i)
        pr.append(best)
        j = best + 1
    return np.asarray(pl, np.int64), np.asarray(pr, np.int64)


def _sorted_unique_stamps(stamps: list[tuple[int, int]]) -> tuple[np.ndarray, int]:
    """(N,2) (header ns, log ns) rows sorted by header stamp, repeated header stamps dropped
    (the first kept), and how many were dropped."""
    a = np.asarray(stamps, np.int64).reshape(-1, 2)
    a = a[np.argsort(a[:, 0], kind="stable")]
    keep = np.ones(len(a), bool)
    keep[1:] = a[1:, 0] != a[:-1, 0]
    return a[keep], int((~keep).sum())


class BagSequence(Sequence):
    """A ROS1 `.bag` file or a ROS2 bag directory, read through `rosbags.highlevel.AnyReader`.

    Left/right images (`sensor_msgs/Image` or `CompressedImage`) on the configured topics are
    paired by header stamp within `pair_tolerance_s`; the frame stamp is the left image's.
    Ground truth (`geometry_msgs/PoseStamped` body poses on `gt_topic`) is interpolated at the
    frame stamps (linear + SLERP) and mapped to the left camera with `T_body_cam`. Opening the
    bag reads it once (stamps only, images are not decoded); each iteration reads it again.
    """

    def __init__(self, path: str | os.PathLike, dataset_cfg: DatasetConfig | None = None,
                 calibration: StereoCalibration | None = None) -> None:
        path = Path(path)
        self._init_common(path, dataset_cfg or DatasetConfig(), calibration)
        if not path.exists():
            raise SequenceError(f"bag not found: {path}")
        self.format = "ros2" if path.is_dir() else "ros1"
        if self.format == "ros1" and path.suffix != ".bag":
            raise SequenceError(f"{path}: a ROS1 bag file must be named *.bag (ROS2 bags are folders "
                                f"with metadata.yaml)")
        if self.format == "ros2" and not (path / "metadata.yaml").is_file():
            raise SequenceError(f"{path}: not a ROS2 bag (no metadata.yaml in the folder)")
        self.metadata["format"] = self.format
        self._load_calibration_beside()
        self._index()

    # --- opening -------------------------------------------------------------------------------
    def _reader(self):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        default = get_typestore(Stores.ROS1_NOETIC if self.format == "ros1" else Stores.ROS2_HUMBLE)
        reader = AnyReader([self.path], default_typestore=default)
        if self.format == "ros1":
            r1 = _tolerant_reader1_class()(self.path)
            r1.skip = self.cfg.skip_corrupt
            reader.readers = [r1]
        return reader

    def _topic_listing(self, reader) -> str:
        by_topic: dict[str, list] = {}
        for c in reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        if not by_topic:
            return "(none)"
        return ", ".join(f"{t} [{normalize_msgtype(cs[0].msgtype)}, {sum(c.msgcount for c in cs)} msgs]"
                         for t, cs in sorted(by_topic.items()))

    def _conns(self, reader, topic: str, role: str, required: bool):
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            if required:
                raise SequenceError(f"{self.path}: {role} topic {topic} is not in the bag; the bag has: "
                                    f"{self._topic_listing(reader)} (set dataset.{role}_topic)")
            return []
        types = {normalize_msgtype(c.msgtype) for c in conns}
        if role in ("left", "right") and not types <= {IMAGE_TYPE, COMPRESSED_IMAGE_TYPE}:
            raise SequenceError(f"{self.path}: {role} topic {topic} holds {', '.join(sorted(types))}, "
                                f"expected sensor_msgs/Image or sensor_msgs/CompressedImage")
        return conns

    def _index(self) -> None:
        try:
            with self._reader() as reader:
                self._index_open(reader)
                self._note_damage(reader)
        except _own_errors():
            raise
        except (CorruptChunk, *_reader_errors()) as e:
            raise _damaged(self.path, e, "read") from None
        except Exception as e:  # noqa: BLE001 - rosbags asserts on some damaged records
            raise _damaged(self.path, e, "read") from None

    def _note_damage(self, reader) -> None:
        """Count what skipped corrupt chunks cost (skip_corrupt): chunks, images per side, frames."""
        r1 = reader.readers[0] if self.format == "ros1" else None
        damaged = getattr(r1, "damaged", {})
        if not damaged:
            return
        lost = getattr(r1, "lost", {})
        cfg = self.cfg
        per = {"left": 0, "right": 0}
        for c in reader.connections:
            for side, topic in (("left", cfg.left_topic), ("right", cfg.right_topic)):
                if c.topic == topic:
                    per[side] += int(lost.get(c.id, 0))
        # images of skipped chunks whose index was still readable are not in `lost`: they show up as
        # unpaired images; a lost frame is a stereo pair that is missing either image
        frames_lost = max(per["left"], per["right"]) + max(self.stats.get("unpaired_left", 0),
                                                           self.stats.get("unpaired_right", 0))
        self.stats["corrupt_chunks"] = len(damaged)
        self.stats["frames_lost_to_corruption"] = int(frames_lost)
        self.metadata["corrupt_chunks"] = {int(k): v for k, v in sorted(damaged.items())}
        log.warning("%s: skipped %d corrupt chunk(s) at byte(s) %s; about %d frames lost", self.path,
                    len(damaged), ", ".join(str(k) for k in sorted(damaged)), frames_lost)

    def _index_open(self, reader) -> None:
        """Read the open bag once: topics, image stamps, the first pair's format and the ground
        truth; pair the images by stamp and select the frames."""
        self._note_topics(reader)
        lconns, rconns, gconns = self._stream_connections(reader)
        stamps, first, gt_t, gt_T = self._read_stamps(reader, lconns, rconns, gconns)
        self._check_first_pair(stamps, first)
        n_pairs = self._pair_and_select(stamps)
        self._finish_metadata(n_pairs)
        self._set_bag_ground_truth(gt_t, gt_T)
        log.info("%s: %d stereo pairs, %d selected, %dx%d, %s ground truth", self.path, n_pairs, len(self),
                 self.image_size[0], self.image_size[1], "with" if self.ground_truth_body is not None else "no")

    def _note_topics(self, reader) -> None:
        """The bag's topics into `metadata`; SequenceError for an empty bag or left topic == right topic."""
        cfg = self.cfg
        topics = {}
        for c in reader.connections:
            d = topics.setdefault(c.topic, {"type": normalize_msgtype(c.msgtype), "count": 0})
            d["count"] += c.msgcount
        self.metadata["topics"] = topics
        if sum(d["count"] for d in topics.values()) == 0:
            raise SequenceError(f"{self.path}: the bag is empty (no messages; topics: {self._topic_listing(reader)})")
        if cfg.left_topic == cfg.right_topic:
            raise SequenceError(f"{self.path}: left and right topics are the same ({cfg.left_topic}); set "
                                f"dataset.left_topic and dataset.right_topic to the two cameras' topics "
                                f"(the bag has: {self._topic_listing(reader)})")

    def _stream_connections(self, reader) -> tuple[list, list, list]:
        """The left, right and ground-truth connections (the last may be empty)."""
        cfg = self.cfg
        lconns = self._conns(reader, cfg.left_topic, "left", True)
        rconns = self._conns(reader, cfg.right_topic, "right", True)
        gconns = self._conns(reader, cfg.gt_topic, "gt", False) if cfg.gt_topic else []
        if cfg.gt_topic and not gconns:
            log.warning("%s: ground-truth topic %s is not in the bag; no ground truth", self.path, cfg.gt_topic)
        self.metadata.update(left_topic=cfg.left_topic, right_topic=cfg.right_topic,
                             gt_topic=cfg.gt_topic if gconns else None)
        return lconns, rconns, gconns

    def _read_stamps(self, reader, lconns: list, rconns: list, gconns: list):
        """One pass over the messages: (header ns, log ns) of every left and right image, the first
        image of each side deserialised, and the ground-truth stamps (ns) and poses."""
        lids = {c.id for c in lconns}
        gids = {c.id for c in gconns}
        is2 = self.format == "ros2"

        stamps: dict[str, list[tuple[int, int]]] = {"left": [], "right": []}  # (header ns, log ns)
        first: dict[str, Any] = {}
        gt_t, gt_T = [], []
        n_total = sum(c.msgcount for c in lconns + rconns + gconns)
        from tqdm import tqdm

        with tqdm(total=n_total, desc=f"indexing {self.path.name}", unit="msg", disable=None, leave=False) as bar:
            for conn, t_log, raw in reader.messages(connections=lconns + rconns + gconns):
                bar.update(1)
                if conn.id in gids:
                    msg = reader.deserialize(raw, conn.msgtype)
                    try:
                        gt_T.append(pose_from_msg(msg))
                    except (AttributeError, ValueError) as e:
                        raise SequenceError(f"{self.path}: ground-truth topic {conn.topic} message "
                                            f"{len(gt_t)}: cannot read a pose ({e})") from None
                    gt_t.append(int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec))
                    continue
                side = "left" if conn.id in lids else "right"
                if side not in first:
                    first[side] = reader.deserialize(raw, conn.msgtype)
                    st = first[side].header.stamp
                    ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
                else:
                    ns = _raw_header_stamp_ns(raw, is2)
                stamps[side].append((ns, int(t_log)))
        return stamps, first, gt_t, gt_T

    def _check_first_pair(self, stamps: dict[str, list], first: dict[str, Any]) -> None:
        """Image counts, encodings and size from the first image of each side; SequenceError when
        a side has no images, an encoding is unsupported or the sizes differ (or from the calibration)."""
        cfg = self.cfg
        self.metadata["n_left"] = len(stamps["left"])
        self.metadata["n_right"] = len(stamps["right"])
        if not stamps["left"] or not stamps["right"]:
            raise SequenceError(f"{self.path}: no stereo pairs: {len(stamps['left'])} images on {cfg.left_topic}, "
                                f"{len(stamps['right'])} on {cfg.right_topic}")
        # image format of the first pair (later images are checked as they are decoded)
        sizes = {side: self._first_image_size(side, topic, first[side])
                 for side, topic in (("left", cfg.left_topic), ("right", cfg.right_topic))}
        if sizes["left"] != sizes["right"]:
            raise SequenceError(f"{self.path}: left images ({cfg.left_topic}) are {sizes['left'][0]}x"
                                f"{sizes['left'][1]} but right images ({cfg.right_topic}) are "
                                f"{sizes['right'][0]}x{sizes['right'][1]}")
        self.image_size = sizes["left"]
        self.metadata["image_size"] = list(self.image_size)
        self._check_calibration_size(self.image_size, f"{self.path} topic {cfg.left_topic}")

    def _first_image_size(self, side: str, topic: str, m) -> tuple[int, int]:
        """(width, height) of image message `m`, its encoding checked and noted in `metadata`."""
        if hasattr(m, "encoding"):
            try:
                check_encoding(str(m.encoding), f"{self.path} topic {topic}")
            except BagError as e:
                raise SequenceError(str(e)) from None
            size = (int(m.width), int(m.height))
            self.metadata[f"{side}_encoding"] = str(m.encoding)
        else:
            img = decode_image(m, f"{self.path} topic {topic}")
            size = (img.shape[1], img.shape[0])
            self.metadata[f"{side}_encoding"] = f"compressed/{m.format}"
        return size

    def _pair_and_select(self, stamps: dict[str, list]) -> int:
        """Pair the images by header stamp (duplicates dropped), count what did not pair in `stats`,
        select the frames and set their stamps; returns the number of pairs."""
        cfg = self.cfg
        arrs, dups = {}, 0
        for side in ("left", "right"):
            arrs[side], n_dup = _sorted_unique_stamps(stamps[side])
            dups += n_dup
        tol_ns = int(round(cfg.pair_tolerance_s * 1e9))
        il, ir = pair_by_stamp(arrs["left"][:, 0], arrs["right"][:, 0], tol_ns)
        n_pairs = len(il)
        self.stats = {"n_left": len(stamps["left"]), "n_right": len(stamps["right"]), "pairs": n_pairs,
                      "unpaired_left": len(arrs["left"]) - n_pairs, "unpaired_right": len(arrs["right"]) - n_pairs,
                      "duplicates": dups}
        self.stats["dropped"] = self.stats["unpaired_left"] + self.stats["unpaired_right"] + dups
        if n_pairs == 0:
            raise SequenceError(
                f"{self.path}: no stereo pairs: none of the {len(arrs['left'])} images on {cfg.left_topic} has an "
                f"image on {cfg.right_topic} within pair_tolerance_s={cfg.pair_tolerance_s} s")
        sel = self._select_or_fail(n_pairs)
        self.pair_indices = sel
        L = arrs["left"][il[sel]]
        R = arrs["right"][ir[sel]]
        self._left_ns = L[:, 0].copy()
        self._right_ns = R[:, 0].copy()
        self._log_range = (int(min(L[:, 1].min(), R[:, 1].min())), int(max(L[:, 1].max(), R[:, 1].max())))
        sec, nsec = np.divmod(self._left_ns, 1_000_000_000)
        self.stamps = sec.astype(np.float64) + nsec.astype(np.float64) * 1e-9  # as header_stamp_s
        return n_pairs

    def _set_bag_ground_truth(self, gt_t: list[int], gt_T: list[np.ndarray]) -> None:
        """The ground truth from the bag's pose messages (stamps in ns), interpolated at the frames."""
        gt, query = None, None
        if gt_t:
            t_ns = np.asarray(gt_t, np.int64)
            origin = int(t_ns.min())
            gt = Trajectory((t_ns - origin).astype(np.float64) * 1e-9, np.stack(gt_T), "body")
            query = (self._left_ns - origin).astype(np.float64) * 1e-9
            self.metadata["gt_messages"] = len(gt_t)
        self._set_ground_truth(gt, is_body=True, query=query)

    # --- LiDAR -----------------------------------------------------------------------------------
    def lidar_topic_problem(self) -> str | None:
        topic = self.cfg.lidar_topic
        if not topic:
            return f"{self.path}: no LiDAR topic configured (dataset.lidar_topic is null)"
        info = self.metadata.get("topics", {}).get(topic)
        if info is None:
            return (f"{self.path}: LiDAR topic {topic} is not in the bag (set dataset.lidar_topic); "
                    f"the bag has: {', '.join(sorted(self.metadata.get('topics', {}))) or '(none)'}")
        if info["type"] != POINTCLOUD2_TYPE:
            return f"{self.path}: LiDAR topic {topic} holds {info['type']}, expected {POINTCLOUD2_TYPE}"
        if not info["count"]:
            return f"{self.path}: LiDAR topic {topic} has no messages"
        return None

    def lidar_messages(self) -> Iterator[Any]:
        """Deserialised PointCloud2 messages on `dataset.lidar_topic`, in bag order, logged from one
        second before the first selected frame to one second after the last."""
        problem = self.lidar_topic_problem()
        if problem:
            raise SequenceError(problem)
        start, stop = self._log_range
        try:
            with self._reader() as reader:
                conns = [c for c in reader.connections if c.topic == self.cfg.lidar_topic]
                for conn, _, raw in reader.messages(connections=conns, start=max(start - 10**9, 0),
                                                    stop=stop + 10**9 + 1):
                    yield reader.deserialize(raw, conn.msgtype)
        except _own_errors():
            raise
        except Exception as e:  # noqa: BLE001 - whatever a damaged record makes rosbags raise
            raise _damaged(self.path, e, f"read LiDAR topic {self.cfg.lidar_topic} of") from None

    # --- reading ---------------------------------------------------------------------------------
    def _iter_frames(self) -> Iterator[StereoFrame]:
        cfg = self.cfg
        want = {"left": {int(t): i for i, t in enumerate(self._left_ns)},
                "right": {int(t): i for i, t in enumerate(self._right_ns)}}
        pending: dict[int, list] = {}
        done: set[tuple[str, int]] = set()
        nxt = 0
        n = len(self)
        is2 = self.format == "ros2"
        w, h = self.image_size
        try:
            with self._reader() as reader:
                lconns = [c for c in reader.connections if c.topic == cfg.left_topic]
                rconns = [c for c in reader.connections if c.topic == cfg.right_topic]
                lids = {c.id for c in lconns}
                start, stop = self._log_range
                for conn, _, raw in reader.messages(connections=lconns + rconns, start=start, stop=stop + 1):
                    side = "left" if conn.id in lids else "right"
                    i = want[side].get(_raw_header_stamp_ns(raw, is2))
                    if i is None or (side, i) in done:
                        continue
                    done.add((side, i))
                    topic = conn.topic
                    src = f"{self.path} topic {topic} frame {i} (stamp {self.stamps[i]:.6f})"
                    try:
                        img = decode_image(reader.deserialize(raw, conn.msgtype), src, cfg.bayer_pattern)
                    except BagError as e:
                        raise SequenceError(str(e)) from None
                    if (img.shape[1], img.shape[0]) != (w, h):
                        raise SequenceError(f"{src}: image is {img.shape[1]}x{img.shape[0]} but the sequence's "
                                            f"images are {w}x{h} (inconsistent image sizes in the bag)")
                    slot = pending.setdefault(i, [None, None])
                    slot[0 if side == "left" else 1] = img
                    while nxt in pending and pending[nxt][0] is not None and pending[nxt][1] is not None:
                        left, right = pending.pop(nxt)
                        yield StereoFrame(nxt, float(self.stamps[nxt]), left, right, rectified=False)
                        nxt += 1
                    if nxt >= n:
                        return
        except _own_errors():
            raise
        except Exception as e:  # noqa: BLE001 - whatever a damaged record makes rosbags raise
            raise _damaged(self.path, e, f"read frame {nxt} of") from None
        if nxt < n:
            raise SequenceError(f"{self.path}: frame {nxt} (stamp {self.stamps[nxt]:.6f}) was indexed but not found "
                                f"when reading; has the bag changed since it was opened?")


# --- image folders -------------------------------------------------------------------------
def _natural_key(p: Path) -> list:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def _list_images(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                  key=_natural_key)


def _read_image(p: Path) -> np.ndarray:
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise SequenceError(f"{p}: cannot read this image file (damaged or not an image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class FolderSequence(Sequence):
    """An image folder: `left/` and `right/` image files (paired by sorted name), `times.txt` (one
    stamp in seconds per line, `#` comments allowed), optional `groundtruth.tum` (body poses when
    its header says `# frame: body` or the calibration's body name, else left-camera poses) and
    optional `calib.yaml` (or `<folder>.calib.yaml` beside the folder)."""

    def __init__(self, path: str | os.PathLike, dataset_cfg: DatasetConfig | None = None,
                 calibration: StereoCalibration | None = None) -> None:
        path = Path(path)
        self._init_common(path, dataset_cfg or DatasetConfig(), calibration)
        self.format = "folder"
        self.metadata["format"] = "folder"
        for sub in ("left", "right"):
            if not (path / sub).is_dir():
                raise SequenceError(f"{path}: image-folder sequence needs a {sub}/ folder (with left/, right/, times.txt)")
        lefts, rights = _list_images(path / "left"), _list_images(path / "right")
        times_p = path / "times.txt"
        if not times_p.is_file():
            raise SequenceError(f"{path}: times.txt is missing (one image stamp in seconds per line)")
        stamps = read_stamp_lines(times_p, SequenceError, commas=True)
        self.stats = {"n_left": len(lefts), "n_right": len(rights), "unpaired_left": 0, "unpaired_right": 0,
                      "duplicates": 0, "dropped": 0}
        if not lefts:
            raise SequenceError(f"{path / 'left'}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        if len(lefts) != len(rights):
            raise SequenceError(f"{path}: {len(lefts)} images in left/ but {len(rights)} in right/; "
                                f"they are paired by sorted name and must match one to one")
        if len(stamps) != len(lefts):
            raise SequenceError(f"{times_p}: {len(stamps)} stamps for {len(lefts)} image pairs")
        st = np.asarray(stamps, np.float64)
        if np.any(np.diff(st) <= 0):
            k = int(np.argmax(np.diff(st) <= 0)) + 1
            raise SequenceError(f"{times_p}: stamps must increase; line for pair {k} ({st[k]}) is not after {st[k - 1]}")
        self.metadata["topics"] = {"left": {"type": "images", "count": len(lefts)},
                                   "right": {"type": "images", "count": len(rights)}}
        self._load_calibration_beside()
        first = _read_image(lefts[0])
        self.image_size = (first.shape[1], first.shape[0])
        self.metadata["image_size"] = list(self.image_size)
        self._check_calibration_size(self.image_size, str(lefts[0]))
        n_pairs = len(lefts)
        self.stats["pairs"] = n_pairs
        sel = self._select_or_fail(n_pairs)
        self.pair_indices = sel
        self._files = [(lefts[k], rights[k]) for k in sel]
        self.stamps = st[sel]
        self._finish_metadata(n_pairs)
        gt_p = path / "groundtruth.tum"
        if gt_p.is_file():
            try:
                gt = Trajectory.read_tum(gt_p)
            except TrajectoryError as e:
                raise SequenceError(str(e)) from None
            body_names = {"body"} | ({self.calibration.body_name} if self.calibration is not None else set())
            is_body = gt.frame in body_names
            self.metadata["gt_file"] = str(gt_p)
            self._set_ground_truth(gt, is_body=is_body)
        else:
            self.stats["frames_without_gt"] = 0

    def _iter_frames(self) -> Iterator[StereoFrame]:
        w, h = self.image_size
        for i, (lp, rp) in enumerate(self._files):
            left, right = _read_image(lp), _read_image(rp)
            for p, img in ((lp, left), (rp, right)):
                if (img.shape[1], img.shape[0]) != (w, h):
                    raise SequenceError(f"{p} (frame {i}): image is {img.shape[1]}x{img.shape[0]} but the "
                                        f"sequence's images are {w}x{h} (inconsistent image sizes)")
            yield StereoFrame(i, float(self.stamps[i]), left, right, rectified=False)


def open_sequence(path: str | os.PathLike, dataset_cfg: DatasetConfig | None = None,
                  calibration: StereoCalibration | None = None) -> Sequence:
    """Open a ROS1 bag (`*.bag`), a ROS2 bag (folder with metadata.yaml, or its .db3/.mcap file)
    or an image folder (`left/`, `right/`, `times.txt`)."""
    p = Path(path)
    if not p.exists():
        raise SequenceError(f"sequence not found: {p}")
    if p.is_file():
        if p.suffix == ".bag":
            return BagSequence(p, dataset_cfg, calibration)
        if p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
            return BagSequence(p.parent, dataset_cfg, calibration)
        with open(p, "rb") as f:
            magic = f.read(13)
        if magic.startswith(b"#ROSBAG V2.0"):
            raise SequenceError(f"{p}: this is a ROS1 bag; rename it to end in .bag")
        raise SequenceError(f"{p}: not a sequence (expected a ROS1 *.bag file, a ROS2 bag folder or an image "
                            f"folder with left/, right/ and times.txt)")
    if (p / "metadata.yaml").is_file():
        return BagSequence(p, dataset_cfg, calibration)
    if (p / "left").is_dir() or (p / "right").is_dir() or (p / "times.txt").is_file():
        return FolderSequence(p, dataset_cfg, calibration)
    raise SequenceError(f"{p}: folder is neither a ROS2 bag (metadata.yaml) nor an image-folder sequence "
                        f"(left/, right/, times.txt)")
