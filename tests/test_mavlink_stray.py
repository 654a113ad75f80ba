"""One stray datagram is not a fault, the poll's parse work is bounded, and
only the messages the firmware uses are decoded (MavlinkImu over the in-memory datagram link)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample
from drivers.mavlink_imu import USED_MESSAGES, MavlinkImu
from drivers.mavlink_link import MavlinkCodec, MemoryEnd, MemoryLink
from firmware_py.config import Config

MS = 1_000_000


class Link:
    """The driver on one end of a datagram link, an autopilot (1/1) and a stranger writing the other."""

    def __init__(self, cfg: Config, **imu_kw: Any) -> None:
        from dataclasses import replace

        link = MemoryLink()
        self.peer = link.sim_end()
        self.imu = MavlinkImu(replace(cfg.imu, **imu_kw), link.firmware_end())
        self.imu.open()
        self.ap = MavlinkCodec(1, 1)
        self.sample = ImuSample()
        self.t_ns = 0
        self.k = 0

    def heartbeat(self) -> None:
        self.peer.write(self.ap.encode(self.ap.mav.heartbeat_encode(2, 12, 0, 0, 4)))

    def att(self) -> None:
        self.k += 1
        self.peer.write(self.ap.encode(self.ap.mav.attitude_encode(self.k, 0.1, -0.1, 0.0, 0.0, 0.0, 0.0)))

    def poll(self) -> int:
        self.t_ns += MS
        return self.imu.poll(self.t_ns, self.sample)


def _random(n: int, seed: int) -> bytes:
    return np.random.default_rng(seed).integers(0, 256, n, dtype=np.uint8).tobytes()


@pytest.mark.parametrize("seed", range(8))
def test_a_1500_byte_random_datagram_is_one_counted_event_not_a_fault(cfg: Config, seed: int) -> None:
    """Before: "imu bad crc burst" (its fragments counted as many bad frames) and phantom
    foreign sources from frames whose CRC was never checked."""
    ln = Link(cfg)
    ln.heartbeat()
    for _ in range(20):
        ln.att()
        ln.poll()
    ln.peer.write(_random(1500, seed))
    for _ in range(20):
        ln.att()
        ln.poll()
    assert ln.imu.fault_reason() == ""
    assert ln.imu.foreign_sources() == [] and ln.imu.stats.foreign == 0
    assert ln.imu.stats.bad_crc + ln.imu.stats.malformed <= 1
    assert ln.sample.updates == 40 and ln.imu.stats.seq_lost == 0


@settings(max_examples=40, deadline=None)
@given(st.binary(min_size=1, max_size=3000))
def test_any_one_datagram_counts_at_most_one_bad_frame(data: bytes) -> None:
    from firmware_py.config import load_config
    from tests.conftest import REPO

    ln = Link(load_config(REPO / "config" / "agro.toml"))
    ln.peer.write(data)
    for _ in range(3):
        ln.poll()
    w = ln.imu._window
    assert w.bad_crc + w.sig <= 1
    assert ln.imu.fault_reason() == ""
    assert ln.imu.stats.foreign == 0 or len(data) >= 12     # only a whole, CRC-checked frame is a source


def test_a_9000_byte_datagram_is_parsed_under_the_byte_budget(cfg: Config) -> None:
    """Before: one poll parsed the whole datagram (2.7–10.9 ms on the bench: IMU_STALE)."""
    ln = Link(cfg, poll_budget_bytes=2048)
    ln.heartbeat()
    ln.att()
    ln.poll()
    ln.peer.write(_random(9000, 5))
    ln.att()                              # a good frame behind the stray datagram
    updates = ln.sample.updates
    polls = 0
    fw_end = ln.imu.transport
    assert isinstance(fw_end, MemoryEnd)

    def parsed() -> int:                  # bytes read from the link and not left pending
        return fw_end.bytes_read - ln.imu.pending_bytes

    while ln.sample.updates == updates:
        before = parsed()
        ln.poll()
        polls += 1
        assert parsed() - before <= 2048 + 280     # the budget, plus the frame begun when it ran out
        assert polls <= 6
    assert polls >= 9000 // (2048 + 280)   # it really was spread over several cycles
    assert ln.imu.fault_reason() == ""


def test_unused_messages_are_skipped_without_decoding(cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    """Only USED_MESSAGES reach pymavlink's decoder; the autopilot's other traffic still counts in its
    sequence (no false loss), a stranger's is never a source."""
    ln = Link(cfg)
    decoded: list[int] = []
    mav = ln.imu.codec.mav
    orig = mav.decode

    def spy(buf: bytearray) -> Any:
        m = orig(buf)
        decoded.append(m._header.msgId)
        return m

    monkeypatch.setattr(mav, "decode", spy)
    gcs = MavlinkCodec(7, 1)
    ln.heartbeat()
    for i in range(30):
        ln.att()
        ln.peer.write(ln.ap.encode(ln.ap.mav.system_time_encode(i, i)))        # not used: skipped
        ln.peer.write(gcs.encode(gcs.mav.system_time_encode(i, i)))
        ln.poll()
    assert set(decoded) <= USED_MESSAGES and mavlink2.MAVLINK_MSG_ID_HEARTBEAT in decoded
    assert mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME not in decoded
    assert ln.imu.stats.unknown == 60
    assert ln.imu.stats.seq_lost == 0 and ln.imu.fault_reason() == ""
    assert ln.imu.stats.foreign == 0 and ln.sample.updates == 30


def test_a_frame_of_an_unknown_id_never_creates_a_source(cfg: Config) -> None:
    """pymavlink returns MAVLink_unknown for an id outside the dialect without any CRC check: such
    a frame (here with a wrong CRC) was counted as a foreign source before."""
    ln = Link(cfg)
    ln.heartbeat()
    ln.poll()
    frame = bytes([0xFD, 4, 0, 0, 9, 42, 7, 0x56, 0x34, 0x12, 1, 2, 3, 4, 0xAA, 0xBB])
    ln.peer.write(frame)
    ln.poll()
    assert ln.imu.foreign_sources() == [] and ln.imu.stats.unknown == 1
