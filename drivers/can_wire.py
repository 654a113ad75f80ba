"""CAN frames in the wire formats of python-can's backends, decoded without a ``can.Message``: pure
functions, no I/O (the readers that call them are in :mod:`drivers.can_rx`).

- :func:`parse_socketcan`: a ``struct can_frame`` / ``canfd_frame`` as a SocketCAN raw socket returns
  it, decoded as python-can's ``capture_message`` does (header by a precompiled ``struct``).
- :func:`decode_udp`: a python-can 4.6.1 udp_multicast datagram (``can/interfaces/udp_multicast/
  utils.py``: a msgpack map of the ``can.Message`` keyword arguments, ``data`` as bin), decoded as
  ``unpack_message(..., check=True)`` does — from the raw bytes when it is exactly what python-can's
  packer writes (:func:`parse_udp_raw`), else through msgpack (:func:`parse_udp_multicast`), which
  falls back to python-can's own decoder for anything unusual; with an id filter (``accept``)
  applied first, since that backend has no kernel filter.

A decoded frame is an :class:`RxFrame`: a reused slot with :class:`can.Message`'s field names, whose
``data`` is one of a few preallocated ``memoryview`` s of the slot's buffer (:func:`slot_views`).
``tests/test_can_rx.py`` checks every function against python-can's own decode.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import Any

import can

from drivers.canid import CAN_ERR_FLAG, CAN_ERR_MASK, STANDARD_ID_MAX
from drivers.errors import ProtocolError

# linux/can.h
CLASSIC_MAX_LEN = 8
FD_MAX_LEN = 64

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_SFF_MASK = STANDARD_ID_MAX   # linux/can.h: the 11-bit id bits
CAN_MTU = 16
CANFD_MTU = 72
CANFD_BRS = 0x01
CANFD_ESI = 0x02
CAN_MAX_RAW_DLC = 15
SOCKETCAN_HEADER = struct.Struct("=IBB1xB")     # can_id, len, flags, len8_dlc (python-can's layout)
_FD_LENS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
# data length → the CAN FD length python-can rounds it up to (dissect_can_frame); -1: above 64, which
# python-can refuses (its rounding finds no length)
_FD_ROUND = (*(next(v for v in _FD_LENS if v >= n) for n in range(FD_MAX_LEN + 1)),
             *((-1,) * (255 - FD_MAX_LEN)))

UDP_MAX_DATAGRAM = 4096         # python-can's GeneralPurposeUdpMulticastBus.max_buffer
# the keyword arguments of can.Message a datagram may carry (python-can's pack_message writes these)
UDP_KEYS = frozenset(("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                      "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch",
                      "error_state_indicator"))
UNCLAIMED = -1


class RxFrame:
    """One received frame, with :class:`can.Message`'s field names; a reused preallocated slot."""

    __slots__ = ("arbitration_id", "bitrate_switch", "data", "dlc", "error_state_indicator",
                 "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame")

    def __init__(self) -> None:
        self.arbitration_id = 0
        self.is_extended_id = False
        self.is_remote_frame = False
        self.is_error_frame = False
        self.is_fd = False
        self.bitrate_switch = False
        self.error_state_indicator = False
        self.dlc = 0
        self.data: memoryview | bytes | bytearray = b""

    def as_tuple(self) -> tuple[int, bool, bool, bool, bool, bool, bool, int, bytes]:
        """(id, extended, remote, error, fd, brs, esi, dlc, data) — for tests and tools, allocates."""
        return (self.arbitration_id, self.is_extended_id, self.is_remote_frame, self.is_error_frame,
                self.is_fd, self.bitrate_switch, self.error_state_indicator, self.dlc, bytes(self.data))


def message_tuple(msg: can.Message) -> tuple[int, bool, bool, bool, bool, bool, bool, int, bytes]:
    """The same tuple as :meth:`RxFrame.as_tuple` for a python-can message."""
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.is_fd,
            msg.bitrate_switch, msg.error_state_indicator, msg.dlc, bytes(msg.data))



def slot_views(buf: bytearray | memoryview, offset: int, size: int) -> tuple[memoryview, ...]:
    """Views of ``buf[offset:offset + n]`` for n = 0..8 and one of all ``size`` bytes (last): a
    classic frame's payload view is then looked up, not sliced, per frame."""
    mv = memoryview(buf)
    return (*(mv[offset:offset + n] for n in range(CLASSIC_MAX_LEN + 1)), mv[offset:offset + size])


def _view(views: Sequence[memoryview], n: int) -> memoryview:
    return views[n] if n <= CLASSIC_MAX_LEN else views[-1][:n]


def parse_socketcan(buf: bytes | bytearray | memoryview, offset: int, nbytes: int, frame: RxFrame,
                    data: Sequence[memoryview]) -> None:
    """Fill ``frame`` from the ``struct can_frame`` (``nbytes`` = 16) or ``canfd_frame`` (72) at
    ``buf[offset:]``, exactly as python-can's ``capture_message`` builds its Message.

    ``data``: :func:`slot_views` of the payload bytes (``buf[offset + 8:]``); the frame's ``data``
    becomes one of them. ProtocolError for a length above 64 (python-can's decode fails there too).
    Standard ids are masked to 11 bits, others to 29; flags come from the EFF/RTR/ERR bits; BRS/ESI
    only for FD frames; a classic frame's ``len8_dlc`` (9..15) is its dlc when the length is 8; a
    remote frame carries no data (python-can's Message drops it)."""
    can_id, length, flags, len8_dlc = SOCKETCAN_HEADER.unpack_from(buf, offset)
    length = _FD_ROUND[length]
    if length < 0:
        raise ProtocolError(f"SocketCAN frame with data length {length} (at most {FD_MAX_LEN})")
    fd = nbytes == CANFD_MTU
    dlc = length
    if not fd:
        flags = 0
        if length == CLASSIC_MAX_LEN and CLASSIC_MAX_LEN < len8_dlc <= CAN_MAX_RAW_DLC:
            dlc = len8_dlc
    ext = bool(can_id & CAN_EFF_FLAG)
    rtr = bool(can_id & CAN_RTR_FLAG)
    frame.arbitration_id = can_id & CAN_ERR_MASK if ext else can_id & CAN_SFF_MASK
    frame.is_extended_id = ext
    frame.is_remote_frame = rtr
    frame.is_error_frame = bool(can_id & CAN_ERR_FLAG)
    frame.is_fd = fd
    frame.bitrate_switch = bool(flags & CANFD_BRS)
    frame.error_state_indicator = bool(flags & CANFD_ESI)
    frame.dlc = dlc
    # python-can slices frame[8:8 + len]: never past the bytes read
    frame.data = data[0] if rtr else _view(data, length if length <= nbytes - 8 else nbytes - 8)


def _message_into(msg: can.Message, frame: RxFrame, store: bytearray, view: Sequence[memoryview]) -> None:
    n = len(msg.data)
    store[:n] = msg.data
    # the values as python-can keeps them (a foreign sender's None or 1 stays what it is: the
    # drivers test truthiness only)
    frame.arbitration_id = msg.arbitration_id
    frame.is_extended_id = msg.is_extended_id
    frame.is_remote_frame = msg.is_remote_frame
    frame.is_error_frame = msg.is_error_frame
    frame.is_fd = msg.is_fd
    frame.bitrate_switch = msg.bitrate_switch
    frame.error_state_indicator = msg.error_state_indicator
    frame.dlc = msg.dlc
    frame.data = _view(view, n)


def _slow_udp(datagram: bytes | memoryview, frame: RxFrame, store: bytearray,
              view: Sequence[memoryview]) -> None:
    """Anything the fast path does not take (unusual types, keys): python-can's own decode."""
    from can.interfaces.udp_multicast.utils import unpack_message

    try:
        msg = unpack_message(datagram, replace={"timestamp": 0.0}, check=True)
    except Exception as exc:
        raise ProtocolError(f"udp_multicast datagram is not a python-can frame: {type(exc).__name__}: "
                            f"{exc}") from exc
    if len(msg.data) > len(store):
        raise ProtocolError(f"udp_multicast frame 0x{msg.arbitration_id:X}: {len(msg.data)} data bytes")
    _message_into(msg, frame, store, view)


def parse_udp_multicast(datagram: bytes | memoryview, unpackb: Callable[..., Any], frame: RxFrame,
                        store: bytearray, view: Sequence[memoryview], accept: Sequence[int] | None) -> bool:
    """Decode one python-can udp_multicast datagram into ``frame``, as
    ``unpack_message(datagram, replace={"timestamp": t}, check=True)`` would; False when ``accept``
    (an 11-bit id → claiming index table, UNCLAIMED = not ours) drops it: an extended id, or a standard
    id no driver claims. Error frames are never dropped. ProtocolError for what python-can refuses.

    ``store``/``view``: the slot's payload buffer (64 bytes) and its :func:`slot_views`; the frame's
    data becomes one of them. The timestamp in the datagram is ignored (python-can replaces it
    with the receive time). Well-typed maps are decoded here; anything else goes to python-can's
    decoder, so the result is python-can's in every case."""
    try:
        d = unpackb(datagram, raw=False)
    except Exception as exc:
        raise ProtocolError(f"udp_multicast datagram is not msgpack: {type(exc).__name__}: {exc}") from exc
    if type(d) is not dict or not d.keys() <= UDP_KEYS:
        _slow_udp(datagram, frame, store, view)
        return _accepted(frame, accept)
    arb = d.get("arbitration_id", 0)
    ext = d.get("is_extended_id", True)
    rtr = d.get("is_remote_frame", False)
    err = d.get("is_error_frame", False)
    fd = d.get("is_fd", False)
    brs = d.get("bitrate_switch", False)
    esi = d.get("error_state_indicator", False)
    dlc = d.get("dlc")
    data = d.get("data")
    if (type(arb) is not int or type(ext) is not bool or type(rtr) is not bool or type(err) is not bool
            or type(fd) is not bool or type(brs) is not bool or type(esi) is not bool
            or not (dlc is None or type(dlc) is int) or not (data is None or type(data) is bytes)):
        _slow_udp(datagram, frame, store, view)
        return _accepted(frame, accept)
    # the id filter first: nothing is checked or copied for a frame that is not ours
    if accept is not None and not err and (ext or not 0 <= arb <= STANDARD_ID_MAX or accept[arb] < 0):
        return False
    if data is None or rtr:
        data = b""
    n = len(data)
    if dlc is None:
        dlc = n
    # can.Message._check, in its order
    if rtr and err:
        raise ProtocolError("udp_multicast frame: a message cannot be a remote and an error frame")
    if rtr and fd:
        raise ProtocolError("udp_multicast frame: CAN FD does not support remote frames")
    if arb < 0 or arb >= (0x20000000 if ext else 0x800):
        raise ProtocolError(f"udp_multicast frame: arbitration id {arb} out of range "
                            f"({'extended' if ext else 'standard'})")
    if dlc < 0 or dlc > (FD_MAX_LEN if fd else CLASSIC_MAX_LEN):
        raise ProtocolError(f"udp_multicast frame 0x{arb:X}: DLC {dlc} out of range")
    if not rtr and dlc != n:
        raise ProtocolError(f"udp_multicast frame 0x{arb:X}: DLC {dlc} but {n} data bytes")
    if not fd and (brs or esi):
        raise ProtocolError(f"udp_multicast frame 0x{arb:X}: BRS/ESI set on a classic frame")
    store[:n] = data
    frame.arbitration_id = arb
    frame.is_extended_id = ext
    frame.is_remote_frame = rtr
    frame.is_error_frame = err
    frame.is_fd = fd
    frame.bitrate_switch = brs
    frame.error_state_indicator = esi
    frame.dlc = dlc
    frame.data = _view(view, n)
    return True


# python-can's pack_message layout, up to is_error_frame (a fixmap of 11; timestamp a float64)
_UDP_HEAD = b"\x8b\xa9timestamp\xcb"
_UDP_ARB = b"\xaearbitration_id"
_UDP_EXT = b"\xaeis_extended_id"
_UDP_RTR = b"\xafis_remote_frame"
_UDP_ERR = b"\xaeis_error_frame"
_UDP_FALSE = 0xC2


_UDP_CHANNEL_NIL = b"\xa7channel\xc0\xa3dlc"
_UDP_DATA = b"\xa4data\xc4"
_UDP_FD = b"\xa5is_fd"
_UDP_BRS = b"\xaebitrate_switch"
_UDP_ESI = b"\xb5error_state_indicator"
_UDP_TRUE = 0xC3
NOT_RAW = -1


def parse_udp_raw(buf: bytearray, nbytes: int, view: memoryview, frame: RxFrame, store: bytearray,
                  views: Sequence[memoryview], accept: Sequence[int] | None) -> int:
    """The datagram ``buf[:nbytes]`` decoded from its raw bytes when it is exactly what python-can's
    ``pack_message`` writes for a frame python-can accepts (11-bit or 29-bit id as uint ≤ 32 bit,
    booleans, no channel, dlc a fixint, data a bin8 of dlc bytes, nothing after): 1 (``frame``
    filled), 0 (dropped by ``accept``, as :func:`parse_udp_multicast` would drop it) or
    :data:`NOT_RAW` (anything else, also what python-can would refuse: decode it with
    :func:`parse_udp_multicast`, which gives python-can's answer). ``view``: a memoryview of ``buf``.
    The same field checks as ``can.Message._check``; no msgpack, no dict. A data frame whose id
    ``accept`` does not claim is dropped as soon as its id and flags are read."""
    if nbytes < 120 or not buf.startswith(_UDP_HEAD) or not buf.startswith(_UDP_ARB, 20):
        return NOT_RAW
    b = buf[35]
    if b < 0x80:
        arb, p = b, 36
    elif b == 0xCC:
        arb, p = buf[36], 37
    elif b == 0xCD:
        arb, p = (buf[36] << 8) | buf[37], 38
    elif b == 0xCE:
        arb, p = (buf[36] << 24) | (buf[37] << 16) | (buf[38] << 8) | buf[39], 40
    else:
        return NOT_RAW
    if not (buf.startswith(_UDP_EXT, p) and buf.startswith(_UDP_RTR, p + 16)
            and buf.startswith(_UDP_ERR, p + 33)):
        return NOT_RAW
    ext, rtr, err = buf[p + 15], buf[p + 32], buf[p + 48]
    if (ext != _UDP_TRUE and ext != _UDP_FALSE) or (err != _UDP_TRUE and err != _UDP_FALSE):
        return NOT_RAW
    is_ext = ext == _UDP_TRUE
    is_err = err == _UDP_TRUE
    # the id filter first: a frame that is not ours costs nothing more (an invalid rest of such a
    # datagram, which python-can would refuse, is then not counted as an error)
    if accept is not None and not is_err and (is_ext or arb > STANDARD_ID_MAX or accept[arb] < 0):
        return 0
    if not buf.startswith(_UDP_CHANNEL_NIL, p + 49):
        return NOT_RAW
    dlc = buf[p + 62]
    q = p + 63
    if dlc >= 0x80 or not buf.startswith(_UDP_DATA, q):
        return NOT_RAW
    n = buf[q + 6]
    d0 = q + 7
    r = d0 + n
    if r + 46 != nbytes or not (buf.startswith(_UDP_FD, r) and buf.startswith(_UDP_BRS, r + 7)
                                and buf.startswith(_UDP_ESI, r + 23)):
        return NOT_RAW
    fd, brs, esi = buf[r + 6], buf[r + 22], buf[r + 45]
    for v in (rtr, fd, brs, esi):
        if v != _UDP_TRUE and v != _UDP_FALSE:
            return NOT_RAW
    is_rtr = rtr == _UDP_TRUE
    is_fd = fd == _UDP_TRUE
    # can.Message._check (a remote frame's data is dropped before it)
    if ((is_rtr and (is_err or is_fd)) or arb >= (0x20000000 if is_ext else 0x800)
            or dlc > (FD_MAX_LEN if is_fd else CLASSIC_MAX_LEN) or (not is_rtr and dlc != n)
            or (not is_fd and (brs == _UDP_TRUE or esi == _UDP_TRUE))):
        return NOT_RAW
    if is_rtr:
        n = 0
    else:
        store[:n] = view[d0:r]
    frame.arbitration_id = arb
    frame.is_extended_id = is_ext
    frame.is_remote_frame = is_rtr
    frame.is_error_frame = is_err
    frame.is_fd = is_fd
    frame.bitrate_switch = brs == _UDP_TRUE
    frame.error_state_indicator = esi == _UDP_TRUE
    frame.dlc = dlc
    frame.data = _view(views, n)
    return 1


def decode_udp(buf: bytearray, nbytes: int, view: memoryview, unpackb: Callable[..., Any], frame: RxFrame,
               store: bytearray, views: Sequence[memoryview], accept: Sequence[int] | None) -> bool:
    """One datagram as the reader decodes it: :func:`parse_udp_raw`, else :func:`parse_udp_multicast`.
    True: ``frame`` holds it; False: dropped by ``accept``; ProtocolError: python-can refuses it."""
    got = parse_udp_raw(buf, nbytes, view, frame, store, views, accept)
    if got >= 0:
        return got == 1
    return parse_udp_multicast(view[:nbytes], unpackb, frame, store, views, accept)


def _accepted(frame: RxFrame, accept: Sequence[int] | None) -> bool:
    if accept is None or frame.is_error_frame:
        return True
    a = frame.arbitration_id
    # a foreign sender's float id (python-can accepts 33.0) is no id of ours
    return type(a) is int and not frame.is_extended_id and 0 <= a <= STANDARD_ID_MAX and accept[a] >= 0


