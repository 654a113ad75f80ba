"""Each stage of the cycle alone (firmware_py/stages.py), arm commands apart from the IMU
(drivers/arming.py), and the composed step against flights of the cycle before the split."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.arming import NO_ARM_COMMANDS, ArmRequests, ArmSource
from drivers.imu import ImuSample
from drivers.mavlink_imu import MavlinkImu
from drivers.motor import AxisFeedback
from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.estimator import AttitudeEstimator
from firmware_py.feedback import SteeringCheck
from firmware_py.firmware import Firmware
from firmware_py.limits import STEERS, actuator_names
from firmware_py.model import Allocator, AxisModel
from firmware_py.stages import (
    STEER_EPS_RAD,
    AttitudeEstimate,
    ImuValidity,
    SteeringEstimate,
    Verdict,
    box_body_torque,
    check_drivers,
)
from firmware_py.state_machine import FaultCode, State
from tests import stage_reference
from tests.test_firmware_fakes import make_rig

MS = 1_000_000
NOW = 10_000 * MS


# ------------------------------------------------------------------ verdict ---
def test_the_first_fault_found_wins_and_reset_clears() -> None:
    v = Verdict()
    v.fault_if(FaultCode.DRIVER, "a")
    v.fault_if(FaultCode.OVERRUN, "b")
    assert (v.fault, v.reason) == (FaultCode.DRIVER, "a")
    v.wait_code, v.wait_reason = 3, "w"
    v.reset()
    assert (v.fault, v.reason, v.wait_code, v.wait_reason) == (0, "", 0, "")


# ------------------------------------------------------------- IMU validity ---
def _sample(age_ms: float, sample_age_ms: float, accel_age_ms: float, updates: int = 5) -> ImuSample:
    s = ImuSample()
    s.attitude_rx_ns = NOW - round(age_ms * MS)
    s.attitude_sample_ns = NOW - round(sample_age_ms * MS)
    s.accel_rx_ns = NOW - round(accel_age_ms * MS)
    s.accel_m_s2[:] = [0.0, 0.0, 9.81]
    s.updates = updates
    return s


def _expected_imu(reason: str, age: float, sage: float, aage: float, finite: bool, active: bool
                  ) -> tuple[int, str]:
    """The rule, written out independently: first finding in this order."""
    if reason:
        return FaultCode.IMU_INVALID, reason
    if age > 5.0:
        return FaultCode.IMU_STALE, "imu attitude stale"
    if sage > 40.0:
        return FaultCode.IMU_STALE, "imu sample too old"
    if not finite:
        return FaultCode.IMU_INVALID, "imu sample not finite"
    if active and aage > 5.0:
        return FaultCode.ACCEL_STALE, "imu accel stale"
    return 0, ""


@settings(max_examples=300, deadline=None)
@given(reason=st.sampled_from(["", "bad crc burst"]), age=st.floats(0, 20), sage=st.floats(0, 80),
       aage=st.floats(0, 20), bad=st.sampled_from([None, 0, 4, 8]), active=st.booleans())
def test_imu_validity_is_the_rule_and_a_wait_reason_before_arming(
        reason: str, age: float, sage: float, aage: float, bad: int | None, active: bool) -> None:
    s = _sample(age, sage, aage)
    if bad is not None:
        # one of the nine values the check covers
        [s.attitude_rad, s.rates_rad_s, s.accel_m_s2][bad // 3][bad % 3] = math.nan
    iv = ImuValidity(5 * MS, 40 * MS)
    v = Verdict()
    iv.check(v, s, reason, NOW, active)
    code, text = _expected_imu(reason, round(age * MS) / MS, round(sage * MS) / MS, round(aage * MS) / MS,
                               bad is None, active)
    got = (v.fault, v.reason) if active else (v.wait_code, v.wait_reason)
    assert got == (code, text)
    assert (v.wait_code if active else v.fault) == 0       # never both: armed faults, idle waits
    assert iv.age_ns == round(age * MS) and iv.sample_age_ns == round(sage * MS)
    assert iv.accel_fresh == (round(aage * MS) <= 5 * MS)


def test_an_imu_that_never_sent_is_no_finding_until_armed() -> None:
    s = ImuSample()                     # nothing received: ages are NEVER
    iv = ImuValidity(5 * MS, 40 * MS)
    v = Verdict()
    iv.check(v, s, "", NOW, active=False)
    assert (v.fault, v.wait_code) == (0, 0) and not iv.accel_fresh
    iv.check(v, s, "", NOW, active=True)
    assert (v.fault, v.reason) == (FaultCode.IMU_STALE, "imu attitude stale")


# ------------------------------------------------------------ driver health ---
class _Drv:
    def __init__(self, fault: str = "", ready: bool = True) -> None:
        self.fault, self.ready = fault, ready

    def fault_reason(self, now_ns: int) -> str:
        return self.fault


@pytest.mark.parametrize(("drivers", "active", "burst", "expected", "ready"), [
    ([_Drv(), _Drv()], True, False, (0, ""), True),
    ([_Drv(ready=False), _Drv()], False, False, (0, ""), False),
    ([_Drv(ready=False), _Drv()], True, False, (FaultCode.DRIVER_NOT_READY, "driver not ready"), False),
    ([_Drv("hb lost"), _Drv("bus off")], False, True, (FaultCode.DRIVER, "hb lost"), True),
    ([_Drv(), _Drv()], False, True, (FaultCode.OVERRUN, "overrun burst"), True),
])
def test_driver_validity(drivers: list[_Drv], active: bool, burst: bool, expected: tuple[int, str],
                         ready: bool) -> None:
    v = Verdict()
    assert check_drivers(v, drivers, NOW, active, burst) is ready  # type: ignore[arg-type]
    assert (v.fault, v.reason) == expected


def test_the_overrun_fault_names_the_slowest_part() -> None:
    v = Verdict()
    check_drivers(v, [_Drv()], NOW, True, True, "overrun burst: ... slowest part send: 900 us")  # type: ignore[list-item]
    assert (v.fault, v.reason) == (FaultCode.OVERRUN, "overrun burst: ... slowest part send: 900 us")


def test_an_earlier_fault_is_kept_by_the_driver_stage() -> None:
    v = Verdict()
    v.fault_if(FaultCode.IMU_STALE, "imu attitude stale")
    check_drivers(v, [_Drv("hb lost")], NOW, True, True)  # type: ignore[list-item]
    assert (v.fault, v.reason) == (FaultCode.IMU_STALE, "imu attitude stale")


# ---------------------------------------------------------- steering estimate ---
def _steering(cfg: Config) -> tuple[SteeringEstimate, list[AxisFeedback]]:
    p = cfg.robot
    fb = [AxisFeedback() for _ in range(8)]
    check = SteeringCheck(actuator_names(cfg)[STEERS], p.steer_min_deg, p.steer_max_deg,
                          p.min_allocation_conditioning)
    delta = [math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])]
    est = SteeringEstimate(fb, fb[STEERS], check, p, AxisModel.nominal(p), Allocator.from_params(p),
                           delta, [0.0] * 4)
    return est, fb


def _feed(fb: list[AxisFeedback], steer_rad: list[float], wheel_rad_s: list[float]) -> None:
    for i, f in enumerate(fb):
        f.pos_rad = steer_rad[i - 4] if i >= 4 else 0.0
        f.vel_rad_s = wheel_rad_s[i] if i < 4 else 0.0
        f.pos_rx_ns = f.vel_rx_ns = NOW


@settings(max_examples=60, deadline=None)
@given(d1=st.floats(20, 70), d2=st.floats(-70, -20), off=st.floats(-2, 2),
       w=st.lists(st.floats(-100, 100), min_size=4, max_size=4))
def test_steering_estimate_means_the_joints_and_resolves_the_allocator(
        cfg: Config, d1: float, d2: float, off: float, w: list[float]) -> None:
    est, fb = _steering(cfg)
    r1, r2, o = math.radians(d1), math.radians(d2), math.radians(off)
    _feed(fb, [r1 + o, r2 - o, r1 - o, r2 + o], w)
    v = Verdict()
    assert est.update(v, active=True) == 0 and v.fault == 0
    assert est.wheel_speed_rad_s == w and est.model.wheel_speed_rad_s == w
    m1, m2 = 0.5 * ((r1 + o) + (r1 - o)), 0.5 * ((r2 - o) + (r2 + o))
    nominal = [math.radians(a) for a in cfg.robot.steer_deg]
    moved = abs(m1 - nominal[0]) > STEER_EPS_RAD or abs(m2 - nominal[1]) > STEER_EPS_RAD
    assert est.delta_rad == ([m1, m2] if moved else nominal)
    ref = Allocator.from_params(cfg.robot)   # independently: the allocator set to the same δ
    ref.set_steering(*est.delta_rad)
    out_a, out_b = [0.0] * 8, [0.0] * 8
    assert est.allocator.allocate([3.0, -2.0, 1.0], out_a) == ref.allocate([3.0, -2.0, 1.0], out_b)
    assert out_a == out_b


def test_steering_outside_its_range_is_not_believed(cfg: Config) -> None:
    est, fb = _steering(cfg)
    before = list(est.delta_rad)
    bad = est.steer_check.max_rad + 0.05     # beyond the check's own bound
    _feed(fb, [bad, -0.7, bad, -0.7], [0.0] * 4)
    v = Verdict()
    assert est.update(v, active=False) != 0 and v.fault == 0     # idle: refuses arming only
    assert est.delta_rad == before
    assert est.update(v, active=True) != 0
    assert v.fault == FaultCode.FEEDBACK_INVALID and "steer" in v.reason


def test_a_missing_steering_joint_and_a_nan_wheel(cfg: Config) -> None:
    est, fb = _steering(cfg)
    _feed(fb, [0.78, -0.78, 0.78, -0.78], [0.0, math.nan, 0.0, 0.0])
    fb[6].pos_rx_ns = -1                                      # steer3 never received
    v = Verdict()
    assert est.update(v, active=False) != 0
    assert (v.fault, v.wait_code) == (0, FaultCode.FEEDBACK_INVALID)
    assert v.wait_reason == "motor feedback not finite"
    fb[6].pos_rx_ns = NOW
    v.reset()
    assert est.update(v, active=True) == 0
    assert (v.fault, v.reason) == (FaultCode.FEEDBACK_INVALID, "motor feedback not finite")


# ---------------------------------------------------------- attitude estimate ---
def test_without_a_filter_the_law_sees_the_sample(cfg: Config) -> None:
    s = _sample(1, 1, 1)
    est = AttitudeEstimate(None, s)
    est.update(s, NOW, MS, AxisModel.nominal(cfg.robot), True)
    assert est.x is s.attitude_rad and est.xdot is s.rates_rad_s


def test_the_filter_sees_last_cycles_applied_torque_and_the_real_interval(cfg: Config) -> None:
    e = cfg.control.estimator
    model = AxisModel.nominal(cfg.robot)
    stage = AttitudeEstimate(AttitudeEstimator(e, cfg.control.period_s, 0.04), ImuSample())
    ref = AttitudeEstimator(e, cfg.control.period_s, 0.04)
    s = _sample(1, 2, 1, updates=0)
    tau = [0.0, 0.0, 0.0]
    t_prev, last_updates = -1, -1
    for k in range(1, 30):
        now = NOW + k * 1_100_000          # 1.1 ms steps: the filter must use them, not 1 ms
        s.updates = k // 2                 # a new sample every other step
        s.attitude_rad[:] = [0.01 * k, -0.005 * k, 0.0]
        stage.update(s, now, 2 * MS, model, clean=k != 7)   # one unclean cycle: no update
        if k == 7:                         # not clean: the law sees the sample, the filter waits
            assert stage.x is s.attitude_rad and stage.xdot is s.rates_rad_s
        elif s.updates > 0:
            ref.update(s.attitude_rad, s.rates_rad_s, s.updates != last_updates, tau, model.j1,
                       model.coriolis, (now - t_prev) / 1e9 if t_prev >= 0 else None, 2 * MS / 1e9)
            last_updates, t_prev = s.updates, now
            assert stage.x == ref.x and stage.xdot == ref.xdot
        stage.applied([1.0 * k, 2.0, -3.0], 0.5)
        tau[:] = [0.5 * k, 1.0, -1.5]
    assert stage.tau_nm == tau


# ------------------------------------------------------------------- box ---
@settings(max_examples=300, deadline=None)
@given(body=st.lists(st.floats(-200, 200), min_size=3, max_size=3), boxed=st.booleans())
def test_the_box_clamps_each_axis_and_yaw(body: list[float], boxed: bool) -> None:
    limit, yaw = (32.15, math.inf) if boxed else (math.inf, 32.15)
    out = list(body)
    box_body_torque(out, limit, yaw, None, [0.0, 0.0, 0.0])
    expected = [max(-limit, min(limit, body[0])), max(-limit, min(limit, body[1])),
                max(-min(limit, yaw), min(min(limit, yaw), body[2]))]
    assert out == expected


def test_the_rate_guard_runs_after_the_box() -> None:
    out = [100.0, 0.0, 0.0]
    box_body_torque(out, 30.0, math.inf, 1.0, [5.0, 0.0, 0.0])   # rolling too fast: no more roll torque
    assert out[0] <= 0.0


# ------------------------------------------------------------------ arming ---
def test_arm_commands_have_their_own_interface(cfg: Config) -> None:
    assert isinstance(ArmRequests(), ArmSource) and isinstance(NO_ARM_COMMANDS, ArmSource)
    assert hasattr(MavlinkImu, "take_arm_request")      # the MAVLink link still carries them
    r = ArmRequests()
    r.request_arm()
    r.request_disarm()
    assert r.take_arm_request() == -1 and r.take_arm_request() == 0
    fw, imu, _h, _s, clock = make_rig(cfg)
    assert fw.arm_source is NO_ARM_COMMANDS                 # a plain IMU source commands nothing
    arm = ArmRequests()
    fw = Firmware(cfg, imu, fw.drivers, clock, make_law("bs", cfg), arm_source=arm)
    states = []
    for k in range(6):
        if k == 2:
            arm.request_arm()
        if k == 4:
            arm.request_disarm()
        states.append(fw.step())
        clock.advance(fw.period_ns)
    assert states == [State.IDLE, State.IDLE, State.ARMED, State.ARMED, State.IDLE, State.IDLE]


# -------------------------------------------------------- the composed step ---
@pytest.mark.parametrize("case", stage_reference.CASES, ids=stage_reference.key)
def test_the_staged_cycle_flies_as_the_cycle_before_the_split(case: tuple[str, str, int, str]) -> None:
    """Frames on the wire (torque commands bit for bit) and telemetry of each lockstep flight equal
    those recorded from the unsplit cycle (tests/data/stage_reference.json)."""
    ref = json.loads(stage_reference.REFERENCE.read_text())
    assert stage_reference.digest(*case) == ref[stage_reference.key(case)]


def test_the_reference_digest_sees_a_one_ulp_torque_change(monkeypatch: pytest.MonkeyPatch) -> None:
    """The comparison above could fail: nudging the body box by one ulp changes the digest."""
    case = ("paper", "sbs", 0, "shipped")
    import firmware_py.firmware as fwmod
    real = fwmod.box_body_torque

    def nudged(body, limit, yaw, guard, xdot):  # type: ignore[no-untyped-def]
        real(body, limit, yaw, guard, xdot)
        body[0] = math.nextafter(body[0], math.inf)

    monkeypatch.setattr(fwmod, "box_body_torque", nudged)
    ref = json.loads(stage_reference.REFERENCE.read_text())
    assert stage_reference.digest(*case) != ref[stage_reference.key(case)]
