"""The motor-protocol registry: one :class:`~drivers.motor_protocol.MotorProtocol` per name.

Like python-can's ``can.interfaces.BACKENDS``, :data:`PROTOCOLS` maps the ``[[motor]] protocol``
value to the object that answers every question the tools ask about that protocol (which frame
is the torque command, which motor a frame belongs to, receive filters, bus-load entries,
replay decoding, its driver):

=========  =====================  ===========================  ==============================
name       object                 torque command id            torque command
=========  =====================  ===========================  ==============================
odrive     drivers.odrive         ``node_id << 5 | 0x0E``      Set_Input_Torque, float32 N·m
mit        drivers.mit            the motor id                 8-byte MIT command, 12-bit τ
=========  =====================  ===========================  ==============================

Adding a protocol = one module (frames + driver + a ``MotorProtocol`` instance) and one line in
:data:`PROTOCOLS`; its simulated peer registers in :data:`hil.robot.peers.PEERS` under the same name.
Only this module and the protocols' own modules compare protocol names (import-linter contract
``protocol-registry`` in pyproject.toml: nothing but this registry imports the protocol modules'
frame functions from the firmware or the tools).

:class:`TorqueFrames` maps the configured motors onto their torque command ids: a transmitted
frame is a torque command of motor m when its (bus, id) is m's torque command id and m's
protocol says the frame is a command; its output torque is sign · gear_ratio · motor torque.

On a bus shared by two protocols each driver receives what its :meth:`rx_filters` accepts
(drivers.bus_fanout); :func:`shared_bus_conflict` refuses a layout where one frame id would
belong to both (an ODrive node's ``node << 5 | cmd`` range holding an AK motor's id or the
master id its replies go to).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from drivers.errors import ConfigError, ProtocolError
from drivers.mit import MIT
from drivers.motor_protocol import MotorProtocol
from drivers.odrive import CANSIMPLE
from drivers.specs import MotorConfig

#: every motor protocol by its ``[[motor]] protocol`` name; the first is the default
PROTOCOLS: dict[str, MotorProtocol] = {p.name: p for p in (CANSIMPLE, MIT)}
DEFAULT_PROTOCOL = next(iter(PROTOCOLS))


def protocol(name: str) -> MotorProtocol:
    """The registered protocol called ``name``; ConfigError naming the choices otherwise."""
    p = PROTOCOLS.get(name)
    if p is None:
        raise ConfigError(f"unknown motor protocol {name!r} (registered: {', '.join(PROTOCOLS)})")
    return p


def of(motor: MotorConfig) -> MotorProtocol:
    """``motor``'s protocol object."""
    return protocol(motor.protocol)


def torque_command_id(motor: MotorConfig) -> int:
    """The frame id that carries ``motor``'s torque command."""
    return of(motor).torque_command_id(motor.node_id)


def is_torque_command(motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> bool:
    """True when the frame (sent to ``motor``'s id) is a torque command in ``motor``'s protocol."""
    return of(motor).is_torque_command(arb_id, data)


def rx_filters(name: str, motors: Iterable[MotorConfig]) -> list[dict[str, int | bool]]:
    """python-can filters for what the driver of ``motors`` (protocol ``name``, one bus) receives."""
    return protocol(name).rx_filters(list(motors))


def host_sent(motors: Sequence[MotorConfig], arb_id: int, is_remote: bool) -> bool:
    """Whether a frame on the bus of ``motors`` was sent by the host (the firmware), for logs that do
    not record a direction: a remote frame is a request (the host's); a data frame is the host's when
    it belongs to one of ``motors`` and that motor's protocol calls it a host command (ODrive: the
    Set_* / Clear_* commands, not cyclic data or replies; MIT: every frame on a motor id, not the
    replies to the master id)."""
    if is_remote:
        return True
    for m in motors:
        p = of(m)
        if p.frame_node(arb_id, b"", False) == m.node_id and p.is_host_command(arb_id, b""):
            return True
    return False


def shared_bus_conflict(motors: Sequence[MotorConfig]) -> str:
    """'' or why two protocols on one bus would claim the same frame id (first conflict found,
    named from the motor whose id range is the wider: an ODrive node's 32 ids)."""
    for bus in dict.fromkeys(m.bus for m in motors):
        groups: dict[str, list[MotorConfig]] = {}
        for m in motors:
            if m.bus == bus:
                groups.setdefault(m.protocol, []).append(m)
        names = list(groups)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                pa, pb = protocol(a), protocol(b)
                if len(pa.claimed_ids(groups[a][:1])) < len(pb.claimed_ids(groups[b][:1])):
                    a, b, pa, pb = b, a, pb, pa
                for m in groups[a]:
                    mine = pa.claimed_ids([m])
                    ids = mine & pb.claimed_ids(groups[b])
                    if ids:
                        return (f"motor {m.name!r}: {pa.short} {pa.id_label} {m.node_id} on bus {bus!r} uses "
                                f"frame ids 0x{min(mine):03X}..0x{max(mine):03X}, which include "
                                f"{pb.claim_text(groups[b], ids)}; expected {pa.title} and {pb.title} "
                                f"ids that do not overlap (an ODrive node_id >= 2 on a bus shared with AK "
                                f"motors)")
    return ""


def motor_torque_nm(motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> float:
    """Motor-side torque of a torque command frame; ProtocolError when it does not decode."""
    return of(motor).motor_torque_nm(motor, arb_id, data)


def is_zero_torque(motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> bool:
    """True for a torque command that commands no torque (see each protocol's ``is_zero_torque``)."""
    return of(motor).is_zero_torque(motor, arb_id, data)


def frame_nodes(motors: Sequence[MotorConfig], arb_id: int, data: bytes | bytearray, is_rx: bool
                ) -> list[MotorConfig]:
    """The configured motors a frame belongs to, asked of each motor's own protocol: one whose
    driver uses such a frame (:meth:`~drivers.motor_protocol.MotorProtocol.is_driver_frame`) and
    whose id it names (a frame of no channel is placed on the bus of the motors it names)."""
    return [m for m in motors
            if of(m).frame_node(arb_id, data, is_rx) == m.node_id and of(m).is_driver_frame(arb_id, data)]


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
                return PROTOCOLS[DEFAULT_PROTOCOL].motor_torque_nm(_NO_MOTOR, arb_id, data)
            return motor.sign * motor.gear_ratio * motor_torque_nm(motor, arb_id, data)
        except ProtocolError:
            return None

    @staticmethod
    def message_name(motor: MotorConfig | None, arb_id: int, data: bytes | bytearray | None) -> str:
        p = of(motor) if motor is not None else PROTOCOLS[DEFAULT_PROTOCOL]
        return p.message_name(arb_id, data or b"")


# decodes a torque frame of no configured motor with the default protocol (tools on a foreign log)
_NO_MOTOR = MotorConfig(name="", role="hub", index=0, bus="", protocol=DEFAULT_PROTOCOL, node_id=0, sign=1,
                        gear_ratio=1.0, torque_constant_nm_per_a=1.0, torque_limit_nm=1.0)
