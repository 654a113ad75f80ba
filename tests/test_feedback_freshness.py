"""Every feedback value the allocation, the limits or the law use carries its receive
time; a value older than can.feedback_timeout_ms or non-finite ends torque (FAULT, zero torque on
the wire) within one control period of the deadline, on both driver kinds (ODrive CANSimple, CubeMars
MIT), and before arming it is a reason not to arm that names the motor and the age or the NaN."""

from __future__ import annotations

import itertools
import math
import os
import struct
from collections.abc import Iterator
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.mavlink_imu import MavlinkImu
from drivers.mavlink_link import MemoryLink
from drivers.mit import MitDriver
from drivers.odrive import OdriveDriver
from firmware_py.assembly import build_firmware
from firmware_py.clock import SimClock
from firmware_py.config import Config, parse_config
from firmware_py.control import make_law
from firmware_py.errors import ConfigError
from firmware_py.firmware import Firmware
from firmware_py.limits import N_ACTUATORS, N_HUBS
from firmware_py.state_machine import FaultCode, State
from hil.robot.imu_sim import ImuSimConfig, ImuSimulator
from hil.robot.mit_sim import SimMit
from hil.robot.odrive_sim import SimOdrive
from hil.robot.sim_io import SimDriver, SimImu
from tests.test_firmware_real import P_NS, Rig, _assert_zero_on_the_wire_in_the_fault_cycle
from tests.test_firmware_real import _close_rigs as _close_rigs

G = 9.80665
_IDS = itertools.count()


def _timeout_ns(cfg: Config) -> int:
    return round(cfg.can.feedback_timeout_ms * 1e6)


# ----------------------------------------------------------------------- config ---
def test_shipped_timeout_is_three_feedback_periods(cfg: Config) -> None:
    assert cfg.can.feedback_timeout_ms == pytest.approx(3 * 1e3 / cfg.can.feedback_rate_hz)
    assert cfg.can.feedback_timeout_ms < cfg.can.heartbeat_timeout_ms


def test_timeout_below_two_and_a_half_feedback_periods_is_refused(raw_cfg: dict[str, Any]) -> None:
    raw_cfg["can"]["feedback_timeout_ms"] = 24.0        # 2.5 periods at 100 Hz = 25 ms
    with pytest.raises(ConfigError) as ei:
        parse_config(raw_cfg)
    assert str(ei.value).endswith("can.feedback_timeout_ms: expected at least 2.5 feedback periods = 25 ms "
                                  "at can.feedback_rate_hz = 100, found 24.0")
    raw_cfg["can"]["feedback_timeout_ms"] = 25.0
    assert parse_config(raw_cfg).can.feedback_timeout_ms == 25.0
    raw_cfg["can"]["feedback_rate_hz"] = 10.0            # the default follows the rate: 3 periods
    del raw_cfg["can"]["feedback_timeout_ms"]
    raw_cfg["can"]["heartbeat_timeout_ms"] = 250.0
    raw_cfg["can"]["heartbeat_rate_hz"] = 10.0
    assert parse_config(raw_cfg).can.feedback_timeout_ms == pytest.approx(300.0)


# ---------------------------------------------------------------- ODrive driver ---
def _odrive_pair(cfg: Config) -> tuple[OdriveDriver, SimOdrive, list[can.BusABC]]:
    ch = f"fresh-{os.getpid()}-{next(_IDS)}"
    buses = [can.Bus(interface="virtual", channel=ch) for _ in range(3)]
    motors = [m for m in cfg.motors if m.bus == "can1"]
    drv = OdriveDriver(buses[0], motors, cfg.can)
    sim = SimOdrive(buses[1], [m.node_id for m in motors])
    return drv, sim, buses


def test_a_nan_estimate_is_a_fault_of_that_axis_not_garbage(cfg: Config) -> None:
    drv, sim, buses = _odrive_pair(cfg)
    try:
        drv.start(0)
        now = 0
        for _ in range(50):
            drv.poll(now)
            drv.send_torques([0.0] * 4, now)
            sim.process(now)
            now += P_NS
        assert drv.ready and drv.fault_reason(now) == ""
        buses[2].send(can.Message(arbitration_id=(drv.motors[1].node_id << 5) | 9, is_extended_id=False,
                                  data=struct.pack("<ff", math.nan, 0.5)))
        drv.poll(now)
        fb = drv.feedback[1]
        assert math.isnan(fb.pos_rad) and fb.pos_rx_ns == now      # stored as received, with its time
        assert fb.vel_rad_s == pytest.approx(0.5 * 2 * math.pi)
        assert drv.stats.nonfinite_frames == 1 and drv.stats.garbage_frames == 0
        reason = drv.fault_reason(now)
        assert reason == (f"steer2 (node {drv.motors[1].node_id}): Get_Encoder_Estimates not finite "
                          f"(position nan rad, velocity {0.5 * 2 * math.pi} rad/s): the drive reports an "
                          f"invalid estimate")
        # a good frame afterwards does not un-fault the axis (latched until the driver restarts)
        sim.process(now + 20 * P_NS)
        drv.poll(now + 20 * P_NS)
        assert math.isfinite(drv.feedback[1].pos_rad) and drv.fault_reason(now + 20 * P_NS) == reason
        drv.start(now + 21 * P_NS)
        assert drv.fault_reason(now + 21 * P_NS) == ""
    finally:
        for b in buses:
            b.shutdown()


# ---------------------------------------------------------- firmware, ODrive ---
@pytest.mark.parametrize(("bus", "axis", "name", "what"), [
    ("can1", 0, "steer1", "position"), ("can0", 1, "hub2", "velocity")])
def test_encoder_stop_with_heartbeats_faults_one_period_after_the_deadline(
        cfg: Config, bus: str, axis: int, name: str, what: str) -> None:
    r = Rig(cfg)
    r.airborne()
    r.cycles(20)
    r.sims[bus].stop_encoder(axis)
    r.until(State.FAULT, 200)
    _assert_zero_on_the_wire_in_the_fault_cycle(r, FaultCode.FEEDBACK_STALE)
    fw = r.fw
    drv = next(d for d in fw.drivers if name in d.names)
    rx = drv.feedback[drv.names.index(name)].pos_rx_ns
    deadline = rx + _timeout_ns(cfg)
    assert deadline < fw.sm.entered_ns <= deadline + P_NS          # simulated clock
    assert drv.fault_reason(fw.sm.entered_ns) == ""                 # heartbeats were still fresh
    age_ms = (fw.sm.entered_ns - rx) / 1e6
    assert fw.sm.fault_reason == (f"{name}: {what} feedback stale, last received {age_ms:.1f} ms ago "
                                  f"(can.feedback_timeout_ms = {cfg.can.feedback_timeout_ms:g})")


@pytest.mark.parametrize(("bus", "axis", "name", "pos", "vel"), [
    ("can1", 2, "steer3", True, False), ("can0", 3, "hub4", False, True)])
def test_nan_feedback_faults_in_the_next_cycle(cfg: Config, bus: str, axis: int, name: str, pos: bool,
                                               vel: bool) -> None:
    r = Rig(cfg)
    r.airborne()
    r.cycles(20)
    r.sims[bus].send_nan(axis, position=pos, velocity=vel)
    r.until(State.FAULT, 50)
    _assert_zero_on_the_wire_in_the_fault_cycle(r, FaultCode.DRIVER)
    fw = r.fw
    drv = next(d for d in fw.drivers if name in d.names)
    f = drv.feedback[drv.names.index(name)]
    assert math.isnan(f.pos_rad if pos else f.vel_rad_s)
    assert fw.sm.entered_ns - f.pos_rx_ns <= P_NS    # the step after the poll that received it
    assert fw.sm.fault_reason.startswith(f"{name} (node ") and "not finite" in fw.sm.fault_reason
    assert ("position nan rad" in fw.sm.fault_reason) is pos
    assert ("velocity nan rad/s" in fw.sm.fault_reason) is vel


def test_nan_steering_at_start_refuses_arming_and_says_nan(cfg: Config) -> None:
    r = Rig(cfg)
    r.sims["can1"].send_nan(0, position=True)
    r.fw.arm()
    r.cycles(300)
    assert State.ARMED not in (r.fw.state,) and r.fw.sm.armed_faults == 0
    said = r.fw.sm.fault_reason or r.fw.arm_blocker()
    assert said.startswith("steer1 (node ") and "position nan rad" in said, said
    assert "no position feedback yet" not in said


def test_stale_feedback_before_arming_is_a_reason_that_clears_by_itself(cfg: Config) -> None:
    r = Rig(cfg)
    r.cycles(100)                                     # drivers up, feedback flowing, not asked to arm
    r.sims["can0"].stop_encoder(2)
    r.cycles(50)                                      # older than the timeout now
    r.fw.arm()
    r.cycles(100)
    fw = r.fw
    assert fw.state is State.IDLE and fw.sm.arm_pending
    rx = fw.drivers[0].feedback[2].vel_rx_ns
    age_ms = (fw.clock.now_ns() - rx) / 1e6           # as of the last step (the clock stays there)
    assert fw.arm_blocker() == (f"hub3: velocity feedback stale, last received {age_ms:.1f} ms ago "
                                f"(can.feedback_timeout_ms = {cfg.can.feedback_timeout_ms:g})")
    r.sims["can0"].stop_encoder(2, stopped=False)
    r.cycles(30)
    assert fw.state is State.ARMED and fw.arm_blocker() == ""


# ------------------------------------------------------------- firmware, MIT ---
class MitRig:
    """ODrive hubs on can0, CubeMars AK steering joints (MIT) on can1, MAVLink IMU, SimClock."""

    def __init__(self, raw_cfg: dict[str, Any]) -> None:
        for m in raw_cfg["motor"]:
            if m["role"] == "steer":
                m["protocol"] = "mit"
        self.cfg = cfg = parse_config(raw_cfg)
        tag = f"fresh-mit-{os.getpid()}-{next(_IDS)}"
        self.buses = {b.name: can.Bus(interface="virtual", channel=f"{tag}-{b.name}") for b in cfg.can.buses}
        self.odrv = SimOdrive(can.Bus(interface="virtual", channel=f"{tag}-can0"),
                              [m.node_id for m in cfg.motors_by_role("hub")])
        self.steer = cfg.motors_by_role("steer")
        self.mit = SimMit(can.Bus(interface="virtual", channel=f"{tag}-can1"),
                          [m.node_id for m in self.steer])
        d = [math.radians(v) for v in cfg.robot.steer_deg]
        for i in range(4):
            self.mit.set_feedback(i, d[i % 2], 0.0)
        link = MemoryLink()
        self.imu_sim = ImuSimulator(link.sim_end(),
                                    ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0))
        self.sent: list[tuple[int, list[float]]] = []
        self.clock = SimClock(0, self.on_advance)
        self.fw = build_firmware(cfg, self.clock, buses=self.buses,
                                 imu=MavlinkImu(cfg.imu, transport=link.firmware_end()), law="pd")

    def on_advance(self, t0: int, t1: int) -> None:
        self.odrv.process(t0)
        self.mit.process(t0)
        self.sent.append((t0, list(self.mit.torque_cmd_nm) + list(self.odrv.torque_cmd_nm)))
        self.imu_sim.tick(t1, [0.02, -0.03, 0.01], [0.1, -0.2, 0.05], [0.0, 0.0, -G])

    def close(self) -> None:
        self.fw.shutdown()
        for b in (*self.buses.values(), self.odrv.bus, self.mit.bus):
            b.shutdown()


@pytest.fixture
def mit_rig(raw_cfg: dict[str, Any]) -> Iterator[MitRig]:
    r = MitRig(raw_cfg)
    yield r
    r.close()


def test_mit_replies_that_stop_fault_one_period_after_the_feedback_deadline(mit_rig: MitRig) -> None:
    r, fw = mit_rig, mit_rig.fw
    assert isinstance(fw.drivers[1], MitDriver)
    fw.arm()
    fw.run(max_cycles=300)
    assert fw.state is State.ARMED, fw.sm.fault_reason
    fw.launch()
    fw.run(max_cycles=20)
    assert fw.state is State.AIRBORNE
    r.mit.stop_replies(3)
    for _ in range(200):
        fw.run(max_cycles=1)
        if fw.state is State.FAULT:
            break
    # can.feedback_timeout_ms (30) comes before the replies' liveness timeout (heartbeat, 50 ms)
    assert fw.sm.fault_code is FaultCode.FEEDBACK_STALE, fw.sm.fault_reason
    assert fw.sm.fault_reason.startswith("steer4: position feedback stale, last received")
    rx = fw.drivers[1].feedback[3].pos_rx_ns
    deadline = rx + _timeout_ns(r.cfg)
    t_fault = fw.sm.entered_ns
    assert deadline < t_fault <= deadline + P_NS
    # what the fault cycle sent decodes to zero (MIT: the 12-bit field's −½ LSB); one cycle earlier
    # torque was still commanded
    assert fw.clock.now_ns() == t_fault
    r.mit.process(t_fault)
    r.odrv.process(t_fault)
    assert all(abs(t) < 18.0 / 4095 for t in r.mit.torque_cmd_nm) and r.odrv.torque_cmd_nm == [0.0] * 4
    before = next(v for t, v in reversed(r.sent) if t < t_fault)
    assert any(abs(v) > 0.01 for v in before)


# ------------------------------------------------------------------ property ---
_fresh = st.tuples(st.booleans(), st.sampled_from(["fresh", "edge", "stale", "never", "nan", "inf"]))


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(pattern=st.lists(st.lists(_fresh, min_size=N_ACTUATORS, max_size=N_ACTUATORS), min_size=1, max_size=6),
       spread=st.booleans())
def test_no_torque_from_a_stale_or_non_finite_value(cfg: Config, pattern: list[list[tuple[bool, str]]],
                                                    spread: bool) -> None:
    """For any timing / NaN pattern of the eight axes' feedback: whenever the step commands a non-zero
    torque, every value it could have used (hub velocities, steering positions, and with the spread
    reconfiguration the steering velocities) was received at most can.feedback_timeout_ms ago and is
    finite. The check is independent of the firmware's: ages and values are what this test wrote."""
    from dataclasses import replace

    c = replace(cfg, control=replace(cfg.control, steering=replace(cfg.control.steering,
                                                                   mode="reconfig" if spread else "fixed")))
    imu = SimImu(wobble=False, period_ns=P_NS)
    imu.accel_m_s2[:] = [0.0, 0.0, -0.5]            # falling
    names = [m.name for m in c.motors_by_role("hub")], [m.name for m in c.motors_by_role("steer")]
    d1, d2 = (math.radians(v) for v in c.robot.steer_deg)
    hubs = SimDriver(names[0])
    steer = SimDriver(names[1], [d1, d2, d1, d2])
    clock = SimClock()
    fw = Firmware(c, imu, [hubs, steer], clock, make_law("pd", c))
    fw.arm()
    for _ in range(5):
        fw.step()
        clock.advance(P_NS)
    fw.launch()
    for _ in range(3):
        fw.step()
        clock.advance(P_NS)
    assert fw.state is State.AIRBORNE
    hubs.live_feedback = steer.live_feedback = False
    fbs = (*hubs.feedback, *steer.feedback)
    t = _timeout_ns(c)
    nominal = [0.0] * N_HUBS + [d1, d2, d1, d2]
    for cycle in pattern:
        now = clock.now_ns()
        ok = True
        for k, (on_vel, kind) in enumerate(cycle):
            f = fbs[k]
            f.pos_rad, f.vel_rad_s = nominal[k], 1.0
            f.pos_rx_ns = f.vel_rx_ns = now - P_NS
            rx = {"edge": now - t, "stale": now - t - 1, "never": -1}.get(kind, now - P_NS)
            bad = {"nan": math.nan, "inf": math.inf}.get(kind)
            # hubs: the velocity is used; steering joints: the position, and the velocity with spread
            field_vel = on_vel if (k >= N_HUBS and spread) else k < N_HUBS
            if field_vel:
                f.vel_rx_ns = rx
                if bad is not None:
                    f.vel_rad_s = bad
            else:
                f.pos_rx_ns = rx
                if bad is not None:
                    f.pos_rad = bad
            if kind in ("stale", "never", "nan", "inf"):
                ok = False
        fw.step()
        clock.advance(P_NS)
        if any(a != 0.0 for a in fw.actuator_nm):
            assert ok, (cycle, fw.actuator_nm)
        if not ok:
            assert fw.state is State.FAULT and all(a == 0.0 for a in fw.actuator_nm)
