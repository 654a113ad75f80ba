"""The fast CAN receive and send paths (drivers/can_rx.py, drivers/can_tx.py) against python-can's own
encoders and decoders: every decoded frame must be the one python-can would build (id, flags, dlc,
data), every refusal one python-can refuses too; the prebuilt torque frames must be the bytes
python-can would put on the wire. Pure functions here; real sockets in tests/test_can_rx_netns.py
(udp_multicast, private network namespace) and tests/test_socketcan_rx.py (vcan, in the VM)."""

from __future__ import annotations

import math
import socket
import struct
from typing import Any

import can
import msgpack
import pytest
from can.interfaces.socketcan import constants as sc_const
from can.interfaces.socketcan.socketcan import build_can_frame, capture_message
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from hypothesis import example, given, settings
from hypothesis import strategies as st

from drivers.can_rx import (
    CAN_MTU,
    CANFD_MTU,
    FD_MAX_LEN,
    RxFrame,
    decode_udp,
    message_tuple,
    parse_socketcan,
    slot_views,
)
from drivers.can_tx import TorqueSender, _udp_data_offset
from drivers.errors import ProtocolError

_TS = struct.Struct("@ll")


class _OneFrameSocket:
    """What python-can's ``capture_message`` reads: one frame and its SO_TIMESTAMPNS."""

    def __init__(self, frame: bytes) -> None:
        self.frame = frame

    def recvmsg(self, bufsize: int, ancbufsize: int) -> tuple[bytes, list[tuple[int, int, bytes]], int, Any]:
        return (self.frame[:bufsize], [(socket.SOL_SOCKET, sc_const.SO_TIMESTAMPNS, _TS.pack(1, 2))], 0,
                ("vcan0", 0))


def _python_can_socketcan(frame: bytes) -> tuple[Any, ...] | None:
    try:
        msg = capture_message(_OneFrameSocket(frame))  # type: ignore[arg-type]
    except Exception:
        return None
    assert msg is not None
    return message_tuple(msg)


def _fast_socketcan(frame: bytes) -> tuple[Any, ...] | None:
    buf = bytearray(CANFD_MTU)
    buf[:len(frame)] = frame
    out = RxFrame()
    try:
        parse_socketcan(buf, 0, len(frame), out, slot_views(buf, 8, FD_MAX_LEN))
    except ProtocolError:
        return None
    return out.as_tuple()


@settings(max_examples=600, deadline=None)
@given(can_id=st.integers(0, 0xFFFFFFFF), length=st.one_of(st.integers(0, 8), st.integers(0, 255)),
       flags=st.integers(0, 255), len8_dlc=st.integers(0, 255), fd=st.booleans(),
       payload=st.binary(min_size=64, max_size=64))
def test_socketcan_parser_is_python_cans_decode(can_id: int, length: int, flags: int, len8_dlc: int,
                                                 fd: bool, payload: bytes) -> None:
    """Any ``struct can_frame`` / ``canfd_frame`` a socket can return (extended, remote, error,
    FD flags, len8_dlc, lengths python-can rounds or refuses): the same frame or the same refusal."""
    mtu = CANFD_MTU if fd else CAN_MTU
    frame = struct.pack("=IBBBB", can_id, length, flags, 0, len8_dlc) + payload[:mtu - 8]
    assert _fast_socketcan(frame) == _python_can_socketcan(frame)


def test_socketcan_parser_handles_each_flag() -> None:
    """The flag cases one by one (the property test may miss a combination by chance)."""
    for can_id in (0x123, 0x80000000 | 0x1ABCDEF, 0x40000000 | 0x12, 0x20000000 | 0x40,
                   0x20000000 | 0x80000000 | 0x100):
        for length in (0, 3, 8):
            frame = struct.pack("=IBBBB", can_id, length, 0, 0, 0) + bytes(range(8))
            assert _fast_socketcan(frame) == _python_can_socketcan(frame), hex(can_id)
    # error frame: python-can's is_error_frame with the class bits as the id
    got = _fast_socketcan(struct.pack("=IBBBB", 0x20000040, 8, 0, 0, 0) + bytes(8))
    assert got is not None and got[0] == 0x40 and got[3] is True


# --------------------------------------------------------------- udp_multicast ---
def _python_can_udp(datagram: bytes) -> tuple[Any, ...] | None:
    try:
        return _nan_free(message_tuple(unpack_message(datagram, replace={"timestamp": 1.5}, check=True)))
    except Exception:
        return None


def _nan_free(v: Any) -> Any:
    """``v`` with every NaN replaced by the string 'nan': NaN != NaN, but two decoders that both
    return NaN for a field agree."""
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, tuple | list):
        return type(v)(_nan_free(x) for x in v)
    return v


def _fast_udp(datagram: bytes, accept: list[int] | None = None) -> tuple[Any, ...] | str | None:
    buf = bytearray(4096)
    buf[:len(datagram)] = datagram
    store = bytearray(FD_MAX_LEN)
    out = RxFrame()
    try:
        ok = decode_udp(buf, len(datagram), memoryview(buf), msgpack.unpackb, out, store,
                        slot_views(store, 0, FD_MAX_LEN), accept)
    except ProtocolError:
        return None
    return _nan_free(out.as_tuple()) if ok else "dropped"


_messages = st.builds(
    can.Message, timestamp=st.floats(allow_nan=True), arbitration_id=st.integers(-5, 0x2000_0005),
    is_extended_id=st.booleans(), is_remote_frame=st.booleans(), is_error_frame=st.booleans(),
    channel=st.one_of(st.none(), st.just("vcan0"), st.integers(0, 3)),
    dlc=st.one_of(st.none(), st.integers(-1, 70)), data=st.one_of(st.none(), st.binary(max_size=70)),
    is_fd=st.booleans(), bitrate_switch=st.booleans(), error_state_indicator=st.booleans())


@settings(max_examples=800, deadline=None)
@given(msg=_messages)
def test_udp_decode_is_python_cans_unpack(msg: can.Message) -> None:
    """Random messages packed by python-can itself (valid or not; python-can packs without
    checking): the same frame, or refused where python-can's ``unpack_message(check=True)`` raises."""
    datagram = pack_message(msg)
    assert _fast_udp(datagram) == _python_can_udp(datagram)


_values = st.one_of(st.none(), st.booleans(), st.integers(-3, 0x1_0000_0000), st.floats(),
                    st.binary(max_size=10), st.text(max_size=3), st.lists(st.integers(0, 255), max_size=3))


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
@settings(max_examples=800, deadline=None)
@given(fields=st.dictionaries(st.sampled_from(["timestamp", "arbitration_id", "is_extended_id",
                                               "is_remote_frame", "is_error_frame", "channel", "dlc", "data",
                                               "is_fd", "is_rx", "bitrate_switch", "error_state_indicator",
                                               "check", "bogus"]), _values, max_size=14))
@example(fields={"arbitration_id": float("nan"), "timestamp": float("nan")})   # NaN == NaN here
def test_udp_decode_of_foreign_maps_is_python_cans(fields: dict[str, Any]) -> None:
    """Maps another sender could put on the group (wrong types, missing or unknown keys)."""
    datagram = msgpack.packb(fields, use_bin_type=True)
    ref = _python_can_udp(datagram)
    assert _fast_udp(datagram) == ref
    # with the id filter (every 11-bit id claimed): python-can's frame, or dropped when it is a data
    # frame without an 11-bit id (a frame that is not ours is dropped unexamined, even one python-can
    # would refuse)
    accept = [0] * 0x800
    got = _fast_udp(datagram, accept)
    if got != ref:
        assert got == "dropped" and not fields.get("is_error_frame"), (got, ref)
        assert ref is None or ref[1] or type(ref[0]) is not int or not 0 <= ref[0] <= 0x7FF, ref


@settings(max_examples=300, deadline=None)
@given(raw=st.binary(max_size=200))
def test_udp_decode_of_garbage_is_refused_like_python_can(raw: bytes) -> None:
    assert _fast_udp(raw) == _python_can_udp(raw)


@settings(max_examples=500, deadline=None)
@given(arb=st.integers(0, 0x7FF), ext=st.booleans(), err=st.booleans(),
       claimed=st.sets(st.integers(0, 0x7FF)), data=st.binary(max_size=8))
def test_udp_id_filter_drops_exactly_the_unclaimed_data_frames(arb: int, ext: bool, err: bool,
                                                               claimed: set[int], data: bytes) -> None:
    """The filter standing in for the kernel's: a data frame passes iff it has an 11-bit id that is
    claimed; an error frame always passes (SocketCAN's error mask)."""
    claimed.add(0x21)
    accept = [0 if i in claimed else -1 for i in range(0x800)]
    msg = can.Message(arbitration_id=arb, is_extended_id=ext, is_error_frame=err, data=data)
    datagram = pack_message(msg)
    passes = err or (not ext and arb in claimed)
    assert _fast_udp(datagram, accept) == (_python_can_udp(datagram) if passes else "dropped")


# ------------------------------------------------------------------ torque send ---
def _sender(kind: str, msgs: list[can.Message], sent: list[bytes]) -> TorqueSender:
    if kind == "socketcan":
        frames = [bytearray(build_can_frame(m)) for m in msgs]
        offsets = [8] * len(msgs)
    else:
        wires = [pack_message(m) for m in msgs]
        frames = [bytearray(w) for w in wires]
        offsets = [_udp_data_offset(w, bytes(m.data)) for w, m in zip(wires, msgs, strict=True)]

    def send(frame: bytearray) -> int:
        sent.append(bytes(frame))
        return len(frame)

    return TorqueSender(kind, frames, offsets, send, msgs, None, None)


@settings(max_examples=200, deadline=None)
@given(kind=st.sampled_from(["socketcan", "udp_multicast"]), ids=st.lists(st.integers(0, 0x7FF), min_size=1,
                                                                          max_size=4, unique=True),
       payloads=st.lists(st.binary(min_size=8, max_size=8), min_size=4, max_size=4))
def test_prebuilt_torque_frames_are_python_cans_wire_bytes(kind: str, ids: list[int],
                                                           payloads: list[bytes]) -> None:
    """After a new payload is packed in, each frame is byte for byte what python-can's encoder makes
    of the message with that payload (``build_can_frame`` / ``pack_message``)."""
    msgs = [can.Message(arbitration_id=i, is_extended_id=False, dlc=8, data=bytearray(8)) for i in ids]
    sent: list[bytes] = []
    tx = _sender(kind, msgs, sent)
    for k, m in enumerate(msgs):
        m.data[:] = payloads[k]
        tx.send(k, m.data)
    encode = build_can_frame if kind == "socketcan" else pack_message
    assert sent == [encode(m) for m in msgs]


def test_failed_fast_send_is_a_can_error_like_python_cans() -> None:
    msgs = [can.Message(arbitration_id=0x2E, is_extended_id=False, dlc=8, data=bytearray(8))]

    def full(frame: bytearray) -> int:
        raise OSError(105, "No buffer space available")

    tx = TorqueSender("socketcan", [bytearray(build_can_frame(msgs[0]))], [8], full, msgs, None, None)
    with pytest.raises(can.CanOperationError, match="Transmit buffer full"):
        tx.send(0, msgs[0].data)
