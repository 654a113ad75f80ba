"""Start-up of a MAVLink IMU link: the stream-rate requests and the first poll's backlog drain.

Stream requests: :class:`StreamRequests` sends one COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL (511;
param1 = message id, param2 = interval µs = 1e6 / rate) per configured stream, addressed to the
autopilot (:mod:`drivers.mavlink_commands`). Until every request is acknowledged (COMMAND_ACK,
accepted or refused) they are re-sent every ``REQUEST_PERIOD_NS`` once traffic has been heard
(``udpin`` cannot send before that), at most ``REQUEST_TRIES`` times.

Backlog: the first poll that finds input drains what the link buffered before we listened (a
serial port's backlog, queued datagrams; at most ``STARTUP_DRAIN_BYTES``, the rest dropped unread)
and drops everything up to the last ATTITUDE whose ``time_boot_ms`` is more than
imu.max_sample_age_ms older than the newest one (:func:`drain_backlog`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavframe import MAVLINK2_HEADER_BYTES, MAVLINK2_STX
from drivers.mavlink_commands import stream_ack, stream_requests
from drivers.mavlink_link import MavlinkCodec, MavlinkTransport
from drivers.mavlink_sources import SourceLock
from drivers.mavlink_stats import MavlinkImuStats
from drivers.mavparse import crc_ok, frame_length, frame_msg_id, next_start

REQUEST_PERIOD_NS = 1_000_000_000
REQUEST_TRIES = 10
STARTUP_DRAIN_BYTES = 65536          # the first poll's backlog read (more is dropped unread)
_ATTITUDE_CRC_EXTRA = mavlink2.MAVLink_attitude_message.crc_extra


class StreamRequests:
    """SET_MESSAGE_INTERVAL per (message id, rate Hz) in ``streams`` to the autopilot ``sources``
    knows (configured or locked on), and their acknowledgements (see the module docstring)."""

    def __init__(self, codec: MavlinkCodec, transport: MavlinkTransport, streams: Sequence[tuple[int, float]],
                 stats: MavlinkImuStats, sources: SourceLock) -> None:
        self.codec = codec
        self.transport = transport
        self.streams = tuple(streams)
        self.stats = stats
        self._sources = sources
        self.next_ns = 0                      # when a re-send is due
        self.tries = 0
        self.pending = not self.acked         # some request not acknowledged yet (updated by on_ack)

    @property
    def acked(self) -> bool:
        """Every stream request acknowledged (accepted or refused)."""
        return self.stats.stream_acks + self.stats.stream_nacks >= len(self.streams)

    def send(self) -> None:
        """One SET_MESSAGE_INTERVAL per configured stream (interval µs = 1e6 / rate)."""
        ap = self._sources
        for msg in stream_requests(self.codec.mav, ap.autopilot_system, ap.autopilot_component, self.streams):
            self.transport.write(self.codec.encode(msg))
            self.stats.requests_sent += 1
        self.tries += 1

    def resend(self, now_ns: int) -> None:
        """Re-send when due, unacknowledged and tries are left (call it once traffic was heard)."""
        if now_ns >= self.next_ns and self.pending and self.tries < REQUEST_TRIES:
            self.next_ns = now_ns + REQUEST_PERIOD_NS
            self.send()

    def on_ack(self, msg: Any) -> int:
        """A COMMAND_ACK (from the autopilot): counted, and as a stream request's answer; 0."""
        st = self.stats
        st.acks += 1
        a = stream_ack(msg)
        if a > 0:
            st.stream_acks += 1
        elif a < 0:
            st.stream_nacks += 1
        self.pending = not self.acked
        return 0


def drain_backlog(read: Callable[[], bytes], stream: bool, max_sample_age_ms: float
                  ) -> tuple[list[bytes] | None, int, int]:
    """Everything ``read`` has now: (the chunks left to parse, bytes dropped, ATTITUDE samples
    dropped). Chunks beyond ``STARTUP_DRAIN_BYTES`` are dropped unread; of the rest (joined into
    one on a ``stream`` link) every byte up to the end of the last ATTITUDE more than
    ``max_sample_age_ms`` older than the newest ATTITUDE is dropped (no empty chunk is left). None
    instead of the chunks: nothing was read (no backlog drained yet)."""
    got: list[bytes] = []
    total = 0
    dropped = 0
    while True:
        data = read()
        if not data:
            break
        if total + len(data) > STARTUP_DRAIN_BYTES:
            dropped += len(data)
            continue
        got.append(data)
        total += len(data)
    if not got:
        return None, dropped, 0
    chunks = [b"".join(got)] if stream else got
    times: list[tuple[int, int, int]] = []          # (chunk, end of frame, time_boot_ms)
    for ci, c in enumerate(chunks):
        pos, end = 0, len(c)
        while pos < end:
            n = frame_length(c, pos, end)
            if n <= 0 or pos + n > end:
                pos = next_start(c, pos + 1, end)
                continue
            if (c[pos] == MAVLINK2_STX and frame_msg_id(c, pos) == mavlink2.MAVLINK_MSG_ID_ATTITUDE
                    and crc_ok(c, pos, n, _ATTITUDE_CRC_EXTRA)):
                payload = c[pos + MAVLINK2_HEADER_BYTES:pos + n - 2]
                payload += bytes(4 - len(payload)) if len(payload) < 4 else b""
                times.append((ci, pos + n, int.from_bytes(payload[:4], "little")))
            pos += n
    newest = max((t for _c, _e, t in times), default=-1)
    cut_chunk, cut_pos = 0, 0
    for ci, e, t in times:
        if newest - t > max_sample_age_ms:
            cut_chunk, cut_pos = ci, e
    dropped += sum(len(chunks[ci]) for ci in range(cut_chunk)) + cut_pos
    stale = sum(1 for _c, _e, t in times if newest - t > max_sample_age_ms)
    keep = chunks[cut_chunk:]
    if cut_pos:
        keep[0] = keep[0][cut_pos:]
        if not keep[0]:      # the cut ends its chunk: no empty chunk to parse
            del keep[0]
    return keep, dropped, stale
