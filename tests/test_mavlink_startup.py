"""drivers.mavlink_startup on its own: the start-up backlog cut against the frames' own stamps, and
the stream requests' re-send schedule and acknowledgements."""

from __future__ import annotations

from collections import deque
from types import SimpleNamespace

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample
from drivers.mavlink_commands import CMD_SET_MESSAGE_INTERVAL
from drivers.mavlink_imu import MavlinkImu
from drivers.mavlink_link import MavlinkCodec, MemoryLink
from drivers.mavlink_sources import SourceLock
from drivers.mavlink_startup import (
    REQUEST_PERIOD_NS,
    REQUEST_TRIES,
    STARTUP_DRAIN_BYTES,
    StreamRequests,
    drain_backlog,
)
from drivers.mavlink_stats import MavlinkImuStats
from firmware_py.config import Config

AGE_MS = 40.0


def _reader(chunks: list[bytes]) -> deque[bytes]:
    return deque(chunks)


def _frames(stamps: list[int]) -> list[bytes]:
    ap = MavlinkCodec(1, 1)
    out = []
    for k, t in enumerate(stamps):
        out.append(ap.encode(ap.mav.attitude_encode(t, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0)))
        if k % 3 == 0:                              # other traffic between the attitudes
            out.append(ap.encode(ap.mav.heartbeat_encode(2, 12, 0, 0, 4, 3)))
    return out


@settings(max_examples=150, deadline=None)
@given(stamps=st.lists(st.integers(0, 400), min_size=1, max_size=60), stream=st.booleans())
def test_backlog_keeps_what_follows_the_last_stale_attitude(stamps: list[int], stream: bool) -> None:
    frames = _frames(stamps)
    q = _reader(frames)
    keep, dropped, stale = drain_backlog(lambda: q.popleft() if q else b"", stream, AGE_MS)
    newest = max(stamps)
    old = [k for k, t in enumerate(stamps) if newest - t > AGE_MS]
    assert stale == len(old)
    # independent cut: everything up to and including the last stale ATTITUDE frame
    att_pos = [i for i, f in enumerate(frames) if f[7] == mavlink2.MAVLINK_MSG_ID_ATTITUDE]
    cut = att_pos[old[-1]] + 1 if old else 0
    assert keep is not None and b"".join(keep) == b"".join(frames[cut:])
    assert dropped == sum(len(f) for f in frames[:cut])
    assert all(keep) and len(keep) == (min(1, len(frames) - cut) if stream else len(frames) - cut)


def test_a_stale_datagram_backlog_is_no_parser_error(cfg: Config) -> None:
    """Before: the datagram of the last stale ATTITUDE was kept as an empty chunk, whose parse raised
    (parser_errors 1) and left the newest sample for the next poll."""
    link = MemoryLink()
    imu = MavlinkImu(cfg.imu, link.firmware_end(), timesync=False)
    imu.open()
    ap = MavlinkCodec(1, 1)
    for t in (0, 100, 200):
        link.sim_end().write(ap.encode(ap.mav.attitude_encode(t, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0)))
    s = ImuSample()
    assert imu.poll(1, s) == 1 and s.attitude_boot_ms == 200
    assert imu.stats.parser_errors == 0 and imu.backlog_discarded_samples == 2


def test_backlog_over_the_drain_limit_is_dropped_unread_and_nothing_read_is_no_drain() -> None:
    big = bytes(STARTUP_DRAIN_BYTES + 1)
    q = _reader([big])
    assert drain_backlog(lambda: q.popleft() if q else b"", True, AGE_MS) == (None, len(big), 0)
    assert drain_backlog(lambda: b"", False, AGE_MS) == (None, 0, 0)


class Wire:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.sent.append(data)


def test_requests_are_resent_until_acknowledged_at_most_request_tries_times() -> None:
    stats = MavlinkImuStats()
    lock = SourceLock(1, 1, (), stats, lambda *_: None)
    wire = Wire()
    req = StreamRequests(MavlinkCodec(245, 191), wire, ((30, 200.0), (105, 100.0)), stats, lock)  # type: ignore[arg-type]
    assert req.pending and not req.acked
    req.send()
    parsed = [MavlinkCodec(1, 1).feed(f) for f in wire.sent]
    assert [(m.command, m.param1, m.param2, m.target_system) for m in parsed] == [
        (CMD_SET_MESSAGE_INTERVAL, 30.0, 5000.0, 1), (CMD_SET_MESSAGE_INTERVAL, 105.0, 10000.0, 1)]
    for k in range(3 * REQUEST_TRIES):                  # every half period, never acknowledged
        req.resend(k * REQUEST_PERIOD_NS // 2)
    assert req.tries == REQUEST_TRIES and stats.requests_sent == 2 * REQUEST_TRIES
    ack = SimpleNamespace(command=CMD_SET_MESSAGE_INTERVAL, result=mavlink2.MAV_RESULT_ACCEPTED)
    nack = SimpleNamespace(command=CMD_SET_MESSAGE_INTERVAL, result=mavlink2.MAV_RESULT_DENIED)
    other = SimpleNamespace(command=mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, result=0)
    assert req.on_ack(ack) == 0 and req.pending
    req.on_ack(other)
    assert req.pending and stats.acks == 2
    req.on_ack(nack)
    assert not req.pending and req.acked and (stats.stream_acks, stats.stream_nacks) == (1, 1)
