"""MAVLink IMU input: attitude, body rates and specific force from an autopilot.

``MavlinkImu.poll(now_ns, sample)`` reads pending chunks from its transport without blocking and
updates the preallocated :class:`~drivers.imu.ImuSample` in place from ATTITUDE,
ATTITUDE_QUATERNION, HIGHRES_IMU and SCALED_IMU (it also decodes HEARTBEAT, COMMAND_LONG,
COMMAND_ACK and TIMESYNC: :data:`USED_MESSAGES`; every other frame is skipped by its length).
:class:`MavlinkImu` is the :class:`~drivers.imu.ImuSource`, the ArmSource and the dispatch by
message id; one small object per job, each in its own module, does the rest:

* ``mavlink_scan`` :class:`~drivers.mavlink_scan.FrameScanner`: chunks → frames under the parse budget
  imu.poll_budget_bytes, bad-frame and garbage accounting, the fast ATTITUDE/HIGHRES_IMU decode;
* ``mavlink_sources`` :class:`~drivers.mavlink_sources.SourceLock`: the autopilot lock
  (imu.autopilot_system / imu.autopilot_component; 0 = the first autopilot HEARTBEAT), per-source
  sequence numbers, foreign sources, who may command us (imu.command_systems);
* ``mavlink_sample`` :class:`~drivers.mavlink_sample.SampleWriter`: the envelope checks (NaN/inf,
  imu.max_angle_deg, imu.max_rate_rad_s, max_accel_m_s2, |q| ≈ 1) and the sample update;
* ``mavlink_clock`` :class:`~drivers.mavlink_clock.AutopilotClock`: time_boot_ms → local clock
  (``sample.attitude_sample_ns``) through TIMESYNC, else a min-filter;
* ``mavlink_faults`` :class:`~drivers.mavlink_faults.FaultWindow`: lost / bad CRC / invalid /
  bad signature sums over the last imu.seq_gap_window frames; :meth:`MavlinkImu.fault_reason` names
  the first at its limit, :meth:`~MavlinkImu.check` adds staleness (imu.max_age_ms);
* ``mavlink_startup`` :class:`~drivers.mavlink_startup.StreamRequests` (SET_MESSAGE_INTERVAL for
  ATTITUDE at imu.attitude_rate_hz and HIGHRES_IMU at imu.accel_rate_hz, re-sent until acknowledged)
  and :func:`~drivers.mavlink_startup.drain_backlog` (the first poll drops a stale backlog).

A GCS's COMPONENT_ARM_DISARM addressed to us is acknowledged and left for :meth:`take_arm_request`
(drivers/mavlink_commands.py). ``tap(t_ns, raw)`` gets the wire bytes of every complete frame.
Hot path: poll → scan → :meth:`_handle` → route → write, with the parts' methods bound in ``__init__``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample, ImuSource
from drivers.mavlink_clock import OFFSET_LEAK_PPM, TIMESYNC_MAX_UNANSWERED, AutopilotClock
from drivers.mavlink_commands import arm_ack, arm_command
from drivers.mavlink_faults import (
    FAULT_BAD_CRC,
    FAULT_INVALID,
    FAULT_SEQ_GAP,
    FAULT_SIGNATURE,
    FAULT_STALE,
    FaultWindow,
)
from drivers.mavlink_link import MavlinkCodec, MavlinkTransport, open_transport, parse_signing_key
from drivers.mavlink_sample import (
    DEFAULT_MAX_ACCEL_M_S2,
    HIGHRES_ACCEL_BITS,
    MG_TO_M_S2,
    SampleWriter,
    quaternion_to_euler,
)
from drivers.mavlink_scan import FrameScanner
from drivers.mavlink_sources import COMMAND, SourceLock
from drivers.mavlink_startup import StreamRequests, drain_backlog
from drivers.mavlink_stats import MavlinkImuStats
from drivers.specs import ImuConfig

__all__ = [   # what other modules import from here (some defined in the part modules)
    "FAULT_BAD_CRC", "FAULT_INVALID", "FAULT_SEQ_GAP", "FAULT_SIGNATURE", "FAULT_STALE", "MG_TO_M_S2",
    "MSG_ATTITUDE", "MSG_HIGHRES_IMU", "OFFSET_LEAK_PPM", "USED_MESSAGES", "MavlinkImu", "MavlinkImuStats",
    "quaternion_to_euler",
]

MSG_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
MSG_SCALED_IMU = mavlink2.MAVLINK_MSG_ID_SCALED_IMU
MSG_COMMAND_LONG = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG
MSG_COMMAND_ACK = mavlink2.MAVLINK_MSG_ID_COMMAND_ACK
MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MSG_TIMESYNC = mavlink2.MAVLINK_MSG_ID_TIMESYNC
# what the firmware decodes; every other message is skipped by its length (mavparse)
USED_MESSAGES = frozenset((MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_HIGHRES_IMU, MSG_SCALED_IMU,
                           MSG_COMMAND_LONG, MSG_COMMAND_ACK, MSG_HEARTBEAT, MSG_TIMESYNC))


class MavlinkImu(ImuSource):
    """ImuSource over MAVLink (see the module docstring for the parts and their checks).

    ``transport`` None → a real :class:`~drivers.mavlink_link.PymavlinkTransport` from
    ``imu_cfg.url``/``imu_cfg.serial_baud``. ``streams``: (message id, rate Hz) pairs to
    request at open; default ATTITUDE at attitude_rate_hz, HIGHRES_IMU at accel_rate_hz.
    ``invalid_fault``/``bad_crc_fault``/``signature_fault``: how many such frames in the
    window make a fault (default 1: a NaN or out-of-envelope sample faults at once).
    """

    waits_for_input = True      # wait_input: select(2) on the link (busy when the transport cannot)

    stats: MavlinkImuStats

    def __init__(self, imu_cfg: ImuConfig, transport: MavlinkTransport | None = None,
                 tap: Callable[[int, bytes], None] | None = None, *,
                 component_id: int = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER,
                 streams: Sequence[tuple[int, float]] | None = None,
                 max_accel_m_s2: float = DEFAULT_MAX_ACCEL_M_S2,
                 invalid_fault: int = 1, bad_crc_fault: int = 3, signature_fault: int = 3,
                 max_chunks_per_poll: int = 256, signing_timestamp: int = 0,
                 timesync: bool = True) -> None:
        self.cfg = imu_cfg
        self.system_id = imu_cfg.source_system
        self.component_id = component_id
        self.transport: MavlinkTransport = transport if transport is not None else open_transport(
            imu_cfg.url, imu_cfg.serial_baud, imu_cfg.source_system, component_id)
        self.tap = tap
        self.codec = MavlinkCodec(self.system_id, component_id, parse_signing_key(imu_cfg.signing_key_hex),
                                  signing_timestamp)
        self.stats = st = MavlinkImuStats()
        self.streams: tuple[tuple[int, float], ...] = tuple(streams) if streams is not None else (
            (MSG_ATTITUDE, imu_cfg.attitude_rate_hz), (MSG_HIGHRES_IMU, imu_cfg.accel_rate_hz))
        self.max_age_ns = int(imu_cfg.max_age_ms * 1e6)
        self.seq_gap_fault = imu_cfg.seq_gap_fault
        self.invalid_fault = invalid_fault
        self.bad_crc_fault = bad_crc_fault
        self.signature_fault = signature_fault
        self.max_sample_age_ms = imu_cfg.max_sample_age_ms
        self.poll_budget_bytes = imu_cfg.poll_budget_bytes
        self.max_chunks_per_poll = max_chunks_per_poll
        self.max_rate_rad_s = imu_cfg.max_rate_rad_s
        self.timesync = timesync
        # the parts (module docstring); what the hot path calls is bound here, once
        self._window = win = FaultWindow(imu_cfg.seq_gap_window, imu_cfg.seq_gap_fault, invalid_fault,
                                         bad_crc_fault, signature_fault)
        self._clock = AutopilotClock(timesync)
        self._sources = src = SourceLock(imu_cfg.autopilot_system, imu_cfg.autopilot_component,
                                         imu_cfg.command_systems, st, win.push)
        self._writer = SampleWriter(math.radians(imu_cfg.max_angle_deg), self.max_rate_rad_s, max_accel_m_s2,
                                    st, self._clock.map_time, win.reject)
        self._requests = StreamRequests(self.codec, self.transport, self.streams, st, src)
        # a byte stream (serial, TCP): a frame may continue in the next chunk; datagrams never split one
        self.stream = not getattr(self.transport, "datagrams", False)
        self._scan = FrameScanner(self.transport, self.codec, st, win, src, USED_MESSAGES, self._handle, tap,
                                  stream=self.stream, poll_budget_bytes=self.poll_budget_bytes,
                                  max_chunks_per_poll=max_chunks_per_poll,
                                  fast_decode=imu_cfg.signing_key_hex == "")
        self._parse = self._scan.parse
        self._push = win.push
        self._fault_reason = win.fault_reason
        self._route = src.route
        self._on_attitude = self._writer.on_attitude
        self._on_quaternion = self._writer.on_quaternion
        self._on_accel = self._writer.on_accel
        self._on_ack = self._requests.on_ack
        self.lock_text = src.lock_text                # status texts of the source lock
        self.foreign_sources = src.foreign_sources
        self._drained = False
        self.backlog_discarded_bytes = 0      # first poll: stale start-up backlog dropped
        self.backlog_discarded_samples = 0
        self.arm_request = 0                  # +1 arm, -1 disarm, 0 none pending
        self._open = False
        # IMU-triggered loop: block until the link may have input (PymavlinkTransport.wait_readable)
        self._wait: Callable[[int], bool] | None = self.transport.wait_readable   # None: never block

    # ---- start-up ---------------------------------------------------------------------------
    def open(self) -> None:
        """Open the transport and request the stream rates (may block in the transport's open)."""
        self.transport.open()
        self._open = True
        self.request_streams()

    def request_streams(self) -> None:
        """Send one SET_MESSAGE_INTERVAL per configured stream (interval µs = 1e6 / rate)."""
        self._requests.send()

    @property
    def streams_acked(self) -> bool:
        """Every stream request acknowledged (accepted or refused)."""
        return self._requests.acked

    def close(self) -> None:
        self.transport.close()
        self._open = False

    def _startup_drain(self) -> None:
        """The first poll that finds input: the backlog, less what is stale (mavlink_startup)."""
        self._scan.accepted = 0               # what poll returns if the drain raises
        chunks, dropped, stale = drain_backlog(self.transport.read, self.stream, self.max_sample_age_ms)
        self.backlog_discarded_bytes += dropped
        if chunks is None:
            return
        self._drained = True
        self.backlog_discarded_samples = stale
        self._scan.heard = True
        self._scan.chunks.extend(chunks)

    # ---- the hot path -----------------------------------------------------------------------
    def poll(self, now_ns: int, sample: ImuSample) -> int:
        """Parse pending input (non-blocking) up to ``imu.poll_budget_bytes``, update ``sample`` in
        place; return accepted frames. What the budget leaves is parsed by the next poll."""
        try:
            if not self._drained:
                self._startup_drain()
            accepted = self._parse(now_ns, sample)
        except Exception:       # a pymavlink bug must never take the loop down: drop the partial input
            self.stats.parser_errors += 1
            accepted = self._scan.accepted
            self._scan.reset()
        if self._scan.heard and self._open:
            req = self._requests
            if req.pending:
                req.resend(now_ns)
            clock = self._clock
            if now_ns >= clock.next_timesync_ns and clock.timesync_tries < TIMESYNC_MAX_UNANSWERED:
                self._send_timesync(now_ns)
        return accepted

    def _handle(self, now_ns: int, msg: Any, sample: ImuSample) -> int:
        """One decoded frame (the scanner's call): routed by its source, then by its message id."""
        mid = msg._header.msgId      # not msg.id: HIGHRES_IMU has a payload field called "id"
        buf = msg._msgbuf
        if self.tap is not None:
            self.tap(now_ns, bytes(buf))
        if buf[0] == mavlink2.PROTOCOL_MARKER_V2:
            seq = buf[4]
            src = (buf[5] << 8) | buf[6]
        else:
            seq = buf[2]
            src = (buf[3] << 8) | buf[4]
        lost = self._route(mid, msg, src, seq, now_ns)
        if lost < 0:
            if lost == COMMAND:
                self._on_command(msg)
            return 0
        if mid == MSG_ATTITUDE:
            ok = self._on_attitude(now_ns, msg, sample)
        elif mid == MSG_HIGHRES_IMU:
            ok = self._on_accel(now_ns, msg.xacc, msg.yacc, msg.zacc, sample,
                                msg.fields_updated == 0 or (msg.fields_updated & HIGHRES_ACCEL_BITS)
                                == HIGHRES_ACCEL_BITS)
        elif mid == MSG_ATTITUDE_QUATERNION:
            ok = self._on_quaternion(now_ns, msg, sample)
        elif mid == MSG_SCALED_IMU:
            ok = self._on_accel(now_ns, msg.xacc * MG_TO_M_S2, msg.yacc * MG_TO_M_S2,
                                msg.zacc * MG_TO_M_S2, sample, True)
        elif mid == MSG_COMMAND_LONG:
            ok = self._on_command(msg)
        elif mid == MSG_COMMAND_ACK:
            ok = self._on_ack(msg)
        elif mid == MSG_HEARTBEAT:
            self.stats.heartbeats += 1
            ok = 0
        elif mid == MSG_TIMESYNC:
            ok = self._on_timesync(now_ns, msg)
        else:
            self.stats.unknown += 1
            ok = 0
        self._push(lost, 0, 1 if ok < 0 else 0, 0)
        if ok > 0:
            self.stats.received += 1
            return 1
        return 0

    def _on_command(self, msg: Any) -> int:
        """COMMAND_LONG from a GCS: only ARM_DISARM is handled (acknowledged, left pending;
        drivers/mavlink_commands.py)."""
        req = arm_command(msg, self.system_id, self.component_id)
        if req == 0:
            return 0
        self.arm_request = req
        self.stats.arm_commands += 1
        self.transport.write(self.codec.encode(arm_ack(self.codec.mav, msg)))
        return 0

    def _send_timesync(self, now_ns: int) -> None:
        """TIMESYNC request (tc1 = 0, ts1 = our time ns); the autopilot answers tc1 = its time."""
        ts1 = self._clock.timesync_request(now_ns)
        self.transport.write(self.codec.encode(self.codec.mav.timesync_encode(0, ts1)))

    def _on_timesync(self, now_ns: int, msg: Any) -> int:
        if self._clock.on_timesync(now_ns, msg.tc1, msg.ts1):
            self.stats.timesyncs += 1
        return 0

    def wait_input(self, timeout_ns: int) -> bool:
        """Block up to ``timeout_ns`` until the link may have input (the IMU-triggered loop's wait,
        ``[loop] imu_trigger``); True when it may. A transport that cannot block returns True at once."""
        if self._scan.has_pending():
            return True                         # the budget left input for this poll
        wait = self._wait
        return True if wait is None else bool(wait(timeout_ns))

    # ---- faults -----------------------------------------------------------------------------
    def take_arm_request(self) -> int:
        """The pending GCS arm (+1) / disarm (−1) request, 0 if none; clears it
        (:class:`drivers.arming.ArmSource`)."""
        r = self.arm_request
        self.arm_request = 0
        return r

    def fault_reason(self) -> str:
        """'' while healthy, else the first burst over its limit within the last seq_gap_window frames."""
        return self._fault_reason()

    def stale_reason(self, now_ns: int, sample: ImuSample) -> str:
        """FAULT_STALE when the attitude is older than imu.max_age_ms (or never arrived), else ''."""
        return FAULT_STALE if sample.attitude_age_ns(now_ns) > self.max_age_ns else ""

    def check(self, now_ns: int, sample: ImuSample) -> str:
        """fault_reason() or stale_reason(): '' when the IMU may be used for control."""
        r = self._fault_reason()
        return r if r else self.stale_reason(now_ns, sample)

    def latch_detail(self) -> None:
        """Freeze the window sums and the last rejection for :meth:`fault_detail` (no allocation)."""
        self._window.latch_detail()

    def fault_detail(self, latched: bool = True) -> str:
        """Window sums and limits, and the last rejected field (allocates: logs and status lines)."""
        return self._window.fault_detail(latched)

    # ---- status: texts (allocate) and read-only views of the parts, off the loop ----------
    @property
    def ready_to_arm(self) -> bool:
        """The autopilot is known and its attitude comes often enough for imu.max_age_ms (an
        autopilot that ignores SET_MESSAGE_INTERVAL and stays at 50 Hz never is)."""
        return self._sources.locked and self._writer.attitude_interval_ns <= self.max_age_ns

    def arm_block_text(self) -> str:
        """Why :attr:`ready_to_arm` is False ('' when it is True)."""
        return self._sources.arm_block_text(
            self._writer.attitude_interval_ns, self.max_age_ns,
            f"imu.max_age_ms = {self.cfg.max_age_ms:g} (stream requests acknowledged: "
            f"{self.stats.stream_acks}/{len(self.streams)})")

    def take_lock_note(self) -> str:
        """Once, after a HEARTBEAT lock: the line to log; else ''. For the status thread."""
        return self._sources.take_lock_note()

    def foreign_text(self) -> str:
        return self._sources.foreign_text()

    locked = property(lambda self: self._sources.locked, doc="The autopilot is known.")
    autopilot_system = property(lambda self: self._sources.autopilot_system)
    autopilot_component = property(lambda self: self._sources.autopilot_component)
    clock_source = property(lambda self: self._clock.clock_source, doc="'timesync' or 'min-filter'.")
    timesync_tries = property(lambda self: self._clock.timesync_tries, doc="Unanswered TIMESYNC requests.")
    attitude_interval_ns = property(lambda self: self._writer.attitude_interval_ns)
    max_angle_rad = property(lambda self: self._writer.max_angle_rad)
    rejected_field = property(lambda self: self._window.rejected_field)
    rejected_value = property(lambda self: self._window.rejected_value)
    pending_bytes = property(lambda self: self._scan.pending_bytes,
                             doc="Bytes read and not parsed yet (the budget left them for the next poll).")

    @property
    def fast_decode(self) -> bool:
        """ATTITUDE/HIGHRES_IMU decoded by the scanner itself (unsigned links), not by pymavlink."""
        return self._scan.fast_decode_on

    @fast_decode.setter
    def fast_decode(self, on: bool) -> None:
        self._scan.fast_decode_on = on
