"""Run configuration: YAML files validated with pydantic, CLI overrides, resolved-config dumps.

An unknown key, a missing required key or a wrong type is a `ConfigError` naming the key and
the file. Each stage owns its settings class (frontend.config, backend.config, ...); this module
composes them.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from backend.config import BackendConfig
from frontend.config import DegradationConfig, FeaturesConfig, OdometryConfig, StereoConfig
from loop.config import LoopConfig
from mapping.config import MappingConfig


class ConfigError(ValueError):
    """A configuration problem, naming the file and key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


#: Largest |R^T R - I| and |det R - 1| a calibration rotation may have.
ROTATION_TOL = 1e-6
#: Stereo baselines outside this range (metres) are taken for a unit or sign mistake.
BASELINE_RANGE_M = (1e-3, 10.0)
#: Distortion lengths OpenCV accepts (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]).
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)


def _check_4x4(v: list[list[float]]) -> list[list[float]]:
    if len(v) != 4 or any(len(r) != 4 for r in v):
        raise ValueError("must be a 4x4 matrix (4 rows of 4 numbers)")
    return v


def check_rigid(v: list[list[float]]) -> list[list[float]]:
    """A 4x4 rigid transform: finite, last row 0 0 0 1, orthonormal rotation with det +1 (within ROTATION_TOL)."""
    import numpy as np

    _check_4x4(v)
    T = np.asarray(v, dtype=float)
    if not np.isfinite(T).all():
        raise ValueError("holds a NaN or infinite number")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > ROTATION_TOL:
        raise ValueError(f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ROTATION_TOL:
        raise ValueError(f"rotation is not orthonormal (max |R^T R - I| = {err:.3g})")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > ROTATION_TOL:
        raise ValueError(f"rotation has det {det:.6g}, must be +1 (a reflection, not a rotation)")
    return v


class CameraConfig(_Strict):
    """Pinhole + radial-tangential (OpenCV k1 k2 p1 p2 [k3]) intrinsics of one camera."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    width: int = Field(gt=0)
    height: int = Field(gt=0)

    @field_validator("fx", "fy")
    @classmethod
    def _positive_focal(cls, v: float) -> float:
        if not v > 0 or v == float("inf"):
            raise ValueError(f"focal length must be positive and finite, got {v}")
        return v

    @field_validator("distortion")
    @classmethod
    def _distortion_length(cls, v: list[float]) -> list[float]:
        if len(v) not in DISTORTION_LENGTHS:
            raise ValueError(f"must hold {', '.join(map(str, DISTORTION_LENGTHS))} coefficients "
                             f"(OpenCV k1 k2 p1 p2 [k3 ...]), got {len(v)}")
        return v

    @model_validator(mode="after")
    def _principal_point_in_image(self) -> "CameraConfig":
        import math

        for k, v, size in (("cx", self.cx, self.width), ("cy", self.cy, self.height)):
            if not math.isfinite(v) or not (0 <= v <= size):
                raise ValueError(f"principal point {k} = {v} is outside the {self.width}x{self.height} image")
        return self


class CalibrationConfig(_Strict):
    left: CameraConfig
    right: CameraConfig
    T_left_right: list[list[float]]            # right camera in the left camera frame
    T_body_cam: list[list[float]] = Field(default_factory=lambda: [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)])
    body_name: str = "body"
    T_cam_lidar: list[list[float]] | None = None   # the LiDAR frame in the left camera frame (LiDAR maps)

    _v1 = field_validator("T_left_right", "T_body_cam")(check_rigid)

    @field_validator("T_cam_lidar")
    @classmethod
    def _rigid_or_none(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        return None if v is None else check_rigid(v)

    @field_validator("T_left_right")
    @classmethod
    def _baseline(cls, v: list[list[float]]) -> list[list[float]]:
        import numpy as np

        t = np.asarray(v, dtype=float)[:3, 3]
        b = float(np.linalg.norm(t))
        lo, hi = BASELINE_RANGE_M
        if t[0] <= 0:
            raise ValueError(f"baseline sign: the right camera must be at +x of the left camera (T_left_right "
                             f"maps right-camera points into the left camera), got x = {t[0]:g} m; is the "
                             f"transform inverted (T_right_left)?")
        if not lo <= b <= hi:
            raise ValueError(f"baseline {b:g} m is outside {lo:g}..{hi:g} m (units must be metres)")
        return v

    @model_validator(mode="after")
    def _same_size(self) -> "CalibrationConfig":
        l, r = self.left, self.right
        if (l.width, l.height) != (r.width, r.height):
            raise ValueError(f"left and right image sizes differ: {l.width}x{l.height} vs {r.width}x{r.height}")
        return self


class DatasetConfig(_Strict):
    left_topic: str = "/dalsa_rgb/left/image_raw"
    right_topic: str = "/dalsa_rgb/right/image_raw"
    gt_topic: str | None = "/gt_poses"
    lidar_topic: str | None = "/velodyne_points"
    pair_tolerance_s: float = 0.005
    start: int = 0
    end: int | None = None
    stride: int = Field(1, ge=1)
    max_frames: int | None = None
    bayer_pattern: Literal["RG", "BG", "GR", "GB"] | None = None  # for bayer encodings without pattern
    skip_corrupt: bool = False      # skip unreadable bag chunks (counting the images lost) instead of stopping
    max_gap_periods: float = Field(1.5, gt=1.0)   # a stamp step over this many frame periods is a gap


class EvalConfig(_Strict):
    rpe_segment_m: float | Literal["auto"] = "auto"   # auto: 20 m below 300 m path, else 100 m
    rpe_short_segment_m: float = 20.0
    rpe_long_segment_m: float = 100.0
    rpe_short_path_m: float = 300.0
    gt_map: str | None = None                          # ground-truth scan for map-eval
    # its surface mesh (point-to-mesh accuracy); default: NAME.gt_mesh.ply beside NAME.gt_map.ply when there
    gt_mesh: str | None = None
    T_gt_world: list[list[float]] | None = None
    revisit_max_dist_m: float = 3.0
    # the BA-only trajectory (BA without loops) needs a second back end, as costly as the first: opt-in
    compare_ba: bool = False
    revisit_max_angle_deg: float = 30.0


class Config(_Strict):
    name: str = "forest-slam"
    mode: Literal["stereo", "mono"] = "stereo"
    device: str = "auto"
    # Tracking in its own process, same results: 2-15 % less wall time on 2 cores, ~0.9 GB more memory (docs)
    concurrent: bool = True
    calibration: CalibrationConfig | None = None
    dataset: DatasetConfig = Field(default_factory=DatasetConfig)
    features: FeaturesConfig = Field(default_factory=FeaturesConfig)
    stereo: StereoConfig = Field(default_factory=StereoConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    degradation: DegradationConfig = Field(default_factory=DegradationConfig)
    backend: BackendConfig = Field(default_factory=BackendConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)


def _format_validation_error(err: ValidationError, source: str, prefix: str = "") -> str:
    """One line: `invalid config FILE: key: reason; key: reason` (`prefix` is put before each key)."""
    parts = []
    for e in err.errors():
        key = prefix + (".".join(str(p) for p in e["loc"]) or "<root>")
        kind = e["type"]
        if kind == "extra_forbidden":
            msg = "unknown key"
        elif kind == "missing":
            msg = "missing required key"
        else:
            msg = e["msg"]
            if kind == "value_error":
                msg = msg.removeprefix("Value error, ")
            elif "input" in e and not isinstance(e["input"], (dict, list)):
                msg += f" (got {e['input']!r})"
        parts.append(f"{key}: {msg}")
    return f"invalid config {source}: " + "; ".join(parts)


def read_yaml(path: str | os.PathLike, what: str = "config", error: type[Exception] = ConfigError) -> dict[str, Any]:
    """The YAML mapping in `path`; a missing file, bad YAML or another top level raises `error`
    with a message that names the file as `what` ("config", "calibration")."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{what} file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise error(f"{what} {p} is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise error(f"{what} {p}: top level must be a mapping, got {type(data).__name__}")
    return data


def apply_overrides(data: dict[str, Any], overrides: list[str] | None) -> dict[str, Any]:
    """Apply `a.b.c=value` overrides (value parsed as YAML) to a nested dict, returning a copy."""
    out = copy.deepcopy(data)
    for ov in overrides or []:
        if "=" not in ov:
            raise ConfigError(f"override {ov!r} must look like key.sub=value")
        key, raw = ov.split("=", 1)
        parts = [p for p in key.strip().split(".") if p]
        if not parts:
            raise ConfigError(f"override {ov!r} has an empty key")
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError:
            value = raw
        node = out
        for p in parts[:-1]:
            if not isinstance(node.get(p, {}), dict):
                raise ConfigError(f"override {ov!r}: {p} is not a section")
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def config_from_dict(data: dict[str, Any], source: str = "<dict>") -> Config:
    try:
        return Config.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_validation_error(e, source)) from None


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None,
                calibration: str | os.PathLike | None = None) -> Config:
    """Load a YAML config (or the defaults), merge a calibration file and CLI overrides, validate."""
    data: dict[str, Any] = read_yaml(path) if path else {}
    source = str(path) if path else "<defaults>"
    if calibration is not None:
        cal = load_calibration_dict(calibration)
        data = dict(data)
        data["calibration"] = cal
    if overrides:
        data = apply_overrides(data, overrides)
        source += " (with --set overrides)"
    return config_from_dict(data, source)


def load_calibration_dict(path: str | os.PathLike) -> dict[str, Any]:
    """The calibration mapping of a calibration YAML (top-level `calibration:` or the mapping itself),
    validated: a bad key, type or value is a ConfigError naming the file and `calibration.<key>`."""
    cal = read_yaml(path)
    cal = cal.get("calibration", cal)
    if not isinstance(cal, dict):
        raise ConfigError(f"invalid config {path}: calibration: must be a mapping, got {type(cal).__name__}")
    try:
        CalibrationConfig.model_validate(cal)
    except ValidationError as e:
        raise ConfigError(_format_validation_error(e, str(path), prefix="calibration.")) from None
    return cal


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
