"""Place for the served flight on ``socketcan:vcan0`` / ``socketcan:vcan1`` (marked ``socketcan``).

To be added once ``agro hil serve`` exists: ``agro hil serve`` and ``agro run`` as separate
processes on vcan0/vcan1 with the config from :func:`slow_machine_config`; check start-up, torque
frames on both buses, FAULT and zero torque when the IMU stops, zero torque and IDLE on SIGTERM.
No test is defined here yet: ``make vcan-test`` collects the other socketcan tests.
"""

from __future__ import annotations

import copy
from typing import Any

from firmware_py.config import parse_config


def slow_machine_config(raw: dict[str, Any]) -> dict[str, Any]:
    """``raw`` (the TOML document of config/agro.toml) for a flight on vcan under TCG emulation.

    The buses become socketcan:vcan0 / vcan1 (same bus names, so motors stay mapped) and the limits
    that assume a real-time 1 kHz machine are loosened, because an emulated guest is late by
    milliseconds (1 kHz loop lateness p99 0.5-2.2 ms, max ~8 ms):

    - ``can.heartbeat_timeout_ms`` 50 → 1000: feedback frames arrive in bursts, not every 10 ms;
    - ``imu.max_age_ms`` 5 → 200: an IMU sample is "old" after a scheduling hiccup, not a fault;
    - ``loop.overrun_fault_count`` 10 → 100000: missed deadlines are the emulator's, not the law's;
    - ``loop.sched_priority`` 0 and ``loop.cpu_affinity`` []: no SCHED_FIFO / pinning in the guest.
    """
    out = copy.deepcopy(raw)
    for bus in out["can"]["bus"]:
        bus["uri"] = f"socketcan:v{bus['name']}"
    out["can"]["heartbeat_timeout_ms"] = 1000.0
    out["imu"]["max_age_ms"] = 200.0
    out["loop"]["overrun_fault_count"] = 100000
    out["loop"]["sched_priority"] = 0
    out["loop"]["cpu_affinity"] = []
    return out


def test_slow_machine_config_keeps_motors_mapped(raw_cfg: dict[str, Any]) -> None:
    slow = slow_machine_config(raw_cfg)
    assert [b["uri"] for b in slow["can"]["bus"]] == ["socketcan:vcan0", "socketcan:vcan1"]
    assert [b["name"] for b in slow["can"]["bus"]] == [b["name"] for b in raw_cfg["can"]["bus"]]
    assert slow["can"]["heartbeat_timeout_ms"] > raw_cfg["can"]["heartbeat_timeout_ms"]
    assert raw_cfg["can"]["bus"][0]["uri"] == "socketcan:can0"      # the input is not modified
    cfg = parse_config(slow, "slow")                                  # the loosened values validate
    assert cfg.can.heartbeat_timeout_ms == 1000.0 and cfg.imu.max_age_ms == 200.0
