"""The runtime tests' rig: the simulated IMU and drivers of :mod:`hil.robot.sim_io`, plus their own checks.

FakeImu (= :class:`hil.robot.sim_io.SimImu`) delivers a fresh sample (received "now") once per
millisecond of the SimClock (its sample clock, the clock's ``next_event``) unless told otherwise;
FakeDriver (= :class:`hil.robot.sim_io.SimDriver`) records every torque command
with its time stamp. Tests script faults by setting attributes between cycles.
"""

from __future__ import annotations

import math

from drivers.imu import ImuSample
from firmware_py.clock import SimClock
from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.control.base import AttitudeLaw
from firmware_py.firmware import Firmware
from hil.robot.sim_io import SimDriver as FakeDriver
from hil.robot.sim_io import SimImu as FakeImu

G = 9.80665


class RaisingLaw(AttitudeLaw):
    name = "raising"

    def __init__(self, inner: AttitudeLaw) -> None:
        self.inner = inner
        self.raise_now = False

    def step(self, x, xdot, ref, model, st, out) -> None:  # type: ignore[no-untyped-def]
        if self.raise_now:
            raise ZeroDivisionError("law blew up")
        self.inner.step(x, xdot, ref, model, st, out)


def make_rig(cfg: Config, law: AttitudeLaw | None = None, **kw: object
             ) -> tuple[Firmware, FakeImu, FakeDriver, FakeDriver, SimClock]:
    """Firmware with a FakeImu, a hub driver and a steering driver (two buses) on a SimClock."""
    imu = FakeImu()
    hubs = FakeDriver([m.name for m in cfg.motors_by_role("hub")])
    d1, d2 = (math.radians(v) for v in cfg.robot.steer_deg)
    steer = FakeDriver([m.name for m in cfg.motors_by_role("steer")], [d1, d2, d1, d2])
    clock = SimClock()
    clock.next_event = imu.next_sample_ns     # lockstep: the loop jumps to the next sample
    fw = Firmware(cfg, imu, [hubs, steer], clock, law or make_law("bs", cfg), **kw)  # type: ignore[arg-type]
    return fw, imu, hubs, steer, clock


def last_torques(drv: FakeDriver) -> tuple[float, ...]:
    return drv.sent[-1][1]


# ------------------------------------------------------------ the fakes ---
def test_fake_imu_updates_sample_in_place() -> None:
    imu = FakeImu()
    s = ImuSample()
    att = s.attitude_rad
    assert imu.poll(123, s) == 1
    assert s.attitude_rad is att and s.attitude_rx_ns == 123 and s.attitude_age_ns(200) == 77
    imu.deliver = False
    assert imu.poll(1_000_500, s) == 0 and s.attitude_age_ns(1_000_500) == 1_000_377


def test_fake_imu_has_a_sample_clock() -> None:
    """One sample per period of the poller's clock, however often it polls: the newest due one."""
    imu = FakeImu(period_ns=1_000_000)
    s = ImuSample()
    got = [imu.poll(t, s) for t in range(0, 3_000_001, 100_000)]   # 31 polls over 3 ms
    assert got == [1] + [0] * 9 + [1] + [0] * 9 + [1] + [0] * 9 + [1]
    assert s.updates == 4 and imu.next_sample_ns() == 4_000_000
    assert imu.poll(7_500_000, s) == 1 and s.updates == 5 and imu.next_sample_ns() == 8_000_000
    imu.deliver = False                                   # samples due meanwhile are lost
    assert imu.poll(9_000_000, s) == 0 and imu.next_sample_ns() == 10_000_000


def test_fake_driver_records_commands() -> None:
    d = FakeDriver(["a", "b"])
    d.send_torques([1.0, -2.0], 7)
    assert d.sent == [(7, (1.0, -2.0))]
    d.safe_stop()
    assert d.stopped == 1 and d.sent[-1] == (-1, (0.0, 0.0))
