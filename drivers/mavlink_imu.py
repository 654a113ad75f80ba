"""MAVLink IMU input: attitude, body rates and specific force from an autopilot.

``MavlinkImu.poll(now_ns, sample)`` reads pending chunks from its transport without blocking,
splits them into frames (:mod:`drivers.mavparse`), decodes the frames of the messages below (and
HEARTBEAT, COMMAND_LONG, COMMAND_ACK, TIMESYNC: :data:`USED_MESSAGES`; every other frame is skipped
by its length, undecoded and unchecked) and updates the preallocated
:class:`~drivers.imu.ImuSample` in place:

* ATTITUDE (id 30): roll, pitch, yaw [rad] and body rates rollspeed/pitchspeed/yawspeed [rad/s];
* ATTITUDE_QUATERNION (id 31): q = (w, x, y, z) → ZYX Euler angles
  φ = atan2(2(wx + yz), 1 − 2(x² + y²)), θ = asin(2(wy − zx)), ψ = atan2(2(wz + xy), 1 − 2(y² + z²)),
  plus the same body rates;
* HIGHRES_IMU (id 105): xacc/yacc/zacc [m/s²] (when ``fields_updated`` has bits 0–2 or is 0);
* SCALED_IMU (id 26): xacc/yacc/zacc [mG] → a = mG · 9.80665e-3 m/s².

Validity. A frame with a bad CRC, a bad signature (signing on), a NaN/inf field or a
value outside the envelope (|angle| > imu.max_angle_deg, |rate| > imu.max_rate_rad_s,
|a| > max_accel_m_s2, |q| not ≈ 1) is counted in :class:`MavlinkImuStats` and never
touches the sample.

One autopilot. Attitude, IMU and COMMAND_ACK frames are used only from the autopilot
(imu.autopilot_system / imu.autopilot_component; 0 = the first source whose HEARTBEAT says it is
an autopilot: type not MAV_TYPE_GCS, autopilot not MAV_AUTOPILOT_INVALID; a 0 component alone
takes that system's first such component; the lock holds for the run). Frames from any other
source are ignored and counted per source (``stats.foreign``, :meth:`MavlinkImu.foreign_sources`);
frames before the lock are counted in ``stats.unlocked``. COMPONENT_ARM_DISARM is honoured only
from the autopilot's system or one of imu.command_systems.

Sequence numbers are tracked per source by :class:`~drivers.mavlink_seq.SeqTracker`: a
duplicate or a late (reordered) frame is dropped and counted (``duplicates``, ``late``), only a
forward jump is loss, and a late frame takes its loss back. Over the last ``imu.seq_gap_window``
frames a sliding window sums lost messages, bad CRCs, invalid samples and signature failures;
:meth:`MavlinkImu.fault_reason` names the first sum at its limit (not latched: the
loop's state machine latches). Staleness is the loop's check
(``sample.attitude_age_ns(now)`` against imu.max_age_ms); :meth:`MavlinkImu.check`
combines both.

Sample time: the autopilot's ``time_boot_ms`` is mapped onto the local clock,
t_local = time_boot_ms·10⁶ + ô. With TIMESYNC answered (a request once a second, tc1 = 0, ts1 = our
time; the reply's tc1 = the autopilot's ns since boot) ô = (ts1 + t_rx)/2 − tc1 of a reply whose round
trip is within 2·best + 1 ms: a constant latency is then seen. Else (five requests unanswered) ô is
the running minimum of (receive time − autopilot time), leaking upwards by ``OFFSET_LEAK_PPM`` of the
elapsed time (clock drift) and reset when the offset jumps by more than ``OFFSET_RESET_NS`` (a
reboot): the age relative to the fastest delivery seen. ``sample.attitude_sample_ns`` is t_local
(never later than the receive time); the loop checks its age against imu.max_sample_age_ms.

Parse budget: one poll parses at most imu.poll_budget_bytes (finishing the frame it is in); the
rest of a chunk waits for the next poll (:attr:`pending_bytes`). Bad frames and garbage inside one
chunk (a datagram, a serial read) count once in the fault window; a frame whose CRC failed or was
never checked never creates a source. On a datagram link a frame never spans chunks; on a stream
(serial) a partial frame is completed by the next read and a CRC failure resumes the scan at the next
byte. Start-up: the first poll that finds input drains what the link buffered (at most
``STARTUP_DRAIN_BYTES``) and drops every frame up to the last ATTITUDE more than
imu.max_sample_age_ms older than the newest (a serial port's backlog).

Start-up: :meth:`open` sends COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (511; param1 = message
id, param2 = interval µs) for ATTITUDE at imu.attitude_rate_hz and HIGHRES_IMU at
imu.accel_rate_hz. Until every request is acknowledged (COMMAND_ACK accepted) the
requests are re-sent once a second after traffic has been heard (``udpin`` cannot
send before that), at most ``REQUEST_TRIES`` times.

A GCS's COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (400, param1 = 1 arm / 0 disarm)
addressed to us (target system 0 or imu.source_system, component 0 or ours) is acknowledged
and leaves a pending request in :attr:`MavlinkImu.arm_request` (+1 arm, −1 disarm) that
:meth:`take_arm_request` returns and clears.

``tap(t_ns, raw)`` gets the raw wire bytes of every complete frame received (good, bad
CRC, bad signature; not line garbage) with the poll time, e.g. for a .tlog recorder.

Limits: a gap of a multiple of 256 frames looks like no gap (the staleness check catches such
a dropout); pymavlink stores a stream's signing timestamp before it checks the signature, so a
forged frame with a future timestamp can make later genuine frames look replayed (they are
then rejected and counted: a fault, never a torque).

Hot path: framing and CRCs are header arithmetic and fastcrc (no exceptions); ATTITUDE and
HIGHRES_IMU are unpacked here, the other used messages by pymavlink's ``decode`` (one message object
per frame, ≈ 7–10 µs); validity checks are arithmetic (x − x == 0 is false only for NaN/inf);
per-frame state lives in preallocated lists.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample, ImuSource, ImuStats
from drivers.mavframe import MAVLINK1_STX, MAVLINK2_HEADER_BYTES, MAVLINK2_OVERHEAD_BYTES, MAVLINK2_STX
from drivers.mavlink_commands import (
    arm_ack,
    arm_command,
    stream_ack,
    stream_requests,
)
from drivers.mavlink_link import (
    BadFrame,
    MavlinkCodec,
    MavlinkTransport,
    WireSpec,
    classify_bad,
    open_transport,
    parse_signing_key,
    wire_spec,
)
from drivers.mavlink_seq import DUPLICATE, LATE, SeqTracker
from drivers.mavparse import (
    INCOMPLETE,
    NOT_A_FRAME,
    crc_ok,
    frame_length,
    frame_msg_id,
    frame_seq,
    frame_source,
    next_start,
)
from drivers.specs import ImuConfig
from drivers.timebase import NEVER_NS, NEVER_THRESHOLD_NS

MSG_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
MSG_SCALED_IMU = mavlink2.MAVLINK_MSG_ID_SCALED_IMU
MSG_COMMAND_LONG = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG
MSG_COMMAND_ACK = mavlink2.MAVLINK_MSG_ID_COMMAND_ACK
MSG_BAD_DATA = mavlink2.MAVLINK_MSG_ID_BAD_DATA
MSG_UNKNOWN = mavlink2.MAVLINK_MSG_ID_UNKNOWN
MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MSG_TIMESYNC = mavlink2.MAVLINK_MSG_ID_TIMESYNC
# what the firmware decodes; every other message is skipped by its length (mavparse)
USED_MESSAGES = frozenset((MSG_ATTITUDE, MSG_ATTITUDE_QUATERNION, MSG_HIGHRES_IMU, MSG_SCALED_IMU,
                           MSG_COMMAND_LONG, MSG_COMMAND_ACK, MSG_HEARTBEAT, MSG_TIMESYNC))

G0_M_S2 = 9.80665
MG_TO_M_S2 = G0_M_S2 * 1e-3
# Above any MEMS accelerometer's range (±16 g / ±24 g parts clip well below this).
DEFAULT_MAX_ACCEL_M_S2 = 30.0 * G0_M_S2
QUAT_NORM2_TOL = 0.02           # |q|² must be within 1 ± this (float32 quaternions are ≈ 1e-7 off)
REQUEST_PERIOD_NS = 1_000_000_000
REQUEST_TRIES = 10
HIGHRES_ACCEL_BITS = 0b111      # fields_updated bits of xacc, yacc, zacc
SEQ_RESYNC_NS = 20_000_000      # a source silent this long resynchronises its sequence number
SEQ_SLOTS = 8                   # tracked sources: the autopilot + command senders
FOREIGN_SLOTS = 16              # distinct foreign sources named in stats (more are summed)
OFFSET_LEAK_PPM = 200           # time-offset estimate: upward leak per elapsed time (> clock drift)
OFFSET_RESET_NS = 1_000_000_000  # offset jump above this → new estimate (autopilot rebooted)
TIMESYNC_PERIOD_NS = 1_000_000_000   # one TIMESYNC request a second
TIMESYNC_MAX_UNANSWERED = 5          # then the autopilot does not answer: time_boot_ms min-filter only
TIMESYNC_MAX_RTT_NS = 250_000_000    # a longer round trip says nothing about the offset
TIMESYNC_RTT_SLACK_NS = 1_000_000    # a reply is used when its RTT is within 2·best + this
STARTUP_DRAIN_BYTES = 65536          # the first poll's backlog read (more is dropped unread)

# fault_reason() strings (constants: the loop may call it every cycle)
FAULT_SEQ_GAP = "imu seq gap burst"
FAULT_BAD_CRC = "imu bad crc burst"
FAULT_INVALID = "imu invalid data"
FAULT_SIGNATURE = "imu signature failures"
FAULT_STALE = "imu stale"


class MavlinkImuStats(ImuStats):
    """:class:`ImuStats` plus what only a MAVLink link has."""

    __slots__ = ("acks", "arm_commands", "duplicates", "foreign", "garbage", "heartbeats", "late",
                 "malformed", "parser_errors", "requests_sent", "stream_acks", "stream_nacks", "timesyncs",
                 "unlocked")

    def __init__(self) -> None:
        super().__init__()
        self.garbage = 0          # runs of bytes before a start marker
        self.malformed = 0        # bad flags / length
        self.parser_errors = 0    # unexpected exceptions inside pymavlink (parser reset)
        self.acks = 0             # COMMAND_ACKs received
        self.stream_acks = 0      # accepted SET_MESSAGE_INTERVAL
        self.stream_nacks = 0     # refused SET_MESSAGE_INTERVAL
        self.requests_sent = 0    # SET_MESSAGE_INTERVAL commands sent
        self.arm_commands = 0     # ARM_DISARM commands accepted from a GCS
        self.foreign = 0          # frames from a source that is not the autopilot (ignored)
        self.unlocked = 0         # sensor frames before the autopilot lock (imu.autopilot_system = 0)
        self.duplicates = 0       # repeated sequence numbers (dropped)
        self.late = 0             # older sequence numbers, reordered (dropped)
        self.heartbeats = 0       # HEARTBEATs from the autopilot
        self.timesyncs = 0        # TIMESYNC replies used for the clock offset

    def as_dict(self) -> dict[str, int]:
        d = {k: getattr(self, k) for k in ImuStats.__slots__}
        d.update({k: getattr(self, k) for k in MavlinkImuStats.__slots__})
        return d


class _Window:
    """Sliding sums over the last ``n`` frames, one slot per frame (preallocated)."""

    __slots__ = ("bad_crc", "i", "invalid", "lost", "n", "r_bad", "r_inv", "r_lost", "r_sig", "sig")

    def __init__(self, n: int) -> None:
        self.n = n
        self.i = 0
        self.r_lost = [0] * n
        self.r_bad = [0] * n
        self.r_inv = [0] * n
        self.r_sig = [0] * n
        self.lost = self.bad_crc = self.invalid = self.sig = 0

    def push(self, lost: int, bad_crc: int, invalid: int, sig: int) -> None:
        i = self.i
        self.lost += lost - self.r_lost[i]
        self.bad_crc += bad_crc - self.r_bad[i]
        self.invalid += invalid - self.r_inv[i]
        self.sig += sig - self.r_sig[i]
        self.r_lost[i] = lost
        self.r_bad[i] = bad_crc
        self.r_inv[i] = invalid
        self.r_sig[i] = sig
        i += 1
        self.i = 0 if i == self.n else i


class _FastHeader:
    __slots__ = ("msgId", "srcComponent", "srcSystem")

    def __init__(self, msg_id: int) -> None:
        self.msgId = msg_id
        self.srcSystem = 0
        self.srcComponent = 0


class _FastFrame:
    """One ATTITUDE or HIGHRES_IMU frame decoded by :meth:`MavlinkImu._fast_decode`, shaped like the
    pymavlink message :meth:`MavlinkImu._handle` reads (``_header``, ``_msgbuf``, the fields);
    one reused object per message type."""

    __slots__ = ("_header", "_msgbuf", "fields_updated", "pitch", "pitchspeed", "roll", "rollspeed",
                 "time_boot_ms", "xacc", "yacc", "yaw", "yawspeed", "zacc")

    def __init__(self, msg_id: int) -> None:
        self._header = _FastHeader(msg_id)
        self._msgbuf = b""
        self.time_boot_ms = 0
        self.roll = self.pitch = self.yaw = self.rollspeed = self.pitchspeed = self.yawspeed = 0.0
        self.xacc = self.yacc = self.zacc = 0.0
        self.fields_updated = 0


_ATT_FIELDS = ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
_QUAT_FIELDS = ("q1", "q2", "q3", "q4")
_ACC_FIELDS = ("xacc", "yacc", "zacc")


def _msg_name(msg: Any) -> str:
    return "ATTITUDE" if msg._header.msgId == MSG_ATTITUDE else "ATTITUDE_QUATERNION"


def quaternion_to_euler(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX (yaw-pitch-roll, aerospace) Euler angles [rad] of a unit quaternion (w, x, y, z)."""
    s = 2.0 * (w * y - z * x)
    s = 1.0 if s > 1.0 else (-1.0 if s < -1.0 else s)
    return (math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
            math.asin(s),
            math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


class MavlinkImu(ImuSource):
    """ImuSource over MAVLink (see the module docstring for the protocol and checks).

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
        self.stats = MavlinkImuStats()
        self.streams: tuple[tuple[int, float], ...] = tuple(streams) if streams is not None else (
            (MSG_ATTITUDE, imu_cfg.attitude_rate_hz), (MSG_HIGHRES_IMU, imu_cfg.accel_rate_hz))
        self.max_angle_rad = math.radians(imu_cfg.max_angle_deg)
        self.max_rate_rad_s = imu_cfg.max_rate_rad_s
        self.max_accel2 = max_accel_m_s2 * max_accel_m_s2
        self.max_age_ns = int(imu_cfg.max_age_ms * 1e6)
        self.seq_gap_fault = imu_cfg.seq_gap_fault
        self.invalid_fault = invalid_fault
        self.bad_crc_fault = bad_crc_fault
        self.signature_fault = signature_fault
        self.max_chunks_per_poll = max_chunks_per_poll
        self.poll_budget_bytes = imu_cfg.poll_budget_bytes
        self.max_sample_age_ms = imu_cfg.max_sample_age_ms
        # a byte stream (serial, TCP): a frame may continue in the next chunk; datagrams never split one
        self.stream = not getattr(self.transport, "datagrams", False)
        self._used_ids = USED_MESSAGES
        self._buf = b""                       # the chunk being parsed, from _pos (budget left the rest)
        self._pos = 0
        self._tail = b""                      # stream: a frame's beginning, completed by the next chunk
        self._chunks: deque[bytes] = deque()  # read, not yet parsed (start-up backlog)
        self._chunk_bad = False               # this chunk already counted a bad frame / garbage
        self._chunk_garbage = False
        self._accepted = 0
        self._drained = False
        self.backlog_discarded_bytes = 0      # first poll: stale start-up backlog dropped
        self.backlog_discarded_samples = 0
        # TIMESYNC (autopilot clock → ours), else the time_boot_ms min-filter
        self.timesync = timesync
        self._next_timesync_ns = 0
        self.timesync_tries = 0 if timesync else TIMESYNC_MAX_UNANSWERED   # unanswered requests
        self._ts_sent_ns = -1                 # ts1 of the last request
        self.timesync_offset_ns = 0           # local − autopilot time (ns), valid when timesync_rtt_ns ≥ 0
        self.timesync_rtt_ns = -1
        self._ts_best_rtt_ns = -1
        self._window = _Window(imu_cfg.seq_gap_window)
        # the autopilot: configured, or locked on at its first HEARTBEAT (0 = not yet)
        self.cfg_autopilot_system = imu_cfg.autopilot_system
        self.cfg_autopilot_component = imu_cfg.autopilot_component
        self.autopilot_system = imu_cfg.autopilot_system
        self.autopilot_component = imu_cfg.autopilot_component
        self.locked = imu_cfg.autopilot_system != 0 and imu_cfg.autopilot_component != 0
        self._ap_src = (self.autopilot_system << 8 | self.autopilot_component) if self.locked else -1
        self.lock_type = -1                   # HEARTBEAT type / autopilot of the lock (−1: configured)
        self.lock_autopilot = -1
        self.lock_noted = self.locked         # False until the status thread has reported the lock
        self._command_systems = [False] * 256
        for sysid in imu_cfg.command_systems:
            self._command_systems[sysid] = True
        # sequence tracking: slot per (sys << 8 | comp) of the sources we use (−1: none yet)
        self._seq = SeqTracker(SEQ_SLOTS, SEQ_RESYNC_NS)
        self._seq_slot = [-1] * 65536
        self._seq_used = 0
        # foreign sources: count per (sys << 8 | comp), the first FOREIGN_SLOTS distinct ones named
        self._foreign_count = [0] * 65536
        self._foreign_src = [-1] * FOREIGN_SLOTS
        self._foreign_n = 0
        # time_boot_ms → local clock (see the module docstring)
        self._offset_ns = 0
        self._offset_at_ns = -1               # −1: no estimate yet
        self._att_rx_ns = -1                  # receive time of the previous attitude sample
        self._att_boot_ms = 0                 # and its time_boot_ms
        self.attitude_interval_ns = NEVER_NS   # between the last two attitude samples (receive times)
        # the window and rejection as they were when the loop latched a fault (latch_detail)
        self._snap = [0, 0, 0, 0]
        self._snap_field = ""
        self._snap_value = 0.0
        self._snap_limit = 0.0
        self._snap_valid = False
        self._heard = False
        self._next_request_ns = 0
        self._request_tries = 0
        self.arm_request = 0                  # +1 arm, -1 disarm, 0 none pending
        # the last rejected field, for fault_detail(): set on the rejection path only
        self.rejected_field = ""              # e.g. "ATTITUDE.rollspeed"; "" none yet
        self.rejected_value = 0.0
        self.rejected_limit = 0.0             # |value| limit; inf when the value was NaN/inf
        self._open = False
        # IMU-triggered loop: block until the link may have input (PymavlinkTransport.wait_readable)
        self._wait: Callable[[int], bool] | None = self.transport.wait_readable   # None: never block
        # Fast path (unsigned links): a chunk that is exactly one valid MAVLink2 ATTITUDE or
        # HIGHRES_IMU frame is decoded here instead of by pymavlink (same fields, same checks after)
        self.fast_decode = imu_cfg.signing_key_hex == ""
        att_spec, hri_spec = wire_spec(mavlink2.MAVLink_attitude_message), wire_spec(
            mavlink2.MAVLink_highres_imu_message)
        assert att_spec is not None and hri_spec is not None
        self._att_spec: WireSpec = att_spec
        self._hri_spec: WireSpec = hri_spec
        self._att_frame = _FastFrame(MSG_ATTITUDE)
        self._hri_frame = _FastFrame(MSG_HIGHRES_IMU)
        fi = att_spec.field_index
        self._att_idx = tuple(fi[n] for n in ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed",
                                              "pitchspeed", "yawspeed"))
        fi = hri_spec.field_index
        self._hri_idx = tuple(fi[n] for n in ("xacc", "yacc", "zacc", "fields_updated"))

    # ---- start-up ---------------------------------------------------------------------------
    def open(self) -> None:
        """Open the transport and request the stream rates (may block in the transport's open)."""
        self.transport.open()
        self._open = True
        self.request_streams()

    def request_streams(self) -> None:
        """Send one SET_MESSAGE_INTERVAL per configured stream (interval µs = 1e6 / rate)."""
        for msg in stream_requests(self.codec.mav, self.autopilot_system, self.autopilot_component,
                                   self.streams):
            self.transport.write(self.codec.encode(msg))
            self.stats.requests_sent += 1
        self._request_tries += 1

    @property
    def streams_acked(self) -> bool:
        """Every stream request acknowledged (accepted or refused)."""
        return self.stats.stream_acks + self.stats.stream_nacks >= len(self.streams)

    def close(self) -> None:
        self.transport.close()
        self._open = False

    # ---- the hot path -----------------------------------------------------------------------
    def poll(self, now_ns: int, sample: ImuSample) -> int:
        """Parse pending input (non-blocking) up to ``imu.poll_budget_bytes``, update ``sample`` in
        place; return accepted frames. What the budget leaves is parsed by the next poll."""
        self._accepted = 0
        try:
            if not self._drained:
                self._startup_drain()
            self._parse(now_ns, sample)
        except Exception:       # a pymavlink bug must never take the loop down: drop the partial input
            self.stats.parser_errors += 1
            self.codec.reset()
            self._buf = b""
            self._pos = 0
            self._tail = b""
        if self._heard and self._open:
            if (now_ns >= self._next_request_ns and not self.streams_acked
                    and self._request_tries < REQUEST_TRIES):
                self._next_request_ns = now_ns + REQUEST_PERIOD_NS
                self.request_streams()
            if now_ns >= self._next_timesync_ns and self.timesync_tries < TIMESYNC_MAX_UNANSWERED:
                self._send_timesync(now_ns)
        return self._accepted

    def _parse(self, now_ns: int, sample: ImuSample) -> None:
        """Frames out of the pending chunk (then new chunks) until ``poll_budget_bytes`` are used
        (a frame begun is finished: at most MAVLINK_MAX_FRAME_BYTES over)."""
        budget = self.poll_budget_bytes
        used = 0
        reads = 0
        buf, pos = self._buf, self._pos
        chunks = self._chunks
        read = self.transport.read
        stream = self.stream
        while used < budget:
            end = len(buf)
            if pos >= end:
                if chunks:
                    data = chunks.popleft()
                else:
                    if reads >= self.max_chunks_per_poll:
                        break
                    data = read()
                    reads += 1
                    if not data:
                        break
                self._heard = True
                if self._tail:
                    data = self._tail + data
                    self._tail = b""
                buf, pos, end = data, 0, len(data)
                self._chunk_bad = False
                self._chunk_garbage = False
            b = buf[pos]
            if b == MAVLINK2_STX and end - pos >= MAVLINK2_OVERHEAD_BYTES and buf[pos + 2] == 0:
                n = buf[pos + 1] + MAVLINK2_OVERHEAD_BYTES      # an unsigned v2 frame: the common case
            else:
                n = frame_length(buf, pos, end) if b in (MAVLINK2_STX, MAVLINK1_STX) else NOT_A_FRAME
            if n == NOT_A_FRAME:
                j = next_start(buf, pos + 1, end)
                self._garbage()
                used += j - pos
                pos = j
                continue
            if n == INCOMPLETE or pos + n > end:
                if stream:
                    self._tail = buf[pos:end]          # the rest comes with the next chunk
                else:
                    self._garbage()                    # a datagram never carries part of a frame
                used += end - pos
                pos = end
                continue
            k = self._frame(now_ns, buf, pos, n, sample)
            used += k
            pos += k
        self._buf, self._pos = buf, pos

    @property
    def pending_bytes(self) -> int:
        """Bytes read from the link and not parsed yet (the byte budget left them for the next poll)."""
        return len(self._buf) - self._pos + len(self._tail) + sum(len(c) for c in self._chunks)

    def _garbage(self) -> None:
        """Line garbage: counted once per chunk (one stray datagram is one event)."""
        if not self._chunk_garbage:
            self._chunk_garbage = True
            self.stats.garbage += 1

    def _frame(self, now_ns: int, buf: bytes, pos: int, n: int, sample: ImuSample) -> int:
        """One complete frame buf[pos:pos + n]: decoded when it is a message the firmware uses, else
        skipped by its length (no CRC, no decode). Returns the bytes consumed (n; 1 for a frame that
        fails its CRC on a stream link, whose bytes may hide the next real frame)."""
        if buf[pos] == MAVLINK2_STX:            # (frame_msg_id inlined: the common case)
            mid = buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
        else:
            mid = buf[pos + 5]
        if mid not in self._used_ids:
            src = frame_source(buf, pos)
            if src == self._ap_src:
                # the autopilot's other traffic: CRC-checked for the sequence accounting only
                spec = mavlink2.mavlink_map.get(mid)
                if spec is not None:
                    if not crc_ok(buf, pos, n, spec.crc_extra):
                        return self._bad(now_ns, buf[pos:pos + n], BadFrame.BAD_CRC, n)
                    self._autopilot_other(now_ns, buf[pos:pos + n], frame_seq(buf, pos), src)
                    return n
            self.stats.unknown += 1               # never a source: an unchecked frame proves nothing
            return n
        frame = buf if pos == 0 and n == len(buf) else buf[pos:pos + n]   # a datagram of one frame: no copy
        if (self.fast_decode and (mid in (MSG_ATTITUDE, MSG_HIGHRES_IMU)) and buf[pos] == MAVLINK2_STX
                and buf[pos + 2] == 0):
            fast = self._fast_decode(frame)
            if fast is None:
                mav = self.codec.mav            # counted as pymavlink counts a bad frame
                mav.total_bytes_received += n
                mav.total_packets_received += 1
                return self._bad(now_ns, frame, BadFrame.BAD_CRC, n)
            self._accepted += self._handle(now_ns, fast, sample)
            return n
        codec = self.codec
        msg = codec.feed(frame)
        while msg is not None:
            if msg._header.msgId == MSG_BAD_DATA:
                kind = classify_bad(msg.reason)
                if kind == BadFrame.GARBAGE:
                    self._garbage()
                else:
                    self._bad(now_ns, bytes(msg._msgbuf), kind, n)
            else:
                self._accepted += self._handle(now_ns, msg, sample)
            msg = codec.next()
        return n

    def _bad(self, now_ns: int, raw: bytes, kind: BadFrame, n: int) -> int:
        """A complete frame that failed its CRC / signature / framing: tapped; counted in the window
        once per chunk (the fragments of one stray datagram are one event). Bytes consumed."""
        if self.tap is not None:
            self.tap(now_ns, bytes(raw))
        if self._chunk_bad:
            self.stats.garbage += 1
        else:
            self._chunk_bad = True
            st = self.stats
            win = self._window
            if kind == BadFrame.SIGNATURE:
                st.signature_fail += 1
                win.push(0, 0, 0, 1)
            elif kind == BadFrame.BAD_CRC:
                st.bad_crc += 1
                win.push(0, 1, 0, 0)
            else:
                st.malformed += 1
                win.push(0, 1, 0, 0)
        return n if not self.stream or kind != BadFrame.BAD_CRC else 1

    def _autopilot_other(self, now_ns: int, raw: bytes, seq: int, src: int) -> None:
        """A good frame of a type we do not use from the autopilot: only its sequence number counts."""
        if self.tap is not None:
            self.tap(now_ns, raw)
        st = self.stats
        st.unknown += 1
        lost = self._sequence(src, seq, now_ns)
        if lost < 0:
            return
        st.seq_lost += lost
        self._window.push(lost, 0, 0, 0)

    def _sequence(self, src: int, seq: int, now_ns: int) -> int:
        """Messages lost before this autopilot frame (>= 0), or -1 for a duplicate or late frame,
        which is counted here and dropped by the caller. A late frame had been counted lost when the
        sequence jumped over it: that loss is taken back, in the stats and in the fault window."""
        slot = self._seq_slot[src]
        if slot < 0:
            slot = self._slot(src)
        lost = self._seq.classify(slot, seq, now_ns)
        if lost >= 0:
            return lost
        st = self.stats
        if lost == DUPLICATE:
            st.duplicates += 1
        else:
            st.late += 1
            if lost == LATE:
                st.seq_lost -= 1
                self._window.push(-1, 0, 0, 0)
        return -1

    def _startup_drain(self) -> None:
        """The first poll after open: take what the link buffered before we listened (a serial port's
        backlog, queued datagrams; at most STARTUP_DRAIN_BYTES, the rest dropped unread) and drop
        what is stale by the autopilot's own clock: everything up to the last ATTITUDE whose
        time_boot_ms is more than imu.max_sample_age_ms older than the newest one. The rest is parsed
        by the budgeted polls."""
        read = self.transport.read
        got: list[bytes] = []
        total = 0
        while True:
            data = read()
            if not data:
                break
            if total + len(data) > STARTUP_DRAIN_BYTES:
                self.backlog_discarded_bytes += len(data)
                continue
            got.append(data)
            total += len(data)
        if not got:
            return
        self._drained = True
        self._heard = True
        chunks = [b"".join(got)] if self.stream else got
        times: list[tuple[int, int, int]] = []          # (chunk, end of frame, time_boot_ms)
        att = self._att_spec
        for ci, c in enumerate(chunks):
            pos, end = 0, len(c)
            while pos < end:
                n = frame_length(c, pos, end)
                if n <= 0 or pos + n > end:
                    pos = next_start(c, pos + 1, end)
                    continue
                if (c[pos] == MAVLINK2_STX and frame_msg_id(c, pos) == MSG_ATTITUDE
                        and crc_ok(c, pos, n, att.crc_extra)):
                    payload = c[pos + MAVLINK2_HEADER_BYTES:pos + n - 2]
                    payload += bytes(4 - len(payload)) if len(payload) < 4 else b""
                    times.append((ci, pos + n, int.from_bytes(payload[:4], "little")))
                pos += n
        newest = max((t for _c, _e, t in times), default=-1)
        cut_chunk, cut_pos = 0, 0
        for ci, e, t in times:
            if newest - t > self.max_sample_age_ms:
                cut_chunk, cut_pos = ci, e
        for ci in range(cut_chunk):
            self.backlog_discarded_bytes += len(chunks[ci])
        self.backlog_discarded_bytes += cut_pos
        self.backlog_discarded_samples = sum(1 for _c, _e, t in times if newest - t > self.max_sample_age_ms)
        self._chunks.extend(chunks[cut_chunk:])
        first = self._chunks[0] if self._chunks else b""
        if cut_pos and first:
            self._chunks[0] = first[cut_pos:]

    def wait_input(self, timeout_ns: int) -> bool:
        """Block up to ``timeout_ns`` until the link may have input (the IMU-triggered loop's wait,
        ``[loop] imu_trigger``); True when it may. A transport that cannot block returns True at once."""
        if self._chunks or self._pos < len(self._buf):
            return True                         # the budget left input for this poll
        wait = self._wait
        return True if wait is None else bool(wait(timeout_ns))

    def _fast_decode(self, data: bytes) -> _FastFrame | None:
        """``data``, exactly one unsigned MAVLink2 ATTITUDE or HIGHRES_IMU frame, decoded; None when its
        CRC is bad. Same decoding as pymavlink's ``decode``: CRC-16/MCRF4XX over header[1:] ‖
        payload ‖ CRC_EXTRA, a truncated payload zero-extended."""
        n = len(data)
        mid = data[7] | (data[8] << 8) | (data[9] << 16)
        if mid == MSG_ATTITUDE:
            spec, frame, idx = self._att_spec, self._att_frame, self._att_idx
        else:
            spec, frame, idx = self._hri_spec, self._hri_frame, self._hri_idx
        if data[2] != 0 or n != data[1] + MAVLINK2_OVERHEAD_BYTES:
            return None
        mav = self.codec.mav
        if mavlink2.x25crc(data[1:n - 2] + spec.crc_extra_byte).crc != data[n - 2] | (data[n - 1] << 8):
            return None
        size = spec.unpacker.size
        payload = data[10:n - 2]
        if len(payload) < size:
            payload += bytes(size - len(payload))
        t = spec.unpacker.unpack_from(payload)
        mav.total_bytes_received += n
        mav.total_packets_received += 1
        h = frame._header
        h.srcSystem = data[5]
        h.srcComponent = data[6]
        frame._msgbuf = data
        if mid == MSG_ATTITUDE:
            frame.time_boot_ms = t[idx[0]]
            frame.roll = t[idx[1]]
            frame.pitch = t[idx[2]]
            frame.yaw = t[idx[3]]
            frame.rollspeed = t[idx[4]]
            frame.pitchspeed = t[idx[5]]
            frame.yawspeed = t[idx[6]]
        else:
            frame.xacc = t[idx[0]]
            frame.yacc = t[idx[1]]
            frame.zacc = t[idx[2]]
            frame.fields_updated = t[idx[3]]
        return frame

    def _handle(self, now_ns: int, msg: Any, sample: ImuSample) -> int:
        mid = msg._header.msgId      # not msg.id: HIGHRES_IMU has a payload field called "id"
        st = self.stats
        win = self._window
        if mid == MSG_BAD_DATA:
            kind = classify_bad(msg.reason)
            if kind == BadFrame.GARBAGE:
                self._garbage()
            else:
                self._bad(now_ns, bytes(msg._msgbuf), kind, 0)
            return 0
        buf = msg._msgbuf
        if self.tap is not None:
            self.tap(now_ns, bytes(buf))
        if buf[0] == mavlink2.PROTOCOL_MARKER_V2:
            seq = buf[4]
            src = (buf[5] << 8) | buf[6]
        else:
            seq = buf[2]
            src = (buf[3] << 8) | buf[4]
        self._heard = True
        if src != self._ap_src:
            if mid == MSG_HEARTBEAT and not self.locked and self._try_lock(msg, src):
                pass                    # now the autopilot: its HEARTBEAT goes on below
            elif mid == MSG_COMMAND_LONG and (self._command_systems[src >> 8]
                                              or (self.locked and src >> 8 == self.autopilot_system)):
                slot = self._slot(src)
                if slot >= 0 and self._seq.classify(slot, seq, now_ns) < 0:
                    return 0            # a repeated / reordered command: never twice
                self._on_command(msg)
                return 0
            else:
                if not self.locked and mid != MSG_HEARTBEAT and mid != MSG_COMMAND_LONG:
                    st.unlocked += 1
                else:
                    self._count_foreign(src)
                return 0
        # from the autopilot: sequence tracking (duplicates and late frames are dropped)
        lost = self._sequence(src, seq, now_ns)
        if lost < 0:
            return 0
        st.seq_lost += lost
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
            st.heartbeats += 1
            ok = 0
        elif mid == MSG_TIMESYNC:
            ok = self._on_timesync(now_ns, msg)
        else:
            st.unknown += 1
            ok = 0
        win.push(lost, 0, 1 if ok < 0 else 0, 0)
        if ok > 0:
            st.received += 1
            return 1
        return 0

    def _try_lock(self, msg: Any, src: int) -> bool:
        """Lock on to ``src`` if its HEARTBEAT is an autopilot's and matches a configured non-zero id."""
        if msg.type == mavlink2.MAV_TYPE_GCS or msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return False
        sysid, comp = src >> 8, src & 0xFF
        if self.cfg_autopilot_system not in (0, sysid) or self.cfg_autopilot_component not in (0, comp):
            return False
        self.autopilot_system = sysid
        self.autopilot_component = comp
        self._ap_src = src
        self.lock_type = msg.type
        self.lock_autopilot = msg.autopilot
        self.locked = True
        return True

    def _slot(self, src: int) -> int:
        """The sequence-tracker slot of a used source (−1 when all are taken: then no tracking)."""
        slot = self._seq_slot[src]
        if slot < 0 and self._seq_used < SEQ_SLOTS:
            slot = self._seq_used
            self._seq_used += 1
            self._seq_slot[src] = slot
        return slot

    def _count_foreign(self, src: int) -> None:
        self.stats.foreign += 1
        c = self._foreign_count
        if c[src] == 0 and self._foreign_n < FOREIGN_SLOTS:
            self._foreign_src[self._foreign_n] = src
            self._foreign_n += 1
        c[src] += 1

    def foreign_sources(self) -> list[tuple[int, int, int]]:
        """(system, component, frames) of every foreign source named so far (allocates: off the loop)."""
        return [(src >> 8, src & 0xFF, self._foreign_count[src])
                for src in self._foreign_src[:self._foreign_n]]

    def foreign_text(self) -> str:
        """'foreign 2/1: 120, 255/190: 3' or '' (allocates: for status and exit lines)."""
        fs = self.foreign_sources()
        if not fs:
            return ""
        text = "foreign " + ", ".join(f"{s}/{c}: {n}" for s, c, n in fs)
        rest = self.stats.foreign - sum(n for _s, _c, n in fs)
        return text + (f", others: {rest}" if rest else "")

    def lock_text(self) -> str:
        """What the link is waiting for or locked on to (allocates: for status lines)."""
        if not self.locked:
            want = ("any autopilot" if self.cfg_autopilot_system == 0
                    else f"autopilot system {self.cfg_autopilot_system}")
            return f"no autopilot HEARTBEAT yet (imu.autopilot_system = {self.cfg_autopilot_system}: {want})"
        text = f"autopilot {self.autopilot_system}/{self.autopilot_component}"
        if self.lock_type >= 0:
            text += f" (locked on HEARTBEAT type {self.lock_type}, autopilot {self.lock_autopilot})"
        return text

    @property
    def ready_to_arm(self) -> bool:
        """The autopilot is known and its attitude comes often enough for imu.max_age_ms (an
        autopilot that ignores SET_MESSAGE_INTERVAL and stays at 50 Hz never is)."""
        return self.locked and self.attitude_interval_ns <= self.max_age_ns

    def arm_block_text(self) -> str:
        """Why :attr:`ready_to_arm` is False ('' when it is True); allocates: for status lines."""
        if not self.locked:
            return self.lock_text()
        if self.attitude_interval_ns >= NEVER_THRESHOLD_NS:
            text = f"no attitude stream from autopilot {self.autopilot_system}/{self.autopilot_component} yet"
        elif self.attitude_interval_ns > self.max_age_ns:
            text = (f"attitude every {self.attitude_interval_ns / 1e6:.1f} ms from autopilot "
                    f"{self.autopilot_system}/{self.autopilot_component}, imu.max_age_ms = "
                    f"{self.cfg.max_age_ms:g} (stream requests acknowledged: "
                    f"{self.stats.stream_acks}/{len(self.streams)})")
        else:
            return ""
        foreign = self.foreign_text()
        return f"{text}; {foreign}" if foreign else text

    def take_lock_note(self) -> str:
        """Once, after a HEARTBEAT lock: the line to log; else ''. For the status thread."""
        if self.lock_noted or not self.locked:
            return ""
        self.lock_noted = True
        return f"imu: locked on to {self.lock_text()}"

    def _map_time(self, now_ns: int, boot_ms: int) -> int:
        """Local-clock time of an autopilot sample stamped ``boot_ms``: through the TIMESYNC offset
        when the autopilot answers it, else the running min-filter of (receive − autopilot time);
        never later than its receive time."""
        t = boot_ms * 1_000_000
        off = now_ns - t
        at = self._offset_at_ns
        if at < 0:
            est = off
        else:
            est = self._offset_ns + (now_ns - at) * OFFSET_LEAK_PPM // 1_000_000
            if off < est or off - est > OFFSET_RESET_NS:
                est = off
        self._offset_ns = est
        self._offset_at_ns = now_ns
        if self.timesync_rtt_ns >= 0:
            est = self.timesync_offset_ns
        mapped = t + est
        return mapped if mapped < now_ns else now_ns

    @property
    def clock_source(self) -> str:
        """'timesync' when the TIMESYNC offset maps the autopilot's clock, else 'min-filter'."""
        return "timesync" if self.timesync_rtt_ns >= 0 else "min-filter"

    def _send_timesync(self, now_ns: int) -> None:
        """TIMESYNC request (tc1 = 0, ts1 = our time ns); the autopilot answers tc1 = its time."""
        self._next_timesync_ns = now_ns + TIMESYNC_PERIOD_NS
        self.timesync_tries += 1
        self._ts_sent_ns = now_ns
        msg = self.codec.mav.timesync_encode(0, now_ns)
        self.transport.write(self.codec.encode(msg))

    def _on_timesync(self, now_ns: int, msg: Any) -> int:
        """A TIMESYNC reply to our last request: offset = (ts1 + rx)/2 − tc1 (a symmetric link), used
        when its round trip is within 2·best + TIMESYNC_RTT_SLACK_NS (a slow reply says little)."""
        if msg.tc1 == 0 or msg.ts1 != self._ts_sent_ns or self._ts_sent_ns < 0:
            return 0                      # a request from the autopilot, or an answer to another node
        self._ts_sent_ns = -1
        rtt = now_ns - msg.ts1
        if rtt < 0 or rtt > TIMESYNC_MAX_RTT_NS:
            return 0
        self.timesync_tries = 0
        best = self._ts_best_rtt_ns
        if best < 0 or rtt < best:
            self._ts_best_rtt_ns = best = rtt
        if rtt <= 2 * best + TIMESYNC_RTT_SLACK_NS:
            self.timesync_offset_ns = (msg.ts1 + now_ns) // 2 - msg.tc1
            self.timesync_rtt_ns = rtt
            self.stats.timesyncs += 1
        return 0

    def _on_attitude(self, now_ns: int, msg: Any, sample: ImuSample) -> int:
        """ATTITUDE → sample; +1 accepted, −1 invalid/out of range."""
        r, p, y = msg.roll, msg.pitch, msg.yaw
        wx, wy, wz = msg.rollspeed, msg.pitchspeed, msg.yawspeed
        return self._set_attitude(now_ns, msg, sample, r, p, y, wx, wy, wz)

    def _on_quaternion(self, now_ns: int, msg: Any, sample: ImuSample) -> int:
        w, x, y, z = msg.q1, msg.q2, msg.q3, msg.q4
        n2 = w * w + x * x + y * y + z * z
        if n2 - n2 != 0.0:
            self.stats.invalid += 1
            return self._reject("ATTITUDE_QUATERNION", _QUAT_FIELDS, (w, x, y, z), math.inf)
        if abs(n2 - 1.0) > QUAT_NORM2_TOL:
            self.stats.out_of_range += 1
            self._reject("ATTITUDE_QUATERNION", ("|q|^2",), (n2,), 1.0 + QUAT_NORM2_TOL)
            return -1
        inv = 1.0 / math.sqrt(n2)
        r, p, yw = quaternion_to_euler(w * inv, x * inv, y * inv, z * inv)
        return self._set_attitude(now_ns, msg, sample, r, p, yw, msg.rollspeed, msg.pitchspeed,
                                  msg.yawspeed)

    def _set_attitude(self, now_ns: int, msg: Any, sample: ImuSample, r: float, p: float, y: float,
                      wx: float, wy: float, wz: float) -> int:
        s = r + p + y + wx + wy + wz
        if s - s != 0.0:                       # NaN or ±inf somewhere
            self.stats.invalid += 1
            return self._reject(_msg_name(msg), _ATT_FIELDS, (r, p, y, wx, wy, wz), math.inf)
        a = self.max_angle_rad
        w = self.max_rate_rad_s
        if abs(r) > a or abs(p) > a or abs(y) > a:
            self.stats.out_of_range += 1
            return self._reject(_msg_name(msg), _ATT_FIELDS[:3], (r, p, y), a)
        if abs(wx) > w or abs(wy) > w or abs(wz) > w:
            self.stats.out_of_range += 1
            return self._reject(_msg_name(msg), _ATT_FIELDS[3:], (wx, wy, wz), w)
        att = sample.attitude_rad
        att[0] = r
        att[1] = p
        att[2] = y
        rates = sample.rates_rad_s
        rates[0] = wx
        rates[1] = wy
        rates[2] = wz
        sample.attitude_rx_ns = now_ns
        sample.attitude_boot_ms = msg.time_boot_ms
        sample.attitude_sample_ns = self._map_time(now_ns, msg.time_boot_ms)
        # the stream's period: receive times, or the autopilot's stamps when one poll got several
        # samples (a backlog read at once is no fast stream)
        boot_dt = (msg.time_boot_ms - self._att_boot_ms) * 1_000_000
        if self._att_rx_ns >= 0 and (now_ns > self._att_rx_ns or boot_dt > 0):
            rx_dt = now_ns - self._att_rx_ns
            self.attitude_interval_ns = rx_dt if rx_dt > boot_dt else boot_dt
        self._att_rx_ns = now_ns
        self._att_boot_ms = msg.time_boot_ms
        sample.updates += 1
        return 1

    def _on_accel(self, now_ns: int, ax: float, ay: float, az: float, sample: ImuSample,
                  has_accel: bool) -> int:
        if not has_accel:
            return 0
        n2 = ax * ax + ay * ay + az * az
        if n2 - n2 != 0.0:
            self.stats.invalid += 1
            return self._reject("accel", _ACC_FIELDS, (ax, ay, az), math.inf)
        if n2 > self.max_accel2:
            self.stats.out_of_range += 1
            self._reject("accel", ("|a|",), (math.sqrt(n2),), math.sqrt(self.max_accel2))
            return -1
        acc = sample.accel_m_s2
        acc[0] = ax
        acc[1] = ay
        acc[2] = az
        sample.accel_rx_ns = now_ns
        return 1

    def _reject(self, msg_name: str, names: tuple[str, ...], values: tuple[float, ...], limit: float) -> int:
        """Remember the first of ``values`` that is NaN/inf or over ``limit`` (rejection path only); −1."""
        for name, v in zip(names, values, strict=True):
            if v - v != 0.0 or abs(v) > limit:
                self.rejected_field = f"{msg_name}.{name}"
                self.rejected_value = v
                self.rejected_limit = limit
                break
        return -1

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

    def _on_ack(self, msg: Any) -> int:
        self.stats.acks += 1
        a = stream_ack(msg)
        if a > 0:
            self.stats.stream_acks += 1
        elif a < 0:
            self.stats.stream_nacks += 1
        return 0

    # ---- faults -----------------------------------------------------------------------------
    def take_arm_request(self) -> int:
        """The pending GCS arm (+1) / disarm (−1) request, 0 if none; clears it
        (:class:`drivers.arming.ArmSource`)."""
        r = self.arm_request
        self.arm_request = 0
        return r

    def fault_reason(self) -> str:
        """'' while healthy, else the first burst over its limit within the last seq_gap_window frames."""
        win = self._window
        if win.invalid >= self.invalid_fault:
            return FAULT_INVALID
        if win.lost >= self.seq_gap_fault:
            return FAULT_SEQ_GAP
        if win.bad_crc >= self.bad_crc_fault:
            return FAULT_BAD_CRC
        if win.sig >= self.signature_fault:
            return FAULT_SIGNATURE
        return ""

    def stale_reason(self, now_ns: int, sample: ImuSample) -> str:
        """FAULT_STALE when the attitude is older than imu.max_age_ms (or never arrived), else ''."""
        return FAULT_STALE if sample.attitude_age_ns(now_ns) > self.max_age_ns else ""

    def check(self, now_ns: int, sample: ImuSample) -> str:
        """fault_reason() or stale_reason(): '' when the IMU may be used for control."""
        r = self.fault_reason()
        return r if r else self.stale_reason(now_ns, sample)

    def latch_detail(self) -> None:
        """Keep the window sums and the last rejection as they are now (the loop calls it when it
        latches a fault); :meth:`fault_detail` then shows these. No allocation."""
        w = self._window
        snap = self._snap
        snap[0] = w.lost
        snap[1] = w.bad_crc
        snap[2] = w.invalid
        snap[3] = w.sig
        self._snap_field = self.rejected_field
        self._snap_value = self.rejected_value
        self._snap_limit = self.rejected_limit
        self._snap_valid = True

    def fault_detail(self, latched: bool = True) -> str:
        """Human-readable window sums and limits (allocates: for logs and status lines only): as
        they were at the last :meth:`latch_detail` (``latched``, when there was one), else now."""
        w = self._window
        if latched and self._snap_valid:
            lost, bad, inv, sig = self._snap
            field, value, limit = self._snap_field, self._snap_value, self._snap_limit
        else:
            lost, bad, inv, sig = w.lost, w.bad_crc, w.invalid, w.sig
            field, value, limit = self.rejected_field, self.rejected_value, self.rejected_limit
        text = (f"last {w.n} frames: lost {lost} (limit {self.seq_gap_fault}), bad crc {bad} "
                f"(limit {self.bad_crc_fault}), invalid {inv} (limit {self.invalid_fault}), "
                f"bad signature {sig} (limit {self.signature_fault})")
        if field:
            v, lim = value, limit
            why = "not finite" if lim == math.inf else f"limit ±{lim:g}"
            text += f"; last rejected: {field} = {v!r} ({why})"
        return text
