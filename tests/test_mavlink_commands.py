"""The MAVLink command side as pure functions (drivers/mavlink_commands.py), checked against
pymavlink's own encode/decode."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink_commands import (
    CMD_ARM_DISARM,
    CMD_SET_MESSAGE_INTERVAL,
    arm_ack,
    arm_command,
    interval_us,
    stream_ack,
    stream_requests,
)


def _mav(sysid: int = 255, compid: int = 190) -> mavlink2.MAVLink:
    return mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def _roundtrip(mav: mavlink2.MAVLink, msg: object) -> object:
    return mavlink2.MAVLink(None).decode(bytearray(msg.pack(mav)))  # type: ignore[attr-defined]


def test_stream_requests_are_set_message_interval_to_the_autopilot() -> None:
    mav = _mav()
    streams = [(mavlink2.MAVLINK_MSG_ID_ATTITUDE, 1000.0), (mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, 250.0),
               (mavlink2.MAVLINK_MSG_ID_SCALED_IMU, 0.0)]
    got = [_roundtrip(mav, m) for m in stream_requests(mav, 1, 1, streams)]
    assert [(m.target_system, m.target_component, m.command, m.param1, m.param2)  # type: ignore[attr-defined]
            for m in got] == [(1, 1, CMD_SET_MESSAGE_INTERVAL, float(i), interval_us(r)) for i, r in streams]
    assert [interval_us(r) for _i, r in streams] == [1000.0, 4000.0, -1.0]


@given(target_sys=st.sampled_from([0, 1, 7]), target_comp=st.sampled_from([0, 1, 9]),
       p1=st.sampled_from([0.0, 1.0, 2.0, 0.5]), command=st.sampled_from([CMD_ARM_DISARM, 176]))
def test_arm_command_is_ours_and_well_formed_only(target_sys: int, target_comp: int, p1: float,
                                                  command: int) -> None:
    gcs = _mav(255, 190)
    msg = _roundtrip(gcs, gcs.command_long_encode(target_sys, target_comp, command, 0, p1,
                                                  0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    ours = command == CMD_ARM_DISARM and target_sys in (0, 1) and target_comp in (0, 1)
    expected = (1 if p1 == 1.0 else -1 if p1 == 0.0 else 0) if ours else 0
    assert arm_command(msg, 1, 1) == expected


def test_the_arm_ack_goes_back_to_the_sender() -> None:
    gcs = _mav(255, 190)
    cmd = _roundtrip(gcs, gcs.command_long_encode(1, 1, CMD_ARM_DISARM, 0, 1.0, 0, 0, 0, 0, 0, 0))
    fw = _mav(1, 191)
    ack = _roundtrip(fw, arm_ack(fw, cmd))
    assert (ack.command, ack.result, ack.target_system, ack.target_component) == (  # type: ignore[attr-defined]
        CMD_ARM_DISARM, mavlink2.MAV_RESULT_ACCEPTED, 255, 190)


@pytest.mark.parametrize(("command", "result", "expected"), [
    (CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_RESULT_ACCEPTED, 1),
    (CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_RESULT_UNSUPPORTED, -1),
    (CMD_ARM_DISARM, mavlink2.MAV_RESULT_ACCEPTED, 0),
])
def test_stream_acks(command: int, result: int, expected: int) -> None:
    ap = _mav(1, 1)
    assert stream_ack(_roundtrip(ap, ap.command_ack_encode(command, result, 0, 0, 255, 190))) == expected
