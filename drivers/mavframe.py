"""MAVLink framing constants, in one place (values as pymavlink's generated dialect defines them).

MAVLink 1 frame: ``STX 0xFE | len | seq | sys | comp | msgid | payload | crc16`` (8 bytes
around the payload). MAVLink 2 frame: ``STX 0xFD | len | incompat | compat | seq | sys |
comp | msgid (3) | payload | crc16`` (a 10-byte header + 2-byte CRC = 12 bytes), plus a
13-byte signature when ``incompat & MAVLINK_IFLAG_SIGNED``. The largest MAVLink 2 frame is
12 + 255 + 13 = 280 bytes. The IMU driver, the link-load check, the flight recorder and the
log reader take these names from here.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as _mavlink2

MAVLINK1_STX: int = _mavlink2.PROTOCOL_MARKER_V1                 # 0xFE
MAVLINK2_STX: int = _mavlink2.PROTOCOL_MARKER_V2                 # 0xFD
MAVLINK1_OVERHEAD_BYTES: int = _mavlink2.HEADER_LEN_V1 + 2       # 6-byte header + CRC
MAVLINK2_HEADER_BYTES: int = _mavlink2.HEADER_LEN_V2             # 10
MAVLINK2_OVERHEAD_BYTES: int = MAVLINK2_HEADER_BYTES + 2         # header + CRC = 12
MAVLINK2_SIGNATURE_BYTES: int = _mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN   # 13
MAVLINK_IFLAG_SIGNED: int = _mavlink2.MAVLINK_IFLAG_SIGNED       # incompat flag: frame is signed
MAVLINK_MAX_PAYLOAD_BYTES = 255
# 12 + 255 + 13 = 280
MAVLINK_MAX_FRAME_BYTES = MAVLINK2_OVERHEAD_BYTES + MAVLINK_MAX_PAYLOAD_BYTES + MAVLINK2_SIGNATURE_BYTES
