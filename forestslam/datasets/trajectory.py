"""Trajectories: stamps + poses `T_w_x`, TUM read/write, conversion to/from evo's PoseTrajectory3D.

A TUM file is `t tx ty tz qx qy qz qw` per line; the header comment says which body the poses
describe (e.g. `# frame: left_camera` or `# frame: body`). Other systems' files are read too:
KITTI (12 numbers per line, the row-major 3x4 `T_w_x`, no stamps: they come from elsewhere) and
EuRoC (csv `timestamp[ns], px, py, pz, qw, qx, qy, qz[, ...]`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from frontend.geometry import T_from_tum_row, T_to_tum_row, interpolate_poses
from frontend.io import write_text_atomic


class TrajectoryError(ValueError):
    pass


TUM_COLUMNS = ("t", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
#: Largest |norm(q) - 1| a TUM quaternion may have.
QUAT_NORM_TOL = 1e-3


def read_stamp_lines(path: Path, error: type[Exception], commas: bool = False) -> list[float]:
    """The first number of each line of a stamp file, in seconds (blank and `#` lines skipped;
    with `commas` a comma also separates fields); a line that does not start with a number raises
    `error` naming `file:line`."""
    stamps = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            stamps.append(float((s.replace(",", " ") if commas else s).split()[0]))
        except ValueError:
            raise error(f"{path}:{n}: not a stamp in seconds: {s!r}") from None
    return stamps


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
        """Poses at `stamps` by linear + SLERP interpolation (`frontend.geometry.interpolate_poses`);
        returns (trajectory, mask of stamps covered: inside the span, and between two poses at most
        `max_gap_s` apart)."""
        stamps = np.asarray(stamps, dtype=float).reshape(-1)
        P, covered = interpolate_poses(self.stamps, self.poses, stamps)
        if max_gap_s is not None and len(self) > 1:
            k = np.clip(np.searchsorted(self.stamps, stamps, side="right"), 1, len(self) - 1)
            covered &= self.stamps[k] - self.stamps[k - 1] <= max_gap_s
        return Trajectory(stamps[covered], P[covered], self.frame, list(self.comment)), covered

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

    @staticmethod
    def read_kitti(path: str | os.PathLike, stamps: np.ndarray, frame: str = "unknown") -> "Trajectory":
        """KITTI poses (one row-major 3x4 matrix per line) at the given `stamps` (one per line)."""
        p = Path(path)
        if not p.is_file():
            raise TrajectoryError(f"trajectory file not found: {p}")
        poses = []
        for n, line in enumerate(p.read_text().splitlines(), 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != 12:
                raise TrajectoryError(f"{p}:{n}: expected 12 numbers (KITTI: a row-major 3x4 pose), got {len(parts)}")
            try:
                T = np.eye(4)
                T[:3, :] = np.array([float(x) for x in parts]).reshape(3, 4)
            except ValueError:
                raise TrajectoryError(f"{p}:{n}: not a number in {s!r}") from None
            if not np.isfinite(T).all():
                raise TrajectoryError(f"{p}:{n}: NaN or infinite value")
            err = float(np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max())
            if err > QUAT_NORM_TOL or np.linalg.det(T[:3, :3]) < 0:
                raise TrajectoryError(f"{p}:{n}: the 3x3 part is not a rotation (max |R^T R - I| = {err:.3g})")
            poses.append(T)
        if not poses:
            raise TrajectoryError(f"{p}: no poses")
        stamps = np.asarray(stamps, dtype=float).reshape(-1)
        if len(stamps) != len(poses):
            raise TrajectoryError(f"{p}: {len(poses)} KITTI poses but {len(stamps)} stamps for them; KITTI files "
                                  f"have no stamps, so they are taken from a file with one stamp per pose")
        return Trajectory(stamps, np.stack(poses), frame)

    @staticmethod
    def read_euroc(path: str | os.PathLike, frame: str = "unknown") -> "Trajectory":
        """EuRoC csv: `timestamp[ns], px, py, pz, qw, qx, qy, qz` (further columns ignored)."""
        p = Path(path)
        if not p.is_file():
            raise TrajectoryError(f"trajectory file not found: {p}")
        stamps, poses = [], []
        for n, line in enumerate(p.read_text().splitlines(), 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [x.strip() for x in s.split(",")]
            if len(parts) < 8:
                raise TrajectoryError(f"{p}:{n}: expected at least 8 comma-separated values "
                                      f"(EuRoC: timestamp[ns], px, py, pz, qw, qx, qy, qz), got {len(parts)}")
            try:
                ns = int(float(parts[0])) if "." in parts[0] or "e" in parts[0].lower() else int(parts[0])
                v = np.array([float(x) for x in parts[1:8]])
            except ValueError:
                raise TrajectoryError(f"{p}:{n}: not a number in {s!r}") from None
            if not np.isfinite(v).all():
                raise TrajectoryError(f"{p}:{n}: NaN or infinite value")
            qn = float(np.linalg.norm(v[3:7]))
            if abs(qn - 1.0) > QUAT_NORM_TOL:
                raise TrajectoryError(f"{p}:{n}: quaternion (qw qx qy qz) has norm {qn:.6g}, not 1")
            if stamps and not ns * 1e-9 > stamps[-1]:
                raise TrajectoryError(f"{p}:{n}: timestamp {ns} ns does not follow the previous one; stamps must "
                                      f"strictly increase")
            stamps.append(ns * 1e-9)
            poses.append(T_from_tum_row(np.concatenate([v[:3], v[4:7], v[3:4]])))   # w x y z -> x y z w
        if not stamps:
            raise TrajectoryError(f"{p}: no poses")
        return Trajectory(np.array(stamps), np.stack(poses), frame)

    # --- evo ------------------------------------------------------------------------------
    def to_evo(self):
        from evo.core.trajectory import PoseTrajectory3D

        return PoseTrajectory3D(poses_se3=[P.copy() for P in self.poses], timestamps=self.stamps.copy())

    @staticmethod
    def from_evo(traj, frame: str = "unknown") -> "Trajectory":
        return Trajectory(np.asarray(traj.timestamps), np.stack(traj.poses_se3), frame)
