"""Kernel receive filters for the motor drivers' SocketCAN sockets, and the socket's drop count.

A SocketCAN raw socket delivers every frame of its interface unless ``CAN_RAW_FILTER`` says
otherwise; the kernel then drops non-matching frames before they cost the 1 kHz loop a
``recv``. A frame passes a filter ``(can_id, can_mask)`` when
``received_id & can_mask == can_id & can_mask`` (standard 11-bit ids only: ``extended`` False
makes the kernel compare the EFF flag too, so 29-bit frames never pass).

The filters themselves are the protocol modules' (:func:`drivers.cansimple.rx_filters`: one per
node, mask 0x7E0, since id = node_id << 5 | cmd; :func:`drivers.mit.rx_filters`: the master id the
replies carry, mask 0x7FF, and the motors' own ids); the same lists route frames in
:mod:`drivers.bus_fanout` where two protocols share a bus.

Error frames are selected separately (``CAN_RAW_ERR_FILTER``, python-can sets every class), so
bus-off still reaches the drivers with these filters installed.

:func:`rx_drops` reads the kernel's count of frames this socket lost because its receive
buffer was full (``SO_MEMINFO``, ``SK_MEMINFO_DROPS``): what a flood the loop did not drain
in time cost, which SocketCAN otherwise never tells the reader.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Mapping, Sequence

import can

SO_MEMINFO = 55                                        # linux/asm-generic/socket.h
SK_MEMINFO_DROPS = 8                                   # linux/sock_diag.h
SK_MEMINFO_VARS = 9


def is_socketcan(bus: can.BusABC) -> bool:
    """True for python-can's SocketCAN bus (also behind a :class:`drivers.bus_wrapper.ForwardingBus`)."""
    inner: object = bus
    while hasattr(inner, "wrapped"):
        inner = inner.wrapped
    return type(inner).__name__ == "SocketcanBus"


def install(bus: can.BusABC, filters: Sequence[Mapping[str, int | bool]]) -> None:
    """Install ``filters`` on a SocketCAN bus (in the kernel); other backends are left unfiltered."""
    if is_socketcan(bus):
        bus.set_filters([dict(f) for f in filters])  # type: ignore[misc]  # python-can's CanFilter TypedDict


def rx_drops(bus: can.BusABC) -> int | None:
    """Frames the kernel dropped on this bus's socket (receive buffer full); None if unknown."""
    inner: object = bus
    while hasattr(inner, "wrapped"):
        inner = inner.wrapped
    sock = getattr(inner, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * SK_MEMINFO_VARS)
    except OSError:
        return None
    return int(struct.unpack_from(f"{len(raw) // 4}I", raw)[SK_MEMINFO_DROPS])
