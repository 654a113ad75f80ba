"""HIL scenarios: data files ``hil/scenarios/*.toml`` → validated :class:`Scenario` objects.

A scenario is one throw of the simulated robot: the initial attitude and rates, the throw
(release, height, upward speed), which real-robot effects the plant has
(:class:`hil.robot.body.RobotFeatures`), IMU imperfections, fault injections, and the outcome the
firmware must achieve. Every error names the file, the key, what was expected and the value::

    hil/scenarios/paper.toml: expect.outcome: expected one of 'lands_upright', ..., found 'land'

File layout (all keys except ``description`` and ``[expect] outcome`` have defaults)::

    description = "..."
    duration_s = 1.2            # run length; default: impact + 0.05 s
    [throw]   x0_deg, rates0_rad_s, release_s, height_m, vz0_m_s, impact_s
    [robot]   dynamics ("paper"|"rigid"), wheel_momentum, speed_limit, lag_ms, steering_dynamics,
              module_inertia_kgm2, inertia_scale, substeps
    [imu]     noise_attitude_deg, noise_rate_rad_s, noise_accel_m_s2, bias_rate_rad_s (3),
              latency_ms, rate_hz (the autopilot's rate until SET_MESSAGE_INTERVAL is honoured),
              clock_drift_ppm, heartbeat_rate_hz, system_id, ignore_message_interval,
              foreign_system (a second MAVLink system, 0 = none), foreign_mirror,
              duplicate_prob, reorder_prob, interval_ignore_ms / interval_apply_delay_ms (a slow
              autopilot: SET_MESSAGE_INTERVAL dropped until / honoured this late), timesync (the
              autopilot answers TIMESYNC, default true), serial (the link is a byte stream, not
              datagrams), backlog_ms (frames already buffered on the link when the firmware starts)
    [firmware] wheel_speed_limit_rad_s (overrides robot.wheel_speed_limit_rad_s of the config),
              steering ("fixed"|"reconfig": control.steering.mode), steering_choose ("release"|
              "continuous": control.steering.choose), body_box (control.body_box),
              heartbeat_rate_hz, heartbeat_timeout_ms (can.*), estimator ("none"|"kalman":
              control.estimator.kind — the latency compensation lives in the filter)
    [can_peers] what the simulated motor drivers do (outside peers' behaviour):
              heartbeat_rate_hz (default: the config's can.heartbeat_rate_hz; an ODrive out of
              the box sends 10), absolute_encoders (false: positions relative to power-up, 0 rad
              at start, like an ODrive without absolute encoder)
    [expect]  outcome = "lands_upright" | "rides_through" | "fault_zero_torque" | "never_flies"
              | "never_arms"
              settle_deg ("5"|"2"|"1"|"0.5"), within_ms (settle deadline after release),
              upright_deg (|roll|, |pitch| at impact), detect_ms (fault → FAULT deadline),
              reason_contains (never_flies: text the fault or arm refusal must contain),
              settle_axes ("all": roll, pitch and yaw settle, default; "tilt": roll and pitch only)
    [[fault]] kind = imu_dropout | imu_nan | imu_latency | heartbeat_loss | driver_error |
              can_drop | can_flood | bus_off | can_datagram | encoder_stop | nan_position |
              nan_velocity | imu_garbage; at_ms (after release), duration_ms, motor, bus, probability,
              latency_ms, frames_per_ms, error, bytes (imu_garbage: one random datagram of this many
              bytes per ms while active)

Outcomes:
- ``lands_upright``: no FAULT; at impact |roll|, |pitch| ≤ upright_deg; the attitude error settles
  inside ``settle_deg`` within ``within_ms`` of release.
- ``rides_through``: the same, with faults injected that the firmware must tolerate.
- ``fault_zero_torque``: FAULT within ``detect_ms`` of the first injection, and no non-zero torque
  frame from the firmware later than one control period after entering FAULT.
- ``never_flies``: the firmware never reaches AIRBORNE and never puts a non-zero torque frame on
  a bus; its fault (or its refusal to arm) names the cause (``reason_contains``).
- ``never_arms``: the firmware (asked to arm at start) never leaves IDLE for ARMED/AIRBORNE and no
  non-zero torque frame is ever sent (no usable attitude stream).

``can_datagram``: ``frames_per_ms`` datagrams per ms that are not CAN frames arrive at the
firmware's bus (its ``recv`` raises, as python-can's udp_multicast backend does for them).

``encoder_stop``: the motor's encoder estimates stop while its heartbeats go on (an AK motor in
MIT mode has no separate feedback frame: its replies stop). ``nan_position`` /
``nan_velocity``: the motor's encoder estimates carry NaN position / velocity (ODrive only:
an MIT reply is fixed-point and cannot carry NaN, so the scenario refuses an MIT motor).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from firmware_py.config import STEERING_CHOICES, STEERING_MODES, Config, read_toml, revalidated
from firmware_py.errors import ConfigError
from hil.metrics import SETTLE_THRESHOLDS_DEG
from hil.robot.body import RobotFeatures, Throw

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
OUTCOMES = ("lands_upright", "rides_through", "fault_zero_torque", "never_flies", "never_arms")
FAULT_KINDS = ("imu_dropout", "imu_nan", "imu_latency", "heartbeat_loss", "driver_error", "can_drop",
               "can_flood", "bus_off", "can_datagram", "encoder_stop", "nan_position", "nan_velocity",
               "imu_garbage")
_MOTOR_FAULTS = ("heartbeat_loss", "driver_error", "encoder_stop", "nan_position", "nan_velocity")
MOTOR_FAULT_KINDS = _MOTOR_FAULTS      # faults of one motor (``motor = NAME``), injected by hil.runners.rig
_BUS_FAULTS = ("can_drop", "can_flood", "bus_off", "can_datagram")
_RATE_FAULTS = ("can_flood", "can_datagram")


# ------------------------------------------------- the scenario reader ---
class _Table:
    """A TOML table with its dotted path, so every error can name the key."""

    def __init__(self, data: Mapping[str, Any], path: str, source: str) -> None:
        self.data = data
        self.path = path
        self.source = source
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str, expected: str, found: object) -> ConfigError:
        return ConfigError(f"{self.source}: {self._key(key)}: expected {expected}, found {found!r}")

    def _raw(self, key: str, default: Any) -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is _REQUIRED:
            raise ConfigError(f"{self.source}: {self._key(key)}: missing required key")
        return default

    def table(self, key: str, required: bool = True) -> _Table:
        raw = self._raw(key, _REQUIRED if required else {})
        if not isinstance(raw, Mapping):
            raise self.fail(key, "a table", raw)
        return _Table(raw, self._key(key), self.source)

    def tables(self, key: str) -> list[_Table]:
        raw = self._raw(key, _REQUIRED)
        if not isinstance(raw, list) or not all(isinstance(t, Mapping) for t in raw):
            raise self.fail(key, "an array of tables ([[...]])", raw)
        return [_Table(t, f"{self._key(key)}[{i}]", self.source) for i, t in enumerate(raw)]

    def number(self, key: str, default: Any = None, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> float:
        raw = self._raw(key, _REQUIRED if default is None else default)
        return _check_number(raw, lambda e, v: self.fail(key, e, v), lo, hi, lo_open)

    def integer(self, key: str, default: Any = None, lo: int | None = None, hi: int | None = None) -> int:
        raw = self._raw(key, _REQUIRED if default is None else default)
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise self.fail(key, "an integer", raw)
        if (lo is not None and raw < lo) or (hi is not None and raw > hi):
            raise self.fail(key, f"an integer in [{lo}, {hi}]", raw)
        return raw

    def boolean(self, key: str, default: Any = None) -> bool:
        raw = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(raw, bool):
            raise self.fail(key, "true or false", raw)
        return raw

    def string(self, key: str, default: Any = None, choices: Sequence[str] | None = None) -> str:
        raw = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(raw, str):
            raise self.fail(key, "a string", raw)
        if choices is not None and raw not in choices:
            raise self.fail(key, "one of " + ", ".join(repr(c) for c in choices), raw)
        return raw

    def vector(self, key: str, n: int, default: Any = None, lo: float | None = None,
               hi: float | None = None, lo_open: bool = False) -> tuple[float, ...]:
        raw = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(raw, list) or len(raw) != n:
            raise self.fail(key, f"a list of {n} numbers", raw)
        return tuple(
            _check_number(v, lambda e, x, i=i: self.fail(f"{key}[{i}]", e, x), lo, hi, lo_open)
            for i, v in enumerate(raw)
        )

    def int_list(self, key: str, default: Any = None) -> tuple[int, ...]:
        raw = self._raw(key, _REQUIRED if default is None else default)
        if not isinstance(raw, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in raw):
            raise self.fail(key, "a list of integers", raw)
        return tuple(raw)

    def reject_unknown(self) -> None:
        """A typo'd key must not silently fall back to a default."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(f"{self.source}: {self._key(unknown[0])}: unknown key "
                              f"(known: {', '.join(sorted(self.used))})")


_REQUIRED = object()


def _check_number(raw: Any, fail: Any, lo: float | None, hi: float | None, lo_open: bool) -> float:
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise fail("a number", raw)
    value = float(raw)
    if not math.isfinite(value):
        raise fail("a finite number", raw)
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise fail(f"a number {'>' if lo_open else '>='} {lo:g}", raw)
    if hi is not None and value > hi:
        raise fail(f"a number <= {hi:g}", raw)
    return value


@dataclass(frozen=True)
class ImuEffects:
    """Sensor imperfections the IMU simulator applies (0 = ideal)."""

    noise_attitude_deg: float = 0.0
    noise_rate_rad_s: float = 0.0
    noise_accel_m_s2: float = 0.0
    bias_rate_rad_s: tuple[float, ...] = (0.0, 0.0, 0.0)
    latency_ms: float = 0.0
    rate_hz: float = 1000.0
    clock_drift_ppm: float = 0.0
    heartbeat_rate_hz: float = 1.0
    system_id: int = 1
    ignore_message_interval: bool = False
    foreign_system: int = 0
    foreign_mirror: bool = True
    duplicate_prob: float = 0.0
    reorder_prob: float = 0.0
    interval_ignore_ms: float = 0.0
    interval_apply_delay_ms: float = 0.0
    timesync: bool = True
    serial: bool = False
    backlog_ms: float = 0.0

    @property
    def ideal(self) -> bool:
        return (self.noise_attitude_deg == 0.0 and self.noise_rate_rad_s == 0.0
                and self.noise_accel_m_s2 == 0.0 and not any(self.bias_rate_rad_s)
                and self.latency_ms == 0.0)


@dataclass(frozen=True)
class Fault:
    """One injected fault; times in ms after release (``duration_ms`` 0 = until the end)."""

    kind: str
    at_ms: float
    duration_ms: float = 0.0
    motor: str = ""
    bus: str = ""
    probability: float = 0.0
    latency_ms: float = 0.0
    frames_per_ms: int = 0
    error: int = 0
    bytes: int = 0

    def active(self, t_after_release_ms: float) -> bool:
        if t_after_release_ms < self.at_ms:
            return False
        return self.duration_ms == 0.0 or t_after_release_ms < self.at_ms + self.duration_ms


SETTLE_AXES = ("all", "tilt")      # which attitude errors [expect] settle_deg / within_ms judge


@dataclass(frozen=True)
class Expectation:
    outcome: str
    settle_deg: str = "1"
    within_ms: float = 400.0
    upright_deg: float = 5.0
    detect_ms: float = 60.0
    reason_contains: str = ""
    settle_axes: str = "all"        # "all": roll, pitch, yaw; "tilt": roll and pitch only

    def describe(self) -> str:
        if self.outcome == "fault_zero_torque":
            return f"FAULT within {self.detect_ms:g} ms, zero torque within one period"
        if self.outcome == "never_flies":
            return f"never airborne, no torque frame, reason names {self.reason_contains!r}"
        if self.outcome == "never_arms":
            return "never arms, zero torque throughout (no usable autopilot attitude)"
        verb = "rides through, lands" if self.outcome == "rides_through" else "lands"
        axes = " (roll, pitch)" if self.settle_axes == "tilt" else ""
        return (f"{verb} upright (|roll|,|pitch| <= {self.upright_deg:g} deg at impact), "
                f"inside {self.settle_deg} deg{axes} within {self.within_ms:g} ms")


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    x0_deg: tuple[float, ...]
    rates0_rad_s: tuple[float, ...]
    throw: Throw
    robot: RobotFeatures
    imu: ImuEffects
    expect: Expectation
    faults: tuple[Fault, ...] = field(default=())
    duration_s: float = 0.0
    source: str = ""
    firmware_wheel_speed_limit_rad_s: float = 0.0   # [firmware] override, 0 = the config's
    firmware_steering: str = ""                     # [firmware] steering override, "" = the config's
    firmware_steering_choose: str = ""              # [firmware] steering_choose override
    firmware_body_box: bool | None = None           # [firmware] body_box override
    firmware_estimator: str = ""                    # [firmware] control.estimator.kind override
    firmware_heartbeat_rate_hz: float = 0.0         # [firmware] can.heartbeat_rate_hz override, 0 = config's
    firmware_heartbeat_timeout_ms: float = 0.0      # [firmware] can.heartbeat_timeout_ms override
    peer_heartbeat_rate_hz: float = 0.0             # [can_peers] what the sims send, 0 = firmware's config
    peer_absolute_encoders: bool = True             # [can_peers] false: positions relative to power-up

    def firmware_config(self, cfg: Config) -> Config:
        """The firmware's config for this scenario (the ``[firmware]`` overrides applied)."""
        if self.firmware_wheel_speed_limit_rad_s > 0.0:
            cfg = replace(cfg, robot=replace(cfg.robot,
                                             wheel_speed_limit_rad_s=self.firmware_wheel_speed_limit_rad_s))
        c = cfg.control
        st = replace(c.steering, mode=self.firmware_steering or c.steering.mode,
                     choose=self.firmware_steering_choose or c.steering.choose)
        box = c.body_box if self.firmware_body_box is None else self.firmware_body_box
        est = replace(c.estimator, kind=self.firmware_estimator or c.estimator.kind)
        if st != c.steering or box != c.body_box or est != c.estimator:
            cfg = replace(cfg, control=replace(c, steering=st, body_box=box, estimator=est))
        if self.firmware_heartbeat_rate_hz > 0.0 or self.firmware_heartbeat_timeout_ms > 0.0:
            cfg = replace(cfg, can=replace(
                cfg.can, heartbeat_rate_hz=self.firmware_heartbeat_rate_hz or cfg.can.heartbeat_rate_hz,
                heartbeat_timeout_ms=self.firmware_heartbeat_timeout_ms or cfg.can.heartbeat_timeout_ms))
        return revalidated(cfg)         # an override is held to the config's schema too

    @property
    def run_s(self) -> float:
        """Run length: ``duration_s`` or impact + 50 ms."""
        return self.duration_s if self.duration_s > 0 else self.throw.impact_time_s + 0.05


def parse_scenario(data: dict[str, object], name: str, source: str = "<scenario>",
                   motor_names: tuple[str, ...] = (), bus_names: tuple[str, ...] = ()) -> Scenario:
    """Validate one scenario document; ``motor_names``/``bus_names`` (from the config) check references."""
    root = _Table(data, "", source)
    description = root.string("description")
    duration_s = root.number("duration_s", default=0.0, lo=0.0, hi=60.0)

    t = root.table("throw", required=False)
    throw = Throw(release_s=t.number("release_s", default=0.05, lo=0.0, hi=10.0),
                  height_m=t.number("height_m", default=0.85, lo=0.0, lo_open=True, hi=100.0),
                  vz0_m_s=t.number("vz0_m_s", default=0.0, lo=-20.0, hi=20.0),
                  impact_s=t.number("impact_s", default=0.03, lo=0.001, hi=1.0))
    x0 = t.vector("x0_deg", 3, default=[-22.5, 22.5, 0.0], lo=-180.0, hi=180.0)
    rates0 = t.vector("rates0_rad_s", 3, default=[0.0, 0.0, 0.0], lo=-30.0, hi=30.0)
    t.reject_unknown()

    r = root.table("robot", required=False)
    robot = RobotFeatures(
        dynamics=r.string("dynamics", default="paper", choices=("paper", "rigid")),
        wheel_momentum=r.boolean("wheel_momentum", default=False),
        speed_limit=r.boolean("speed_limit", default=False),
        wheel_speed_limit_rad_s=r.number("wheel_speed_limit_rad_s", default=0.0, lo=0.0),
        lag_s=r.number("lag_ms", default=0.0, lo=0.0, hi=100.0) / 1e3,
        steering_dynamics=r.boolean("steering_dynamics", default=False),
        module_inertia_kgm2=r.number("module_inertia_kgm2", default=0.02, lo=0.0, lo_open=True, hi=1.0),
        inertia_scale=r.number("inertia_scale", default=1.0, lo=0.1, hi=10.0),
        substeps=r.integer("substeps", default=10, lo=1, hi=100),
    )
    r.reject_unknown()

    m = root.table("imu", required=False)
    imu = ImuEffects(
        noise_attitude_deg=m.number("noise_attitude_deg", default=0.0, lo=0.0, hi=10.0),
        noise_rate_rad_s=m.number("noise_rate_rad_s", default=0.0, lo=0.0, hi=10.0),
        noise_accel_m_s2=m.number("noise_accel_m_s2", default=0.0, lo=0.0, hi=50.0),
        bias_rate_rad_s=m.vector("bias_rate_rad_s", 3, default=[0.0, 0.0, 0.0], lo=-1.0, hi=1.0),
        latency_ms=m.number("latency_ms", default=0.0, lo=0.0, hi=100.0),
        rate_hz=m.number("rate_hz", default=1000.0, lo=10.0, hi=10000.0),
        clock_drift_ppm=m.number("clock_drift_ppm", default=0.0, lo=-1000.0, hi=1000.0),
        heartbeat_rate_hz=m.number("heartbeat_rate_hz", default=1.0, lo=0.0, hi=100.0),
        system_id=m.integer("system_id", default=1, lo=1, hi=255),
        ignore_message_interval=m.boolean("ignore_message_interval", default=False),
        foreign_system=m.integer("foreign_system", default=0, lo=0, hi=255),
        foreign_mirror=m.boolean("foreign_mirror", default=True),
        duplicate_prob=m.number("duplicate_prob", default=0.0, lo=0.0, hi=1.0),
        reorder_prob=m.number("reorder_prob", default=0.0, lo=0.0, hi=1.0),
        interval_ignore_ms=m.number("interval_ignore_ms", default=0.0, lo=0.0, hi=10000.0),
        interval_apply_delay_ms=m.number("interval_apply_delay_ms", default=0.0, lo=0.0, hi=10000.0),
        timesync=m.boolean("timesync", default=True),
        serial=m.boolean("serial", default=False),
        backlog_ms=m.number("backlog_ms", default=0.0, lo=0.0, hi=5000.0),
    )
    m.reject_unknown()

    fw = root.table("firmware", required=False)
    fw_speed = fw.number("wheel_speed_limit_rad_s", default=0.0, lo=0.0)
    fw_steering = fw.string("steering", default="", choices=("", *STEERING_MODES))
    fw_choose = fw.string("steering_choose", default="", choices=("", *STEERING_CHOICES))
    fw_box = fw.boolean("body_box") if "body_box" in fw.data else None
    fw_est = fw.string("estimator", default="", choices=("", "none", "kalman"))
    fw_hb_hz = fw.number("heartbeat_rate_hz", default=0.0, lo=0.0, hi=1000.0)
    fw_hb_ms = fw.number("heartbeat_timeout_ms", default=0.0, lo=0.0)
    fw.reject_unknown()

    cp = root.table("can_peers", required=False)
    peer_hb_hz = cp.number("heartbeat_rate_hz", default=0.0, lo=0.0, hi=1000.0)
    peer_abs = cp.boolean("absolute_encoders", default=True)
    cp.reject_unknown()

    e = root.table("expect")
    expect = Expectation(
        outcome=e.string("outcome", choices=OUTCOMES),
        settle_deg=e.string("settle_deg", default="1", choices=SETTLE_THRESHOLDS_DEG),
        within_ms=e.number("within_ms", default=400.0, lo=0.0, lo_open=True),
        upright_deg=e.number("upright_deg", default=5.0, lo=0.0, lo_open=True, hi=90.0),
        detect_ms=e.number("detect_ms", default=60.0, lo=0.0, lo_open=True),
        reason_contains=e.string("reason_contains", default=""),
        settle_axes=e.string("settle_axes", default="all", choices=SETTLE_AXES),
    )
    e.reject_unknown()

    faults = []
    if "fault" in data:
        for ft in root.tables("fault"):
            kind = ft.string("kind", choices=FAULT_KINDS)
            f = Fault(
                kind=kind,
                at_ms=ft.number("at_ms", lo=0.0),
                duration_ms=ft.number("duration_ms", default=0.0, lo=0.0),
                motor=ft.string("motor", default="") if kind in _MOTOR_FAULTS else "",
                bus=ft.string("bus", default="") if kind in _BUS_FAULTS else "",
                probability=ft.number("probability", default=0.0, lo=0.0, hi=1.0) if kind == "can_drop"
                else 0.0,
                latency_ms=ft.number("latency_ms", default=0.0, lo=0.0, hi=1000.0) if kind == "imu_latency"
                else 0.0,
                frames_per_ms=ft.integer("frames_per_ms", default=0, lo=0, hi=1000) if kind in _RATE_FAULTS
                else 0,
                error=ft.integer("error", default=0x20, lo=1, hi=0xFFFFFFFF) if kind == "driver_error" else 0,
                bytes=ft.integer("bytes", lo=1, hi=65507) if kind == "imu_garbage" else 0,
            )
            if kind in _MOTOR_FAULTS:
                if not f.motor:
                    raise ft.fail("motor", "the name of a configured motor", f.motor)
                if motor_names and f.motor not in motor_names:
                    raise ft.fail("motor", "one of " + ", ".join(repr(n) for n in motor_names), f.motor)
            if kind in _BUS_FAULTS and bus_names and f.bus not in (*bus_names, "all"):
                raise ft.fail("bus", "one of " + ", ".join(repr(n) for n in (*bus_names, "all")), f.bus)
            if kind == "can_drop" and f.probability <= 0.0:
                raise ft.fail("probability", "a number in (0, 1]", f.probability)
            if kind in _RATE_FAULTS and f.frames_per_ms <= 0:
                raise ft.fail("frames_per_ms", "an integer in [1, 1000]", f.frames_per_ms)
            if kind == "imu_latency" and f.latency_ms <= 0.0:
                raise ft.fail("latency_ms", "a number in (0, 1000]", f.latency_ms)
            ft.reject_unknown()
            faults.append(f)
    root.reject_unknown()
    if expect.outcome == "fault_zero_torque" and not faults:
        raise e.fail("outcome", "a [[fault]] to detect for 'fault_zero_torque'", expect.outcome)
    if expect.outcome == "never_flies" and not expect.reason_contains:
        raise e.fail("reason_contains", "the text the fault or arm refusal must name for 'never_flies'", "")
    return Scenario(name=name, description=description, x0_deg=x0, rates0_rad_s=rates0, throw=throw,
                    robot=robot, imu=imu, expect=expect, faults=tuple(faults), duration_s=duration_s,
                    source=source, firmware_wheel_speed_limit_rad_s=fw_speed, firmware_steering=fw_steering,
                    firmware_steering_choose=fw_choose, firmware_body_box=fw_box, firmware_estimator=fw_est,
                    firmware_heartbeat_rate_hz=fw_hb_hz, firmware_heartbeat_timeout_ms=fw_hb_ms,
                    peer_heartbeat_rate_hz=peer_hb_hz, peer_absolute_encoders=peer_abs)


def scenario_path(name: str, directory: Path = SCENARIO_DIR) -> Path:
    return directory / f"{name}.toml"


def list_scenarios(directory: Path = SCENARIO_DIR) -> list[str]:
    """Scenario names (file stems), sorted."""
    return sorted(p.stem for p in directory.glob("*.toml"))


def load_scenario(name_or_path: str, directory: Path = SCENARIO_DIR, motor_names: tuple[str, ...] = (),
                  bus_names: tuple[str, ...] = ()) -> Scenario:
    """Load a scenario by name (``hil/scenarios/NAME.toml``) or by a path to a ``.toml`` file."""
    p = Path(name_or_path)
    if p.suffix != ".toml":
        p = scenario_path(name_or_path, directory)
        if not p.exists():
            known = ", ".join(list_scenarios(directory))
            raise ConfigError(f"scenario: expected one of {known}, found {name_or_path!r}")
    return parse_scenario(read_toml(p, "scenario"), p.stem, str(p), motor_names, bus_names)
