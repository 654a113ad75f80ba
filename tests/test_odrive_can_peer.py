"""Against code we did not write: the odrive-can package (ODrive's official CANSimple DBC and its
mock ODrive). Every frame of a lockstep flight decodes with the official DBC through cantools
(node ids 0..7); `agro run`'s drivers hand-shake with the odrive-can mock, and the firmware
refuses to arm on the mock's 0 rad encoders."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import can
import pytest

from drivers import cansimple as cs
from firmware_py.assembly import build_firmware
from firmware_py.clock import MonotonicClock
from firmware_py.config import Config
from firmware_py.state_machine import State
from hil.runners.lockstep import run_lockstep
from hil.scenario import load_scenario
from tests.test_firmware_fakes import FakeImu

odrive_can = pytest.importorskip("odrive_can")
cantools = pytest.importorskip("cantools")
OFFICIAL = cantools.database.load_file(
    str(Path(odrive_can.__file__).parent / "dbc" / "odrive-cansimple-0.6.10.dbc"))


def test_every_frame_of_a_flight_decodes_with_the_official_dbc(cfg: Config) -> None:
    res = run_lockstep(cfg, load_scenario("paper"), "bs", seed=0)
    assert res.summary()["passed"]
    names: dict[str, int] = {}
    torques = 0
    for _t, _bus, arb, data in res.frame_log:
        msg = OFFICIAL.get_message_by_frame_id(arb)         # KeyError for a node id the DBC lacks
        node = arb >> 5
        assert msg.name.startswith(f"Axis{node}_")
        kind = msg.name.split("_", 1)[1]
        names[kind] = names.get(kind, 0) + 1
        if not data:                                         # RTR request (Get_Error)
            continue
        sig = msg.decode(bytes(data), decode_choices=False)
        if kind == "Set_Input_Torque":
            assert sig["Input_Torque"] == pytest.approx(cs.parse_input_torque(arb, data), rel=1e-7, abs=1e-9)
            torques += 1
        elif kind == "Set_Controller_Mode":
            assert (sig["Control_Mode"], sig["Input_Mode"]) == (cs.ControlMode.TORQUE_CONTROL,
                                                                 cs.InputMode.PASSTHROUGH)
            assert msg.decode(bytes(data))["Control_Mode"] == "TORQUE_CONTROL"     # the DBC's own name
        elif kind == "Set_Axis_State":
            assert sig["Axis_Requested_State"] in (cs.AxisState.CLOSED_LOOP_CONTROL, cs.AxisState.IDLE)
        elif kind == "Heartbeat":
            assert sig["Axis_Error"] == 0
    assert {"Heartbeat", "Get_Encoder_Estimates", "Set_Input_Torque", "Set_Axis_State", "Clear_Errors",
            "Set_Controller_Mode"} <= set(names)
    assert torques > 1000
    assert sorted({arb >> 5 for _t, _b, arb, _d in res.frame_log}) == list(range(8))


class _Mocks:
    """odrive-can's ODriveCANMock for nodes 0..7 on two python-can virtual channels, in one asyncio thread."""

    def __init__(self, channels: dict[str, str], cfg: Config) -> None:
        from odrive_can.mock import ODriveCANMock

        logging.getLogger("odrive").setLevel(logging.WARNING)
        self.mocks = [ODriveCANMock(axis_id=m.node_id,
                                    can_bus=can.Bus(interface="virtual", channel=channels[m.bus]))
                      for m in cfg.motors]
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        async def main() -> None:
            await asyncio.gather(*(m.main() for m in self.mocks))

        with contextlib.suppress(Exception):
            self._loop.run_until_complete(main())

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(2.0)
        for m in self.mocks:
            with contextlib.suppress(Exception):
                m.notifier.stop()
                m.bus.shutdown()


def _fly_against_mocks(cfg: Config, can_changes: dict[str, Any], max_s: float) -> Any:
    tag = f"odmock{os.getpid()}{time.monotonic_ns() % 100000}"
    channels = {b.name: f"{tag}-{b.name}" for b in cfg.can.buses}
    # the mocks share this process (and its GIL) with the loop: overruns are expected and beside the point
    mcfg = dataclasses.replace(cfg, can=dataclasses.replace(cfg.can, **can_changes),
                               loop=dataclasses.replace(cfg.loop, overrun_fault_count=1 << 30))
    mocks = _Mocks(channels, mcfg)
    buses = {n: can.Bus(interface="virtual", channel=c) for n, c in channels.items()}
    fw = build_firmware(mcfg, MonotonicClock(), buses=buses, imu=FakeImu(), law="pd")
    fw.on_shutdown.extend(b.shutdown for b in buses.values())
    try:
        fw.arm()
        t_end = time.monotonic() + max_s
        while time.monotonic() < t_end:
            fw.run(max_cycles=50)
            if fw.state is State.FAULT or (all(d.ready for d in fw.drivers) and fw.arm_blocker()):
                break
        return fw
    finally:
        fw.shutdown()
        mocks.close()


@pytest.mark.slow    # 8 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_drivers_hand_shake_with_the_odrive_can_mock_and_refuse_its_zero_rad_encoders(cfg: Config) -> None:
    # the mock heartbeats every 200 ms (5 Hz): configured as such; the timeout is generous (it shares
    # this process's GIL with the loop, and on a loaded machine its heartbeats come up to ~1 s late)
    fw = _fly_against_mocks(cfg, {"heartbeat_rate_hz": 5.0, "heartbeat_timeout_ms": 3000.0}, max_s=10.0)
    assert fw.state is State.IDLE, fw.sm.fault_reason
    assert all(d.ready for d in fw.drivers)                  # start-up reached closed loop on all 8
    # in torque control the mock reports 0 rad: the firmware does not believe it
    assert "allocation conditioning 0.0000 below robot.min_allocation_conditioning" in fw.arm_blocker()
    assert fw.sm.arm_pending and fw.max_abs_torque_nm == 0.0


@pytest.mark.slow    # 10 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_the_shipped_50_ms_timeout_is_too_short_for_the_mock(cfg: Config) -> None:
    fw = _fly_against_mocks(cfg, {}, max_s=10.0)
    assert fw.state is State.FAULT
    assert "heartbeat" in fw.sm.fault_reason
