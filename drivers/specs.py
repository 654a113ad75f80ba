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
from typing import Any, Protocol

from drivers.errors import ConfigError


@dataclass(frozen=True)
class ImuConfig:
    url: str
    source_system: int
    attitude_rate_hz: float
    accel_rate_hz: float
    max_age_ms: float
    max_rate_rad_s: float
    max_angle_deg: float
    seq_gap_fault: int
    seq_gap_window: int
    signing_key_hex: str
    serial_baud: int
    # the one autopilot whose attitude/IMU is used (0 = lock on to the first autopilot HEARTBEAT)
    autopilot_system: int = 0
    autopilot_component: int = 0
    # systems besides the autopilot's own whose COMPONENT_ARM_DISARM is honoured (e.g. a GCS)
    command_systems: tuple[int, ...] = ()
    # age of the attitude sample itself (autopilot time stamp mapped to ours) that is a fault
    max_sample_age_ms: float = 40.0
    # MAVLink bytes parsed per poll at most (the rest next cycle): bounds the step's parse work
    poll_budget_bytes: int = 4096


@dataclass(frozen=True)
class BusConfig:
    name: str
    uri: str
    bitrate: int


@dataclass(frozen=True)
class CanConfig:
    load_ceiling_pct: float
    feedback_rate_hz: float
    heartbeat_timeout_ms: float
    buses: tuple[BusConfig, ...]
    heartbeat_rate_hz: float = 100.0   # what the drivers are set to send (ODrive's factory default: 10)

    def bus(self, name: str) -> BusConfig:
        for b in self.buses:
            if b.name == name:
                return b
        raise ConfigError(f"no CAN bus named {name!r} (have: {', '.join(b.name for b in self.buses)})")


@dataclass(frozen=True)
class MotorConfig:
    """One actuator: output torque = sign · gear_ratio · motor torque."""

    name: str
    role: str
    index: int
    bus: str
    protocol: str
    node_id: int
    sign: int
    gear_ratio: float
    torque_constant_nm_per_a: float
    torque_limit_nm: float
    # protocol = "mit" only (CubeMars AK): the motor's own encoding ranges (AK80-9 defaults)
    mit_p_max_rad: float = 12.5
    mit_v_max_rad_s: float = 50.0
    mit_t_max_nm: float = 18.0


@dataclass(frozen=True)
class LogConfig:
    dir: str
    max_flight_bytes: int
    keep_flights: int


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
