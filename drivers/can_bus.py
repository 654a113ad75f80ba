"""Open a python-can bus from a config string ``interface:channel``.

Supported (``[[can.bus]] uri`` in config/agro.toml):

- ``socketcan:can0``  — a real (or vcan) SocketCAN interface; the bitrate is set with
  ``ip link set can0 type can bitrate 1000000`` outside the firmware, so it is not passed.
- ``virtual:agro``    — python-can's in-process bus (lockstep HIL, tests).
- ``udp_multicast:239.74.163.2`` — python-can's UDP multicast bus (real-time HIL between
  processes). Multicast must never leave this machine: the bus is opened with TTL 1 and
  only inside a network namespace whose only interface is ``lo`` (``unshare -n``; DESIGN §7).
  Opening it in a namespace with any other interface raises :class:`BusError`.
"""

from __future__ import annotations

import ipaddress
import socket
from typing import Any

import can

from firmware_py.errors import BusError

INTERFACES = ("socketcan", "virtual", "udp_multicast")
UDP_MULTICAST_PORT = 43113


def parse_uri(uri: str) -> tuple[str, str]:
    """('socketcan', 'can0') from 'socketcan:can0'; BusError naming the uri otherwise."""
    interface, sep, channel = uri.partition(":")
    if not sep or not channel:
        raise BusError(f"CAN bus uri {uri!r}: expected 'interface:channel' (e.g. 'socketcan:can0')")
    if interface not in INTERFACES:
        raise BusError(f"CAN bus uri {uri!r}: unknown interface {interface!r} "
                       f"(supported: {', '.join(INTERFACES)})")
    return interface, channel


def only_loopback_interfaces() -> bool:
    """True when this process's network namespace has no interface but ``lo``."""
    return all(name == "lo" for _idx, name in socket.if_nameindex())


def _check_multicast(uri: str, group: str) -> None:
    try:
        addr = ipaddress.ip_address(group)
    except ValueError as exc:
        raise BusError(f"CAN bus uri {uri!r}: {group!r} is not an IP address") from exc
    if not addr.is_multicast:
        raise BusError(f"CAN bus uri {uri!r}: {group} is not a multicast address")
    if not only_loopback_interfaces():
        names = ", ".join(n for _i, n in socket.if_nameindex())
        raise BusError(f"CAN bus uri {uri!r}: udp_multicast is only opened inside a private network "
                       f"namespace with only 'lo' (unshare -n); this one has: {names}")


def open_bus(uri: str, bitrate: int = 1_000_000) -> can.BusABC:
    """Open the bus named by ``uri``; raise :class:`BusError` naming the uri on failure."""
    interface, channel = parse_uri(uri)
    kwargs: dict[str, Any] = {}
    if interface == "udp_multicast":
        _check_multicast(uri, channel)
        kwargs = {"port": UDP_MULTICAST_PORT, "hop_limit": 1}
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (OSError, can.CanError, ImportError, ValueError, AttributeError) as exc:
        raise BusError(f"cannot open CAN bus {uri!r} (bitrate {bitrate}): {exc}") from exc
