"""Protocol knowledge asked of drivers: torque-command ids per protocol, SocketCAN error bits,
MAVLink framing constants (against linux/can/error.h, pymavlink and hand-built frames)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers import canid, mavframe, mit
from drivers import cansimple as cs
from drivers.logreader import CanFrame
from drivers.protocols import TorqueFrames, is_zero_torque, torque_command_id
from firmware_py.config import MotorConfig, load_raw, parse_config
from firmware_py.replay import FrameDecoder, error_frame_event

REPO = Path(__file__).resolve().parent.parent


def _motor(protocol: str, node: int, bus: str = "can1", sign: int = 1, gear: float = 1.0) -> MotorConfig:
    return MotorConfig(name=f"{protocol}{node}", role="steer", index=1, bus=bus, protocol=protocol,
                       node_id=node, sign=sign, gear_ratio=gear, torque_constant_nm_per_a=0.083,
                       torque_limit_nm=8.0)


@given(st.integers(0, 63))
def test_cansimple_torque_id_is_node_shifted_by_five_plus_0x0e(node: int) -> None:
    arb = cs.torque_command_id(node)
    assert arb == node * 32 + 14
    assert cs.is_torque_command(arb) and cs.node_of(arb) == node and cs.cmd_of(arb) == 14
    assert not cs.is_torque_command(node * 32 + int(cs.Cmd.HEARTBEAT))
    assert cs.message_name(arb) == "Set_Input_Torque"


def test_mit_torque_command_is_every_8_byte_frame_to_the_motor_but_the_special_ones() -> None:
    rng = mit.MitRanges()
    cmd = mit.encode_command(rng, 0.0, 0.0, 0.0, 0.0, 3.0)
    assert mit.torque_command_id(5) == 5 and mit.node_of(5) == 5
    assert mit.is_torque_command(5, cmd)
    for special in (mit.ENTER_MOTOR_MODE, mit.EXIT_MOTOR_MODE, mit.ZERO_POSITION):
        assert not mit.is_torque_command(5, special)
    assert not mit.is_torque_command(5, cmd[:6])
    assert not mit.is_torque_command(0x800, cmd)
    assert mit.decode_torque_command(5, cmd, rng) == pytest.approx(3.0, abs=rng.t_lsb_nm)
    assert mit.message_name(5, mit.EXIT_MOTOR_MODE) == "MIT exit motor mode"


def test_torque_frames_tell_the_protocols_apart_on_one_bus() -> None:
    od, ak = _motor("odrive", 1), _motor("mit", 5, sign=-1, gear=2.0)
    tf = TorqueFrames([od, ak])
    rng = mit.MitRanges()
    ak_cmd = mit.encode_command(rng, 0.0, 0.0, 0.0, 0.0, 2.5)
    assert tf.motor("can1", 0x2E, cs.encode_input_torque(1.0)) is od
    assert tf.motor("can1", 5, ak_cmd) is ak
    assert tf.motor("can1", 5, mit.ENTER_MOTOR_MODE) is None and tf.addressed("can1", 5) is ak
    assert tf.motor("can0", 5, ak_cmd) is None                      # other bus
    # the old rule (node = id >> 5, then CANSimple's Set_Input_Torque) never matched a MIT id
    assert ak.node_id != 5 >> 5 and 5 & 0x1F != 0x0E
    # output torque = sign * gear * motor torque, from each frame's own encoding
    assert tf.output_torque_nm(ak, 5, ak_cmd) == pytest.approx(-2.0 * 2.5, abs=2 * rng.t_lsb_nm)
    assert tf.output_torque_nm(od, 0x2E, cs.encode_input_torque(1.5)) == 1.5
    assert tf.output_torque_nm(od, 0x2E, b"\x01") is None
    assert torque_command_id(ak) == 5 and torque_command_id(od) == 0x2E


def test_zero_torque_in_each_protocol() -> None:
    od, ak = _motor("odrive", 1), _motor("mit", 5)
    zero = mit.encode_command(mit.MitRanges(), 0.0, 0.0, 0.0, 0.0, 0.0)
    assert is_zero_torque(ak, 5, zero)
    assert not is_zero_torque(ak, 5, mit.encode_command(mit.MitRanges(), 0.0, 0.0, 0.0, 0.0, 0.1))
    assert is_zero_torque(od, 0x2E, cs.encode_input_torque(0.0))
    assert not is_zero_torque(od, 0x2E, cs.encode_input_torque(-0.001))


def test_socketcan_error_bits_match_linux_can_error_h() -> None:
    # linux/can.h and linux/can/error.h
    assert canid.CAN_ERR_FLAG == 0x20000000 and canid.CAN_ERR_MASK == 0x1FFFFFFF
    expected = {"TX_TIMEOUT": 0x1, "LOSTARB": 0x2, "CRTL": 0x4, "PROT": 0x8, "TRX": 0x10, "ACK": 0x20,
                "BUSOFF": 0x40, "BUSERROR": 0x80, "RESTARTED": 0x100}
    assert {c.name: c.value for c in canid.ErrorClass} == expected
    assert canid.CAN_ERR_BUSOFF == 0x40 and canid.CAN_ERR_TX_TIMEOUT == 1
    assert canid.error_class_names(0x140) == "BUSOFF|RESTARTED" and canid.error_class_names(0) == "0"
    assert canid.STANDARD_ID_MAX == 0x7FF and canid.is_standard_id(0x7FF) and not canid.is_standard_id(0x800)
    name, *_ = error_frame_event(CanFrame(0, "can0", 0x40, bytes(8), True, is_error=True))
    assert name == "ERROR_FRAME"


def test_one_name_for_the_constants() -> None:
    """Re-exports are the same objects; no module keeps its own copy of 0x7FF or the error bits."""
    from drivers import can_driver, flightlog_format, logreader, tap

    assert tap.CAN_ERR_FLAG is canid.CAN_ERR_FLAG and can_driver.CAN_ERR_BUSOFF is canid.CAN_ERR_BUSOFF
    assert flightlog_format.STANDARD_ID_MAX is canid.STANDARD_ID_MAX
    assert logreader.MAVLINK2_STX is mavframe.MAVLINK2_STX
    for path in [*(REPO / "drivers").glob("*.py"), REPO / "firmware_py" / "replay.py",
                 REPO / "firmware_py" / "rerun.py", *(REPO / "hil").glob("bench_*.py"),
                 REPO / "hil" / "commands" / "bench.py"]:
        if path.name in ("canid.py", "mavframe.py"):
            continue
        text = path.read_text(encoding="utf-8")
        for literal in ("= 0x7FF", "> 0x7FF", "0x20000000  ", "= 0x1FFFFFFF", "NODE_SHIFT = 5", "= 0xFD\n"):
            assert literal not in text, f"{path.name}: {literal!r}"


def test_mavlink_framing_constants_against_a_real_frame() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = mavlink2.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
    frame = msg.pack(mav)
    assert frame[0] == mavframe.MAVLINK2_STX == 0xFD
    assert len(frame) == frame[1] + mavframe.MAVLINK2_OVERHEAD_BYTES
    assert mavframe.MAVLINK1_STX == 0xFE and mavframe.MAVLINK1_OVERHEAD_BYTES == 8
    assert mavframe.MAVLINK_MAX_FRAME_BYTES == 280 and mavframe.MAVLINK2_SIGNATURE_BYTES == 13


def test_replay_decodes_mit_frames_of_a_mit_motor_only() -> None:
    raw = load_raw(REPO / "config" / "examples" / "ak-steering.toml")
    cfg = parse_config(raw)
    dec = FrameDecoder(motors=cfg.motors)
    rng = mit.MitRanges()
    cmd = mit.encode_command(rng, 0.0, 0.0, 0.0, 0.0, -4.0)
    ids = {m.name: m.node_id for m in cfg.motors}
    assert (ids["steer1"], ids["steer2"], ids["hub2"]) == (4, 5, 1)
    name, node, motor, sig, err = dec.decode(CanFrame(0, "can1", 4, cmd, False))
    assert (name, node, motor, err) == ("MIT command", 4, "steer1", "")
    assert sig["t_nm"] == pytest.approx(-4.0, abs=rng.t_lsb_nm) and sig["kp"] == 0.0
    reply = mit.encode_reply(5, rng, 0.5, -1.0, 2.0)
    name, node, motor, sig, err = dec.decode(CanFrame(0, "can1", 0, reply, True))
    assert (name, node, motor, err) == ("MIT reply", 5, "steer2", "")
    assert math.isclose(sig["p_rad"], 0.5, abs_tol=25 / 65535)
    # an ODrive frame on the ODrive bus still decodes with the DBC
    name, node, motor, sig, err = dec.decode(CanFrame(0, "can0", 0x2E, cs.encode_input_torque(1.0), False))
    assert (name, node, motor, err) == ("Set_Input_Torque", 1, "hub2", "")
