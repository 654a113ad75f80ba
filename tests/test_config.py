"""Config loading: the shipped file is valid; every kind of mistake names key, limit and value."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from firmware_py.config import ConfigError, load_config, parse_config


def test_shipped_config_has_the_papers_parameters(cfg: Any) -> None:
    r = cfg.robot
    assert r.steer_deg == (45.0, -45.0)
    assert r.J_B_kgm2 == (0.662, 0.940, 1.448)
    assert r.J_W_kgm2 == (0.006565, 0.011689, 0.006565)
    assert r.J_mW_kgm2 == (0.3055, 0.4103, 0.7158)
    assert r.body_torque_limit_nm == 32.1521
    assert (cfg.control.pd.kp, cfg.control.pd.kd) == (122.6497, 19.9977)
    assert (cfg.control.bs.k1, cfg.control.bs.k2) == (20.0, 1800.0)
    assert (cfg.control.abs.k1, cfg.control.abs.k2, cfg.control.abs.sigma) == (10.0, 200.0, 0.0005)
    assert [m.name for m in cfg.motors_by_role("hub")] == ["hub1", "hub2", "hub3", "hub4"]


def test_negative_inertia_names_key_limit_and_value(raw_cfg: dict[str, Any]) -> None:
    raw_cfg["robot"]["J_B_kgm2"][1] = -0.94
    with pytest.raises(ConfigError) as ei:
        parse_config(raw_cfg, "agro.toml")
    msg = str(ei.value)
    assert "robot.J_B_kgm2[1]" in msg and ">= 0.0001" in msg and "-0.94" in msg


def test_missing_key(raw_cfg: dict[str, Any]) -> None:
    del raw_cfg["robot"]["body_torque_limit_nm"]
    with pytest.raises(ConfigError, match=r"robot\.body_torque_limit_nm: missing required key"):
        parse_config(raw_cfg)


def test_typo_key_is_rejected_not_defaulted(raw_cfg: dict[str, Any]) -> None:
    raw_cfg["control"]["abs"]["sigmaa"] = 0.001
    with pytest.raises(ConfigError, match=r"control\.abs\.sigmaa: unknown key"):
        parse_config(raw_cfg)


@pytest.mark.parametrize(("section", "key", "value", "fragment"), [
    ("control", "law", "nope", "one of"),
    ("control", "rate_hz", 0.5, ">= 1"),
    ("imu", "max_age_ms", "5", "a number"),
    ("robot", "steer_deg", [45.0], "a list of 2 numbers"),
    ("robot", "body_torque_limit_nm", float("nan"), "finite"),
    ("loop", "sched_priority", 120, "[0, 99]"),
    ("state_machine", "arm_on_start", 1, "true or false"),
])
def test_bad_values(raw_cfg: dict[str, Any], section: str, key: str, value: Any, fragment: str) -> None:
    raw_cfg[section][key] = value
    with pytest.raises(ConfigError) as ei:
        parse_config(raw_cfg)
    assert f"{section}.{key}" in str(ei.value) and fragment in str(ei.value)


def test_duplicate_node_id_on_a_bus(raw_cfg: dict[str, Any]) -> None:
    raw_cfg["motor"][1]["node_id"] = raw_cfg["motor"][0]["node_id"]
    with pytest.raises(ConfigError, match="node_id 0 on bus 'can0' is already used by 'hub1'"):
        parse_config(raw_cfg)


def test_motor_on_unknown_bus(raw_cfg: dict[str, Any]) -> None:
    raw_cfg["motor"][0]["bus"] = "can7"
    with pytest.raises(ConfigError, match=r"motor\[0\]\.bus: expected one of 'can0', 'can1'"):
        parse_config(raw_cfg)


def test_unreadable_and_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "absent.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_config_error_is_a_value_error() -> None:
    assert issubclass(ConfigError, ValueError)
