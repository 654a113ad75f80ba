"""The simulated robot's side of the wire, shared by lockstep and real-time HIL.

:class:`MotorRig` owns the :class:`~hil.robot.body.SimRobot`, one :class:`~hil.robot.odrive_sim.SimOdrive`
per CAN bus for its ODrive motors (in config order) and one :class:`~hil.robot.mit_sim.SimMit` per
CubeMars AK motor (a bus carrying both protocols is shared through
:class:`SharedBus`, so each simulator sees every frame), the mapping between the
firmware's actuator order [hub1..4, steer1..4] and the simulated axes, the motor faults
(heartbeat loss, driver error) and the CAN flood injector. :meth:`MotorRig.advance` runs
one interval [t0, t1) (each protocol's simulators are built by its peer, :data:`hil.robot.peers.PEERS`):

1. every simulated driver ``process(t0)``: consumes the setpoints the firmware sent at t0 (and
   emits heartbeats / encoder estimates due by t0; an AK motor answers every command);
2. the robot integrates over [t0, t1) with the motor torques held
   (output torque = sign · gear_ratio · motor torque);
3. encoder feedback from the robot at t1 (hubs: wheel angle/speed relative to the body;
   steering joints: the module angle δ_m and its rate), motor-side turns =
   output rad · gear_ratio / (sign · 2π) for ODrive, motor-side rad = output rad ·
   gear_ratio / sign for AK motors.

:class:`ImuRig` wraps :class:`~hil.robot.imu_sim.ImuSimulator` and feeds it the robot's truth at t1.
:class:`FaultyBus` wraps the firmware's end of a bus to drop frames or go bus-off.
"""

from __future__ import annotations

import math
import random
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

import can
from can.interfaces import virtual as _virtual

from drivers import cansimple as cs
from drivers.canid import CAN_ERR_BUSOFF
from drivers.mavlink_link import MavlinkTransport
from drivers.timebase import NEVER_NS
from firmware_py.config import Config, MotorConfig
from firmware_py.errors import ConfigError
from firmware_py.limits import actuator_names
from firmware_py.rt import RtReport, realtime_setup
from hil.robot.body import SimRobot
from hil.robot.imu_sim import ImuFault, ImuFaultKind, ImuSimConfig, ImuSimulator
from hil.robot.mit_sim import SimMit
from hil.robot.odrive_sim import SimOdrive
from hil.robot.peers import PEERS, PeerOptions, peer
from hil.scenario import MOTOR_FAULT_KINDS, Fault, Scenario

TWO_PI = 2.0 * math.pi
FLOOD_UNKNOWN_NODE = 40          # no configured motor uses this node id


class FaultyBus(can.BusABC):
    """A bus that loses frames (``drop_probability``, both directions) or is bus-off, or on which
    ``datagrams_due`` datagrams that are not CAN frames arrive (``recv`` raises
    :class:`can.CanOperationError` for each, as python-can's udp_multicast backend does).

    Bus-off: ``send`` raises :class:`can.CanOperationError` and one SocketCAN-style error
    frame (class CAN_ERR_BUSOFF) is delivered to ``recv``, as a real controller reports it.
    Dropping uses its own seeded generator, so a run is reproducible.
    """

    def __init__(self, bus: can.BusABC, name: str, seed: int) -> None:
        self._bus = bus
        self.name = name
        self.channel_info = f"faulty({getattr(bus, 'channel_info', name)})"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False
        self._rng = random.Random(seed)
        self.drop_probability = 0.0
        self.bus_off = False
        self._error_frame_due = False
        self.sent = 0
        self.dropped_tx = 0
        self.dropped_rx = 0
        self.refused_tx = 0
        self.datagrams_due = 0
        self.datagrams_raised = 0

    def go_bus_off(self) -> None:
        if not self.bus_off:
            self.bus_off = True
            self._error_frame_due = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.bus_off:
            self.refused_tx += 1
            raise can.CanOperationError(f"{self.name}: controller is bus-off")
        if self.drop_probability > 0.0 and self._rng.random() < self.drop_probability:
            self.dropped_tx += 1
            return
        self._bus.send(msg, timeout)
        self.sent += 1

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.datagrams_due > 0:
            self.datagrams_due -= 1
            self.datagrams_raised += 1
            raise can.CanOperationError("could not unpack received message")
        if self._error_frame_due:
            self._error_frame_due = False
            return can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, dlc=8,
                               data=bytes(8))
        while True:
            msg = self._bus.recv(timeout)
            if msg is None or self.bus_off:
                return None if self.bus_off else msg
            if self.drop_probability > 0.0 and self._rng.random() < self.drop_probability:
                self.dropped_rx += 1
                continue
            return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    @property
    def state(self) -> can.BusState:
        return can.BusState.ERROR if self.bus_off else self._bus.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self._bus.state = new_state

    def shutdown(self) -> None:
        if not self._is_shutdown:
            self._is_shutdown = True
            self._bus.shutdown()

    def __getattr__(self, item: str) -> Any:
        if item == "_bus":
            raise AttributeError(item)
        return getattr(self._bus, item)


class _Inbox:
    """Stands in for a receive queue in python-can's virtual channel: ``put`` lands in the port."""

    __slots__ = ("port",)

    def __init__(self, port: SimPort) -> None:
        self.port = port

    def put(self, msg: can.Message, block: bool = True, timeout: float | None = None) -> None:
        port = self.port
        port._rx.append(msg)
        port.traffic.append((msg.arbitration_id, bytes(msg.data)))


class SimPort(can.BusABC):
    """The simulator's node on a python-can ``virtual`` channel, without the per-frame costs of a
    second and third :class:`can.interfaces.virtual.VirtualBus` (lockstep HIL).

    The firmware keeps a real ``VirtualBus`` on ``channel``. This port joins the same channel
    (python-can's channel registry, ``can.interfaces.virtual.channels``) with an inbox whose
    ``put`` appends to a deque, so a firmware ``send`` makes one copy for the simulator instead
    of one per listening bus, and ``recv`` is a ``popleft`` instead of a locked ``queue.Queue``.
    ``send`` delivers what ``VirtualBus.send`` would: a fresh copy per other listener with
    ``timestamp = time.time()``, ``channel`` and ``is_rx = True``.

    ``traffic`` is every frame on the channel, in order — received ones and the port's own
    sends — which is what a sniffing ``VirtualBus`` on the channel would have received; the
    lockstep :class:`~hil.runners.lockstep.Sniffer` drains it (one port replaces sim bus + sniffer).
    """

    def __init__(self, channel: str, name: str = "") -> None:
        self.channel_id = channel
        self.name = name or channel
        self.channel_info = f"sim port on virtual channel {channel}"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False
        self._rx: deque[can.Message] = deque()
        self.traffic: list[tuple[int, bytes]] = []   # (arbitration id, data) of every frame, in order
        self._inbox = _Inbox(self)
        with _virtual.channels_lock:
            self._peers = _virtual.channels.setdefault(channel, [])
            self._peers.append(self._inbox)  # type: ignore[arg-type]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        now = time.time()
        inbox = self._inbox
        for q in self._peers:
            if q is not inbox:
                q.put(can.Message(timestamp=now, arbitration_id=msg.arbitration_id,
                                  is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                                  is_error_frame=msg.is_error_frame, channel=self.channel_id, dlc=msg.dlc,
                                  data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=True,
                                  bitrate_switch=msg.bitrate_switch,
                                  error_state_indicator=msg.error_state_indicator),
                      block=True, timeout=timeout)
        self.traffic.append((msg.arbitration_id, bytes(msg.data)))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Next received frame or None (never blocks: the lockstep world does not wait)."""
        rx = self._rx
        return rx.popleft() if rx else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        if not self._is_shutdown:
            self._is_shutdown = True
            with _virtual.channels_lock:
                if self._inbox in self._peers:
                    self._peers.remove(self._inbox)  # type: ignore[arg-type]
                if not self._peers and _virtual.channels.get(self.channel_id) is self._peers:
                    del _virtual.channels[self.channel_id]


def fault_window_ns(sc: Scenario, f: Fault) -> tuple[int, int]:
    """[start, end) of a fault on the run clock (ns); end = a very large number when open."""
    start = round((sc.throw.release_s + f.at_ms / 1e3) * 1e9)
    end = start + round(f.duration_ms * 1e6) if f.duration_ms > 0 else NEVER_NS
    return start, end


def first_fault_ns(sc: Scenario) -> int | None:
    return min((fault_window_ns(sc, f)[0] for f in sc.faults), default=None)


class SharedBus:
    """One bus read by several simulators (ODrive and AK motors on one bus): :meth:`port` gives
    each its own view; every frame received on ``bus`` reaches every view, sends go to ``bus``."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._views: list[_BusView] = []

    def port(self) -> _BusView:
        view = _BusView(self)
        self._views.append(view)
        return view

    def pull(self) -> None:
        while (msg := self.bus.recv(timeout=0)) is not None:
            for v in self._views:
                v.rx.append(msg)


class _BusView(can.BusABC):
    def __init__(self, shared: SharedBus) -> None:
        self._shared = shared
        self.channel_info = f"view of {getattr(shared.bus, 'channel_info', 'bus')}"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = True    # a view owns nothing: the shared bus's owner shuts it down
        self.rx: deque[can.Message] = deque()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._shared.bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if not self.rx:
            self._shared.pull()
        return self.rx.popleft() if self.rx else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        return None


SimDriver = SimOdrive | SimMit


class MotorRig:
    """Robot + simulated ODrives and AK motors + motor/bus fault injection (see the module docstring)."""

    def __init__(self, cfg: Config, sc: Scenario, sim_buses: Mapping[str, can.BusABC],
                 flood_buses: Mapping[str, can.BusABC] | None = None, seed: int = 0,
                 watchdog_ms: float = 100.0) -> None:
        self.cfg = cfg
        self.sc = sc
        self.robot = SimRobot(cfg.robot, sc.robot, sc.throw, [math.radians(v) for v in sc.x0_deg],
                              sc.rates0_rad_s)
        motors = {m.name: m for m in cfg.motors}
        self.names = actuator_names(cfg)
        # every simulated drive, built by its protocol's peer (hil.robot.peers); ODrive ones also by bus,
        # AK motors by name (what procs, serve and the tests look at)
        by_peer: dict[str, list[SimDriver]] = {name: [] for name in PEERS}
        self.sims: dict[str, SimOdrive] = {}          # bus name -> its ODrive motors
        self.mit_sims: dict[str, SimMit] = {}         # motor name -> its simulated AK motor
        axis: dict[str, tuple[SimDriver, int, float]] = {}
        opt = PeerOptions(heartbeat_rate_hz=sc.peer_heartbeat_rate_hz or cfg.can.heartbeat_rate_hz,
                          encoder_rate_hz=cfg.can.feedback_rate_hz, watchdog_ms=watchdog_ms,
                          absolute_encoders=sc.peer_absolute_encoders)
        for b in cfg.can.buses:
            groups: dict[str, list[MotorConfig]] = {}
            for m in cfg.motors:
                if m.bus == b.name:
                    groups.setdefault(m.protocol, []).append(m)
            peers = {name: peer(name) for name in groups}
            shared: list[SharedBus | None] = [None]

            def port(name: str = b.name, shared: list[SharedBus | None] = shared) -> can.BusABC:
                return shared[0].port() if shared[0] is not None else sim_buses[name]


            # a bus with several simulated drives is shared: each sees every frame
            if sum(p.drives(groups[name]) for name, p in peers.items()) > 1:
                shared[0] = SharedBus(sim_buses[b.name])
            # [can_peers] of the scenario (opt): what the drives really send (default: as configured)
            for name, p in peers.items():
                for sim, ms in p.build(port, groups[name], opt):
                    by_peer[name].append(sim)
                    if isinstance(sim, SimOdrive):
                        self.sims[b.name] = sim
                    else:
                        self.mit_sims[ms[0].name] = sim
                    for i, m in enumerate(ms):
                        axis[m.name] = (sim, i, p.rad_per_unit)
        # processed per protocol in registration order, then bus order (the order the frames meet)
        self.drives: list[SimDriver] = [d for ds in by_peer.values() for d in ds]
        # actuator k -> (sim, axis index, motor→output factor sign·gear, motor rad per feedback unit)
        self.route: list[tuple[SimDriver, int, float, float]] = []
        for name in self.names:
            m = motors[name]
            sim, i, unit = axis[name]
            self.route.append((sim, i, m.sign * m.gear_ratio, unit))
        self.flood_buses = flood_buses or {}
        self._flood_rng = random.Random(seed ^ 0x5EED)
        self.flood_sent = 0
        self._motor_faults_done: set[int] = set()
        self.applied_nm = [0.0] * 8

    def axis_of(self, motor: str) -> tuple[SimDriver, int]:
        sim, i, _, _ = self.route[self.names.index(motor)]
        return sim, i

    def _inject(self, t0: int) -> None:
        for k, f in enumerate(self.sc.faults):
            start, end = fault_window_ns(self.sc, f)
            motor_fault = f.kind in MOTOR_FAULT_KINDS
            if motor_fault and k not in self._motor_faults_done and t0 >= start:
                sim, i = self.axis_of(f.motor)
                if f.kind == "heartbeat_loss":
                    sim.silence(i)
                elif f.kind == "encoder_stop":
                    sim.stop_feedback(i)
                elif f.kind in ("nan_position", "nan_velocity"):
                    try:
                        sim.inject_nan(i, position=f.kind == "nan_position",
                                       velocity=f.kind == "nan_velocity")
                    except ConfigError as exc:
                        raise ConfigError(f"{self.sc.source}: fault {f.kind!r} on motor {f.motor!r}: "
                                          f"{exc}") from None
                else:
                    sim.inject_fault(i, f.error)
                self._motor_faults_done.add(k)
            elif f.kind == "can_flood" and start <= t0 < end:
                self._flood(f, t0)

    def _flood(self, f: Fault, t0: int) -> None:
        """frames_per_ms frames per ms: garbage on known ids (bad heartbeat state, short encoder
        estimates, short torque frames) and frames with unknown / extended ids."""
        rng = self._flood_rng
        buses = [b for name, b in self.flood_buses.items() if f.bus in ("all", name)]
        nodes = [m.node_id for m in self.cfg.motors]
        for _ in range(f.frames_per_ms):
            bus = buses[rng.randrange(len(buses))]
            kind = rng.randrange(5)
            node = nodes[rng.randrange(len(nodes))]
            if kind == 0:
                msg = can.Message(arbitration_id=cs.arbitration_id(node, cs.Cmd.HEARTBEAT),
                                  is_extended_id=False, data=bytes((0, 0, 0, 0, 0xEE, 0, 0, 0)))
            elif kind == 1:     # a short estimate (a well-formed NaN one would be the drive's fault)
                msg = can.Message(arbitration_id=cs.arbitration_id(node, cs.Cmd.GET_ENCODER_ESTIMATES),
                                  is_extended_id=False, data=bytes((0, 0, 0xC0)))
            elif kind == 2:
                msg = can.Message(arbitration_id=cs.arbitration_id(node, cs.Cmd.SET_INPUT_TORQUE),
                                  is_extended_id=False, data=bytes((1, 2)))
            elif kind == 3:
                msg = can.Message(arbitration_id=cs.arbitration_id(FLOOD_UNKNOWN_NODE, rng.randrange(32)),
                                  is_extended_id=False, data=bytes(rng.randrange(256) for _ in range(8)))
            else:
                msg = can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True,
                                  data=bytes(rng.randrange(256) for _ in range(8)))
            bus.send(msg)
            self.flood_sent += 1

    def take_setpoints(self, t_ns: int) -> None:
        """Faults due at t, simulated drivers ``process(t)``, their torques become the robot's command."""
        self._inject(t_ns)
        self.process_drivers(t_ns)
        self.apply_setpoints()

    def process_drivers(self, t_ns: int) -> None:
        """Every simulated ODrive and AK motor drains its frames and answers what is due by ``t_ns``."""
        for drive in self.drives:
            drive.process(t_ns)

    def apply_setpoints(self) -> None:
        """The drivers' latest torque setpoints (× gear and sign, allocator order) become the robot's
        command and ``applied_nm``."""
        cmd = self.robot.tau_cmd_nm
        for k, (sim, i, k_out, _) in enumerate(self.route):
            cmd[k] = k_out * sim.torque_cmd_nm[i]
        self.applied_nm[:] = cmd

    def advance(self, t0: int, t1: int) -> None:
        """Lockstep interval [t0, t1): setpoints of t0, integrate, feedback at t1."""
        self.take_setpoints(t0)
        self.robot.advance((t1 - t0) * 1e-9)
        self.set_feedback()

    def set_feedback(self) -> None:
        r = self.robot
        ws = r.wheel_speed_rad_s()
        delta = r.delta_rad
        ddelta = r.steer_rate_rad_s
        for k, (sim, i, k_out, unit) in enumerate(self.route):
            if k < 4:
                pos, vel = r.wheel_angle_rad[k], ws[k]
            else:
                pos, vel = delta[k - 4], ddelta[k - 4]
            # motor rad = output rad · gear / sign = output rad · k_out (sign = ±1); ODrive: in turns
            sim.set_feedback(i, pos * k_out / unit, vel * k_out / unit)


def imu_sim_config(sc: Scenario, seed: int) -> ImuSimConfig:
    """ImuSimulator settings from the scenario: noise, bias, latency and the IMU faults."""
    faults: list[ImuFault] = []
    for f in sc.faults:
        start_s = sc.throw.release_s + f.at_ms / 1e3
        end_s = start_s + f.duration_ms / 1e3 if f.duration_ms > 0 else math.inf
        if f.kind == "imu_dropout":
            faults.append(ImuFault(ImuFaultKind.DROPOUT, start_s, end_s))
        elif f.kind == "imu_nan":
            faults.append(ImuFault(ImuFaultKind.NAN, start_s, end_s))
        elif f.kind == "imu_latency":
            faults.append(ImuFault(ImuFaultKind.LATENCY_SPIKE, start_s, end_s, f.latency_ms / 1e3))
        elif f.kind == "imu_garbage":
            # duration 0 = one datagram (one tick), not "until the end"
            end = end_s if f.duration_ms > 0 else start_s + 0.0005
            faults.append(ImuFault(ImuFaultKind.GARBAGE, start_s, end, float(f.bytes)))
    m = sc.imu
    b = m.bias_rate_rad_s
    return ImuSimConfig(attitude_rate_hz=m.rate_hz, highres_rate_hz=m.rate_hz,
                        attitude_noise_rad=math.radians(m.noise_attitude_deg),
                        rate_noise_rad_s=m.noise_rate_rad_s,
                        accel_noise_m_s2=m.noise_accel_m_s2, rate_bias_rad_s=(b[0], b[1], b[2]),
                        latency_s=m.latency_ms / 1e3, seed=seed, faults=tuple(faults),
                        clock_drift_ppm=m.clock_drift_ppm, heartbeat_rate_hz=m.heartbeat_rate_hz,
                        system_id=m.system_id, ignore_message_interval=m.ignore_message_interval,
                        foreign_system=m.foreign_system, foreign_mirror=m.foreign_mirror,
                        duplicate_prob=m.duplicate_prob, reorder_prob=m.reorder_prob,
                        interval_ignore_s=m.interval_ignore_ms / 1e3,
                        interval_apply_delay_s=m.interval_apply_delay_ms / 1e3,
                        answer_timesync=m.timesync, backlog_s=m.backlog_ms / 1e3,
                        # the autopilot was up long before (a backlog has real time stamps)
                        boot_ns=-10_000_000_000 if m.backlog_ms > 0 else 0)


class ImuRig:
    """The IMU simulator fed with the robot's truth: ``tick(t_ns)`` after the robot moved to t."""

    def __init__(self, transport: MavlinkTransport, sc: Scenario, robot: SimRobot, seed: int) -> None:
        self.sim = ImuSimulator(transport, imu_sim_config(sc, seed))
        self.robot = robot

    def tick(self, t_ns: int) -> int:
        """Run the IMU simulator at t (run clock, ns) on the robot's truth."""
        r = self.robot
        return self.sim.tick(t_ns, r.attitude_rad, r.rates_rad_s, r.specific_force_frd_m_s2(t_ns * 1e-9))


def rig_realtime(priority: int, firmware_priority: int) -> RtReport:
    """What a real robot's drives and autopilot have, for the simulated ones in this process:
    SCHED_FIFO at ``priority`` (not asked when 0, nor when the firmware itself runs without:
    ``firmware_priority`` 0) and locked memory. Never raises; the report says what was not applied."""
    rep = realtime_setup(priority if firmware_priority > 0 else 0, lock_memory=True)
    if priority > 0 and firmware_priority == 0:
        rep.problems.append("SCHED_FIFO: not asked (loop.sched_priority = 0: the firmware runs without it)")
    elif priority == 0:
        rep.problems.append("SCHED_FIFO: not asked (priority 0)")
    return rep
