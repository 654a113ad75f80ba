"""The example configs that mirror the robot's are config/agro.toml with a few endpoints changed.

``config/examples/vcan.toml`` (a laptop with vcan0/vcan1) and ``config/examples/bench-hil.toml``
(the served robot on a bench PC) must answer as the same robot: same motors, node ids, gains,
limits and loop. A copy that drifts from agro.toml (an old law, old node ids) would make
`agro hil serve` serve another robot than the one `agro run` expects, so every key but the
endpoints below is compared with agro.toml's.

``config/examples/ak-steering.toml`` is the same robot with its steering joints on CubeMars AK
motors over MIT: it may differ only in the AK layout (the extra bus, the steering motors'
protocol, bus, MIT id and encoding ranges).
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


# config/examples/ak-steering.toml: the robot with its steering joints on CubeMars AK motors (MIT).
# These keys, and only these, are the AK layout's own; every other key is agro.toml's.
AK_BUS_KEYS = ("name", "uri", "bitrate")                      # the extra bus can2
AK_STEER_KEYS = ("protocol", "bus", "node_id", "mit_p_max_rad", "mit_v_max_rad_s", "mit_t_max_nm")


def _with_robot_steering(doc: dict[str, Any], robot: dict[str, Any]) -> dict[str, Any]:
    """``doc`` without its AK-layout keys: the robot's buses, and the robot's values of
    :data:`AK_STEER_KEYS` on the steering motors (absent where the robot has none)."""
    out = copy.deepcopy(doc)
    extra = out["can"]["bus"][len(robot["can"]["bus"]):]
    assert all(set(b) <= set(AK_BUS_KEYS) for b in extra), extra
    out["can"]["bus"] = out["can"]["bus"][:len(robot["can"]["bus"])]
    theirs = {m["name"]: m for m in robot["motor"]}
    for m in out["motor"]:
        if m.get("role") != "steer":
            continue
        for k in AK_STEER_KEYS:
            m.pop(k, None)
            if k in theirs[m["name"]]:
                m[k] = theirs[m["name"]][k]
    return out


def test_ak_steering_differs_from_the_robot_only_in_the_ak_layout() -> None:
    robot = _raw(REPO / "config" / "agro.toml")
    ak = _raw(REPO / "config" / "examples" / "ak-steering.toml")
    assert _with_robot_steering(ak, robot) == robot, "ak-steering.toml drifted from config/agro.toml"
    cfg = load_config(REPO / "config" / "examples" / "ak-steering.toml")
    # the layout itself: hubs on ODrives as on the robot, steering joints on AK over two buses,
    # MIT ids off the master id 0 and unique per bus
    from drivers import mit
    from drivers.protocols import shared_bus_conflict

    steer = [m for m in cfg.motors if m.role == "steer"]
    assert {m.protocol for m in steer} == {"mit"}
    assert [m.node_id for m in cfg.motors if m.role == "hub"] == [0, 1, 2, 3]
    assert all(m.node_id != mit.DEFAULT_MASTER_ID for m in steer)
    assert len({(m.bus, m.node_id) for m in steer}) == len(steer)
    assert sorted({m.bus for m in steer}) == ["can1", "can2"]
    assert shared_bus_conflict(cfg.motors) == ""


@pytest.mark.parametrize("drift", ["law", "estimator", "hub_id", "heartbeat", "steer_limit"])
def test_the_ak_comparison_sees_drift(drift: str) -> None:
    robot = _raw(REPO / "config" / "agro.toml")
    ak = copy.deepcopy(_raw(REPO / "config" / "examples" / "ak-steering.toml"))
    if drift == "law":
        ak["control"]["law"] = "bs"
    elif drift == "estimator":
        del ak["control"]["estimator"]
    elif drift == "hub_id":
        ak["motor"][0]["node_id"] += 1
    elif drift == "heartbeat":
        del ak["can"]["heartbeat_rate_hz"]
    else:
        ak["motor"][4]["torque_limit_nm"] = 9.0      # a steering key that is not the AK layout's
    assert _with_robot_steering(ak, robot) != robot


def test_mixed_bus_differs_from_the_robot_only_in_its_steering_layout() -> None:
    """config/examples/mixed-bus.toml (an ODrive and an AK joint on each steering bus) is the robot
    too: only the steering layout (protocol, bus, ids, MIT ranges, the extra bus) is its own."""
    robot = _raw(REPO / "config" / "agro.toml")
    mixed = _raw(REPO / "config" / "examples" / "mixed-bus.toml")
    assert _with_robot_steering(mixed, robot) == robot, "mixed-bus.toml drifted from config/agro.toml"
    cfg = load_config(REPO / "config" / "examples" / "mixed-bus.toml")
    for bus in ("can1", "can2"):
        assert {m.protocol for m in cfg.motors if m.bus == bus} == {"odrive", "mit"}
