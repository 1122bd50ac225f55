"""A fixed voxel grid (origin 0, cubes of `voxel_size`) that averages points and colours per voxel.

Used for voxelising keyframe clouds and for streaming fusion: `VoxelAccumulator.add` takes chunks
of points and the result equals voxelising their union at once (same grid, exact means), with
memory that follows the number of occupied voxels (~36 bytes each), not the number of points.
Several times faster than Open3D's `voxel_down_sample` on our machines, whose grid origin also
moves with each cloud's bounding box.
"""

from __future__ import annotations

import numpy as np

_BITS = 21                       # bits per axis in a packed key: +-2^20 voxels (+-52 km at 5 cm)
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def _pack(ijk: np.ndarray) -> np.ndarray | None:
    """(N,3) int64 voxel indices to (N,) int64 keys; None when an index is out of the packable range."""
    if len(ijk) and (ijk.min() < -_OFF or ijk.max() >= _OFF):
        return None
    s = ijk + _OFF
    return (s[:, 0] << (2 * _BITS)) | (s[:, 1] << _BITS) | s[:, 2]


def _unpack(keys: np.ndarray) -> np.ndarray:
    return np.stack([(keys >> (2 * _BITS)) & _MASK, (keys >> _BITS) & _MASK, keys & _MASK], axis=1) - _OFF


class VoxelAccumulator:
    """Running per-voxel sums (position within the voxel, RGB) and counts, merged chunk by chunk."""

    def __init__(self, voxel_size: float):
        if not voxel_size > 0:
            raise ValueError(f"voxel size must be positive, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.keys = np.zeros(0, np.int64)             # sorted, unique
        self.sum_frac = np.zeros((0, 3), np.float32)  # sum of (p / v - floor(p / v)) in [0, 1)^3
        self.sum_rgb = np.zeros((0, 3), np.float32)   # exact integers up to 2^24 (65k points a voxel)
        self.count = np.zeros(0, np.uint32)
        self.n_points = 0

    def __len__(self) -> int:
        return len(self.keys)

    def add(self, points: np.ndarray, colors: np.ndarray | None = None) -> None:
        """Add (N,3) points (float) with optional (N,3) uint8 RGB."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return
        q = p / self.voxel_size
        ijk = np.floor(q)
        frac = (q - ijk).astype(np.float32)
        del q
        keys = _pack(ijk.astype(np.int64))
        del ijk
        if keys is None:
            raise ValueError(f"points farther than {_OFF * self.voxel_size:.0f} m from the origin cannot be voxelised")
        rgb = (np.zeros((len(p), 3), np.float32) if colors is None
               else np.asarray(colors).reshape(-1, 3).astype(np.float32))
        self.n_points += len(p)
        # reduce the chunk to its voxels, then merge into the sorted running arrays
        u, inv = np.unique(keys, return_inverse=True)
        m = len(u)
        sf = np.stack([np.bincount(inv, weights=frac[:, j], minlength=m) for j in range(3)], 1).astype(np.float32)
        sc = np.stack([np.bincount(inv, weights=rgb[:, j], minlength=m) for j in range(3)], 1).astype(np.float32)
        cnt = np.bincount(inv, minlength=m).astype(np.uint32)
        if len(self.keys) == 0:
            self.keys, self.sum_frac, self.sum_rgb, self.count = u, sf, sc, cnt
            return
        idx = np.searchsorted(self.keys, u)
        found = self.keys[np.minimum(idx, len(self.keys) - 1)] == u
        hit = idx[found]                                  # distinct: u and keys are unique
        self.sum_frac[hit] += sf[found]
        self.sum_rgb[hit] += sc[found]
        self.count[hit] += cnt[found]
        new = ~found
        if new.any():
            at = idx[new]                                 # insertion keeps the keys sorted
            self.keys = np.insert(self.keys, at, u[new])
            self.sum_frac = np.insert(self.sum_frac, at, sf[new], axis=0)
            self.sum_rgb = np.insert(self.sum_rgb, at, sc[new], axis=0)
            self.count = np.insert(self.count, at, cnt[new])

    def result(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((M,3) float32 mean points, (M,3) uint8 mean colours, (M,) uint32 points per voxel), in key order."""
        c = np.maximum(self.count, 1).astype(np.float64)[:, None]
        pts = (_unpack(self.keys) + self.sum_frac / c) * self.voxel_size
        col = np.clip(np.rint(self.sum_rgb / c), 0, 255).astype(np.uint8)
        return pts.astype(np.float32), col, self.count.copy()


def voxel_downsample(points: np.ndarray, colors: np.ndarray | None, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel of the fixed grid (mean position and colour): float32, uint8."""
    acc = VoxelAccumulator(voxel_size)
    acc.add(points, colors)
    pts, col, _ = acc.result()
    return pts, col
