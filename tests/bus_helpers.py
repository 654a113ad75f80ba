"""Small helpers the CAN and MAVLink tests share: read a bus empty, pick a free UDP port."""

from __future__ import annotations

import socket

import can


def drain(bus: can.BusABC) -> list[can.Message]:
    """Every frame ``bus`` holds now, in order (``recv(timeout=0)`` until it returns None)."""
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        out.append(m)
    return out


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (the kernel's pick for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
