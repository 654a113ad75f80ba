"""One autopilot and tolerant sequence tracking in MavlinkImu: foreign sources are ignored and
counted, the autopilot lock, duplicates / late frames are not loss."""

from __future__ import annotations

import dataclasses
import functools
import struct
import time
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample
from drivers.mavlink_imu import FAULT_SEQ_GAP, MavlinkImu
from drivers.mavlink_link import MavlinkCodec, MemoryLink, PymavlinkTransport
from drivers.mavlink_seq import DUPLICATE, LATE, SeqTracker
from firmware_py.config import Config, ImuConfig, load_config
from tests.bus_helpers import free_udp_port
from tests.conftest import REPO

MS = 1_000_000


def _imu(cfg: Config, **kw: Any) -> tuple[MavlinkImu, Any, ImuSample]:
    link = MemoryLink()
    imu = MavlinkImu(dataclasses.replace(cfg.imu, **kw), link.firmware_end())
    imu.open()
    return imu, link.sim_end(), ImuSample()


def _att(codec: MavlinkCodec, boot_ms: int, roll: float) -> bytes:
    return codec.encode(codec.mav.attitude_encode(boot_ms, roll, -roll, 0.5 * roll, roll, 0.0, 0.0))


def _heartbeat(codec: MavlinkCodec, mav_type: int, autopilot: int) -> bytes:
    return codec.encode(codec.mav.heartbeat_encode(mav_type, autopilot, 0, 0, mavlink2.MAV_STATE_ACTIVE, 3))


# ---- one autopilot -------------------------------------------------------------------------

def test_mirrored_attitude_from_a_second_system_never_reaches_the_sample(cfg: Config) -> None:
    imu, wire, s = _imu(cfg)                     # shipped config: autopilot 1/1
    ap, other = MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    for k in range(300):
        wire.write(_att(ap, k, 0.3))
        wire.write(_att(other, k, -0.3))         # the mirror image, interleaved
        imu.poll(k * MS, s)
        assert s.attitude_rad[0] == struct.unpack("<f", struct.pack("<f", 0.3))[0]
    assert s.updates == 300
    assert imu.stats.received == 300
    assert imu.stats.foreign == 300
    assert imu.foreign_sources() == [(2, 1, 300)]
    assert imu.foreign_text() == "foreign 2/1: 300"
    assert imu.stats.seq_lost == 0 and imu.fault_reason() == ""


def test_lock_on_first_autopilot_heartbeat_and_keep_it(cfg: Config) -> None:
    imu, wire, s = _imu(cfg, autopilot_system=0, autopilot_component=0)
    gcs, ap, vehicle2 = MavlinkCodec(255, 190), MavlinkCodec(1, 1), MavlinkCodec(2, 1)
    wire.write(_heartbeat(gcs, mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID))
    wire.write(_heartbeat(ap, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID))
    wire.write(_att(vehicle2, 1, -0.2))          # before any lock: not used
    imu.poll(0, s)
    assert not imu.locked and s.updates == 0
    assert imu.stats.unlocked == 1
    assert "no autopilot HEARTBEAT yet" in imu.lock_text()
    wire.write(_heartbeat(ap, mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4))
    wire.write(_att(ap, 2, 0.25))
    imu.poll(MS, s)
    assert imu.locked and (imu.autopilot_system, imu.autopilot_component) == (1, 1)
    assert s.updates == 1
    note = imu.take_lock_note()
    assert note.startswith("imu: locked on to autopilot 1/1")
    assert imu.take_lock_note() == ""             # logged once
    # a second autopilot later does not move the lock
    wire.write(_heartbeat(vehicle2, mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA))
    wire.write(_att(vehicle2, 3, -0.25))
    wire.write(_att(ap, 3, 0.24))
    imu.poll(2 * MS, s)
    assert imu.autopilot_system == 1 and s.updates == 2 and s.attitude_rad[0] > 0.0
    # the two HEARTBEATs that did not lock count too: a GCS and a non-autopilot component
    assert imu.foreign_sources() == [(255, 190, 1), (1, 1, 1), (2, 1, 2)]
    assert imu.stats.foreign == 4


def test_arm_only_from_the_autopilot_or_configured_systems(cfg: Config) -> None:
    imu, wire, s = _imu(cfg)
    stranger, ap_side = MavlinkCodec(42, 190), MavlinkCodec(1, 191)
    arm = (0, 0, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0, 0, 0, 0, 0, 0, 0)
    wire.write(stranger.encode(stranger.mav.command_long_encode(*arm)))
    imu.poll(0, s)
    assert imu.take_arm_request() == 0 and imu.stats.foreign == 1
    wire.write(ap_side.encode(ap_side.mav.command_long_encode(*arm)))   # same system as the autopilot
    imu.poll(1, s)
    assert imu.take_arm_request() == 1
    imu2, wire2, s2 = _imu(cfg, command_systems=(42,))
    cmd = stranger.encode(stranger.mav.command_long_encode(*arm))
    wire2.write(cmd)
    wire2.write(cmd)                                                     # a duplicated datagram
    imu2.poll(0, s2)
    assert imu2.take_arm_request() == 1 and imu2.stats.arm_commands == 1



def test_plain_pymavlink_autopilot_and_a_mirrored_second_system_over_udp(cfg: Config) -> None:
    """Peers written with pymavlink's own mavutil connection and encoder (no hil/ code)."""
    port = free_udp_port()
    fw_t = PymavlinkTransport(f"udpin:127.0.0.1:{port}", source_system=cfg.imu.source_system)
    imu = MavlinkImu(dataclasses.replace(cfg.imu, autopilot_system=0, autopilot_component=0), fw_t)
    imu.open()
    ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    mirror = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=2, source_component=1)
    s = ImuSample()
    try:
        mirror.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        ap.mav.heartbeat_send(mavlink2.MAV_TYPE_GROUND_ROVER, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4)
        rolls = []
        for k in range(50):
            ap.mav.attitude_send(k, 0.4, 0.1, 0.0, 0.5, 0.0, 0.0)
            mirror.mav.attitude_send(k, -0.4, -0.1, 0.0, -0.5, 0.0, 0.0)
            time.sleep(0.001)
            imu.poll(k * MS, s)
            if s.updates:
                rolls.append(s.attitude_rad[0])
        deadline = time.monotonic() + 2.0
        while imu.stats.received + imu.stats.foreign < 100 and time.monotonic() < deadline:
            time.sleep(0.001)
            imu.poll(60 * MS, s)
            rolls.append(s.attitude_rad[0])
        assert imu.locked and imu.autopilot_system == 1
        assert imu.stats.received == 50
        assert imu.stats.foreign == 51                 # 50 ATTITUDE + its HEARTBEAT
        assert rolls and all(r > 0.39 for r in rolls)
    finally:
        imu.close()
        ap.close()
        mirror.close()


# ---- sequence numbers ----------------------------------------------------------------------

def test_one_duplicated_datagram_is_not_255_lost_frames(cfg: Config) -> None:
    imu, wire, s = _imu(cfg)
    ap = MavlinkCodec(1, 1)
    for k in range(50):
        frame = _att(ap, k, 0.1)
        wire.write(frame)
        if k == 20:
            wire.write(frame)
        imu.poll(k * MS, s)
    assert imu.stats.duplicates == 1
    assert imu.stats.seq_lost == 0
    assert imu.fault_reason() == ""
    assert s.updates == 50


def test_reordered_pair_is_late_not_loss_and_a_real_gap_still_faults(cfg: Config) -> None:
    imu, wire, s = _imu(cfg)
    ap = MavlinkCodec(1, 1)
    frames = [_att(ap, k, 0.1) for k in range(40)]
    frames[10], frames[11] = frames[11], frames[10]
    for k, f in enumerate(frames):
        wire.write(f)
        imu.poll(k * MS, s)
    assert (imu.stats.late, imu.stats.seq_lost) == (1, 0)
    assert s.attitude_boot_ms == 39
    ap.seq = (ap.seq + imu.seq_gap_fault) & 0xFF    # seq_gap_fault frames never sent
    wire.write(_att(ap, 60, 0.1))
    imu.poll(41 * MS, s)
    assert imu.stats.seq_lost == imu.seq_gap_fault
    assert imu.fault_reason() == FAULT_SEQ_GAP


def test_tracker_resynchronises_after_a_long_silence() -> None:
    t = SeqTracker(1, 20 * MS)
    assert t.classify(0, 10, 0) == 0
    assert t.classify(0, 10, 1) == DUPLICATE
    assert t.classify(0, 9, 2) != 0 and t.classify(0, 9, 2) == DUPLICATE  # 9 was late, then a repeat
    # 200 frames lost during a 100 ms dropout: (10 + 201) mod 256 looks "older" without the pause
    assert t.classify(0, (10 + 201) & 0xFF, 100 * MS) == 200


@st.composite
def _deliveries(draw: st.DrawFn) -> tuple[list[int], int]:
    """Indices 0..n-1 sent; some lost (runs ≤ 40), delivered ones displaced ≤ 40 places,
    some duplicated up to 40 places later. Returns (arrival order of indices, expected loss)."""
    n = draw(st.integers(2, 900))
    lost = set()
    i = 1
    while i < n:
        if draw(st.integers(0, 9)) == 0:
            run = draw(st.integers(1, 40))
            lost.update(range(i, min(n, i + run)))
            i += run + 1
        else:
            i += 1
    delivered = [k for k in range(n) if k not in lost]
    keyed = [(0.0, 0)]
    for k in delivered[1:]:
        keyed.append((k + draw(st.integers(0, 40)) + 0.5, k))
        if draw(st.integers(0, 19)) == 0:
            keyed.append((k + draw(st.integers(0, 40)) + 0.7, k))
    keyed.sort()
    order = [k for _key, k in keyed]
    top = max(delivered)
    expected = sum(1 for k in range(top + 1) if k not in set(delivered))
    return order, expected


@functools.cache
def _shipped_imu() -> ImuConfig:
    return load_config(REPO / "config" / "agro.toml").imu


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
@given(_deliveries())
@settings(max_examples=150, deadline=None)
def test_loss_equals_sequence_numbers_never_delivered(case: tuple[list[int], int]) -> None:
    order, expected = case
    link = MemoryLink()
    imu = MavlinkImu(_shipped_imu(), link.firmware_end())
    s = ImuSample()
    ap = MavlinkCodec(1, 1)
    frames = {}
    for k in range(max(order) + 1):
        ap.seq = k & 0xFF
        frames[k] = _att(ap, k, 0.1)
    wire = link.sim_end()
    seen: set[int] = set()
    dup = late = 0
    top = -1
    for j, k in enumerate(order):
        if k in seen:
            dup += 1
        elif k < top:
            late += 1
        seen.add(k)
        top = max(top, k)
        wire.write(frames[k])
        imu.poll(j * 1000, s)                     # 1 µs apart: never a resynchronising pause
    assert imu.stats.seq_lost == expected
    assert imu.stats.duplicates == dup
    assert imu.stats.late == late
    assert imu.stats.received == len(seen) - late
    assert s.attitude_boot_ms == max(order)      # the sample never goes back in time


def test_tracker_classify_codes_are_negative() -> None:
    assert DUPLICATE < 0 and LATE < 0
