"""The IMU interface: one preallocated sample the firmware reads every cycle.

An :class:`ImuSource` is polled, never waited on: ``poll(now_ns, sample)`` drains what
has arrived (non-blocking), validates it, and updates ``sample`` in place with the
newest attitude/rates and acceleration. Invalid input (NaN/inf, out of range, bad CRC,
sequence gaps) is counted in :class:`ImuStats` and never reaches ``sample``; the loop
turns a stale or invalid stream into a FAULT.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from drivers.timebase import NEVER_NS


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
        return now_ns - self.attitude_rx_ns if self.attitude_rx_ns >= 0 else NEVER_NS

    def sample_age_ns(self, now_ns: int) -> int:
        """Age of the attitude sample itself (from its mapped time stamp; the receive time for a
        source that has no stamps of its own), very large when none yet."""
        t = self.attitude_sample_ns if self.attitude_sample_ns >= 0 else self.attitude_rx_ns
        return now_ns - t if t >= 0 else NEVER_NS

    def accel_age_ns(self, now_ns: int) -> int:
        return now_ns - self.accel_rx_ns if self.accel_rx_ns >= 0 else NEVER_NS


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
    """A source of attitude, body rates and acceleration.

    Four calls every source implements (``open``, ``poll``, ``fault_reason``, ``close``), and the
    optional capabilities below, declared here with the defaults of a plain source (no arming
    condition of its own, nothing to block on, no detail), so the loop calls them directly. A
    source that has one overrides it. Arm / disarm commands are not the IMU's: a link that carries
    them implements :class:`drivers.arming.ArmSource` as well (MavlinkImu does).
    """

    stats: ImuStats
    #: True when :meth:`wait_input` really blocks until input may have arrived (a MAVLink link's
    #: select(2)); the IMU-triggered loop then waits on it in real time instead of sleeping.
    waits_for_input: bool = False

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

    # ---- optional capabilities (defaults: a plain source) -------------------------------------
    def wait_input(self, timeout_ns: int) -> bool:
        """Block up to ``timeout_ns`` until input may be pending; True when it may. Default: cannot
        block, returns True at once (see :attr:`waits_for_input`)."""
        return True

    @property
    def ready_to_arm(self) -> bool:
        """The source's own arming condition (besides fresh samples, which the loop checks).
        Default: True."""
        return True

    def arm_block_text(self) -> str:
        """Why :attr:`ready_to_arm` is False ('' when it is True); may allocate (status lines)."""
        return ""

    def latch_detail(self) -> None:
        """Keep the fault detail as it is now (the loop calls it when a fault latches); no
        allocation. Default: nothing to keep."""
        return

    def fault_detail(self, latched: bool = True) -> str:
        """Human-readable detail of the last fault ('' when none); may allocate."""
        return ""

    def foreign_text(self) -> str:
        """What the link ignored from other sources ('' when nothing); may allocate."""
        return ""

    def take_lock_note(self) -> str:
        """Once, when the source locked on to its sender: the line to log; else ''."""
        return ""
