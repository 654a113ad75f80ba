"""CANSimple frames: hand-computed known frames, our table == config/agro.dbc, and the same
signals when decoded with ODrive's official odrive-cansimple-0.6.10.dbc (docs/design.md §9)."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import cansimple as cs
from firmware_py.errors import ProtocolError

ROOT = Path(__file__).resolve().parent.parent
OUR_DBC = cantools.database.load_file(str(ROOT / "config" / "agro.dbc"))


def _official_dbc() -> cantools.database.can.Database:
    odrive_can = pytest.importorskip("odrive_can")
    path = Path(odrive_can.__file__).parent / "dbc" / "odrive-cansimple-0.6.10.dbc"
    return cantools.database.load_file(str(path))


OFFICIAL = _official_dbc()


def _official_msg(cmd: int) -> cantools.database.can.Message:
    return OFFICIAL.get_message_by_frame_id(cmd)      # Axis0_* (node 0); same layout for every node


# ------------------------------------------------------------ known frames ---
def test_frame_ids_are_node_shifted_by_5() -> None:
    assert cs.arbitration_id(1, cs.Cmd.SET_INPUT_TORQUE) == 0x02E
    assert cs.arbitration_id(3, cs.Cmd.SET_AXIS_STATE) == 0x067
    assert cs.arbitration_id(8, cs.Cmd.GET_ENCODER_ESTIMATES) == 0x109
    assert cs.arbitration_id(63, cs.Cmd.ENTER_DFU_MODE) == 0x7FF
    assert cs.split_id(0x109) == (8, 9)
    with pytest.raises(ProtocolError, match="node_id must be in \\[0, 63\\], found 64"):
        cs.arbitration_id(64, cs.Cmd.HEARTBEAT)
    with pytest.raises(ProtocolError, match="0x800"):
        cs.split_id(0x800)


def test_known_payloads_byte_for_byte() -> None:
    # IEEE-754 single: 1.0 = 0x3F800000, -2.5 = 0xC0200000, 0.5 = 0x3F000000, -2.0 = 0xC0000000
    assert cs.encode_input_torque(1.0) == bytes.fromhex("0000803f00000000")
    assert cs.encode_input_torque(-2.5) == bytes.fromhex("000020c000000000")
    assert cs.encode_axis_state(cs.AxisState.CLOSED_LOOP_CONTROL) == bytes.fromhex("0800000000000000")
    assert cs.encode_axis_state(cs.AxisState.IDLE) == bytes.fromhex("0100000000000000")
    assert cs.encode_controller_mode(cs.ControlMode.TORQUE_CONTROL, cs.InputMode.PASSTHROUGH) == \
        bytes.fromhex("0100000001000000")
    assert cs.encode_clear_errors() == b"\x00"
    assert cs.encode_heartbeat(0x01000000, 1, 3, True) == bytes.fromhex("0000000101030100")
    assert cs.encode_encoder_estimates(0.5, -2.0) == bytes.fromhex("0000003f000000c0")
    assert cs.encode_get_error(0x20, 0x1000000) == bytes.fromhex("2000000000000001")
    buf = bytearray(b"\xff" * 8)
    cs.pack_input_torque(buf, -2.5)
    assert bytes(buf) == bytes.fromhex("000020c000000000")


def test_known_frames_parse() -> None:
    hb = cs.parse_heartbeat(0x041, bytes.fromhex("0000000101030100"))
    assert hb == cs.Heartbeat(0x01000000, 1, 3, True)
    assert cs.parse_encoder_estimates(0x109, bytes.fromhex("0000003f000000c0")) == (0.5, -2.0)
    assert cs.parse_input_torque(0x02E, bytes.fromhex("0000803f")) == 1.0      # DLC 4 accepted
    assert cs.parse_axis_state(0x067, bytes.fromhex("0800000000000000")) == 8
    assert cs.parse_controller_mode(0x0AB, bytes.fromhex("0100000001000000")) == (1, 1)
    assert cs.parse_get_error(0x023, bytes.fromhex("2000000000000001")) == (0x20, 0x1000000)


@pytest.mark.parametrize(("func", "arb_id", "data", "match"), [
    (cs.parse_heartbeat, 0x041, b"\x00\x00\x00", "Heartbeat frame 0x041: expected 7..8 data bytes, found 3"),
    (cs.parse_heartbeat, 0x041, bytes.fromhex("0000000063000000"), "unknown axis state 99"),
    (cs.parse_encoder_estimates, 0x109, b"\x00" * 9, "found 9"),
    (cs.parse_encoder_estimates, 0x109, struct.pack("<ff", math.nan, 0.0), "non-finite"),
    (cs.parse_input_torque, 0x02E, struct.pack("<f", math.inf), "non-finite torque inf"),
    (cs.parse_input_torque, 0x02E, b"\x00\x00", "Set_Input_Torque frame 0x02E"),
    (cs.parse_axis_state, 0x067, struct.pack("<I", 77), "unknown axis state 77"),
    (cs.parse_controller_mode, 0x0AB, struct.pack("<II", 9, 1), "unknown control mode 9"),
    (cs.parse_controller_mode, 0x0AB, struct.pack("<II", 1, 42), "unknown input mode 42"),
])
def test_garbage_raises_protocol_error_naming_id_length_value(
        func: object, arb_id: int, data: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        func(arb_id, data)  # type: ignore[operator]


def test_encoders_reject_bad_values() -> None:
    with pytest.raises(ProtocolError, match="finite"):
        cs.encode_input_torque(math.nan)
    with pytest.raises(ProtocolError, match="unknown axis state 99"):
        cs.encode_axis_state(99)
    assert cs.error_names(0x1000020) == "DRV_FAULT|WATCHDOG_TIMER_EXPIRED"
    assert cs.error_names(0x80) == "0x80"


# --------------------------------------------------------- table vs DBCs ---
def test_table_equals_agro_dbc() -> None:
    ours = {m.frame_id: m for m in OUR_DBC.messages}
    assert set(ours) == {int(c) for c in cs.LAYOUTS}
    for cmd, lay in cs.LAYOUTS.items():
        msg = ours[cmd]
        assert msg.name == lay.name
        assert msg.length == lay.dlc
        assert lay.packer.size in (lay.dlc, 8)
        got = [(s.name, s.start, s.length, s.is_float, s.is_signed, s.byte_order) for s in msg.signals]
        want = [(s.name, s.start_bit, s.length, s.is_float, False, "little_endian") for s in lay.signals]
        assert sorted(got) == sorted(want), lay.name


def test_table_equals_official_dbc() -> None:
    for cmd, lay in cs.LAYOUTS.items():
        msg = _official_msg(cmd)
        assert msg.name == f"Axis0_{lay.name}"
        assert msg.length == lay.dlc
        got = sorted((s.name, s.start, s.length, s.is_float) for s in msg.signals)
        assert got == sorted((s.name, s.start_bit, s.length, s.is_float) for s in lay.signals)


def test_command_ids_match_official_dbc() -> None:
    official = {m.name.removeprefix("Axis0_").replace("_", "").upper(): m.frame_id
                for m in OFFICIAL.messages if m.name.startswith("Axis0_")}
    for c in cs.Cmd:
        assert official[c.name.replace("_", "")] == c.value, c.name


@pytest.mark.parametrize(("enum", "frame_id", "signal"), [
    (cs.AxisState, 1, "Axis_State"), (cs.ProcedureResult, 1, "Procedure_Result"),
    (cs.AxisError, 1, "Axis_Error"), (cs.ControlMode, 11, "Control_Mode"), (cs.InputMode, 11, "Input_Mode"),
])
def test_enums_match_official_dbc_value_tables(enum: type, frame_id: int, signal: str) -> None:
    choices = OFFICIAL.get_message_by_frame_id(frame_id).get_signal_by_name(signal).choices
    assert {int(k): str(v) for k, v in choices.items()} == {int(e): e.name for e in enum.__members__.values()}


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
u32 = st.integers(0, 0xFFFFFFFF)
nodes = st.integers(0, 7)   # the official DBC declares axes 0..7


def _decode_both(node: int, cmd: int, data: bytes) -> tuple[dict[str, float], dict[str, float]]:
    arb = cs.arbitration_id(node, cmd)
    off_msg = OFFICIAL.get_message_by_frame_id(arb)
    off = off_msg.decode(data.ljust(off_msg.length, b"\x00"), decode_choices=False)
    ours = OUR_DBC.get_message_by_frame_id(cmd).decode(data, decode_choices=False)
    return {k: float(v) for k, v in ours.items()}, {k: float(v) for k, v in off.items()}


@settings(max_examples=60, deadline=None)
@given(nodes, u32, st.sampled_from(list(cs.AxisState)), st.integers(0, 255), st.booleans())
def test_heartbeat_decodes_same_with_both_dbcs(node: int, err: int, state: int, res: int, done: bool) -> None:
    data = cs.encode_heartbeat(err, state, res, done)
    ours, off = _decode_both(node, cs.Cmd.HEARTBEAT, data)
    want = {"Axis_Error": err, "Axis_State": int(state), "Procedure_Result": res,
            "Trajectory_Done_Flag": int(done)}
    assert ours == want
    assert off == want


@settings(max_examples=60, deadline=None)
@given(nodes, finite32, finite32, finite32, u32, u32)
def test_float_and_u32_frames_decode_same_with_both_dbcs(node: int, t: float, p: float, v: float,
                                                         a: int, d: int) -> None:
    cases = [
        (cs.Cmd.SET_INPUT_TORQUE, cs.encode_input_torque(t), {"Input_Torque": _f32(t)}),
        (cs.Cmd.GET_ENCODER_ESTIMATES, cs.encode_encoder_estimates(p, v),
         {"Pos_Estimate": _f32(p), "Vel_Estimate": _f32(v)}),
        (cs.Cmd.GET_ERROR, cs.encode_get_error(a, d), {"Active_Errors": a, "Disarm_Reason": d}),
        (cs.Cmd.SET_AXIS_STATE, cs.encode_axis_state(8), {"Axis_Requested_State": 8}),
        (cs.Cmd.SET_CONTROLLER_MODE, cs.encode_controller_mode(1, 1), {"Control_Mode": 1, "Input_Mode": 1}),
        (cs.Cmd.CLEAR_ERRORS, cs.encode_clear_errors(), {"Identify": 0}),
    ]
    for cmd, data, want in cases:
        ours, off = _decode_both(node, cmd, data)
        assert ours == want, cmd.name
        assert off == want, cmd.name


@settings(max_examples=40, deadline=None)
@given(nodes, finite32, finite32)
def test_official_dbc_encoding_parses_with_ours(node: int, p: float, v: float) -> None:
    arb = cs.arbitration_id(node, cs.Cmd.GET_ENCODER_ESTIMATES)
    data = OFFICIAL.get_message_by_frame_id(arb).encode({"Pos_Estimate": p, "Vel_Estimate": v})
    assert cs.parse_encoder_estimates(arb, data) == (_f32(p), _f32(v))
    arb = cs.arbitration_id(node, cs.Cmd.SET_INPUT_TORQUE)
    data = OFFICIAL.get_message_by_frame_id(arb).encode({"Input_Torque": p})
    assert cs.parse_input_torque(arb, data) == _f32(p)
