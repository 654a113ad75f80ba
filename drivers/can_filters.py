"""Kernel receive filters for the motor drivers' SocketCAN sockets, and the socket's drop count.

A SocketCAN raw socket delivers every frame of its interface unless ``CAN_RAW_FILTER`` says
otherwise; the kernel then drops non-matching frames before they cost the 1 kHz loop a
``recv``. A frame passes a filter ``(can_id, can_mask)`` when
``received_id & can_mask == can_id & can_mask`` (standard 11-bit ids only: ``extended`` False
makes the kernel compare the EFF flag too, so 29-bit frames never pass).

- ODrive CANSimple: id = node_id << 5 | cmd, so one filter per node, mask 0x7E0.
- MIT mode: replies carry the master id (motor id in data[0]): one filter, mask 0x7FF.

Error frames are selected separately (``CAN_RAW_ERR_FILTER``, python-can sets every class), so
bus-off still reaches the drivers with these filters installed.

:func:`rx_drops` reads the kernel's count of frames this socket lost because its receive
buffer was full (``SO_MEMINFO``, ``SK_MEMINFO_DROPS``): what a flood the loop did not drain
in time cost, which SocketCAN otherwise never tells the reader.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Iterable, Sequence

import can

from drivers import cansimple as cs
from drivers.canid import STANDARD_ID_MAX

ODRIVE_NODE_MASK = STANDARD_ID_MAX & ~cs.CMD_MASK      # 0x7E0
SO_MEMINFO = 55                                        # linux/asm-generic/socket.h
SK_MEMINFO_DROPS = 8                                   # linux/sock_diag.h
SK_MEMINFO_VARS = 9


def odrive_filters(node_ids: Iterable[int]) -> list[can.typechecking.CanFilter]:
    """One (node_id << 5, 0x7E0) filter per node: every CANSimple command of those nodes."""
    return [{"can_id": n << cs.CMD_BITS, "can_mask": ODRIVE_NODE_MASK, "extended": False}
            for n in sorted(set(node_ids))]


def mit_filters(master_id: int) -> list[can.typechecking.CanFilter]:
    """The MIT replies: standard id == master id."""
    return [{"can_id": master_id, "can_mask": STANDARD_ID_MAX, "extended": False}]


def is_socketcan(bus: can.BusABC) -> bool:
    """True for python-can's SocketCAN bus (also behind a :class:`drivers.bus_wrapper.ForwardingBus`)."""
    inner: object = bus
    while hasattr(inner, "wrapped"):
        inner = inner.wrapped
    return type(inner).__name__ == "SocketcanBus"


def install(bus: can.BusABC, filters: Sequence[can.typechecking.CanFilter]) -> None:
    """Install ``filters`` on a SocketCAN bus (in the kernel); other backends are left unfiltered."""
    if is_socketcan(bus):
        bus.set_filters(list(filters))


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
