"""Stereo calibration: per-camera intrinsics and distortion, extrinsics, OpenCV rectification.

`StereoCalibration.rectify(frame)` undistorts and rectifies a raw StereoFrame with maps that are
computed once; `rectified_camera` is the `StereoCamera` (shared K, baseline) the front end uses.
`T_left_rect_left` relates the rectified left camera to the raw left camera, so poses in the
rectified frame can be reported for the physical camera (or the body via `T_body_cam`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from forestslam.config import CalibrationConfig, CameraConfig
from frontend.geometry import inv_T, make_T
from frontend.types import StereoCamera, StereoFrame


class _RightOnDemand(StereoFrame):
    """A rectified StereoFrame whose right image is made (`make_right()`) when first read; pickled
    as a plain StereoFrame with it."""

    def __init__(self, index: int, stamp: float, left: np.ndarray, make_right) -> None:
        self._make_right = make_right
        self._right: np.ndarray | None = None
        super().__init__(index, stamp, left, None, rectified=True)

    @property
    def right(self) -> np.ndarray:
        if self._make_right is not None:
            self._right, self._make_right = self._make_right(), None
        return self._right

    @right.setter
    def right(self, value: np.ndarray | None) -> None:
        if value is not None:              # (StereoFrame's __init__ sets None: it stays on demand)
            self._right, self._make_right = value, None

    def __reduce__(self):
        return StereoFrame, (self.index, self.stamp, self.left, self.right, True)


class CalibrationError(ValueError):
    pass


@dataclass
class PinholeCamera:
    K: np.ndarray
    dist: np.ndarray  # OpenCV order k1 k2 p1 p2 [k3]
    width: int
    height: int

    @staticmethod
    def from_config(c: CameraConfig) -> "PinholeCamera":
        K = np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1]], dtype=float)
        return PinholeCamera(K, np.asarray(c.distortion, dtype=float), c.width, c.height)

    def scaled(self, s: float) -> "PinholeCamera":
        K = self.K.copy()
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
        return PinholeCamera(K, self.dist.copy(), int(round(self.width * s)), int(round(self.height * s)))

    def to_config(self) -> CameraConfig:
        return CameraConfig(fx=float(self.K[0, 0]), fy=float(self.K[1, 1]), cx=float(self.K[0, 2]),
                            cy=float(self.K[1, 2]), distortion=[float(x) for x in self.dist],
                            width=self.width, height=self.height)


@dataclass
class StereoCalibration:
    left: PinholeCamera
    right: PinholeCamera
    T_left_right: np.ndarray
    T_body_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    body_name: str = "body"
    T_cam_lidar: np.ndarray | None = None      # LiDAR frame in the (raw) left camera frame, when known

    def __post_init__(self) -> None:
        if (self.left.width, self.left.height) != (self.right.width, self.right.height):
            raise CalibrationError(
                f"left and right image sizes differ: {self.left.width}x{self.left.height} vs "
                f"{self.right.width}x{self.right.height}")
        self._maps = None
        self._rect = None

    @staticmethod
    def from_config(c: CalibrationConfig) -> "StereoCalibration":
        return StereoCalibration(PinholeCamera.from_config(c.left), PinholeCamera.from_config(c.right),
                                 np.asarray(c.T_left_right, dtype=float), np.asarray(c.T_body_cam, dtype=float),
                                 c.body_name, None if c.T_cam_lidar is None else np.asarray(c.T_cam_lidar, float))

    def to_config(self) -> CalibrationConfig:
        return CalibrationConfig(left=self.left.to_config(), right=self.right.to_config(),
                                 T_left_right=self.T_left_right.tolist(), T_body_cam=self.T_body_cam.tolist(),
                                 body_name=self.body_name,
                                 T_cam_lidar=None if self.T_cam_lidar is None else self.T_cam_lidar.tolist())

    def scaled(self, s: float) -> "StereoCalibration":
        return StereoCalibration(self.left.scaled(s), self.right.scaled(s), self.T_left_right.copy(),
                                 self.T_body_cam.copy(), self.body_name,
                                 None if self.T_cam_lidar is None else self.T_cam_lidar.copy())

    @property
    def image_size(self) -> tuple[int, int]:
        return (self.left.width, self.left.height)

    # --- rectification -------------------------------------------------------------------
    def _compute(self) -> None:
        if self._rect is not None:
            return
        # OpenCV wants R, T mapping points from the first (left) camera to the second (right).
        T_right_left = inv_T(self.T_left_right)
        size = self.image_size
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            self.left.K, self.left.dist, self.right.K, self.right.dist, size,
            T_right_left[:3, :3].copy(), T_right_left[:3, 3].reshape(3, 1).copy(), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
        self._rect = (R1, R2, P1, P2, Q)
        m1 = cv2.initUndistortRectifyMap(self.left.K, self.left.dist, R1, P1, size, cv2.CV_32FC1)
        m2 = cv2.initUndistortRectifyMap(self.right.K, self.right.dist, R2, P2, size, cv2.CV_32FC1)
        self._maps = (m1, m2)

    @property
    def rectified_camera(self) -> StereoCamera:
        self._compute()
        _, _, P1, P2, _ = self._rect
        baseline = float(-P2[0, 3] / P2[0, 0])
        return StereoCamera(float(P1[0, 0]), float(P1[1, 1]), float(P1[0, 2]), float(P1[1, 2]), baseline,
                            self.left.width, self.left.height)

    @property
    def T_left_rectleft(self) -> np.ndarray:
        """Rectified left camera frame expressed in the raw left camera frame."""
        self._compute()
        R1 = self._rect[0]
        return make_T(R1.T, np.zeros(3))

    @property
    def T_body_rectleft(self) -> np.ndarray:
        return self.T_body_cam @ self.T_left_rectleft

    def check_image_size(self, image: np.ndarray, source: str = "image") -> None:
        h, w = image.shape[:2]
        if (w, h) != self.image_size:
            raise CalibrationError(
                f"{source}: image size {w}x{h} differs from the calibration's {self.image_size[0]}x"
                f"{self.image_size[1]}; use the calibration of these images (or scale it)")

    def rectify(self, frame: StereoFrame, right_on_demand: bool = False) -> StereoFrame:
        """The rectified pair; `right_on_demand`: the right image remapped when first read (the
        tracker follows most frames by flow in the left image alone)."""
        if frame.rectified:
            return frame
        self.check_image_size(frame.left, f"frame {frame.index} left")
        self.check_image_size(frame.right, f"frame {frame.index} right")
        self._compute()
        (l1, l2), (r1, r2) = self._maps
        left = cv2.remap(frame.left, l1, l2, cv2.INTER_LINEAR)
        raw_right = frame.right

        def right() -> np.ndarray:
            return cv2.remap(raw_right, r1, r2, cv2.INTER_LINEAR)

        if right_on_demand:
            return _RightOnDemand(frame.index, frame.stamp, left, right)
        return StereoFrame(frame.index, frame.stamp, left, right(), rectified=True)

    def rectify_points_left(self, uv: np.ndarray) -> np.ndarray:
        """Raw (distorted) left pixels to rectified left pixels."""
        self._compute()
        R1, _, P1, _, _ = self._rect
        out = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2), self.left.K, self.left.dist, R=R1, P=P1)
        return out.reshape(-1, 2)

    def rectify_points_right(self, uv: np.ndarray) -> np.ndarray:
        self._compute()
        _, R2, _, P2, _ = self._rect
        out = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2), self.right.K, self.right.dist, R=R2, P=P2)
        return out.reshape(-1, 2)
