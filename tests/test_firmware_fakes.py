"""Scriptable fakes of the ImuSource and MotorDriver ABCs for the runtime tests, plus their own checks.

FakeImu delivers a fresh sample (received "now") on every poll unless told otherwise;
FakeDriver records every torque command with its time stamp. Tests script faults by
setting attributes between cycles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from drivers.imu import ImuSample, ImuSource, ImuStats
from drivers.motor import AxisFeedback, MotorDriver
from firmware_py.clock import SimClock
from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.control.base import AttitudeLaw
from firmware_py.firmware import Firmware

G = 9.80665


class FakeImu(ImuSource):
    def __init__(self) -> None:
        self.stats = ImuStats()
        self.attitude_rad = [math.radians(-22.5), math.radians(22.5), 0.0]
        self.rates_rad_s = [0.0, 0.0, 0.0]
        self.accel_m_s2 = [0.0, 0.0, G]       # at rest, 1 g
        self.deliver = True                   # False: nothing new arrives (goes stale)
        self.deliver_accel = True
        self.fault = ""
        self.raise_on_poll: Exception | None = None
        self.opened = 0
        self.closed = 0
        self.polls = 0

    def open(self) -> None:
        self.opened += 1

    def poll(self, now_ns: int, sample: ImuSample) -> int:
        self.polls += 1
        if self.raise_on_poll is not None:
            raise self.raise_on_poll
        if not self.deliver:
            return 0
        sample.attitude_rad[:] = self.attitude_rad
        sample.rates_rad_s[:] = self.rates_rad_s
        sample.attitude_rx_ns = now_ns
        sample.updates += 1
        if self.deliver_accel:
            sample.accel_m_s2[:] = self.accel_m_s2
            sample.accel_rx_ns = now_ns
        self.stats.received += 1
        return 1

    def fault_reason(self) -> str:
        return self.fault

    def close(self) -> None:
        self.closed += 1


class FakeDriver(MotorDriver):
    def __init__(self, names: Sequence[str], steer_pos_rad: Sequence[float] | None = None) -> None:
        self.names = tuple(names)
        self.feedback = tuple(AxisFeedback() for _ in self.names)
        for i, f in enumerate(self.feedback):
            f.vel_rx_ns = 0
            f.heartbeat_rx_ns = 0
            if steer_pos_rad is not None:
                f.pos_rad = steer_pos_rad[i]
        self.sent: list[tuple[int, tuple[float, ...]]] = []
        self.fault = ""
        self.is_ready = True
        self.raise_on_send: Exception | None = None
        self.fail_sets_fault = ""             # a failing send also makes fault_reason report this
        self.fault_after_send = ""            # a non-zero send silently fails and reports this fault
        self.raise_on_poll: Exception | None = None
        self.started = 0
        self.stopped = 0
        self.on_send: object = None           # callable(now_ns) run inside send (e.g. to burn sim time)
        self.safe_stop_raises = False

    def start(self, now_ns: int) -> None:
        self.started += 1

    @property
    def ready(self) -> bool:
        return self.is_ready

    def poll(self, now_ns: int) -> int:
        if self.raise_on_poll is not None:
            raise self.raise_on_poll
        return 0

    def send_torques(self, torques_nm: Sequence[float], now_ns: int) -> None:
        if self.fault_after_send and any(t != 0.0 for t in torques_nm):
            self.fault = self.fault_after_send     # e.g. bus-off found while sending; frame lost
            return
        if self.raise_on_send is not None:
            if self.fail_sets_fault:
                self.fault = self.fail_sets_fault
            raise self.raise_on_send
        if callable(self.on_send):
            self.on_send(now_ns)
        self.sent.append((now_ns, tuple(torques_nm)))

    def fault_reason(self, now_ns: int) -> str:
        return self.fault

    def safe_stop(self) -> None:
        self.stopped += 1
        self.sent.append((-1, (0.0,) * len(self.names)))
        if self.safe_stop_raises:
            raise OSError("bus gone")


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
    assert imu.poll(500, s) == 0 and s.attitude_age_ns(500) == 377


def test_fake_driver_records_commands() -> None:
    d = FakeDriver(["a", "b"])
    d.send_torques([1.0, -2.0], 7)
    assert d.sent == [(7, (1.0, -2.0))]
    d.safe_stop()
    assert d.stopped == 1 and d.sent[-1] == (-1, (0.0, 0.0))
