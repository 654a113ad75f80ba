"""What the CAN motor drivers share: one bus, its axes, torque clamping, start-up, fault latching.

:class:`CanAxesDriver` is the common part of :class:`drivers.odrive.OdriveDriver` (CANSimple)
and :class:`drivers.mit.MitDriver` (CubeMars MIT mode). Per axis ``i``:

- τ_motor = clamp(τ_out · sign / gear_ratio, [torque_lo_nm[i], torque_hi_nm[i]]), NaN → 0,
  0 after :meth:`safe_stop`; the protocol packs it into a preallocated frame
  (:meth:`_pack_torque`) and :meth:`send_torques` sends it: no allocation in the hot path.
- :meth:`poll` drains at most :data:`MAX_FRAMES_PER_POLL` frames (non-blocking), hands each
  to the protocol's :meth:`_handle`, and until every axis is confirmed resends the protocol's
  start-up request (:meth:`_request_start`) every ``startup_retry_ms``. An exception while
  receiving (the bus's ``recv``, e.g. a udp_multicast datagram that is not a python-can frame,
  or the protocol's decode) is garbage: counted in ``stats.garbage_frames`` /
  ``stats.receive_errors`` and the drain goes on (at most :data:`MAX_RECV_ERRORS_PER_POLL`
  per poll, so a receive path that fails every time cannot stall the loop; a dead bus is then
  found by the heartbeat timeout). Only send failures and health checks are faults.
- Start-up window: :meth:`start` only resets; the first :meth:`poll` — the first loop cycle's
  receive — sends the start-up requests and opens the window in which every axis must be
  heard (``can.heartbeat_timeout_ms``) and confirmed (``startup_timeout_ms``); silence is
  judged only after it. A stall between ``start`` and the first cycle (real-time set-up,
  page locking) therefore neither faults healthy axes nor leaves them in closed loop without
  torque setpoints (an ODrive's watchdog would trip).
- Feedback (:meth:`_store_feedback`): each axis's output-side position and velocity are stored
  as received with their receive time (``AxisFeedback.pos_rx_ns`` / ``vel_rx_ns``, the poll's
  ``now_ns``), so the loop can judge their age against ``can.feedback_timeout_ms``. A
  non-finite value from a drive (ODrive's NaN Pos_Estimate) is stored too, counted in
  ``stats.nonfinite_frames`` and is a fault of that axis (:meth:`_feedback_fault`), never
  garbage: the last good value is not kept in its place.
- :meth:`fault_reason` returns the protocol's first fault (:meth:`_find_fault`), latched until
  :meth:`start`; a failed send is a fault naming the motor (or frame id), the bus and the
  exception, and a received SocketCAN bus-off error frame (class bit ``CAN_ERR_BUSOFF``) is a
  fault naming the bus, for both protocols (:meth:`_common_fault`).
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Sequence

import can

from drivers import can_filters
from drivers.can_tx import TorqueSender
from drivers.can_wire import RxFrame
from drivers.canid import CAN_ERR_BUSOFF
from drivers.errors import ConfigError
from drivers.motor import AxisFeedback, MotorDriver
from drivers.specs import CanConfig, MotorConfig

_INF = float("inf")
MAX_FRAMES_PER_POLL = 512      # bound the drain so a flooded bus cannot stall the loop
MAX_RECV_ERRORS_PER_POLL = 32  # receive exceptions per poll before the drain waits for the next cycle


class DriverStats:
    """Counters of one driver (updated in place; shared by OdriveDriver and MitDriver)."""

    __slots__ = ("echo_frames", "frames_rx", "garbage_frames", "last_protocol_error", "nonfinite_frames",
                 "receive_errors", "rx_dropped", "send_failures", "unknown_frames")

    def __init__(self) -> None:
        self.frames_rx = 0
        self.unknown_frames = 0       # foreign node ids, unknown cmds, extended ids, remote frames
        self.echo_frames = 0          # host commands seen on the bus (udp_multicast loops them back)
        self.garbage_frames = 0       # known id, payload that does not parse; anything recv/decode raised
        self.receive_errors = 0       # of those: exceptions raised by the bus's recv or the decode
        self.nonfinite_frames = 0     # well-formed feedback carrying NaN/inf: an axis fault, not garbage
        self.send_failures = 0
        self.last_protocol_error = ""
        # frames the kernel dropped on this bus's socket (receive buffer full), as of the last
        # read_rx_dropped(); None where the backend cannot tell (virtual, udp_multicast)
        self.rx_dropped: int | None = None


def check_motors(kind: str, protocol: str, motors: Sequence[MotorConfig]) -> None:
    """ConfigError naming the motor unless all ``motors`` speak ``protocol`` on one bus with distinct ids."""
    if not motors:
        raise ConfigError(f"{kind}: no motors given")
    for m in motors:
        if m.protocol != protocol:
            raise ConfigError(f"motor {m.name!r}: protocol {m.protocol!r} is not {protocol!r}")
        if m.bus != motors[0].bus:
            raise ConfigError(f"motor {m.name!r}: on bus {m.bus!r}, the driver's other motors are on "
                              f"{motors[0].bus!r}")
    nodes = [m.node_id for m in motors]
    if len(set(nodes)) != len(nodes):
        raise ConfigError(f"{kind} on bus {motors[0].bus!r}: duplicate node ids {nodes}")


class CanAxesDriver(MotorDriver):
    """The axes of ``motors`` on one ``bus``; subclasses supply the protocol."""

    _LABEL = "node"                 # fault messages name an axis as "<motor> (<_LABEL> <node_id>)"
    _SILENT_TEXT = "no heartbeat"   # nothing heard from an axis since start-up
    _LOST_TEXT = "heartbeat lost"   # the last frame heard is older than can.heartbeat_timeout_ms
    _FEEDBACK_TEXT = "feedback"     # the protocol's name for the frame carrying position/velocity

    def __init__(self, bus: can.BusABC, motors: Sequence[MotorConfig], can_cfg: CanConfig,
                 torque_msgs: Sequence[can.Message], torque_lo_nm: Sequence[float],
                 torque_hi_nm: Sequence[float], *, startup_timeout_ms: float, startup_retry_ms: float,
                 max_node_id: int) -> None:
        n = len(motors)
        self.bus = bus
        self.bus_name = motors[0].bus
        self.motors = tuple(motors)
        self.names = tuple(m.name for m in motors)
        self.feedback = tuple(AxisFeedback() for _ in motors)
        self._labels = tuple(f"{m.name} ({self._LABEL} {m.node_id})" for m in motors)
        self.stats = DriverStats()
        self._n = n
        self._heartbeat_timeout_ns = int(can_cfg.heartbeat_timeout_ms * 1e6)
        self._startup_timeout_ns = int(startup_timeout_ms * 1e6)
        self._startup_retry_ns = int(startup_retry_ms * 1e6)
        self._out_to_motor = [m.sign / m.gear_ratio for m in motors]   # also motor → output angle
        self._lo = list(torque_lo_nm)
        self._hi = list(torque_hi_nm)
        self._axis_of_node = [-1] * (max_node_id + 1)
        for i, m in enumerate(motors):
            self._axis_of_node[m.node_id] = i
        self._torque_msgs = list(torque_msgs)
        self._torque_bufs = [msg.data for msg in self._torque_msgs]
        self.torque_cmd_nm = [0.0] * n          # last motor-side torque put on the wire
        self._confirmed = [False] * n
        self._started = False
        self._running = False                   # all axes confirmed once: faults now count
        self._stopped = False                   # after safe_stop: torque forced to 0
        self._start_ns = 0
        self._window_open = False               # the first poll after start() opened the start-up window
        self._last_request_ns = 0
        self._send_error = ""
        self._bus_off = False                   # a SocketCAN bus-off error frame was received
        self._latched = ""
        # the first non-finite feedback of each axis since start(): (position, velocity) as stored
        self._nonfinite = [False] * n
        self._nonfinite_pos = [0.0] * n
        self._nonfinite_vel = [0.0] * n
        # True when a drivers.can_rx.RxDrain reads this driver's bus and hands it its frames
        # (take_frame) before poll: poll then only drives the start-up sequence
        self.external_rx = False
        # drivers.can_tx.TorqueSender: the torque frames prebuilt in the backend's wire format
        # (None: python-can's send)
        self.fast_tx: TorqueSender | None = None

    # ------------------------------------------------------ protocol hooks ---
    @abstractmethod
    def _request_start(self, i: int) -> None:
        """Send axis i's start-up request (again)."""

    @abstractmethod
    def _handle(self, msg: can.Message | RxFrame, now_ns: int) -> None:
        """One received frame; sets ``_confirmed[i]`` when axis i is running."""

    @abstractmethod
    def _pack_torque(self, i: int, torque_nm: float) -> None:
        """Hot path: write the motor-side torque into ``_torque_bufs[i]`` (no allocation)."""

    @abstractmethod
    def _stop_message(self, i: int) -> can.Message:
        """The frame that disables axis i (after its zero-torque frame in :meth:`safe_stop`)."""

    @abstractmethod
    def _protocol_fault(self, now_ns: int) -> str:
        """'' or the protocol's own first fault now (liveness, drive errors, start-up timeout); asked
        by :meth:`_find_fault` only between start and stop, after the common faults."""

    def _find_fault(self, now_ns: int) -> str:
        """'' or the first fault found now, in the same order for every protocol: a failed send or
        bus-off (:meth:`_common_fault`, also before start); then, between start and stop, a
        non-finite feedback (:meth:`_feedback_fault`); then the protocol's (:meth:`_protocol_fault`)."""
        common = self._common_fault()
        if common:
            return common
        if not self._started or self._stopped:
            return ""
        bad = self._feedback_fault()
        if bad:
            return bad
        return self._protocol_fault(now_ns)

    def own_ids(self) -> list[int]:
        """The 11-bit ids this driver sends (what a udp_multicast socket hears back from itself)."""
        return []

    # ------------------------------------------------------------ start-up ---
    def _note_send_error(self, text: str) -> None:
        self.stats.send_failures += 1
        if not self._send_error:
            self._send_error = text

    def _send(self, arb_id: int, data: bytes, remote: bool = False) -> bool:
        """Send one (start-up / stop / query) frame; a failure is noted as a fault naming the frame id."""
        try:
            self.bus.send(can.Message(arbitration_id=arb_id, is_extended_id=False, data=data,
                                      is_remote_frame=remote, dlc=8 if remote else len(data)))
        except (can.CanError, OSError) as exc:
            self._note_send_error(f"CAN send on bus {self.bus_name!r} failed (frame 0x{arb_id:03X}): {exc}")
            return False
        return True

    def _note_receive_error(self, what: str, exc: Exception) -> None:
        """An exception while receiving: garbage, counted, never a fault."""
        st = self.stats
        st.garbage_frames += 1
        st.receive_errors += 1
        st.last_protocol_error = f"bus {self.bus_name!r}: {what}: {type(exc).__name__}: {exc}"

    def note_receive_error(self, what: str, exc: Exception) -> None:
        """A receive failure found by the bus's drain (:mod:`drivers.can_rx`): counted as garbage."""
        self._note_receive_error(what, exc)

    def take_frame(self, msg: can.Message | RxFrame, now_ns: int) -> None:
        """One frame from the bus's drain (:mod:`drivers.can_rx`): as one returned by ``recv`` in
        :meth:`poll` (counted, decoded; a decode exception is garbage)."""
        self.stats.frames_rx += 1
        try:
            self._handle(msg, now_ns)
        except Exception as exc:
            self._note_receive_error(f"frame 0x{msg.arbitration_id:X}", exc)

    def _note_error_frame(self, msg: can.Message | RxFrame) -> None:
        """A received SocketCAN error frame: remember bus-off (a fault until :meth:`start`)."""
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self._bus_off = True

    def _store_feedback(self, i: int, pos_rad: float, vel_rad_s: float, now_ns: int) -> None:
        """Axis i's output-side position and velocity, received at ``now_ns``: stored as they are
        (a NaN too) with their receive time; a non-finite one is remembered as a fault (no allocation)."""
        fb = self.feedback[i]
        fb.pos_rad = pos_rad
        fb.vel_rad_s = vel_rad_s
        fb.pos_rx_ns = now_ns
        fb.vel_rx_ns = now_ns
        if not (-_INF < pos_rad < _INF and -_INF < vel_rad_s < _INF):
            self.stats.nonfinite_frames += 1
            if not self._nonfinite[i]:
                self._nonfinite[i] = True
                self._nonfinite_pos[i] = pos_rad
                self._nonfinite_vel[i] = vel_rad_s

    def _feedback_fault(self) -> str:
        """'' or the first axis that sent a non-finite position or velocity since :meth:`start`."""
        for i in range(self._n):
            if self._nonfinite[i]:
                return (f"{self._labels[i]}: {self._FEEDBACK_TEXT} not finite (position "
                        f"{self._nonfinite_pos[i]} rad, velocity {self._nonfinite_vel[i]} rad/s): "
                        f"the drive reports an invalid estimate")
        return ""

    def _common_fault(self) -> str:
        """'' or the protocol-independent fault: a failed send, then bus-off."""
        if self._send_error:
            return self._send_error
        if self._bus_off:
            return f"CAN bus {self.bus_name!r}: bus-off"
        return ""

    def start(self, now_ns: int) -> None:
        """Reset faults and begin start-up (non-blocking): the first :meth:`poll` sends every axis's
        start-up request and opens the start-up window; later polls drive it."""
        self._started = True
        self._running = False
        self._stopped = False
        self._latched = ""
        self._send_error = ""
        self._bus_off = False
        self._start_ns = now_ns
        self._window_open = False
        self._last_request_ns = now_ns
        for i in range(self._n):
            self._confirmed[i] = False
            self._nonfinite[i] = False
            self.feedback[i].heartbeat_rx_ns = -1

    def read_rx_dropped(self) -> int | None:
        """Refresh ``stats.rx_dropped`` from the kernel (SocketCAN) and return it.

        Off the real-time path: one ``getsockopt`` that allocates; the status thread calls it at
        the status-line rate, never the step. The count is the socket's, so drivers sharing one
        bus report the same number."""
        self.stats.rx_dropped = can_filters.rx_drops(self.bus)
        return self.stats.rx_dropped

    @property
    def running(self) -> bool:
        """Start-up completed (every axis confirmed at least once)."""
        return self._running

    # ---------------------------------------------------------------- poll ---
    def poll(self, now_ns: int) -> int:
        """Drain the receive queue (non-blocking); update feedback; drive the start-up sequence.

        The first poll after :meth:`start` opens the start-up window (see the module docstring).
        Never raises for what it receives: an exception from ``recv`` or the decode is garbage."""
        if self._started and not self._window_open:
            self._window_open = True
            self._start_ns = now_ns
            self._last_request_ns = now_ns
            for i in range(self._n):
                self._request_start(i)
        count = 0
        errors = 0
        bus = self.bus
        while count < MAX_FRAMES_PER_POLL and not self.external_rx:
            try:
                msg = bus.recv(timeout=0)
            except Exception as exc:
                errors += 1
                self._note_receive_error("receive", exc)
                if errors >= MAX_RECV_ERRORS_PER_POLL:
                    break
                continue
            if msg is None:
                break
            count += 1
            try:
                self._handle(msg, now_ns)
            except Exception as exc:
                errors += 1
                self._note_receive_error(f"frame 0x{msg.arbitration_id:X}", exc)
                if errors >= MAX_RECV_ERRORS_PER_POLL:
                    break
        self.stats.frames_rx += count
        if self._started and not self._running and not self._stopped:
            if all(self._confirmed):
                self._running = True
            elif now_ns - self._last_request_ns >= self._startup_retry_ns:
                self._last_request_ns = now_ns
                for i in range(self._n):
                    if not self._confirmed[i]:
                        self._request_start(i)
        return count

    # ---------------------------------------------------------- hot path ---
    def send_torques(self, torques_nm: Sequence[float], now_ns: int) -> None:
        """τ_motor = clamp(τ_out·sign/gear, [lo, hi]) (NaN → 0), packed in place, one frame per axis."""
        stopped = self._stopped
        tx = self.fast_tx
        for i in range(self._n):
            t = torques_nm[i] * self._out_to_motor[i]
            if t != t or stopped:
                t = 0.0
            elif t > self._hi[i]:
                t = self._hi[i]
            elif t < self._lo[i]:
                t = self._lo[i]
            self._pack_torque(i, t)
            self.torque_cmd_nm[i] = t
            try:
                if tx is None:
                    self.bus.send(self._torque_msgs[i])
                else:
                    tx.send(i, self._torque_bufs[i])
            except (can.CanError, OSError) as exc:
                self._note_send_error(f"{self.names[i]}: CAN send on bus {self.bus_name!r} failed: "
                                      f"{type(exc).__name__}: {exc}")

    # -------------------------------------------------------------- faults ---
    def fault_reason(self, now_ns: int) -> str:
        """'' while healthy; else the first reason found, latched until :meth:`start`."""
        if self._latched:
            return self._latched
        reason = self._find_fault(now_ns)
        if reason:
            self._latched = reason
        return reason

    def _liveness_fault(self, i: int, now_ns: int) -> str:
        """'' or why axis i counts as lost: nothing heard since start-up, or the last frame too old."""
        fb = self.feedback[i]
        timeout = self._heartbeat_timeout_ns
        if fb.heartbeat_rx_ns < 0:
            if self._window_open and now_ns - self._start_ns > timeout:
                return f"{self._labels[i]}: {self._SILENT_TEXT} within {timeout / 1e6:g} ms of start-up"
        elif now_ns - fb.heartbeat_rx_ns > timeout:
            age_ms = (now_ns - fb.heartbeat_rx_ns) / 1e6
            return (f"{self._labels[i]}: {self._LOST_TEXT}, last one {age_ms:.1f} ms ago "
                    f"(timeout {timeout / 1e6:g} ms)")
        return ""

    # ---------------------------------------------------------------- stop ---
    def safe_stop(self) -> None:
        """Zero torque then the protocol's stop frame to every axis; never raises."""
        self._stopped = True
        for i in range(self._n):
            try:
                self.torque_cmd_nm[i] = 0.0
                self._pack_torque(i, 0.0)
                self.bus.send(self._torque_msgs[i])
            except Exception:  # safe_stop must reach every axis, whatever failed
                self.stats.send_failures += 1
            try:
                self.bus.send(self._stop_message(i))
            except Exception:
                self.stats.send_failures += 1
