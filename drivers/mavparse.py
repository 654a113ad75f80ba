"""MAVLink framing without decoding: where a frame starts, how long it is, who sent it, is its CRC good.

The IMU driver's first pass over received bytes (pure functions, no I/O, no state). A frame is
found from its header alone (docs: drivers/mavframe.py for the layout)::

    v2: STX 0xFD | len | incompat | compat | seq | sys | comp | msgid (3, LE) | payload | crc | [sig 13]
    v1: STX 0xFE | len | seq | sys | comp | msgid | payload | crc

so the driver can skip a frame of a type it does not use by its length, without checking its CRC
or decoding it, and check the CRC (X.25 / CRC-16/MCRF4XX over header[1:] ‖ payload ‖ CRC_EXTRA)
only of the frames it will use. A v2 header with an incompat flag other than "signed" is not a
frame start (the byte is line garbage; the scan goes on at the next byte).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as _mavlink2

from drivers.mavframe import (
    MAVLINK1_OVERHEAD_BYTES,
    MAVLINK1_STX,
    MAVLINK2_HEADER_BYTES,
    MAVLINK2_OVERHEAD_BYTES,
    MAVLINK2_SIGNATURE_BYTES,
    MAVLINK2_STX,
    MAVLINK_IFLAG_SIGNED,
)

NOT_A_FRAME = -1     # frame_length(): the byte at pos cannot start a frame
INCOMPLETE = 0       # frame_length(): the header is not complete yet (more bytes needed)
_NOT_SIGNED = 0xFF & ~MAVLINK_IFLAG_SIGNED
_x25crc = _mavlink2.x25crc


def frame_length(buf: bytes, pos: int, end: int) -> int:
    """Wire length of the frame whose STX is ``buf[pos]`` (header, payload, CRC, signature);
    :data:`INCOMPLETE` when fewer than 3 bytes are there, :data:`NOT_A_FRAME` when ``buf[pos]`` is
    no STX or a v2 header has an unknown incompat flag."""
    stx = buf[pos]
    if stx == MAVLINK2_STX:
        if end - pos < 3:
            return INCOMPLETE
        flags = buf[pos + 2]
        if flags & _NOT_SIGNED:
            return NOT_A_FRAME
        return buf[pos + 1] + MAVLINK2_OVERHEAD_BYTES + (MAVLINK2_SIGNATURE_BYTES if flags else 0)
    if stx == MAVLINK1_STX:
        if end - pos < 2:
            return INCOMPLETE
        return buf[pos + 1] + MAVLINK1_OVERHEAD_BYTES
    return NOT_A_FRAME


def header_bytes(buf: bytes, pos: int) -> int:
    """Header length of the frame at ``pos`` (10 for v2, 6 for v1)."""
    return MAVLINK2_HEADER_BYTES if buf[pos] == MAVLINK2_STX else MAVLINK1_OVERHEAD_BYTES - 2


def frame_msg_id(buf: bytes, pos: int) -> int:
    """Message id of the (complete-header) frame at ``pos``."""
    if buf[pos] == MAVLINK2_STX:
        return buf[pos + 7] | (buf[pos + 8] << 8) | (buf[pos + 9] << 16)
    return buf[pos + 5]


def frame_source(buf: bytes, pos: int) -> int:
    """sys << 8 | comp of the frame at ``pos``."""
    if buf[pos] == MAVLINK2_STX:
        return (buf[pos + 5] << 8) | buf[pos + 6]
    return (buf[pos + 3] << 8) | buf[pos + 4]


def frame_seq(buf: bytes, pos: int) -> int:
    """Sequence number of the frame at ``pos``."""
    return buf[pos + 4] if buf[pos] == MAVLINK2_STX else buf[pos + 2]


def crc_ok(buf: bytes, pos: int, n: int, crc_extra: int) -> bool:
    """The frame buf[pos:pos + n] carries the right X.25 CRC for a message with ``crc_extra``."""
    sig = MAVLINK2_SIGNATURE_BYTES if buf[pos] == MAVLINK2_STX and buf[pos + 2] & MAVLINK_IFLAG_SIGNED else 0
    c = pos + n - 2 - sig
    crc = _x25crc(buf[pos + 1:c])
    crc.accumulate(bytes((crc_extra,)))
    return bool(crc.crc == buf[c] | (buf[c + 1] << 8))


def next_start(buf: bytes, pos: int, end: int) -> int:
    """Index of the next byte in [pos, end) that may start a frame (0xFD or 0xFE), else ``end``."""
    a = buf.find(b"\xfd", pos, end)
    b = buf.find(b"\xfe", pos, end if a < 0 else a)
    if b >= 0:
        return b
    return a if a >= 0 else end
