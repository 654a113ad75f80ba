"""`agro run`: exit status (0 only for a clean run, 3 after a fault) and --duration as wall-clock time."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from firmware_py import cli
from firmware_py.commands.run import EXIT_FAULT, exit_status
from firmware_py.config import Config
from firmware_py.firmware import Firmware
from firmware_py.state_machine import FaultCode, State
from tests.test_firmware import airborne, make_rig, tick
from tests.test_firmware_run import virtual_config


def test_clean_run_exits_0(cfg: Config, capsys: pytest.CaptureFixture[str]) -> None:
    fw, _imu, _hubs, _steer, clock = airborne(cfg)
    fw.disarm()
    assert tick(fw, clock) is State.IDLE
    assert exit_status(fw) == 0
    assert capsys.readouterr().err == ""


def test_stopped_in_fault_exits_3_naming_the_fault(cfg: Config, capsys: pytest.CaptureFixture[str]) -> None:
    fw, _imu, hubs, _steer, clock = airborne(cfg)
    hubs.fault = "hub1 (node 0): heartbeat lost"
    assert tick(fw, clock) is State.FAULT
    assert exit_status(fw) == EXIT_FAULT == 3
    assert "stopped in FAULT (DRIVER: hub1 (node 0): heartbeat lost)" in capsys.readouterr().err


def test_fault_latched_while_armed_and_cleared_still_exits_3(cfg: Config,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    fw, _imu, hubs, _steer, clock = airborne(cfg)
    hubs.fault = "hub2 (node 1): heartbeat lost"
    assert tick(fw, clock) is State.FAULT
    hubs.fault = ""
    fw.clear_fault()
    assert tick(fw, clock) is State.IDLE                  # cleared: the run ends in IDLE ...
    assert fw.sm.armed_faults == 1
    assert exit_status(fw) == EXIT_FAULT                  # ... but a fault happened with torque enabled
    assert "1 fault(s) latched while armed (first: DRIVER: hub2 (node 1): heartbeat lost)" \
        in capsys.readouterr().err


def test_fault_in_idle_that_was_cleared_is_a_clean_run(cfg: Config) -> None:
    fw, _imu, hubs, _steer, clock = make_rig(cfg, None)
    fw.start()
    hubs.fault = "hub1 (node 0): no heartbeat within 50 ms of start-up"
    fw.step()
    assert fw.state is State.FAULT and fw.sm.fault_code is FaultCode.DRIVER
    hubs.fault = ""
    fw.clear_fault()
    assert tick(fw, clock) is State.IDLE
    assert fw.sm.armed_faults == 0 and exit_status(fw) == 0


def test_duration_is_wall_clock_not_a_cycle_count(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every step takes >= 2 ms (ten times the period): a cycle count of 0.2 s · 1 kHz = 200 steps
    would run >= 0.4 s; wall-clock time ends the run after about 100 steps."""
    steps = [0]
    real_step = Firmware.step

    def slow_step(self: Firmware) -> State:
        steps[0] += 1
        time.sleep(0.002)
        return real_step(self)

    monkeypatch.setattr(Firmware, "step", slow_step)
    cfg_path = virtual_config(tmp_path, "dur")
    t0 = time.monotonic()
    rc = cli.main(["run", "--config", str(cfg_path), "--duration", "0.2", "--no-rt", "--no-log"])
    wall = time.monotonic() - t0
    assert rc in (0, EXIT_FAULT)
    assert 0 < steps[0] <= 110, (steps[0], wall)           # at most 0.2 s / 2 ms (+ slack)


def test_realtime_set_up_runs_before_the_drivers_start(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """mlockall / SCHED_FIFO can take hundreds of ms: they run before fw.start(), so no start-up
    window is open while they do."""
    import firmware_py.commands.run as run_cmd
    from firmware_py.rt import RtReport

    order: list[str] = []

    def fake_rt(loop: object, **kw: object) -> RtReport:
        order.append("realtime")
        return RtReport()

    real_start = Firmware.start

    def start(self: Firmware) -> None:
        if not self._started:
            order.append("start")
        real_start(self)

    monkeypatch.setattr(run_cmd, "apply_realtime", fake_rt)
    monkeypatch.setattr(Firmware, "start", start)
    cfg_path = virtual_config(tmp_path, "rtorder")
    rc = cli.main(["run", "--config", str(cfg_path), "--duration", "0.05", "--no-log"])
    assert rc in (0, EXIT_FAULT)
    assert order == ["realtime", "start"]
