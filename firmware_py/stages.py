"""The stages of one control cycle (docs/design.md §6), each small enough to test alone.

:meth:`firmware_py.firmware.Firmware._step` calls them top to bottom::

    validity: ImuValidity.check → check_drivers → (feedback freshness) → estimate: SteeringEstimate.update
      → AttitudeEstimate.update → state → law → box_body_torque → allocation → limits → send_torques

The validity stages write one :class:`Verdict` (first fault found wins; before arming an unmet input
condition is a wait reason instead). Every stage works on lists preallocated at construction and
returns a bool or nothing: a cycle allocates no container (tests/test_loop_rt.py).
"""

from __future__ import annotations

from collections.abc import Sequence

from drivers.imu import ImuSample
from drivers.motor import AxisFeedback, MotorDriver
from firmware_py.config import RobotParams
from firmware_py.estimator import AttitudeEstimator
from firmware_py.feedback import SteeringCheck
from firmware_py.limits import N_HUBS, guard_body_rates
from firmware_py.model import Allocator, AxisModel, clamp_axes
from firmware_py.state_machine import FaultCode

_INF = float("inf")
STEER_EPS_RAD = 1e-4      # re-solve model/allocator when a measured δ moved more than this (~0.006°)


class Verdict:
    """This cycle's fault (code, reason; 0 / '' clean) and, before arming, the wait reason instead.

    The validity stages write it in order and the first finding wins: :meth:`fault_if` keeps an
    earlier fault."""

    __slots__ = ("fault", "reason", "wait_code", "wait_reason")

    def __init__(self) -> None:
        self.fault = 0
        self.reason = ""
        self.wait_code = 0
        self.wait_reason = ""

    def reset(self) -> None:
        self.fault = 0
        self.reason = ""
        self.wait_code = 0
        self.wait_reason = ""

    def fault_if(self, code: int, reason: str) -> None:
        """Record ``code`` unless a fault was found earlier this cycle."""
        if not self.fault:
            self.fault = code
            self.reason = reason


class ImuValidity:
    """Validity of the IMU sample: the source's own fault, the attitude's receive age ≤
    ``imu.max_age_ms`` and sample age ≤ ``imu.max_sample_age_ms`` (once a sample arrived, or while
    armed), every value finite, the accel fresh while armed. Not armed, a finding is a wait reason
    (a slow autopilot at start-up, a stray datagram while IDLE), never a latched fault."""

    __slots__ = ("accel_fresh", "age_ns", "max_age_ns", "max_sample_age_ns", "sample_age_ns")

    def __init__(self, max_age_ns: int, max_sample_age_ns: int) -> None:
        self.max_age_ns = max_age_ns
        self.max_sample_age_ns = max_sample_age_ns
        self.age_ns = 0            # receive → step delay of the attitude
        self.sample_age_ns = 0     # age of the sample itself (autopilot time stamp)
        self.accel_fresh = False

    def check(self, v: Verdict, s: ImuSample, source_reason: str, now: int, active: bool) -> None:
        """Write ``v`` (fault, or wait reason when not ``active``) and :attr:`age_ns`,
        :attr:`sample_age_ns`, :attr:`accel_fresh`."""
        fault = 0
        reason = ""
        age = self.age_ns = s.attitude_age_ns(now)
        sample_age = self.sample_age_ns = s.sample_age_ns(now)
        if source_reason:
            fault, reason = FaultCode.IMU_INVALID, source_reason
        elif (s.updates > 0 or active) and age > self.max_age_ns:
            fault, reason = FaultCode.IMU_STALE, "imu attitude stale"
        elif (s.updates > 0 or active) and sample_age > self.max_sample_age_ns:
            fault, reason = FaultCode.IMU_STALE, "imu sample too old"
        x, xdot, acc = s.attitude_rad, s.rates_rad_s, s.accel_m_s2
        if not fault and not (-_INF < x[0] < _INF and -_INF < x[1] < _INF and -_INF < x[2] < _INF
                              and -_INF < xdot[0] < _INF and -_INF < xdot[1] < _INF
                              and -_INF < xdot[2] < _INF and -_INF < acc[0] < _INF
                              and -_INF < acc[1] < _INF and -_INF < acc[2] < _INF):
            fault, reason = FaultCode.IMU_INVALID, "imu sample not finite"
        fresh = self.accel_fresh = s.accel_age_ns(now) <= self.max_age_ns
        if not fault and active and not fresh:
            fault, reason = FaultCode.ACCEL_STALE, "imu accel stale"
        if fault and not active:
            v.wait_code, v.wait_reason = fault, reason
        elif fault:
            v.fault_if(fault, reason)


def check_drivers(v: Verdict, drivers: Sequence[MotorDriver], now: int, active: bool,
                  overrun_burst: bool, overrun_reason: str = "") -> bool:
    """Validity of the drivers (feedback from the previous cycle's poll): a driver's fault_reason is
    a DRIVER fault in any state; not ready while armed is DRIVER_NOT_READY; an overrun burst is
    OVERRUN with ``overrun_reason`` (the slowest part, Firmware.count_deadline) or "overrun burst".
    Returns whether every driver is ready (an arming condition)."""
    all_ready = True
    for d in drivers:
        r = d.fault_reason(now)
        if r:
            v.fault_if(FaultCode.DRIVER, r)
        if not d.ready:
            all_ready = False
    if active and not all_ready:
        v.fault_if(FaultCode.DRIVER_NOT_READY, "driver not ready")
    if overrun_burst:
        v.fault_if(FaultCode.OVERRUN, overrun_reason or "overrun burst")
    return all_ready


class SteeringEstimate:
    """Estimate from the motor feedback: wheel speeds ω_i = hub velocity (also into the AxisModel,
    for the law's momentum budget), steering angles
    δ1 = mean(steer1, steer3), δ2 = mean(steer2, steer4), believed only when the steering check
    passes (firmware_py/feedback.py); the AxisModel and Allocator are re-solved in place when a
    believed δ moved by more than STEER_EPS_RAD. A failing check blocks arming and is
    FEEDBACK_INVALID while armed; a non-finite wheel speed too (a wait reason before arming)."""

    __slots__ = ("allocator", "delta_rad", "fb", "model", "params", "steer_check", "steer_fb",
                 "wheel_speed_rad_s")

    def __init__(self, fb: Sequence[AxisFeedback], steer_fb: Sequence[AxisFeedback], check: SteeringCheck,
                 params: RobotParams, model: AxisModel, allocator: Allocator, delta_rad: list[float],
                 wheel_speed_rad_s: list[float]) -> None:
        self.fb = tuple(fb)
        self.steer_fb = tuple(steer_fb)
        self.steer_check = check
        self.params = params
        self.model = model
        self.allocator = allocator
        self.delta_rad = delta_rad              # [δ1, δ2] in use (written in place)
        self.wheel_speed_rad_s = wheel_speed_rad_s

    def update(self, v: Verdict, active: bool) -> int:
        """Write the wheel speeds and, when believed, δ (model, allocator); return whether the
        steering check failed this cycle (non-zero: its finding)."""
        fb = self.fb
        w = self.wheel_speed_rad_s
        mw = self.model.wheel_speed_rad_s   # the law's momentum budget reads them there
        for i in range(N_HUBS):
            w[i] = mw[i] = fb[i].vel_rad_s
        f1, f2, f3, f4 = self.steer_fb
        sc = self.steer_check
        if f1.pos_rx_ns >= 0 and f3.pos_rx_ns >= 0 and f2.pos_rx_ns >= 0 and f4.pos_rx_ns >= 0:
            d1 = 0.5 * (f1.pos_rad + f3.pos_rad)
            d2 = 0.5 * (f2.pos_rad + f4.pos_rad)
            steer_bad = sc.check(f1.pos_rad, f2.pos_rad, f3.pos_rad, f4.pos_rad, d1, d2)
        else:
            steer_bad = sc.no_feedback(0 if f1.pos_rx_ns < 0 else 1 if f2.pos_rx_ns < 0 else
                                       2 if f3.pos_rx_ns < 0 else 3)
        if steer_bad:
            d1, d2 = self.delta_rad[0], self.delta_rad[1]
            if active and not v.fault:
                v.fault, v.reason = FaultCode.FEEDBACK_INVALID, sc.message(
                    0.5 * (f1.pos_rad + f3.pos_rad), 0.5 * (f2.pos_rad + f4.pos_rad))
        if not (-_INF < w[0] < _INF and -_INF < w[1] < _INF and -_INF < w[2] < _INF and -_INF < w[3] < _INF):
            if not active:
                if not v.wait_code:
                    v.wait_code, v.wait_reason = FaultCode.FEEDBACK_INVALID, "motor feedback not finite"
            else:
                v.fault_if(FaultCode.FEEDBACK_INVALID, "motor feedback not finite")
        elif not steer_bad:
            dl = self.delta_rad
            if abs(d1 - dl[0]) > STEER_EPS_RAD or abs(d2 - dl[1]) > STEER_EPS_RAD:
                dl[0] = d1
                dl[1] = d2
                self.model.update(self.params, d1, d2)
                self.allocator.set_steering(d1, d2)
        return steer_bad


class AttitudeEstimate:
    """The state the law sees: x, ẋ of the sample, or with ``control.estimator.kind = "kalman"``
    the filter's (propagated over the measured sample age, input = last cycle's body torque τ·s,
    updated only in a clean cycle with a sample)."""

    __slots__ = ("estimator", "prev_ns", "tau_nm", "updates", "x", "xdot")

    def __init__(self, estimator: AttitudeEstimator | None, sample: ImuSample) -> None:
        self.estimator = estimator
        self.updates = -1              # the sample's update count at the last filter update
        self.prev_ns = -1              # the time of the last filter update
        self.tau_nm = [0.0, 0.0, 0.0]  # the body torque applied last cycle (the filter's input)
        self.x: list[float] = sample.attitude_rad     # what the law uses this cycle
        self.xdot: list[float] = sample.rates_rad_s

    def update(self, s: ImuSample, now: int, sample_age_ns: int, model: AxisModel, clean: bool) -> None:
        """Set :attr:`x`, :attr:`xdot` for this cycle."""
        x, xdot = s.attitude_rad, s.rates_rad_s
        est = self.estimator
        if est is not None and clean and s.updates > 0:
            t_est = self.prev_ns   # the actual interval since the last update (IMU-triggered loop)
            est.update(x, xdot, s.updates != self.updates, self.tau_nm, model.j1, model.coriolis,
                       (now - t_est) / 1e9 if t_est >= 0 else None, sample_age_ns / 1e9)
            self.prev_ns = now
            self.updates = s.updates
            x, xdot = est.x, est.xdot
        self.x = x
        self.xdot = xdot

    def applied(self, body_nm: list[float], scale: float) -> None:
        """The body torque that goes out this cycle, τ·s (the next update's input)."""
        et = self.tau_nm
        et[0] = body_nm[0] * scale
        et[1] = body_nm[1] * scale
        et[2] = body_nm[2] * scale


def box_body_torque(body_nm: list[float], body_limit_nm: float, yaw_limit_nm: float,
                    rate_guard_rad_s: float | None, xdot: Sequence[float]) -> None:
    """The body box, in place: each axis clamped to ±``body_limit_nm`` (``control.body_box``; ∞
    without), yaw to ±``yaw_limit_nm`` (4 τ_steer,max without the box; ∞ with it), then the
    optional body-rate guard (:func:`limits.guard_body_rates`)."""
    clamp_axes(body_nm, body_limit_nm)
    if body_nm[2] > yaw_limit_nm:
        body_nm[2] = yaw_limit_nm
    elif body_nm[2] < -yaw_limit_nm:
        body_nm[2] = -yaw_limit_nm
    if rate_guard_rad_s is not None:
        guard_body_rates(body_nm, xdot, rate_guard_rad_s)
