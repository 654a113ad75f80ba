"""Open a python-can bus from a config string ``interface:channel``.

Supported (``[[can.bus]] uri`` in config/agro.toml):

- ``socketcan:can0``  — a real (or vcan) SocketCAN interface; the bitrate is set with
  ``ip link set can0 type can bitrate 1000000`` outside the firmware, so it is not passed.
- ``virtual:agro``    — python-can's in-process bus (lockstep HIL, tests).
- ``udp_multicast:GROUP[:PORT]`` — python-can's UDP multicast bus (real-time HIL between
  processes). ``GROUP`` is an IPv4 multicast address (``udp_multicast:239.74.163.2``) or an
  IPv6 one, bare (``udp_multicast:ff15::1``, default port) or in brackets when a port follows
  (``udp_multicast:[ff15::1]:43114``). ``PORT`` defaults to :data:`UDP_MULTICAST_PORT`
  (43113, python-can's default). Give every bus of one namespace its own port
  (``udp_multicast:239.74.163.2:43114``): python-can binds its socket to ``("", port)``, and on
  Linux a socket bound that way receives every group joined on that port (IP_MULTICAST_ALL),
  so two buses on one port see each other's frames.
  Multicast must never leave this machine: the bus is opened with TTL 1 and only inside a
  network namespace whose only interface is ``lo`` (``unshare -n``; docs/design.md §12). Opening it in
  a namespace with any other interface raises :class:`BusError`.
"""

from __future__ import annotations

import ipaddress
import socket
from typing import Any

import can

from drivers.errors import BusError

INTERFACES = ("socketcan", "virtual", "udp_multicast")
UDP_MULTICAST_PORT = 43113
MAX_PORT = 65535


def parse_uri(uri: str) -> tuple[str, str]:
    """('socketcan', 'can0') from 'socketcan:can0'; BusError naming the uri otherwise."""
    interface, sep, channel = uri.partition(":")
    if not sep or not channel:
        raise BusError(f"CAN bus uri {uri!r}: expected 'interface:channel' (e.g. 'socketcan:can0')")
    if interface not in INTERFACES:
        raise BusError(f"CAN bus uri {uri!r}: unknown interface {interface!r} "
                       f"(supported: {', '.join(INTERFACES)})")
    return interface, channel


def parse_multicast_channel(uri: str, channel: str) -> tuple[str, int]:
    """(group, port) of a udp_multicast channel; BusError naming the uri and the bad part.

    ``239.74.163.2`` → (group, 43113); ``239.74.163.2:43114`` → (group, 43114);
    ``ff15::1`` → (group, 43113) (a bare IPv6 address takes no port); ``[ff15::1]:43114`` →
    ('ff15::1', 43114); ``[ff15::1]`` → ('ff15::1', 43113). The group must be a multicast
    address; the port an integer in [1, 65535].
    """
    port_text = ""
    if channel.startswith("["):
        group, close, rest = channel[1:].partition("]")
        if not close or (rest and not rest.startswith(":")):
            raise BusError(f"CAN bus uri {uri!r}: expected '[ipv6-group]' or '[ipv6-group]:port', "
                           f"found {channel!r}")
        port_text = rest[1:] if rest else ""
        if rest and not port_text:
            raise BusError(f"CAN bus uri {uri!r}: empty port after {channel[:-1]!r}")
    elif channel.count(":") == 1:
        group, _sep, port_text = channel.partition(":")
        if not port_text:
            raise BusError(f"CAN bus uri {uri!r}: empty port after {group!r}")
    else:
        group = channel
    try:
        addr = ipaddress.ip_address(group)
    except ValueError as exc:
        raise BusError(f"CAN bus uri {uri!r}: group {group!r} is not an IP address") from exc
    if not addr.is_multicast:
        raise BusError(f"CAN bus uri {uri!r}: {group} is not a multicast address")
    if channel.startswith("[") and addr.version != 6:
        raise BusError(f"CAN bus uri {uri!r}: brackets are for IPv6 groups, found {group!r}")
    if not port_text:
        return group, UDP_MULTICAST_PORT
    if not port_text.isdigit():
        raise BusError(f"CAN bus uri {uri!r}: port must be an integer in [1, {MAX_PORT}], "
                       f"found {port_text!r}")
    port = int(port_text)
    if not 1 <= port <= MAX_PORT:
        raise BusError(f"CAN bus uri {uri!r}: port must be in [1, {MAX_PORT}], found {port}")
    return group, port


def only_loopback_interfaces() -> bool:
    """True when this process's network namespace has no interface but ``lo``."""
    return all(name == "lo" for _idx, name in socket.if_nameindex())


def _check_private_netns(uri: str) -> None:
    if not only_loopback_interfaces():
        names = ", ".join(n for _i, n in socket.if_nameindex())
        raise BusError(f"CAN bus uri {uri!r}: udp_multicast is only opened inside a private network "
                       f"namespace with only 'lo' (unshare -n); this one has: {names}")


def open_bus(uri: str, bitrate: int = 1_000_000) -> can.BusABC:
    """Open the bus named by ``uri``; raise :class:`BusError` naming the uri on failure."""
    interface, channel = parse_uri(uri)
    kwargs: dict[str, Any] = {}
    if interface == "udp_multicast":
        channel, port = parse_multicast_channel(uri, channel)
        _check_private_netns(uri)
        kwargs = {"port": port, "hop_limit": 1}
    try:
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except (OSError, can.CanError, ImportError, ValueError, AttributeError) as exc:
        raise BusError(f"cannot open CAN bus {uri!r} (bitrate {bitrate}): {exc}") from exc
