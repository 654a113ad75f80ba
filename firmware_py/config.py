"""The config: ``config/agro.toml`` into frozen dataclasses, and back.

Every error is a :class:`ConfigError` with one line naming the key (dotted path),
what was expected and the value found, e.g.::

    config/agro.toml: robot.J_B_kgm2[1]: expected a number > 0, found -0.94

All three representations and the conversions between them live here:

    TOML text --read_toml / tomllib--> dict --parse_config--> Config      (load_config: both)
    Config --config_snapshot--> dict --config_to_toml--> TOML text

The dict is TOML-shaped (what ``tomllib`` returns; also what a flight log stores in
``meta.json``), and ``parse_config(tomllib.loads(config_to_toml(config_snapshot(c)))) == c``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.protocols import shared_bus_conflict
from drivers.specs import BusConfig, CanConfig, ImuConfig, LogConfig, MotorConfig
from firmware_py.errors import ConfigError
from firmware_py.feedback import conditioning_of_spread

# ImuConfig, BusConfig, CanConfig, MotorConfig and LogConfig are the drivers' own specs
# (drivers/specs.py); this module parses the TOML into them and callers import them from here.

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "agro.toml"

LAW_NAMES = ("pd", "fl", "bs", "abs", "mintime", "sbs")
ARITHMETICS = ("float", "fixed")
PROTOCOLS = ("odrive", "mit")

# Magnitudes no robot has: a value outside these ranges is a typo (a missing decimal point, a unit
# mix-up), refused with the range named.
MAX_TORQUE_NM = 1e4                  # any torque limit, N·m
INERTIA_RANGE_KGM2 = (1e-4, 1e3)     # body and wheel inertias, kg·m²
MAX_ADAPT_GAIN = 1e6                 # backstepping gamma and sigma (both > 0)
MIN_TORQUE_CONSTANT_NM_PER_A = 1e-6
# Gearboxes from 1:1000 to 1000:1; outside, the motor-side torque limit (output limit / gear) leaves
# float32, which carries it in the ODrive frames.
GEAR_RATIO_RANGE = (1e-3, 1e3)
# Below 100 Hz the discretised laws diverge (the gains are continuous-time); above 10 kHz no
# CAN bus carries the command frames.
RATE_HZ_RANGE = (100.0, 10000.0)
# pymavlink's mavlink_connection schemes; anything else with a ':' would be taken for a serial device.
MAVLINK_URL_SCHEMES = ("udp", "udpin", "udpout", "udpbcast", "mcast", "tcp", "tcpin")
ROLES = ("hub", "steer")
HEARTBEAT_PERIODS_MIN = 2.5    # can.heartbeat_timeout_ms >= this many periods of can.heartbeat_rate_hz


# ---------------------------------------------------------------- readers ---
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


# ------------------------------------------------------------ dataclasses ---
@dataclass(frozen=True)
class RobotParams:
    """Rigid-body and actuator parameters (paper Sec. II and V)."""

    steer_deg: tuple[float, ...]      # (δ1, δ2)
    J_B_kgm2: tuple[float, ...]       # body inertia about x, y, z
    J_W_kgm2: tuple[float, ...]       # one wheel's inertia about its x, y (spin), z
    J_mW_kgm2: tuple[float, ...]      # inertia reflected by the wheel masses
    body_torque_limit_nm: float
    hub_torque_limit_nm: float
    steer_torque_limit_nm: float
    wheel_speed_limit_rad_s: float
    steer_min_deg: float
    steer_max_deg: float
    steer_slew_deg_s: float
    # measured steering angles whose allocator conditioning (firmware_py/feedback.py) is below this
    # refuse arming / fault in flight
    min_allocation_conditioning: float = 0.1


@dataclass(frozen=True)
class PDGains:
    """u = J1 ⊙ (k_d ė1 + k_p e1) (+ FL terms)."""

    kp: float
    kd: float


@dataclass(frozen=True)
class BacksteppingGains:
    """Gains of the (adaptive) backstepping law, scalar times identity (paper Sec. IV)."""

    k1: float
    k2: float
    gamma: float
    lambda_: float
    sigma: float
    l_hat_limit_rad_s2: float = 50.0


@dataclass(frozen=True)
class MintimeConfig:
    """Minimum-time feedforward + backstepping feedback ([control.mintime], firmware_py/control/mintime.py).

    The plan accelerates at ``accel_fraction`` of the body-torque limit so the feedback keeps the rest;
    it is replanned when |x − x_d| > ``replan_deg`` or |ẋ − ẋ_d| > ``replan_rad_s`` on any axis.
    ``limit_wheel_speed`` caps the planned body rates so the hub wheels stay below
    ``robot.wheel_speed_limit_rad_s`` (bang-coast-bang instead of bang-bang).
    """

    gains: BacksteppingGains
    adaptive: bool = False
    accel_fraction: float = 0.85
    replan_deg: float = 2.0
    replan_rad_s: float = 0.5
    limit_wheel_speed: bool = False


STEERING_MODES = ("fixed", "reconfig")
STEERING_CHOICES = ("release", "continuous")


@dataclass(frozen=True)
class SteeringConfig:
    """[control.steering] (firmware_py/steering.py, docs/design.md §4): ``mode = "reconfig"`` moves the
    steering spread δ1 − δ2 in flight (yaw-neutral, through the steering joints) to the value with the
    most authority about the error axis; ``"fixed"`` leaves the joints to the yaw torque alone.
    ``choose``: "release" (once, at the first AIRBORNE cycle, only when |Ω| < ``max_rate_rad_s``)
    or "continuous" (every cycle while the roll/pitch error exceeds ``min_error_deg``)."""

    mode: str = "fixed"
    choose: str = "release"
    spread_min_deg: float = 20.0
    spread_max_deg: float = 160.0
    limit_margin_deg: float = 3.0
    bandwidth_rad_s: float = 40.0
    damping: float = 1.0
    module_inertia_kgm2: float = 0.02
    torque_share: float = 0.75
    max_rate_rad_s: float = 0.5
    min_error_deg: float = 2.0
    hysteresis: float = 0.02


@dataclass(frozen=True)
class EstimatorConfig:
    """[control.estimator]: the filter's noise model, latency and actuator lag."""

    kind: str = "none"                   # none | kalman
    attitude_noise_deg: float = 0.05     # σ_θ of the ATTITUDE angles
    rate_noise_rad_s: float = 0.005      # σ_ω of the body rates
    accel_noise_rad_s2: float = 3.0      # σ_a: unmodelled acceleration (inertia error, disturbance)
    bias_walk_rad_s: float = 0.01        # σ_b: rate-bias random walk per √s
    latency_ms: float = 2.0              # IMU sample age when the loop reads it
    lag_ms: float = 2.0                  # actuator first-order lag
    kinematics: str = "euler"            # euler: [φ̇, θ̇, ψ̇] = W(φ, θ) Ω | paper: ẋ = Ω (the paper's model)


ESTIMATOR_KINDS = ("none", "kalman")
ESTIMATOR_KINEMATICS = ("euler", "paper")


@dataclass(frozen=True)
class SmoothGains:
    """[control.sbs]: saturation-aware backstepping (firmware_py/control/smooth.py)."""

    k1: float = 25.0              # slope of the virtual rate command at zero error (1/s)
    k2: float = 80.0              # rate-error gain (1/s)
    accel_fraction: float = 0.8   # the virtual command decelerates at this share of limit / J1
    gamma: float = 1.0
    lambda_: float = 1.0


@dataclass(frozen=True)
class ControlConfig:
    law: str
    arithmetic: str
    rate_hz: float
    pd: PDGains
    bs: BacksteppingGains
    abs: BacksteppingGains
    mintime: MintimeConfig = field(default_factory=lambda: MintimeConfig(BacksteppingGains(
        k1=20.0, k2=1800.0, gamma=1.0, lambda_=1.0, sigma=1.0)))
    steering: SteeringConfig = field(default_factory=SteeringConfig)
    body_box: bool = True   # per-axis clamp ±robot.body_torque_limit_nm before allocation
    sbs: SmoothGains = field(default_factory=SmoothGains)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class LoopConfig:
    sched_priority: int
    cpu_affinity: tuple[int, ...]
    spin_us: int
    overrun_fault_count: int
    telemetry_ring: int
    imu_trigger: bool = False       # step on each new IMU sample; the period is the watchdog
    imu_trigger_poll_us: int = 20   # IMU poll interval while waiting where it cannot block


@dataclass(frozen=True)
class StateMachineConfig:
    freefall_accel_g: float
    freefall_hold_ms: float
    impact_accel_g: float
    airborne_timeout_s: float
    arm_on_start: bool


@dataclass(frozen=True)
class Config:
    robot: RobotParams
    control: ControlConfig
    loop: LoopConfig
    imu: ImuConfig
    can: CanConfig
    motors: tuple[MotorConfig, ...]
    state_machine: StateMachineConfig
    log: LogConfig
    source: str = field(default="<defaults>", compare=False)

    def motors_by_role(self, role: str) -> tuple[MotorConfig, ...]:
        """The motors of one role, ordered by index (1..4)."""
        return tuple(sorted((m for m in self.motors if m.role == role), key=lambda m: m.index))

    def snapshot(self) -> dict[str, Any] | None:
        """:func:`config_snapshot` of this config (what a flight log stores)."""
        return config_snapshot(self)


# ---------------------------------------------------------------- parsing ---
def _robot(t: _Table) -> RobotParams:
    r = RobotParams(
        steer_deg=t.vector("steer_deg", 2, lo=-180.0, hi=180.0),
        J_B_kgm2=t.vector("J_B_kgm2", 3, lo=INERTIA_RANGE_KGM2[0], hi=INERTIA_RANGE_KGM2[1]),
        J_W_kgm2=t.vector("J_W_kgm2", 3, lo=INERTIA_RANGE_KGM2[0], hi=INERTIA_RANGE_KGM2[1]),
        J_mW_kgm2=t.vector("J_mW_kgm2", 3, lo=0.0, hi=INERTIA_RANGE_KGM2[1]),
        body_torque_limit_nm=t.number("body_torque_limit_nm", lo=0.0, lo_open=True, hi=MAX_TORQUE_NM),
        hub_torque_limit_nm=t.number("hub_torque_limit_nm", lo=0.0, lo_open=True, hi=MAX_TORQUE_NM),
        steer_torque_limit_nm=t.number("steer_torque_limit_nm", lo=0.0, lo_open=True, hi=MAX_TORQUE_NM),
        wheel_speed_limit_rad_s=t.number("wheel_speed_limit_rad_s", lo=0.0, lo_open=True),
        steer_min_deg=t.number("steer_min_deg", default=-90.0, lo=-180.0, hi=180.0),
        steer_max_deg=t.number("steer_max_deg", default=90.0, lo=-180.0, hi=180.0),
        steer_slew_deg_s=t.number("steer_slew_deg_s", default=360.0, lo=0.0, lo_open=True),
        min_allocation_conditioning=t.number("min_allocation_conditioning", default=0.1, lo=0.0, hi=0.99),
    )
    if r.steer_min_deg >= r.steer_max_deg:
        raise t.fail("steer_min_deg", f"a number < steer_max_deg = {r.steer_max_deg:g}", r.steer_min_deg)
    for i, d in enumerate(r.steer_deg):
        if not r.steer_min_deg <= d <= r.steer_max_deg:
            raise t.fail(f"steer_deg[{i}]", f"a number in [steer_min_deg, steer_max_deg] = "
                         f"[{r.steer_min_deg:g}, {r.steer_max_deg:g}]", d)
    k = conditioning_of_spread(r.steer_deg[0] - r.steer_deg[1])
    if k < r.min_allocation_conditioning:
        raise t.fail("min_allocation_conditioning", f"a floor <= {k:.4f}, the allocation conditioning of "
                     f"steer_deg = [{r.steer_deg[0]:g}, {r.steer_deg[1]:g}]", r.min_allocation_conditioning)
    t.reject_unknown()
    return r


def _bs_gains(t: _Table) -> BacksteppingGains:
    g = BacksteppingGains(
        k1=t.number("k1", lo=0.0, lo_open=True),
        k2=t.number("k2", lo=0.0, lo_open=True),
        gamma=t.number("gamma", lo=0.0, lo_open=True, hi=MAX_ADAPT_GAIN),
        lambda_=t.number("lambda", lo=0.0, lo_open=True),
        sigma=t.number("sigma", lo=0.0, lo_open=True, hi=MAX_ADAPT_GAIN),
        l_hat_limit_rad_s2=t.number("l_hat_limit_rad_s2", default=50.0, lo=0.0, lo_open=True),
    )
    t.reject_unknown()
    return g


def _mintime(t: _Table) -> MintimeConfig:
    """[control.mintime]: optional table; every key has a default (the backstepping gains of Sec. V.A)."""
    m = MintimeConfig(
        gains=BacksteppingGains(
            k1=t.number("k1", default=20.0, lo=0.0, lo_open=True),
            k2=t.number("k2", default=1800.0, lo=0.0, lo_open=True),
            gamma=t.number("gamma", default=1.0, lo=0.0, lo_open=True, hi=MAX_ADAPT_GAIN),
            lambda_=t.number("lambda", default=1.0, lo=0.0, lo_open=True),
            sigma=t.number("sigma", default=1.0, lo=0.0, lo_open=True, hi=MAX_ADAPT_GAIN),
            l_hat_limit_rad_s2=t.number("l_hat_limit_rad_s2", default=50.0, lo=0.0, lo_open=True),
        ),
        adaptive=t.boolean("adaptive", default=False),
        accel_fraction=t.number("accel_fraction", default=0.85, lo=0.0, lo_open=True, hi=1.0),
        replan_deg=t.number("replan_deg", default=2.0, lo=0.0, lo_open=True),
        replan_rad_s=t.number("replan_rad_s", default=0.5, lo=0.0, lo_open=True),
        limit_wheel_speed=t.boolean("limit_wheel_speed", default=False),
    )
    t.reject_unknown()
    return m


def _control(t: _Table) -> ControlConfig:
    pd_t = t.table("pd")
    pd = PDGains(kp=pd_t.number("kp", lo=0.0, lo_open=True), kd=pd_t.number("kd", lo=0.0))
    pd_t.reject_unknown()
    c = ControlConfig(
        law=t.string("law", choices=LAW_NAMES),
        arithmetic=t.string("arithmetic", default="float", choices=ARITHMETICS),
        rate_hz=t.number("rate_hz", default=1000.0, lo=RATE_HZ_RANGE[0], hi=RATE_HZ_RANGE[1]),
        pd=pd,
        bs=_bs_gains(t.table("bs")),
        abs=_bs_gains(t.table("abs")),
        mintime=_mintime(t.table("mintime", required=False)),
        steering=_steering(t.table("steering", required=False)),
        body_box=t.boolean("body_box", default=True),
        sbs=_sbs(t.table("sbs", required=False)),
        estimator=_estimator(t.table("estimator", required=False)),
    )
    t.reject_unknown()
    return c


def _sbs(t: _Table) -> SmoothGains:
    """[control.sbs]: optional table; every key has a default."""
    d = SmoothGains()
    g = SmoothGains(
        k1=t.number("k1", default=d.k1, lo=0.0, lo_open=True),
        k2=t.number("k2", default=d.k2, lo=0.0, lo_open=True),
        accel_fraction=t.number("accel_fraction", default=d.accel_fraction, lo=0.0, lo_open=True, hi=1.0),
        gamma=t.number("gamma", default=d.gamma, lo=0.0, lo_open=True),
        lambda_=t.number("lambda", default=d.lambda_, lo=0.0, lo_open=True),
    )
    t.reject_unknown()
    return g


def _estimator(t: _Table) -> EstimatorConfig:
    """[control.estimator]: optional table; every key has a default (kind "none": raw samples)."""
    d = EstimatorConfig()
    e = EstimatorConfig(
        kind=t.string("kind", default=d.kind, choices=ESTIMATOR_KINDS),
        attitude_noise_deg=t.number("attitude_noise_deg", default=d.attitude_noise_deg, lo=0.0, lo_open=True),
        rate_noise_rad_s=t.number("rate_noise_rad_s", default=d.rate_noise_rad_s, lo=0.0, lo_open=True),
        accel_noise_rad_s2=t.number("accel_noise_rad_s2", default=d.accel_noise_rad_s2, lo=0.0, lo_open=True),
        bias_walk_rad_s=t.number("bias_walk_rad_s", default=d.bias_walk_rad_s, lo=0.0),
        latency_ms=t.number("latency_ms", default=d.latency_ms, lo=0.0, hi=50.0),
        lag_ms=t.number("lag_ms", default=d.lag_ms, lo=0.0, hi=100.0),
        kinematics=t.string("kinematics", default=d.kinematics, choices=ESTIMATOR_KINEMATICS),
    )
    t.reject_unknown()
    return e


def _steering(t: _Table) -> SteeringConfig:
    """[control.steering]: optional table; every key has a default (mode "fixed")."""
    c = SteeringConfig(
        mode=t.string("mode", default="fixed", choices=STEERING_MODES),
        choose=t.string("choose", default="release", choices=STEERING_CHOICES),
        spread_min_deg=t.number("spread_min_deg", default=20.0, lo=0.0, lo_open=True, hi=180.0),
        spread_max_deg=t.number("spread_max_deg", default=160.0, lo=0.0, lo_open=True, hi=179.0),
        limit_margin_deg=t.number("limit_margin_deg", default=3.0, lo=0.0, hi=45.0),
        bandwidth_rad_s=t.number("bandwidth_rad_s", default=40.0, lo=0.0, lo_open=True, hi=500.0),
        damping=t.number("damping", default=1.0, lo=0.1, hi=5.0),
        module_inertia_kgm2=t.number("module_inertia_kgm2", default=0.02, lo=0.0, lo_open=True, hi=1.0),
        torque_share=t.number("torque_share", default=0.75, lo=0.0, lo_open=True, hi=1.0),
        max_rate_rad_s=t.number("max_rate_rad_s", default=0.5, lo=0.0),
        min_error_deg=t.number("min_error_deg", default=2.0, lo=0.0),
        hysteresis=t.number("hysteresis", default=0.02, lo=0.0, hi=1.0),
    )
    if c.spread_min_deg >= c.spread_max_deg:
        raise t.fail("spread_min_deg", f"a number < spread_max_deg = {c.spread_max_deg:g}", c.spread_min_deg)
    t.reject_unknown()
    return c


def _loop(t: _Table) -> LoopConfig:
    c = LoopConfig(
        sched_priority=t.integer("sched_priority", default=80, lo=0, hi=99),
        cpu_affinity=t.int_list("cpu_affinity", default=[]),
        spin_us=t.integer("spin_us", default=200, lo=0, hi=100000),
        # at least this many consecutive late cycles (and at least 2), lasting longer than
        # imu.max_age_ms, are an OVERRUN fault (Firmware.count_deadline)
        overrun_fault_count=t.integer("overrun_fault_count", default=2, lo=1),
        telemetry_ring=t.integer("telemetry_ring", default=8192, lo=16),
        imu_trigger=t.boolean("imu_trigger", default=False),
        imu_trigger_poll_us=t.integer("imu_trigger_poll_us", default=20, lo=1, hi=100000),
    )
    t.reject_unknown()
    return c


def _imu(t: _Table) -> ImuConfig:
    key = t.string("signing_key_hex", default="")
    if key and (len(key) != 64 or any(ch not in "0123456789abcdefABCDEF" for ch in key)):
        raise t.fail("signing_key_hex", "64 hex characters (32 bytes) or an empty string", key)
    url = t.string("url")
    check_mavlink_url(t, "url", url)
    c = ImuConfig(
        url=url,
        source_system=t.integer("source_system", default=255, lo=1, hi=255),
        attitude_rate_hz=t.number("attitude_rate_hz", default=1000.0, lo=0.0, lo_open=True, hi=10000.0),
        accel_rate_hz=t.number("accel_rate_hz", default=1000.0, lo=0.0, lo_open=True, hi=10000.0),
        max_age_ms=t.number("max_age_ms", default=5.0, lo=0.0, lo_open=True),
        max_rate_rad_s=t.number("max_rate_rad_s", default=35.0, lo=0.0, lo_open=True),
        max_angle_deg=t.number("max_angle_deg", default=180.0, lo=0.0, lo_open=True, hi=360.0),
        seq_gap_fault=t.integer("seq_gap_fault", default=20, lo=1),
        seq_gap_window=t.integer("seq_gap_window", default=100, lo=1),
        signing_key_hex=key,
        serial_baud=t.integer("serial_baud", default=921600, lo=9600),
        autopilot_system=t.integer("autopilot_system", default=0, lo=0, hi=255),
        autopilot_component=t.integer("autopilot_component", default=0, lo=0, hi=255),
        command_systems=tuple(t.int_list("command_systems", default=[])),
    )
    for sysid in c.command_systems:
        if not 1 <= sysid <= 255:
            raise t.fail("command_systems", "system ids 1..255", sysid)
    t.reject_unknown()
    return c


def _can(t: _Table) -> CanConfig:
    buses = []
    for bt in t.tables("bus"):
        uri = bt.string("uri")
        if ":" not in uri:
            raise bt.fail("uri", "'interface:channel' (e.g. 'socketcan:can0', 'virtual:agro')", uri)
        buses.append(BusConfig(name=bt.string("name"), uri=uri,
                               bitrate=bt.integer("bitrate", default=1000000, lo=10000, hi=8000000)))
        bt.reject_unknown()
    names = [b.name for b in buses]
    if len(set(names)) != len(names):
        raise t.fail("bus", "unique bus names", names)
    feedback_hz = t.number("feedback_rate_hz", default=100.0, lo=0.0, lo_open=True, hi=1000.0)
    c = CanConfig(
        load_ceiling_pct=t.number("load_ceiling_pct", default=70.0, lo=1.0, hi=100.0),
        feedback_rate_hz=feedback_hz,
        heartbeat_timeout_ms=t.number("heartbeat_timeout_ms", default=50.0, lo=0.0, lo_open=True),
        buses=tuple(buses),
        heartbeat_rate_hz=t.number("heartbeat_rate_hz", default=feedback_hz, lo=0.0, lo_open=True, hi=1000.0),
    )
    # a timeout must cover at least HEARTBEAT_PERIODS_MIN periods: one late or lost heartbeat is not a fault
    min_ms = HEARTBEAT_PERIODS_MIN * 1e3 / c.heartbeat_rate_hz
    if c.heartbeat_timeout_ms < min_ms:
        raise t.fail("heartbeat_timeout_ms", f"at least {HEARTBEAT_PERIODS_MIN:g} heartbeat periods = "
                     f"{min_ms:g} ms at can.heartbeat_rate_hz = {c.heartbeat_rate_hz:g}",
                     c.heartbeat_timeout_ms)
    t.reject_unknown()
    return c


def _motors(tables: list[_Table], can: CanConfig) -> tuple[MotorConfig, ...]:
    motors = []
    bus_names = {b.name for b in can.buses}
    for mt in tables:
        m = MotorConfig(
            name=mt.string("name"),
            role=mt.string("role", choices=ROLES),
            index=mt.integer("index", lo=1, hi=4),
            bus=mt.string("bus", choices=sorted(bus_names)),
            protocol=mt.string("protocol", default="odrive", choices=PROTOCOLS),
            node_id=mt.integer("node_id", lo=0, hi=63),
            sign=mt.integer("sign", default=1, lo=-1, hi=1),
            gear_ratio=mt.number("gear_ratio", default=1.0, lo=GEAR_RATIO_RANGE[0], hi=GEAR_RATIO_RANGE[1]),
            torque_constant_nm_per_a=mt.number("torque_constant_nm_per_a", default=0.083,
                                               lo=MIN_TORQUE_CONSTANT_NM_PER_A),
            torque_limit_nm=mt.number("torque_limit_nm", lo=0.0, lo_open=True, hi=MAX_TORQUE_NM),
            mit_p_max_rad=mt.number("mit_p_max_rad", default=12.5, lo=0.0, lo_open=True),
            mit_v_max_rad_s=mt.number("mit_v_max_rad_s", default=50.0, lo=0.0, lo_open=True),
            mit_t_max_nm=mt.number("mit_t_max_nm", default=18.0, lo=0.0, lo_open=True, hi=MAX_TORQUE_NM),
        )
        if m.sign == 0:
            raise mt.fail("sign", "1 or -1", 0)
        mt.reject_unknown()
        motors.append(m)
    for role in ROLES:
        idx = sorted(m.index for m in motors if m.role == role)
        if idx != [1, 2, 3, 4]:
            raise ConfigError(f"{tables[0].source if tables else ''}: motor: expected one {role!r} motor "
                              f"for each index 1..4, found indices {idx}")
    _check_unique_motor_names(tables, motors)
    seen: dict[tuple[str, int], str] = {}
    for m in motors:
        if (m.bus, m.node_id) in seen:
            raise ConfigError(f"motor {m.name!r}: node_id {m.node_id} on bus {m.bus!r} is already used by "
                              f"{seen[(m.bus, m.node_id)]!r}")
        seen[(m.bus, m.node_id)] = m.name
    conflict = shared_bus_conflict(motors)
    if conflict:
        raise ConfigError(f"{tables[0].source if tables else ''}: {conflict}")
    return tuple(motors)


def _check_unique_motor_names(tables: list[_Table], motors: list[MotorConfig]) -> None:
    """Two [[motor]] tables with one name: telemetry, logs and replay could not tell them apart."""
    first: dict[str, int] = {}
    for i, m in enumerate(motors):
        if m.name in first:
            raise tables[i].fail("name", f"a motor name not used before (motor[{first[m.name]}] is "
                                 f"already named {m.name!r})", m.name)
        first[m.name] = i


def check_mavlink_url(t: _Table, key: str, url: str) -> None:
    """``imu.url`` must be something pymavlink's ``mavlink_connection`` opens as meant:
    ``udpin:HOST:PORT`` (udp, udpin, udpout, udpbcast, mcast, tcp, tcpin) or a serial device
    path (``/dev/ttyUSB0`` or ``/dev/ttyUSB0,921600``, ``COM3``). Any other ``scheme:`` would be
    opened as a serial port of that name."""
    expected = ("'udpin:HOST:PORT' (schemes " + ", ".join(MAVLINK_URL_SCHEMES)
                + ") or a serial device ('/dev/ttyUSB0[,BAUD]', 'COM3')")
    device = url.split(",", 1)[0]
    if url.startswith("/") or (device.upper().startswith("COM") and device[3:].isdigit()):
        if "," in url and not url.split(",", 1)[1].isdigit():
            raise t.fail(key, "a serial device with an integer baud rate after the comma", url)
        return
    scheme, sep, rest = url.partition(":")
    if not sep or scheme.lower() not in MAVLINK_URL_SCHEMES or rest.startswith("//"):
        raise t.fail(key, expected, url)
    _host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise t.fail(key, f"'{scheme}:HOST:PORT' with a port in [0, 65535]", url)


def _state_machine(t: _Table) -> StateMachineConfig:
    c = StateMachineConfig(
        freefall_accel_g=t.number("freefall_accel_g", default=0.3, lo=0.0, lo_open=True, hi=1.0),
        freefall_hold_ms=t.number("freefall_hold_ms", default=30.0, lo=0.0),
        impact_accel_g=t.number("impact_accel_g", default=3.0, lo=1.0, lo_open=True),
        airborne_timeout_s=t.number("airborne_timeout_s", default=3.0, lo=0.0, lo_open=True),
        arm_on_start=t.boolean("arm_on_start", default=False),
    )
    t.reject_unknown()
    return c


def _log(t: _Table) -> LogConfig:
    c = LogConfig(
        dir=t.string("dir", default="flights"),
        max_flight_bytes=t.integer("max_flight_bytes", default=200_000_000, lo=1_000_000),
        keep_flights=t.integer("keep_flights", default=20, lo=1),
    )
    t.reject_unknown()
    return c


def parse_config(data: Mapping[str, Any], source: str = "<config>") -> Config:
    """Validate a parsed TOML document; raise :class:`ConfigError` naming the first bad key."""
    root = _Table(data, "", source)
    can = _can(root.table("can"))
    cfg = Config(
        robot=_robot(root.table("robot")),
        control=_control(root.table("control")),
        loop=_loop(root.table("loop", required=False)),
        imu=_imu(root.table("imu")),
        can=can,
        motors=_motors(root.tables("motor"), can),
        state_machine=_state_machine(root.table("state_machine", required=False)),
        log=_log(root.table("log", required=False)),
        source=source,
    )
    root.reject_unknown()
    st = cfg.control.steering
    if st.mode == "reconfig":
        for key in ("spread_min_deg", "spread_max_deg"):
            spread = getattr(st, key)
            if conditioning_of_spread(spread) < cfg.robot.min_allocation_conditioning:
                floor = cfg.robot.min_allocation_conditioning
                raise ConfigError(f"{source}: control.steering.{key}: expected a spread whose allocation "
                                  f"conditioning {conditioning_of_spread(spread):.4f} is >= "
                                  f"robot.min_allocation_conditioning = {floor:g}, found {spread!r}")
    return cfg


_KEY_RENAMES = {"lambda_": "lambda", "buses": "bus", "motors": "motor"}


def _to_toml(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(value):
            if f.name == "source":
                continue
            v = _to_toml(getattr(value, f.name))
            if f.name == "gains" and isinstance(v, dict):
                out.update(v)          # e.g. [control.mintime] keeps its gains flat
            else:
                out[_KEY_RENAMES.get(f.name, f.name)] = v
        return out
    if isinstance(value, tuple | list):
        return [_to_toml(v) for v in value]
    return value


def config_snapshot(cfg: Config) -> dict[str, Any] | None:
    """The config as a TOML-shaped dict with ``parse_config(snapshot) == cfg``, or None.

    Built generically from the dataclasses (``lambda_`` -> ``lambda``, ``buses`` -> ``bus``,
    ``motors`` -> ``motor``, nested ``gains`` flattened) and verified by parsing it back;
    None when the round trip does not reproduce ``cfg`` (a config shape this function
    does not know), so a wrong snapshot is never stored.
    """
    snap = _to_toml(cfg)
    try:
        if parse_config(snap, source="<snapshot>") == cfg:
            return dict(snap)
    except ValueError:
        pass
    return None


# TOML keys that need no quotes (TOML 1.0 bare keys).
_BARE_KEY_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-")
# A TOML basic string escapes the quote, the backslash and every control character but tab.
_TOML_ESCAPES = {**{c: f"\\u{c:04X}" for c in (*range(0x20), 0x7F) if c != 0x09},
                 ord('"'): '\\"', ord("\\"): "\\\\"}


def _toml_string(s: str) -> str:
    try:
        s.encode("utf-8")
    except UnicodeEncodeError as exc:       # a lone surrogate (possible in JSON, not in TOML)
        raise ValueError(f"cannot write {s!r} to TOML: not valid Unicode") from exc
    return '"' + s.translate(_TOML_ESCAPES) + '"'


def _toml_key(k: str) -> str:
    return k if k and all(ch in _BARE_KEY_CHARS for ch in k) else _toml_string(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write {v!r} to TOML")
        return repr(v)             # shortest repr: reads back bit-exactly
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):     # a table inside an array that also holds other values
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise ValueError(f"cannot write {type(v).__name__} to TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def config_to_toml(snapshot: Mapping[str, Any]) -> str:
    """A TOML-shaped dict (a :func:`config_snapshot`, ``meta.json`` ``config``) as a TOML
    document, with ``tomllib.loads(config_to_toml(d)) == d``.

    Tables become ``[a.b]``, lists of tables ``[[a.b]]``; floats are written with ``repr`` so
    the numbers read back exactly. Used by ``agro replay --export-config``: export, change a
    gain, re-run with ``--config``. A value TOML cannot hold (NaN, infinity, None, a lone
    surrogate) is a ValueError.
    """
    out: list[str] = []

    def emit(prefix: str, table: Mapping[str, Any]) -> None:
        for k, v in table.items():      # the table's own keys first, before any sub-table header
            if not isinstance(v, Mapping) and not _is_table_array(v):
                out.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in table.items():
            name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
            if isinstance(v, Mapping):
                out.append(f"\n[{name}]")
                emit(name, v)
            elif _is_table_array(v):
                for item in v:
                    out.append(f"\n[[{name}]]")
                    emit(name, item)

    emit("", snapshot)
    return "\n".join(out).lstrip("\n") + "\n"


def read_toml(path: str | Path, what: str = "config") -> dict[str, Any]:
    """The TOML document at ``path``; a :class:`ConfigError` naming the file when it can't be
    read or isn't TOML (``what`` says which kind of file, e.g. "config", "scenario")."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read {what}: {exc.strerror or exc}") from exc
    text = decode_utf8(raw, str(p))
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {_name_duplicate_key(exc, text)}") from exc


def decode_utf8(raw: bytes, source: str) -> str:
    """``raw`` as UTF-8; a :class:`ConfigError` naming the file, line, column and the byte otherwise."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        col = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ConfigError(f"{source}: line {line}, column {col}: byte 0x{raw[exc.start]:02x} is not UTF-8 "
                          f"(expected a UTF-8 text file)") from exc


def _name_duplicate_key(exc: tomllib.TOMLDecodeError, text: str) -> str:
    """tomllib says "Cannot overwrite a value (at line L, column C)"; add which key that is."""
    msg = str(exc)
    where = re.search(r"at line (\d+)", msg)
    if "overwrite" not in msg or where is None:
        return msg
    lineno = int(where.group(1))
    lines = text.splitlines()
    if not 1 <= lineno <= len(lines):
        return msg
    key = lines[lineno - 1].split("=", 1)[0].strip()
    table = ""
    for prev in reversed(lines[:lineno - 1]):
        head = prev.strip()
        if head.startswith("[") and "]" in head:
            table = head.strip("[]").split("]")[0].strip()
            break
    dotted = f"{table}.{key}" if table else key
    return f"duplicate key {dotted!r}: {msg}"


def load_config(path: str | Path | None = None) -> Config:
    """Read and validate a TOML config file (default: the repository's ``config/agro.toml``)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    return parse_config(read_toml(p), source=str(p))


def load_raw(path: str | Path | None = None) -> dict[str, Any]:
    """The TOML document as a dict, for tools that derive variants (scenarios, tests)."""
    return read_toml(path if path is not None else DEFAULT_CONFIG_PATH)
