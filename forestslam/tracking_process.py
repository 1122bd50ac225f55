"""Tracking in a process of its own, ahead of the other stages (ORB-SLAM3's Tracking thread).

Tracking's output flows one way: every FrameResult, with its Keyframe packet when it makes one,
goes to LocalMapping, LoopClosing and MapFusion, and no state comes back (the tracker chains its
own odometry). So the stages can run side by side and give exactly the numbers of the sequential
order, only sooner: while the back end optimises one keyframe's window, the tracker already
follows the next frames. A thread would not do: GTSAM keeps Python's GIL for a whole
optimisation, which would stall tracking (about half a second for a final BA). The tracker's
process loads its networks, takes the sequence the run's process opened meanwhile (the bag's
index and ground truth, `hand_over`), reads the frames, rectifies, degrades and tracks, and
sends its results through a bounded queue (a slow back end holds tracking back instead of
filling memory); its log records go to the run's log through the same queue. Errors in it (a
corrupt bag) are raised again in the run's process, as they were.

A front end with a network does LoopClosing's feature matching here too, on request
(`RemoteMatcher`, answered between frames by the front end that tracks): the networks are loaded
once, in this process, and the run's process never imports torch (a second copy of torch and the
networks was 0.8 GB). One without (orb+bf) matches in the run's process, which then never waits
for a frame to be tracked before its answer.

The process's OpenMP threads (torch's) sleep when idle instead of spinning (`OMP_WAIT_POLICY`
PASSIVE, unless the environment sets it): a spinning thread takes a core from the back end's
process, and on two cores that slowed both (4 % fewer frames/s with aliked+lightglue). Its
memory allocator keeps what is freed (`keep_freed_memory`): ALIKED's feature maps (74 MB each
at 480x300) were mapped from and returned to the kernel at every extraction, 60 000 page
faults and 85 ms of kernel time an image. The heap it keeps fragments over a long run, so the
free pages go back to the kernel whenever its memory has grown by RELEASE_SLACK_MB (`MemoryRelease`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging
import multiprocessing as mp
import multiprocessing.connection
import os
import pickle
import queue
import resource
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

log = logging.getLogger(__name__)

QUEUE_FRAMES = 16        # results in flight: keyframes and map views carry both images (~1.5 MB at 480x300)
RELEASE_EVERY = 25       # frames between looks at the resident memory (MemoryRelease): a look costs microseconds
RELEASE_SLACK_MB = 256   # growth let be before a release: a few of ALIKED's 74 MB feature maps; orb+bf never grows that much


@dataclass
class Tracked:
    """One frame through Tracking: its result (None: skipped by odometry.frame_interval), the
    rectification and tracking milliseconds, the frame itself when tracked here, and its map view."""

    result: Any
    rectify_ms: float
    track_ms: float
    frame: Any = None
    map_view: Any = None     # frontend.types.MapView when MapFusion makes a cloud of this frame too
    read_at: float = 0.0     # time.monotonic() when the frame had been read (one clock for both processes)


@dataclass
class TrackingSummary:
    """What the tracking process reports at its end."""

    stats: dict[str, int] = field(default_factory=dict)          # the tracker's counters
    sequence_stats: dict[str, Any] = field(default_factory=dict)
    sequence_metadata: dict[str, Any] = field(default_factory=dict)


def map_view_interval(cfg) -> int | None:
    """mapping.view_interval where this run builds a stereo map (else None: no map views)."""
    m = cfg.mapping
    return m.view_interval if cfg.mode == "stereo" and m.enabled and m.source in ("stereo", "both") else None


class MapViewPicker:
    """Which tracked frames become map views: one tracked against its keyframe ('ok') at least
    `interval` frames after the last keyframe or map view (None: none)."""

    def __init__(self, interval: int | None) -> None:
        self.interval = interval
        self._last: int | None = None           # frame index of the last keyframe or map view

    def pick(self, res, frame):
        from frontend.types import MapView

        if self.interval is None or res is None:
            return None
        if res.keyframe is not None:
            self._last = res.index
            return None
        if (res.status != "ok" or res.ref_kf_id is None or res.T_kf_c is None or self._last is None
                or res.index - self._last < self.interval):
            return None
        self._last = res.index
        return MapView(res.index, res.stamp, res.ref_kf_id, res.T_kf_c.copy(), res.T_w_c.copy(), frame.left,
                       frame.right)


def track_frames(cfg, seq, tracker) -> Iterator[Tracked]:
    """Rectify (and degrade, for ablations) and track every frame of `seq`, in this process; pick
    the map views (MapViewPicker); every RELEASE_EVERY frames, a look whether to release memory
    (MemoryRelease)."""
    from frontend.degrade import apply_degradation

    calib = seq.calibration
    views = MapViewPicker(map_view_interval(cfg))
    release = MemoryRelease(RELEASE_SLACK_MB)
    for i, frame in enumerate(seq, 1):
        if i % RELEASE_EVERY == 0:
            release()
        read_at = time.monotonic()
        t0 = time.perf_counter()
        frame = calib.rectify(apply_degradation(frame, cfg.degradation), right_on_demand=True)
        t1 = time.perf_counter()
        res = tracker.track(frame)
        t2 = time.perf_counter()
        yield Tracked(res, (t1 - t0) * 1e3, (t2 - t1) * 1e3, frame, views.pick(res, frame), read_at)


class _ToQueue(logging.Handler):
    def __init__(self, q) -> None:
        super().__init__()
        self.q = q

    def emit(self, record: logging.LogRecord) -> None:
        try:
            record.msg = record.getMessage()
            record.args = None
            record.exc_info = None
            self.q.put(("log", record))
        except Exception:       # pragma: no cover - a record that cannot be sent is dropped
            pass


def _picklable(e: BaseException) -> BaseException:
    """`e`, or its text when it does not pickle (the queues pickle in a background thread)."""
    try:
        pickle.dumps(e)
        return e
    except Exception:
        return RuntimeError(f"{type(e).__name__}: {e}")


class _Stopped(Exception):
    """The run's process has no more use for the tracking process."""


class _MatchServer:
    """LoopClosing's matching in the tracking process: (request number, features, features) in,
    ("matches", number, the front end's Matches) out, or ("error", number, exception); (number,
    None, None) asks for this process's peak memory ("rss", number, MB)."""

    def __init__(self, frontend, requests, replies) -> None:
        self.frontend, self.requests, self.replies = frontend, requests, replies

    def _answer(self, msg) -> None:
        n, f0, f1 = msg
        if f0 is None:                # not a match: this process's peak memory so far
            self.replies.put(("rss", n, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0))
            return
        try:
            self.replies.put(("matches", n, self.frontend.match(f0, f1)))
        except Exception as e:        # noqa: BLE001 - raised in the run's process
            self.replies.put(("error", n, _picklable(e)))

    def serve(self) -> None:
        """Answer every request waiting now."""
        while True:
            try:
                msg = self.requests.get_nowait()
            except queue.Empty:
                return
            if msg is None:           # the run's process is done (or gave up): stop tracking
                raise _Stopped
            self._answer(msg)

    def put(self, q, item) -> None:
        """`q.put(item)`, answering requests while the queue is full (the run's process may be
        waiting for matches before it takes the next frame)."""
        while True:
            self.serve()
            try:
                q.put(item, timeout=0.02)
                return
            except queue.Full:
                continue

    def serve_until_stopped(self) -> None:
        """Answer requests until the run's process says it is done (None)."""
        while (msg := self.requests.get()) is not None:
            self._answer(msg)


def _end_with_parent() -> None:
    """End this process as soon as the run's process is gone (killed: it could not say so),
    wherever its main thread is: waiting to hand over a frame, or blocked reading a message the
    run's process did not finish writing (this process holds the pipe's writing end too, so the
    read never ends)."""
    parent = mp.parent_process()
    if parent is None:
        return

    def watch() -> None:
        mp.connection.wait([parent.sentinel])
        os._exit(1)

    threading.Thread(target=watch, name="forest-slam-parent-watch", daemon=True).start()


@functools.cache
def _glibc():
    """The C library where it is glibc (mallopt, malloc_trim), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if all(hasattr(libc, name) for name in ("mallopt", "malloc_trim")) else None


def current_rss_mb() -> float:
    """This process's resident memory now (Linux /proc; elsewhere its peak so far)."""
    try:
        return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def keep_freed_memory() -> bool:
    """glibc's malloc in this process from now on: every block from the heap, none mapped on its
    own (M_MMAP_MAX 0), and the heap's free top kept (M_TRIM_THRESHOLD at its maximum), so a
    block freed and asked for again costs no page faults. False where the C library is not glibc."""
    libc = _glibc()
    if libc is None:
        return False
    M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
    return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1))


class MemoryRelease:
    """Call it now and then: once this process's resident memory has grown by `slack_mb` since it
    was made or last released, the free pages of glibc's heaps go back to the kernel
    (malloc_trim); True when they did. The heap that keep_freed_memory keeps fragments: ALIKED's
    feature maps leave holes that longer-lived blocks are put into, the next maps no longer fit,
    and the heap grows past them (on a 2000-frame loop 30 -> 760 MB free beside 300 MB in use)."""

    def __init__(self, slack_mb: float) -> None:
        self.slack_mb = slack_mb
        self._libc = _glibc()
        self._base = current_rss_mb()

    def __call__(self) -> bool:
        rss = current_rss_mb()
        if self._libc is None or rss - self._base <= self.slack_mb:
            return False
        self._libc.malloc_trim(0)
        self._base = current_rss_mb()
        log.debug("heap's free pages given back: %.0f -> %.0f MB", rss, self._base)
        return True


def _handed_sequence(sequences):
    """The sequence the run's process opened (None: open it here)."""
    pickled = sequences.get()
    return None if pickled is None else pickle.loads(pickled)


def _worker(cfg_dict: dict[str, Any], bag: str, calibration, log_level: int, q, requests, replies,
            sequences) -> None:
    _end_with_parent()
    keep_freed_memory()
    root = logging.getLogger()
    root.handlers[:] = [_ToQueue(q)]
    root.setLevel(log_level)
    try:
        from forestslam.config import config_from_dict
        from forestslam.datasets.sequence import open_sequence
        from forestslam.pipeline import _make_frontend
        from frontend import patch_kernels
        from frontend.tracker import Tracker

        cfg = config_from_dict(cfg_dict)
        frontend = _make_frontend(cfg)     # torch and the networks first: the run's process opens the sequence meanwhile
        patch_kernels.load()               # and the compiled Lucas-Kanade (numba: about 0.4 s)
        seq = _handed_sequence(sequences)
        if seq is None:
            seq = open_sequence(Path(bag), cfg.dataset, calibration=calibration)
        server = _MatchServer(frontend, requests, replies)
        tracker = Tracker(frontend, seq.calibration.rectified_camera, cfg.stereo, cfg.odometry)
        for t in track_frames(cfg, seq, tracker):
            t.frame = None
            if t.result is not None:
                t.result.disparity = None          # a keyframe keeps its own for MapFusion
            server.put(q, ("frame", t))
        server.put(q, ("end", TrackingSummary(dict(tracker.stats), dict(seq.stats), dict(seq.metadata))))
        server.serve_until_stopped()
    except _Stopped:
        pass
    except BaseException as e:        # noqa: BLE001 - everything goes back to the run's process
        e = _picklable(e)
        replies.put(("error", -1, e))  # a matcher waiting for an answer gets the error too
        q.put(("error", e, traceback.format_exc()))
        return
    _exit_now(q, replies)


def _exit_now(*queues) -> None:
    """End this process at once, once what it put on `queues` has gone down their pipes and its
    output is flushed: the interpreter's own shutdown (freeing every module, OpenCV's and numba's
    among them) took about half a second, which the run's process spent waiting in `stop`."""
    for q in queues:
        q.close()
        q.join_thread()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


class TrackingProcess:
    """Tracking of `bag` in a child process; iterate it for the `Tracked` frames in order, then
    read `summary`. Use as a context manager: leaving it stops the child."""

    def __init__(self, cfg, bag: Path, calibration) -> None:
        ctx = mp.get_context("spawn")       # fork would copy torch's thread pools in an unknown state
        self._q = ctx.Queue(maxsize=QUEUE_FRAMES)
        self._requests, self._replies = ctx.Queue(), ctx.Queue()      # RemoteMatcher's
        self._sequences = ctx.Queue(maxsize=1)                       # hand_over's
        self._proc = ctx.Process(target=_worker, name="forest-slam-tracking", daemon=True,
                                 args=(cfg.model_dump(mode="json"), str(bag), calibration,
                                       # the run log keeps INFO (it is set up after this starts), -v debug
                                       min(logging.INFO, logging.getLogger().getEffectiveLevel()), self._q,
                                       self._requests, self._replies, self._sequences))
        self._handed = False
        self._features = cfg.features.name
        self._matcher: RemoteMatcher | None = None
        self.summary: TrackingSummary | None = None

    def __enter__(self) -> "TrackingProcess":
        # the child reads its environment when OpenMP starts (a spawned process inherits os.environ)
        policy = os.environ.get("OMP_WAIT_POLICY")
        os.environ["OMP_WAIT_POLICY"] = policy or "PASSIVE"
        try:
            self._proc.start()
        finally:
            if policy is None:
                del os.environ["OMP_WAIT_POLICY"]
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.stop()
        # after an error (refused input, an interrupt) it is not waited for: it may still be loading
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=10)
        for q in (self._q, self._requests, self._replies, self._sequences):
            # what the child did not read stays unsent: else this process's exit waits for ever on
            # a queue's thread blocked on a full pipe (a refused --out after a long bag's hand-over)
            q.cancel_join_thread()
            q.close()

    def stop(self) -> None:
        """End the tracking process once its last frame is in and LoopClosing needs no more matches:
        its memory (torch, the networks, its heap: 1.3-1.5 GB on a 2000-frame loop) is given back
        before this process's final optimisation, maps and evaluation."""
        if self._proc.is_alive():
            self._requests.put(None)        # the matcher's server ends, then the process
            self._proc.join(timeout=10)

    def hand_over(self, seq) -> None:
        """Give the tracking process `seq`, the sequence this process opened (the bag's index and
        ground truth), so that it need not open the bag again; None (what iterating without a
        hand-over sends): it opens the bag itself. Only the first hand-over counts."""
        if not self._handed:
            # pickled now: the queue's thread would pickle it later, after this process may have changed it
            self._sequences.put(None if seq is None else pickle.dumps(seq))
            self._handed = True

    def matcher(self) -> "RemoteMatcher":
        """The tracking process's front end as a matcher for LoopClosing (one for the process)."""
        if self._matcher is None:
            self._matcher = RemoteMatcher(self)
        return self._matcher

    def __iter__(self) -> Iterator[Tracked]:
        self.hand_over(None)
        while True:
            try:
                msg = self._q.get(timeout=1.0)
            except queue.Empty:
                if not self._proc.is_alive():
                    raise RuntimeError(f"the tracking process ended without a result (exit code "
                                       f"{self._proc.exitcode})") from None
                continue
            kind = msg[0]
            if kind == "log":
                record = msg[1]
                logging.getLogger(record.name).handle(record)
            elif kind == "frame":
                yield msg[1]
            elif kind == "end":
                self.summary = msg[1]
                return
            else:                               # "error": raised here as it was raised there
                log.debug("tracking process failed:\n%s", msg[2])
                raise msg[1]


class RemoteMatcher:
    """The front end of a TrackingProcess as LoopClosing's matcher (`match`, `descriptor_kind`):
    each `match` is answered by the tracking process between two frames, with the networks that
    track, so the matches are those of a run in one process."""

    def __init__(self, process: TrackingProcess) -> None:
        from frontend.features import descriptor_kind

        self._proc = process
        self.descriptor_kind = descriptor_kind(process._features)
        self._n = 0

    def match(self, f0, f1):
        return self._ask(f0, f1)

    def peak_rss_mb(self) -> float:
        """The tracking process's peak memory so far (MB): it matches after its last frame too."""
        return float(self._ask(None, None))

    def _ask(self, f0, f1):
        self._n += 1
        self._proc._requests.put((self._n, f0, f1))
        while True:
            try:
                kind, n, payload = self._proc._replies.get(timeout=1.0)
            except queue.Empty:
                if not self._proc._proc.is_alive():
                    raise RuntimeError(f"the tracking process ended (exit code {self._proc._proc.exitcode}) "
                                       f"while LoopClosing waited for its matches") from None
                continue
            if kind == "error":
                raise payload
            if n == self._n:
                return payload
