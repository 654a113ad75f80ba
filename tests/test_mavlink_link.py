"""MAVLink transports and codec: memory pipe, real UDP transport, frame sizes, link load."""

from __future__ import annotations

import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink_link import (
    BadFrame,
    MavlinkCodec,
    MemoryLink,
    PymavlinkTransport,
    classify_bad,
    frame_bytes,
    frame_seq_source,
    link_load,
    parse_signing_key,
)
from firmware_py.errors import ConfigError, SensorError


def test_memory_link_is_a_fifo_in_both_directions() -> None:
    link = MemoryLink()
    fw, sim = link.firmware_end(), link.sim_end()
    sim.write(b"abc")
    sim.write(b"de")
    fw.write(b"xyz")
    assert fw.pending_chunks() == 2
    assert (fw.read(), fw.read(), fw.read()) == (b"abc", b"de", b"")
    assert (sim.read(), sim.read()) == (b"xyz", b"")
    assert (sim.bytes_written, fw.bytes_read, fw.bytes_written) == (5, 5, 3)


def _full_frame(msg_id: int, signed: bool) -> bytes:
    """A frame whose last payload byte is non-zero, so MAVLink2 truncates nothing."""
    codec = MavlinkCodec(1, 1, b"k" * 32 if signed else None)
    mav = codec.mav
    msg = {mavlink2.MAVLINK_MSG_ID_ATTITUDE: mav.attitude_encode(1, 1, 1, 1, 1, 1, 1.5),
           mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: mav.highres_imu_encode(1, *[1.0] * 13, 63, 3),
           mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: mav.attitude_quaternion_encode(
               1, 1, 0, 0, 0, 0, 0, 0, [1.0, 1.0, 1.0, 1.0]),
           mavlink2.MAVLINK_MSG_ID_SCALED_IMU: mav.scaled_imu_encode(1, *[1] * 9, 300)}[msg_id]
    return codec.encode(msg)


@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("msg_id", [30, 31, 105, 26])
def test_frame_bytes_matches_a_packed_frame(msg_id: int, signed: bool) -> None:
    assert frame_bytes(msg_id, signed) == len(_full_frame(msg_id, signed))


def test_link_load_on_a_921600_baud_uart() -> None:
    # docs/design.md §10: 921600 baud carries about 2300 ATTITUDE/s — 10 bits per byte, 40-byte frames
    assert frame_bytes(30) == 40
    assert link_load("/dev/ttyUSB0", 921600, {30: 2304.0}) == pytest.approx(1.0)
    both = link_load("/dev/ttyUSB0,921600", 921600, {30: 1000.0, 105: 1000.0})
    assert both == pytest.approx(1000 * (40 + 75) * 10 / 921600)
    assert both > 1.0                             # both streams at 1 kHz do not fit on one UART
    assert link_load("udpin:127.0.0.1:14550", 921600, {30: 1000.0, 105: 1000.0}) == 0.0
    assert link_load("/dev/ttyACM0,921600", 921600, {30: 1000.0, 105: 1000.0}) == 0.0   # USB CDC: no baud
    with pytest.raises(ConfigError, match="id 9999"):
        frame_bytes(9999)


def test_bad_data_classification_from_the_real_parser() -> None:
    good = _full_frame(30, False)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    codec = MavlinkCodec(2, 2)
    kinds = []
    for chunk in (b"\x01\x02junk", bytes(bad_crc), good):
        m = codec.feed(chunk)
        while m is not None:
            kinds.append(classify_bad(m.reason) if m.get_type() == "BAD_DATA" else m.get_type())
            m = codec.next()
    assert kinds == [BadFrame.GARBAGE, BadFrame.BAD_CRC, "ATTITUDE"]
    signed = MavlinkCodec(2, 2, b"a" * 32)
    m = signed.feed(good)
    assert classify_bad(m.reason) == BadFrame.SIGNATURE
    assert frame_seq_source(good) == (0, (1 << 8) | 1)


def test_signing_key_parsing_names_the_field() -> None:
    assert parse_signing_key("") is None
    assert parse_signing_key("ab" * 32) == b"\xab" * 32
    with pytest.raises(ConfigError, match="signing_key_hex"):
        parse_signing_key("zz" * 32)
    with pytest.raises(ConfigError, match="32 bytes"):
        parse_signing_key("ab" * 8)


def test_udp_transport_reads_without_blocking_and_round_trips() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rx = PymavlinkTransport(f"udpin:127.0.0.1:{port}")
    tx = PymavlinkTransport(f"udpout:127.0.0.1:{port}")
    rx.open()
    tx.open()
    try:
        assert rx.read() == b""                 # nothing pending: returns at once
        tx.write(b"\xfdhello")
        data = b""
        for _ in range(100000):
            data = rx.read()
            if data:
                break
        assert data == b"\xfdhello"
        rx.write(b"back")                       # udpin answers the peer it heard from
        back = b""
        for _ in range(100000):
            back = tx.read()
            if back:
                break
        assert back == b"back"
    finally:
        rx.close()
        tx.close()


def test_unopenable_links_raise_sensor_error_naming_the_url() -> None:
    with pytest.raises(SensorError, match="/dev/agro-no-such-tty"):
        PymavlinkTransport("/dev/agro-no-such-tty,921600").open()
    with pytest.raises(SensorError, match=r"udpin:127\.0\.0\.1:notaport"):
        PymavlinkTransport("udpin:127.0.0.1:notaport").open()
    with pytest.raises(ConfigError, match=r"imu\.url"):
        PymavlinkTransport("")
