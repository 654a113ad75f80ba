"""One set of simulated I/O doubles, in hil/: the robot package ships none, tests and bench share them."""

from __future__ import annotations

import importlib
import inspect
import math
import pkgutil

import firmware_py
from drivers.imu import ImuSample, ImuSource
from drivers.motor import MotorDriver
from firmware_py.config import Config
from hil.robot.sim_io import SimDriver, SimImu, sim_io
from tests import test_firmware_fakes


def test_the_robot_package_defines_no_imu_or_driver_doubles() -> None:
    found = []
    for info in pkgutil.walk_packages(firmware_py.__path__, "firmware_py."):
        if info.name.endswith("__main__") or info.name == "firmware_py.cli":
            continue
        mod = importlib.import_module(info.name)
        for name, obj in inspect.getmembers(mod, inspect.isclass):
            if obj.__module__ == mod.__name__ and issubclass(obj, ImuSource | MotorDriver):
                found.append(f"{info.name}.{name}")
    assert found == []


def test_tests_and_bench_use_the_same_doubles(cfg: Config) -> None:
    assert test_firmware_fakes.FakeImu is SimImu and test_firmware_fakes.FakeDriver is SimDriver
    imu, drivers = sim_io(cfg)
    assert type(imu) is SimImu and {type(d) for d in drivers} == {SimDriver}
    assert sorted(n for d in drivers for n in d.names) == sorted(m.name for m in cfg.motors)


def test_wobble_follows_its_formula_and_packs_without_recording(cfg: Config) -> None:
    imu, drivers = sim_io(cfg)
    s = ImuSample()
    assert imu.period_ns == round(1e9 / cfg.imu.attitude_rate_hz)
    for k in range(1, 300):
        assert imu.poll(k * imu.period_ns, s) == 1
        w = math.sin(2.0 * math.pi * k / 1000.0)
        for got, want in zip(s.attitude_rad + s.rates_rad_s, [0.2 * w, -0.2 * w, 0.05 * w,
                                                              1.2 * w, -1.2 * w, 0.3 * w], strict=True):
            assert math.isclose(got, want, rel_tol=1e-9, abs_tol=1e-15)
        assert s.accel_m_s2 == [0.0, 0.0, -0.5]
        assert s.attitude_rx_ns == s.accel_rx_ns == k * imu.period_ns and s.updates == k
    d = drivers[0]
    assert isinstance(d, SimDriver)
    d.send_torques([1.5] * len(d.names), 7)
    assert d.sent == [] and d.frames == len(d.names)
    assert bytes(d._bufs[0][:4]) == bytes.fromhex("0000c03f")      # 1.5 as float32 LE


def test_recording_driver_and_scripted_imu() -> None:
    d = SimDriver(["a", "b"])
    d.send_torques([1.0, -2.0], 7)
    assert d.sent == [(7, (1.0, -2.0))]
    imu = SimImu()
    s = ImuSample()
    imu.deliver_accel = False
    imu.poll(5, s)
    assert s.attitude_rad == [math.radians(-22.5), math.radians(22.5), 0.0] and s.accel_rx_ns == -1
