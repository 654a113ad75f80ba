"""Deterministic re-run of HIL flights of every example config, with that config passed again.

``agro hil --scenario S --config X --record D`` then ``agro replay D/flight-… --rerun --config X``
must reproduce every torque frame. Before the fix, a scenario's ``[firmware]`` section (the paper
scenario lifts robot.wheel_speed_limit_rad_s to 1e6) changed the flown config but not the re-run's:
ak-steering's paper flight re-ran with 66 mismatches from cycle 153 (limit flags 0 recorded, 2 re-run).
The HIL now records what the scenario changed (meta.json ``scenario_overrides``) and the re-run
applies it on top of ``--config``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from firmware_py.config import load_config
from tests.cli_run import agro

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((REPO / "config" / "examples").glob("*.toml"))
# paper: a [firmware] override (wheel-speed limit); steering-reconfig: steering mode + choose
# overrides; heartbeat-lost: a motor fault (FAULT path, zero torque); odrive-10hz-configured:
# can.heartbeat_* overrides
SCENARIOS = ("paper", "steering-reconfig", "heartbeat-lost", "odrive-10hz-configured")


def _fly_and_rerun(tmp_path: Path, config: Path, scenario: str) -> dict:
    root = tmp_path / "D"
    rc, _out, err = agro("hil", "--scenario", scenario, "--config", str(config), "--record", str(root))
    assert rc in (0, 1), err                      # 1: the scenario's own expectation failed, still recorded
    (flight,) = sorted(root.glob("flight-*"))
    rc, out, err = agro("replay", str(flight), "--rerun", "--config", str(config), "--json")
    assert rc in (0, 1), err
    return json.loads(out)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.parametrize("config", EXAMPLES, ids=lambda p: p.stem)
def test_rerun_with_the_flights_config_file_reproduces_every_torque_frame(tmp_path: Path, config: Path,
                                                                          scenario: str) -> None:
    res = _fly_and_rerun(tmp_path, config, scenario)
    assert res["frames"] > 0 and res["rerun_frames"] == res["frames"]
    assert res["mismatches"] == 0, res["first_mismatch"]
    assert not any("differs from the config the flight flew" in n for n in res["notes"]), res["notes"]


def test_the_paper_override_is_recorded_and_applied(tmp_path: Path) -> None:
    """The finding itself: ak-steering + paper (the scenario's wheel-speed limit 1e6)."""
    config = REPO / "config" / "examples" / "ak-steering.toml"
    assert load_config(config).robot.wheel_speed_limit_rad_s == 150.0
    res = _fly_and_rerun(tmp_path, config, "paper")
    (flight,) = sorted((tmp_path / "D").glob("flight-*"))
    meta = json.loads((flight / "meta.json").read_text(encoding="utf-8"))
    assert meta["scenario_overrides"] == {"scenario": "paper",
                                          "config": {"robot": {"wheel_speed_limit_rad_s": 1.0e6}}}
    assert res["mismatches"] == 0
    assert any("applied the flight's scenario 'paper'" in n for n in res["notes"])
