"""Configs: strict validation with errors that name the key and file, overrides, resolved dumps."""

from pathlib import Path

import pytest
import yaml

from forestslam.config import ConfigError, dump_config, load_config

REPO = Path(__file__).resolve().parents[1]


def test_botanic_garden_config_loads_with_reference_values():
    cfg = load_config(REPO / "configs" / "botanic_garden.yaml")
    assert cfg.calibration.left.fx == pytest.approx(642.9165664800531)
    assert cfg.calibration.right.distortion[:2] == pytest.approx([-0.057705696896734, 0.086955444511364])
    assert cfg.calibration.T_left_right[0][3] == pytest.approx(0.253736175410149)
    assert cfg.calibration.T_body_cam[2][3] == pytest.approx(-0.0087318)
    assert cfg.dataset.left_topic == "/dalsa_rgb/left/image_raw"
    assert cfg.eval.rpe_short_segment_m == 20.0 and cfg.eval.rpe_long_segment_m == 100.0


def test_unknown_key_names_key_and_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump({"features": {"max_keypoint": 10}}))
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert "features.max_keypoint" in str(e.value) and "unknown key" in str(e.value)
    assert str(p) in str(e.value)


def test_wrong_type_and_missing_key(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump({"stereo": {"block_size": "seven"},
                                 "calibration": {"left": {"fx": 1.0}}}))
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert "stereo.block_size" in msg
    assert "calibration.left.fy: missing required key" in msg
    assert "calibration.right: missing required key" in msg


def test_overrides_are_typed_and_validated(tmp_path):
    cfg = load_config(None, ["features.max_keypoints=2048", "loop.enabled=false", "features.name=orb+bf"])
    assert cfg.features.max_keypoints == 2048 and cfg.loop.enabled is False and cfg.features.name == "orb+bf"
    with pytest.raises(ConfigError, match="features.max_keypoints"):
        load_config(None, ["features.max_keypoints=many"])
    with pytest.raises(ConfigError, match="must look like"):
        load_config(None, ["features.max_keypoints"])


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config(REPO / "configs" / "botanic_garden.yaml", ["odometry.frame_interval=5"])
    p = tmp_path / "resolved.yaml"
    p.write_text(dump_config(cfg))
    again = load_config(p)
    assert again == cfg


def test_bad_yaml_and_missing_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("features: [unclosed")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
