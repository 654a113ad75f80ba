"""The IMU interface: one preallocated sample the firmware reads every cycle.

An :class:`ImuSource` is polled, never waited on: ``poll(now_ns, sample)`` drains what
has arrived (non-blocking), validates it, and updates ``sample`` in place with the
newest attitude/rates and acceleration. Invalid input (NaN/inf, out of range, bad CRC,
sequence gaps) is counted in :class:`ImuStats` and never reaches ``sample``; the loop
turns a stale or invalid stream into a FAULT.
"""

from __future__ import annotations

from abc import ABC, abstractmethod


class ImuSample:
    """Latest IMU state, updated in place (no allocation per cycle).

    Times are CLOCK_MONOTONIC nanoseconds on the firmware's clock when the message was
    *received* (``*_rx_ns``); ``attitude_boot_ms`` is the autopilot's own time stamp and
    ``attitude_sample_ns`` that stamp mapped onto the firmware's clock (a source without its own
    time stamps sets it to the receive time).
    """

    __slots__ = ("accel_m_s2", "accel_rx_ns", "attitude_boot_ms", "attitude_rad", "attitude_rx_ns",
                 "attitude_sample_ns", "rates_rad_s", "updates")

    def __init__(self) -> None:
        self.attitude_rad = [0.0, 0.0, 0.0]   # roll, pitch, yaw
        self.rates_rad_s = [0.0, 0.0, 0.0]    # body rates x, y, z
        self.accel_m_s2 = [0.0, 0.0, 0.0]     # specific force, body frame
        self.attitude_rx_ns = -1              # -1: never received
        self.accel_rx_ns = -1
        self.attitude_boot_ms = 0
        self.attitude_sample_ns = -1          # -1: never received
        self.updates = 0                      # attitude updates so far

    def attitude_age_ns(self, now_ns: int) -> int:
        """Age of the attitude; a very large number when none has arrived yet."""
        return now_ns - self.attitude_rx_ns if self.attitude_rx_ns >= 0 else 1 << 62

    def sample_age_ns(self, now_ns: int) -> int:
        """Age of the attitude sample itself (from its mapped time stamp), very large when none yet."""
        return now_ns - self.attitude_sample_ns if self.attitude_sample_ns >= 0 else 1 << 62

    def accel_age_ns(self, now_ns: int) -> int:
        return now_ns - self.accel_rx_ns if self.accel_rx_ns >= 0 else 1 << 62


class ImuStats:
    """Counters of what an IMU source received and rejected."""

    __slots__ = ("bad_crc", "invalid", "out_of_range", "received", "seq_lost", "signature_fail",
                 "unknown")

    def __init__(self) -> None:
        self.received = 0        # messages accepted
        self.invalid = 0         # NaN/inf
        self.out_of_range = 0    # finite but outside the configured envelope
        self.bad_crc = 0
        self.seq_lost = 0        # messages missing according to the MAVLink sequence number
        self.signature_fail = 0
        self.unknown = 0         # messages of types we do not use

    def as_dict(self) -> dict[str, int]:
        return {k: getattr(self, k) for k in self.__slots__}


class ImuSource(ABC):
    """A source of attitude, body rates and acceleration."""

    stats: ImuStats

    @abstractmethod
    def open(self) -> None:
        """Connect and request stream rates; may block (start-up only, never in the loop)."""

    @abstractmethod
    def poll(self, now_ns: int, sample: ImuSample) -> int:
        """Non-blocking: consume pending input, update ``sample``; return accepted messages."""

    @abstractmethod
    def fault_reason(self) -> str:
        """'' while healthy; otherwise a short reason (e.g. 'seq gap burst', 'bad crc burst')."""

    @abstractmethod
    def close(self) -> None:
        """Release the connection."""
