"""ODrive CANSimple frames (firmware 0.6.x) as pure functions: no I/O here.

Protocol (ODrive docs, "CAN Protocol"): 11-bit standard id ``node_id << 5 | cmd``
(node_id 0..63, cmd 0..31), payload little-endian. The layouts the firmware uses are
declared in ``config/agro.dbc``; :data:`LAYOUTS` below is the one table the code
uses, checked against that DBC and against ODrive's official
``odrive-cansimple-0.6.10.dbc`` by ``tests/test_can_cansimple.py``.

=====================  =====  ==============================================
message                cmd    payload (byte offset: type name)
=====================  =====  ==============================================
Heartbeat              0x001  0: u32 axis_error, 4: u8 axis_state,
                              5: u8 procedure_result, 6: bit0 trajectory_done
Get_Error              0x003  0: u32 active_errors, 4: u32 disarm_reason
Set_Axis_State         0x007  0: u32 requested_state
Get_Encoder_Estimates  0x009  0: f32 pos (turns), 4: f32 vel (turns/s)
Set_Controller_Mode    0x00B  0: u32 control_mode, 4: u32 input_mode
Set_Input_Torque       0x00E  0: f32 torque (N·m, motor side)
Clear_Errors           0x018  0: u8 identify
=====================  =====  ==============================================

Parse functions raise :class:`~drivers.errors.ProtocolError` naming the frame id,
the length or the offending value; they accept a payload between the bytes the
signals cover and 8 (a DLC-4 Set_Input_Torque is as valid as the DBC's DLC 8).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import NamedTuple

from drivers.canid import STANDARD_ID_MAX
from drivers.errors import ProtocolError

CMD_BITS = 5
CMD_MASK = (1 << CMD_BITS) - 1
MAX_NODE_ID = 0x3F


class Cmd(IntEnum):
    """CANSimple command ids (low 5 bits of the frame id)."""

    GET_VERSION = 0x000
    HEARTBEAT = 0x001
    ESTOP = 0x002
    GET_ERROR = 0x003
    RX_SDO = 0x004
    TX_SDO = 0x005
    ADDRESS = 0x006
    SET_AXIS_STATE = 0x007
    GET_ENCODER_ESTIMATES = 0x009
    SET_CONTROLLER_MODE = 0x00B
    SET_INPUT_POS = 0x00C
    SET_INPUT_VEL = 0x00D
    SET_INPUT_TORQUE = 0x00E
    SET_LIMITS = 0x00F
    SET_TRAJ_VEL_LIMIT = 0x011
    SET_TRAJ_ACCEL_LIMITS = 0x012
    SET_TRAJ_INERTIA = 0x013
    GET_IQ = 0x014
    GET_TEMPERATURE = 0x015
    REBOOT = 0x016
    GET_BUS_VOLTAGE_CURRENT = 0x017
    CLEAR_ERRORS = 0x018
    SET_ABSOLUTE_POSITION = 0x019
    SET_POS_GAIN = 0x01A
    SET_VEL_GAINS = 0x01B
    GET_TORQUES = 0x01C
    GET_POWERS = 0x01D
    ENTER_DFU_MODE = 0x01F


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    SENSORLESS_CONTROL = 5
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8
    LOCKIN_SPIN = 9
    ENCODER_DIR_FIND = 10
    HOMING = 11
    ENCODER_HALL_POLARITY_CALIBRATION = 12
    ENCODER_HALL_PHASE_CALIBRATION = 13
    ANTICOGGING_CALIBRATION = 14


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2
    POS_FILTER = 3
    MIX_CHANNELS = 4
    TRAP_TRAJ = 5
    TORQUE_RAMP = 6
    MIRROR = 7
    TUNING = 8


class ProcedureResult(IntEnum):
    SUCCESS = 0
    BUSY = 1
    CANCELLED = 2
    DISARMED = 3
    NO_RESPONSE = 4
    POLE_PAIR_CPR_MISMATCH = 5
    PHASE_RESISTANCE_OUT_OF_RANGE = 6
    PHASE_INDUCTANCE_OUT_OF_RANGE = 7
    UNBALANCED_PHASES = 8
    INVALID_MOTOR_TYPE = 9
    ILLEGAL_HALL_STATE = 10
    TIMEOUT = 11
    HOMING_WITHOUT_ENDSTOP = 12
    INVALID_STATE = 13
    NOT_CALIBRATED = 14
    NOT_CONVERGING = 15


class AxisError(IntFlag):
    """ODrive 0.6 ``ODriveError`` bits (Heartbeat.Axis_Error, Get_Error.Active_Errors/Disarm_Reason)."""

    NONE = 0
    INITIALIZING = 0x1
    SYSTEM_LEVEL = 0x2
    TIMING_ERROR = 0x4
    MISSING_ESTIMATE = 0x8
    BAD_CONFIG = 0x10
    DRV_FAULT = 0x20
    MISSING_INPUT = 0x40
    DC_BUS_OVER_VOLTAGE = 0x100
    DC_BUS_UNDER_VOLTAGE = 0x200
    DC_BUS_OVER_CURRENT = 0x400
    DC_BUS_OVER_REGEN_CURRENT = 0x800
    CURRENT_LIMIT_VIOLATION = 0x1000
    MOTOR_OVER_TEMP = 0x2000
    INVERTER_OVER_TEMP = 0x4000
    VELOCITY_LIMIT_VIOLATION = 0x8000
    POSITION_LIMIT_VIOLATION = 0x10000
    WATCHDOG_TIMER_EXPIRED = 0x1000000
    ESTOP_REQUESTED = 0x2000000
    SPINOUT_DETECTED = 0x4000000
    BRAKE_RESISTOR_DISARMED = 0x8000000
    THERMISTOR_DISCONNECTED = 0x10000000
    CALIBRATION_ERROR = 0x40000000


_AXIS_STATE_VALUES = frozenset(int(s) for s in AxisState)
_CONTROL_MODE_VALUES = frozenset(int(s) for s in ControlMode)
_INPUT_MODE_VALUES = frozenset(int(s) for s in InputMode)

# --------------------------------------------------------------- layouts ---
HEARTBEAT = struct.Struct("<IBBBx")     # axis_error, axis_state, procedure_result, flags (bit0 traj done)
U32_PAIR = struct.Struct("<II")         # Get_Error, Set_Controller_Mode
F32_PAIR = struct.Struct("<ff")         # Get_Encoder_Estimates
F32_PAD = struct.Struct("<f4x")         # Set_Input_Torque (DLC 8 as in the official DBC)
U32_PAD = struct.Struct("<I4x")         # Set_Axis_State
U8 = struct.Struct("<B")                # Clear_Errors


@dataclass(frozen=True)
class Signal:
    """One signal: DBC name, little-endian start bit, bit length, IEEE float or unsigned."""

    name: str
    start_bit: int
    length: int
    is_float: bool = False


@dataclass(frozen=True)
class Layout:
    """A message: DLC we send, the struct that packs it, and its signals in struct field order."""

    name: str
    cmd: Cmd
    dlc: int
    packer: struct.Struct
    signals: tuple[Signal, ...]

    @property
    def min_len(self) -> int:
        """Bytes the signals cover: the shortest payload a parser accepts."""
        return max((s.start_bit + s.length + 7) // 8 for s in self.signals)


LAYOUTS: dict[Cmd, Layout] = {
    Cmd.HEARTBEAT: Layout("Heartbeat", Cmd.HEARTBEAT, 8, HEARTBEAT, (
        Signal("Axis_Error", 0, 32), Signal("Axis_State", 32, 8), Signal("Procedure_Result", 40, 8),
        Signal("Trajectory_Done_Flag", 48, 1))),
    Cmd.GET_ERROR: Layout("Get_Error", Cmd.GET_ERROR, 8, U32_PAIR, (
        Signal("Active_Errors", 0, 32), Signal("Disarm_Reason", 32, 32))),
    Cmd.SET_AXIS_STATE: Layout("Set_Axis_State", Cmd.SET_AXIS_STATE, 8, U32_PAD, (
        Signal("Axis_Requested_State", 0, 32),)),
    Cmd.GET_ENCODER_ESTIMATES: Layout("Get_Encoder_Estimates", Cmd.GET_ENCODER_ESTIMATES, 8, F32_PAIR, (
        Signal("Pos_Estimate", 0, 32, True), Signal("Vel_Estimate", 32, 32, True))),
    Cmd.SET_CONTROLLER_MODE: Layout("Set_Controller_Mode", Cmd.SET_CONTROLLER_MODE, 8, U32_PAIR, (
        Signal("Control_Mode", 0, 32), Signal("Input_Mode", 32, 32))),
    Cmd.SET_INPUT_TORQUE: Layout("Set_Input_Torque", Cmd.SET_INPUT_TORQUE, 8, F32_PAD, (
        Signal("Input_Torque", 0, 32, True),)),
    Cmd.CLEAR_ERRORS: Layout("Clear_Errors", Cmd.CLEAR_ERRORS, 1, U8, (Signal("Identify", 0, 8),)),
}
_MIN_LEN: dict[Cmd, int] = {cmd: lay.min_len for cmd, lay in LAYOUTS.items()}   # _check_len, per frame
_F32 = struct.Struct("<f")


# ------------------------------------------------------------------- ids ---
def arbitration_id(node_id: int, cmd: int) -> int:
    """11-bit frame id = node_id << 5 | cmd."""
    if not 0 <= node_id <= MAX_NODE_ID:
        raise ProtocolError(f"CANSimple node_id must be in [0, {MAX_NODE_ID}], found {node_id}")
    if not 0 <= cmd <= CMD_MASK:
        raise ProtocolError(f"CANSimple cmd must be in [0, {CMD_MASK}], found {cmd}")
    return (node_id << CMD_BITS) | cmd


def split_id(arb_id: int) -> tuple[int, int]:
    """(node_id, cmd) of an 11-bit frame id."""
    if not 0 <= arb_id <= STANDARD_ID_MAX:
        raise ProtocolError(f"CANSimple frame id must be an 11-bit id, found 0x{arb_id:X}")
    return arb_id >> CMD_BITS, arb_id & CMD_MASK


def node_of(arb_id: int) -> int:
    """The node id an 11-bit frame id addresses (``id >> 5``), without range checks (tools)."""
    return arb_id >> CMD_BITS


def cmd_of(arb_id: int) -> int:
    """The command of an 11-bit frame id (``id & 0x1F``), without range checks (tools)."""
    return arb_id & CMD_MASK


def rx_filters(node_ids: Iterable[int]) -> list[dict[str, int | bool]]:
    """python-can filters accepting every frame id of these nodes (``node << 5 | cmd``, any cmd):
    what an ODrive driver receives on a bus it shares (drivers.bus_fanout)."""
    node_mask = STANDARD_ID_MAX & ~CMD_MASK
    return [{"can_id": n << CMD_BITS, "can_mask": node_mask, "extended": False} for n in node_ids]


def torque_command_id(node_id: int) -> int:
    """Frame id of the torque command (Set_Input_Torque) to ``node_id``."""
    return arbitration_id(node_id, Cmd.SET_INPUT_TORQUE)


def is_torque_command(arb_id: int, data: bytes | bytearray = b"") -> bool:
    """True for a Set_Input_Torque frame id (11-bit); the payload does not matter."""
    return 0 <= arb_id <= STANDARD_ID_MAX and arb_id & CMD_MASK == Cmd.SET_INPUT_TORQUE


def message_name(arb_id: int) -> str:
    """'Set_Input_Torque' for a torque command, else 'cmd 0x..' (the command of the id)."""
    return "Set_Input_Torque" if is_torque_command(arb_id) else f"cmd 0x{arb_id & CMD_MASK:02X}"


def decode_torque_command(arb_id: int, data: bytes | bytearray) -> float:
    """Motor torque (N·m) of a Set_Input_Torque frame; ProtocolError when it does not decode."""
    return parse_input_torque(arb_id, data)


def error_names(bits: int) -> str:
    """'DRV_FAULT|WATCHDOG_TIMER_EXPIRED' for an error word (unknown bits as hex)."""
    if bits == 0:
        return "NONE"
    names = [e.name for e in AxisError if e.value and bits & e.value and e.name]
    known = 0
    for e in AxisError:
        known |= e.value
    if bits & ~known:
        names.append(f"0x{bits & ~known:X}")
    return "|".join(names)


# -------------------------------------------------------------- encoders ---
def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise ProtocolError(f"{name}: expected a finite number, found {value!r}")
    return value


def pack_input_torque(buf: bytearray, torque_nm: float) -> None:
    """Hot path: write a Set_Input_Torque payload into an 8-byte buffer (caller clamps, no checks)."""
    F32_PAD.pack_into(buf, 0, torque_nm)


def encode_input_torque(torque_nm: float) -> bytes:
    """Set_Input_Torque payload: f32 motor-side torque in N·m."""
    return F32_PAD.pack(_finite("Set_Input_Torque.Input_Torque", torque_nm))


def encode_axis_state(state: int) -> bytes:
    """Set_Axis_State payload: u32 requested AxisState."""
    if state not in _AXIS_STATE_VALUES:
        raise ProtocolError(f"Set_Axis_State: unknown axis state {state}")
    return U32_PAD.pack(state)


def encode_controller_mode(control_mode: int, input_mode: int) -> bytes:
    """Set_Controller_Mode payload: u32 ControlMode, u32 InputMode."""
    if control_mode not in _CONTROL_MODE_VALUES:
        raise ProtocolError(f"Set_Controller_Mode: unknown control mode {control_mode}")
    if input_mode not in _INPUT_MODE_VALUES:
        raise ProtocolError(f"Set_Controller_Mode: unknown input mode {input_mode}")
    return U32_PAIR.pack(control_mode, input_mode)


def encode_clear_errors(identify: bool = False) -> bytes:
    """Clear_Errors payload: u8 identify (1 = blink the LED)."""
    return U8.pack(1 if identify else 0)


def encode_heartbeat(axis_error: int, axis_state: int, procedure_result: int = 0,
                     trajectory_done: bool = False) -> bytes:
    """Heartbeat payload (sent by the ODrive; used by the simulator)."""
    if axis_state not in _AXIS_STATE_VALUES:
        raise ProtocolError(f"Heartbeat: unknown axis state {axis_state}")
    if not 0 <= axis_error <= 0xFFFFFFFF:
        raise ProtocolError(f"Heartbeat: axis_error must fit in 32 bits, found {axis_error}")
    if not 0 <= procedure_result <= 0xFF:
        raise ProtocolError(f"Heartbeat: procedure_result must fit in 8 bits, found {procedure_result}")
    return HEARTBEAT.pack(axis_error, axis_state, procedure_result, 1 if trajectory_done else 0)


def encode_encoder_estimates(pos_turns: float, vel_turns_s: float) -> bytes:
    """Get_Encoder_Estimates payload: f32 position (turns), f32 velocity (turns/s), motor side."""
    return F32_PAIR.pack(_finite("Get_Encoder_Estimates.Pos_Estimate", pos_turns),
                         _finite("Get_Encoder_Estimates.Vel_Estimate", vel_turns_s))


def encode_get_error(active_errors: int, disarm_reason: int) -> bytes:
    """Get_Error reply payload: u32 active_errors, u32 disarm_reason."""
    for name, v in (("Active_Errors", active_errors), ("Disarm_Reason", disarm_reason)):
        if not 0 <= v <= 0xFFFFFFFF:
            raise ProtocolError(f"Get_Error.{name} must fit in 32 bits, found {v}")
    return U32_PAIR.pack(active_errors, disarm_reason)


# --------------------------------------------------------------- parsers ---
class Heartbeat(NamedTuple):
    axis_error: int
    axis_state: int
    procedure_result: int
    trajectory_done: bool


def _check_len(arb_id: int, data: bytes | bytearray | memoryview, cmd: Cmd) -> None:
    n = len(data)
    if not _MIN_LEN[cmd] <= n <= 8:
        layout = LAYOUTS[cmd]
        raise ProtocolError(f"{layout.name} frame 0x{arb_id:03X}: expected {layout.min_len}..8 data bytes, "
                            f"found {n}")


def _padded(data: bytes | bytearray | memoryview) -> bytes | bytearray | memoryview:
    return data if len(data) == 8 else bytes(data) + bytes(8 - len(data))


def parse_heartbeat(arb_id: int, data: bytes | bytearray | memoryview) -> Heartbeat:
    _check_len(arb_id, data, Cmd.HEARTBEAT)
    err, state, result, flags = HEARTBEAT.unpack_from(_padded(data))
    if state not in _AXIS_STATE_VALUES:
        raise ProtocolError(f"Heartbeat frame 0x{arb_id:03X}: unknown axis state {state}")
    return Heartbeat(err, state, result, bool(flags & 1))


def unpack_encoder_estimates(arb_id: int, data: bytes | bytearray | memoryview) -> tuple[float, float]:
    """(pos_turns, vel_turns_s), motor side, as the drive sent them — NaN/inf included; only a wrong
    length is a ProtocolError. The motor driver's decode: a well-formed frame with a non-finite
    estimate is the drive telling that its estimate is invalid (a fault of that axis), not garbage."""
    _check_len(arb_id, data, Cmd.GET_ENCODER_ESTIMATES)
    pos, vel = F32_PAIR.unpack_from(data)
    return pos, vel


def encode_encoder_estimates_raw(pos_turns: float, vel_turns_s: float) -> bytes:
    """Get_Encoder_Estimates payload without the finiteness check (a simulated drive reporting NaN)."""
    return F32_PAIR.pack(pos_turns, vel_turns_s)


def parse_encoder_estimates(arb_id: int, data: bytes | bytearray | memoryview) -> tuple[float, float]:
    """(pos_turns, vel_turns_s), motor side; NaN/inf is a ProtocolError."""
    pos, vel = unpack_encoder_estimates(arb_id, data)
    if not (math.isfinite(pos) and math.isfinite(vel)):
        raise ProtocolError(f"Get_Encoder_Estimates frame 0x{arb_id:03X}: non-finite estimate "
                            f"pos={pos!r} vel={vel!r}")
    return pos, vel


def parse_get_error(arb_id: int, data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """(active_errors, disarm_reason)."""
    _check_len(arb_id, data, Cmd.GET_ERROR)
    a, d = U32_PAIR.unpack_from(data)
    return int(a), int(d)


def parse_input_torque(arb_id: int, data: bytes | bytearray) -> float:
    _check_len(arb_id, data, Cmd.SET_INPUT_TORQUE)
    (t,) = _F32.unpack_from(data)
    if not math.isfinite(t):
        raise ProtocolError(f"Set_Input_Torque frame 0x{arb_id:03X}: non-finite torque {t!r}")
    return float(t)


def parse_axis_state(arb_id: int, data: bytes | bytearray) -> int:
    _check_len(arb_id, data, Cmd.SET_AXIS_STATE)
    (s,) = struct.unpack_from("<I", data)
    if s not in _AXIS_STATE_VALUES:
        raise ProtocolError(f"Set_Axis_State frame 0x{arb_id:03X}: unknown axis state {s}")
    return int(s)


def parse_controller_mode(arb_id: int, data: bytes | bytearray) -> tuple[int, int]:
    _check_len(arb_id, data, Cmd.SET_CONTROLLER_MODE)
    c, i = U32_PAIR.unpack_from(data)
    if c not in _CONTROL_MODE_VALUES:
        raise ProtocolError(f"Set_Controller_Mode frame 0x{arb_id:03X}: unknown control mode {c}")
    if i not in _INPUT_MODE_VALUES:
        raise ProtocolError(f"Set_Controller_Mode frame 0x{arb_id:03X}: unknown input mode {i}")
    return int(c), int(i)
