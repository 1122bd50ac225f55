"""Place recognition: a keyframe database answering "which earlier keyframes look like this one?".

The vocabulary (visual-word centres) is learned from the sequence itself by k-means (OpenCV's)
over the descriptors of the first keyframes and re-learned as the database grows (until
`vocab_max_kf`). Two place descriptors over that vocabulary:

- `vlad` (default): VLAD — per-word sums of descriptor residuals, signed square root,
  intra-normalised and L2-normalised; similarity = cosine.
- `bow`: TF-IDF bag of visual words with an inverted index (word -> keyframes), cosine score.

Binary (ORB) descriptors are unpacked to {0,1} bit vectors before clustering. The database keeps
per keyframe only what loop closing needs: its features, stereo points, pose and descriptor.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import sparse

from frontend.types import Features, Keyframe, LoopCandidate, StereoPoints
from loop.config import LoopConfig

log = logging.getLogger(__name__)


@dataclass
class KeyframeEntry:
    """What the loop closer keeps of one keyframe (no images, no dense cloud). Float descriptors
    may be stored as float16 (`matchable_features` gives them back as float32)."""

    id: int
    stamp: float
    T_w_c: np.ndarray               # latest pose estimate (for the pose prior; see update_pose)
    T_w_odo: np.ndarray             # the front-end pose it arrived with (relative poses between entries)
    features: Features
    stereo: StereoPoints
    descriptor: np.ndarray | None = None   # place descriptor (VLAD vector, or TF-IDF words)
    words: np.ndarray | None = None        # (N,) visual word of each feature


def matchable_features(f: Features) -> Features:
    """Features with float32 descriptors again when they were stored as float16."""
    if f.descriptors.dtype == np.float16:
        return Features(f.keypoints_uv, f.descriptors.astype(np.float32), f.scores, f.image_size)
    return f


def descriptors_as_float(desc: np.ndarray, kind: str) -> np.ndarray:
    """(N,D) descriptors as float32 vectors for clustering; binary uint8 rows are unpacked to bits."""
    if kind == "binary" or desc.dtype == np.uint8:
        return np.unpackbits(np.ascontiguousarray(desc, dtype=np.uint8), axis=1).astype(np.float32)
    return np.asarray(desc, dtype=np.float32)


def _sq_dists(x: np.ndarray, c: np.ndarray, xx: np.ndarray | None = None) -> np.ndarray:
    """(N,K) squared Euclidean distances between rows of x and rows of c (xx: precomputed |x|^2)."""
    xx = (x * x).sum(1) if xx is None else xx
    d = xx[:, None] - 2.0 * (x @ c.T) + (c * c).sum(1)[None, :]
    return np.maximum(d, 0.0)


def assign_words(x: np.ndarray, centres: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Nearest centre of each row of x."""
    out = np.empty(len(x), np.int64)
    for s in range(0, len(x), chunk):
        out[s:s + chunk] = np.argmin(_sq_dists(x[s:s + chunk], centres), axis=1)
    return out


def _group_sums(x: np.ndarray, labels: np.ndarray, k: int) -> np.ndarray:
    """(k,D) sums of the rows of x per label."""
    M = sparse.csr_matrix((np.ones(len(x), np.float32), (labels, np.arange(len(x)))), shape=(k, len(x)))
    return np.asarray(M @ x, np.float32)


def kmeans(x: np.ndarray, k: int, iterations: int, seed: int) -> np.ndarray:
    """(k,D) float32 centres of the rows of x: OpenCV's k-means (k-means++ seeding, at most
    `iterations` Lloyd steps, an empty cluster re-seeded at a far point). Seeded through OpenCV's
    RNG of the calling thread, so a sequence gets the same vocabulary at every run and thread count."""
    x = np.ascontiguousarray(x, np.float32)
    k = min(k, len(x))
    cv2.setRNGSeed(int(seed))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, int(iterations), 1e-6)
    _, _, centres = cv2.kmeans(x, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    return np.asarray(centres, np.float32)


def vlad(x: np.ndarray, centres: np.ndarray, words: np.ndarray) -> np.ndarray:
    """VLAD vector (K*D,) of descriptors x with their words; signed sqrt, intra- and L2-normalised."""
    K, D = centres.shape
    V = _group_sums(x - centres[words], words, K)
    V = np.sign(V) * np.sqrt(np.abs(V))
    n = np.linalg.norm(V, axis=1, keepdims=True)
    V = np.where(n > 1e-6, V / np.maximum(n, 1e-12), 0.0)      # rounding noise stays 0, not a unit vector
    v = V.reshape(-1)
    nv = np.linalg.norm(v)
    return (v / nv).astype(np.float32) if nv > 0 else v.astype(np.float32)


class KeyframeDatabase:
    """Stores keyframe entries and ranks earlier keyframes by place-descriptor similarity."""

    def __init__(self, cfg: LoopConfig, descriptor_kind: str = "float"):
        self.cfg = cfg
        self.kind = descriptor_kind
        self.entries: dict[int, KeyframeEntry] = {}
        self.order: list[int] = []              # insertion order of keyframe ids
        self.pos: dict[int, int] = {}           # kf id -> index in `order` (distances "in keyframes")
        self.centres: np.ndarray | None = None
        self.vocab_built_at = 0                 # database size at the last vocabulary build
        self.vocab_builds: list[dict] = []
        # bow: inverted index word -> {kf id: tf weight}; document frequency per word
        self._inverted: dict[int, dict[int, float]] = defaultdict(dict)
        self._df: np.ndarray | None = None

    # ---------------------------------------------------------------- storage
    def __len__(self) -> int:
        return len(self.order)

    def __contains__(self, kf_id: int) -> bool:
        return kf_id in self.entries

    def add(self, kf: Keyframe, T_w_c: np.ndarray | None = None) -> KeyframeEntry:
        """Store a keyframe (features, stereo, pose) and compute its place descriptor if a vocabulary exists.

        Builds or re-builds the vocabulary when the database has grown enough."""
        f = kf.features
        if self.cfg.store_float16 and f.descriptors.dtype.kind == "f":
            f = Features(f.keypoints_uv, f.descriptors.astype(np.float16), f.scores, f.image_size)
        e = KeyframeEntry(kf.id, float(kf.stamp), np.array(kf.T_w_c if T_w_c is None else T_w_c, float),
                          np.array(kf.T_w_c, float), f, kf.stereo)
        if kf.id in self.entries:
            self._remove_from_index(self.entries[kf.id])
        else:
            self.pos[kf.id] = len(self.order)
            self.order.append(kf.id)
        self.entries[kf.id] = e
        n = len(self.order)
        need_build = self.centres is None and n >= self.cfg.vocab_min_kf
        need_rebuild = (self.centres is not None and n <= self.cfg.vocab_max_kf
                        and n >= self.cfg.vocab_rebuild_factor * self.vocab_built_at)
        if need_build or need_rebuild:
            self.build_vocabulary()
        elif self.centres is not None:
            self._describe(e)
        return e

    def update_pose(self, kf_id: int, T_w_c: np.ndarray) -> None:
        if kf_id in self.entries:
            self.entries[kf_id].T_w_c = np.asarray(T_w_c, float)

    # ---------------------------------------------------------------- vocabulary
    def _floats(self, e: KeyframeEntry) -> np.ndarray:
        return descriptors_as_float(e.features.descriptors, self.kind)

    def build_vocabulary(self) -> None:
        """(Re-)learn the word centres from the stored keyframes' descriptors, re-describe all entries."""
        t0 = time.perf_counter()
        cfg = self.cfg
        k = cfg.vlad_clusters if cfg.place_method == "vlad" else cfg.bow_words
        rng = np.random.default_rng(cfg.seed + len(self.order))
        per_kf = max(1, cfg.vocab_max_descriptors // max(1, len(self.order)))
        sample = []
        for kid in self.order:
            x = self._floats(self.entries[kid])
            if len(x) > per_kf:
                x = x[rng.choice(len(x), per_kf, replace=False)]
            if len(x):
                sample.append(x)
        X = np.concatenate(sample) if sample else np.zeros((0, 1), np.float32)
        if len(X) < 2:
            return
        self.centres = kmeans(X, k, cfg.kmeans_iterations, cfg.seed)
        self.vocab_built_at = len(self.order)
        self._inverted = defaultdict(dict)
        self._df = np.zeros(len(self.centres), np.int64)
        for kid in self.order:
            self._describe(self.entries[kid])
        ms = (time.perf_counter() - t0) * 1e3
        self.vocab_builds.append({"n_kf": len(self.order), "n_descriptors": int(len(X)),
                                  "words": int(len(self.centres)), "ms": ms})
        log.debug("loop vocabulary: %d words from %d descriptors of %d keyframes (%.0f ms)",
                  len(self.centres), len(X), len(self.order), ms)

    def _describe(self, e: KeyframeEntry) -> None:
        assert self.centres is not None
        x = self._floats(e)
        if len(x) == 0:
            e.words = np.zeros(0, np.int64)
            e.descriptor = None
            return
        e.words = assign_words(x, self.centres)
        if self.cfg.place_method == "vlad":
            e.descriptor = vlad(x, self.centres, e.words)
        else:
            counts = np.bincount(e.words, minlength=len(self.centres)).astype(np.float32)
            tf = counts / counts.sum()
            nz = np.flatnonzero(tf)
            e.descriptor = np.stack([nz.astype(np.float32), tf[nz]])   # (2, nnz): word ids, tf
            assert self._df is not None
            self._df[nz] += 1
            for w, v in zip(nz, tf[nz]):
                self._inverted[int(w)][e.id] = float(v)

    def _remove_from_index(self, e: KeyframeEntry) -> None:
        if self.cfg.place_method == "bow" and e.descriptor is not None and self._df is not None:
            for w in e.descriptor[0].astype(np.int64):
                self._inverted[int(w)].pop(e.id, None)
                self._df[w] -= 1

    # ---------------------------------------------------------------- scoring
    def scores(self, query_id: int, ids: list[int]) -> np.ndarray:
        """Similarity (cosine) of the query's place descriptor to each of `ids` (-inf if either has none)."""
        q = self.entries[query_id]
        out = np.full(len(ids), -np.inf)
        if q.descriptor is None or not ids:
            return out
        if self.cfg.place_method == "vlad":
            for n, kid in enumerate(ids):
                d = self.entries[kid].descriptor
                if d is not None:
                    out[n] = float(q.descriptor @ d)
            return out
        # TF-IDF through the inverted index: only keyframes sharing a word are touched
        assert self._df is not None
        N = max(1, sum(1 for k in self.order if self.entries[k].descriptor is not None))
        idf = np.log(N / np.maximum(self._df, 1)).astype(np.float64)
        qw = q.descriptor[0].astype(np.int64)
        qv = q.descriptor[1] * idf[qw]
        qn = np.linalg.norm(qv)
        if qn == 0:
            return out
        pos = {kid: n for n, kid in enumerate(ids)}
        for kid, n in pos.items():
            if self.entries[kid].descriptor is not None:
                out[n] = 0.0
        dots = defaultdict(float)
        for w, v in zip(qw, qv):
            if v == 0:
                continue
            for kid, tf in self._inverted[int(w)].items():
                if kid in pos:
                    dots[kid] += v * tf * idf[w]
        for kid, dot in dots.items():
            d = self.entries[kid].descriptor
            dn = np.linalg.norm(d[1] * idf[d[0].astype(np.int64)])
            if dn > 0:
                out[pos[kid]] = dot / (qn * dn)
        return out

    def eligible(self, query_id: int) -> list[int]:
        """Earlier keyframes outside the recent window (older by both exclude_recent_kf and _s)."""
        q = self.entries[query_id]
        qpos = self.pos[query_id]
        out = []
        for kid in self.order[:max(0, qpos - self.cfg.exclude_recent_kf)]:
            e = self.entries[kid]
            if q.stamp - e.stamp >= self.cfg.exclude_recent_s:
                out.append(kid)
        return out

    def query(self, query_id: int, T_w_c_estimate: np.ndarray | None = None,
              pose_sigma_m: float | None = None) -> list[LoopCandidate]:
        """Ranked candidates for a stored query keyframe: the best `top_k` places by appearance
        (one per group of nearby ids), plus up to `prior_top_k` among keyframes within the drift
        radius of the pose estimate when its uncertainty is given."""
        cfg = self.cfg
        ids = self.eligible(query_id)
        if not ids or self.entries[query_id].descriptor is None:
            return []
        s = self.scores(query_id, ids)
        floor = cfg.min_score
        if cfg.min_score_ratio > 0:
            qpos = self.pos[query_id]
            if qpos > 0:
                ref = self.scores(query_id, [self.order[qpos - 1]])[0]
                floor = max(floor, cfg.min_score_ratio * ref)
        ids_arr = np.asarray(ids)
        order = np.argsort(-s, kind="stable")
        picked: list[LoopCandidate] = []

        def take(indices: np.ndarray, limit: int) -> None:
            n = 0
            for k in indices:
                if n >= limit:
                    break
                if not np.isfinite(s[k]) or s[k] < floor:
                    continue
                kid = int(ids_arr[k])
                if any(abs(self.pos[kid] - self.pos[c.match_id]) <= cfg.group_radius_kf for c in picked):
                    continue
                picked.append(LoopCandidate(query_id, kid, float(s[k])))
                n += 1

        take(order, cfg.top_k)
        if cfg.use_pose_prior and pose_sigma_m is not None and cfg.prior_top_k > 0:
            T = self.entries[query_id].T_w_c if T_w_c_estimate is None else T_w_c_estimate
            radius = cfg.prior_radius_m + 3.0 * float(pose_sigma_m)
            pos = np.stack([self.entries[int(k)].T_w_c[:3, 3] for k in ids_arr])
            near = np.linalg.norm(pos - np.asarray(T)[:3, 3], axis=1) <= radius
            take(order[near[order]], cfg.prior_top_k)
        return picked
