"""The MAVLink IMU link's frame scanner: chunks from the transport → frames → the link's handler.

Parse budget: one :meth:`FrameScanner.parse` reads chunks (a datagram, a serial read) and splits
them into frames (:mod:`drivers.mavparse`) until imu.poll_budget_bytes are used, finishing the frame
it is in; the rest of a chunk waits for the next poll (:attr:`~FrameScanner.pending_bytes`).
A frame of a used message is decoded and handed to ``handle(now_ns, msg, sample)`` (it returns the
frames accepted); every other frame is skipped by its length, undecoded and unchecked — except the
autopilot's, whose CRC is checked for the sequence accounting.

Bad frames and garbage inside one chunk count once in the fault window; a frame whose CRC failed or
was never checked never creates a source. On a datagram link a frame never spans chunks; on a stream
(serial) a partial frame is completed by the next read and a CRC failure resumes the scan at the
next byte. ``tap(t_ns, raw)`` gets the raw bytes of every complete frame (good, bad CRC, bad
signature; not line garbage).

Limit: pymavlink stores a stream's signing timestamp before it checks the signature, so a forged
frame with a future timestamp can make later genuine frames look replayed (they are then rejected
and counted: a fault, never a torque).

Fast path (unsigned links): a chunk that is one valid MAVLink2 ATTITUDE or HIGHRES_IMU frame is
unpacked here (:meth:`FrameScanner.fast_decode`: header arithmetic, the CRC, one reused
:class:`FastFrame` per type) instead of by pymavlink's ``decode`` (one message object per frame,
≈ 7–10 µs); the same fields and checks follow.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Collection
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample
from drivers.mavframe import MAVLINK1_STX, MAVLINK2_OVERHEAD_BYTES, MAVLINK2_STX
from drivers.mavlink_faults import FaultWindow
from drivers.mavlink_link import BadFrame, MavlinkCodec, MavlinkTransport, WireSpec, classify_bad, wire_spec
from drivers.mavlink_sources import SourceLock
from drivers.mavlink_stats import MavlinkImuStats
from drivers.mavparse import (
    INCOMPLETE,
    NOT_A_FRAME,
    crc_ok,
    frame_length,
    frame_seq,
    frame_source,
    next_start,
)

MSG_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
MSG_BAD_DATA = mavlink2.MAVLINK_MSG_ID_BAD_DATA


class FastHeader:
    __slots__ = ("msgId", "srcComponent", "srcSystem")

    def __init__(self, msg_id: int) -> None:
        self.msgId = msg_id
        self.srcSystem = 0
        self.srcComponent = 0


class FastFrame:
    """One ATTITUDE or HIGHRES_IMU frame decoded by :meth:`FrameScanner.fast_decode`, shaped like the
    pymavlink message the link's handler reads (``_header``, ``_msgbuf``, the fields); one reused
    object per message type."""

    __slots__ = ("_header", "_msgbuf", "fields_updated", "pitch", "pitchspeed", "roll", "rollspeed",
                 "time_boot_ms", "xacc", "yacc", "yaw", "yawspeed", "zacc")

    def __init__(self, msg_id: int) -> None:
        self._header = FastHeader(msg_id)
        self._msgbuf = b""
        self.time_boot_ms = 0
        self.roll = self.pitch = self.yaw = self.rollspeed = self.pitchspeed = self.yawspeed = 0.0
        self.xacc = self.yacc = self.zacc = 0.0
        self.fields_updated = 0


class FrameScanner:
    """Budgeted frame splitting and bad-frame accounting (see the module docstring)."""

    def __init__(self, transport: MavlinkTransport, codec: MavlinkCodec, stats: MavlinkImuStats,
                 window: FaultWindow, sources: SourceLock, used_ids: Collection[int],
                 handle: Callable[[int, Any, ImuSample], int], tap: Callable[[int, bytes], None] | None, *,
                 stream: bool, poll_budget_bytes: int, max_chunks_per_poll: int, fast_decode: bool) -> None:
        self.codec = codec
        self.stats = stats
        self.tap = tap
        self.stream = stream                  # a byte stream: a frame may continue in the next chunk
        self.poll_budget_bytes = poll_budget_bytes
        self.max_chunks_per_poll = max_chunks_per_poll
        self.fast_decode_on = fast_decode
        self._read = transport.read
        self._push = window.push
        self._sources = sources
        self._route = sources.route
        self._used_ids = used_ids
        self._handle = handle
        self.buf = b""                        # the chunk being parsed, from pos (budget left the rest)
        self.pos = 0
        self.tail = b""                       # stream: a frame's beginning, completed by the next chunk
        self.chunks: deque[bytes] = deque()   # read, not yet parsed (start-up backlog)
        self.heard = False                    # some input arrived
        self.accepted = 0                     # frames accepted by this parse
        self._chunk_bad = False               # this chunk already counted a bad frame / garbage
        self._chunk_garbage = False
        att_spec, hri_spec = wire_spec(mavlink2.MAVLink_attitude_message), wire_spec(
            mavlink2.MAVLink_highres_imu_message)
        assert att_spec is not None and hri_spec is not None
        self._att_spec: WireSpec = att_spec
        self._hri_spec: WireSpec = hri_spec
        self._att_frame = FastFrame(MSG_ATTITUDE)
        self._hri_frame = FastFrame(MSG_HIGHRES_IMU)
        fi = att_spec.field_index
        self._att_idx = tuple(fi[n] for n in ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed",
                                              "pitchspeed", "yawspeed"))
        fi = hri_spec.field_index
        self._hri_idx = tuple(fi[n] for n in ("xacc", "yacc", "zacc", "fields_updated"))

    def reset(self) -> None:
        """Drop the partial input (after an unexpected exception in pymavlink)."""
        self.codec.reset()
        self.buf = b""
        self.pos = 0
        self.tail = b""

    @property
    def pending_bytes(self) -> int:
        """Bytes read from the link and not parsed yet (the byte budget left them for the next poll)."""
        return len(self.buf) - self.pos + len(self.tail) + sum(len(c) for c in self.chunks)

    def has_pending(self) -> bool:
        """The budget left input for the next parse."""
        return bool(self.chunks) or self.pos < len(self.buf)

    def parse(self, now_ns: int, sample: ImuSample) -> int:
        """Frames out of the pending chunk (then new chunks) until ``poll_budget_bytes`` are used
        (a frame begun is finished: at most MAVLINK_MAX_FRAME_BYTES over); the frames accepted."""
        self.accepted = 0
        budget = self.poll_budget_bytes
        used = 0
        reads = 0
        buf, pos = self.buf, self.pos
        chunks = self.chunks
        read = self._read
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
                self.heard = True
                if self.tail:
                    data = self.tail + data
                    self.tail = b""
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
                    self.tail = buf[pos:end]           # the rest comes with the next chunk
                else:
                    self._garbage()                    # a datagram never carries part of a frame
                used += end - pos
                pos = end
                continue
            k = self._frame(now_ns, buf, pos, n, sample)
            used += k
            pos += k
        self.buf, self.pos = buf, pos
        return self.accepted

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
            if src == self._sources.ap_src:
                # the autopilot's other traffic: CRC-checked for the sequence accounting only
                spec = mavlink2.mavlink_map.get(mid)
                if spec is not None:
                    if not crc_ok(buf, pos, n, spec.crc_extra):
                        return self._bad(now_ns, buf[pos:pos + n], BadFrame.BAD_CRC, n)
                    self._autopilot_other(now_ns, buf[pos:pos + n], mid, frame_seq(buf, pos), src)
                    return n
            self.stats.unknown += 1               # never a source: an unchecked frame proves nothing
            return n
        frame = buf if pos == 0 and n == len(buf) else buf[pos:pos + n]   # a datagram of one frame: no copy
        if (self.fast_decode_on and (mid in (MSG_ATTITUDE, MSG_HIGHRES_IMU)) and buf[pos] == MAVLINK2_STX
                and buf[pos + 2] == 0):
            fast = self.fast_decode(frame)
            if fast is None:
                mav = self.codec.mav            # counted as pymavlink counts a bad frame
                mav.total_bytes_received += n
                mav.total_packets_received += 1
                return self._bad(now_ns, frame, BadFrame.BAD_CRC, n)
            self.accepted += self._handle(now_ns, fast, sample)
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
                self.accepted += self._handle(now_ns, msg, sample)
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
            if kind == BadFrame.SIGNATURE:
                st.signature_fail += 1
                self._push(0, 0, 0, 1)
            elif kind == BadFrame.BAD_CRC:
                st.bad_crc += 1
                self._push(0, 1, 0, 0)
            else:
                st.malformed += 1
                self._push(0, 1, 0, 0)
        return n if not self.stream or kind != BadFrame.BAD_CRC else 1

    def _autopilot_other(self, now_ns: int, raw: bytes, mid: int, seq: int, src: int) -> None:
        """A good frame of a type we do not use from the autopilot: only its sequence number counts."""
        if self.tap is not None:
            self.tap(now_ns, raw)
        self.stats.unknown += 1
        lost = self._route(mid, None, src, seq, now_ns)
        if lost >= 0:
            self._push(lost, 0, 0, 0)

    def fast_decode(self, data: bytes) -> FastFrame | None:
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
