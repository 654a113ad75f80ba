"""Plain typed parameters of the I/O layer: a CAN bus, the CAN section, a motor, the IMU link, a log.

The drivers take these small frozen dataclasses and nothing else from above (python-can
style: a bus is opened from an interface, a channel and a bit rate, not from an application
config). :mod:`firmware_py.config` parses the TOML into them and keeps them importable under
the same names, so a config section and the spec a driver takes are one type.

Two drivers also look at a few values of the whole config (the bus-load check needs the
control rate and the role torque limits, the flight recorder the law, the telemetry ring and
a TOML snapshot); they declare what they read as the read-only protocols at the end of this
module, which the firmware's ``Config`` satisfies structurally.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Protocol

from drivers.errors import ConfigError
from drivers.schema import NAME_DOC, NAME_PATTERN, STRICT, integer, items, num, text

ROLES = ("hub", "steer")
PROTOCOLS = ("odrive", "mit")
MAX_TORQUE_NM = 1e4                  # any torque limit, N·m


# Each key below is declared once (drivers/schema.py): type, finite range or enumeration, TOML
# default, doc. The Python defaults after ``=`` are for code that builds a spec directly.
ImuUrl = Annotated[str, text("pymavlink connection: 'udpin:HOST:PORT' (udp, udpin, udpout, udpbcast, "
                             "mcast, tcp, tcpin) or a serial device '/dev/ttyUSB0[,BAUD]', 'COM3'",
                             max_length=256)]


@dataclass(frozen=True)
class ImuConfig:
    __pydantic_config__ = STRICT

    url: ImuUrl
    source_system: Annotated[int, integer(1, 255, "our MAVLink system id", default=255)]
    attitude_rate_hz: Annotated[float, num(0.0, 10000.0, "ATTITUDE stream rate requested", default=1000.0,
                                           lo_open=True)]
    accel_rate_hz: Annotated[float, num(0.0, 10000.0, "HIGHRES_IMU stream rate requested", default=1000.0,
                                        lo_open=True)]
    # above 200 ms the loop flies blind for a large part of a fall (~0.5 s): the staleness
    # protection would be off in all but name
    max_age_ms: Annotated[float, num(0.0, 200.0, "an attitude older than this -> FAULT", default=5.0,
                                     lo_open=True)]
    max_rate_rad_s: Annotated[float, num(0.0, 1000.0, "|body rate| above this is an invalid sample",
                                         default=35.0, lo_open=True)]
    max_angle_deg: Annotated[float, num(0.0, 360.0, "|angle| above this is an invalid sample",
                                        default=180.0, lo_open=True)]
    seq_gap_fault: Annotated[int, integer(1, 10000, "this many lost messages within seq_gap_window -> FAULT "
                                          "(<= seq_gap_window)", default=20)]
    # the window is a preallocated ring of this many entries
    seq_gap_window: Annotated[int, integer(1, 10000, "frames over which lost messages are counted",
                                           default=100)]
    signing_key_hex: Annotated[str, text("MAVLink2 signing secret: 64 hex characters, or '' for none",
                                         default="", pattern=r"^([0-9a-fA-F]{64})?$",
                                         pattern_doc="64 hex characters (32 bytes) or an empty string")]
    serial_baud: Annotated[int, integer(9600, 12_000_000, "UART baud rate of a serial imu.url",
                                        default=921600)]
    # the one autopilot whose attitude/IMU is used (0 = lock on to the first autopilot HEARTBEAT)
    autopilot_system: Annotated[int, integer(0, 255, "autopilot system id (0 = the first autopilot heard)",
                                             default=0)] = 0
    autopilot_component: Annotated[int, integer(0, 255, "autopilot component id (0 = any)", default=0)] = 0
    # systems besides the autopilot's own whose COMPONENT_ARM_DISARM is honoured (e.g. a GCS)
    command_systems: Annotated[tuple[Annotated[int, integer(1, 255, "system id")], ...],
                               items(0, 255, "systems besides the autopilot whose ARM_DISARM is honoured",
                                     default=())] = ()
    # age of the attitude sample itself (autopilot time stamp mapped to ours) that is a fault
    max_sample_age_ms: Annotated[float, num(0.0, 1000.0, "an attitude sampled longer ago than this "
                                            "(autopilot clock via TIMESYNC) -> FAULT", default=40.0,
                                            lo_open=True)] = 40.0
    # MAVLink bytes parsed per poll at most (the rest next cycle): bounds the step's parse work
    poll_budget_bytes: Annotated[int, integer(280, 1_048_576, "MAVLink bytes one cycle parses at most "
                                              "(the rest of a datagram waits)", default=4096)] = 4096


@dataclass(frozen=True)
class BusConfig:
    __pydantic_config__ = STRICT

    name: Annotated[str, text("bus name (what [[motor]] bus refers to)", pattern=NAME_PATTERN,
                              pattern_doc=NAME_DOC)]
    uri: Annotated[str, text("python-can 'interface:channel' (e.g. 'socketcan:can0', 'virtual:agro')",
                             pattern=r"^[^:\s]+:\S*$", max_length=256,
                             pattern_doc="'interface:channel' (e.g. 'socketcan:can0', 'virtual:agro')")]
    bitrate: Annotated[int, integer(10000, 8_000_000, "bit/s", default=1000000)]


@dataclass(frozen=True)
class CanConfig:
    __pydantic_config__ = STRICT

    load_ceiling_pct: Annotated[float, num(1.0, 100.0, "worst-case load allowed on any bus or UART, %",
                                           default=70.0)]
    feedback_rate_hz: Annotated[float, num(0.0, 1000.0, "encoder estimate rate", default=100.0,
                                           lo_open=True)]
    # up to 10 s: an emulated bus delivers feedback in bursts seconds apart
    heartbeat_timeout_ms: Annotated[float, num(0.0, 10000.0, "no heartbeat for this long -> FAULT "
                                               "(>= 2.5 heartbeat periods)", default=50.0, lo_open=True)]
    buses: Annotated[tuple[BusConfig, ...], items(1, 16, "[[can.bus]] tables", alias="bus")]
    heartbeat_rate_hz: Annotated[float, num(0.0, 1000.0, "heartbeat rate the drivers are set to send "
                                            "(default: can.feedback_rate_hz)", lo_open=True,
                                            default=lambda d: d.get("feedback_rate_hz", 100.0))]
    # a feedback value (position, velocity) older than this is a fault of its axis (firmware step)
    feedback_timeout_ms: Annotated[float, num(0.0, 1000.0, "a position/velocity older than this -> FAULT "
                                              "(>= 2.5 feedback periods; default 3 periods)", lo_open=True,
                                              default=lambda d: 3000.0 / d.get("feedback_rate_hz", 100.0))]

    def bus(self, name: str) -> BusConfig:
        for b in self.buses:
            if b.name == name:
                return b
        raise ConfigError(f"no CAN bus named {name!r} (have: {', '.join(b.name for b in self.buses)})")


@dataclass(frozen=True)
class MotorConfig:
    """One actuator: output torque = sign · gear_ratio · motor torque."""

    __pydantic_config__ = STRICT

    name: Annotated[str, text("motor name (unique)", pattern=NAME_PATTERN, pattern_doc=NAME_DOC)]
    role: Annotated[str, text("hub wheel or steering joint", choices=ROLES)]
    index: Annotated[int, integer(1, 4, "wheel module 1..4")]
    bus: Annotated[str, text("name of its [[can.bus]]", pattern=NAME_PATTERN, pattern_doc=NAME_DOC)]
    protocol: Annotated[str, text("motor controller protocol", choices=PROTOCOLS, default="odrive")]
    node_id: Annotated[int, integer(0, 63, "CAN node id")]
    sign: Annotated[int, integer(-1, 1, "output direction", choices=(-1, 1), default=1)]
    gear_ratio: Annotated[float, num(1e-3, 1e3, "output / motor; the motor-side limit (output limit / gear) "
                                     "must fit the ODrive frames' float32", default=1.0)]
    torque_constant_nm_per_a: Annotated[float, num(1e-6, 100.0, "N·m/A", default=0.083)]
    torque_limit_nm: Annotated[float, num(0.0, MAX_TORQUE_NM, "output torque limit", lo_open=True)]
    # protocol = "mit" only (CubeMars AK): the motor's own encoding ranges (AK80-9 defaults); a range
    # beyond 1e3 leaves no resolution in the 12/16-bit fields
    mit_p_max_rad: Annotated[float, num(0.0, 1000.0, "MIT position range ±", default=12.5,
                                        lo_open=True)] = 12.5
    mit_v_max_rad_s: Annotated[float, num(0.0, 1000.0, "MIT velocity range ±", default=50.0,
                                          lo_open=True)] = 50.0
    mit_t_max_nm: Annotated[float, num(0.0, MAX_TORQUE_NM, "MIT torque range ±", default=18.0,
                                       lo_open=True)] = 18.0


@dataclass(frozen=True)
class LogConfig:
    __pydantic_config__ = STRICT

    dir: Annotated[str, text("flight log root directory", default="flights")]
    max_flight_bytes: Annotated[int, integer(1_000_000, 1_000_000_000_000, "per-flight cap; recording stops "
                                             "(with a warning) beyond it", default=200_000_000)]
    keep_flights: Annotated[int, integer(1, 100000, "rotation: oldest flights beyond this are deleted",
                                         default=20)]


# ------------------------------------------- what two drivers read of the whole config ---
class _ControlRate(Protocol):
    @property
    def rate_hz(self) -> float: ...


class _RoleLimits(Protocol):
    @property
    def hub_torque_limit_nm(self) -> float: ...
    @property
    def steer_torque_limit_nm(self) -> float: ...


class LoadInputs(Protocol):
    """What :mod:`drivers.busload` reads: the CAN and IMU sections, the motors, the control rate
    and the role torque limits (``robot.hub_torque_limit_nm`` / ``steer_torque_limit_nm``)."""

    @property
    def can(self) -> CanConfig: ...
    @property
    def imu(self) -> ImuConfig: ...
    @property
    def motors(self) -> tuple[MotorConfig, ...]: ...
    @property
    def control(self) -> _ControlRate: ...
    @property
    def robot(self) -> _RoleLimits: ...


class _Law(Protocol):
    @property
    def law(self) -> str: ...


class _TelemetryRing(Protocol):
    @property
    def telemetry_ring(self) -> int: ...


class RecordedConfig(Protocol):
    """What :class:`drivers.flightlog.FlightRecorder` stores about the config it records under:
    its source, the law, the telemetry ring size and a TOML-shaped snapshot (None when the
    config cannot be reproduced from one)."""

    @property
    def source(self) -> str: ...
    @property
    def control(self) -> _Law: ...
    @property
    def loop(self) -> _TelemetryRing: ...
    @property
    def log(self) -> LogConfig: ...

    def snapshot(self) -> dict[str, Any] | None: ...
