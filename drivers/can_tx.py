"""The fast torque send: each axis's frame prebuilt in the backend's wire format, patched and sent.

python-can's ``send`` builds the wire bytes of a :class:`can.Message` every time: for SocketCAN
``build_can_frame`` plus a ``select`` for writability and two logger calls; for udp_multicast a
dict of eleven fields ``msgpack``-packed (python-can 4.6.1 ``udp_multicast/utils.py``
``pack_message``). A torque frame differs from the previous one only in its payload, so
:class:`TorqueSender` builds each axis's wire bytes once, with python-can's own encoder, and per
cycle writes the new payload into them (a precompiled ``struct``) and sends them on the backend's
socket:

- SocketCAN: ``send(frame, MSG_DONTWAIT)``; a full transmit queue (EAGAIN/ENOBUFS) is
  ``can.CanOperationError("Transmit buffer full")`` as python-can's ``send(timeout=None)`` raises;
- udp_multicast: ``sendto(datagram, group)`` on the blocking socket, as python-can does.

The flight-log tap (:class:`drivers.tap.RecordingBus`) in front of the bus is honoured: each sent
frame is recorded (and a failed one as the tap's transmitted error frame) with the tap's clock, its
cost added to the shared :class:`drivers.can_rx.IoMeter`. Any other wrapper that overrides
``send`` (a fault injector, a latency probe) keeps python-can's path: :func:`torque_sender`
returns None.
"""

from __future__ import annotations

import errno
import socket
import struct
import time
from collections.abc import Callable, Sequence
from typing import Any

import can

from drivers.bus_wrapper import ForwardingBus
from drivers.can_rx import IoMeter
from drivers.canid import CAN_ERR_FLAG, CAN_ERR_TX_TIMEOUT

_FULL = (errno.EAGAIN, errno.EWOULDBLOCK, errno.ENOBUFS)


class TorqueSender:
    """Sends frame ``i`` of ``msgs`` with a new payload (see the module docstring)."""

    def __init__(self, kind: str, frames: Sequence[bytearray], data_offset: Sequence[int],
                 send: Callable[[bytearray], int], msgs: Sequence[can.Message],
                 tap: tuple[Callable[[], int], Any, str] | None, meter: IoMeter | None) -> None:
        self.kind = kind
        self._frames = list(frames)
        self._packers = [struct.Struct(f"{len(m.data)}s") for m in msgs]
        self._offset = list(data_offset)
        self._ids = [m.arbitration_id for m in msgs]
        self._send = send
        self._now_ns: Callable[[], int] | None = tap[0] if tap else None
        self._record: Callable[[int, str, int, bytes, bool], None] | None = tap[1].can_frame if tap else None
        self._name = tap[2] if tap else ""
        self._meter = meter

    def send(self, i: int, data: bytearray) -> None:
        """Frame ``i`` with payload ``data`` (its length as built); can.CanOperationError on failure."""
        frame = self._frames[i]
        self._packers[i].pack_into(frame, self._offset[i], data)
        try:
            self._send(frame)
        except OSError as exc:
            rec = self._record
            if rec is not None and self._now_ns is not None:
                from drivers.tap import failed_send_payload

                rec(self._now_ns(), self._name, CAN_ERR_FLAG | CAN_ERR_TX_TIMEOUT,  # failed send
                    failed_send_payload(self._ids[i], data), False)
            if exc.errno in _FULL:
                raise can.CanOperationError("Transmit buffer full") from exc
            raise can.CanOperationError(f"Failed to transmit: {exc}") from exc
        rec = self._record
        if rec is not None and self._now_ns is not None:
            m = self._meter
            t0 = time.perf_counter_ns()
            rec(self._now_ns(), self._name, self._ids[i], data, False)  # type: ignore[arg-type]  # copied
            if m is not None:
                m.capture_ns += time.perf_counter_ns() - t0


def _udp_data_offset(wire: bytes, data: bytes) -> int:
    """Where ``data`` sits in python-can's msgpack map: after the key 'data' and its bin header."""
    key = b"\xa4data" + bytes((0xC4, len(data)))
    k = wire.find(key)
    if k < 0 or wire.find(key, k + 1) >= 0:
        raise ValueError("udp_multicast frame layout: the 'data' bin was not found exactly once")
    return k + len(key)


def torque_sender(bus: can.BusABC, msgs: Sequence[can.Message], meter: IoMeter | None = None
                  ) -> TorqueSender | None:
    """The fast sender for ``msgs`` on ``bus``, or None where python-can's ``send`` must stay (another
    backend, a wrapper that overrides ``send`` other than the recording tap, non-blocking timeouts)."""
    from drivers.tap import RecordingBus

    tap = None
    inner = bus
    while isinstance(inner, ForwardingBus):
        if isinstance(inner, RecordingBus):
            tap = (inner.now_ns, inner.recorder, inner.name)
        elif type(inner).send is not ForwardingBus.send:
            return None
        inner = inner.wrapped
    name = type(inner).__name__
    if name == "SocketcanBus":
        from can.interfaces.socketcan.socketcan import build_can_frame

        sock = getattr(inner, "socket", None)
        if not isinstance(sock, socket.socket) or getattr(inner, "channel", "") == "" \
                or sock.gettimeout() not in (None, 0.0):
            return None
        frames = [bytearray(build_can_frame(m)) for m in msgs]
        sock_send = sock.send

        def send_can(frame: bytearray) -> int:
            return sock_send(frame, socket.MSG_DONTWAIT)

        return TorqueSender("socketcan", frames, [8] * len(msgs), send_can, msgs, tap, meter)
    if name == "UdpMulticastBus":
        from can.interfaces.udp_multicast.utils import pack_message

        mc = getattr(inner, "_multicast", None)
        sock = getattr(mc, "_socket", None)
        dest = getattr(mc, "_send_destination", None)
        if not isinstance(sock, socket.socket) or dest is None or sock.gettimeout() is not None:
            return None
        wires = [pack_message(m) for m in msgs]
        offsets = [_udp_data_offset(w, bytes(m.data)) for w, m in zip(wires, msgs, strict=True)]
        sendto = sock.sendto

        def send_udp(frame: bytearray) -> int:
            return sendto(frame, dest)

        return TorqueSender("udp_multicast", [bytearray(w) for w in wires], offsets, send_udp, msgs, tap,
                            meter)
    return None
