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
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from backend.config import BackendConfig
from frontend.config import DegradationConfig, FeaturesConfig, OdometryConfig, StereoConfig
from loop.config import LoopConfig
from mapping.config import MappingConfig


class ConfigError(ValueError):
    """A configuration problem, naming the file and key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


def _check_4x4(v: list[list[float]]) -> list[list[float]]:
    if len(v) != 4 or any(len(r) != 4 for r in v):
        raise ValueError("must be a 4x4 matrix (4 rows of 4 numbers)")
    return v


class CameraConfig(_Strict):
    """Pinhole + radial-tangential (OpenCV k1 k2 p1 p2 [k3]) intrinsics of one camera."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    width: int
    height: int


class CalibrationConfig(_Strict):
    left: CameraConfig
    right: CameraConfig
    T_left_right: list[list[float]]            # right camera in the left camera frame
    T_body_cam: list[list[float]] = Field(default_factory=lambda: [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)])
    body_name: str = "body"

    _v1 = field_validator("T_left_right", "T_body_cam")(_check_4x4)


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


class EvalConfig(_Strict):
    rpe_segment_m: float | Literal["auto"] = "auto"   # auto: 20 m below 300 m path, else 100 m
    rpe_short_segment_m: float = 20.0
    rpe_long_segment_m: float = 100.0
    rpe_short_path_m: float = 300.0
    gt_map: str | None = None                          # ground-truth scan for map-eval
    T_gt_world: list[list[float]] | None = None
    revisit_max_dist_m: float = 3.0
    revisit_max_angle_deg: float = 30.0


class Config(_Strict):
    name: str = "forest-slam"
    mode: Literal["stereo", "mono"] = "stereo"
    device: str = "auto"
    seed: int = 0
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


def _format_validation_error(err: ValidationError, source: str) -> str:
    lines = [f"invalid config {source}:"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "<root>"
        kind = e["type"]
        if kind == "extra_forbidden":
            msg = "unknown key"
        elif kind == "missing":
            msg = "missing required key"
        else:
            msg = e["msg"]
            if "input" in e and not isinstance(e["input"], dict):
                msg += f" (got {e['input']!r})"
        lines.append(f"  {key}: {msg}")
    return "\n".join(lines)


def read_yaml(path: str | os.PathLike) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config {p} is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"config {p}: top level must be a mapping, got {type(data).__name__}")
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
        cal = read_yaml(calibration)
        cal = cal.get("calibration", cal)
        try:
            CalibrationConfig.model_validate(cal)
        except ValidationError as e:
            raise ConfigError(_format_validation_error(e, str(calibration)).replace("  ", "  calibration.", 1)) from None
        data = dict(data)
        data["calibration"] = cal
    if overrides:
        data = apply_overrides(data, overrides)
        source += " (with --set overrides)"
    return config_from_dict(data, source)


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
