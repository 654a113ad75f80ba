"""MAVLink sensor messages → the preallocated :class:`~drivers.imu.ImuSample`, after the envelope checks.

* ATTITUDE: roll, pitch, yaw [rad] and body rates rollspeed/pitchspeed/yawspeed [rad/s];
* ATTITUDE_QUATERNION: q = (w, x, y, z), |q|² within 1 ± ``QUAT_NORM2_TOL``, normalised → ZYX Euler
  angles φ = atan2(2(wx + yz), 1 − 2(x² + y²)), θ = asin(2(wy − zx)), ψ = atan2(2(wz + xy),
  1 − 2(y² + z²)), plus the same body rates;
* HIGHRES_IMU: xacc/yacc/zacc [m/s²] (when ``fields_updated`` has bits 0–2 or is 0);
  SCALED_IMU: xacc/yacc/zacc [mG] → a = mG · 9.80665e-3 m/s² (the caller converts).

A NaN/inf field (x − x == 0 is false only for NaN/inf: arithmetic, no exception) or a value outside
the envelope (|angle| > imu.max_angle_deg, |rate| > imu.max_rate_rad_s, |a| > max_accel_m_s2) is
counted (``invalid`` / ``out_of_range``), named through ``reject`` (the fault window's
:meth:`~drivers.mavlink_faults.FaultWindow.reject`) and never touches the sample. An attitude's
sample time is its ``time_boot_ms`` through ``map_time`` (:class:`drivers.mavlink_clock.AutopilotClock`).
Each handler returns +1 accepted, −1 rejected, 0 nothing to take.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample
from drivers.mavlink_stats import MavlinkImuStats
from drivers.timebase import NEVER_NS

G0_M_S2 = 9.80665
MG_TO_M_S2 = G0_M_S2 * 1e-3
# Above any MEMS accelerometer's range (±16 g / ±24 g parts clip well below this).
DEFAULT_MAX_ACCEL_M_S2 = 30.0 * G0_M_S2
QUAT_NORM2_TOL = 0.02           # |q|² must be within 1 ± this (float32 quaternions are ≈ 1e-7 off)
HIGHRES_ACCEL_BITS = 0b111      # fields_updated bits of xacc, yacc, zacc

_ATT_FIELDS = ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
_QUAT_FIELDS = ("q1", "q2", "q3", "q4")
_ACC_FIELDS = ("xacc", "yacc", "zacc")


def _msg_name(msg: Any) -> str:
    return ("ATTITUDE" if msg._header.msgId == mavlink2.MAVLINK_MSG_ID_ATTITUDE
            else "ATTITUDE_QUATERNION")


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX (yaw-pitch-roll, aerospace) Euler angles [rad] of a unit quaternion (w, x, y, z)."""
    s = 2.0 * (w * y - z * x)
    s = 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
    return (math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
            math.asin(s),
            math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


class SampleWriter:
    """Checks and writes attitude and specific force into the sample (see the module docstring);
    also measures the attitude stream's period (:attr:`attitude_interval_ns`)."""

    def __init__(self, max_angle_rad: float, max_rate_rad_s: float, max_accel_m_s2: float,
                 stats: MavlinkImuStats, map_time: Callable[[int, int], int],
                 reject: Callable[[str, tuple[str, ...], tuple[float, ...], float], int]) -> None:
        self.max_angle_rad = max_angle_rad
        self.max_rate_rad_s = max_rate_rad_s
        self.max_accel2 = max_accel_m_s2 * max_accel_m_s2
        self.stats = stats
        self._map_time = map_time
        self._reject = reject
        self._att_rx_ns = -1                  # receive time of the previous attitude sample
        self._att_boot_ms = 0                 # and its time_boot_ms
        self.attitude_interval_ns = NEVER_NS   # between the last two attitude samples

    def on_attitude(self, now_ns: int, msg: Any, sample: ImuSample) -> int:
        """ATTITUDE → sample; +1 accepted, −1 invalid/out of range."""
        r, p, y = msg.roll, msg.pitch, msg.yaw
        wx, wy, wz = msg.rollspeed, msg.pitchspeed, msg.yawspeed
        return self.set_attitude(now_ns, msg, sample, r, p, y, wx, wy, wz)

    def on_quaternion(self, now_ns: int, msg: Any, sample: ImuSample) -> int:
        """ATTITUDE_QUATERNION → ZYX Euler angles → sample; +1 accepted, −1 invalid/out of range."""
        w, x, y, z = msg.q1, msg.q2, msg.q3, msg.q4
        n2 = w * w + x * x + y * y + z * z
        if n2 - n2 != 0.0:
            self.stats.invalid += 1
            return self._reject("ATTITUDE_QUATERNION", _QUAT_FIELDS, (w, x, y, z), math.inf)
        if abs(n2 - 1.0) > QUAT_NORM2_TOL:
            self.stats.out_of_range += 1
            self._reject("ATTITUDE_QUATERNION", ("|q|^2",), (n2,), 1.0 + QUAT_NORM2_TOL)
            return -1
        inv = 1.0 / math.sqrt(n2)
        r, p, yw = quaternion_to_euler(w * inv, x * inv, y * inv, z * inv)
        return self.set_attitude(now_ns, msg, sample, r, p, yw, msg.rollspeed, msg.pitchspeed,
                                 msg.yawspeed)

    def set_attitude(self, now_ns: int, msg: Any, sample: ImuSample, r: float, p: float, y: float,
                     wx: float, wy: float, wz: float) -> int:
        """Angles and rates into the sample if finite and within the envelope; +1, else −1."""
        s = r + p + y + wx + wy + wz
        if s - s != 0.0:                       # NaN or ±inf somewhere
            self.stats.invalid += 1
            return self._reject(_msg_name(msg), _ATT_FIELDS, (r, p, y, wx, wy, wz), math.inf)
        a = self.max_angle_rad
        w = self.max_rate_rad_s
        if abs(r) > a or abs(p) > a or abs(y) > a:
            self.stats.out_of_range += 1
            return self._reject(_msg_name(msg), _ATT_FIELDS[:3], (r, p, y), a)
        if abs(wx) > w or abs(wy) > w or abs(wz) > w:
            self.stats.out_of_range += 1
            return self._reject(_msg_name(msg), _ATT_FIELDS[3:], (wx, wy, wz), w)
        att = sample.attitude_rad
        att[0] = r
        att[1] = p
        att[2] = y
        rates = sample.rates_rad_s
        rates[0] = wx
        rates[1] = wy
        rates[2] = wz
        sample.attitude_rx_ns = now_ns
        sample.attitude_boot_ms = msg.time_boot_ms
        sample.attitude_sample_ns = self._map_time(now_ns, msg.time_boot_ms)
        # the stream's period: receive times, or the autopilot's stamps when one poll got several
        # samples (a backlog read at once is no fast stream)
        boot_dt = (msg.time_boot_ms - self._att_boot_ms) * 1_000_000
        if self._att_rx_ns >= 0 and (now_ns > self._att_rx_ns or boot_dt > 0):
            rx_dt = now_ns - self._att_rx_ns
            self.attitude_interval_ns = rx_dt if rx_dt > boot_dt else boot_dt
        self._att_rx_ns = now_ns
        self._att_boot_ms = msg.time_boot_ms
        sample.updates += 1
        return 1

    def on_accel(self, now_ns: int, ax: float, ay: float, az: float, sample: ImuSample,
                 has_accel: bool) -> int:
        """Specific force [m/s²] into the sample if finite and |a| within the limit; +1, −1, or 0
        when the message carries no acceleration (``has_accel`` False)."""
        if not has_accel:
            return 0
        n2 = ax * ax + ay * ay + az * az
        if n2 - n2 != 0.0:
            self.stats.invalid += 1
            return self._reject("accel", _ACC_FIELDS, (ax, ay, az), math.inf)
        if n2 > self.max_accel2:
            self.stats.out_of_range += 1
            self._reject("accel", ("|a|",), (math.sqrt(n2),), math.sqrt(self.max_accel2))
            return -1
        acc = sample.accel_m_s2
        acc[0] = ax
        acc[1] = ay
        acc[2] = az
        sample.accel_rx_ns = now_ns
        return 1
