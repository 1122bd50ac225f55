"""Trajectories: stamps + poses `T_w_x`, TUM read/write, conversion to/from evo's PoseTrajectory3D.

A TUM file is `t tx ty tz qx qy qz qw` per line; the header comment says which body the poses
describe (e.g. `# frame: left_camera` or `# frame: body`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from frontend.geometry import T_from_tum_row, T_to_tum_row, interpolate_pose
from frontend.io import write_text_atomic


class TrajectoryError(ValueError):
    pass


TUM_COLUMNS = ("t", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
#: Largest |norm(q) - 1| a TUM quaternion may have.
QUAT_NORM_TOL = 1e-3


@dataclass
class Trajectory:
    stamps: np.ndarray                 # (N,) seconds, increasing
    poses: np.ndarray                  # (N,4,4) T_w_x
    frame: str = "left_camera"         # what x is
    comment: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.stamps = np.asarray(self.stamps, dtype=float).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=float).reshape(-1, 4, 4)
        if len(self.stamps) != len(self.poses):
            raise TrajectoryError(f"{len(self.stamps)} stamps but {len(self.poses)} poses")

    def __len__(self) -> int:
        return len(self.stamps)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    def path_length(self) -> float:
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def transformed(self, T_left: np.ndarray | None = None, T_right: np.ndarray | None = None,
                    frame: str | None = None) -> "Trajectory":
        """Return T_left @ T_w_x @ T_right for every pose (e.g. change world frame or body)."""
        P = self.poses
        if T_left is not None:
            P = np.einsum("ij,njk->nik", T_left, P)
        if T_right is not None:
            P = np.einsum("nij,jk->nik", P, T_right)
        return Trajectory(self.stamps.copy(), P, frame or self.frame, list(self.comment))

    def interpolate(self, stamps: np.ndarray, max_gap_s: float | None = None) -> tuple["Trajectory", np.ndarray]:
        """Poses at `stamps` by linear + SLERP interpolation; returns (trajectory, mask of stamps covered)."""
        stamps = np.asarray(stamps, dtype=float)
        ok = (stamps >= self.stamps[0]) & (stamps <= self.stamps[-1])
        out_t, out_P = [], []
        for t, good in zip(stamps, ok):
            if not good:
                continue
            k = int(np.searchsorted(self.stamps, t, side="right"))
            k = min(max(k, 1), len(self) - 1)
            t0, t1 = self.stamps[k - 1], self.stamps[k]
            if max_gap_s is not None and t1 - t0 > max_gap_s:
                continue
            a = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
            out_t.append(t)
            out_P.append(interpolate_pose(self.poses[k - 1], self.poses[k], float(np.clip(a, 0, 1))))
        covered = np.isin(stamps, np.asarray(out_t))
        P = np.stack(out_P) if out_P else np.zeros((0, 4, 4))
        return Trajectory(np.asarray(out_t), P, self.frame, list(self.comment)), covered

    # --- TUM ------------------------------------------------------------------------------
    def to_tum_text(self) -> str:
        lines = [f"# frame: {self.frame}", "# timestamp tx ty tz qx qy qz qw"]
        lines += [f"# {c}" for c in self.comment]
        for t, T in zip(self.stamps, self.poses):
            r = T_to_tum_row(T)
            lines.append(f"{t:.9f} " + " ".join(f"{x:.9f}" for x in r))
        return "\n".join(lines) + "\n"

    def write_tum(self, path: str | os.PathLike) -> None:
        write_text_atomic(path, self.to_tum_text())

    @staticmethod
    def read_tum(path: str | os.PathLike, frame: str | None = None) -> "Trajectory":
        p = Path(path)
        if not p.is_file():
            raise TrajectoryError(f"trajectory file not found: {p}")
        stamps, poses, header_frame = [], [], None
        last_line = 0
        try:
            text = p.read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise TrajectoryError(f"{p}: cannot read this file as text ({e})") from None
        for n, line in enumerate(text.splitlines(), 1):
            s = line.strip()
            if not s:
                continue
            if s.startswith("#"):
                if s[1:].strip().startswith("frame:"):
                    header_frame = s.split(":", 1)[1].strip()
                continue
            parts = s.replace(",", " ").split()
            if len(parts) != 8:
                raise TrajectoryError(f"{p}:{n}: expected 8 numbers (t tx ty tz qx qy qz qw), got {len(parts)}")
            try:
                vals = np.array([float(x) for x in parts])
            except ValueError:
                raise TrajectoryError(f"{p}:{n}: not a number in {s!r}") from None
            for col, v in zip(TUM_COLUMNS, vals):
                if not np.isfinite(v):
                    raise TrajectoryError(f"{p}:{n}: {'NaN' if np.isnan(v) else 'infinite value'} in {col}")
            qn = float(np.linalg.norm(vals[4:8]))
            if abs(qn - 1.0) > QUAT_NORM_TOL:
                raise TrajectoryError(f"{p}:{n}: quaternion (qx qy qz qw) has norm {qn:.6g}, not 1 "
                                      f"(within {QUAT_NORM_TOL:g})")
            if stamps and not vals[0] > stamps[-1]:
                what = "repeats" if vals[0] == stamps[-1] else "is before"
                raise TrajectoryError(f"{p}:{n}: stamp {vals[0]:.9f} {what} the stamp {stamps[-1]:.9f} of line "
                                      f"{last_line}; stamps must strictly increase")
            last_line = n
            stamps.append(vals[0])
            poses.append(T_from_tum_row(vals[1:]))
        if not stamps:
            raise TrajectoryError(f"{p}: no poses")
        return Trajectory(np.array(stamps), np.stack(poses), frame or header_frame or "unknown")

    # --- evo ------------------------------------------------------------------------------
    def to_evo(self):
        from evo.core.trajectory import PoseTrajectory3D

        return PoseTrajectory3D(poses_se3=[P.copy() for P in self.poses], timestamps=self.stamps.copy())

    @staticmethod
    def from_evo(traj, frame: str = "unknown") -> "Trajectory":
        return Trajectory(np.asarray(traj.timestamps), np.stack(traj.poses_se3), frame)
