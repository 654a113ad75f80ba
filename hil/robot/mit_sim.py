"""Simulated CubeMars AK motors in MIT mode on a python-can bus, driven by the caller's clock.

Per motor: the special frames enter/exit motor mode and zero position; a command frame
in motor mode sets τ = kp·(p_des − p) + kd·(v_des − v) + τ_ff (clamped to ±t_max); every
frame is answered with a reply (id = master id, byte 0 = motor id) carrying position,
velocity, torque, temperature and error code. Out of motor mode, or with an error, the
torque is 0. Deterministic: :meth:`SimMit.process` handles what is queued at ``now_ns``.
"""

from __future__ import annotations

from collections.abc import Sequence

import can

from drivers import mit
from drivers.errors import ConfigError
from hil.robot.peer_rx import PeerRx


class SimMit(PeerRx):
    """AK motors with the given CAN ids (all with the same encoding ranges)."""

    def __init__(self, bus: can.BusABC, motor_ids: Sequence[int], ranges: mit.MitRanges | None = None,
                 master_id: int = 0) -> None:
        self.bus = bus
        self.motor_ids = tuple(motor_ids)
        self.ranges = ranges or mit.MitRanges()
        self.master_id = master_id
        n = len(motor_ids)
        self._index = {m: i for i, m in enumerate(motor_ids)}
        self.motor_mode = [False] * n
        self.torque_cmd_nm = [0.0] * n
        self.pos_rad = [0.0] * n
        self.vel_rad_s = [0.0] * n
        self._zero_rad = [0.0] * n
        self.error = [0] * n
        self.silent = [False] * n
        self.rx_garbage = 0
        self.last_error = ""

    def set_feedback(self, i: int, pos_rad: float, vel_rad_s: float) -> None:
        self.pos_rad[i] = pos_rad
        self.vel_rad_s[i] = vel_rad_s

    def stop_replies(self, i: int, stopped: bool = True) -> None:
        """Fault injection: motor i goes silent."""
        self.silent[i] = stopped

    def inject_error(self, i: int, code: int = int(mit.MitError.MOTOR_OVER_TEMPERATURE)) -> None:
        self.error[i] = code
        self.torque_cmd_nm[i] = 0.0

    def silence(self, i: int) -> None:
        """The rig's heartbeat_loss fault: motor i stops replying."""
        self.stop_replies(i)

    def inject_fault(self, i: int, error: int) -> None:
        """The rig's driver_error fault; ``error`` is the scenario's ODrive error word, which an AK
        motor has no place for: it reports over-temperature."""
        self.inject_error(i)

    def stop_feedback(self, i: int) -> None:
        """The rig's encoder_stop fault: an AK motor's replies are its only feedback, so it goes silent."""
        self.stop_replies(i)

    def inject_nan(self, i: int, position: bool, velocity: bool) -> None:
        """nan_position / nan_velocity: an MIT reply is fixed-point and cannot carry NaN."""
        raise ConfigError(f"motor id {self.motor_ids[i]}: an MIT reply is fixed-point and cannot carry NaN "
                          f"(nan_position / nan_velocity are for ODrive motors only)")

    def _reply(self, i: int, now_ns: int) -> None:
        if self.silent[i]:
            return
        p = self.pos_rad[i] - self._zero_rad[i]
        data = mit.encode_reply(self.motor_ids[i], self.ranges, p, self.vel_rad_s[i], self.torque_cmd_nm[i],
                                error=self.error[i])
        self.bus.send(can.Message(arbitration_id=self.master_id, is_extended_id=False, data=data,
                                  timestamp=now_ns / 1e9))

    def _handle(self, msg: can.Message, now_ns: int) -> None:
        i = self._index.get(msg.arbitration_id, -1)
        if i < 0 or msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return
        data = bytes(msg.data)
        if data == mit.ENTER_MOTOR_MODE:
            self.motor_mode[i] = True
        elif data == mit.EXIT_MOTOR_MODE:
            self.motor_mode[i] = False
            self.torque_cmd_nm[i] = 0.0
        elif data == mit.ZERO_POSITION:
            self._zero_rad[i] = self.pos_rad[i]
        else:
            cmd = mit.parse_command(msg.arbitration_id, data, self.ranges)
            if self.motor_mode[i] and not self.error[i]:
                p = self.pos_rad[i] - self._zero_rad[i]
                t = cmd.kp * (cmd.p_rad - p) + cmd.kd * (cmd.v_rad_s - self.vel_rad_s[i]) + cmd.t_nm
                self.torque_cmd_nm[i] = max(-self.ranges.t_max_nm, min(self.ranges.t_max_nm, t))
            else:
                self.torque_cmd_nm[i] = 0.0
        self._reply(i, now_ns)

    def process(self, now_ns: int) -> int:
        """Handle what is queued; a datagram the bus cannot decode (``recv`` raises) is garbage."""
        return self.drain(now_ns, self._handle)
