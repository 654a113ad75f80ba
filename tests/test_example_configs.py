"""The example configs that mirror the robot's are config/agro.toml with a few endpoints changed.

``config/examples/vcan.toml`` (a laptop with vcan0/vcan1) and ``config/examples/bench-hil.toml``
(the served robot on a bench PC) must answer as the same robot: same motors, node ids, gains,
limits and loop. A copy that drifts from agro.toml (an old law, old node ids) would make
`agro hil serve` serve another robot than the one `agro run` expects, so every key but the
endpoints below is compared with agro.toml's.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from firmware_py.config import load_config

REPO = Path(__file__).resolve().parent.parent


def _raw(path: Path) -> dict[str, Any]:
    return tomllib.loads(path.read_text(encoding="utf-8"))


def _with_robot_endpoints(doc: dict[str, Any], robot: dict[str, Any]) -> dict[str, Any]:
    """``doc`` with the endpoint keys set to the robot config's values."""
    out = copy.deepcopy(doc)
    for mine, theirs in zip(out["can"]["bus"], robot["can"]["bus"], strict=True):
        mine["uri"] = theirs["uri"]
    out["imu"]["url"] = robot["imu"]["url"]
    out["log"]["dir"] = robot["log"]["dir"]
    return out


@pytest.mark.parametrize("name", ["vcan.toml", "bench-hil.toml"])
def test_mirror_configs_differ_from_the_robot_only_in_endpoints(name: str) -> None:
    robot = _raw(REPO / "config" / "agro.toml")
    mirror = _raw(REPO / "config" / "examples" / name)
    assert _with_robot_endpoints(mirror, robot) == robot, f"{name} drifted from config/agro.toml"
    # and the endpoints really are the example's own (a mirror that points at the robot's
    # interfaces from a laptop would be a wrong example)
    assert mirror["log"]["dir"] != robot["log"]["dir"]
    load_config(REPO / "config" / "examples" / name)


def test_the_comparison_sees_a_drifted_gain() -> None:
    robot = _raw(REPO / "config" / "agro.toml")
    drifted = copy.deepcopy(_raw(REPO / "config" / "examples" / "vcan.toml"))
    drifted["control"]["law"] = "bs" if robot["control"]["law"] != "bs" else "pd"
    assert _with_robot_endpoints(drifted, robot) != robot
