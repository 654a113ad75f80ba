"""The optional capabilities of an IMU source and a clock are declared, with defaults, and the
loop calls them directly; the "never" time stamp and the actuator layout have one name each."""

from __future__ import annotations

from drivers.arming import ArmSource
from drivers.imu import ImuSample, ImuSource
from drivers.mavlink_imu import MavlinkImu
from drivers.timebase import NEVER_NS, NEVER_THRESHOLD_NS
from firmware_py.clock import NO_EVENT, Clock, MonotonicClock, SimClock
from firmware_py.config import Config
from firmware_py.limits import HUBS, N_ACTUATORS, N_HUBS, N_STEER, STEERS, actuator_names
from firmware_py.state_machine import State
from tests.test_firmware_fakes import FakeImu, make_rig


def test_a_plain_imu_source_has_every_optional_capability_with_its_default() -> None:
    imu = FakeImu()                       # implements only open/poll/fault_reason/close
    assert isinstance(imu, ImuSource)
    assert not isinstance(imu, ArmSource)  # arm commands are not an IMU capability (drivers/arming.py)
    assert imu.ready_to_arm is True
    assert imu.arm_block_text() == "" and imu.fault_detail() == "" and imu.foreign_text() == ""
    assert imu.take_lock_note() == ""
    assert imu.latch_detail() is None
    assert imu.waits_for_input is False and imu.wait_input(1_000_000) is True
    assert MavlinkImu.waits_for_input is True


def test_clock_defaults_real_and_simulated() -> None:
    mono = MonotonicClock(0)
    sim = SimClock(5)
    assert isinstance(mono, Clock) and isinstance(sim, Clock)
    assert mono.simulated is False and sim.simulated is True
    assert mono.next_event() == NO_EVENT and sim.next_event() == NO_EVENT
    sim.next_event = lambda: 42
    assert sim.next_event() == 42
    sim.advance(10)
    assert sim.now_ns() == 15
    t0 = mono.now_ns()
    mono.advance(200_000)                 # the default: sleep_until(now + dt)
    assert mono.now_ns() - t0 >= 200_000


class _GcsImu(FakeImu):
    """Overrides two capabilities (an arming condition of its own, the fault-detail latch) and
    carries arm commands (one arm request: an :class:`ArmSource` too)."""

    def __init__(self) -> None:
        super().__init__()
        self.requests = [1]
        self.ok = False
        self.latched = 0

    def take_arm_request(self) -> int:
        return self.requests.pop(0) if self.requests else 0

    @property
    def ready_to_arm(self) -> bool:
        return self.ok

    def latch_detail(self) -> None:
        self.latched += 1


def test_firmware_calls_the_overridden_capabilities(cfg: Config) -> None:
    fw, _imu, _h, _s, clock = make_rig(cfg)
    imu = _GcsImu()
    fw.imu = imu
    fw.arm_source = imu                   # this link also carries the GCS's arm commands
    for _ in range(5):                    # an arm request from the link, refused by the source
        fw.step()
        clock.advance(fw.period_ns)
    assert fw.state is State.IDLE and fw.sm.arm_pending
    imu.ok = True
    fw.step()
    assert fw.state is State.ARMED
    imu.fault = "bad crc burst"
    fw.step()
    assert fw.state is State.FAULT and imu.latched == 1


def test_never_and_the_actuator_layout() -> None:
    s = ImuSample()
    assert s.attitude_age_ns(10**18) == NEVER_NS == s.accel_age_ns(0) == s.sample_age_ns(7)
    assert NEVER_THRESHOLD_NS < NEVER_NS and 2 * NEVER_NS - 1 < 1 << 63   # time + NEVER_NS fits int64
    assert (N_HUBS, N_STEER, N_ACTUATORS) == (4, 4, 8)
    assert list(range(N_ACTUATORS))[HUBS] == [0, 1, 2, 3]
    assert list(range(N_ACTUATORS))[STEERS] == [4, 5, 6, 7]


def test_actuator_order_matches_the_config(cfg: Config) -> None:
    names = actuator_names(cfg)
    assert names[HUBS] == tuple(m.name for m in cfg.motors_by_role("hub"))
    assert names[STEERS] == tuple(m.name for m in cfg.motors_by_role("steer"))


def test_a_transport_without_a_descriptor_never_blocks() -> None:
    from drivers.mavlink_link import MemoryLink

    end = MemoryLink().firmware_end()
    assert end.wait_readable(10**9) is True     # the declared default: nothing to block on
