"""CubeMars / T-Motor AK "MIT mode" frames as pure functions (servo firmware, MIT protocol).

Command (host → motor, 11-bit id = motor id, 8 bytes, big-endian bit fields)::

    p16 | v12 | kp12 | kd12 | τ12
    byte 0..1: p[15:0]      byte 2: v[11:4]      byte 3: v[3:0] << 4 | kp[11:8]
    byte 4: kp[7:0]         byte 5: kd[11:4]     byte 6: kd[3:0] << 4 | τ[11:8]   byte 7: τ[7:0]

Each quantity x in [lo, hi] is quantised as in the reference code
``float_to_uint(x) = (int)((x - lo) * (2^bits - 1) / (hi - lo))`` (truncation, after clamping
to [lo, hi]) and decoded as ``uint_to_float(u) = u * (hi - lo) / (2^bits - 1) + lo``.
Ranges: p ∈ ±p_max (rad), v ∈ ±v_max (rad/s), kp ∈ [0, 500], kd ∈ [0, 5], τ ∈ ±t_max (N·m).

Special frames: ``FF FF FF FF FF FF FF FC`` enter motor mode, ``... FD`` exit motor mode,
``... FE`` set the current position as zero.

Reply (motor → host, id = master id (0 by default), 6 bytes, 8 on newer firmware)::

    byte 0: motor id   byte 1..2: p16   byte 3: v[11:4]   byte 4: v[3:0] << 4 | τ[11:8]
    byte 5: τ[7:0]     [byte 6: temperature °C + 40]     [byte 7: error code]
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import can

from drivers.can_driver import CanAxesDriver, check_motors
from drivers.can_wire import RxFrame
from drivers.canid import STANDARD_ID_MAX
from drivers.errors import ConfigError, ProtocolError
from drivers.motor_protocol import FrameDecode, MotorProtocol
from drivers.specs import CanConfig, MotorConfig

DEFAULT_MASTER_ID = 0        # the id replies are sent to (the host's id)
REPLY_DLC = 8                # what encode_reply sends (newer firmware; older sends 6)
KP_MAX = 500.0
KD_MAX = 5.0
ENTER_MOTOR_MODE = bytes.fromhex("fffffffffffffffc")
EXIT_MOTOR_MODE = bytes.fromhex("fffffffffffffffd")
ZERO_POSITION = bytes.fromhex("fffffffffffffffe")


class MitError(IntEnum):
    """Error code in byte 7 of the reply (CubeMars servo manual)."""

    NONE = 0
    MOTOR_OVER_TEMPERATURE = 1
    OVER_CURRENT = 2
    OVER_VOLTAGE = 3
    UNDER_VOLTAGE = 4
    ENCODER_FAULT = 5
    MOSFET_OVER_TEMPERATURE = 6
    MOTOR_LOCKED = 7


MAX_ERROR_CODE = max(MitError)


@dataclass(frozen=True)
class MitRanges:
    """Encoding ranges of one motor model (AK80-9 defaults)."""

    p_max_rad: float = 12.5
    v_max_rad_s: float = 50.0
    t_max_nm: float = 18.0

    @property
    def t_lsb_nm(self) -> float:
        """One step of the 12-bit torque field."""
        return 2.0 * self.t_max_nm / 4095.0


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Clamp to [lo, hi] and quantise by truncation (reference ``float_to_uint``); NaN → lo."""
    if not x >= lo:       # also NaN
        x = lo
    elif x > hi:
        x = hi
    return int((x - lo) * ((1 << bits) - 1) / (hi - lo))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """Reference ``uint_to_float``: x = u · (hi − lo) / (2^bits − 1) + lo."""
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def pack_command_into(buf: bytearray, rng: MitRanges, p_rad: float, v_rad_s: float, kp: float, kd: float,
                      t_nm: float) -> None:
    """Hot path: write the 8-byte command into ``buf`` (no allocation)."""
    p = float_to_uint(p_rad, -rng.p_max_rad, rng.p_max_rad, 16)
    v = float_to_uint(v_rad_s, -rng.v_max_rad_s, rng.v_max_rad_s, 12)
    kp_u = float_to_uint(kp, 0.0, KP_MAX, 12)
    kd_u = float_to_uint(kd, 0.0, KD_MAX, 12)
    t = float_to_uint(t_nm, -rng.t_max_nm, rng.t_max_nm, 12)
    buf[0] = p >> 8
    buf[1] = p & 0xFF
    buf[2] = v >> 4
    buf[3] = ((v & 0xF) << 4) | (kp_u >> 8)
    buf[4] = kp_u & 0xFF
    buf[5] = kd_u >> 4
    buf[6] = ((kd_u & 0xF) << 4) | (t >> 8)
    buf[7] = t & 0xFF


def encode_command(rng: MitRanges, p_rad: float, v_rad_s: float, kp: float, kd: float, t_nm: float) -> bytes:
    buf = bytearray(8)
    pack_command_into(buf, rng, p_rad, v_rad_s, kp, kd, t_nm)
    return bytes(buf)


_SPECIAL_FRAMES = (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, ZERO_POSITION)


def node_of(arb_id: int) -> int:
    """The motor a host → motor frame addresses: its 11-bit id is the motor id."""
    return arb_id


def is_reply(arb_id: int, master_id: int = DEFAULT_MASTER_ID) -> bool:
    """True for a motor → host frame id: every reply goes to the master id; byte 0 names the motor."""
    return arb_id == master_id


def rx_filters(motor_ids: Iterable[int], master_id: int = DEFAULT_MASTER_ID) -> list[dict[str, int | bool]]:
    """python-can filters accepting what an MIT driver receives on a bus it shares
    (drivers.bus_fanout): the replies (the master id) and echoes of its own command ids."""
    return [{"can_id": i, "can_mask": STANDARD_ID_MAX, "extended": False}
            for i in (master_id, *motor_ids)]


def torque_command_id(motor_id: int) -> int:
    """Frame id of the command frame to ``motor_id`` (the motor id itself)."""
    return motor_id


def is_torque_command(arb_id: int, data: bytes | bytearray) -> bool:
    """True for a host → motor command frame: an 11-bit id, 8 bytes, not one of the special
    frames (enter / exit motor mode, zero position). Replies go to the master id, not here."""
    return 0 <= arb_id <= STANDARD_ID_MAX and len(data) == 8 and bytes(data) not in _SPECIAL_FRAMES


def message_name(arb_id: int, data: bytes | bytearray) -> str:
    """'MIT command', or the special frame's name."""
    raw = bytes(data)
    if raw == ENTER_MOTOR_MODE:
        return "MIT enter motor mode"
    if raw == EXIT_MOTOR_MODE:
        return "MIT exit motor mode"
    if raw == ZERO_POSITION:
        return "MIT zero position"
    return "MIT command"


def decode_torque_command(arb_id: int, data: bytes | bytearray, rng: MitRanges) -> float:
    """Feed-forward motor torque τ (N·m) of a command frame; ProtocolError when it does not decode."""
    return parse_command(arb_id, data, rng).t_nm


class Command(NamedTuple):
    p_rad: float
    v_rad_s: float
    kp: float
    kd: float
    t_nm: float


def parse_command(arb_id: int, data: bytes | bytearray, rng: MitRanges) -> Command:
    """Decode a command frame (the simulated motor's side)."""
    if len(data) != 8:
        raise ProtocolError(f"MIT command frame 0x{arb_id:03X}: expected 8 data bytes, found {len(data)}")
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return Command(uint_to_float(p, -rng.p_max_rad, rng.p_max_rad, 16),
                   uint_to_float(v, -rng.v_max_rad_s, rng.v_max_rad_s, 12),
                   uint_to_float(kp, 0.0, KP_MAX, 12), uint_to_float(kd, 0.0, KD_MAX, 12),
                   uint_to_float(t, -rng.t_max_nm, rng.t_max_nm, 12))


class Reply(NamedTuple):
    motor_id: int
    p_rad: float
    v_rad_s: float
    t_nm: float
    temperature_c: int      # -40 when the reply has no temperature byte
    error: int              # MitError code, 0 when absent


def parse_reply(arb_id: int, data: bytes | bytearray | memoryview, rng: MitRanges) -> Reply:
    """Decode a motor reply; ProtocolError on a wrong length or an unknown error code."""
    n = len(data)
    if not 6 <= n <= 8:
        raise ProtocolError(f"MIT reply frame 0x{arb_id:03X}: expected 6..8 data bytes, found {n}")
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    temp = data[6] - 40 if n >= 7 else -40
    err = data[7] if n >= 8 else 0
    if err > MAX_ERROR_CODE:
        raise ProtocolError(f"MIT reply frame 0x{arb_id:03X} (motor {data[0]}): unknown error code {err}")
    return Reply(data[0], uint_to_float(p, -rng.p_max_rad, rng.p_max_rad, 16),
                 uint_to_float(v, -rng.v_max_rad_s, rng.v_max_rad_s, 12),
                 uint_to_float(t, -rng.t_max_nm, rng.t_max_nm, 12), temp, err)


def encode_reply(motor_id: int, rng: MitRanges, p_rad: float, v_rad_s: float, t_nm: float,
                 temperature_c: int = 25, error: int = 0) -> bytes:
    """An 8-byte reply (the simulated motor's side)."""
    for name, x in (("p_rad", p_rad), ("v_rad_s", v_rad_s), ("t_nm", t_nm)):
        if not math.isfinite(x):
            raise ProtocolError(f"MIT reply {name}: expected a finite number, found {x!r}")
    p = float_to_uint(p_rad, -rng.p_max_rad, rng.p_max_rad, 16)
    v = float_to_uint(v_rad_s, -rng.v_max_rad_s, rng.v_max_rad_s, 12)
    t = float_to_uint(t_nm, -rng.t_max_nm, rng.t_max_nm, 12)
    return bytes((motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF,
                  max(0, min(255, temperature_c + 40)), error))


# ------------------------------------------------------------------ driver ---
class MitDriver(CanAxesDriver):
    """CubeMars AK motors in MIT mode on one bus, torque only (kp = kd = 0, p = v = 0).

    τ_motor = clamp(sign · τ_out / gear_ratio, [−lim + 1 LSB, lim]) with
    lim = min(torque_limit_nm / gear_ratio, mit_t_max_nm): the reference truncation rounds
    down, so the decoded torque stays within ±lim (to float rounding). NaN → 0. (The 12-bit field has no
    exact zero: 0 N·m is sent as −½ LSB ≈ −4.4 mN·m at t_max 18; safe_stop therefore also
    exits motor mode.) Output angle = sign · p / gear_ratio.

    There is no heartbeat in MIT mode: the motor answers every frame, so the age of the last
    reply plays that role (fault after can.heartbeat_timeout_ms), and every reply stamps the
    axis's position and velocity receive times (the firmware faults when they are older than
    can.feedback_timeout_ms). A reply with a non-zero error code is an axis error. The reply's
    fields are fixed-point, so they always decode finite.
    """

    _LABEL = "MIT id"
    _SILENT_TEXT = "no reply"
    _LOST_TEXT = "replies lost"
    _FEEDBACK_TEXT = "reply"

    def __init__(self, bus: can.BusABC, motors: Sequence[MotorConfig], can_cfg: CanConfig, *,
                 master_id: int = DEFAULT_MASTER_ID, startup_timeout_ms: float = 2000.0,
                 startup_retry_ms: float = 200.0) -> None:
        check_motors("MitDriver", MitProtocol.name, motors)
        for m in motors:
            if m.node_id == master_id:
                raise ConfigError(f"motor {m.name!r}: node_id {m.node_id} equals the master id {master_id}")
        self.master_id = master_id
        self.ranges = tuple(MitRanges(m.mit_p_max_rad, m.mit_v_max_rad_s, m.mit_t_max_nm) for m in motors)
        self.limit_motor_nm = tuple(min(m.torque_limit_nm / m.gear_ratio, r.t_max_nm)
                                    for m, r in zip(motors, self.ranges, strict=True))
        lo = [min(-lim + r.t_lsb_nm, lim) for lim, r in zip(self.limit_motor_nm, self.ranges, strict=True)]
        msgs = [can.Message(arbitration_id=m.node_id, is_extended_id=False, dlc=8, data=bytearray(8))
                for m in motors]
        super().__init__(bus, motors, can_cfg, msgs, lo, self.limit_motor_nm,
                         startup_timeout_ms=startup_timeout_ms, startup_retry_ms=startup_retry_ms,
                         max_node_id=255)
        self.temperature_c = [-40] * len(motors)

    def _request_start(self, i: int) -> None:
        """Enter motor mode."""
        self._send(self.motors[i].node_id, ENTER_MOTOR_MODE)

    def start(self, now_ns: int) -> None:
        """Enter motor mode on every motor (non-blocking); ready when each has replied.
        MIT mode has no axis state: ``feedback[i].axis_state`` stays 0 (it holds ODrive codes)."""
        super().start(now_ns)

    @property
    def ready(self) -> bool:
        if not self._running or self._latched:
            return False
        for fb in self.feedback:  # noqa: SIM110 - a loop, not a generator: no allocation per cycle
            if fb.axis_error:
                return False
        return True

    def _handle(self, msg: can.Message | RxFrame, now_ns: int) -> None:
        if msg.is_error_frame:
            self._note_error_frame(msg)
            return
        if (msg.is_extended_id or msg.is_remote_frame
                or msg.arbitration_id != self.master_id or not msg.data):
            self.stats.unknown_frames += 1
            return
        i = self._axis_of_node[msg.data[0]]
        if i < 0:
            self.stats.unknown_frames += 1
            return
        try:
            r = parse_reply(msg.arbitration_id, msg.data, self.ranges[i])
        except ProtocolError as exc:
            self.stats.garbage_frames += 1
            self.stats.last_protocol_error = str(exc)
            return
        fb = self.feedback[i]
        k = self._out_to_motor[i]           # sign / gear_ratio: motor → output angle too
        self._store_feedback(i, r.p_rad * k, r.v_rad_s * k, now_ns)
        fb.heartbeat_rx_ns = now_ns
        fb.axis_error = r.error
        self.temperature_c[i] = r.temperature_c
        if self._started and not self._stopped:
            self._confirmed[i] = True

    def own_ids(self) -> list[int]:
        """The motors' command ids (each motor's own id)."""
        return [torque_command_id(m.node_id) for m in self.motors]

    def _pack_torque(self, i: int, torque_nm: float) -> None:
        """Command frame with kp = kd = 0, p = v = 0 and the feed-forward torque."""
        pack_command_into(self._torque_bufs[i], self.ranges[i], 0.0, 0.0, 0.0, 0.0, torque_nm)

    def _protocol_fault(self, now_ns: int) -> str:
        for i in range(self._n):
            lost = self._liveness_fault(i, now_ns)
            if lost:
                return lost
            err = self.feedback[i].axis_error
            if err:
                return f"{self._labels[i]}: motor error {err} ({MitError(err).name})"
        if not self._running and self._window_open and now_ns - self._start_ns > self._startup_timeout_ns:
            for i in range(self._n):
                if not self._confirmed[i]:
                    return (f"{self._labels[i]}: start-up: no reply to "
                            f"enter-motor-mode after {self._startup_timeout_ns / 1e6:g} ms")
        return ""

    def _stop_message(self, i: int) -> can.Message:
        """Exit motor mode."""
        return can.Message(arbitration_id=self.motors[i].node_id, is_extended_id=False, data=EXIT_MOTOR_MODE)

    def safe_stop(self) -> None:
        """Zero-torque command then exit motor mode on every motor; never raises."""
        super().safe_stop()


# ---------------------------------------------------------------- protocol ---
def ranges_of(motor: MotorConfig) -> MitRanges:
    """The encoding ranges configured for ``motor`` (``mit_p_max_rad`` ...)."""
    return MitRanges(motor.mit_p_max_rad, motor.mit_v_max_rad_s, motor.mit_t_max_nm)


class MitProtocol(MotorProtocol):
    """CubeMars AK in MIT mode (``[[motor]] protocol = "mit"``): host → motor on the motor id (8-byte
    command, 12-bit τ); every reply on the master id, byte 0 = the motor id."""

    name = "mit"
    title = "CubeMars MIT"
    short = "AK motor"
    id_label = "MIT id"

    def torque_command_id(self, node_id: int) -> int:
        return torque_command_id(node_id)

    def is_torque_command(self, arb_id: int, data: bytes | bytearray) -> bool:
        return is_torque_command(arb_id, data)

    def motor_torque_nm(self, motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> float:
        return decode_torque_command(arb_id, data, ranges_of(motor))

    def is_zero_torque(self, motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> bool:
        """The command the driver sends for zero (τ at its zero code, kp = kd = 0; 12 bits have no
        exact 0)."""
        return bytes(data) == encode_command(ranges_of(motor), 0.0, 0.0, 0.0, 0.0, 0.0)

    def zero_torque_output_nm(self, motor: MotorConfig) -> float:
        """The zero command decodes to −½ LSB: |τ_out| ≤ |sign · gear_ratio| · LSB counts as zero."""
        return abs(motor.sign * motor.gear_ratio) * ranges_of(motor).t_lsb_nm

    def frame_node(self, arb_id: int, data: bytes | bytearray, is_rx: bool) -> int | None:
        if not 0 <= arb_id <= STANDARD_ID_MAX:
            return None
        if is_reply(arb_id):
            return data[0] if data else None     # a reply names its motor in byte 0
        return node_of(arb_id)

    def is_driver_frame(self, arb_id: int, data: bytes | bytearray) -> bool:
        """A frame on a motor id (command or special frame, 8 bytes; any length for a failed send's
        bare id), or a reply (6..8 bytes) on the master id."""
        if not 0 <= arb_id <= STANDARD_ID_MAX:
            return False
        if is_reply(arb_id):
            return 6 <= len(data) <= 8
        return len(data) in (0, 8)

    def is_host_command(self, arb_id: int, data: bytes | bytearray) -> bool:
        """Every frame on a motor id is the host's (command, enter / exit motor mode, zero)."""
        return 0 <= arb_id <= STANDARD_ID_MAX and not is_reply(arb_id)

    def message_name(self, arb_id: int, data: bytes | bytearray) -> str:
        return "MIT reply" if is_reply(arb_id) else message_name(arb_id, data)

    def decode(self, motors: Sequence[MotorConfig], arb_id: int, data: bytes | bytearray,
               is_rx: bool) -> FrameDecode | None:
        """A command to one of ``motors`` or its reply to the master id; None otherwise."""
        by_id = {m.node_id: m for m in motors}
        m = by_id.get(arb_id)
        if m is not None and not is_rx and not is_reply(arb_id):
            name = message_name(arb_id, data)
            if name != "MIT command":
                return FrameDecode(name, m.node_id, m.name, {}, "")
            try:
                c = parse_command(arb_id, data, ranges_of(m))
            except ValueError as exc:
                return FrameDecode(name, m.node_id, m.name, {}, f"id 0x{arb_id:03X} {name}: {exc}")
            return FrameDecode(name, m.node_id, m.name, c._asdict(), "")
        if is_reply(arb_id) and data:
            m = by_id.get(data[0])
            if m is None:
                return None
            try:
                r = parse_reply(arb_id, data, ranges_of(m))
            except ValueError as exc:
                return FrameDecode("MIT reply", m.node_id, m.name, {}, f"id 0x{arb_id:03X} MIT reply: {exc}")
            return FrameDecode("MIT reply", m.node_id, m.name, r._asdict(), "")
        return None

    def rx_filters(self, motors: Sequence[MotorConfig]) -> list[dict[str, int | bool]]:
        return rx_filters([m.node_id for m in motors], DEFAULT_MASTER_ID)

    def kernel_filters(self, motors: Sequence[MotorConfig]) -> list[dict[str, int | bool]]:
        """Only the replies (master id) reach the socket; the motors' own command ids that the
        fan-out also routes (drivers.bus_fanout) are other senders' traffic to the kernel."""
        return rx_filters((), DEFAULT_MASTER_ID)

    def claimed_ids(self, motors: Sequence[MotorConfig]) -> set[int]:
        return {DEFAULT_MASTER_ID, *(m.node_id for m in motors)}

    def claim_text(self, motors: Sequence[MotorConfig], ids: set[int]) -> str:
        ak = next((a for a in motors if a.node_id in ids), None)
        return (f"AK motor {ak.name!r} (MIT id {ak.node_id})" if ak is not None else
                f"the MIT master id {DEFAULT_MASTER_ID} (where AK replies go)")

    def bus_streams(self, control_rate_hz: float, feedback_rate_hz: float,
                    heartbeat_rate_hz: float) -> tuple[tuple[str, float, int], ...]:
        """The motor answers every command: two 8-byte frames per motor and period."""
        return (("MIT command", control_rate_hz, len(ENTER_MOTOR_MODE)),
                ("MIT reply", control_rate_hz, REPLY_DLC))

    def limit_problems(self, motor: MotorConfig) -> list[str]:
        if motor.torque_limit_nm / motor.gear_ratio > motor.mit_t_max_nm:
            return [f"motor {motor.name!r}: torque_limit_nm / gear_ratio = "
                    f"{motor.torque_limit_nm / motor.gear_ratio:g} exceeds mit_t_max_nm = "
                    f"{motor.mit_t_max_nm:g}"]
        return []

    def make_driver(self, bus: can.BusABC, motors: Sequence[MotorConfig], can_cfg: CanConfig) -> MitDriver:
        return MitDriver(bus, motors, can_cfg)


MIT = MitProtocol()
