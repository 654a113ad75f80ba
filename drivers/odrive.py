"""ODrive CANSimple motor driver: all ODrive axes of one CAN bus behind :class:`MotorDriver`.

Conventions (per motor, from ``[[motor]]`` in config):

- output torque τ_out = sign · gear_ratio · τ_motor, so the frame carries
  τ_motor = clamp(sign · τ_out / gear_ratio, ±torque_limit_nm / gear_ratio)
  (``torque_limit_nm`` is the output-side limit; the motor-side bound is rounded *down*
  to a float32 so the value on the wire never exceeds it). NaN → 0.
- output angle θ_out = sign · 2π · turns_motor / gear_ratio (and the same for velocity):
  ODrive reports motor-side turns and turns/s.

Start-up (non-blocking, driven by :meth:`start` then :meth:`poll`): per axis Clear_Errors,
Set_Controller_Mode(TORQUE_CONTROL, PASSTHROUGH), Set_Input_Torque(0), Set_Axis_State
(CLOSED_LOOP_CONTROL); resent every ``startup_retry_ms`` until a heartbeat reports
axis_state 8 with no error, fault after ``startup_timeout_ms``.

Hot path (:meth:`send_torques`, shared with MIT mode in :mod:`drivers.can_driver`): one
preallocated ``can.Message`` per axis whose data bytearray is packed in place with a
precompiled ``struct.Struct``; no other allocation.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence

import can

from drivers import cansimple as cs
from drivers.can_driver import CAN_ERR_BUSOFF, MAX_FRAMES_PER_POLL, CanAxesDriver, DriverStats, check_motors
from drivers.can_wire import RxFrame
from drivers.canid import STANDARD_ID_MAX
from drivers.errors import ProtocolError
from drivers.motor_protocol import MotorProtocol
from drivers.specs import CanConfig, MotorConfig

__all__ = ["CANSIMPLE", "CAN_ERR_BUSOFF", "MAX_FRAMES_PER_POLL", "CanSimpleProtocol", "DriverStats",
           "OdriveDriver", "float32_floor"]

TWO_PI = 2.0 * math.pi
_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")
_CLOSED_LOOP = int(cs.AxisState.CLOSED_LOOP_CONTROL)
_HOST_CMDS = frozenset(int(c) for c in (
    cs.Cmd.ESTOP, cs.Cmd.SET_AXIS_STATE, cs.Cmd.SET_CONTROLLER_MODE, cs.Cmd.SET_INPUT_POS,
    cs.Cmd.SET_INPUT_VEL, cs.Cmd.SET_INPUT_TORQUE, cs.Cmd.SET_LIMITS, cs.Cmd.CLEAR_ERRORS,
    cs.Cmd.REBOOT, cs.Cmd.RX_SDO))

# what OdriveDriver sends (start-up, torque) and reads (heartbeat, encoder, errors)
_DRIVER_CMDS = frozenset(int(c) for c in (
    cs.Cmd.CLEAR_ERRORS, cs.Cmd.SET_CONTROLLER_MODE, cs.Cmd.SET_INPUT_TORQUE, cs.Cmd.SET_AXIS_STATE,
    cs.Cmd.HEARTBEAT, cs.Cmd.GET_ENCODER_ESTIMATES, cs.Cmd.GET_ERROR))

_DRIVER_PARSERS: dict[int, Callable[[int, bytes | bytearray], object]] = {
    int(cs.Cmd.SET_CONTROLLER_MODE): cs.parse_controller_mode,
    int(cs.Cmd.SET_INPUT_TORQUE): cs.parse_input_torque,
    int(cs.Cmd.SET_AXIS_STATE): cs.parse_axis_state, int(cs.Cmd.HEARTBEAT): cs.parse_heartbeat,
    int(cs.Cmd.GET_ENCODER_ESTIMATES): cs.parse_encoder_estimates, int(cs.Cmd.GET_ERROR): cs.parse_get_error}


def float32_floor(x: float) -> float:
    """Largest float32 value ≤ x (x ≥ 0): a limit that survives the f32 encoding."""
    f = _F32.unpack(_F32.pack(x))[0]
    if f > x:
        f = _F32.unpack(_U32.pack(_U32.unpack(_F32.pack(f))[0] - 1))[0]
    return float(f)


class OdriveDriver(CanAxesDriver):
    """The ODrive axes of ``motors`` (all on the one ``bus``), in that order."""

    _FEEDBACK_TEXT = "Get_Encoder_Estimates"

    def __init__(self, bus: can.BusABC, motors: Sequence[MotorConfig], can_cfg: CanConfig, *,
                 startup_timeout_ms: float = 2000.0, startup_retry_ms: float = 200.0) -> None:
        check_motors("OdriveDriver", CanSimpleProtocol.name, motors)
        # per axis: motor-side limit (f32 floor of the output-side limit / gear ratio)
        self.limit_motor_nm = tuple(float32_floor(m.torque_limit_nm / m.gear_ratio) for m in motors)
        msgs = [can.Message(arbitration_id=cs.arbitration_id(m.node_id, cs.Cmd.SET_INPUT_TORQUE),
                            is_extended_id=False, dlc=8, data=bytearray(8)) for m in motors]
        super().__init__(bus, motors, can_cfg, msgs, [-lim for lim in self.limit_motor_nm],
                         self.limit_motor_nm, startup_timeout_ms=startup_timeout_ms,
                         startup_retry_ms=startup_retry_ms, max_node_id=cs.MAX_NODE_ID)
        n = len(motors)
        self._turns_to_rad = [m.sign * TWO_PI / m.gear_ratio for m in motors]
        self.active_errors = [0] * n            # from Get_Error replies
        self.disarm_reason = [0] * n
        self.procedure_result = [0] * n

    # ------------------------------------------------------------ start-up ---
    def _request_start(self, i: int) -> None:
        """Clear_Errors, Set_Controller_Mode(TORQUE_CONTROL, PASSTHROUGH), torque 0, CLOSED_LOOP_CONTROL."""
        node = self.motors[i].node_id
        self._send(cs.arbitration_id(node, cs.Cmd.CLEAR_ERRORS), cs.encode_clear_errors())
        self._send(cs.arbitration_id(node, cs.Cmd.SET_CONTROLLER_MODE),
                   cs.encode_controller_mode(cs.ControlMode.TORQUE_CONTROL, cs.InputMode.PASSTHROUGH))
        self._send(cs.arbitration_id(node, cs.Cmd.SET_INPUT_TORQUE), cs.encode_input_torque(0.0))
        self._send(cs.arbitration_id(node, cs.Cmd.SET_AXIS_STATE),
                   cs.encode_axis_state(cs.AxisState.CLOSED_LOOP_CONTROL))

    @property
    def ready(self) -> bool:
        if not self._running or self._latched:
            return False
        for fb in self.feedback:  # noqa: SIM110 - a loop, not a generator: no allocation per cycle
            if fb.axis_state != _CLOSED_LOOP or fb.axis_error:
                return False
        return True

    # ---------------------------------------------------------------- poll ---
    def _handle(self, msg: can.Message | RxFrame, now_ns: int) -> None:
        if msg.is_error_frame:
            self._note_error_frame(msg)
            return
        arb_id = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or arb_id > STANDARD_ID_MAX:
            self.stats.unknown_frames += 1
            return
        i = self._axis_of_node[arb_id >> cs.CMD_BITS]
        cmd = arb_id & cs.CMD_MASK
        if i < 0:
            self.stats.unknown_frames += 1
            return
        try:
            if cmd == cs.Cmd.HEARTBEAT:
                hb = cs.parse_heartbeat(arb_id, msg.data)
                fb = self.feedback[i]
                if hb.axis_error and not fb.axis_error:
                    # ask why (disarm reason) once per new error
                    self._send(arb_id - cs.Cmd.HEARTBEAT + cs.Cmd.GET_ERROR, b"", remote=True)
                fb.axis_error = hb.axis_error
                fb.axis_state = hb.axis_state
                fb.heartbeat_rx_ns = now_ns
                self.procedure_result[i] = hb.procedure_result
                if hb.axis_state == _CLOSED_LOOP and hb.axis_error == 0 and self._started \
                        and not self._stopped:
                    self._confirmed[i] = True
            elif cmd == cs.Cmd.GET_ENCODER_ESTIMATES:
                # a NaN estimate is kept (and is a fault of the axis), not dropped as garbage
                pos_turns, vel_turns_s = cs.unpack_encoder_estimates(arb_id, msg.data)
                k = self._turns_to_rad[i]
                self._store_feedback(i, pos_turns * k, vel_turns_s * k, now_ns)
            elif cmd == cs.Cmd.GET_ERROR:
                self.active_errors[i], self.disarm_reason[i] = cs.parse_get_error(arb_id, msg.data)
            elif cmd in _HOST_CMDS:
                self.stats.echo_frames += 1
            else:
                self.stats.unknown_frames += 1
        except ProtocolError as exc:
            self.stats.garbage_frames += 1
            self.stats.last_protocol_error = str(exc)

    def own_ids(self) -> list[int]:
        """Every host command id to this driver's nodes."""
        return [cs.arbitration_id(m.node_id, c) for m in self.motors for c in sorted(_HOST_CMDS)]

    # ---------------------------------------------------------- hot path ---
    def _pack_torque(self, i: int, torque_nm: float) -> None:
        """Set_Input_Torque payload: f32 motor-side N·m, 4 pad bytes."""
        cs.F32_PAD.pack_into(self._torque_bufs[i], 0, torque_nm)

    # -------------------------------------------------------------- faults ---
    def _protocol_fault(self, now_ns: int) -> str:
        timeout = self._heartbeat_timeout_ns
        for i in range(self._n):
            fb = self.feedback[i]
            hb = fb.heartbeat_rx_ns
            if hb < 0 or now_ns - hb > timeout:     # cheap pre-check; the text only when it may be lost
                lost = self._liveness_fault(i, now_ns)
                if lost:
                    return lost
            if self._running:
                if fb.axis_error:
                    return (f"{self._labels[i]}: axis error "
                            f"0x{fb.axis_error:08X} ({cs.error_names(fb.axis_error)})"
                            + (f", disarm reason {cs.error_names(self.disarm_reason[i])}"
                               if self.disarm_reason[i] else ""))
                if fb.axis_state != _CLOSED_LOOP:
                    return f"{self._labels[i]}: left closed loop, axis state {_state_name(fb.axis_state)}"
        if not self._running and self._window_open and now_ns - self._start_ns > self._startup_timeout_ns:
            for i in range(self._n):
                if not self._confirmed[i]:
                    fb = self.feedback[i]
                    return (f"{self._labels[i]}: start-up: not in "
                            f"CLOSED_LOOP_CONTROL after {self._startup_timeout_ns / 1e6:g} ms "
                            f"(state {_state_name(fb.axis_state)}, error {cs.error_names(fb.axis_error)})")
        return ""

    # ---------------------------------------------------------------- stop ---
    def _stop_message(self, i: int) -> can.Message:
        """Set_Axis_State(IDLE)."""
        return can.Message(arbitration_id=cs.arbitration_id(self.motors[i].node_id, cs.Cmd.SET_AXIS_STATE),
                           is_extended_id=False, data=cs.encode_axis_state(cs.AxisState.IDLE))


def _state_name(state: int) -> str:
    try:
        return cs.AxisState(state).name
    except ValueError:
        return str(state)


# ---------------------------------------------------------------- protocol ---
class CanSimpleProtocol(MotorProtocol):
    """ODrive CANSimple (``[[motor]] protocol = "odrive"``): ids ``node_id << 5 | cmd``; the torque
    command is Set_Input_Torque (float32 N·m); frames decoded by config/agro.dbc."""

    name = "odrive"
    title = "ODrive CANSimple"
    short = "ODrive"
    id_label = "node"
    dbc_decoded = True

    def torque_command_id(self, node_id: int) -> int:
        return cs.torque_command_id(node_id)

    def is_torque_command(self, arb_id: int, data: bytes | bytearray) -> bool:
        return cs.is_torque_command(arb_id, data)

    def motor_torque_nm(self, motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> float:
        return cs.decode_torque_command(arb_id, data)

    def is_zero_torque(self, motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> bool:
        return cs.decode_torque_command(arb_id, data) == 0.0

    def frame_node(self, arb_id: int, data: bytes | bytearray, is_rx: bool) -> int | None:
        return cs.node_of(arb_id) if 0 <= arb_id <= STANDARD_ID_MAX else None

    def is_driver_frame(self, arb_id: int, data: bytes | bytearray) -> bool:
        """One of the driver's commands; with a payload, one that parses (Set_Axis_State with a
        known state ...). A bare id (a failed send's) is judged by its command alone."""
        if not 0 <= arb_id <= STANDARD_ID_MAX or cs.cmd_of(arb_id) not in _DRIVER_CMDS:
            return False
        parse = _DRIVER_PARSERS.get(cs.cmd_of(arb_id))
        if not data or parse is None:
            return True
        try:
            parse(arb_id, data)
        except ProtocolError:
            return False
        return True

    def is_host_command(self, arb_id: int, data: bytes | bytearray) -> bool:
        return 0 <= arb_id <= STANDARD_ID_MAX and cs.cmd_of(arb_id) in _HOST_CMDS

    def message_name(self, arb_id: int, data: bytes | bytearray) -> str:
        return cs.message_name(arb_id)

    def dbc_frame_id(self, arb_id: int) -> int:
        """config/agro.dbc declares each message at node 0: the command ``id & 0x1F``."""
        return cs.cmd_of(arb_id)

    def rx_filters(self, motors: Sequence[MotorConfig]) -> list[dict[str, int | bool]]:
        return cs.rx_filters([m.node_id for m in motors])

    def claimed_ids(self, motors: Sequence[MotorConfig]) -> set[int]:
        return {cs.arbitration_id(m.node_id, 0) + c for m in motors for c in range(cs.CMD_MASK + 1)}

    def claim_text(self, motors: Sequence[MotorConfig], ids: set[int]) -> str:
        m = next((m for m in motors if any(cs.node_of(i) == m.node_id for i in ids)), None)
        if m is None:
            return f"ODrive ids {', '.join(f'0x{i:03X}' for i in sorted(ids))}"
        lo = cs.arbitration_id(m.node_id, 0)
        return f"ODrive {m.name!r} (node {m.node_id}, ids 0x{lo:03X}..0x{lo + cs.CMD_MASK:03X})"

    def bus_streams(self, control_rate_hz: float, feedback_rate_hz: float,
                    heartbeat_rate_hz: float) -> tuple[tuple[str, float, int], ...]:
        lay = cs.LAYOUTS           # the DLCs the drivers send / the drives answer with
        return (("Set_Input_Torque", control_rate_hz, lay[cs.Cmd.SET_INPUT_TORQUE].dlc),
                ("Heartbeat", heartbeat_rate_hz, lay[cs.Cmd.HEARTBEAT].dlc),
                ("Get_Encoder_Estimates", feedback_rate_hz, lay[cs.Cmd.GET_ENCODER_ESTIMATES].dlc))

    def make_driver(self, bus: can.BusABC, motors: Sequence[MotorConfig], can_cfg: CanConfig) -> OdriveDriver:
        return OdriveDriver(bus, motors, can_cfg)


CANSIMPLE = CanSimpleProtocol()
