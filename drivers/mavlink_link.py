"""MAVLink byte transports and the pure MAVLink2 codec the IMU driver and simulator share.

Two concerns, kept apart:

* **Framing** (:class:`MavlinkCodec`, no I/O): bytes in → messages out (pymavlink's
  generated MAVLink2 parser, ``parse_char``, with ``robust_parsing`` on so that a bad
  prefix, a bad CRC or a bad signature comes back as a ``MAVLink_bad_data`` message
  instead of an exception), and message → wire bytes (``pack``), optionally signed
  (MAVLink2 signing: SHA-256 over key ‖ frame ‖ link id ‖ 48-bit timestamp, first 6 bytes).
* **Transport** (:class:`MavlinkTransport`): moves bytes, never blocks on read.
  :class:`PymavlinkTransport` opens a real pymavlink connection from a config URL
  (``udpin:127.0.0.1:14550``, ``udpout:127.0.0.1:14550``, ``/dev/ttyACM0,921600``);
  :class:`MemoryLink` is an in-process two-ended byte pipe for deterministic lockstep
  HIL and tests (``firmware_end()`` ↔ ``sim_end()``).

Link budget (:func:`link_load`, also behind ``agro check-config`` through
:mod:`drivers.busload`): a UART byte costs 10 bit times (8N1), so at 921600
baud 40-byte ATTITUDE frames fit 2304 times a second and 75-byte HIGHRES_IMU frames 1228;
both at 1 kHz do not fit on one UART (docs/design.md §10). UDP/USB links are not rate-bound here.
"""

from __future__ import annotations

import select
import socket
import struct
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Sequence
from enum import IntEnum
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from drivers.errors import ConfigError, SensorError
from drivers.mavframe import MAVLINK2_OVERHEAD_BYTES, MAVLINK2_SIGNATURE_BYTES

# Wire size of a MAVLink2 frame: 10-byte header + payload + 2-byte CRC (+13 when signed).
# The payload size (with extensions) is the generated unpacker's; MAVLink2 may truncate
# trailing zero bytes, so real frames are at most this long (ATTITUDE 40, HIGHRES_IMU 75).
SERIAL_BITS_PER_BYTE = 10   # start + 8 data + stop
_NO_FDS: list[Any] = []


class BadFrame(IntEnum):
    """What a ``MAVLink_bad_data`` from the robust parser means."""

    GARBAGE = 0      # bytes before a start marker (line noise, start-up junk)
    BAD_CRC = 1      # a whole frame whose X.25 CRC (with CRC_EXTRA) did not match
    SIGNATURE = 2    # signing on, frame unsigned or signature/timestamp rejected
    MALFORMED = 3    # bad incompat flags / length / payload


def classify_bad(reason: str) -> BadFrame:
    """Map pymavlink's bad-data reason text to a :class:`BadFrame` (prefix compare, no regex)."""
    if reason.startswith("Bad prefix"):
        return BadFrame.GARBAGE
    if reason.startswith("invalid MAVLink CRC"):
        return BadFrame.BAD_CRC
    if reason.startswith("Invalid signature"):
        return BadFrame.SIGNATURE
    return BadFrame.MALFORMED


def frame_seq_source(buf: bytes | bytearray) -> tuple[int, int]:
    """(seq, sys<<8 | comp) from a raw MAVLink1/2 frame header (v2: bytes 4,5,6; v1: 2,3,4)."""
    if buf[0] == mavlink2.PROTOCOL_MARKER_V2:
        return buf[4], (buf[5] << 8) | buf[6]
    return buf[2], (buf[3] << 8) | buf[4]


_V2_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")


class WireSpec:
    """What packing/unpacking one array-free MAVLink message type needs (from pymavlink's class)."""

    __slots__ = ("crc_extra", "crc_extra_byte", "field_index", "msg_id", "msgtype", "unpacker", "wire_index")

    def __init__(self, msgtype: Any) -> None:
        self.msgtype = msgtype
        self.msg_id = int(msgtype.id)
        self.crc_extra = int(msgtype.crc_extra)
        self.crc_extra_byte = bytes((self.crc_extra,))
        self.unpacker: struct.Struct = msgtype.unpacker
        names = list(msgtype.fieldnames)
        # wire position k holds field ordered_fieldnames[k]; unpack()[orders[i]] is field i
        self.wire_index = tuple(names.index(n) for n in msgtype.ordered_fieldnames)
        self.field_index = {n: int(msgtype.orders[i]) for i, n in enumerate(names)}


_WIRE_SPECS: dict[Any, WireSpec | None] = {}


def wire_spec(msgtype: Any) -> WireSpec | None:
    """The (cached) :class:`WireSpec` of a pymavlink message class; None when it has array fields."""
    try:
        return _WIRE_SPECS[msgtype]
    except KeyError:
        spec = WireSpec(msgtype) if all(n == 1 for n in msgtype.lengths) else None
        _WIRE_SPECS[msgtype] = spec
        return spec


def parse_signing_key(key_hex: str) -> bytes | None:
    """32-byte signing secret from 64 hex characters, None for ''."""
    if not key_hex:
        return None
    try:
        key = bytes.fromhex(key_hex)
    except ValueError as e:
        raise ConfigError(f"imu.signing_key_hex: expected 64 hex characters, got {key_hex!r}") from e
    if len(key) != 32:
        raise ConfigError(f"imu.signing_key_hex: expected 32 bytes (64 hex characters), got {len(key)} bytes")
    return key


class MavlinkCodec:
    """MAVLink2 framing without I/O: ``feed(bytes)``/``next()`` parse, ``encode(msg)`` packs.

    Incoming: with a signing key, unsigned frames and frames with a wrong signature or an
    old timestamp (per link/system/component stream) are returned as bad data
    (``BadFrame.SIGNATURE``). ``signing_timestamp`` (10 µs units since 2015-01-01) is the
    starting point for outgoing signatures and the "new stream is at most 60 s old" check;
    0 accepts any first timestamp and then follows the highest one received.
    """

    __slots__ = ("mav",)

    def __init__(self, system_id: int, component_id: int, signing_key: bytes | None = None,
                 signing_timestamp: int = 0, link_id: int = 0) -> None:
        self.mav: Any = mavlink2.MAVLink(None, system_id, component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = signing_timestamp

    def feed(self, data: bytes | bytearray) -> Any:
        """Add bytes; return the first complete message (or bad-data record) or None."""
        return self.mav.parse_char(data)

    def next(self) -> Any:
        """Next complete message already buffered, or None."""
        return self.mav.parse_char(b"")

    def reset(self) -> None:
        """Drop partial input (after an unexpected parser error)."""
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self.mav.have_prefix_error = False

    def encode(self, msg: Any) -> bytes:
        """Pack ``msg`` with this codec's system/component id and sequence; advance the sequence."""
        buf: bytes = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def encode_values(self, msgtype: Any, values: Sequence[Any]) -> bytes:
        """``encode(msgtype(*values))`` without building the pymavlink message object: the same
        bytes (MAVLink2: payload in wire order, trailing zero bytes stripped, X.25 CRC with
        CRC_EXTRA; tests compare with pymavlink). Signing or an array field → :meth:`encode`."""
        mav = self.mav
        spec = wire_spec(msgtype)
        if spec is None or mav.signing.sign_outgoing:
            return self.encode(msgtype(*values))
        payload = spec.unpacker.pack(*[values[i] for i in spec.wire_index])
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        msg_id = spec.msg_id
        head = _V2_HEADER.pack(mavlink2.PROTOCOL_MARKER_V2, plen, 0, 0, mav.seq, mav.srcSystem,
                               mav.srcComponent, msg_id & 0xFFFF, msg_id >> 16)
        body = head[1:] + payload[:plen]
        crc = mavlink2.x25crc(body + spec.crc_extra_byte).crc
        mav.seq = (mav.seq + 1) & 0xFF
        return head[:1] + body + _CRC.pack(crc)

    @property
    def seq(self) -> int:
        """Sequence number the next encoded frame gets."""
        return int(self.mav.seq)

    @seq.setter
    def seq(self, value: int) -> None:
        self.mav.seq = value & 0xFF

    def advance_signing_time(self, timestamp_10us: int) -> None:
        """Outgoing signatures use at least this timestamp (monotonic: never goes back)."""
        s = self.mav.signing
        if timestamp_10us > s.timestamp:
            s.timestamp = timestamp_10us


def frame_bytes(msg_id: int, signed: bool = False) -> int:
    """Maximum wire size of one MAVLink2 frame of ``msg_id`` in bytes."""
    try:
        payload = int(mavlink2.mavlink_map[msg_id].unpacker.size)
    except KeyError as e:
        raise ConfigError(f"mavlink: no message with id {msg_id} in the common dialect") from e
    return payload + MAVLINK2_OVERHEAD_BYTES + (MAVLINK2_SIGNATURE_BYTES if signed else 0)


def link_kind(url: str) -> str:
    """'udp', 'tcp', 'usb' (USB CDC ACM: the baud rate is meaningless) or 'serial' (a UART) for a
    pymavlink url (``udpin:127.0.0.1:14550``, ``/dev/ttyUSB0,921600``, ``/dev/ttyACM0``)."""
    scheme = url.split(":", 1)[0].lower()
    if scheme in ("udp", "udpin", "udpout", "udpbcast", "mcast"):
        return "udp"
    if scheme in ("tcp", "tcpin"):
        return "tcp"
    device = url.split(",", 1)[0]
    if "ttyACM" in device or "usbmodem" in device:
        return "usb"
    return "serial"


def is_serial_url(url: str) -> bool:
    """True for a UART (``/dev/ttyUSB0,921600``, ``/dev/ttyS1``), whose byte rate the baud rate bounds."""
    return link_kind(url) == "serial"


def link_load(url: str, baud: int, rates_hz: dict[int, float], signed: bool = False) -> float:
    """Fraction of a UART's capacity the streams use: Σ rate·frame_bytes·10 / baud.

    0.0 for links without a fixed bit rate (UDP, TCP, USB CDC ACM).
    """
    if not is_serial_url(url):
        return 0.0
    if baud <= 0:
        raise ConfigError(f"imu.serial_baud: must be > 0, got {baud}")
    bits_s = sum(rate * frame_bytes(mid, signed) * SERIAL_BITS_PER_BYTE for mid, rate in rates_hz.items())
    return bits_s / baud


class MavlinkTransport(ABC):
    """Moves raw MAVLink bytes. ``read`` never blocks; ``open`` may (start-up only)."""

    #: True when every ``read`` returns whole datagrams (UDP): a frame never continues in the next
    #: chunk. False for byte streams (serial, TCP), where it may.
    datagrams: bool = False

    @abstractmethod
    def open(self) -> None:
        """Open the connection (idempotent)."""

    @abstractmethod
    def read(self) -> bytes:
        """One pending chunk (a datagram or what a serial port has buffered), ``b''`` if none."""

    @abstractmethod
    def write(self, data: bytes) -> None:
        """Send bytes, best effort, without blocking."""

    @abstractmethod
    def close(self) -> None:
        """Release the connection (idempotent)."""

    def wait_readable(self, timeout_ns: int) -> bool:
        """Block until input may be pending or ``timeout_ns`` has passed; True when it may.
        Default (a transport with nothing to block on): True at once."""
        return True


class MemoryEnd(MavlinkTransport):
    """One end of a :class:`MemoryLink`: ``write`` lands in the peer's receive queue."""

    __slots__ = ("_peer", "_rx", "bytes_read", "bytes_written", "datagrams", "name")

    def __init__(self, name: str, datagrams: bool = True) -> None:
        self.name = name
        self.datagrams = datagrams          # False: a byte stream, like a serial port
        self._rx: deque[bytes] = deque()
        self._peer: MemoryEnd | None = None
        self.bytes_written = 0
        self.bytes_read = 0

    def open(self) -> None:
        return None

    def read(self) -> bytes:
        if self._rx:
            data = self._rx.popleft()
            self.bytes_read += len(data)
            return data
        return b""

    def write(self, data: bytes) -> None:
        if data and self._peer is not None:
            self._peer._rx.append(bytes(data))
            self.bytes_written += len(data)

    def close(self) -> None:
        return None

    def pending_chunks(self) -> int:
        """Chunks waiting to be read at this end."""
        return len(self._rx)


class MemoryLink:
    """In-process byte pipe with two ends, FIFO, lossless, zero latency.

    ``datagrams`` (default) makes every write one datagram, as over UDP; False makes the link a byte
    stream, as a serial port (a reader must reassemble frames across chunks).
    ``fw = link.firmware_end()`` goes to :class:`drivers.mavlink_imu.MavlinkImu`,
    ``sim = link.sim_end()`` to :class:`hil.robot.imu_sim.ImuSimulator`; what one end writes the
    other reads, chunk by chunk, in order. Deterministic: nothing depends on wall time.
    """

    __slots__ = ("_fw", "_sim")

    def __init__(self, datagrams: bool = True) -> None:
        self._fw = MemoryEnd("firmware", datagrams)
        self._sim = MemoryEnd("sim", datagrams)
        self._fw._peer = self._sim
        self._sim._peer = self._fw

    def firmware_end(self) -> MemoryEnd:
        return self._fw

    def sim_end(self) -> MemoryEnd:
        return self._sim


class PymavlinkTransport(MavlinkTransport):
    """A real link through ``pymavlink.mavutil.mavlink_connection`` (used only for its I/O).

    UDP sockets are non-blocking; serial ports are opened with ``timeout=0`` (needs
    pyserial). ``udpin`` can only send after the first datagram arrived (it replies to
    the peers it has heard from); the IMU driver re-sends its stream requests for that.
    """

    READ_MAX_BYTES = 4096
    UDP_MAX_BYTES = 65535

    def __init__(self, url: str, baud: int = 921600, source_system: int = 255,
                 source_component: int = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER) -> None:
        if not url:
            raise ConfigError("imu.url: empty connection string")
        self.url = url
        self.baud = baud
        self.source_system = source_system
        self.source_component = source_component
        self._conn: Any = None
        self._sock: socket.socket | None = None     # UDP fast path (see open)
        self._poller: Any = None
        self._wait_fds: list[Any] | None = None      # what wait_readable selects on (None: cannot)
        self._udp_server = False
        self._clients: set[tuple[str, int]] = set()
        self.read_errors = 0
        self.write_errors = 0

    def open(self) -> None:
        if self._conn is not None:
            return
        from pymavlink import mavutil  # imported lazily: it loads a whole dialect at import

        url = self.url[len("serial:"):] if self.url.startswith("serial:") else self.url
        try:
            self._conn = mavutil.mavlink_connection(url, baud=self.baud, source_system=self.source_system,
                                                    source_component=self.source_component)
        except ModuleNotFoundError as e:
            raise SensorError(f"imu.url {self.url!r}: serial links need pyserial ({e})") from e
        except (OSError, ValueError) as e:
            raise SensorError(f"imu.url {self.url!r}: cannot open MAVLink connection: {e}") from e
        port = getattr(self._conn, "port", None)
        if isinstance(port, socket.socket) and port.type == socket.SOCK_DGRAM:
            # UDP: poll(0) + recvfrom on the socket itself (≈ 0.4 µs when idle) instead of
            # mavudp.recv, which raises and catches an exception for every empty read.
            self._sock = port
            self._poller = select.poll()
            self._poller.register(port, select.POLLIN)
            self._udp_server = bool(getattr(self._conn, "udp_server", False))
            self._wait_fds = [port]
            self.datagrams = True
        else:
            fd = getattr(self._conn, "fd", None)     # serial: pymavlink's mavserial has the port's fd
            self._wait_fds = [fd] if isinstance(fd, int) and fd >= 0 else None

    @property
    def connection(self) -> Any:
        """The underlying pymavlink mavfile (None before open)."""
        return self._conn

    def wait_readable(self, timeout_ns: int) -> bool:
        """Block until input may be pending or ``timeout_ns`` has passed (select(2): µs timeout);
        True when readable. Without a descriptor to wait on (not open, exotic links) True at once:
        the caller's non-blocking :meth:`read` finds out. For the IMU-triggered loop."""
        fds = self._wait_fds
        if fds is None:
            return True
        try:
            r, _w, _x = select.select(fds, _NO_FDS, _NO_FDS, timeout_ns * 1e-9 if timeout_ns > 0 else 0.0)
        except (OSError, ValueError):
            self.read_errors += 1
            return True
        return bool(r)

    def read(self) -> bytes:
        sock = self._sock
        if sock is not None:
            if not self._poller.poll(0):
                return b""
            try:
                data, addr = sock.recvfrom(self.UDP_MAX_BYTES)
            except OSError:
                self.read_errors += 1
                return b""
            if self._udp_server and addr not in self._clients:
                # what mavudp.recv does: udpin replies to every peer it has heard from
                self._clients.add(addr)
                self._conn.clients.add(addr)
                self._conn.clients_last_alive[addr] = time.time()
            return bytes(data)
        conn = self._conn
        if conn is None:
            return b""
        try:
            data = conn.recv(self.READ_MAX_BYTES)
        except OSError:
            self.read_errors += 1
            return b""
        if not data:          # mavudp returns '' (a str) when nothing is pending
            return b""
        return data if isinstance(data, bytes) else bytes(data)

    def write(self, data: bytes) -> None:
        conn = self._conn
        if conn is None:
            return
        try:
            conn.write(data)
        except OSError:
            self.write_errors += 1

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None
                self._sock = None
                self._poller = None
                self._wait_fds = None
                self._clients.clear()


def open_transport(url: str, baud: int, source_system: int = 255,
                   source_component: int = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER) -> PymavlinkTransport:
    """A (not yet opened) real transport for a config URL."""
    return PymavlinkTransport(url, baud, source_system, source_component)
