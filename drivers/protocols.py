"""What the tools (replay, re-run, bench) need to know about a motor protocol, asked in one place.

Each protocol module says which frame id carries the torque command to a motor, whether a
frame is a torque command, and how to decode it:

=========  ===========================  ==============================================
protocol   torque command id            torque command
=========  ===========================  ==============================================
odrive     ``node_id << 5 | 0x0E``      Set_Input_Torque, float32 N·m (drivers.cansimple)
mit        the motor id                 8-byte MIT command, 12-bit τ (drivers.mit)
=========  ===========================  ==============================================

:class:`TorqueFrames` maps the configured motors onto those ids: a transmitted frame is a
torque command of motor m when its (bus, id) is m's torque command id and m's protocol says
the frame is a command; its output torque is sign · gear_ratio · motor torque.

On a bus shared by both protocols each driver receives what :func:`rx_filters` accepts
(drivers.bus_fanout); :func:`shared_bus_conflict` refuses a layout where one frame id would
belong to both (an ODrive node's ``node << 5 | cmd`` range holding an AK motor's id or the
master id its replies go to).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from drivers import cansimple, mit
from drivers.bus_fanout import filter_ids
from drivers.errors import ProtocolError
from drivers.specs import MotorConfig


def torque_command_id(motor: MotorConfig) -> int:
    """The frame id that carries ``motor``'s torque command."""
    if motor.protocol == "mit":
        return mit.torque_command_id(motor.node_id)
    return cansimple.torque_command_id(motor.node_id)


def is_torque_command(motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> bool:
    """True when the frame (sent to ``motor``'s id) is a torque command in ``motor``'s protocol."""
    if motor.protocol == "mit":
        return mit.is_torque_command(arb_id, data)
    return cansimple.is_torque_command(arb_id, data)


def rx_filters(protocol: str, motors: Iterable[MotorConfig]) -> list[dict[str, int | bool]]:
    """python-can filters for what the driver of ``motors`` (one protocol, one bus) receives."""
    ids = [m.node_id for m in motors]
    if protocol == "mit":
        return mit.rx_filters(ids, mit.DEFAULT_MASTER_ID)
    return cansimple.rx_filters(ids)


# CANSimple data frames only the drive sends (cyclic messages and replies); every other data frame,
# and every remote frame (a request), comes from the host
_ODRIVE_SENDS = frozenset({
    cansimple.Cmd.HEARTBEAT, cansimple.Cmd.GET_ERROR, cansimple.Cmd.GET_ENCODER_ESTIMATES,
    cansimple.Cmd.GET_IQ, cansimple.Cmd.GET_TEMPERATURE, cansimple.Cmd.GET_VERSION,
    cansimple.Cmd.GET_BUS_VOLTAGE_CURRENT, cansimple.Cmd.GET_TORQUES, cansimple.Cmd.GET_POWERS,
    cansimple.Cmd.TX_SDO})


def host_sent(motors: Sequence[MotorConfig], arb_id: int, is_remote: bool) -> bool:
    """Whether a frame on the bus of ``motors`` was sent by the host (the firmware), for logs that do
    not record a direction: MIT commands carry the motor's id (replies go to the master id);
    CANSimple remote frames and Set_*/Clear_* commands are the host's, cyclic data and replies the
    drive's."""
    mit_ids = {m.node_id for m in motors if m.protocol == "mit"}
    if arb_id in mit_ids:
        return True
    if mit_ids and mit.is_reply(arb_id):
        return False
    return is_remote or (arb_id & cansimple.CMD_MASK) not in _ODRIVE_SENDS


def shared_bus_conflict(motors: Sequence[MotorConfig]) -> str:
    """'' or why two protocols on one bus would claim the same frame id (first conflict found)."""
    for bus in dict.fromkeys(m.bus for m in motors):
        on_bus = [m for m in motors if m.bus == bus]
        odrives = [m for m in on_bus if m.protocol != "mit"]
        aks = [m for m in on_bus if m.protocol == "mit"]
        if not odrives or not aks:
            continue
        mit_ids = set(filter_ids(rx_filters("mit", aks)))
        for m in odrives:
            lo = cansimple.arbitration_id(m.node_id, 0)
            hi = lo + cansimple.CMD_MASK
            if not any(lo <= i <= hi for i in mit_ids):
                continue
            ak = next((a for a in aks if lo <= a.node_id <= hi), None)
            what = f"AK motor {ak.name!r} (MIT id {ak.node_id})" if ak is not None else \
                f"the MIT master id {mit.DEFAULT_MASTER_ID} (where AK replies go)"
            return (f"motor {m.name!r}: ODrive node {m.node_id} on bus {bus!r} uses frame ids "
                    f"0x{lo:03X}..0x{hi:03X}, which include {what}; expected an ODrive node_id "
                    f"whose ids hold no MIT id (node_id >= 2 on a bus shared with AK motors)")
    return ""


def mit_ranges(motor: MotorConfig) -> mit.MitRanges:
    return mit.MitRanges(motor.mit_p_max_rad, motor.mit_v_max_rad_s, motor.mit_t_max_nm)


def motor_torque_nm(motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> float:
    """Motor-side torque of a torque command frame; ProtocolError when it does not decode."""
    if motor.protocol == "mit":
        return mit.decode_torque_command(arb_id, data, mit_ranges(motor))
    return cansimple.decode_torque_command(arb_id, data)


def is_zero_torque(motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> bool:
    """True for a torque command that commands no torque: 0.0 N·m (ODrive), or the command the
    MIT driver sends for zero (τ field at its zero code, kp = kd = 0; 12 bits have no exact 0)."""
    if motor.protocol == "mit":
        return bytes(data) == mit.encode_command(mit_ranges(motor), 0.0, 0.0, 0.0, 0.0, 0.0)
    return cansimple.decode_torque_command(arb_id, data) == 0.0


class TorqueFrames:
    """The torque command frames of a set of motors, looked up by (bus name, frame id)."""

    def __init__(self, motors: Iterable[MotorConfig]) -> None:
        self.by_id: dict[tuple[str, int], MotorConfig] = {(m.bus, torque_command_id(m)): m for m in motors}

    def __bool__(self) -> bool:
        return bool(self.by_id)

    def addressed(self, bus: str, arb_id: int) -> MotorConfig | None:
        """The motor whose torque command id ``arb_id`` is on ``bus`` (whatever the payload)."""
        return self.by_id.get((bus, arb_id))

    def motor(self, bus: str, arb_id: int, data: bytes | bytearray) -> MotorConfig | None:
        """The motor this frame is a torque command of, or None."""
        m = self.by_id.get((bus, arb_id))
        if m is None or not is_torque_command(m, arb_id, data):
            return None
        return m

    def is_torque(self, bus: str, arb_id: int, data: bytes | bytearray) -> bool:
        return self.motor(bus, arb_id, data) is not None

    @staticmethod
    def output_torque_nm(motor: MotorConfig | None, arb_id: int, data: bytes | bytearray | None
                         ) -> float | None:
        """sign · gear_ratio · motor torque of a torque frame (motor torque without a motor);
        None when there is no payload or it does not decode."""
        if data is None:
            return None
        try:
            if motor is None:
                return cansimple.decode_torque_command(arb_id, data)
            return motor.sign * motor.gear_ratio * motor_torque_nm(motor, arb_id, data)
        except ProtocolError:
            return None

    @staticmethod
    def message_name(motor: MotorConfig | None, arb_id: int, data: bytes | bytearray | None) -> str:
        if motor is not None and motor.protocol == "mit":
            return mit.message_name(arb_id, data or b"")
        return cansimple.message_name(arb_id)
