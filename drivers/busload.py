"""Worst-case CAN bus load and MAVLink link load of a configuration (``agro check-config``).

CAN (classic CAN 2.0, Davis, Burns, Bril, Lukkien 2007, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", eq. 2): a data frame with ``n``
data bytes is on the wire for at most

    C(n) = g + 8n + 13 + ⌊(g + 8n − 1) / 4⌋   bits,

g = 34 for an 11-bit id (SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, CRC 15: the bits subject
to stuffing, data bytes excluded), 54 for a 29-bit id; 13 = CRC delimiter 1 + ACK 2 + EOF 7 +
interframe space 3; the floor term is the worst-case number of stuff bits. An 8-byte standard
frame: 111 bits without stuffing (the 3-bit IFS included), 135 worst case. (Counting it as
"111 bits plus ~24 stuff bits plus 3 bits IFS" adds the IFS twice: the 111 already has it.)

Periodic traffic per motor, as each protocol lists it (``bus_streams`` of its object in
:data:`drivers.protocols.PROTOCOLS`):

- ODrive CANSimple: Set_Input_Torque (DLC 8) at control.rate_hz, Heartbeat and
  Get_Encoder_Estimates (DLC 8 each) at can.feedback_rate_hz (heartbeats at can.heartbeat_rate_hz).
- CubeMars MIT mode: a command (DLC 8) at control.rate_hz, and the motor answers every
  command with a reply (DLC 8), so two frames per motor and period.

Start-up requests, Get_Error replies and Clear_Errors are one-off and not counted.

MAVLink (pymavlink, MAVLink 2): worst-case wire size of each stream
(:func:`drivers.mavlink_link.frame_bytes`: header + full payload + CRC, no MAVLink-2
trailing-zero truncation; +13 bytes when signing), at the rates
the IMU driver requests: ATTITUDE at imu.attitude_rate_hz and HIGHRES_IMU at
imu.accel_rate_hz (ATTITUDE 40 B, ATTITUDE_QUATERNION 60 B, HIGHRES_IMU 75 B).
A UART (a serial device other than USB CDC ``ttyACM``) carries 10 bits per byte (8N1) at
imu.serial_baud and is held to can.load_ceiling_pct like a CAN bus; UDP, TCP and USB CDC
are reported in bytes/s with no ceiling.
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from drivers import protocols
from drivers.can_bus import parse_multicast_channel, parse_uri
from drivers.errors import BusError
from drivers.mavlink_link import SERIAL_BITS_PER_BYTE, frame_bytes, link_kind
from drivers.specs import ImuConfig, LoadInputs, MotorConfig

STD_STUFFED_OVERHEAD_BITS = 34
EXT_STUFFED_OVERHEAD_BITS = 54
UNSTUFFED_TAIL_BITS = 13          # CRC delimiter, ACK slot + delimiter, EOF, IFS
UART_BITS_PER_BYTE = SERIAL_BITS_PER_BYTE    # start + 8 data + stop


def frame_bits_worst(dlc: int, extended: bool = False) -> int:
    """C(n): worst-case bits on the wire of one classic data frame with ``dlc`` data bytes."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN dlc must be in [0, 8], found {dlc}")
    g = EXT_STUFFED_OVERHEAD_BITS if extended else STD_STUFFED_OVERHEAD_BITS
    return g + 8 * dlc + UNSTUFFED_TAIL_BITS + (g + 8 * dlc - 1) // 4


def frame_bits_unstuffed(dlc: int, extended: bool = False) -> int:
    """Bits of one classic data frame with no stuff bits (the 3-bit interframe space included)."""
    g = EXT_STUFFED_OVERHEAD_BITS if extended else STD_STUFFED_OVERHEAD_BITS
    return g + 8 * dlc + UNSTUFFED_TAIL_BITS


@dataclass(frozen=True)
class FrameStream:
    """One periodic frame: who sends it, what, how often, how long."""

    motor: str
    message: str
    rate_hz: float
    dlc: int

    @property
    def bits_per_frame(self) -> int:
        return frame_bits_worst(self.dlc)

    @property
    def bits_per_s(self) -> float:
        return self.rate_hz * self.bits_per_frame


@dataclass(frozen=True)
class BusLoad:
    bus: str
    uri: str
    bitrate: int
    streams: tuple[FrameStream, ...]

    @property
    def bits_per_s(self) -> float:
        return sum(s.bits_per_s for s in self.streams)

    @property
    def load_pct(self) -> float:
        return 100.0 * self.bits_per_s / self.bitrate

    @property
    def frames_per_s(self) -> float:
        return sum(s.rate_hz for s in self.streams)


def motor_streams(m: MotorConfig, control_rate_hz: float, feedback_rate_hz: float,
                  heartbeat_rate_hz: float | None = None) -> tuple[FrameStream, ...]:
    """The periodic frames one motor puts on its bus, as its protocol lists them
    (:meth:`~drivers.motor_protocol.MotorProtocol.bus_streams`; heartbeats at
    ``heartbeat_rate_hz``, default ``feedback_rate_hz``)."""
    hb = feedback_rate_hz if heartbeat_rate_hz is None else heartbeat_rate_hz
    streams = protocols.of(m).bus_streams(control_rate_hz, feedback_rate_hz, hb)
    return tuple(FrameStream(m.name, message, rate_hz, dlc) for message, rate_hz, dlc in streams)


def can_loads(cfg: LoadInputs) -> tuple[BusLoad, ...]:
    """Worst-case load of every configured CAN bus (in config order)."""
    out = []
    for b in cfg.can.buses:
        streams: list[FrameStream] = []
        for m in cfg.motors:
            if m.bus == b.name:
                streams.extend(motor_streams(m, cfg.control.rate_hz, cfg.can.feedback_rate_hz,
                                             cfg.can.heartbeat_rate_hz))
        out.append(BusLoad(b.name, b.uri, b.bitrate, tuple(streams)))
    return tuple(out)


# ----------------------------------------------------------------- MAVLink ---
def mavlink_wire_bytes(message: str, signed: bool = False) -> int:
    """Worst-case MAVLink 2 wire size of a common-dialect message by name (ATTITUDE 40 B, ...)."""
    msg_id = getattr(mavlink2, f"MAVLINK_MSG_ID_{message}", None)
    if not isinstance(msg_id, int):
        raise ValueError(f"no wire size known for MAVLink message {message!r}")
    return frame_bytes(msg_id, signed)


@dataclass(frozen=True)
class MavStream:
    message: str
    rate_hz: float
    wire_bytes: int

    @property
    def bytes_per_s(self) -> float:
        return self.rate_hz * self.wire_bytes


@dataclass(frozen=True)
class LinkLoad:
    url: str
    kind: str
    streams: tuple[MavStream, ...]
    baud: int           # only meaningful for kind == 'serial'

    @property
    def bytes_per_s(self) -> float:
        return sum(s.bytes_per_s for s in self.streams)

    @property
    def load_pct(self) -> float | None:
        """Share of a UART's capacity; None for links without a fixed bit rate."""
        if self.kind != "serial":
            return None
        return 100.0 * self.bytes_per_s * UART_BITS_PER_BYTE / self.baud


def mavlink_load(imu: ImuConfig) -> LinkLoad:
    """The streams drivers.mavlink_imu requests: ATTITUDE and HIGHRES_IMU (set ``attitude_message``
    to 'ATTITUDE_QUATERNION' for an IMU that sends quaternions instead)."""
    return mavlink_load_for(imu, "ATTITUDE")


def mavlink_load_for(imu: ImuConfig, attitude_message: str) -> LinkLoad:
    signed = bool(imu.signing_key_hex)
    att_bytes = mavlink_wire_bytes(attitude_message, signed)
    streams = (MavStream(attitude_message, imu.attitude_rate_hz, att_bytes),
               MavStream("HIGHRES_IMU", imu.accel_rate_hz, mavlink_wire_bytes("HIGHRES_IMU", signed)))
    return LinkLoad(imu.url, link_kind(imu.url), streams, imu.serial_baud)


# ------------------------------------------------------------------ checks ---
def serial_link_errors(imu: ImuConfig, ceiling_pct: float) -> list[str]:
    """The MAVLink serial link budget: one line when a UART's load Σ rate·wire_bytes·10 / baud (at
    ``imu.serial_baud``, which the config resolved from the URL's ``,BAUD`` when it has one) exceeds
    ``ceiling_pct``; [] for links without a bit rate. ``agro check-config`` (via :func:`check`) and
    ``agro run`` (before it opens anything) both call it, so both refuse with the same line."""
    link = mavlink_load(imu)
    if link.load_pct is not None and link.load_pct > ceiling_pct:
        return [f"MAVLink serial link {link.url!r}: load {link.load_pct:.1f} % of {link.baud} baud "
                f"({link.bytes_per_s:.0f} B/s) exceeds can.load_ceiling_pct = {ceiling_pct:g} %"]
    return []


def _shared_multicast_ports(cfg: LoadInputs) -> list[str]:
    """udp_multicast buses that share a UDP port (they would receive each other's frames)."""
    seen: dict[int, str] = {}
    errors = []
    for b in cfg.can.buses:
        interface, _sep, channel = b.uri.partition(":")
        if interface != "udp_multicast":
            continue
        try:
            _group, port = parse_multicast_channel(b.uri, channel)
        except BusError:
            continue                    # reported by the uri check
        if port in seen:
            errors.append(f"can.bus {b.name!r} ({b.uri}): udp_multicast port {port} is also used by bus "
                          f"{seen[port]!r}; python-can binds every bus to (\"\", port), so the two would "
                          f"receive each other's frames: give each bus its own port (GROUP:PORT)")
        else:
            seen[port] = b.name
    return errors


def _shared_wires(cfg: LoadInputs, ceiling: float) -> list[str]:
    """Two [[can.bus]] tables with one uri (``socketcan:can0`` twice) are one wire: their loads add up,
    and one bit rate must serve both."""
    errors = []
    loads = can_loads(cfg)
    for uri in dict.fromkeys(bl.uri for bl in loads):
        on_wire = [bl for bl in loads if bl.uri == uri]
        if len(on_wire) < 2:
            continue
        names = ", ".join(repr(bl.bus) for bl in on_wire)
        rates = sorted({bl.bitrate for bl in on_wire})
        if len(rates) > 1:
            errors.append(f"CAN buses {names} share {uri} but differ in bitrate {rates}: one wire has one "
                          "bit rate")
            continue
        bits = sum(bl.bits_per_s for bl in on_wire)
        pct = 100.0 * bits / rates[0]
        if pct > ceiling:
            errors.append(f"CAN buses {names} share {uri}: together worst-case load {pct:.1f} % "
                          f"({bits / 1000:.1f} kbit/s of {rates[0] / 1000:g}) exceeds "
                          f"can.load_ceiling_pct = {ceiling:g} %")
    return errors


def check(cfg: LoadInputs) -> list[str]:
    """One line per problem: a bad bus uri, two udp_multicast buses on one port, a bus or UART above
    the ceiling, limits the drivers cannot honour."""
    errors = []
    for b in cfg.can.buses:
        try:
            interface, channel = parse_uri(b.uri)
            if interface == "udp_multicast":
                parse_multicast_channel(b.uri, channel)
        except BusError as exc:
            errors.append(f"can.bus {b.name!r}: {exc}")
    errors.extend(_shared_multicast_ports(cfg))
    ceiling = cfg.can.load_ceiling_pct
    for bl in can_loads(cfg):
        if bl.load_pct > ceiling:
            errors.append(f"CAN bus {bl.bus!r} ({bl.uri}): worst-case load {bl.load_pct:.1f} % "
                          f"({bl.bits_per_s / 1000:.1f} kbit/s of {bl.bitrate / 1000:g}) exceeds "
                          f"can.load_ceiling_pct = {ceiling:g} %")
    errors.extend(_shared_wires(cfg, ceiling))
    errors.extend(serial_link_errors(cfg.imu, ceiling))
    # can.heartbeat_timeout_ms >= 2.5 periods of can.heartbeat_rate_hz is checked when the config loads
    role_limit = {"hub": cfg.robot.hub_torque_limit_nm, "steer": cfg.robot.steer_torque_limit_nm}
    for m in cfg.motors:
        if m.torque_limit_nm < role_limit[m.role]:
            errors.append(f"motor {m.name!r}: torque_limit_nm = {m.torque_limit_nm:g} is below "
                          f"robot.{m.role}_torque_limit_nm = {role_limit[m.role]:g} (the allocator would "
                          f"ask for torque the driver clamps)")
        errors.extend(protocols.of(m).limit_problems(m))
    return errors
