"""MAVLink fast paths against pymavlink, and the blocking wait of the IMU-triggered loop.

- :meth:`MavlinkCodec.encode_values` gives exactly pymavlink's bytes (and sequence numbers);
- :meth:`MavlinkImu` with its fast ATTITUDE/HIGHRES_IMU decode ends every poll in the same
  state as with pymavlink decoding everything (sample, statistics, fault reason, tapped frames),
  for streams with corrupted, truncated, concatenated, foreign and garbage chunks;
- ``PymavlinkTransport.wait_readable`` / ``MavlinkImu.wait_input`` on a real UDP socket on
  127.0.0.1 report readable only when a datagram is pending (no timing assertions).
"""

from __future__ import annotations

import math
import random
import socket
from dataclasses import replace
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample
from drivers.mavlink_imu import MavlinkImu
from drivers.mavlink_link import MavlinkCodec, MemoryLink, PymavlinkTransport, wire_spec
from firmware_py.config import Config
from tests.bus_helpers import free_udp_port

ATT = mavlink2.MAVLink_attitude_message
HRI = mavlink2.MAVLink_highres_imu_message

f32 = st.one_of(st.just(0.0), st.just(-0.0), st.floats(width=32, allow_nan=True, allow_infinity=True))
u32 = st.integers(0, 0xFFFFFFFF)


@settings(max_examples=150, deadline=None)
@given(tb=u32, vals=st.lists(f32, min_size=6, max_size=6), seq=st.integers(0, 255),
       sysid=st.integers(0, 255), comp=st.integers(0, 255))
def test_attitude_encode_values_matches_pymavlink(tb: int, vals: list[float], seq: int, sysid: int,
                                                  comp: int) -> None:
    a, b = MavlinkCodec(sysid, comp), MavlinkCodec(sysid, comp)
    a.seq = b.seq = seq
    for _ in range(2):          # two frames: the sequence advances the same way
        ref = a.encode(ATT(tb, *vals))
        got = b.encode_values(ATT, (tb, *vals))
        assert got == ref and a.seq == b.seq


@settings(max_examples=150, deadline=None)
@given(t_us=st.integers(0, (1 << 64) - 1), vals=st.lists(f32, min_size=13, max_size=13),
       fields=st.integers(0, 0xFFFF), ident=st.integers(0, 255))
def test_highres_imu_encode_values_matches_pymavlink(t_us: int, vals: list[float], fields: int,
                                                     ident: int) -> None:
    a, b = MavlinkCodec(1, 1), MavlinkCodec(1, 1)
    assert b.encode_values(HRI, (t_us, *vals, fields, ident)) == a.encode(HRI(t_us, *vals, fields, ident))


def test_encode_values_falls_back_for_arrays_and_signing() -> None:
    q = mavlink2.MAVLink_attitude_quaternion_message
    assert wire_spec(q) is None                      # repr_offset_q is an array
    a, b = MavlinkCodec(1, 1), MavlinkCodec(1, 1)
    vals = (5, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0.0, 0.0, 0.0, 0.0])
    assert b.encode_values(q, vals) == a.encode(q(*vals))
    key = bytes(range(32))
    a, b = MavlinkCodec(1, 1, key, 1000), MavlinkCodec(1, 1, key, 1000)
    assert b.encode_values(ATT, (1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)) == a.encode(ATT(1, 0.1, 0.2, 0.3, 0.0, 0.0,
                                                                                   0.0))


# ---------------------------------------------------------- fast decode ---
def _stream(seed: int, n: int) -> list[bytes]:
    """Chunks as a link delivers them: mostly single frames, plus every kind of trouble."""
    rng = random.Random(seed)
    ap = MavlinkCodec(1, 1)
    gcs = MavlinkCodec(255, 190)
    out: list[bytes] = []
    for k in range(n):
        r = rng.random()
        att = ap.encode(ATT(k, rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3), rng.uniform(-5, 5),
                            rng.uniform(-5, 5), rng.uniform(-5, 5)))
        hri = ap.encode(HRI(k * 1000, rng.uniform(-20, 20), 0.0 if r < 0.2 else rng.uniform(-20, 20),
                            rng.uniform(-20, 20), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                            rng.choice([0, 0b111, 0b011, 0b111111]), 0))
        if r < 0.55:                                     # in sequence order (a reordered frame is late)
            out += [att, hri]
        elif r < 0.62:                                   # bad CRC
            b = bytearray(att)
            b[-1] ^= 0x40
            out += [hri, bytes(b)]
        elif r < 0.67:                                   # two frames in one chunk
            out.append(att + hri)
        elif r < 0.72:                                   # split across chunks
            c = rng.randrange(1, len(att))
            out += [att[:c], att[c:], hri]
        elif r < 0.76:                                   # line garbage before a frame
            out += [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 6))) + att]
        elif r < 0.80:                                   # NaN / out of range
            out.append(ap.encode(ATT(k, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0)))
            out.append(ap.encode(ATT(k, 0.0, 0.0, 0.0, 99.0, 0.0, 0.0)))
        elif r < 0.84:                                   # a lost frame (sequence gap)
            out.append(hri)
        elif r < 0.88:                                   # other messages (ack, heartbeat, a GCS's command)
            out.append(ap.encode(mavlink2.MAVLink_command_ack_message(511, 0, 0, 0, 255, 191)))
            out.append(gcs.encode(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)))
        elif r < 0.92:                                   # truncated frame (then a good one)
            out += [att[:-3], hri]
        else:                                            # a length that does not match the chunk
            b = bytearray(att)
            b[1] = (b[1] + 1) & 0xFF
            out += [bytes(b), hri]
    return out


def _imu(cfg: Config, fast: bool) -> tuple[MavlinkImu, Any, list[tuple[int, bytes]]]:
    link = MemoryLink()
    taps: list[tuple[int, bytes]] = []
    imu = MavlinkImu(cfg.imu, transport=link.firmware_end(), tap=lambda t, b: taps.append((t, b)))
    imu.fast_decode = fast
    imu.open()
    return imu, link.sim_end(), taps


def _state(imu: MavlinkImu, s: ImuSample) -> tuple[Any, ...]:
    return (list(s.attitude_rad), list(s.rates_rad_s), list(s.accel_m_s2), s.attitude_rx_ns, s.accel_rx_ns,
            s.attitude_boot_ms, s.updates, imu.stats.as_dict(), imu.fault_reason(), imu.autopilot_system,
            imu.autopilot_component)


def test_fast_decode_leaves_the_driver_exactly_as_pymavlink_would(cfg: Config) -> None:
    for seed in range(6):
        chunks = _stream(seed, 400)
        a, a_in, a_taps = _imu(cfg, fast=True)
        b, b_in, b_taps = _imu(cfg, fast=False)
        sa, sb = ImuSample(), ImuSample()
        rng = random.Random(seed)
        t = 0
        i = 0
        while i < len(chunks):
            k = rng.randrange(1, 4)                      # 1..3 chunks pending per poll
            for c in chunks[i:i + k]:
                a_in.write(c)
                b_in.write(c)
            i += k
            t += 1_000_000
            na, nb = a.poll(t, sa), b.poll(t, sb)
            assert na == nb
            assert repr(_state(a, sa)) == repr(_state(b, sb))     # repr: NaN compares equal
        assert a_taps == b_taps
        assert a.stats.received > 300 and a.stats.bad_crc > 0 and a.stats.seq_lost > 0
        assert a.codec.mav.total_packets_received == b.codec.mav.total_packets_received


def test_fast_decode_is_off_with_signing(cfg: Config) -> None:
    c = replace(cfg.imu, signing_key_hex="11" * 32)
    imu = MavlinkImu(c, transport=MemoryLink().firmware_end())
    assert imu.fast_decode is False


# ----------------------------------------------------------- blocking wait ---

def test_wait_readable_reports_a_pending_datagram(cfg: Config) -> None:
    port = free_udp_port()
    imu = MavlinkImu(replace(cfg.imu, url=f"udpin:127.0.0.1:{port}"))
    imu.open()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert isinstance(imu.transport, PymavlinkTransport)
        assert imu.wait_input(2_000_000) is False            # nothing sent: times out
        assert imu.wait_input(0) is False
        frame = MavlinkCodec(1, 1).encode(ATT(7, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0))
        tx.sendto(frame, ("127.0.0.1", port))
        assert imu.wait_input(5_000_000_000) is True          # returns once it is readable
        s = ImuSample()
        assert imu.poll(1, s) == 1 and s.attitude_boot_ms == 7
        assert imu.wait_input(1_000_000) is False             # consumed: not readable any more
    finally:
        tx.close()
        imu.close()
    assert imu.transport.wait_readable(1_000) is True         # closed: cannot wait, caller polls


def test_wait_input_without_a_blocking_transport_returns_at_once(cfg: Config) -> None:
    imu = MavlinkImu(cfg.imu, transport=MemoryLink().firmware_end())
    assert imu.wait_input(10**12) is True
