"""The config: ``config/agro.toml`` into frozen dataclasses, and back.

Every error is a :class:`ConfigError` with one line naming the key (dotted path),
what was expected and the value found, e.g.::

    config/agro.toml: robot.J_B_kgm2[1]: expected a number > 0, found -0.94

All three representations and the conversions between them live here:

    TOML text --read_toml / tomllib--> dict --parse_config--> Config      (load_config: both)
    Config --config_snapshot--> dict --config_to_toml--> TOML text

The dict is TOML-shaped (what ``tomllib`` returns; also what a flight log stores in
``meta.json``), and ``parse_config(tomllib.loads(config_to_toml(config_snapshot(c)))) == c``.

The schema is the dataclasses below (and drivers/specs.py): adding a key is one annotated field,

    feedback_timeout_ms: Annotated[float, num(1.0, 1000.0, "no feedback for this long -> FAULT",
                                              default=20.0)] = 20.0

(type, finite range or enumeration, TOML default, doc; drivers/schema.py). parse_config validates
it, docs/config.md lists it (``python -m firmware_py.config_doc --write``) and the property tests
mutate it. A rule between keys goes in :func:`_cross_checks`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import stat
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, TypeVar

from pydantic import BeforeValidator, Field

from drivers.mavlink_url import url_baud
from drivers.protocols import shared_bus_conflict
from drivers.schema import STRICT, flag, integer, items, num, table, text, validate
from drivers.specs import (
    MAX_TORQUE_NM,
    PROTOCOLS,  # noqa: F401  (re-exported: callers import the specs from here)
    ROLES,
    BusConfig,  # noqa: F401
    CanConfig,
    ImuConfig,
    LogConfig,
    MotorConfig,
)
from firmware_py import config_overlay
from firmware_py.errors import ConfigError
from firmware_py.feedback import conditioning_of_spread

# ImuConfig, BusConfig, CanConfig, MotorConfig and LogConfig are the drivers' own specs
# (drivers/specs.py); this module parses the TOML into them and callers import them from here.

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "config" / "agro.toml"

LAW_NAMES = ("pd", "fl", "bs", "abs", "mintime", "sbs")
MOMENTUM_PRIORITIES = ("tilt", "none")
MOMENTUM_HEADINGS = ("zero", "balance")
MINTIME_FEEDBACKS = ("bs", "sbs")   # [control.mintime] feedback: what tracks the time-optimal plan
ARITHMETICS = ("float", "fixed")
_T = TypeVar("_T")

# Magnitudes no robot has: a value outside these ranges is a typo (a missing decimal point, a unit
# mix-up), refused with the range named. Every key's own range is on its field below (drivers/schema.py).
INERTIA_RANGE_KGM2 = (1e-4, 1e3)     # body and wheel inertias, kg·m²
MAX_ADAPT_GAIN = 1e6                 # backstepping gamma and sigma (both > 0)
MIN_TORQUE_CONSTANT_NM_PER_A = 1e-6
# Gearboxes from 1:1000 to 1000:1; outside, the motor-side torque limit (output limit / gear) leaves
# float32, which carries it in the ODrive frames.
GEAR_RATIO_RANGE = (1e-3, 1e3)
# Below 100 Hz the discretised laws diverge (the gains are continuous-time); above 10 kHz no
# CAN bus carries the command frames.
RATE_HZ_RANGE = (100.0, 10000.0)
# Feedback gains (1/s, 1/s²): below 1 the law does nothing within a fall (a 1e-300 gain left 22° at
# impact); above 1e6 no discretisation at 10 kHz is stable.
GAIN_RANGE = (1.0, 1e6)
# pymavlink's mavlink_connection schemes; anything else with a ':' would be taken for a serial device.
MAVLINK_URL_SCHEMES = ("udp", "udpin", "udpout", "udpbcast", "mcast", "tcp", "tcpin")
HEARTBEAT_PERIODS_MIN = 2.5    # can.heartbeat_timeout_ms >= this many periods of can.heartbeat_rate_hz
FEEDBACK_PERIODS_MIN = 2.5     # can.feedback_timeout_ms >= this many periods of can.feedback_rate_hz
# a nominal steering whose allocator conditioning is below this is singular (no roll or pitch authority),
# whatever robot.min_allocation_conditioning says
SINGULAR_CONDITIONING = 1e-3
MAX_CPUS = 1024                # CPU_SETSIZE of sched_setaffinity


def _gain(doc: str, default: float | None = None) -> Any:
    return num(GAIN_RANGE[0], GAIN_RANGE[1], doc, default=default)


def _adapt(doc: str, default: float | None = None) -> Any:
    return num(1e-6, MAX_ADAPT_GAIN, doc, default=default)


_Inertia = tuple[Annotated[float, num(INERTIA_RANGE_KGM2[0], INERTIA_RANGE_KGM2[1], "kg·m²")], ...]


# ------------------------------------------------------------ dataclasses ---
@dataclass(frozen=True)
class RobotParams:
    """Rigid-body and actuator parameters (paper Sec. II and V)."""

    __pydantic_config__ = STRICT

    steer_deg: Annotated[tuple[Annotated[float, num(-180.0, 180.0, "deg")], ...],
                         items(2, 2, "nominal steering angles (δ1, δ2)")]
    J_B_kgm2: Annotated[_Inertia, items(3, 3, "body inertia about x, y, z")]
    J_W_kgm2: Annotated[_Inertia, items(3, 3, "one wheel's inertia about its x, y (spin), z")]
    J_mW_kgm2: Annotated[tuple[Annotated[float, num(0.0, INERTIA_RANGE_KGM2[1], "kg·m²")], ...],
                         items(3, 3, "inertia reflected by the wheel masses")]
    body_torque_limit_nm: Annotated[float, num(0.0, MAX_TORQUE_NM, "per body axis", lo_open=True)]
    hub_torque_limit_nm: Annotated[float, num(0.0, MAX_TORQUE_NM, "per hub actuator", lo_open=True)]
    steer_torque_limit_nm: Annotated[float, num(0.0, MAX_TORQUE_NM, "per steering actuator", lo_open=True)]
    # below 1 rad/s the hub wheels cannot store momentum: the law would do nothing
    wheel_speed_limit_rad_s: Annotated[float, num(1.0, 1e6, "hub wheel speed limit (1e6: none, the "
                                                  "paper's model)")]
    steer_min_deg: Annotated[float, num(-180.0, 180.0, "steering joint lower limit", default=-90.0)]
    steer_max_deg: Annotated[float, num(-180.0, 180.0, "steering joint upper limit", default=90.0)]
    steer_slew_deg_s: Annotated[float, num(0.0, 1e5, "steering slew rate", default=360.0, lo_open=True)]
    # measured steering angles whose allocator conditioning (firmware_py/feedback.py) is below this
    # refuse arming / fault in flight
    min_allocation_conditioning: Annotated[float, num(0.0, 0.99, "measured steering conditioned worse "
                                                      "than this: no arming, FAULT in flight",
                                                      default=0.1)] = 0.1


@dataclass(frozen=True)
class PDGains:
    """u = J1 ⊙ (k_d ė1 + k_p e1) (+ FL terms)."""

    __pydantic_config__ = STRICT

    kp: Annotated[float, num(GAIN_RANGE[0], 1e7, "1/s²")]
    kd: Annotated[float, num(0.0, 1e4, "1/s")]


@dataclass(frozen=True)
class BacksteppingGains:
    """Gains of the (adaptive) backstepping law, scalar times identity (paper Sec. IV)."""

    __pydantic_config__ = STRICT

    k1: Annotated[float, _gain("attitude error gain, 1/s")]
    k2: Annotated[float, _gain("rate error gain, 1/s")]
    gamma: Annotated[float, _adapt("adaptation weight")]
    lambda_: Annotated[float, num(1e-6, 1e6, "adaptation gain", default=None), Field(alias="lambda")]
    sigma: Annotated[float, _adapt("adaptation leakage")]
    l_hat_limit_rad_s2: Annotated[float, num(0.0, 1e4, "anti-windup bound on |L_hat|", default=50.0,
                                             lo_open=True)] = 50.0


@dataclass(frozen=True)
class MintimeGains(BacksteppingGains):
    """[control.mintime]'s backstepping gains (flat in the table); defaults: the Sec. V.A gains."""

    k1: Annotated[float, _gain("attitude error gain, 1/s", 20.0)] = 20.0
    k2: Annotated[float, _gain("rate error gain, 1/s", 1800.0)] = 1800.0
    gamma: Annotated[float, _adapt("adaptation weight", 1.0)] = 1.0
    lambda_: Annotated[float, num(1e-6, 1e6, "adaptation gain", default=1.0), Field(alias="lambda")] = 1.0
    sigma: Annotated[float, _adapt("adaptation leakage", 1.0)] = 1.0


_GAIN_KEYS = ("k1", "k2", "gamma", "lambda", "sigma", "l_hat_limit_rad_s2")


def _nest_gains(raw: Any) -> Any:
    """[control.mintime] keeps its gains flat: nest them as ``gains`` for the dataclass."""
    if not isinstance(raw, Mapping):
        return raw
    out = {k: v for k, v in raw.items() if k not in _GAIN_KEYS}
    out["gains"] = {k: raw[k] for k in _GAIN_KEYS if k in raw}
    return out


@dataclass(frozen=True)
class MintimeConfig:
    """Minimum-time feedforward + backstepping feedback ([control.mintime], firmware_py/control/mintime.py).

    The plan accelerates at ``accel_fraction`` of the body-torque limit so the feedback keeps the rest;
    it is replanned when |x − x_d| > ``replan_deg`` or |ẋ − ẋ_d| > ``replan_rad_s`` on any axis.
    ``limit_wheel_speed`` caps the planned body rates so the hub wheels stay below
    ``robot.wheel_speed_limit_rad_s`` (bang-coast-bang instead of bang-bang).
    """

    __pydantic_config__ = STRICT

    gains: Annotated[MintimeGains, table("backstepping feedback gains (flat in the table)")] = field(
        default_factory=MintimeGains)
    adaptive: Annotated[bool, flag("also adapt L_hat, clamped as in abs", default=False)] = False
    accel_fraction: Annotated[float, num(0.0, 1.0, "share of body_torque_limit_nm / J1 the plan uses",
                                         default=0.85, lo_open=True)] = 0.85
    replan_deg: Annotated[float, num(0.0, 180.0, "replan when |x - x_d| exceeds this", default=2.0,
                                     lo_open=True)] = 2.0
    replan_rad_s: Annotated[float, num(0.0, 100.0, "replan when |xdot - xdot_d| exceeds this", default=0.5,
                                       lo_open=True)] = 0.5
    limit_wheel_speed: Annotated[bool, flag("bang-coast-bang so hub wheels stay below "
                                            "wheel_speed_limit_rad_s", default=False)] = False
    feedback: Annotated[str, text("what tracks the plan: bs = the gains above (abs if adaptive), sbs = "
                                  "[control.sbs] (+ momentum budget) on the plan", choices=MINTIME_FEEDBACKS,
                                  default="bs")] = "bs"


STEERING_MODES = ("fixed", "reconfig")
STEERING_CHOICES = ("release", "continuous")


@dataclass(frozen=True)
class SteeringConfig:
    """[control.steering] (firmware_py/steering.py, docs/design.md §4): ``mode = "reconfig"`` moves the
    steering spread δ1 − δ2 in flight (yaw-neutral, through the steering joints) to the value with the
    most authority about the error axis; ``"fixed"`` leaves the joints to the yaw torque alone.
    ``choose``: "release" (once, at the first AIRBORNE cycle, only when |Ω| < ``max_rate_rad_s``)
    or "continuous" (every cycle while the roll/pitch error exceeds ``min_error_deg``)."""

    __pydantic_config__ = STRICT

    mode: Annotated[str, text("fixed: joints get only the yaw torque | reconfig: also move the spread",
                              choices=STEERING_MODES, default="fixed")] = "fixed"
    choose: Annotated[str, text("release: once at the first AIRBORNE cycle | continuous: every cycle",
                                choices=STEERING_CHOICES, default="release")] = "release"
    spread_min_deg: Annotated[float, num(0.0, 180.0, "smallest spread d1 - d2", default=20.0,
                                         lo_open=True)] = 20.0
    spread_max_deg: Annotated[float, num(0.0, 179.0, "largest spread d1 - d2", default=160.0,
                                         lo_open=True)] = 160.0
    limit_margin_deg: Annotated[float, num(0.0, 45.0, "commanded angles stay this far inside the joint "
                                           "limits", default=3.0)] = 3.0
    bandwidth_rad_s: Annotated[float, num(0.0, 500.0, "spread tracking natural frequency", default=40.0,
                                          lo_open=True)] = 40.0
    damping: Annotated[float, num(0.1, 5.0, "spread tracking damping", default=1.0)] = 1.0
    module_inertia_kgm2: Annotated[float, num(0.0, 1.0, "one module about its steering axis", default=0.02,
                                              lo_open=True)] = 0.02
    torque_share: Annotated[float, num(0.0, 1.0, "share of the joint torque limit for the spread",
                                       default=0.75, lo_open=True)] = 0.75
    max_rate_rad_s: Annotated[float, num(0.0, 100.0, "release: choose only when |rate| is below this",
                                         default=0.5)] = 0.5
    min_error_deg: Annotated[float, num(0.0, 180.0, "continuous: re-choose while the error exceeds this",
                                        default=2.0)] = 2.0
    hysteresis: Annotated[float, num(0.0, 1.0, "move only if the authority grows by more than this share",
                                     default=0.02)] = 0.02


ESTIMATOR_KINDS = ("none", "kalman")
ESTIMATOR_KINEMATICS = ("euler", "paper")


@dataclass(frozen=True)
class EstimatorConfig:
    """[control.estimator]: the filter's noise model, latency and actuator lag."""

    __pydantic_config__ = STRICT

    # the noise figures are squared in the filter: bounded so a typo cannot overflow it
    kind: Annotated[str, text("kalman | none (raw samples)", choices=ESTIMATOR_KINDS,
                              default="none")] = "none"
    attitude_noise_deg: Annotated[float, num(1e-6, 10.0, "σ_θ of the ATTITUDE angles",
                                             default=0.05)] = 0.05
    rate_noise_rad_s: Annotated[float, num(1e-6, 10.0, "σ_ω of the body rates", default=0.005)] = 0.005
    accel_noise_rad_s2: Annotated[float, num(1e-6, 1e4, "σ_a: unmodelled acceleration",
                                             default=3.0)] = 3.0
    bias_walk_rad_s: Annotated[float, num(0.0, 10.0, "σ_b: rate-bias random walk per √s",
                                          default=0.01)] = 0.01
    latency_ms: Annotated[float, num(0.0, 50.0, "IMU sample age when the loop reads it", default=2.0)] = 2.0
    lag_ms: Annotated[float, num(0.0, 100.0, "actuator first-order lag", default=2.0)] = 2.0
    kinematics: Annotated[str, text("euler: W(φ, θ) Ω | paper: ẋ = Ω", choices=ESTIMATOR_KINEMATICS,
                                    default="euler")] = "euler"


@dataclass(frozen=True)
class SmoothGains:
    """[control.sbs]: saturation-aware backstepping (firmware_py/control/smooth.py)."""

    __pydantic_config__ = STRICT

    k1: Annotated[float, _gain("slope of the virtual rate command at zero error, 1/s", 25.0)] = 25.0
    k2: Annotated[float, _gain("rate-error gain, 1/s", 80.0)] = 80.0
    accel_fraction: Annotated[float, num(0.0, 1.0, "the virtual command decelerates at this share of "
                                         "limit / J1", default=0.8, lo_open=True)] = 0.8
    gamma: Annotated[float, _adapt("adaptation weight", 1.0)] = 1.0
    lambda_: Annotated[float, num(1e-6, 1e6, "adaptation gain", default=1.0), Field(alias="lambda")] = 1.0


@dataclass(frozen=True)
class MomentumConfig:
    """[control.momentum]: the wheel-momentum budget of the sbs law (firmware_py/control/momentum.py).

    The measured hub wheel speeds bound the roll/pitch rate the law asks for so no wheel passes
    ``wheel_speed_fraction`` of ``robot.wheel_speed_limit_rad_s``; ``priority = "tilt"`` gives roll and
    pitch the momentum first and caps the yaw rate so the gyroscopic torque of the stored wheel
    momentum stays below ``yaw_gyro_share`` of ``robot.body_torque_limit_nm``; ``"none"``: no yaw cap.
    ``heading = "balance"`` replaces the yaw target 0 by the heading at which the two hub pairs share
    the body's horizontal angular momentum evenly, once yaw 0 would load a pair beyond
    ``heading_load_fraction`` of its capacity (:mod:`firmware_py.control.heading`).
    """

    __pydantic_config__ = STRICT

    enabled: Annotated[bool, flag("the measured hub wheel speeds bound the rate the law asks for "
                                  "(false: sbs as before)", default=True)] = True
    wheel_speed_fraction: Annotated[float, num(0.0, 1.0, "share of robot.wheel_speed_limit_rad_s the rate "
                                               "command may use", default=1.0, lo_open=True)] = 1.0
    priority: Annotated[str, text("tilt: roll/pitch get the momentum first, yaw rate capped; none: no yaw "
                                  "cap", choices=MOMENTUM_PRIORITIES, default="tilt")] = "tilt"
    yaw_gyro_share: Annotated[float, num(0.0, 1.0, "share of body_torque_limit_nm yawing may cost roll/pitch "
                                         "(gyroscopic)", default=0.1, lo_open=True)] = 0.1
    heading: Annotated[str, text("yaw target: zero (level at yaw 0) | balance (the heading at which the "
                                 "wheel pairs share the body's horizontal momentum)",
                                 choices=MOMENTUM_HEADINGS, default="balance")] = "balance"
    heading_load_fraction: Annotated[float, num(0.0, 1.0, "balance: steer the heading only when the momentum "
                                                "at yaw 0 would load a wheel pair beyond this share of its "
                                                "capacity", default=0.5)] = 0.5
    heading_max_deg: Annotated[float, num(0.0, 180.0, "balance: the yaw target stays within ±this of 0 "
                                          "(deg)", default=180.0)] = 180.0


@dataclass(frozen=True)
class ControlConfig:
    __pydantic_config__ = STRICT

    law: Annotated[str, text("control law (docs/control.md)", choices=LAW_NAMES)]
    arithmetic: Annotated[str, text("float or fixed-point law", choices=ARITHMETICS, default="float")]
    rate_hz: Annotated[float, num(RATE_HZ_RANGE[0], RATE_HZ_RANGE[1], "control rate", default=1000.0)]
    pd: Annotated[PDGains, table("PD and PD+FL gains")]
    bs: Annotated[BacksteppingGains, table("backstepping gains (paper Sec. V.A)")]
    abs: Annotated[BacksteppingGains, table("adaptive backstepping gains (paper Sec. V.B)")]
    mintime: Annotated[MintimeConfig, table("minimum-time feedforward + backstepping"),
                       BeforeValidator(_nest_gains)] = field(
        default_factory=lambda: MintimeConfig(MintimeGains()))
    steering: Annotated[SteeringConfig, table("steering reconfiguration in flight")] = field(
        default_factory=SteeringConfig)
    body_box: Annotated[bool, flag("per-axis clamp ±robot.body_torque_limit_nm before allocation",
                                   default=True)] = True
    sbs: Annotated[SmoothGains, table("saturation-aware backstepping")] = field(
        default_factory=SmoothGains)
    estimator: Annotated[EstimatorConfig, table("attitude/rate Kalman filter")] = field(
        default_factory=EstimatorConfig)
    momentum: Annotated[MomentumConfig, table("wheel-momentum budget of the sbs law")] = field(
        default_factory=MomentumConfig)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class LoopConfig:
    __pydantic_config__ = STRICT

    sched_priority: Annotated[int, integer(0, 99, "SCHED_FIFO priority when permitted (0 = don't ask)",
                                           default=80)]
    cpu_affinity: Annotated[tuple[Annotated[int, integer(0, MAX_CPUS - 1, "CPU")], ...],
                            items(0, MAX_CPUS, "pin the loop thread to these CPUs; [] = leave as is",
                                  default=())]
    spin_us: Annotated[int, integer(0, 100000, "sleep until this long before the deadline, then spin",
                                    default=200)]
    # a counter (no memory); 1e6 periods is 17 min at 1 kHz, what an emulated machine may need
    # at least this many consecutive late cycles (and at least 2), lasting longer than imu.max_age_ms,
    # are an OVERRUN fault (Firmware.count_deadline); a counter, no memory
    overrun_fault_count: Annotated[int, integer(1, 1_000_000, ">= this many (min 2) consecutive late cycles "
                                                "lasting > imu.max_age_ms -> FAULT", default=2)]
    # preallocated: each record costs ~1 kB in the loop's ring and the flight recorder's
    telemetry_ring: Annotated[int, integer(16, 65536, "preallocated telemetry records between loop and "
                                           "writer thread", default=8192)]
    imu_trigger: Annotated[bool, flag("step on each new IMU sample; the period is the watchdog",
                                      default=False)] = False
    imu_trigger_poll_us: Annotated[int, integer(1, 100000, "IMU poll interval where it cannot block",
                                                default=20)] = 20
    # SCHED_FIFO priority of the simulated robot (agro hil serve; the real-time rig's plant and IMU
    # processes): 0 = don't ask; below sched_priority (the firmware preempts its rig); not asked either
    # when sched_priority = 0. docs/hil-serve.md.
    sim_sched_priority: Annotated[int, integer(0, 98, "SCHED_FIFO priority of the simulated robot (agro hil "
                                               "serve, the real-time rig), below sched_priority; 0 = don't "
                                               "ask", default=70)] = 70


@dataclass(frozen=True)
class StateMachineConfig:
    __pydantic_config__ = STRICT

    freefall_accel_g: Annotated[float, num(0.0, 1.0, "|accel| below this ...", default=0.3, lo_open=True)]
    freefall_hold_ms: Annotated[float, num(0.0, 1000.0, "... for this long -> AIRBORNE", default=30.0)]
    impact_accel_g: Annotated[float, num(1.0, 100.0, "|accel| above this while AIRBORNE -> LANDED",
                                         default=3.0, lo_open=True)]
    airborne_timeout_s: Annotated[float, num(0.0, 60.0, "AIRBORNE this long without impact -> LANDED",
                                             default=3.0, lo_open=True)]
    arm_on_start: Annotated[bool, flag("start ARMED instead of IDLE", default=False)]


@dataclass(frozen=True)
class Config:
    __pydantic_config__ = STRICT

    robot: Annotated[RobotParams, table("rigid body and actuator limits")]
    control: Annotated[ControlConfig, table("law, rate, gains")]
    loop: Annotated[LoopConfig, table("real-time loop", default_factory=lambda: _defaults(LoopConfig))]
    imu: Annotated[ImuConfig, table("MAVLink IMU link")]
    can: Annotated[CanConfig, table("CAN buses")]
    motors: Annotated[tuple[MotorConfig, ...], items(1, 64, "[[motor]] tables", alias="motor")]
    state_machine: Annotated[StateMachineConfig, table("flight phases",
                                                       default_factory=lambda: _defaults(StateMachineConfig))]
    log: Annotated[LogConfig, table("flight recorder", default_factory=lambda: _defaults(LogConfig))]
    source: str = field(default="<defaults>", compare=False)

    def motors_by_role(self, role: str) -> tuple[MotorConfig, ...]:
        """The motors of one role, ordered by index (1..4)."""
        return tuple(sorted((m for m in self.motors if m.role == role), key=lambda m: m.index))

    def snapshot(self) -> dict[str, Any] | None:
        """:func:`config_snapshot` of this config (what a flight log stores)."""
        return config_snapshot(self)


def _defaults(cls: type[_T]) -> _T:
    """An optional table's value when the TOML has none: every key at its declared default."""
    return validate(cls, {}, "<defaults>")


# ---------------------------------------------------------------- parsing ---
def _fail(source: str, key: str, expected: str, found: object) -> ConfigError:
    return ConfigError(f"{source}: {key}: expected {expected}, found {found!r}")


def _cross_checks(cfg: Config, source: str) -> None:
    """The rules between keys (each key's own range is checked by the schema)."""
    r = cfg.robot
    if r.steer_min_deg >= r.steer_max_deg:
        raise _fail(source, "robot.steer_min_deg", f"a number < steer_max_deg = {r.steer_max_deg:g}",
                    r.steer_min_deg)
    for i, d in enumerate(r.steer_deg):
        if not r.steer_min_deg <= d <= r.steer_max_deg:
            raise _fail(source, f"robot.steer_deg[{i}]", f"a number in [steer_min_deg, steer_max_deg] = "
                        f"[{r.steer_min_deg:g}, {r.steer_max_deg:g}]", d)
    k = conditioning_of_spread(r.steer_deg[0] - r.steer_deg[1])
    if k < SINGULAR_CONDITIONING:
        raise _fail(source, "robot.steer_deg", f"a steering whose allocation conditioning is >= "
                    f"{SINGULAR_CONDITIONING:g} (this one, {k:.2g}, leaves no roll/pitch authority)",
                    list(r.steer_deg))
    if k < r.min_allocation_conditioning:
        raise _fail(source, "robot.min_allocation_conditioning", f"a floor <= {k:.4f}, the allocation "
                    f"conditioning of steer_deg = [{r.steer_deg[0]:g}, {r.steer_deg[1]:g}]",
                    r.min_allocation_conditioning)
    st = cfg.control.steering
    if st.spread_min_deg >= st.spread_max_deg:
        raise _fail(source, "control.steering.spread_min_deg",
                    f"a number < spread_max_deg = {st.spread_max_deg:g}", st.spread_min_deg)
    imu = cfg.imu
    check_mavlink_url(source, "imu.url", imu.url)
    if imu.seq_gap_fault > imu.seq_gap_window:
        raise _fail(source, "imu.seq_gap_fault", f"at most imu.seq_gap_window = {imu.seq_gap_window} "
                    "(more losses than the window holds can never fault)", imu.seq_gap_fault)
    c = cfg.can
    lp = cfg.loop
    if 0 < lp.sched_priority <= lp.sim_sched_priority:
        raise _fail(source, "loop.sim_sched_priority", "an integer below sched_priority = "
                    f"{lp.sched_priority} (the simulated robot must not preempt the firmware) or 0",
                    lp.sim_sched_priority)
    mt = cfg.control.mintime
    if mt.feedback == "sbs" and mt.adaptive:
        raise _fail(source, "control.mintime.adaptive", 'false with feedback = "sbs" (sbs has no adaptive '
                    "estimate)", True)
    # a timeout must cover at least HEARTBEAT_PERIODS_MIN periods: one late or lost heartbeat is not a fault
    min_ms = HEARTBEAT_PERIODS_MIN * 1e3 / c.heartbeat_rate_hz
    if c.heartbeat_timeout_ms < min_ms:
        raise _fail(source, "can.heartbeat_timeout_ms", f"at least {HEARTBEAT_PERIODS_MIN:g} heartbeat "
                    f"periods = {min_ms:g} ms at can.heartbeat_rate_hz = {c.heartbeat_rate_hz:g}",
                    c.heartbeat_timeout_ms)
    # the same rule for the encoder estimates: one late or lost feedback frame is not a fault
    min_fb_ms = FEEDBACK_PERIODS_MIN * 1e3 / c.feedback_rate_hz
    if c.feedback_timeout_ms < min_fb_ms:
        raise _fail(source, "can.feedback_timeout_ms", f"at least {FEEDBACK_PERIODS_MIN:g} feedback "
                    f"periods = {min_fb_ms:g} ms at can.feedback_rate_hz = {c.feedback_rate_hz:g}",
                    c.feedback_timeout_ms)
    names = [b.name for b in c.buses]
    if len(set(names)) != len(names):
        raise _fail(source, "can.bus", "unique bus names", names)
    _check_motors(cfg, source)
    if st.mode == "reconfig":
        for key in ("spread_min_deg", "spread_max_deg"):
            spread = getattr(st, key)
            if conditioning_of_spread(spread) < cfg.robot.min_allocation_conditioning:
                floor = cfg.robot.min_allocation_conditioning
                raise ConfigError(f"{source}: control.steering.{key}: expected a spread whose allocation "
                                  f"conditioning {conditioning_of_spread(spread):.4f} is >= "
                                  f"robot.min_allocation_conditioning = {floor:g}, found {spread!r}")


def _check_motors(cfg: Config, source: str) -> None:
    motors = cfg.motors
    bus_names = sorted(b.name for b in cfg.can.buses)
    first: dict[str, int] = {}
    for i, m in enumerate(motors):
        if m.bus not in bus_names:
            raise _fail(source, f"motor[{i}].bus", "one of " + ", ".join(repr(b) for b in bus_names), m.bus)
        # Two [[motor]] tables with one name: telemetry, logs and replay could not tell them apart.
        if m.name in first:
            raise _fail(source, f"motor[{i}].name", f"a motor name not used before (motor[{first[m.name]}] "
                        f"is already named {m.name!r})", m.name)
        first[m.name] = i
    for role in ROLES:
        idx = sorted(m.index for m in motors if m.role == role)
        if idx != [1, 2, 3, 4]:
            raise ConfigError(f"{source}: motor: expected one {role!r} motor for each index 1..4, "
                              f"found indices {idx}")
    # two [[can.bus]] with one uri are one wire: node ids must be unique on the wire
    wire = {b.name: b.uri for b in cfg.can.buses}
    seen: dict[tuple[str, int], tuple[str, str]] = {}
    for m in motors:
        key = (wire[m.bus], m.node_id)
        if key in seen:
            other, other_bus = seen[key]
            same = "" if other_bus == m.bus else f" on bus {other_bus!r}, the same wire {wire[m.bus]}"
            raise ConfigError(f"{source}: motor {m.name!r}: node_id {m.node_id} on bus {m.bus!r} is already "
                              f"used by {other!r}{same}")
        seen[key] = (m.name, m.bus)
    conflict = shared_bus_conflict(list(motors))
    if conflict:
        raise ConfigError(f"{source}: {conflict}")


def mavlink_url_problem(url: str) -> str:
    """'' when pymavlink's ``mavlink_connection`` opens ``url`` as meant, else what was expected:
    ``udpin:HOST:PORT`` (udp, udpin, udpout, udpbcast, mcast, tcp, tcpin; port 0 ... 65535) or a
    serial device path (``/dev/ttyUSB0`` or ``/dev/ttyUSB0,921600``, ``COM3``). Any other
    ``scheme:`` would be opened as a serial port of that name."""
    device = url.split(",", 1)[0]
    if url.startswith("/") or (device.upper().startswith("COM") and device[3:].isdigit()):
        if "," in url and not url.split(",", 1)[1].isdigit():
            return "a serial device with an integer baud rate after the comma"
        return ""
    scheme, sep, rest = url.partition(":")
    if not sep or scheme.lower() not in MAVLINK_URL_SCHEMES or rest.startswith("//"):
        return ("'udpin:HOST:PORT' (schemes " + ", ".join(MAVLINK_URL_SCHEMES)
                + ") or a serial device ('/dev/ttyUSB0[,BAUD]', 'COM3')")
    _host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        return f"'{scheme}:HOST:PORT' with a port in [0, 65535]"
    return ""


def check_mavlink_url(source: str, key: str, url: str) -> None:
    """A :class:`ConfigError` naming ``key`` when :func:`mavlink_url_problem` finds one."""
    problem = mavlink_url_problem(url)
    if problem:
        raise _fail(source, key, problem, url)


def parse_config(data: Mapping[str, Any], source: str = "<config>") -> Config:
    """Validate a parsed TOML document (or a ``meta.json`` config) against the schema, then the
    cross-key rules; raise :class:`ConfigError` naming the first bad key."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a table of config sections, found {type(data).__name__}")
    data = _serial_baud_from_url(data, source)
    cfg = validate(Config, data, source)
    cfg = dataclasses.replace(cfg, source=source)
    _cross_checks(cfg, source)
    return cfg


def _serial_baud_from_url(data: Mapping[str, Any], source: str) -> Mapping[str, Any]:
    """One baud, from one place: a serial ``imu.url`` with ``,BAUD`` is what pymavlink opens the port
    at, so it is ``imu.serial_baud`` (the link-load check uses it); a file giving both, different, is
    refused. Returns ``data`` with the URL's baud filled in."""
    imu = data.get("imu")
    url = imu.get("url") if isinstance(imu, Mapping) else None
    baud_in_url = url_baud(url) if isinstance(url, str) else None
    if baud_in_url is None or not isinstance(imu, Mapping):
        return data
    given = imu.get("serial_baud")
    if given is not None and given != baud_in_url:
        raise _fail(source, "imu.serial_baud", f"{baud_in_url}, the baud in imu.url = {url!r} (give the baud "
                    "once: the URL's is the one the port opens at)", given)
    return {**data, "imu": {**imu, "serial_baud": baud_in_url}}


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


def revalidated(cfg: Config) -> Config:
    """``cfg`` (built with ``dataclasses.replace``, e.g. a scenario's overrides) checked against the
    schema and the cross-key rules again: a ConfigError naming the key when it no longer passes."""
    return parse_config(_to_toml(cfg), source=cfg.source)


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
        mode = p.stat().st_mode
        if not stat.S_ISREG(mode):       # a FIFO would block the read forever, a device never end
            kind = "a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a file"
            raise ConfigError(f"{p}: cannot read {what}: expected a regular file, found {kind}")
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read {what}: {exc.strerror or exc}") from exc
    text = decode_utf8(raw, str(p))
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {_name_duplicate_key(exc, text)}") from exc
    except RecursionError:          # tomllib recurses once per nested array / inline table
        raise ConfigError(f"{p}: not valid {what}: arrays or tables nested too deeply "
                          f"(expected at most a few levels)") from None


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
    """Read and validate a TOML config file (default: the repository's ``config/agro.toml``); an
    overlay (``base = "../agro.toml"``, :mod:`firmware_py.config_overlay`) is merged on its base."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    return parse_config(load_raw(p), source=str(p))


def load_raw(path: str | Path | None = None) -> dict[str, Any]:
    """The TOML document as a dict (an overlay merged on its base), for tools that derive variants
    (scenarios, tests) and ``agro check-config --show-merged``."""
    return config_overlay.resolve(Path(path) if path is not None else DEFAULT_CONFIG_PATH, read_toml)
