"""The MAVLink command side of the IMU link, as pure functions: stream-rate requests the firmware
sends, the arm / disarm command (MAV_CMD_COMPONENT_ARM_DISARM) it takes and acknowledges, the
acknowledgements of its requests. :class:`drivers.mavlink_imu.MavlinkImu` does the I/O around them
and is the firmware's :class:`drivers.arming.ArmSource`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from drivers.arming import ARM, DISARM

CMD_SET_MESSAGE_INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
CMD_ARM_DISARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM


def interval_us(rate_hz: float) -> float:
    """SET_MESSAGE_INTERVAL's param2: 1e6 / rate µs, or −1 (stop the stream) for a rate ≤ 0."""
    return -1.0 if rate_hz <= 0.0 else 1e6 / rate_hz


def stream_requests(mav: Any, target_system: int, target_component: int,
                    streams: Sequence[tuple[int, float]]) -> list[Any]:
    """One COMMAND_LONG SET_MESSAGE_INTERVAL per (message id, rate Hz), addressed to the autopilot."""
    return [mav.command_long_encode(target_system, target_component, CMD_SET_MESSAGE_INTERVAL, 0,
                                    float(msg_id), interval_us(rate_hz), 0.0, 0.0, 0.0, 0.0, 0.0)
            for msg_id, rate_hz in streams]


def arm_command(msg: Any, system_id: int, component_id: int) -> int:
    """A COMMAND_LONG as an arm request: +1 (ARM_DISARM, param1 = 1), −1 (param1 = 0), or 0 — not
    ARM_DISARM, addressed to another system or component (0 = broadcast is ours), or a param1
    that is neither (a GCS's mistake, no IMU fault)."""
    if msg.command != CMD_ARM_DISARM:
        return 0
    if msg.target_system not in (0, system_id) or msg.target_component not in (0, component_id):
        return 0
    p1 = msg.param1
    if p1 == 1.0:
        return ARM
    if p1 == 0.0:
        return DISARM
    return 0


def arm_ack(mav: Any, msg: Any) -> Any:
    """COMMAND_ACK (accepted) of an ARM_DISARM ``msg``, addressed back to its sender."""
    h = msg._header
    return mav.command_ack_encode(CMD_ARM_DISARM, mavlink2.MAV_RESULT_ACCEPTED, 0, 0,
                                  h.srcSystem, h.srcComponent)


def stream_ack(msg: Any) -> int:
    """A COMMAND_ACK as an answer to a stream request: +1 accepted, −1 refused, 0 not one."""
    if msg.command != CMD_SET_MESSAGE_INTERVAL:
        return 0
    return 1 if msg.result == mavlink2.MAV_RESULT_ACCEPTED else -1
