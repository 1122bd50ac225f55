"""Calibration files from Kalibr (`camchain.yaml`, `camchain-imucam.yaml`) as our `CalibrationConfig`.

`read_calibration(path)` reads either layout: a Kalibr camchain (recognised by its `cam0`/`cam1`
sections with `intrinsics`) or our own calibration YAML. Kalibr's `cam1.T_cn_cnm1` maps points in
cam0's frame into cam1's (T_cam1_cam0), so our `T_left_right` (right-camera points into the left
frame) is its inverse; with `cam0.T_cam_imu` the body is the IMU and `T_body_cam = inv(T_cam_imu)`.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from forestslam.config import CalibrationConfig, CameraConfig, check_rigid, load_calibration_dict, read_yaml
from forestslam.errors import UserError
from frontend.geometry import inv_T, rotation_angle_deg

log = logging.getLogger(__name__)

# Kalibr distortion models the rectification (OpenCV's pinhole + radial-tangential model) supports
_SUPPORTED_DISTORTION = {"radtan", "none"}


def _read_yaml(path: Path) -> dict[str, Any]:
    return read_yaml(path, "calibration", UserError)


def is_camchain(data: Any) -> bool:
    """A Kalibr camchain: `cam0` and `cam1` mappings with `intrinsics`."""
    return isinstance(data, dict) and all(isinstance(data.get(c), dict) and "intrinsics" in data[c]
                                          for c in ("cam0", "cam1"))


def _matrix(value: Any, path: Path, key: str) -> np.ndarray:
    """A 4x4 rigid transform from the file (config.check_rigid's checks), else a UserError naming `key`."""
    try:
        T = np.asarray(value, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"must be a 4x4 matrix, got shape {T.shape}")
        check_rigid(T.tolist())
    except (TypeError, ValueError) as e:
        raise UserError(f"{path}: {key}: {e}") from None
    return T


def _numbers(cam: dict[str, Any], path: Path, key: str, n: int | tuple[int, ...]) -> list[float]:
    name = key.split(".", 1)[1]
    if name not in cam:
        raise UserError(f"{path}: missing key {key}")
    v = cam[name]
    ns = (n,) if isinstance(n, int) else n
    if not isinstance(v, (list, tuple)) or len(v) not in ns or \
            not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        want = " or ".join(str(k) for k in ns)
        raise UserError(f"{path}: {key} must be a list of {want} numbers, got {v!r}")
    return [float(x) for x in v]


def _camera(cam: dict[str, Any], name: str, path: Path) -> CameraConfig:
    model = cam.get("camera_model", "pinhole")
    if model != "pinhole":
        raise UserError(f"{path}: {name}.camera_model: {model!r} is not supported (only pinhole)")
    dmodel = cam.get("distortion_model", "radtan")
    if dmodel not in _SUPPORTED_DISTORTION:
        hint = (" (pinhole-equi, Kalibr's fisheye model, needs OpenCV's fisheye rectification, which "
                "Forest SLAM does not implement; recalibrate with pinhole-radtan)") if dmodel == "equidistant" else ""
        raise UserError(f"{path}: {name}.distortion_model: {dmodel!r} is not supported, only radtan{hint}")
    fu, fv, pu, pv = _numbers(cam, path, f"{name}.intrinsics", 4)
    w, h = _numbers(cam, path, f"{name}.resolution", 2)
    dist = [0.0, 0.0, 0.0, 0.0]
    if dmodel == "radtan":
        dist = _numbers(cam, path, f"{name}.distortion_coeffs", (4, 5))   # k1 k2 p1 p2 [k3]: OpenCV's order
    if w != int(w) or h != int(h) or w <= 0 or h <= 0:
        raise UserError(f"{path}: {name}.resolution must be two positive integers [width, height], got {[w, h]}")
    return CameraConfig(fx=fu, fy=fv, cx=pu, cy=pv, distortion=dist, width=int(w), height=int(h))


def camchain_to_config(data: dict[str, Any], path: str | os.PathLike = "<camchain>") -> CalibrationConfig:
    """Our calibration (left = cam0, right = cam1) from a parsed Kalibr camchain."""
    path = Path(path)
    extra = sorted(k for k in data if k.startswith("cam") and k not in ("cam0", "cam1"))
    if extra:
        log.warning("%s: using cam0 (left) and cam1 (right); ignoring %s", path, ", ".join(extra))
    left = _camera(data["cam0"], "cam0", path)
    right = _camera(data["cam1"], "cam1", path)
    if "T_cn_cnm1" not in data["cam1"]:
        raise UserError(f"{path}: missing key cam1.T_cn_cnm1 (the cam0 -> cam1 transform)")
    T_cam1_cam0 = _matrix(data["cam1"]["T_cn_cnm1"], path, "cam1.T_cn_cnm1")
    T_left_right = inv_T(T_cam1_cam0)
    x_right = T_left_right[0, 3]
    if x_right <= 0:
        raise UserError(f"{path}: cam1.T_cn_cnm1 puts cam1 at x = {x_right:+.3f} m in cam0's frame, i.e. not to "
                        f"the right of cam0; Forest SLAM needs cam0 = left, cam1 = right (swap them in the file)")
    T_body_cam, body = np.eye(4), "body"
    if "T_cam_imu" in data["cam0"]:
        T_cam0_imu = _matrix(data["cam0"]["T_cam_imu"], path, "cam0.T_cam_imu")
        T_body_cam, body = inv_T(T_cam0_imu), "imu"
        if "T_cam_imu" in data["cam1"]:   # Kalibr writes both; they must agree with T_cn_cnm1
            T_cam1_imu = _matrix(data["cam1"]["T_cam_imu"], path, "cam1.T_cam_imu")
            D = inv_T(T_cam1_imu) @ T_cam1_cam0 @ T_cam0_imu
            if np.linalg.norm(D[:3, 3]) > 1e-3 or rotation_angle_deg(D[:3, :3]) > 0.05:
                log.warning("%s: cam1.T_cam_imu disagrees with cam1.T_cn_cnm1 @ cam0.T_cam_imu by %.4f m, "
                            "%.3f deg; using cam0.T_cam_imu and cam1.T_cn_cnm1", path, np.linalg.norm(D[:3, 3]),
                            rotation_angle_deg(D[:3, :3]))
    try:
        return CalibrationConfig(left=left, right=right, T_left_right=T_left_right.tolist(),
                                 T_body_cam=T_body_cam.tolist(), body_name=body)
    except ValidationError as e:   # our calibration checks, named by the Kalibr keys they come from
        names = {"left": "cam0", "right": "cam1", "T_left_right": "cam1.T_cn_cnm1 (inverted)",
                 "T_body_cam": "cam0.T_cam_imu (inverted)"}
        parts = []
        for err in e.errors():
            loc = [str(x) for x in err["loc"]]
            key = ".".join([names.get(loc[0], loc[0])] + loc[1:]) if loc else "<root>"
            parts.append(f"{key}: {err['msg'].removeprefix('Value error, ')}")
        raise UserError(f"{path}: " + "; ".join(parts)) from None


def file_layout(path: str | os.PathLike) -> str:
    """"kalibr" for a Kalibr camchain, else "forest-slam" (our calibration layout)."""
    return "kalibr" if is_camchain(_read_yaml(Path(path))) else "forest-slam"


def read_calibration(path: str | os.PathLike) -> CalibrationConfig:
    """A calibration file in either layout: a Kalibr camchain, or ours (a `calibration:` mapping or
    the mapping itself, validated as a config is)."""
    path = Path(path)
    data = _read_yaml(path)
    if is_camchain(data):
        cal = camchain_to_config(data, path)
        log.info("%s: Kalibr camchain (cam0 = left, cam1 = right, body %s)", path, cal.body_name)
        return cal
    return CalibrationConfig.model_validate(load_calibration_dict(path))


def read_T_body_cam(path: str | os.PathLike) -> tuple[np.ndarray, str]:
    """(T_body_cam, body name) from a file: a Kalibr camchain-imucam (inverse of cam0.T_cam_imu,
    body "imu"), a mapping with `T_body_cam` (and optional `body_name`), or a bare 4x4 matrix."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"--body-from-cam: file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise UserError(f"{path} is not valid YAML: {e}") from None
    if isinstance(data, dict) and isinstance(data.get("cam0"), dict):
        if "T_cam_imu" not in data["cam0"]:
            raise UserError(f"{path}: missing key cam0.T_cam_imu (a Kalibr camchain-imucam has it)")
        return inv_T(_matrix(data["cam0"]["T_cam_imu"], path, "cam0.T_cam_imu")), "imu"
    if isinstance(data, dict) and isinstance(data.get("calibration"), dict):
        data = data["calibration"]
    if isinstance(data, dict):
        if "T_body_cam" not in data:
            raise UserError(f"{path}: missing key T_body_cam (or give a bare 4x4 matrix, or a Kalibr camchain "
                            f"with cam0.T_cam_imu)")
        return _matrix(data["T_body_cam"], path, "T_body_cam"), str(data.get("body_name", "body"))
    return _matrix(data, path, "the matrix"), "body"


def describe(cal: CalibrationConfig) -> dict[str, Any]:
    """What a user checks in a calibration: image size, baseline, the rectified camera and how far
    rectification turns each camera (degrees about x, y, z of the rotation vector, and in total)."""
    from forestslam.datasets.calibration import StereoCalibration

    sc = StereoCalibration.from_config(cal)
    cam = sc.rectified_camera
    # R1 turns raw left into rectified left coordinates; both rectified cameras share one orientation,
    # so the right one's is R2 = R1 @ R_left_right
    R1 = sc.T_left_rectleft[:3, :3].T
    R2 = R1 @ sc.T_left_right[:3, :3]

    def rot(R: np.ndarray) -> dict[str, float]:
        import cv2

        rv = cv2.Rodrigues(np.asarray(R, float))[0].reshape(3)
        return {"x_deg": math.degrees(rv[0]), "y_deg": math.degrees(rv[1]), "z_deg": math.degrees(rv[2]),
                "angle_deg": rotation_angle_deg(R)}

    T = sc.T_left_right
    return {
        "image_size": list(sc.image_size),
        "left": {"K": sc.left.K.tolist(), "distortion": sc.left.dist.tolist()},
        "right": {"K": sc.right.K.tolist(), "distortion": sc.right.dist.tolist()},
        "right_camera_in_left_m": T[:3, 3].tolist(),
        "baseline_m": float(np.linalg.norm(T[:3, 3])),
        "right_rotation_deg": rotation_angle_deg(T[:3, :3]),
        "rectified": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "baseline_m": cam.baseline},
        "rectification_left": rot(R1),
        "rectification_right": rot(R2),
        "body_name": sc.body_name,
        "T_body_cam": sc.T_body_cam.tolist(),
    }


__all__ = ["is_camchain", "file_layout", "camchain_to_config", "read_calibration", "read_T_body_cam", "describe"]
