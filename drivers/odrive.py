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

Hot path (:meth:`send_torques`): one preallocated ``can.Message`` per axis whose data
bytearray is packed in place with a precompiled ``struct.Struct``; no other allocation.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

import can

from drivers import cansimple as cs
from drivers.motor import AxisFeedback, MotorDriver
from firmware_py.config import CanConfig, MotorConfig
from firmware_py.errors import ConfigError, ProtocolError

TWO_PI = 2.0 * math.pi
_F32 = struct.Struct("<f")
_CLOSED_LOOP = int(cs.AxisState.CLOSED_LOOP_CONTROL)
_HOST_CMDS = frozenset(int(c) for c in (
    cs.Cmd.ESTOP, cs.Cmd.SET_AXIS_STATE, cs.Cmd.SET_CONTROLLER_MODE, cs.Cmd.SET_INPUT_POS,
    cs.Cmd.SET_INPUT_VEL, cs.Cmd.SET_INPUT_TORQUE, cs.Cmd.SET_LIMITS, cs.Cmd.CLEAR_ERRORS,
    cs.Cmd.REBOOT, cs.Cmd.RX_SDO))
CAN_ERR_BUSOFF = 0x40          # SocketCAN error-frame class bit (linux/can/error.h)
MAX_FRAMES_PER_POLL = 512      # bound the drain so a flooded bus cannot stall the loop


def float32_floor(x: float) -> float:
    """Largest float32 value ≤ x (x ≥ 0): a limit that survives the f32 encoding."""
    f = _F32.unpack(_F32.pack(x))[0]
    if f > x:
        bits = struct.unpack("<I", _F32.pack(f))[0] - 1
        f = struct.unpack("<f", struct.pack("<I", bits))[0]
    return float(f)


class DriverStats:
    """Counters of one driver (updated in place; shared by OdriveDriver and MitDriver)."""

    __slots__ = ("echo_frames", "frames_rx", "garbage_frames", "last_protocol_error", "send_failures",
                 "unknown_frames")

    def __init__(self) -> None:
        self.frames_rx = 0
        self.unknown_frames = 0       # foreign node ids, unknown cmds, extended ids, remote frames
        self.echo_frames = 0          # host commands seen on the bus (udp_multicast loops them back)
        self.garbage_frames = 0       # known id, payload that does not parse
        self.send_failures = 0
        self.last_protocol_error = ""


class OdriveDriver(MotorDriver):
    """The ODrive axes of ``motors`` (all on the one ``bus``), in that order."""

    def __init__(self, bus: can.BusABC, motors: Sequence[MotorConfig], can_cfg: CanConfig, *,
                 startup_timeout_ms: float = 2000.0, startup_retry_ms: float = 200.0) -> None:
        if not motors:
            raise ConfigError("OdriveDriver: no motors given")
        for m in motors:
            if m.protocol != "odrive":
                raise ConfigError(f"motor {m.name!r}: protocol {m.protocol!r} is not 'odrive'")
            if m.bus != motors[0].bus:
                raise ConfigError(f"motor {m.name!r}: on bus {m.bus!r}, the driver's other motors are on "
                                  f"{motors[0].bus!r}")
        nodes = [m.node_id for m in motors]
        if len(set(nodes)) != len(nodes):
            raise ConfigError(f"OdriveDriver on bus {motors[0].bus!r}: duplicate node ids {nodes}")
        self.bus = bus
        self.bus_name = motors[0].bus
        self.motors = tuple(motors)
        self.names = tuple(m.name for m in motors)
        self.feedback = tuple(AxisFeedback() for _ in motors)
        self.stats = DriverStats()
        n = len(motors)
        self._n = n
        self._heartbeat_timeout_ns = int(can_cfg.heartbeat_timeout_ms * 1e6)
        self._startup_timeout_ns = int(startup_timeout_ms * 1e6)
        self._startup_retry_ns = int(startup_retry_ms * 1e6)
        # per axis: output torque → motor torque factor, and motor-side limit (f32 floor)
        self._out_to_motor = [m.sign / m.gear_ratio for m in motors]
        self.limit_motor_nm = tuple(float32_floor(m.torque_limit_nm / m.gear_ratio) for m in motors)
        self._limit = list(self.limit_motor_nm)
        self._turns_to_rad = [m.sign * TWO_PI / m.gear_ratio for m in motors]
        self._axis_of_node = [-1] * (cs.MAX_NODE_ID + 1)
        for i, m in enumerate(motors):
            self._axis_of_node[m.node_id] = i
        self._torque_msgs = [
            can.Message(arbitration_id=cs.arbitration_id(m.node_id, cs.Cmd.SET_INPUT_TORQUE),
                        is_extended_id=False, dlc=8, data=bytearray(8))
            for m in motors]
        self._torque_bufs = [msg.data for msg in self._torque_msgs]
        self.torque_cmd_nm = [0.0] * n          # last motor-side torque put on the wire
        self.active_errors = [0] * n            # from Get_Error replies
        self.disarm_reason = [0] * n
        self.procedure_result = [0] * n
        self._confirmed = [False] * n
        self._started = False
        self._running = False                   # all axes confirmed once: faults now count
        self._stopped = False                   # after safe_stop: torque forced to 0
        self._start_ns = 0
        self._last_request_ns = 0
        self._send_error = ""
        self._bus_off = False
        self._latched = ""

    # ------------------------------------------------------------ start-up ---
    def _send(self, arb_id: int, data: bytes, remote: bool = False) -> bool:
        try:
            self.bus.send(can.Message(arbitration_id=arb_id, is_extended_id=False, data=data,
                                      is_remote_frame=remote, dlc=8 if remote else len(data)))
        except (can.CanError, OSError) as exc:
            self.stats.send_failures += 1
            if not self._send_error:
                self._send_error = f"CAN send on bus {self.bus_name!r} failed (frame 0x{arb_id:03X}): {exc}"
            return False
        return True

    def _request_closed_loop(self, i: int) -> None:
        node = self.motors[i].node_id
        self._send(cs.arbitration_id(node, cs.Cmd.CLEAR_ERRORS), cs.encode_clear_errors())
        self._send(cs.arbitration_id(node, cs.Cmd.SET_CONTROLLER_MODE),
                   cs.encode_controller_mode(cs.ControlMode.TORQUE_CONTROL, cs.InputMode.PASSTHROUGH))
        self._send(cs.arbitration_id(node, cs.Cmd.SET_INPUT_TORQUE), cs.encode_input_torque(0.0))
        self._send(cs.arbitration_id(node, cs.Cmd.SET_AXIS_STATE),
                   cs.encode_axis_state(cs.AxisState.CLOSED_LOOP_CONTROL))

    def start(self, now_ns: int) -> None:
        """Clear errors, torque + passthrough mode, request closed loop on every axis (non-blocking)."""
        self._started = True
        self._running = False
        self._stopped = False
        self._latched = ""
        self._send_error = ""
        self._bus_off = False
        self._start_ns = now_ns
        self._last_request_ns = now_ns
        for i in range(self._n):
            self._confirmed[i] = False
            self.feedback[i].heartbeat_rx_ns = -1
            self._request_closed_loop(i)

    @property
    def ready(self) -> bool:
        if not self._running or self._latched:
            return False
        for fb in self.feedback:  # noqa: SIM110 - a loop, not a generator: no allocation per cycle
            if fb.axis_state != _CLOSED_LOOP or fb.axis_error:
                return False
        return True

    @property
    def running(self) -> bool:
        """Start-up completed (every axis confirmed closed loop at least once)."""
        return self._running

    # ---------------------------------------------------------------- poll ---
    def poll(self, now_ns: int) -> int:
        """Drain the receive queue (non-blocking); update feedback; drive the start-up sequence."""
        count = 0
        bus = self.bus
        while count < MAX_FRAMES_PER_POLL:
            msg = bus.recv(timeout=0)
            if msg is None:
                break
            count += 1
            self._handle(msg, now_ns)
        self.stats.frames_rx += count
        if self._started and not self._running and not self._stopped:
            if all(self._confirmed):
                self._running = True
            elif now_ns - self._last_request_ns >= self._startup_retry_ns:
                self._last_request_ns = now_ns
                for i in range(self._n):
                    if not self._confirmed[i]:
                        self._request_closed_loop(i)
        return count

    def _handle(self, msg: can.Message, now_ns: int) -> None:
        if msg.is_error_frame:
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self._bus_off = True
            return
        arb_id = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or arb_id > cs.MAX_STD_ID:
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
                pos_turns, vel_turns_s = cs.parse_encoder_estimates(arb_id, msg.data)
                fb = self.feedback[i]
                k = self._turns_to_rad[i]
                fb.pos_rad = pos_turns * k
                fb.vel_rad_s = vel_turns_s * k
                fb.vel_rx_ns = now_ns
            elif cmd == cs.Cmd.GET_ERROR:
                self.active_errors[i], self.disarm_reason[i] = cs.parse_get_error(arb_id, msg.data)
            elif cmd in _HOST_CMDS:
                self.stats.echo_frames += 1
            else:
                self.stats.unknown_frames += 1
        except ProtocolError as exc:
            self.stats.garbage_frames += 1
            self.stats.last_protocol_error = str(exc)

    # ---------------------------------------------------------- hot path ---
    def send_torques(self, torques_nm: Sequence[float], now_ns: int) -> None:
        """τ_motor = clamp(sign·τ_out/gear, ±limit) (NaN → 0), packed in place, one frame per axis."""
        stopped = self._stopped
        for i in range(self._n):
            t = torques_nm[i] * self._out_to_motor[i]
            lim = self._limit[i]
            if t != t or stopped:
                t = 0.0
            elif t > lim:
                t = lim
            elif t < -lim:
                t = -lim
            cs.F32_PAD.pack_into(self._torque_bufs[i], 0, t)
            self.torque_cmd_nm[i] = t
            try:
                self.bus.send(self._torque_msgs[i])
            except (can.CanError, OSError) as exc:
                self.stats.send_failures += 1
                if not self._send_error:
                    self._send_error = (f"{self.names[i]}: CAN send on bus {self.bus_name!r} failed: "
                                        f"{type(exc).__name__}: {exc}")

    # -------------------------------------------------------------- faults ---
    def fault_reason(self, now_ns: int) -> str:
        """'' while healthy; else the first reason found, latched until :meth:`start`."""
        if self._latched:
            return self._latched
        reason = self._find_fault(now_ns)
        if reason:
            self._latched = reason
        return reason

    def _find_fault(self, now_ns: int) -> str:
        if self._send_error:
            return self._send_error
        if self._bus_off:
            return f"CAN bus {self.bus_name!r}: bus-off"
        if not self._started or self._stopped:
            return ""
        timeout = self._heartbeat_timeout_ns
        for i in range(self._n):
            fb = self.feedback[i]
            if fb.heartbeat_rx_ns < 0:
                if now_ns - self._start_ns > timeout:
                    return (f"{self.names[i]} (node {self.motors[i].node_id}): no heartbeat within "
                            f"{timeout / 1e6:g} ms of start-up")
            elif now_ns - fb.heartbeat_rx_ns > timeout:
                return (f"{self.names[i]} (node {self.motors[i].node_id}): heartbeat lost, last one "
                        f"{(now_ns - fb.heartbeat_rx_ns) / 1e6:.1f} ms ago (timeout {timeout / 1e6:g} ms)")
            if self._running:
                if fb.axis_error:
                    return (f"{self.names[i]} (node {self.motors[i].node_id}): axis error "
                            f"0x{fb.axis_error:08X} ({cs.error_names(fb.axis_error)})"
                            + (f", disarm reason {cs.error_names(self.disarm_reason[i])}"
                               if self.disarm_reason[i] else ""))
                if fb.axis_state != _CLOSED_LOOP:
                    return (f"{self.names[i]} (node {self.motors[i].node_id}): left closed loop, axis state "
                            f"{_state_name(fb.axis_state)}")
        if not self._running and now_ns - self._start_ns > self._startup_timeout_ns:
            for i in range(self._n):
                if not self._confirmed[i]:
                    fb = self.feedback[i]
                    return (f"{self.names[i]} (node {self.motors[i].node_id}): start-up: not in "
                            f"CLOSED_LOOP_CONTROL after {self._startup_timeout_ns / 1e6:g} ms "
                            f"(state {_state_name(fb.axis_state)}, error {cs.error_names(fb.axis_error)})")
        return ""

    # ---------------------------------------------------------------- stop ---
    def safe_stop(self) -> None:
        """Zero torque then Set_Axis_State(IDLE) to every axis; never raises."""
        self._stopped = True
        for i in range(self._n):
            try:
                self.torque_cmd_nm[i] = 0.0
                cs.F32_PAD.pack_into(self._torque_bufs[i], 0, 0.0)
                self.bus.send(self._torque_msgs[i])
            except Exception:  # safe_stop must reach every axis, whatever failed
                self.stats.send_failures += 1
            try:
                self.bus.send(can.Message(
                    arbitration_id=cs.arbitration_id(self.motors[i].node_id, cs.Cmd.SET_AXIS_STATE),
                    is_extended_id=False, data=cs.encode_axis_state(cs.AxisState.IDLE)))
            except Exception:
                self.stats.send_failures += 1


def _state_name(state: int) -> str:
    try:
        return cs.AxisState(state).name
    except ValueError:
        return str(state)
