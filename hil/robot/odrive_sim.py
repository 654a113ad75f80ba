"""Simulated ODrive axes speaking CANSimple 0.6 on a python-can bus, driven by the caller's clock.

Behaviour modelled on a real ODrive (0.6.x firmware), per axis:

- Heartbeat (axis_error, axis_state, procedure_result, trajectory_done) every
  ``1 / heartbeat_rate_hz``; Get_Encoder_Estimates (motor-side turns, turns/s from
  :meth:`SimOdrive.set_feedback`) every ``1 / encoder_rate_hz``. A remote (RTR) frame on
  Get_Error / Get_Encoder_Estimates / Heartbeat is answered at once.
- State machine: IDLE at power-up; CLOSED_LOOP_CONTROL only when commanded with
  Set_Axis_State and no error is active (otherwise the request is refused:
  procedure_result = DISARMED). Any error drops the axis to IDLE. Set_Axis_State(IDLE)
  always works. Entering or leaving closed loop resets the torque setpoint to 0.
- Set_Controller_Mode stores control/input mode; torque reaches the plant only in
  CLOSED_LOOP_CONTROL with TORQUE_CONTROL (input PASSTHROUGH or TORQUE_RAMP, both treated
  as passthrough).
- Watchdog: in closed loop, no Set_Input_Torque for ``watchdog_ms`` → error
  WATCHDOG_TIMER_EXPIRED, IDLE (0 disables it).
- Clear_Errors clears active errors and the disarm reason; Estop sets ESTOP_REQUESTED.
- Garbage frames addressed to an axis are counted (``rx_garbage``) and ignored, and so is a
  datagram the bus cannot decode (``recv`` raises, e.g. a non-CAN datagram on a udp_multicast
  port).

What outside peers showed, modelled too: a factory-configured ODrive heartbeats at 10 Hz
(:data:`ODRIVE_DEFAULT_HEARTBEAT_HZ`, ``axis.config.can.heartbeat_msg_rate_ms = 100``; pass
``heartbeat_rate_hz``), and an encoder without absolute position (``absolute_encoder=False``,
an incremental encoder without index search; the odrive-can mock too) reports its position
relative to power-up, i.e. 0 rad at start whatever the joint's real angle.

Feedback faults: :meth:`SimOdrive.stop_encoder` stops an axis's
Get_Encoder_Estimates while its heartbeats go on; :meth:`SimOdrive.send_nan` makes its
estimates carry NaN position and/or velocity (well-formed frames, as a drive whose estimator
failed sends them).

Deterministic: :meth:`process` consumes everything queued and emits what is due by
``now_ns``; nothing depends on wall time. ``torque_cmd_nm[i]`` is the motor-side torque
the plant must apply.
"""

from __future__ import annotations

from collections.abc import Sequence

import can

from drivers import cansimple as cs
from firmware_py.errors import ProtocolError
from hil.robot.peer_rx import PeerRx

ODRIVE_DEFAULT_HEARTBEAT_HZ = 10.0     # ODrive's factory heartbeat_msg_rate_ms = 100
_CL = int(cs.AxisState.CLOSED_LOOP_CONTROL)
_IDLE = int(cs.AxisState.IDLE)


class SimAxis:
    """State of one simulated axis (public for tests and the HIL)."""

    __slots__ = ("axis_error", "axis_state", "control_mode", "disarm_reason", "encoder_enabled",
                 "heartbeat_enabled", "input_mode", "input_torque_nm", "last_setpoint_ns", "nan_pos",
                 "nan_vel", "node_id", "pos_offset_turns", "pos_turns", "procedure_result",
                 "trajectory_done", "vel_turns_s")

    def __init__(self, node_id: int) -> None:
        self.node_id = node_id
        self.axis_state = _IDLE
        self.axis_error = 0
        self.disarm_reason = 0
        self.procedure_result = int(cs.ProcedureResult.SUCCESS)
        self.trajectory_done = True
        self.control_mode = int(cs.ControlMode.POSITION_CONTROL)   # ODrive's default
        self.input_mode = int(cs.InputMode.PASSTHROUGH)
        self.input_torque_nm = 0.0
        self.last_setpoint_ns = 0
        self.pos_turns = 0.0
        self.pos_offset_turns: float | None = None   # relative encoder: position at power-up
        self.vel_turns_s = 0.0
        self.heartbeat_enabled = True
        self.encoder_enabled = True     # False: no Get_Encoder_Estimates, heartbeats go on
        self.nan_pos = False            # estimates carry NaN position / velocity
        self.nan_vel = False


class SimOdrive(PeerRx):
    """ODrive axes with the given node ids on ``bus`` (a bus of its own on the same channel)."""

    def __init__(self, bus: can.BusABC, node_ids: Sequence[int], *, heartbeat_rate_hz: float = 100.0,
                 encoder_rate_hz: float = 100.0, watchdog_ms: float = 100.0, start_ns: int = 0,
                 absolute_encoder: Sequence[bool] | bool = True) -> None:
        if len(set(node_ids)) != len(node_ids):
            raise ValueError(f"SimOdrive: duplicate node ids {list(node_ids)}")
        for n in node_ids:
            if not 0 <= n <= cs.MAX_NODE_ID:
                raise ValueError(f"SimOdrive: node_id must be in [0, {cs.MAX_NODE_ID}], found {n}")
        if heartbeat_rate_hz <= 0 or encoder_rate_hz <= 0:
            raise ValueError(f"SimOdrive: rates must be > 0, found heartbeat {heartbeat_rate_hz}, "
                             f"encoder {encoder_rate_hz}")
        self.bus = bus
        self.axes = tuple(SimAxis(n) for n in node_ids)
        absolute = [absolute_encoder] * len(node_ids) if isinstance(absolute_encoder, bool) \
            else list(absolute_encoder)
        if len(absolute) != len(node_ids):
            raise ValueError(f"SimOdrive: absolute_encoder: expected {len(node_ids)} flags, "
                             f"found {len(absolute)}")
        for ax, a in zip(self.axes, absolute, strict=True):
            if not a:
                ax.pos_offset_turns = float("nan")   # captured by the first set_feedback
        self.node_ids = tuple(node_ids)
        self._axis_of_node = {n: i for i, n in enumerate(node_ids)}
        self.heartbeat_period_ns = round(1e9 / heartbeat_rate_hz)
        self.encoder_period_ns = round(1e9 / encoder_rate_hz)
        self.watchdog_ns = int(watchdog_ms * 1e6)
        self._next_hb_ns = [start_ns] * len(node_ids)
        self._next_enc_ns = [start_ns] * len(node_ids)
        self.torque_cmd_nm = [0.0] * len(node_ids)
        self.rx_frames = 0
        self.rx_garbage = 0
        self.rx_foreign = 0
        self.tx_frames = 0
        self.last_error = ""
        self.torque_frames = [0] * len(node_ids)

    # ---------------------------------------------------------- HIL hooks ---
    def set_feedback(self, i: int, pos_turns: float, vel_turns_s: float) -> None:
        """Motor-side position/velocity the next encoder frame reports (relative to the first
        position given, for an axis without absolute encoder)."""
        ax = self.axes[i]
        off = ax.pos_offset_turns
        if off is not None and off != off:
            ax.pos_offset_turns = pos_turns
        ax.pos_turns = pos_turns
        ax.vel_turns_s = vel_turns_s

    def stop_heartbeat(self, i: int, stopped: bool = True) -> None:
        """Fault injection: axis i goes silent (no heartbeat, no encoder estimates), like a lost node."""
        self.axes[i].heartbeat_enabled = not stopped

    def stop_encoder(self, i: int, stopped: bool = True) -> None:
        """Fault injection: axis i stops sending Get_Encoder_Estimates (also not on request) while
        its heartbeats go on."""
        self.axes[i].encoder_enabled = not stopped

    def send_nan(self, i: int, position: bool = True, velocity: bool = False) -> None:
        """Fault injection: axis i's Get_Encoder_Estimates carry NaN position and/or velocity."""
        ax = self.axes[i]
        ax.nan_pos = position
        ax.nan_vel = velocity

    def inject_error(self, i: int, error: int = int(cs.AxisError.DRV_FAULT)) -> None:
        """Fault injection: set error bits on axis i (drops it to IDLE, torque 0)."""
        self._fail(self.axes[i], error)
        self._update_torque(i)

    def axis_state(self, i: int) -> int:
        return self.axes[i].axis_state

    def silence(self, i: int) -> None:
        """The rig's heartbeat_loss fault."""
        self.stop_heartbeat(i)

    def inject_fault(self, i: int, error: int) -> None:
        """The rig's driver_error fault: the scenario's error bits."""
        self.inject_error(i, error)

    def stop_feedback(self, i: int) -> None:
        """The rig's encoder_stop fault: estimates stop, heartbeats go on."""
        self.stop_encoder(i)

    def inject_nan(self, i: int, position: bool, velocity: bool) -> None:
        """The rig's nan_position / nan_velocity faults."""
        self.send_nan(i, position=position, velocity=velocity)

    # ----------------------------------------------------------- internals ---
    def _fail(self, ax: SimAxis, error: int) -> None:
        ax.axis_error |= error
        if ax.axis_state == _CL:
            ax.disarm_reason |= error
        self._set_state(ax, _IDLE)

    @staticmethod
    def _set_state(ax: SimAxis, state: int) -> None:
        if state != ax.axis_state:
            ax.input_torque_nm = 0.0
        ax.axis_state = state

    def _update_torque(self, i: int) -> None:
        ax = self.axes[i]
        on = ax.axis_state == _CL and ax.control_mode == cs.ControlMode.TORQUE_CONTROL
        self.torque_cmd_nm[i] = ax.input_torque_nm if on else 0.0

    def _tx(self, node: int, cmd: int, data: bytes, now_ns: int) -> None:
        self.bus.send(can.Message(arbitration_id=cs.arbitration_id(node, cmd), is_extended_id=False,
                                  data=data, timestamp=now_ns / 1e9))
        self.tx_frames += 1

    def _heartbeat(self, ax: SimAxis, now_ns: int) -> None:
        self._tx(ax.node_id, cs.Cmd.HEARTBEAT, cs.encode_heartbeat(
            ax.axis_error, ax.axis_state, ax.procedure_result, ax.trajectory_done), now_ns)

    def _encoder(self, ax: SimAxis, now_ns: int) -> None:
        if not ax.encoder_enabled:
            return
        off = ax.pos_offset_turns
        pos = ax.pos_turns if off is None else 0.0 if off != off else ax.pos_turns - off
        if ax.nan_pos or ax.nan_vel:
            nan = float("nan")
            data = cs.encode_encoder_estimates_raw(nan if ax.nan_pos else pos,
                                                   nan if ax.nan_vel else ax.vel_turns_s)
        else:
            data = cs.encode_encoder_estimates(pos, ax.vel_turns_s)
        self._tx(ax.node_id, cs.Cmd.GET_ENCODER_ESTIMATES, data, now_ns)

    def _handle(self, msg: can.Message, now_ns: int) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            self.rx_foreign += 1
            return
        arb_id = msg.arbitration_id
        i = self._axis_of_node.get(arb_id >> cs.CMD_BITS, -1)
        if i < 0:
            self.rx_foreign += 1
            return
        ax = self.axes[i]
        cmd = arb_id & cs.CMD_MASK
        data = msg.data
        if msg.is_remote_frame:
            if cmd == cs.Cmd.GET_ERROR:
                self._tx(ax.node_id, cs.Cmd.GET_ERROR, cs.encode_get_error(ax.axis_error, ax.disarm_reason),
                         now_ns)
            elif cmd == cs.Cmd.GET_ENCODER_ESTIMATES:
                self._encoder(ax, now_ns)
            elif cmd == cs.Cmd.HEARTBEAT:
                self._heartbeat(ax, now_ns)
            return
        if cmd == cs.Cmd.SET_INPUT_TORQUE:
            torque = cs.parse_input_torque(arb_id, data)
            self.torque_frames[i] += 1
            ax.last_setpoint_ns = now_ns
            if ax.axis_state == _CL:
                ax.input_torque_nm = torque
        elif cmd == cs.Cmd.SET_AXIS_STATE:
            state = cs.parse_axis_state(arb_id, data)
            if state == _CL:
                if ax.axis_error:
                    ax.procedure_result = int(cs.ProcedureResult.DISARMED)
                else:
                    ax.procedure_result = int(cs.ProcedureResult.SUCCESS)
                    ax.last_setpoint_ns = now_ns
                    self._set_state(ax, _CL)
            elif state == _IDLE:
                self._set_state(ax, _IDLE)
            else:
                # calibration and other procedures are not simulated
                ax.procedure_result = int(cs.ProcedureResult.INVALID_STATE)
        elif cmd == cs.Cmd.SET_CONTROLLER_MODE:
            ax.control_mode, ax.input_mode = cs.parse_controller_mode(arb_id, data)
        elif cmd == cs.Cmd.CLEAR_ERRORS:
            if len(data) > 1:
                raise ProtocolError(f"Clear_Errors frame 0x{arb_id:03X}: expected 0..1 data bytes, "
                                    f"found {len(data)}")
            ax.axis_error = 0
            ax.disarm_reason = 0
        elif cmd == cs.Cmd.ESTOP:
            self._fail(ax, int(cs.AxisError.ESTOP_REQUESTED))
        else:
            self.rx_foreign += 1

    # ----------------------------------------------------------------- run ---
    def process(self, now_ns: int) -> int:
        """Drain received frames, run the watchdog, emit periodic frames due by ``now_ns``."""
        n = self.drain(now_ns, self._handle)
        self.rx_frames += n
        for i, ax in enumerate(self.axes):
            if (ax.axis_state == _CL and self.watchdog_ns > 0
                    and now_ns - ax.last_setpoint_ns > self.watchdog_ns):
                self._fail(ax, int(cs.AxisError.WATCHDOG_TIMER_EXPIRED))
            self._update_torque(i)
            if now_ns >= self._next_hb_ns[i]:
                if ax.heartbeat_enabled:
                    self._heartbeat(ax, now_ns)
                self._next_hb_ns[i] = _next_due(self._next_hb_ns[i], self.heartbeat_period_ns, now_ns)
            if now_ns >= self._next_enc_ns[i]:
                if ax.heartbeat_enabled:
                    self._encoder(ax, now_ns)
                self._next_enc_ns[i] = _next_due(self._next_enc_ns[i], self.encoder_period_ns, now_ns)
        return n


def _next_due(due_ns: int, period_ns: int, now_ns: int) -> int:
    """Next slot on the fixed grid after ``now_ns`` (skipped slots are not sent in a burst)."""
    due_ns += period_ns
    if due_ns <= now_ns:
        due_ns += ((now_ns - due_ns) // period_ns + 1) * period_ns
    return due_ns
