"""The motor-driver interface the firmware loop talks to.

A :class:`MotorDriver` owns a set of axes (one per configured motor) on one CAN bus
and one protocol. The loop calls, every cycle: ``poll`` (drain feedback, non-blocking),
then ``send_torques`` with the actuator torques at the *output* (N·m, after the
allocator). The driver applies sign, gear ratio and its per-motor limit, encodes and
sends. ``feedback`` exposes, per axis, measured position/velocity each with its receive
time, heartbeat age and error state so the loop can fault on heartbeat loss, a driver
error or feedback older than ``can.feedback_timeout_ms``. A drive's value is stored as
received, a non-finite one included (it is a fault, never silently replaced by the last
good value).

Start-up (clear errors, set torque mode, closed loop, verify by heartbeat) is a
non-blocking sequence driven by ``start`` then ``poll`` until ``ready``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence


class AxisFeedback:
    """Latest feedback from one axis, updated in place."""

    __slots__ = ("axis_error", "axis_state", "heartbeat_rx_ns", "pos_rad", "pos_rx_ns", "vel_rad_s",
                 "vel_rx_ns")

    def __init__(self) -> None:
        self.pos_rad = 0.0          # output-side position (steering angle for a steering joint)
        self.pos_rx_ns = -1         # when pos_rad was received (clock ns); -1: never
        self.vel_rad_s = 0.0        # output-side velocity (wheel speed for a hub motor)
        self.vel_rx_ns = -1         # when vel_rad_s was received; -1: never
        self.heartbeat_rx_ns = -1   # -1: no heartbeat yet
        self.axis_state = 0         # ODrive AxisState (1 idle, 8 closed loop); 0 without one (MIT)
        self.axis_error = 0         # protocol's error bits; 0 = healthy


class MotorDriver(ABC):
    """All axes of one protocol on one bus, in the order given at construction."""

    names: tuple[str, ...]
    feedback: tuple[AxisFeedback, ...]

    @abstractmethod
    def start(self, now_ns: int) -> None:
        """Begin the start-up sequence (non-blocking)."""

    @property
    @abstractmethod
    def ready(self) -> bool:
        """All axes confirmed in torque control / closed loop."""

    @abstractmethod
    def poll(self, now_ns: int) -> int:
        """Drain received frames without blocking; return how many were consumed."""

    @abstractmethod
    def send_torques(self, torques_nm: Sequence[float], now_ns: int) -> None:
        """Command output torques, one per axis (clamped to each motor's limit)."""

    @abstractmethod
    def fault_reason(self, now_ns: int) -> str:
        """'' while healthy; otherwise why (heartbeat lost, axis error, bus-off, send failure)."""

    @abstractmethod
    def safe_stop(self) -> None:
        """Send zero torque to every axis and put them idle. Must not raise."""

    def read_rx_dropped(self) -> int | None:
        """Frames the driver's receive socket lost (kernel count), or None where the backend
        cannot tell (the default). Off the real-time path: the status thread calls it."""
        return None
