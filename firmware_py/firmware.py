"""The firmware: one deterministic control cycle (:meth:`Firmware.step`), wired to IMU, drivers, clock.

One cycle at t = clock.now_ns() (docs/design.md §6), a short sequence of stages (firmware_py/stages.py
and the small methods below :meth:`Firmware._step`)::

    imu.poll → validity (age ≤ imu.max_age_ms, sample age ≤ imu.max_sample_age_ms, imu.fault_reason,
      finite; not armed: a reason to wait for, never a latched fault)
      → driver health (fault_reason, ready) → feedback freshness (every value used below —
        steering positions, hub velocities, and with reconfig steering the steering
        velocities — received at most can.feedback_timeout_ms ago) → estimate (x, ẋ from the IMU;
        δ1 = mean(steer1, steer3), δ2 = mean(steer2, steer4) from the steering joints'
        measured positions; AxisModel/Allocator updated in place only when δ moved by
        more than STEER_EPS_RAD) → state machine (arm / disarm from the ArmSource,
        drivers/arming.py)
      → [control.momentum.heading = "balance": yaw target, firmware_py/control/heading.py]
      → law (AIRBORNE only; zero otherwise) → clamp_axes(±body_torque_limit_nm; off with
        control.body_box = false)
      → Allocator → Limits → [control.steering.mode = "reconfig": + yaw-neutral spread
        torque ∓τσ on steering joints 1,3 / 2,4, firmware_py/steering.SpreadReconfig]
      → send_torques per driver (mapped by motor name)
      → drivers.poll → telemetry record

Fail-safe: every fault found in a cycle (stale/invalid IMU, driver fault_reason such as
heartbeat loss or bus-off, a failed send, an overrun burst, an exception anywhere in
the step) puts the state machine in FAULT *before* the torque of that cycle is chosen,
or — when found after sending (send failure, exception) — sends zero torque to every
driver again in the same cycle. FAULT is latched until :meth:`clear_fault` in a cycle
whose fault evaluation is clean. Not armed (IDLE, LANDED, FAULT), the IMU's conditions (stale,
sample too old, invalid burst, NaN) and non-finite wheel speeds are no fault but a reason not to
arm yet (:attr:`wait_code` / :attr:`wait_reason`, :meth:`arm_wait_text`) that clears by itself;
driver faults latch in any state. Receiving is not a fault source: an exception from a
driver's ``poll`` is counted (``receive_errors``) and the cycle goes on (a dead receive path
is found by the drivers' heartbeat timeout). Steering angles are checked before the
allocator sees them (firmware_py/feedback.py): a failing check blocks arming and is a
FEEDBACK_INVALID fault while ARMED/AIRBORNE. Every feedback value the allocation, the limits
or the spread reconfiguration use carries its receive time (``AxisFeedback.pos_rx_ns`` /
``vel_rx_ns``): one never received or older than ``can.feedback_timeout_ms`` blocks arming
(:meth:`Firmware.arm_blocker` names the axis and the age) and while ARMED/AIRBORNE is a
FEEDBACK_STALE fault, found by the first step after the deadline (zero torque that cycle).
A non-finite value from a drive is the driver's fault (drivers/can_driver.py), and a
non-finite wheel speed or steering angle is FEEDBACK_INVALID here as well.

Timing: the schedulers that call the step — the fixed grid of absolute deadlines and the
IMU-triggered loop — the GC policy and the telemetry writer live in firmware_py/loop.py;
:meth:`Firmware.run` delegates to the scheduler ``loop.imu_trigger`` selects. After every step
a scheduler reports the step's timing to :meth:`Firmware.count_deadline`:
``loop.overrun_fault_count`` consecutive overrunning cycles are a fault.

The step allocates no containers: every list is preallocated here and written in place.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Sequence

from drivers.arming import NO_ARM_COMMANDS, ArmSource
from drivers.can_rx import IoMeter, RxDrain
from drivers.imu import ImuSample, ImuSource
from drivers.motor import AxisFeedback, MotorDriver
from drivers.timebase import NEVER_NS
from firmware_py.clock import Clock
from firmware_py.config import Config
from firmware_py.control.base import AttitudeLaw, Reference
from firmware_py.control.heading import BalancedHeading
from firmware_py.errors import ConfigError
from firmware_py.estimator import AttitudeEstimator
from firmware_py.feedback import SteeringCheck
from firmware_py.limits import N_ACTUATORS, N_HUBS, STEERS, Limits, actuator_names
from firmware_py.loop import GcPolicy, GridLoop, ImuTriggeredLoop, TelemetryPump
from firmware_py.model import Allocator, AxisModel
from firmware_py.stages import (
    STEER_EPS_RAD,  # noqa: F401  (re-exported: the threshold the cycle documents)
    AttitudeEstimate,
    ImuValidity,
    SteeringEstimate,
    Verdict,
    box_body_torque,
    check_drivers,
)
from firmware_py.state_machine import FaultCode, State, StateMachine
from firmware_py.stats import LoopStats, StepParts
from firmware_py.steering import SpreadReconfig
from firmware_py.telemetry import Recorder, TelemetryRing

_INF = float("inf")
_AIRBORNE = State.AIRBORNE
_ARMED = State.ARMED
_FAULT = State.FAULT


def _bus_of(driver: MotorDriver) -> str:
    """The bus a driver's part of the receive is reported under (a non-CAN driver: its class)."""
    return str(getattr(driver, "bus_name", type(driver).__name__))


class _Route:
    """One driver and which allocator outputs go to its axes (in the driver's axis order)."""

    __slots__ = ("buf", "driver", "idx", "zeros")

    def __init__(self, driver: MotorDriver, idx: tuple[int, ...]) -> None:
        self.driver = driver
        self.idx = idx
        self.buf = [0.0] * len(idx)
        self.zeros = (0.0,) * len(idx)


class Firmware:
    """The airborne-attitude controller wired to its IMU, motor drivers and clock.

    ``telemetry_thread``: drain telemetry into ``recorder`` from a writer thread
    (default: only when the clock is not ``simulated``); otherwise each step drains
    synchronously, which keeps lockstep runs deterministic (:class:`TelemetryPump`).
    ``rate_guard_rad_s``: optional body-rate guard (see :func:`limits.guard_body_rates`).
    ``manage_gc``: ``agro run`` sets it — no cyclic collection while ARMED/AIRBORNE, start-up
    heap frozen (:class:`GcPolicy`, firmware_py/loop.py).
    ``arm_source``: where arm / disarm commands come from (:class:`drivers.arming.ArmSource`;
    default: ``imu`` when it is one, as MavlinkImu is, else none).
    ``rx_drains``: the buses read by a :class:`drivers.can_rx.RxDrain` (once per cycle, before the
    drivers' polls); ``io_meter``: the capture-time meter the flight-log taps add to.

    Every step's parts are timed (``time.perf_counter_ns``) into :attr:`parts`
    (:class:`~firmware_py.stats.StepParts`): ``mavlink_poll`` (the IMU poll and decode),
    ``send`` (torque frames), ``drain.<bus>`` (receive and decode, per bus), ``capture``
    (flight-log records of frames and MAVLink messages, taken out of the part it happened in),
    ``telemetry`` (the cycle record) and ``compute`` (the rest: checks, estimate, state machine,
    law, allocation); and frames ``rx.<bus>`` / ``tx`` per step.
    """

    def __init__(self, cfg: Config, imu: ImuSource, drivers: Sequence[MotorDriver], clock: Clock,
                 law: AttitudeLaw, recorder: Recorder | None = None, *,
                 telemetry_thread: bool | None = None, rate_guard_rad_s: float | None = None,
                 manage_gc: bool = False, stats_capacity: int = 65536,
                 rx_drains: Sequence[RxDrain] = (), io_meter: IoMeter | None = None,
                 arm_source: ArmSource | None = None) -> None:
        self.cfg = cfg
        self.imu = imu
        # arm / disarm commands (drivers/arming.py); default: the IMU link when it carries them
        # (MavlinkImu: COMPONENT_ARM_DISARM), else none
        self.arm_source: ArmSource = (arm_source if arm_source is not None
                                      else imu if isinstance(imu, ArmSource) else NO_ARM_COMMANDS)
        self.drivers = tuple(drivers)
        self.clock = clock
        self.law = law
        p = cfg.robot
        self.params = p
        self.period_ns = round(1e9 / cfg.control.rate_hz)
        self.max_age_ns = round(cfg.imu.max_age_ms * 1e6)
        self.feedback_timeout_ns = round(cfg.can.feedback_timeout_ms * 1e6)
        self.max_sample_age_ns = round(cfg.imu.max_sample_age_ms * 1e6)
        # control.body_box = false: no per-axis box, only the actuators' own limits: roll/pitch by the
        # hubs (Allocator, direction-preserving in roll/pitch), yaw clamped at what the joints give
        # (4 τ_steer,max); neither axis group's saturation scales the other down
        self.body_limit_nm = p.body_torque_limit_nm if cfg.control.body_box else _INF
        self.yaw_limit_nm = _INF if cfg.control.body_box else 4.0 * p.steer_torque_limit_nm
        self.rate_guard_rad_s = rate_guard_rad_s
        self.overrun_fault_count = cfg.loop.overrun_fault_count
        self.gc_policy = GcPolicy(manage_gc)
        self.imu_trigger = cfg.loop.imu_trigger     # which scheduler run() uses (firmware_py/loop.py)

        self.sample = ImuSample()
        self.model = AxisModel.nominal(p)
        self.allocator = Allocator.from_params(p, coupled_yaw=cfg.control.body_box)
        self.delta_rad = [math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])]
        self.law_state = law.new_state()
        self.ref = Reference()
        self.sm = StateMachine(cfg.state_machine)
        self.limits = Limits.from_config(cfg)
        # control.steering.mode = "reconfig": yaw-neutral spread torque on the steering joints
        self.spread: SpreadReconfig | None = None
        if cfg.control.steering.mode == "reconfig":
            self.spread = SpreadReconfig(p, cfg.control.steering, cfg.control.period_s, self.body_limit_nm,
                                         min(self.limits.torque_limit_nm[STEERS]))
        # control.momentum.heading = "balance" (sbs with the budget): the yaw target is the heading at
        # which the hub pairs share the body's momentum (firmware_py/control/heading.py), not 0
        mc = cfg.control.momentum
        balance = mc.enabled and mc.heading == "balance" and law.name == "sbs"
        self.heading: BalancedHeading | None = BalancedHeading(mc, p) if balance else None
        self.body_nm = [0.0, 0.0, 0.0]
        # control.estimator.kind = "kalman": the law sees the filtered, latency-compensated state
        # the filter propagates over the measured sample age, up to imu.max_sample_age_ms (a fault beyond)
        self.estimator = (AttitudeEstimator(cfg.control.estimator, cfg.control.period_s,
                                            cfg.imu.max_sample_age_ms * 1e-3)
                          if cfg.control.estimator.kind == "kalman" else None)
        # the state the law uses this cycle (the estimator's lists or the sample's), also for telemetry
        self.attitude_est = AttitudeEstimate(self.estimator, self.sample)
        self.actuator_nm = [0.0] * N_ACTUATORS
        self.wheel_speed_rad_s = [0.0] * N_HUBS
        self.sat_scale = 1.0
        self.limit_flags = 0

        self.names = actuator_names(cfg)
        self.steer_check = SteeringCheck(self.names[STEERS], p.steer_min_deg, p.steer_max_deg,
                                         p.min_allocation_conditioning)
        self._routes, self._fb = self._map_axes(self.names, self.drivers)
        self._steer_fb = self._fb[STEERS]
        # the cycle's stages (firmware_py/stages.py): the validity stages write one verdict
        self.verdict = Verdict()
        self.imu_validity = ImuValidity(self.max_age_ns, self.max_sample_age_ns)
        self.steering_est = SteeringEstimate(self._fb, self._steer_fb, self.steer_check, p, self.model,
                                             self.allocator, self.delta_rad, self.wheel_speed_rad_s)
        # the first feedback value found missing or older than can.feedback_timeout_ms this cycle
        # (_stale_feedback): actuator index (-1 none), position (True) or velocity, its receive time
        self.stale_axis = -1
        self._stale_pos = False
        self._stale_rx_ns = -1
        self._stale_now_ns = 0
        self.stats = LoopStats(stats_capacity)
        # per-part step timing (class docstring): one drain slot per bus that carries a driver
        self.rx_drains = tuple(rx_drains)
        self.io_meter = io_meter if io_meter is not None else IoMeter()
        bus_names = tuple(dict.fromkeys([dr.name for dr in self.rx_drains]
                                        + [_bus_of(d) for d in self.drivers]))
        self.parts = StepParts(("mavlink_poll", "send", "capture", "telemetry", "compute",
                                *(f"drain.{b}" for b in bus_names)),
                               (*(f"rx.{b}" for b in bus_names), "tx"), stats_capacity)
        self._drain_slot = tuple(bus_names.index(dr.name) for dr in self.rx_drains)
        self._route_slot = tuple(bus_names.index(_bus_of(r.driver)) for r in self._routes)
        self._tx_per_step = sum(len(r.idx) for r in self._routes)
        self._n_bus = len(bus_names)
        # overrun policy (count_deadline): the run of consecutive late cycles, and what each part
        # cost over it (for the fault text)
        self.overrun_bound_ns = self.max_age_ns
        self.min_overrun_cycles = max(2, self.overrun_fault_count)
        self._behind_from_ns = 0
        self._run_part_ns = [0] * len(self.parts.part_names)
        self._run_cycles = 0
        self.overrun_reason = ""
        self.ring = TelemetryRing(cfg.loop.telemetry_ring)
        if telemetry_thread is None:
            telemetry_thread = not clock.simulated
        self.telemetry = TelemetryPump(self.ring, recorder, telemetry_thread)

        # What the status line and tests read (written by the loop only).
        self.cycle = 0
        self.state = State.IDLE
        self.fault_now = 0              # this cycle's fault evaluation (0 = clean)
        self.imu_age_ns = NEVER_NS      # receive → step delay of the attitude the step used
        self.imu_sample_age_ns = NEVER_NS  # age of that sample itself (its autopilot time stamp)
        self.max_abs_torque_nm = 0.0    # max |actuator torque| since the status thread last reset it
        self.exceptions = 0
        self.last_exception = ""
        self.send_failures = 0
        self.last_send_error = ""
        self.receive_errors = 0         # exceptions from a driver's poll (counted, not a fault)
        # before arming an unmet input condition is a reason not to arm yet, never a latched fault:
        # the code and reason of this cycle's (0 / '' when none), for the status line
        self.wait_code = 0
        self.wait_reason = ""
        self._overrun_burst = False
        self._started = False
        self._shut = False
        self._clear_req = False
        # Called last by shutdown() (e.g. closing buses the assembly opened); must not raise.
        self.on_shutdown: list[Callable[[], object]] = []
        # The two schedulers that call step() (firmware_py/loop.py); run() picks one.
        self.grid_loop = GridLoop(self)
        self.imu_loop = ImuTriggeredLoop(self, cfg.loop)

    @property
    def recorder(self) -> Recorder | None:
        """Where the telemetry goes (may be set after construction: then drained by the cycle)."""
        return self.telemetry.recorder

    @recorder.setter
    def recorder(self, recorder: Recorder | None) -> None:
        self.telemetry.recorder = recorder

    # ----------------------------------------------------------- wiring ---
    @staticmethod
    def _map_axes(names: tuple[str, ...], drivers: tuple[MotorDriver, ...]
                  ) -> tuple[tuple[_Route, ...], tuple[AxisFeedback, ...]]:
        pos = {n: i for i, n in enumerate(names)}
        fb: list[AxisFeedback | None] = [None] * len(names)
        routes = []
        for d in drivers:
            idx = []
            if len(d.names) != len(d.feedback):
                raise ConfigError(f"driver {type(d).__name__}: {len(d.names)} names but "
                                  f"{len(d.feedback)} feedback objects")
            for name, f in zip(d.names, d.feedback, strict=True):
                if name not in pos:
                    raise ConfigError(f"driver axis {name!r}: not a configured motor "
                                      f"(have: {', '.join(names)})")
                i = pos[name]
                if fb[i] is not None:
                    raise ConfigError(f"motor {name!r}: driven by more than one driver axis")
                fb[i] = f
                idx.append(i)
            routes.append(_Route(d, tuple(idx)))
        missing = [n for n, f in zip(names, fb, strict=True) if f is None]
        if missing:
            raise ConfigError(f"motor {missing[0]!r}: no driver axis drives it "
                              f"(missing: {', '.join(missing)})")
        return tuple(routes), tuple(f for f in fb if f is not None)

    def arm_blocker(self) -> str:
        """'' or why the motor feedback currently refuses arming: the steering check (joint, value and
        limit), else a value missing or older than can.feedback_timeout_ms (axis and age)."""
        sc = self.steer_check
        if sc.problem:
            f1, f2, f3, f4 = self._steer_fb
            return sc.message(0.5 * (f1.pos_rad + f3.pos_rad), 0.5 * (f2.pos_rad + f4.pos_rad))
        return self.stale_text()

    def _stale_feedback(self, now: int) -> int:
        """The first actuator (allocator order) whose used feedback value is missing or older than
        can.feedback_timeout_ms at ``now``, or -1: hub velocities (wheel-speed taper), steering
        positions (steering check, allocation) and, with the spread reconfiguration, steering
        velocities (which no other check covers, so their finiteness too; non-finite hub velocities
        and steering positions are FEEDBACK_INVALID below). Allocates nothing; :meth:`stale_text`
        formats the finding."""
        t = self.feedback_timeout_ns
        fb = self._fb
        for k in range(N_HUBS):
            rx = fb[k].vel_rx_ns
            if rx < 0 or now - rx > t:
                self._stale_pos, self._stale_rx_ns, self._stale_now_ns = False, rx, now
                return k
        spread = self.spread is not None
        for k in range(N_HUBS, N_ACTUATORS):
            f = fb[k]
            rx = f.pos_rx_ns
            if rx < 0 or now - rx > t:
                self._stale_pos, self._stale_rx_ns, self._stale_now_ns = True, rx, now
                return k
            if spread:
                rx = f.vel_rx_ns
                v = f.vel_rad_s
                if rx < 0 or now - rx > t or not -_INF < v < _INF:   # the spread's own NaN guard is
                    self._stale_pos, self._stale_rx_ns, self._stale_now_ns = False, rx, now   # no fault
                    return k
        return -1

    def stale_text(self) -> str:
        """'' or the last cycle's missing / stale feedback value: motor, quantity, age, timeout."""
        k = self.stale_axis
        if k < 0:
            return ""
        what = "position" if self._stale_pos else "velocity"
        limit = f"can.feedback_timeout_ms = {self.feedback_timeout_ns / 1e6:g}"
        if self._stale_rx_ns < 0:
            return f"{self.names[k]}: no {what} feedback received yet ({limit})"
        age_ms = (self._stale_now_ns - self._stale_rx_ns) / 1e6
        if age_ms * 1e6 <= self.feedback_timeout_ns:   # fresh, so it was the value (spread: velocity)
            value = self._fb[k].pos_rad if self._stale_pos else self._fb[k].vel_rad_s
            return f"{self.names[k]}: {what} feedback {value} is not finite"
        return f"{self.names[k]}: {what} feedback stale, last received {age_ms:.1f} ms ago ({limit})"

    def arm_wait_text(self) -> str:
        """Why a pending arm has not happened yet, the most specific reason first ('' when nothing
        holds it): a steering refusal, what the IMU link waits for (no autopilot, no stream, rate not
        yet honoured), an IMU / feedback condition of this cycle, a driver not ready. Allocates: for
        the status line and the exit report."""
        blocker = self.arm_blocker()
        if blocker:
            return blocker                    # (names the steering joints itself)
        imu_text = self.imu.arm_block_text()
        if imu_text:
            return f"imu: {imu_text}"
        if self.wait_code:
            text = f"{FaultCode(self.wait_code).name}: {self.wait_reason}"
            if self.wait_code == FaultCode.IMU_STALE:
                text += (f" (received {self.imu_age_ns / 1e6:.1f} ms ago, imu.max_age_ms = "
                         f"{self.cfg.imu.max_age_ms:g}; sampled {self.imu_sample_age_ns / 1e6:.1f} ms ago, "
                         f"imu.max_sample_age_ms = {self.cfg.imu.max_sample_age_ms:g})"
                         if self.imu_age_ns < NEVER_NS else " (nothing received)")
            elif self.wait_code == FaultCode.IMU_INVALID:
                detail = self.imu.fault_detail(latched=False)
                if detail:
                    text += f" [{detail}]"
            return text
        for rt in self._routes:
            if not rt.driver.ready:
                return f"driver {', '.join(rt.driver.names)} not ready"
        s = self.sample
        if s.accel_age_ns(self.clock.now_ns()) > self.max_age_ns:
            return "imu: no fresh acceleration (HIGHRES_IMU / SCALED_IMU) yet"
        return ""

    # --------------------------------------------------------- commands ---
    def arm(self) -> None:
        """Request ARMED (waits until the IMU is fresh and all drivers are ready)."""
        self.sm.request_arm()

    def disarm(self) -> None:
        self.sm.request_disarm()

    def launch(self) -> None:
        """Explicit 'airborne now' (from ARMED)."""
        self.sm.request_launch()

    def clear_fault(self) -> None:
        """Clear a latched FAULT; honoured in the next cycle if no fault cause remains.

        Drivers latch their own faults until restarted, so the clearing cycle first restarts
        the start-up sequence of every driver that reports a fault (a dead bus or motor then
        faults again when its heartbeat timeout runs out); arming waits until all are ready.
        """
        self._clear_req = True

    # --------------------------------------------------------- lifecycle ---
    def start(self) -> None:
        """Open the IMU and begin every driver's start-up sequence (may block; not in the loop)."""
        if self._started:
            return
        self.gc_policy.start()          # before the drivers' start-up clocks begin
        self.imu.open()
        self.telemetry.start()
        now = self.clock.now_ns()
        for d in self.drivers:
            d.start(now)
        self._started = True

    def shutdown(self) -> None:
        """Zero torque and idle on every driver, close IMU and recorder. Never raises."""
        if self._shut:
            return
        self._shut = True
        for r in self._routes:
            with contextlib.suppress(Exception):
                r.driver.send_torques(r.zeros, self.clock.now_ns())
            with contextlib.suppress(Exception):
                r.driver.safe_stop()
        with contextlib.suppress(Exception):
            self.imu.close()
        self.telemetry.stop()
        for fn in self.on_shutdown:
            with contextlib.suppress(Exception):
                fn()
        self.gc_policy.stop()

    # ------------------------------------------------------------ cycle ---
    def step(self) -> State:
        """One control cycle at ``clock.now_ns()``; never raises (an exception is a FAULT)."""
        now = self.clock.now_ns()
        try:
            return self._step(now)
        except Exception as exc:
            self._on_exception(now, exc)
            return self.state

    def _step(self, now: int) -> State:
        """The cycle, stage by stage (firmware_py/stages.py); the timing points of :attr:`parts`
        are the stage boundaries: ``mavlink_poll`` = the IMU poll, ``compute`` = validity through
        limits, ``send``, ``drain.<bus>`` = receive, ``telemetry`` = record."""
        s = self.sample
        sm = self.sm
        pc = time.perf_counter_ns
        meter = self.io_meter
        part = self.parts.part_ns
        c_start = meter.capture_ns
        t_start = pc()
        self.imu.poll(now, s)
        t_mav = pc()
        c_mav = meter.capture_ns
        part[0] = t_mav - t_start - (c_mav - c_start)       # mavlink_poll
        self._take_clear_request(now)

        # ---- validity (IMU, drivers, feedback freshness) → estimate (steering, attitude) → state
        prev = sm.state
        active = prev is _ARMED or prev is _AIRBORNE
        v = self.verdict
        v.reset()
        iv = self.imu_validity
        iv.check(v, s, self.imu.fault_reason(), now, active)
        self.imu_age_ns = iv.age_ns
        self.imu_sample_age_ns = iv.sample_age_ns
        all_ready = check_drivers(v, self.drivers, now, active, self._overrun_burst, self.overrun_reason)
        stale = self.stale_axis = self._stale_feedback(now)
        if stale >= 0 and active and not v.fault:
            v.fault, v.reason = FaultCode.FEEDBACK_STALE, self.stale_text()
        steer_bad = self.steering_est.update(v, active)
        est = self.attitude_est
        est.update(s, now, iv.sample_age_ns, self.model, not v.fault and not v.wait_code)
        state = self._decide_state(now, prev, all_ready and not steer_bad and stale < 0)

        # ---- law → box → allocation → limits (torque only when AIRBORNE)
        if state is _AIRBORNE:
            self._torque(now, est.x, est.xdot)
        else:
            self._zero_torque()

        # ---- send → receive → record
        self._send(now)
        self._receive(now)
        t_rec = pc()
        c_rec = meter.capture_ns
        self._record(now)
        t_end = pc()
        part[3] = t_end - t_rec - (meter.capture_ns - c_rec)    # telemetry
        part[2] = meter.capture_ns - c_start                     # capture
        other = part[0] + part[1] + part[2] + part[3]
        for b in range(self._n_bus):
            other += part[5 + b]
        part[4] = t_end - t_start - other                        # compute
        self.parts.record()
        self.cycle += 1
        return self.state

    # ----------------------------------------------------------- stages ---
    def _take_clear_request(self, now: int) -> None:
        """clear_fault() from another thread: restart faulted drivers, then the state machine clears
        in the next clean evaluation."""
        if self._clear_req:
            self._clear_req = False
            sm = self.sm
            if sm.state is _FAULT:
                for rt in self._routes:
                    if rt.driver.fault_reason(now):
                        rt.driver.start(now)
                sm.request_clear()

    def _decide_state(self, now: int, prev: State, feedback_ok: bool) -> State:
        """State: the arm/disarm command (:class:`drivers.arming.ArmSource`), the arming condition
        (drivers ready, feedback usable and fresh, no fault or wait reason, IMU age ≤ imu.max_age_ms,
        accel fresh, the IMU source's own condition) and |accel| into the state machine."""
        v = self.verdict
        self.fault_now = v.fault
        self.wait_code = v.wait_code
        self.wait_reason = v.wait_reason
        sm = self.sm
        req = self.arm_source.take_arm_request()
        if req > 0:
            sm.request_arm()
        elif req < 0:
            sm.request_disarm()
        iv = self.imu_validity
        fresh = iv.accel_fresh
        can_arm = (feedback_ok and not v.fault and not v.wait_code and iv.age_ns <= self.max_age_ns
                   and fresh and self.imu.ready_to_arm)
        acc = self.sample.accel_m_s2
        acc_norm = math.sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]) if fresh else 0.0
        state = sm.update(now, v.fault, v.reason, acc_norm, fresh, can_arm)
        self.state = state
        if state is not prev:
            self._on_transition(prev, state)
        return state

    def _torque(self, now: int, x: list[float], xdot: list[float]) -> None:
        """AIRBORNE: law → box → allocation (hub scale s; without the box it leaves yaw alone) →
        limits → [reconfig: spread torque on the steering joints, after Limits: it keeps every joint
        within its limit itself]."""
        body = self.body_nm
        act = self.actuator_nm
        if self.heading is not None:
            # the budget's roll/pitch clip bits of the last step (1, 2): the wheels bound the landing
            binding = (getattr(self.law, "budget_flags", 0) & 3) != 0
            self.heading.update(x, xdot, self.model, self.ref, binding)
        self.law.step(x, xdot, self.ref, self.model, self.law_state, body)
        box_body_torque(body, self.body_limit_nm, self.yaw_limit_nm, self.rate_guard_rad_s, xdot)
        ss = self.sat_scale = self.allocator.allocate(body, act)
        self.attitude_est.applied(body, ss)
        self.limit_flags = self.limits.apply(act, self.wheel_speed_rad_s)
        spread = self.spread
        if spread is not None:
            rf = self.ref.x
            spread.step(now, rf[0] - x[0], rf[1] - x[1], xdot, self._steer_fb, self.model.j1[0],
                        self.model.j1[1], act)
        m = self.max_abs_torque_nm
        for i in range(N_ACTUATORS):
            a = act[i] if act[i] >= 0.0 else -act[i]
            if a > m:
                m = a
        self.max_abs_torque_nm = m

    def _zero_torque(self) -> None:
        """Not AIRBORNE: zero body and actuator torque (and zero applied torque for the estimator)."""
        body = self.body_nm
        act = self.actuator_nm
        for i in range(3):
            body[i] = 0.0
        for i in range(N_ACTUATORS):
            act[i] = 0.0
        self.sat_scale = 1.0
        self.limit_flags = 0
        et = self.attitude_est.tau_nm
        et[0] = et[1] = et[2] = 0.0

    def _send(self, now: int) -> None:
        """Send: each driver its axes' torques (mapped by motor name); a failure is a CAN_SEND fault
        and zero torque goes out again this cycle."""
        pc = time.perf_counter_ns
        meter = self.io_meter
        act = self.actuator_nm
        t_send = pc()
        c_send = meter.capture_ns
        for rt in self._routes:
            buf, idx = rt.buf, rt.idx
            for j in range(len(idx)):
                buf[j] = act[idx[j]]
            try:
                rt.driver.send_torques(buf, now)
            except Exception as exc:
                self._send_failed(now, exc)
        self.parts.part_ns[1] = pc() - t_send - (meter.capture_ns - c_send)     # send
        sm = self.sm
        if sm.state is not _FAULT:
            for rt in self._routes:
                r = rt.driver.fault_reason(now)
                if r:  # e.g. the send just failed inside the driver (bus-off)
                    sm.force_fault(now, FaultCode.CAN_SEND, r)
                    self._zero_all(now)
                    break
        self.state = sm.state

    def _receive(self, now: int) -> None:
        """Receive feedback for the next cycle: each fast bus drained once (drivers.can_rx), then
        every driver polls (its own bus on the generic path). An exception while receiving is
        garbage, not a fault: a dead receive path is found by the drivers' heartbeat timeout."""
        pc = time.perf_counter_ns
        meter = self.io_meter
        part = self.parts.part_ns
        nb = self._n_bus
        count = self.parts.count
        for b in range(nb):
            part[5 + b] = 0
            count[b] = 0
        for dr, b in zip(self.rx_drains, self._drain_slot, strict=True):
            t_b = pc()
            c_b = meter.capture_ns
            try:
                count[b] += dr.drain(now)
            except Exception:
                self.receive_errors += 1
            part[5 + b] += pc() - t_b - (meter.capture_ns - c_b)
        for rt, b in zip(self._routes, self._route_slot, strict=True):
            t_b = pc()
            c_b = meter.capture_ns
            try:
                count[b] += rt.driver.poll(now)
            except Exception:
                self.receive_errors += 1
            part[5 + b] += pc() - t_b - (meter.capture_ns - c_b)
        count[nb] = self._tx_per_step

    # ---------------------------------------------------------- helpers ---
    def _on_transition(self, prev: State, state: State) -> None:
        if state is _FAULT:
            self.imu.latch_detail()     # keep the IMU's fault window as it is now
        if state is _AIRBORNE:
            self.law_state.reset()          # a new flight starts with L̂ = 0
            self.ref.set_level()
            if self.spread is not None:
                self.spread.reset()
            if self.heading is not None:
                self.heading.reset()
        self.gc_policy.on_state(state)

    def _zero_all(self, now: int) -> None:
        """Zero torque to every driver, ignoring failures (fault path)."""
        for i in range(N_ACTUATORS):
            self.actuator_nm[i] = 0.0
        for i in range(3):
            self.body_nm[i] = 0.0
        for rt in self._routes:
            with contextlib.suppress(Exception):
                rt.driver.send_torques(rt.zeros, now)

    def _send_failed(self, now: int, exc: Exception) -> None:
        self.send_failures += 1
        self.last_send_error = f"{type(exc).__name__}: {exc}"
        self.sm.force_fault(now, FaultCode.CAN_SEND, self.last_send_error)
        self.state = _FAULT
        self._zero_all(now)

    def _on_exception(self, now: int, exc: Exception) -> None:
        """Last resort: any exception in the step → FAULT and zero torque, no crash."""
        self.exceptions += 1
        self.last_exception = f"{type(exc).__name__}: {exc}"
        try:
            self.sm.force_fault(now, FaultCode.EXCEPTION, self.last_exception)
        except Exception:  # pragma: no cover - force_fault only assigns attributes
            self.sm.state = _FAULT
        self.state = _FAULT
        self.fault_now = FaultCode.EXCEPTION
        self._zero_all(now)
        with contextlib.suppress(Exception):
            self._record(now)
        self.cycle += 1

    def _record(self, now: int) -> None:
        ring = self.ring
        rec = ring.slot()
        if rec is not None:
            s = self.sample
            rec.t_ns = now
            rec.cycle = self.cycle
            rec.state = self.state
            rec.fault_code = self.sm.fault_code
            rec.attitude_rad[:] = s.attitude_rad
            rec.rates_rad_s[:] = s.rates_rad_s
            est = self.attitude_est
            rec.est_attitude_rad[:] = est.x
            rec.est_rates_rad_s[:] = est.xdot
            rec.body_cmd_nm[:] = self.body_nm
            rec.actuator_nm[:] = self.actuator_nm
            rec.steer_rad[:] = self.delta_rad
            rec.wheel_speed_rad_s[:] = self.model.wheel_speed_rad_s
            rec.sat_scale = self.sat_scale
            rec.limit_flags = self.limit_flags
            rec.overruns = self.stats.overruns
            age = self.imu_age_ns
            rec.imu_age_ns = age if age < NEVER_NS else -1
            ring.commit()
        self.telemetry.after_cycle()

    # ------------------------------------------------------------- loop ---
    def run(self, max_cycles: int | None = None, stop: threading.Event | None = None) -> LoopStats:
        """Run cycles until ``max_cycles`` or ``stop``: on the fixed grid (:class:`GridLoop`) or,
        with ``loop.imu_trigger``, on each new IMU sample (:class:`ImuTriggeredLoop`).

        Calls :meth:`start` first if needed; does not call :meth:`shutdown` (the caller decides
        when the axes go idle). ``run(n); run(m)`` is exactly ``run(n + m)``. Returns the loop
        statistics.
        """
        self.start()
        loop = self.imu_loop if self.imu_trigger else self.grid_loop
        return loop.run(max_cycles, stop)

    @property
    def watchdog_steps(self) -> int:
        """IMU-triggered loop: steps the watchdog started (no new sample)."""
        return self.imu_loop.watchdog_steps

    @property
    def imu_watchdog_ns(self) -> int:
        """IMU-triggered loop: the watchdog steps this long after the previous step's start."""
        return self.imu_loop.watchdog_ns

    def count_deadline(self, missed: int, t1: int) -> None:
        """Count a step that ended at ``t1`` having missed ``missed`` deadlines (0: on time); the
        schedulers (firmware_py/loop.py) call it after every step.

        A late cycle is not a fault: the estimator integrates the real dt. The loop *not keeping
        up* is: a run of consecutive late cycles (at least :attr:`min_overrun_cycles` = max(2,
        ``loop.overrun_fault_count``)) that has lasted longer than :attr:`overrun_bound_ns` =
        ``imu.max_age_ms`` — the run is measured from one period before its first late step ended
        to the end of this one, i.e. the time the motors have held a torque computed from older data
        than the IMU check accepts as input. That is a FAULT with zero torque sent at once, whose text
        names the part of the step that took the most time over the run (:attr:`parts`)."""
        stats = self.stats
        if missed == 0:
            stats.on_time()
            self._overrun_burst = False
            self._run_cycles = 0
            return
        stats.overrun(missed)
        acc = self._run_part_ns
        part = self.parts.part_ns
        if self._run_cycles == 0:
            self._behind_from_ns = t1 - self.period_ns
            for i in range(len(acc)):
                acc[i] = 0
        self._run_cycles += 1
        for i in range(len(acc)):
            acc[i] += part[i]
        behind = t1 - self._behind_from_ns
        if (stats.consecutive_overruns >= self.min_overrun_cycles and behind > self.overrun_bound_ns
                and not self._overrun_burst):
            self._overrun_burst = True
            self.overrun_reason = self._overrun_text(behind)
            self.sm.force_fault(t1, FaultCode.OVERRUN, self.overrun_reason)
            self.state = _FAULT
            self._zero_all(t1)

    def _overrun_text(self, behind_ns: int) -> str:
        """The fault text (fault path only: allocates)."""
        acc = self._run_part_ns
        names = self.parts.part_names
        n = max(1, self._run_cycles)
        k = max(range(len(acc)), key=acc.__getitem__)
        total = sum(acc)
        return (f"overrun burst: the loop could not keep up for {behind_ns / 1e6:.1f} ms "
                f"(> imu.max_age_ms {self.overrun_bound_ns / 1e6:g}; "
                f"{self._run_cycles} late cycles in a row); "
                f"slowest part {names[k]}: {acc[k] / n / 1e3:.0f} us of {total / n / 1e3:.0f} us per step")
