"""``agro hil serve``: the simulated robot as a real-time service on a robot config's own endpoints.

One process, one 1 kHz loop on absolute CLOCK_MONOTONIC deadlines (serve clock t, ns since start):

    t_k: robot advances [t_{k-1}, t_k) with the torques taken at t_{k-1} (ZOH, only while a throw
    runs) → encoder feedback → the simulated drivers drain the firmware's frames and answer
    (heartbeats, encoder estimates) → the autopilot samples the robot's truth and streams
    ATTITUDE / HIGHRES_IMU, answers COMMAND_LONG with COMMAND_ACK, sends HEARTBEAT at 1 Hz.

CAN: the config's ``[[can.bus]]`` URIs (``socketcan:``, ``udp_multicast:``, ``virtual:``), each
answered as the configured motors of that bus (:class:`~hil.runners.rig.MotorRig`): ODrives (CANSimple:
heartbeats, encoder estimates) and CubeMars AK motors (MIT: a reply to every frame). ``--skip-nodes``
leaves motors to real hardware on the bus: the simulated axis still reads the firmware's
setpoints (the plant applies them, as the real motor does) but never sends a frame (an ODrive's
heartbeats and estimates, an AK motor's replies: the real drive sends its own).

Phases: WAIT (until every served axis is in closed loop — an ODrive commanded to
CLOSED_LOOP_CONTROL, an AK motor put in motor mode — and the firmware asked for its IMU
streams, at most ``wait_s``; else :class:`FirmwareNotSeenError` names what never appeared)
→ READY (:data:`READY_S`: the firmware arms; the autopilot sends the GCS's
COMPONENT_ARM_DISARM) → THROW (the scenario's run clock tt = t − origin: held still until
release_s, released, flown with the scenario's faults and realism until impact + 50 ms) →
the next throw (new robot, re-armed after :data:`GAP_S`) or the end.

Judging from this side of the wire only (so it does not depend on the firmware's exit code or
its log): control start = the first tick after release at which any axis holds a non-zero
torque setpoint (the firmware commands torque only while AIRBORNE; an AK motor's zero command
is ½ LSB off zero, :func:`zero_torque_nm`); FAULT = from the first tick
after control start at which every axis' setpoint is zero and stays zero until impact. The
per-tick state series built that way feeds the same :class:`~hil.runners.lockstep.HilResult` evaluation
as lockstep. Frames lost: the firmware's torque frames per node should be equal in number on a
bus (one per cycle each); lost = Σ (most − this node's) + the frames a scenario's ``can_drop``
dropped here. ``overruns`` = serve's own ticks that started more than one period late.
"""

from __future__ import annotations

import math
import select
import signal
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import can

from drivers import cansimple as cs
from drivers import protocols
from drivers.bus_wrapper import ForwardingBus
from drivers.can_bus import open_bus
from drivers.protocols import TorqueFrames
from drivers.specs import MotorConfig
from drivers.timebase import NEVER_NS
from firmware_py.clock import MonotonicClock
from firmware_py.config import Config
from firmware_py.errors import AgroError
from firmware_py.limits import actuator_names
from firmware_py.rt import RtReport
from firmware_py.state_machine import State
from hil.robot.body import SimRobot
from hil.robot.imu_sim import ImuFault
from hil.robot.mit_sim import SimMit
from hil.robot.peers import PEERS
from hil.runners.lockstep import FlightSeries, HilResult
from hil.runners.rig import MotorRig, fault_window_ns, imu_sim_config, rig_realtime
from hil.runners.serve_link import Autopilot, served_url
from hil.scenario import Scenario

READY_S = 0.15           # arm command → throw clock 0 (short: a stall while ARMED is a FAULT)
GAP_S = 1.0              # end of one throw → the next throw's clock 0 (picked up, re-armed)
SPLIT_MARGIN_NS = 100_000  # no split this close to the next tick: the tick takes the frames
BURST_WAIT_S = 40e-6       # after the first frame of a burst, before draining
_NO_FDS: list[int] = []
LINGER_S = 0.5           # after the last throw: keep answering while the firmware stops
_CL = int(cs.AxisState.CLOSED_LOOP_CONTROL)


class ServeArgumentError(AgroError, ValueError):
    """A flag of ``agro hil serve`` / ``agro bench --soak`` that does not fit the config or scenario
    (the message names the flag, the value and what was expected)."""


class FirmwareNotSeenError(AgroError):
    """The firmware did not appear within ``--wait`` (the message says which part)."""


class ServeInterruptedError(AgroError):
    """Ctrl-C / SIGTERM before the last throw was judged (``throws`` holds the judged ones)."""

    def __init__(self, message: str, throws: list[HilResult]) -> None:
        super().__init__(message)
        self.throws = throws


@dataclass(frozen=True)
class ServeOptions:
    seed: int = 0
    wait_s: float = 30.0
    mavlink_url: str | None = None          # the autopilot's end; None: served_url(imu.url)
    only_nodes: tuple[str, ...] = ()
    skip_nodes: tuple[str, ...] = ()
    repeat: int = 1
    record: bool = False
    realtime: bool = True                   # SCHED_FIFO + mlockall + no collector pauses (False: tests)
    sched_priority: int | None = None       # SCHED_FIFO of serve's loop; None: loop.sim_sched_priority
    watchdog_ms: float = 100.0              # the simulated ODrives' watchdog (0 = off)


def select_nodes(cfg: Config, only: Sequence[str], skip: Sequence[str]) -> tuple[str, ...]:
    """Names of the motors serve answers as; :class:`ServeArgumentError` naming the flag and the
    unknown name."""
    names = [m.name for m in cfg.motors]
    for flag, given in (("--only-nodes", only), ("--skip-nodes", skip)):
        for n in given:
            if n not in names:
                raise ServeArgumentError(f"{flag}: expected motor names of the config ({', '.join(names)}), "
                                 f"found {n!r}")
    if only and skip:
        raise ServeArgumentError("--only-nodes and --skip-nodes: give one of them")
    served = tuple(n for n in names if (n in only if only else n not in skip))
    if not served:
        raise ServeArgumentError(f"--skip-nodes: leaves no motor to serve ({', '.join(skip)})")
    return served


class WireBus(ForwardingBus):
    """Serve's end of one CAN bus: never sends for skipped motors, drops its own multicast echoes,
    counts the firmware's frames and (``record``) keeps every frame either side sent.

    Frames are told apart per protocol of the bus's motors: to an AK motor (MIT) every frame on
    its motor id is the firmware's (command or enter / exit motor mode / zero), and a reply is
    the frame on the master id whose byte 0 is that motor id; to an ODrive the CANSimple host
    commands on ``node_id << 5 | cmd``. A skipped motor's frames — an AK motor's replies, an
    ODrive's heartbeats and encoder estimates — are withheld (the real drive sends its own)."""

    def __init__(self, bus: can.BusABC, name: str, uri: str, motors: Sequence[MotorConfig],
                 silent: frozenset[str], now_ns: Callable[[], int], record: bool) -> None:
        super().__init__(bus, f"serve({uri})")
        self.name = name
        self.uri = uri
        mine = [m for m in motors if m.bus == name]
        self._torque = TorqueFrames(mine)
        # per protocol of this bus: its object, its motors' ids, the skipped ones' ids
        groups: dict[str, list[MotorConfig]] = {}
        for m in mine:
            groups.setdefault(m.protocol, []).append(m)
        self._protocols = tuple((protocols.protocol(name), frozenset(m.node_id for m in ms),
                                 frozenset(m.node_id for m in ms if m.name in silent))
                                for name, ms in groups.items())
        self._now = now_ns
        self._echoes = uri.startswith("udp_multicast:")      # that backend hears its own frames
        self._pending: Counter[tuple[int, bytes]] = Counter()
        self.record = record
        self.log: list[tuple[int, bool, int, bool, bytes]] = []   # t_ns, is_rx, id, extended, data
        self.rx_host = 0               # the firmware's command frames (to any node)
        self.rx_other = 0
        self.tx = 0
        self.withheld = 0              # frames of skipped nodes not sent
        self.drop_probability = 0.0
        self.dropped = 0
        self._rng_state = 0x9E3779B9
        self.torque_log: list[tuple[int, int, bytes]] | None = None   # during a throw: t, id, data
        self.torque_per_motor: Counter[str] = Counter()

    def _drop(self) -> bool:
        if self.drop_probability <= 0.0:
            return False
        # xorshift32: reproducible, no allocation
        x = self._rng_state
        x ^= (x << 13) & 0xFFFFFFFF
        x ^= x >> 17
        x ^= (x << 5) & 0xFFFFFFFF
        self._rng_state = x
        if x / 4294967296.0 < self.drop_probability:
            self.dropped += 1
            return True
        return False

    def silenced(self, msg: can.Message) -> bool:
        """True for a frame serve sends as a skipped motor (see the class docstring)."""
        if msg.is_extended_id:
            return False
        arb, data = msg.arbitration_id, msg.data
        for p, ids, silent in self._protocols:      # whose frame is it (an AK reply: byte 0)?
            node = p.frame_node(arb, data, True)
            if node in ids:
                return node in silent
        return False

    def is_host_frame(self, msg: can.Message) -> bool:
        """True for a frame the firmware sent to one of the motors (see the class docstring)."""
        if msg.is_extended_id or msg.is_error_frame:
            return False
        arb, data = msg.arbitration_id, msg.data
        for p, ids, _silent in self._protocols:
            if p.is_host_command(arb, data) and p.frame_node(arb, data, False) in ids:
                return True
        return False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.silenced(msg):
            self.withheld += 1
            return
        if self._drop():
            return
        self._bus.send(msg, timeout)
        self.tx += 1
        data = bytes(msg.data)
        if self._echoes:
            key = (msg.arbitration_id, data)
            self._pending[key] += 1
            if len(self._pending) > 4096:    # echoes not coming back: stop expecting them
                self._pending.clear()
                self._echoes = False
        if self.record:
            self.log.append((self._now(), False, msg.arbitration_id, msg.is_extended_id, data))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        while True:
            msg = self._bus.recv(timeout)
            if msg is None:
                return None
            data = bytes(msg.data)
            if self._echoes:
                key = (msg.arbitration_id, data)
                n = self._pending.get(key, 0)
                if n:
                    if n == 1:
                        del self._pending[key]
                    else:
                        self._pending[key] = n - 1
                    continue
            if self._drop():
                continue
            arb = msg.arbitration_id
            if self.is_host_frame(msg):
                self.rx_host += 1
                m = self._torque.motor(self.name, arb, data)
                if m is not None:
                    self.torque_per_motor[m.name] += 1
                    if self.torque_log is not None:
                        self.torque_log.append((self._now(), arb, data))
            else:
                self.rx_other += 1
            if self.record:
                self.log.append((self._now(), True, arb, msg.is_extended_id, data))
            return msg


@dataclass
class _Throw:
    index: int
    origin_ns: int
    robot: SimRobot
    series: FlightSeries = field(default_factory=FlightSeries)
    late_ticks: int = 0
    # from the arm command to the end of the throw (the firmware judges its inputs from then on)
    plant_steps_late: int = 0        # ticks that began more than one period late
    imu_frames_late: int = 0         # MAVLink frames written more than one period after their tick
    max_send_late_ns: int = 0        # worst lateness of a tick's MAVLink writes
    max_send_late_at_ns: int = 0     # ... at this serve-clock time
    first_stall_at_ns: int = NEVER_NS  # the first tick whose writes were a stall late (rig_stall_ns)
    max_late_ns: int = 0
    armed: bool = False
    max_work_ns: int = 0
    rx0: dict[str, int] = field(default_factory=dict)
    tx0: dict[str, int] = field(default_factory=dict)
    dropped0: int = 0
    wall0: float = 0.0
    # taken by Server._finish at the end of the throw (counters only: the loop goes on)
    end_ns: int = 0
    wall_s: float = 0.0
    torque_logs: dict[str, list[tuple[int, int, bytes]]] = field(default_factory=dict)
    counters: dict[str, Any] = field(default_factory=dict)


def _shifted(faults: Sequence[ImuFault], origin_s: float) -> list[ImuFault]:
    return [ImuFault(f.kind, f.start_s + origin_s, f.end_s + origin_s, f.value) for f in faults]


class Server:
    """The service (see the module docstring). ``run()`` returns one :class:`HilResult` per throw."""

    def __init__(self, cfg: Config, sc: Scenario, opts: ServeOptions,
                 on_throw: Callable[[HilResult], None] | None = None,
                 on_flown: Callable[[int], None] | None = None,
                 on_rt: Callable[[RtReport], None] | None = None) -> None:
        """``on_flown(n)``: inside the loop, as throw n (from 1) ends (keep it to a line of output);
        ``on_throw(result)``: each throw's result, once the loop has ended; ``on_rt(report)``: once,
        after the real-time set-up (before the loop), with what was and was not applied."""
        self.cfg = cfg
        self.sc = sc
        self.opts = opts
        self.on_throw = on_throw
        self.on_flown = on_flown
        self.on_rt = on_rt
        self.rt: RtReport | None = None
        self.sched_priority = serve_priority(cfg, opts.sched_priority)
        self.stall_ns = rig_stall_ns(cfg)
        if any(f.kind == "bus_off" for f in sc.faults):
            raise AgroError(f"scenario {sc.name}: a bus_off fault acts on the firmware's own CAN "
                            f"controller and cannot be served (use agro hil --mode lockstep)")
        if opts.repeat > 1 and sc.expect.outcome == "fault_zero_torque":
            raise ServeArgumentError(f"--repeat: scenario {sc.name} ends in a latched FAULT, which the "
                                     f"firmware must have cleared before another throw; expected --repeat 1, "
                                     f"found {opts.repeat}")
        self.served = select_nodes(cfg, opts.only_nodes, opts.skip_nodes)
        self.period_ns = round(1e9 / cfg.control.rate_hz)
        self.clock = MonotonicClock(0)
        self._t0 = 0
        self.t_ns = 0                    # serve clock of the current tick
        silent = frozenset(m.name for m in cfg.motors if m.name not in self.served)
        self.buses: dict[str, WireBus] = {}
        try:
            for b in cfg.can.buses:
                self.buses[b.name] = WireBus(open_bus(b.uri, b.bitrate), b.name, b.uri, cfg.motors, silent,
                                             self._now, opts.record)
            self.mavlink_url = opts.mavlink_url or served_url(cfg.imu.url)
            self.imu_cfg = imu_sim_config(sc, opts.seed)
            self.autopilot = Autopilot.open_url(self.mavlink_url, self.imu_cfg, cfg.imu.serial_baud)
        except BaseException:
            self.close()
            raise
        self.rig = MotorRig(cfg, sc, dict(self.buses), dict(self.buses), seed=opts.seed,
                            watchdog_ms=opts.watchdog_ms)
        self.zero_nm = zero_torque_nm(cfg)
        self._fds: list[int] = []
        try:
            self._fds = [b.fileno() for b in self.buses.values()]
        except (NotImplementedError, OSError):
            self._fds = []                   # e.g. python-can virtual: frames taken at the ticks only
        self._fds = [fd for fd in self._fds if fd >= 0] if all(fd >= 0 for fd in self._fds) else []
        self.substeps = 0
        self._stop = False
        self.throws: list[HilResult] = []
        self._flown: list[_Throw] = []
        self.late_ticks = 0
        self.wait_ms: float | None = None

    def _now(self) -> int:
        return self.t_ns

    # ---------------------------------------------------------------- set-up ---
    def _served_axes(self) -> list[tuple[str, str, int, int]]:
        """(bus, motor, node id, axis state) of every served motor; an AK motor's axis state is
        CLOSED_LOOP_CONTROL in motor mode, IDLE out of it."""
        out = []
        for m in self.cfg.motors:
            if m.name in self.served:
                sim, i = self.rig.axis_of(m.name)
                if isinstance(sim, SimMit):     # an AK motor in motor mode is the closed loop
                    state = _CL if sim.motor_mode[i] else int(cs.AxisState.IDLE)
                else:
                    state = sim.axis_state(i)
                out.append((m.bus, m.name, m.node_id, state))
        return out

    def firmware_seen(self) -> bool:
        return (self.autopilot.stream_requested
                and all(state == _CL for _b, _m, _n, state in self._served_axes()))

    def missing_text(self) -> str:
        """What never appeared, one clause per part: CAN per bus, then MAVLink."""
        parts: list[str] = []
        axes = self._served_axes()
        for name, bus in self.buses.items():
            mine = [(m, n, s) for b, m, n, s in axes if b == name]
            if not mine:
                continue
            if bus.rx_host == 0:
                parts.append(f"no CAN start-up frames on bus {name} ({bus.uri})")
            else:
                proto = {m.name: m.protocol for m in self.cfg.motors}
                for pname in PEERS:              # one clause per protocol, in registration order
                    label = PEERS[pname].id_label
                    idle = [f"{m} ({label} {n})" for m, n, s in mine if s != _CL and proto[m] == pname]
                    if idle:
                        parts.append(f"bus {name} ({bus.uri}): {', '.join(idle)} "
                                     f"{PEERS[pname].not_started_text}")
        ap = self.autopilot
        if ap.bytes_received == 0:
            parts.append(f"no MAVLink from the firmware on {self.mavlink_url} (firmware imu.url "
                         f"{self.cfg.imu.url})")
        elif not ap.stream_requested:
            parts.append(f"MAVLink from the firmware on {self.mavlink_url} but no stream request "
                         f"(SET_MESSAGE_INTERVAL)")
        return "; ".join(parts) or "nothing missing"

    # ------------------------------------------------------------------ run ---
    def stop(self) -> None:
        """Ask the loop to end at its next tick (signal-safe)."""
        self._stop = True

    def _new_throw(self, index: int, origin_ns: int) -> _Throw:
        sc = self.sc
        robot = SimRobot(self.cfg.robot, sc.robot, sc.throw, [math.radians(v) for v in sc.x0_deg],
                         sc.rates0_rad_s)
        self.rig.robot = robot
        self.rig._motor_faults_done = set()
        self.autopilot.faults = _shifted(self.imu_cfg.faults, origin_ns * 1e-9)
        return _Throw(index, origin_ns, robot)

    def _begin(self, th: _Throw) -> None:
        th.rx0 = {n: b.rx_host for n, b in self.buses.items()}
        th.tx0 = {n: b.tx for n, b in self.buses.items()}
        th.dropped0 = sum(b.dropped for b in self.buses.values())
        th.wall0 = time.perf_counter()
        for b in self.buses.values():
            b.torque_log = []
            b.torque_per_motor.clear()

    def run(self) -> list[HilResult]:
        from hil.runners.procs import _quiet_gc

        sc, rig, ap = self.sc, self.rig, self.autopilot
        period = self.period_ns
        run_ns = round(sc.run_s * 1e9)
        drops = [(f, *fault_window_ns(sc, f)) for f in sc.faults if f.kind == "can_drop"]
        if self.opts.realtime:
            self.rt = rig_realtime(self.sched_priority, self.cfg.loop.sched_priority)
            _quiet_gc()
            if self.on_rt is not None:
                self.on_rt(self.rt)
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        clock = self.clock
        self._t0 = t0 = clock.now_ns() + period
        ap.wire_clock_offset_ns = t0      # TIMESYNC ts1 is the firmware's CLOCK_MONOTONIC, ticks are t − t0
        wait_ns = round(self.opts.wait_s * 1e9)
        th: _Throw | None = self._new_throw(0, NEVER_NS)
        started = False
        end_ns = NEVER_NS
        k = -1
        try:
            while not self._stop:
                k += 1
                t = self.t_ns = k * period
                if t >= end_ns:
                    break
                done_ns = self._wait_tick(t0 + t, t - period, started) if k > 0 else 0
                clock.sleep_until(t0 + t)
                lateness = clock.now_ns() - t0 - t
                late = lateness > period
                if th is not None and started and lateness > th.max_late_ns:
                    th.max_late_ns = lateness
                if late:
                    self.late_ticks += 1
                if th is not None and not started:
                    if th.origin_ns == NEVER_NS:             # waiting for the firmware
                        if self.firmware_seen():
                            self.wait_ms = t / 1e6
                            th.origin_ns = t + round(READY_S * 1e9)
                            self.autopilot.faults = _shifted(self.imu_cfg.faults, th.origin_ns * 1e-9)
                        elif t >= wait_ns:
                            raise FirmwareNotSeenError(f"no firmware within --wait {self.opts.wait_s:g} s: "
                                                  f"{self.missing_text()}")
                    if not th.armed and t >= th.origin_ns - round(READY_S * 1e9):
                        th.armed = True
                        ap.send_arm(t)
                    if t >= th.origin_ns:
                        started = True
                        self._begin(th)
                tt = t - th.origin_ns if th is not None and started else -1
                if tt > 0 and period - done_ns > 0:
                    rig.robot.advance((period - done_ns) * 1e-9)   # the rest of [t_{k-1}, t_k)
                rig.set_feedback()
                for f, start, stop in drops:
                    for name, b in self.buses.items():
                        if f.bus in ("all", name):
                            b.drop_probability = f.probability if tt >= 0 and start <= tt < stop else 0.0
                if tt >= 0:
                    rig._inject(tt)              # faults on the throw clock ...
                rig.process_drivers(t)           # ... the drivers on the serve clock (heartbeats go on)
                rig.apply_setpoints()
                r = rig.robot
                ap.heartbeat_due(t)
                sent = ap.tick(t, r.attitude_rad, r.rates_rad_s, r.specific_force_frd_m_s2(max(tt, 0) * 1e-9))
                if th is not None and th.armed:          # the firmware judges its inputs from here on
                    send_late = clock.now_ns() - t0 - t
                    if send_late > th.max_send_late_ns:
                        th.max_send_late_ns = send_late
                        th.max_send_late_at_ns = t
                    if send_late >= self.stall_ns and th.first_stall_at_ns == NEVER_NS:
                        th.first_stall_at_ns = t
                    if send_late > period:
                        th.imu_frames_late += sent
                    if late:
                        th.plant_steps_late += 1
                if th is not None and started:
                    work = clock.now_ns() - t0 - t - lateness
                    if work > th.max_work_ns:
                        th.max_work_ns = work
                    self._sample(th, tt, late)
                    if tt >= run_ns:
                        self._finish(th, tt)
                        started = False
                        if self.throws_flown < self.opts.repeat:
                            th = self._new_throw(self.throws_flown, t + round(GAP_S * 1e9))
                        else:
                            th = None
                            end_ns = t + round(LINGER_S * 1e9)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        self._settle()
        if self._stop and len(self.throws) < self.opts.repeat:
            raise ServeInterruptedError(f"interrupted after {len(self.throws)} of {self.opts.repeat} throws",
                                   self.throws)
        return self.throws

    def _wait_tick(self, deadline_ns: int, t_prev: int, flying: bool) -> int:
        """Until ``deadline_ns``: wait on the CAN sockets; the firmware's torque frames of this
        period are applied when they arrive, as a drive applies them, not at the next tick: the
        robot is integrated up to the arrival with the old torque, then the new one holds.
        Returns how far into the period [t_prev, t_prev + period) the robot was integrated (ns).
        At most one such split per period (a cycle's frames arrive as one burst)."""
        fds = self._fds
        if not fds or not flying:
            return 0
        clock, rig, period = self.clock, self.rig, self.period_ns
        t_start = deadline_ns - period
        counted = sum(b.rx_host for b in self.buses.values())
        while True:
            remaining = deadline_ns - clock.now_ns() - SPLIT_MARGIN_NS
            if remaining <= 0:
                return 0
            ready, _w, _x = select.select(fds, _NO_FDS, _NO_FDS, remaining * 1e-9)
            if not ready:
                return 0
            time.sleep(BURST_WAIT_S)           # the rest of the cycle's frames (sent back to back)
            into = min(clock.now_ns() - t_start, period)
            self.t_ns = t_prev + into
            rig.process_drivers(self.t_ns)
            n = sum(b.rx_host for b in self.buses.values())
            if n == counted:                    # only our own echoes or feedback: keep waiting
                continue
            rig.robot.advance(into * 1e-9)      # old torque up to now ...
            rig.apply_setpoints()               # ... the new one from here
            self.substeps += 1
            return into

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self._stop = True

    def _sample(self, th: _Throw, tt: int, late: bool) -> None:
        r = self.rig.robot
        ser = th.series
        s = r.state
        ser.t_ns.append(tt)
        ser.attitude_rad.append((s[0], s[1], s[2]))
        ser.rates_rad_s.append((s[3], s[4], s[5]))
        ser.applied_nm.append(tuple(self.rig.applied_nm))
        ser.wheel_speed_rad_s.append(tuple(r.wheel_speed_rad_s()))
        ser.delta_rad.append(tuple(r.delta_rad))
        bt = r.body_torque_nm()
        ser.body_cmd_nm.append((bt[0], bt[1], bt[2]))
        if late:
            th.late_ticks += 1

    # ------------------------------------------------------------- judging ---
    def _finish(self, th: _Throw, tt_end: int) -> None:
        """The end of a throw, inside the loop: snapshot the counters and detach the frame logs,
        nothing more. The firmware is still armed and its IMU must keep arriving on time (a few ms
        of post-processing here is an IMU_STALE fault at imu.max_age_ms): the result is built by
        :meth:`_settle` after the loop."""
        th.end_ns = tt_end
        th.wall_s = time.perf_counter() - th.wall0
        missing = 0
        for name, b in self.buses.items():
            th.torque_logs[name] = b.torque_log or []
            b.torque_log = None
            counts = [b.torque_per_motor.get(m.name, 0) for m in self.cfg.motors if m.bus == name]
            if counts:
                missing += sum(max(counts) - c for c in counts)
        ap = self.autopilot
        th.counters = {
            "rx": sum(b.rx_host - th.rx0[n] for n, b in self.buses.items()),
            "tx": sum(b.tx - th.tx0[n] for n, b in self.buses.items()),
            "injected": sum(b.dropped for b in self.buses.values()) - th.dropped0,
            "missing": missing,
            "withheld": sum(b.withheld for b in self.buses.values()),
            "substeps": self.substeps,
            "imu": {"sim": ap.stats.as_dict(), "heartbeats_sent": ap.heartbeats_sent,
                    "arm_commands_sent": ap.arm_commands_sent},
            "flood_frames": self.rig.flood_sent,
            "wait_ms": self.wait_ms,
        }
        self._flown.append(th)
        if self.on_flown is not None:
            self.on_flown(th.index + 1)

    @property
    def throws_flown(self) -> int:
        """Throws ended so far (their results may not be built yet: :meth:`_settle`)."""
        return len(self.throws) + len(self._flown)

    def _settle(self) -> None:
        """After the loop: one :class:`HilResult` per throw :meth:`_finish` saw end, in order
        (``on_throw`` is called with each)."""
        while self._flown:
            res = self._result(self._flown.pop(0))
            self.throws.append(res)
            if self.on_throw is not None:
                self.on_throw(res)

    def _result(self, th: _Throw) -> HilResult:
        sc, ser, c = self.sc, th.series, th.counters
        ser.state = infer_states(ser.t_ns, ser.applied_nm, round(sc.throw.release_s * 1e9),
                                 round(sc.throw.impact_time_s * 1e9), self.zero_nm)
        frames = sorted(((t_ns - th.origin_ns, name, arb, data)
                         for name, log in th.torque_logs.items() for t_ns, arb, data in log),
                        key=lambda f: f[0])
        th.torque_logs = {}
        k_fault = next((k for k, s in enumerate(ser.state) if s == State.FAULT), None)
        reason = (f"torque zero on every axis from {ser.t_ns[k_fault] / 1e6:.1f} ms (seen on the wire)"
                  if k_fault is not None else "")
        rx, tx, lost = c["rx"], c["tx"], c["missing"] + c["injected"]
        extra: dict[str, Any] = {
            "attitude_at_impact_rad": th.robot.attitude_at_impact_rad,
            "throw": th.index + 1,
            "frames": {"received_from_firmware": rx, "sent_to_firmware": tx,
                       "torque_frames_missing": c["missing"],
                       "withheld_skipped_nodes": c["withheld"]},
            "frames_lost_injected": c["injected"],
            "serve_late_ticks": th.late_ticks,
            "serve_max_late_ms": round(th.max_late_ns / 1e6, 3),
            "serve_max_tick_ms": round(th.max_work_ns / 1e6, 3),
            "serve_plant_steps_late": th.plant_steps_late,
            "serve_imu_frames_late": th.imu_frames_late,
            "serve_max_send_late_ms": round(th.max_send_late_ns / 1e6, 3),
            "serve_max_send_late_at_ms": round((th.max_send_late_at_ns - th.origin_ns) / 1e6, 1),
            "rig_stall_ms": round(self.stall_ns / 1e6, 3),
            "serve_first_stall_at_ms": (round((th.first_stall_at_ns - th.origin_ns) / 1e6, 1)
                                        if th.first_stall_at_ns != NEVER_NS else None),
            # a stall that can explain the outcome: before the FAULT seen on the wire (if any)
            "rig_stalled": th.first_stall_at_ns != NEVER_NS and (
                k_fault is None or th.first_stall_at_ns - th.origin_ns <= ser.t_ns[k_fault]),
            "serve_rt": self.rt.as_dict() if self.rt is not None else None,
            "torque_applied_on_arrival": c["substeps"],
            "served_nodes": list(self.served),
            "wait_ms": c["wait_ms"],
            "imu": c["imu"],
            "flood_frames": c["flood_frames"],
            "peak_wheel_speed_rad_s": max((abs(v) for w in ser.wheel_speed_rad_s for v in w), default=0.0),
            "seed": self.opts.seed,
        }
        return HilResult(scenario=sc, controller=self.cfg.control.law, mode="serve", adaptive=False,
                         period_s=self.period_ns * 1e-9, series=ser, frame_log=frames,
                         frames_sent=tx + rx, frames_received=rx, frames_lost=lost,
                         overruns=th.late_ticks, wall_s=th.wall_s, sim_s=th.end_ns * 1e-9,
                         fault_reason=reason, extra=extra, torque_frames=TorqueFrames(self.cfg.motors),
                         torque_limit_nm=self.cfg.robot.body_torque_limit_nm)

    # ------------------------------------------------------------- closing ---
    def close(self) -> None:
        for b in self.buses.values():
            b.shutdown()
        ap = getattr(self, "autopilot", None)
        if ap is not None:
            ap.close()

    def write_record(self, directory: str | Path) -> list[Path]:
        """candump -l style logs (``can-<bus>.log``), every frame either side sent, serve clock."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        out = []
        for name, b in self.buses.items():
            p = d / f"can-{name}.log"
            t_base = time.time() - (self.t_ns / 1e9)
            with p.open("w", encoding="ascii") as fh:
                for t_ns, is_rx, arb, ext, data in b.log:
                    aid = f"{arb:08X}" if ext else f"{arb:03X}"
                    fh.write(f"({t_base + t_ns / 1e9:.6f}) {name} {aid}#{data.hex().upper()}"
                             f"{'' if is_rx else ' T'}\n")
            out.append(p)
        return out


def serve_priority(cfg: Config, flag: int | None) -> int:
    """serve's SCHED_FIFO priority: ``--sched-priority`` if given, else ``loop.sim_sched_priority``;
    :class:`ServeArgumentError` when the flag is not below the firmware's ``loop.sched_priority``
    (the config key is checked when the config is read)."""
    if flag is None:
        return cfg.loop.sim_sched_priority
    if not 0 <= flag <= 98 or 0 < cfg.loop.sched_priority <= flag:
        below = (f" and below loop.sched_priority = {cfg.loop.sched_priority}" if cfg.loop.sched_priority
                 else "")
        raise ServeArgumentError(f"--sched-priority: expected an integer in [0, 98]{below} (the firmware "
                                 f"preempts its simulated robot), found {flag}")
    return flag


def rig_stall_ns(cfg: Config) -> int:
    """The simulated robot's stall that can by itself fault the firmware: the shortest of its input
    timeouts less one period of that input — MAVLink going out ``imu.max_age_ms`` − one attitude
    period late (the newest sample is then older than ``imu.max_age_ms``), heartbeats
    ``can.heartbeat_timeout_ms`` − one heartbeat period late. At least one attitude period."""
    imu_period_ns = round(1e9 / cfg.imu.attitude_rate_hz)
    hb_period_ns = round(1e9 / cfg.can.heartbeat_rate_hz)
    return max(imu_period_ns, min(round(cfg.imu.max_age_ms * 1e6) - imu_period_ns,
                                  round(cfg.can.heartbeat_timeout_ms * 1e6) - hb_period_ns))


def zero_torque_nm(cfg: Config) -> tuple[float, ...]:
    """Per actuator [hub1..4, steer1..4]: the largest applied output torque that is still the
    firmware's "no torque". ODrive: 0 (Set_Input_Torque carries 0.0 exactly). AK motor: the MIT
    command's 12-bit τ field has no exact zero; the firmware's zero command decodes to −½ LSB,
    so |τ_out| ≤ |sign · gear_ratio| · LSB (LSB = 2 t_max / 4095) counts as zero."""
    motors = {m.name: m for m in cfg.motors}
    out = []
    for name in actuator_names(cfg):
        m = motors[name]
        out.append(protocols.of(m).zero_torque_output_nm(m))
    return tuple(out)


def infer_states(t_ns: Sequence[int], applied: Sequence[Sequence[float]], release_ns: int,
                 impact_ns: int, zero_nm: Sequence[float] | None = None) -> list[int]:
    """The firmware's state per tick as the wire shows it (see the module docstring):
    ARMED until control start, AIRBORNE, FAULT from the first all-zero tick that stays zero
    until impact (only after control start), LANDED from impact. An axis holds torque at a tick
    when |applied| > its ``zero_nm`` entry (:func:`zero_torque_nm`; default 0 on every axis)."""
    n = len(t_ns)
    if zero_nm is None:
        nonzero = [any(v != 0.0 for v in a) for a in applied]
    else:
        nonzero = [any(abs(v) > z for v, z in zip(a, zero_nm, strict=True)) for a in applied]
    k_ctrl = next((k for k in range(n) if t_ns[k] >= release_ns and nonzero[k]), None)
    k_imp = next((k for k in range(n) if t_ns[k] >= impact_ns), n)
    k_fault = None
    if k_ctrl is not None and k_ctrl < k_imp:
        k = k_imp
        while k > k_ctrl and not nonzero[k - 1]:
            k -= 1
        if k < k_imp:
            k_fault = k
    out = []
    for k in range(n):
        if k_fault is not None and k >= k_fault:
            out.append(int(State.FAULT))
        elif k >= k_imp:
            out.append(int(State.LANDED))
        elif k_ctrl is not None and k >= k_ctrl:
            out.append(int(State.AIRBORNE))
        else:
            out.append(int(State.ARMED))
    return out


def combined_summary(throws: Sequence[HilResult]) -> dict[str, Any]:
    """The keys of ``agro hil --json`` (from the first failed throw, else the last) with
    ``passed`` over every throw, plus ``throws``: one summary per throw."""
    sums = [t.summary() for t in throws]
    if not sums:
        return {"passed": False, "throws": []}
    pick = next((s for s in sums if not s["passed"]), sums[-1])
    out = dict(pick)
    out["passed"] = all(s["passed"] for s in sums)
    out["throws"] = sums
    return out
