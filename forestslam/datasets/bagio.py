"""ROS bag I/O with `rosbags`: message builders, an atomic bag writer, and image decoding.

Writing: `BagWriter` (ROS1 `.bag` file or ROS2 bag directory, connections registered lazily,
written under a temporary name and renamed on success) and `write_stereo_bag`, which streams
stereo frames and ground-truth poses in the BotanicGarden layout. Reading images:
`decode_image(msg, source)` turns a `sensor_msgs/Image` (or `CompressedImage`) into HxWx3 uint8
RGB whatever the encoding, so every reader yields the same kind of array.
"""

from __future__ import annotations

import contextlib
import functools
import sys
import heapq
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Iterable, Iterator, Literal

import cv2
import numpy as np

from forestslam.errors import UserError
from frontend.geometry import R_to_quat_xyzw
from frontend.io import atomic_path

log = logging.getLogger(__name__)

BagVersion = Literal["ros1", "ros2"]

#: Bayer encodings (ROS names) and the OpenCV demosaicing code that gives RGB. OpenCV >= 4.5
#: has unambiguous 4-letter aliases; the 2-letter names are shifted by one pixel (RGGB == "BG").
_BAYER_CV = {
    "bayer_rggb8": getattr(cv2, "COLOR_BayerRGGB2RGB", cv2.COLOR_BayerBG2RGB),
    "bayer_bggr8": getattr(cv2, "COLOR_BayerBGGR2RGB", cv2.COLOR_BayerRG2RGB),
    "bayer_gbrg8": getattr(cv2, "COLOR_BayerGBRG2RGB", cv2.COLOR_BayerGR2RGB),
    "bayer_grbg8": getattr(cv2, "COLOR_BayerGRBG2RGB", cv2.COLOR_BayerGB2RGB),
}
#: Channels of the 2x2 Bayer cell (row-major: (0,0), (0,1), (1,0), (1,1)); 0=R, 1=G, 2=B.
_BAYER_CELL = {"bayer_rggb8": (0, 1, 1, 2), "bayer_bggr8": (2, 1, 1, 0),
               "bayer_gbrg8": (1, 2, 0, 1), "bayer_grbg8": (1, 0, 2, 1)}
_BAYER_FROM_PATTERN = {"RG": "bayer_rggb8", "BG": "bayer_bggr8", "GR": "bayer_grbg8", "GB": "bayer_gbrg8"}
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3}
for _b in _BAYER_CV:
    _CHANNELS[_b] = 1

#: Encodings `decode_image` accepts ("8UC3" is read as BGR, as cv_bridge does).
SUPPORTED_ENCODINGS: tuple[str, ...] = tuple(_CHANNELS)
#: Encodings `image_msg` / `write_stereo_bag` can write from an RGB image.
WRITABLE_ENCODINGS: tuple[str, ...] = ("rgb8", "bgr8", "mono8", *_BAYER_CV)

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"


class BagError(UserError):
    """A bag that cannot be written or a message that cannot be decoded (names the bag/topic)."""


# --- type stores and stamps ------------------------------------------------------------------
@functools.lru_cache(maxsize=None)
def typestore_for(version: BagVersion):
    """The rosbags typestore used to build and serialise messages of a ROS1 or ROS2 bag."""
    from rosbags.typesys import Stores, get_typestore

    if version == "ros1":
        return get_typestore(Stores.ROS1_NOETIC)
    if version == "ros2":
        return get_typestore(Stores.ROS2_HUMBLE)
    raise ValueError(f"bag version must be 'ros1' or 'ros2', got {version!r}")


def normalize_msgtype(msgtype: str) -> str:
    """'sensor_msgs/Image' (ROS1 spelling) -> 'sensor_msgs/msg/Image' (rosbags' names)."""
    parts = msgtype.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return msgtype


def stamp_to_ns(stamp_s: float) -> int:
    """Seconds (float64) to integer nanoseconds, rounding the fraction only (float64 seconds
    since 1970 times 1e9 would lose up to ~100 ns)."""
    t = float(stamp_s)
    sec = int(np.floor(t))
    return sec * 1_000_000_000 + int(round((t - sec) * 1e9))


def stamp_to_sec_nsec(stamp_s: float) -> tuple[int, int]:
    """Seconds (float) to (sec, nanosec) with 0 <= nanosec < 1e9."""
    ns = stamp_to_ns(stamp_s)
    return ns // 1_000_000_000, ns % 1_000_000_000


def header_stamp_s(header: Any) -> float:
    """A message header's stamp in seconds (float64)."""
    return float(header.stamp.sec) + 1e-9 * float(header.stamp.nanosec)


def header_msg(stamp_s: float, frame_id: str, version: BagVersion, seq: int = 0):
    """A `std_msgs/Header` (ROS 2 headers have no `seq`)."""
    ts = typestore_for(version)
    sec, nsec = stamp_to_sec_nsec(stamp_s)
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    if version == "ros1":
        return Header(seq=int(seq), stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id)
    return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id)


# --- message builders ------------------------------------------------------------------------
def rgb_to_encoding(rgb: np.ndarray, encoding: str) -> np.ndarray:
    """Convert an HxWx3 uint8 RGB image to the pixel layout of `encoding` (HxWxC or HxW)."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 uint8 RGB image, got {rgb.dtype} {rgb.shape}")
    if encoding == "rgb8":
        return rgb
    if encoding == "bgr8":
        return np.ascontiguousarray(rgb[:, :, ::-1])
    if encoding == "mono8":
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    if encoding in _BAYER_CELL:
        h, w = rgb.shape[:2]
        if h % 2 or w % 2:
            raise ValueError(f"Bayer images need even width and height, got {w}x{h}")
        cell = _BAYER_CELL[encoding]
        out = np.empty((h, w), np.uint8)
        out[0::2, 0::2] = rgb[0::2, 0::2, cell[0]]
        out[0::2, 1::2] = rgb[0::2, 1::2, cell[1]]
        out[1::2, 0::2] = rgb[1::2, 0::2, cell[2]]
        out[1::2, 1::2] = rgb[1::2, 1::2, cell[3]]
        return out
    raise ValueError(f"cannot write encoding {encoding!r}; writable: {', '.join(WRITABLE_ENCODINGS)}")


def image_msg(stamp_s: float, rgb: np.ndarray, encoding: str = "rgb8", frame_id: str = "camera", *,
              version: BagVersion = "ros1", seq: int = 0, pad_bytes: int = 0):
    """A `sensor_msgs/Image` holding the RGB image `rgb` converted to `encoding`.

    `pad_bytes` adds that many zero bytes at the end of every row (step > width * channels), as
    some drivers do; readers must honour `step`.
    """
    px = rgb_to_encoding(rgb, encoding)
    h, w = px.shape[:2]
    row = px.reshape(h, -1)
    if pad_bytes:
        row = np.concatenate([row, np.zeros((h, int(pad_bytes)), np.uint8)], axis=1)
    ts = typestore_for(version)
    Image = ts.types[IMAGE_TYPE]
    return Image(header=header_msg(stamp_s, frame_id, version, seq), height=h, width=w, encoding=encoding,
                 is_bigendian=0, step=int(row.shape[1]), data=np.ascontiguousarray(row).reshape(-1))


def pose_stamped_msg(stamp_s: float, T_w_x: np.ndarray, frame_id: str = "world", *,
                     version: BagVersion = "ros1", seq: int = 0):
    """A `geometry_msgs/PoseStamped` of the 4x4 pose `T_w_x` (position, quaternion x y z w)."""
    ts = typestore_for(version)
    T = np.asarray(T_w_x, dtype=float)
    q = R_to_quat_xyzw(T[:3, :3])
    Point = ts.types["geometry_msgs/msg/Point"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    Pose = ts.types["geometry_msgs/msg/Pose"]
    PoseStamped = ts.types[POSE_STAMPED_TYPE]
    pose = Pose(position=Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
    return PoseStamped(header=header_msg(stamp_s, frame_id, version, seq), pose=pose)


#: numpy dtype -> sensor_msgs/PointField datatype
_POINTFIELD_TYPES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}


def pointcloud2_msg(stamp_s: float, fields: dict[str, np.ndarray], frame_id: str, *,
                    version: BagVersion = "ros1", seq: int = 0):
    """An unorganised (height 1) little-endian `sensor_msgs/PointCloud2` holding `fields` (name ->
    (N,) array, packed in the given order without padding, each with its own numpy type), e.g.
    the velodyne_pointcloud layout x y z intensity (float32), ring (uint16), time (float32)."""
    names = list(fields)
    arrays = [np.asarray(fields[k]).reshape(-1) for k in names]
    n = len(arrays[0]) if arrays else 0
    if any(len(a) != n for a in arrays):
        raise ValueError(f"point cloud fields differ in length: {[len(a) for a in arrays]}")
    dt = np.dtype([(k, "<" + a.dtype.str[1:]) for k, a in zip(names, arrays)])
    rec = np.empty(n, dt)
    for k, a in zip(names, arrays):
        rec[k] = a
    ts = typestore_for(version)
    PF = ts.types["sensor_msgs/msg/PointField"]
    pf = [PF(name=k, offset=int(dt.fields[k][1]), datatype=_POINTFIELD_TYPES[dt.fields[k][0].str[1:]], count=1)
          for k in names]
    return ts.types[POINTCLOUD2_TYPE](
        header=header_msg(stamp_s, frame_id, version, seq), height=1, width=n, fields=pf, is_bigendian=False,
        point_step=dt.itemsize, row_step=dt.itemsize * n, data=rec.view(np.uint8).reshape(-1), is_dense=True)


def pose_from_msg(msg: Any) -> np.ndarray:
    """4x4 T_w_x of a `geometry_msgs/PoseStamped` (also `Pose`, `PoseWithCovarianceStamped`,
    `nav_msgs/Odometry`: anything whose `.pose` or `.pose.pose` has position and orientation)."""
    from frontend.geometry import make_T, quat_xyzw_to_R

    pose = getattr(msg, "pose", msg)
    if hasattr(pose, "pose"):
        pose = pose.pose
    p, q = pose.position, pose.orientation
    qv = np.array([q.x, q.y, q.z, q.w], dtype=float)
    n = np.linalg.norm(qv)
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"invalid quaternion {qv.tolist()}")
    return make_T(quat_xyzw_to_R(qv / n), [p.x, p.y, p.z])


# --- writer ----------------------------------------------------------------------------------
@contextlib.contextmanager
def _atomic_dir(path: Path) -> Iterator[Path]:
    """Yield `tmpdir/<name>` for a writer that creates the directory `path`; move it in on success.

    The bag is built inside a hidden temporary folder beside `path` under its final name (rosbag2
    names its storage file after the folder), then renamed onto `path` (replacing an older one).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    holder = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        inner = holder / path.name
        yield inner
        if not inner.is_dir():
            raise FileNotFoundError(f"writer produced no bag directory for {path}")
        old = holder / f"{path.name}.old"
        had_old = path.exists() or path.is_symlink()
        if had_old:
            os.replace(path, old)
        try:
            os.replace(inner, path)
        except BaseException:
            if had_old:
                os.replace(old, path)
            raise
    finally:
        shutil.rmtree(holder, ignore_errors=True)


class BagWriter:
    """Write a ROS1 or ROS2 bag atomically, registering one connection per topic on first use.

        with BagWriter("out.bag") as bag:
            bag.write("/gt_poses", pose_stamped_msg(t, T), t)

    `version="ros1"` writes a `.bag` file; `"ros2"` a bag directory (rosbag2 metadata version 8,
    `storage` sqlite3 or mcap). `callerid`: the ROS1 connections' caller id. Nothing appears at
    `path` unless the `with` block finishes without an error. The one bag writer of the system
    (stereo bags, the run's slam bag).
    """

    def __init__(self, path: str | os.PathLike, version: BagVersion = "ros1", *,
                 storage: Literal["sqlite3", "mcap"] = "sqlite3", callerid: str | None = None) -> None:
        self.path = Path(path)
        self.version: BagVersion = version
        self.typestore = typestore_for(version)
        if version == "ros1" and self.path.suffix != ".bag":
            raise BagError(f"{self.path}: a ROS1 bag file name must end in .bag (rosbags readers rely on it)")
        self.storage = storage
        self.callerid = callerid
        self._cm: contextlib.AbstractContextManager | None = None
        self._writer = None
        self._conns: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> "BagWriter":
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

        if self.version == "ros1":
            self._cm = atomic_path(self.path)
            tmp = self._cm.__enter__()
            self._writer = Writer1(tmp)
        else:
            self._cm = _atomic_dir(self.path)
            tmp = self._cm.__enter__()
            plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer2(tmp, version=8, storage_plugin=plugin)
        try:
            self._writer.open()
        except BaseException:
            self._cm.__exit__(*sys.exc_info())
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        assert self._cm is not None and self._writer is not None
        try:
            self._writer.close()
        except BaseException:
            if exc_type is None:
                self._cm.__exit__(*sys.exc_info())
                raise
        self._cm.__exit__(exc_type, exc, tb)
        self._writer = None
        return False

    def connection(self, topic: str, msgtype: str, latched: bool = False):
        """The connection of `topic`, added on first use (one message type per topic); `latched`:
        a latched topic (ROS1 latching, ROS 2 transient-local QoS)."""
        msgtype = normalize_msgtype(msgtype)
        conn = self._conns.get(topic)
        if conn is None:
            if self._writer is None:
                raise RuntimeError("BagWriter is not open (use it as a context manager)")
            kw: dict[str, Any] = {}
            if self.version == "ros1":
                kw.update({"latching": 1} if latched else {}, **({"callerid": self.callerid} if self.callerid else {}))
            elif latched:
                kw["offered_qos_profiles"] = [_latched_qos()]
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore, **kw)
            self._conns[topic] = conn
            self.counts[topic] = 0
        elif normalize_msgtype(conn.msgtype) != msgtype:
            raise BagError(f"{self.path}: topic {topic} already holds {conn.msgtype}, cannot add {msgtype}")
        return conn

    def serialize(self, msg: Any, msgtype: str) -> bytes | memoryview:
        if self.version == "ros1":
            return self.typestore.serialize_ros1(msg, msgtype)
        return self.typestore.serialize_cdr(msg, msgtype)

    def write(self, topic: str, msg: Any, stamp_s: float | None = None, msgtype: str | None = None,
              latched: bool = False) -> None:
        """Write `msg` on `topic`; the bag time is `stamp_s` or the message header's stamp."""
        msgtype = normalize_msgtype(msgtype or msg.__msgtype__)
        if stamp_s is None:
            stamp_s = header_stamp_s(msg.header)
        conn = self.connection(topic, msgtype, latched)
        self._writer.write(conn, stamp_to_ns(stamp_s), self.serialize(msg, msgtype))
        self.counts[topic] += 1

    # builders bound to this bag's ROS version
    def image_msg(self, stamp_s: float, rgb: np.ndarray, encoding: str = "rgb8", frame_id: str = "camera", **kw):
        return image_msg(stamp_s, rgb, encoding, frame_id, version=self.version, **kw)

    def pose_stamped_msg(self, stamp_s: float, T_w_x: np.ndarray, frame_id: str = "world", **kw):
        return pose_stamped_msg(stamp_s, T_w_x, frame_id, version=self.version, **kw)


def _latched_qos():
    """The QoS of a latched ROS 2 topic (reliable, transient local, keep last 1)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(sec=0, nsec=0)
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=never, lifespan=never,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=never,
               avoid_ros_namespace_conventions=False)


def write_stereo_bag(path: str | os.PathLike, frames: Iterable[tuple[float, np.ndarray, np.ndarray]],
                     gt: Iterable[tuple[float, np.ndarray]] | None = None, *,
                     left_topic: str = "/dalsa_rgb/left/image_raw",
                     right_topic: str = "/dalsa_rgb/right/image_raw",
                     gt_topic: str = "/gt_poses", encoding: str = "rgb8", frame_id_gt: str = "world",
                     version: BagVersion = "ros1",
                     extra_msgs: Iterable[tuple[str, str, float, Any]] | None = None,
                     left_frame_id: str = "dalsa_rgb_left", right_frame_id: str = "dalsa_rgb_right",
                     pad_bytes: int = 0) -> dict[str, int]:
    """Write a stereo bag in the BotanicGarden layout; returns the message count per topic.

    `frames` yields `(stamp_s, left_rgb, right_rgb)` (HxWx3 uint8) and is consumed lazily; `gt`
    yields `(stamp_s, T_w_body)` written as `geometry_msgs/PoseStamped`; `extra_msgs` yields
    `(topic, msgtype, stamp_s, msg)` with messages built for this bag's `version`. Each stream
    should be in time order; they are merged by stamp so the bag is in time order too.
    """
    if encoding not in WRITABLE_ENCODINGS:
        raise BagError(f"{path}: cannot write encoding {encoding!r}; writable: {', '.join(WRITABLE_ENCODINGS)}")

    def tag_frames():
        for k, (t, left, right) in enumerate(frames):
            yield float(t), 0, k, ("frame", left, right)

    def tag_gt():
        for k, (t, T) in enumerate(gt or ()):
            yield float(t), 1, k, ("gt", T)

    def tag_extra():
        for k, (topic, msgtype, t, msg) in enumerate(extra_msgs or ()):
            yield float(t), 2, k, ("extra", topic, msgtype, msg)

    with BagWriter(path, version) as bag:
        for t, _, k, item in heapq.merge(tag_frames(), tag_gt(), tag_extra(), key=lambda x: (x[0], x[1], x[2])):
            if item[0] == "frame":
                _, left, right = item
                bag.write(left_topic, bag.image_msg(t, left, encoding, left_frame_id, seq=k, pad_bytes=pad_bytes), t)
                bag.write(right_topic, bag.image_msg(t, right, encoding, right_frame_id, seq=k, pad_bytes=pad_bytes), t)
            elif item[0] == "gt":
                bag.write(gt_topic, bag.pose_stamped_msg(t, item[1], frame_id_gt, seq=k), t)
            else:
                _, topic, msgtype, msg = item
                bag.write(topic, msg, t, msgtype)
        counts = dict(bag.counts)
    log.info("wrote %s (%s): %s", path, version, ", ".join(f"{k}: {v}" for k, v in counts.items()))
    return counts


# --- decoding --------------------------------------------------------------------------------
def _encoding_error(source: str, encoding: str) -> BagError:
    return BagError(f"{source}: unsupported image encoding {encoding!r}; supported: "
                    f"{', '.join(SUPPORTED_ENCODINGS)} (and sensor_msgs/CompressedImage jpeg/png)")


def check_encoding(encoding: str, source: str) -> None:
    """Raise `BagError` naming `source` if `decode_image` cannot read `encoding`."""
    if encoding not in _CHANNELS:
        raise _encoding_error(source, encoding)


def decode_image(msg: Any, source: str, bayer_pattern: str | None = None) -> np.ndarray:
    """Decode a `sensor_msgs/Image` (or `CompressedImage`) into an HxWx3 uint8 RGB array.

    Always three channels, so every consumer sees the same layout: `mono8` is replicated into R,
    G and B, 8-bit Bayer is demosaiced (OpenCV), alpha is dropped. Row padding (`step` larger
    than width * channels) is removed. `bayer_pattern` ("RG", "BG", "GR", "GB": the first two
    pixels of the mosaic) makes a `mono8`/`8UC1` image be demosaiced, for drivers that do not
    say the pattern. `source` (bag and topic, frame) is named in every error.
    """
    if hasattr(msg, "format") and not hasattr(msg, "encoding"):
        buf = np.frombuffer(memoryview(msg.data), np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if img is None:
            raise BagError(f"{source}: cannot decode compressed image (format {msg.format!r})")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    enc = str(msg.encoding)
    check_encoding(enc, source)
    if bayer_pattern and enc in ("mono8", "8UC1"):
        pattern = bayer_pattern.upper()
        if pattern not in _BAYER_FROM_PATTERN:
            raise BagError(f"{source}: bayer_pattern must be one of {', '.join(_BAYER_FROM_PATTERN)}, got {bayer_pattern!r}")
        enc = _BAYER_FROM_PATTERN[pattern]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    c = _CHANNELS[enc]
    data = np.frombuffer(memoryview(msg.data), np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
    data = data.reshape(-1)
    if h <= 0 or w <= 0:
        raise BagError(f"{source}: empty image ({w}x{h})")
    if step < w * c or data.size < step * (h - 1) + w * c:
        raise BagError(f"{source}: image data too short for {w}x{h} {enc} (step {step}, {data.size} bytes)")
    if data.size < step * h:  # last row without its padding
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[: step * h].reshape(h, step)[:, : w * c]
    px = rows.reshape(h, w, c) if c > 1 else rows.reshape(h, w)
    if enc in ("rgb8",):
        return np.ascontiguousarray(px)
    if enc in ("bgr8", "8UC3"):
        return np.ascontiguousarray(px[:, :, ::-1])
    if enc == "rgba8":
        return np.ascontiguousarray(px[:, :, :3])
    if enc == "bgra8":
        return np.ascontiguousarray(px[:, :, 2::-1])
    if enc in ("mono8", "8UC1"):
        return np.repeat(px[:, :, None], 3, axis=2)
    return cv2.cvtColor(np.ascontiguousarray(px), _BAYER_CV[enc])
