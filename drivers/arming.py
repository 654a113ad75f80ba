"""Arming commands: where an arm / disarm request comes from, apart from the attitude source.

The cycle asks its :class:`ArmSource` once per step (firmware_py/firmware.py, the state stage).
Implemented by the MAVLink link (:class:`drivers.mavlink_imu.MavlinkImu`: COMPONENT_ARM_DISARM from
the autopilot or a ground station in ``imu.command_systems``), by :class:`ArmRequests` (a signal
handler, a test, a bench) and by :data:`NO_ARM_COMMANDS` (a source that never commands).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

ARM = 1
DISARM = -1


@runtime_checkable
class ArmSource(Protocol):
    """A source of arm (+1) / disarm (−1) commands."""

    def take_arm_request(self) -> int:
        """The pending request (+1 arm, −1 disarm, 0 none), cleared by the call. Called every
        cycle: no allocation, no blocking."""
        ...


class ArmRequests:
    """Arm / disarm requests set from anywhere (a signal handler, another thread, a test); the last
    one set before the cycle takes it wins."""

    __slots__ = ("pending",)

    def __init__(self) -> None:
        self.pending = 0

    def request_arm(self) -> None:
        self.pending = ARM

    def request_disarm(self) -> None:
        self.pending = DISARM

    def take_arm_request(self) -> int:
        r = self.pending
        self.pending = 0
        return r


class _NoArmCommands:
    """Never commands (an IMU source without a command link)."""

    __slots__ = ()

    def take_arm_request(self) -> int:
        return 0


NO_ARM_COMMANDS: ArmSource = _NoArmCommands()
