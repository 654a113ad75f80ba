"""drivers.can_bus.open_bus: uri parsing, clear errors, virtual bus, udp_multicast only in a private netns."""

from __future__ import annotations

import textwrap

import can
import pytest

from drivers.can_bus import (
    UDP_MULTICAST_PORT,
    only_loopback_interfaces,
    open_bus,
    parse_multicast_channel,
    parse_uri,
)
from firmware_py.errors import BusError
from tests.netns_env import run_in_multicast_netns


@pytest.mark.parametrize(("uri", "match"), [
    ("can0", "'can0': expected 'interface:channel'"),
    ("socketcan:", "'socketcan:': expected 'interface:channel'"),
    ("pcan:PCAN_USBBUS1", "unknown interface 'pcan'"),
])
def test_bad_uri_is_a_bus_error_naming_it(uri: str, match: str) -> None:
    with pytest.raises(BusError, match=match):
        open_bus(uri)


def test_parse_uri_splits_at_first_colon() -> None:
    assert parse_uri("socketcan:can0") == ("socketcan", "can0")
    assert parse_uri("udp_multicast:ff15:7079:7468:6f6e:6465:6d6f:6d63:6173") == \
        ("udp_multicast", "ff15:7079:7468:6f6e:6465:6d6f:6d63:6173")


@pytest.mark.parametrize(("channel", "expected"), [
    ("239.74.163.2", ("239.74.163.2", 43113)),                  # python-can's default port
    ("239.74.163.2:43114", ("239.74.163.2", 43114)),
    ("239.74.163.2:1", ("239.74.163.2", 1)),
    ("239.74.163.2:65535", ("239.74.163.2", 65535)),
    ("ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", ("ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", 43113)),
    ("ff15::1", ("ff15::1", 43113)),                            # bare IPv6: no port
    ("[ff15::1]", ("ff15::1", 43113)),
    ("[ff15::1]:43115", ("ff15::1", 43115)),
])
def test_parse_multicast_channel(channel: str, expected: tuple[str, int]) -> None:
    assert UDP_MULTICAST_PORT == 43113
    assert parse_multicast_channel(f"udp_multicast:{channel}", channel) == expected


@pytest.mark.parametrize(("channel", "match"), [
    ("239.74.163.2:0", r"port must be in \[1, 65535\], found 0"),
    ("239.74.163.2:65536", r"port must be in \[1, 65535\], found 65536"),
    ("239.74.163.2:-5", r"port must be an integer in \[1, 65535\], found '-5'"),
    ("239.74.163.2:can1", r"port must be an integer in \[1, 65535\], found 'can1'"),
    ("239.74.163.2:", r"empty port after '239.74.163.2'"),
    ("[ff15::1]:", r"empty port after '\[ff15::1\]'"),
    ("[ff15::1", r"expected '\[ipv6-group\]' or '\[ipv6-group\]:port', found '\[ff15::1'"),
    ("[ff15::1]43114", r"expected '\[ipv6-group\]'"),
    ("[239.74.163.2]:43114", r"brackets are for IPv6 groups, found '239.74.163.2'"),
    ("127.0.0.1:43114", r"127\.0\.0\.1 is not a multicast address"),
    ("agro:43114", r"group 'agro' is not an IP address"),
])
def test_parse_multicast_channel_errors_name_uri_and_value(channel: str, match: str) -> None:
    with pytest.raises(BusError, match=match) as info:
        parse_multicast_channel(f"udp_multicast:{channel}", channel)
    assert f"'udp_multicast:{channel}'" in str(info.value)


def _round_trip(uri: str, arb_id: int, data: bytes) -> tuple[can.Message | None, can.Message | None]:
    """Send one frame on a first bus of ``uri``; (what a second bus got, what the sender got back)."""
    a = open_bus(uri)
    b = open_bus(uri)
    try:
        a.send(can.Message(arbitration_id=arb_id, is_extended_id=False, data=data))
        return b.recv(timeout=1.0), a.recv(timeout=0)
    finally:
        a.shutdown()
        b.shutdown()


def test_virtual_bus_round_trip() -> None:
    got, own = _round_trip("virtual:test_can_bus_rt", 0x02E, bytes.fromhex("0000803f00000000"))
    assert got is not None
    assert (got.arbitration_id, bytes(got.data)) == (0x02E, bytes.fromhex("0000803f00000000"))
    assert own is None                              # no own messages on the virtual bus


def test_missing_socketcan_interface_is_a_bus_error_naming_the_uri() -> None:
    # Here AF_CAN is absent; on a CAN-capable box the interface does not exist: both are BusError.
    with pytest.raises(BusError, match="cannot open CAN bus 'socketcan:agronosuch0'"):
        open_bus("socketcan:agronosuch0")


@pytest.mark.socketcan
def test_vcan0_round_trip() -> None:
    got, _own = _round_trip("socketcan:vcan0", 0x067, bytes.fromhex("0800000000000000"))
    assert got is not None and got.arbitration_id == 0x067


@pytest.mark.skipif(only_loopback_interfaces(), reason="this namespace has only lo")
def test_udp_multicast_refused_on_the_host_network() -> None:
    with pytest.raises(BusError, match="only opened inside a private network namespace"):
        open_bus("udp_multicast:239.74.163.2")


def test_udp_multicast_rejects_non_multicast_address() -> None:
    with pytest.raises(BusError, match=r"127\.0\.0\.1 is not a multicast address"):
        open_bus("udp_multicast:127.0.0.1")


_NETNS_SCRIPT = textwrap.dedent("""
    import can
    from drivers.can_bus import open_bus
    a = open_bus("udp_multicast:239.74.163.2")
    b = open_bus("udp_multicast:239.74.163.2")
    a.send(can.Message(arbitration_id=0x02E, is_extended_id=False, data=bytes.fromhex("000020c000000000")))
    m = b.recv(timeout=2.0)
    print(hex(m.arbitration_id), bytes(m.data).hex())
    a.shutdown(); b.shutdown()
    # one port per bus: can0 and can1 in one namespace do not see each other
    can0_tx = open_bus("udp_multicast:239.74.163.2:43114")
    can0_rx = open_bus("udp_multicast:239.74.163.2:43114")
    can1_rx = open_bus("udp_multicast:239.74.163.3:43115")
    can0_tx.send(can.Message(arbitration_id=0x067, is_extended_id=False, data=bytes(8)))
    m = can0_rx.recv(timeout=2.0)
    print(hex(m.arbitration_id), can1_rx.recv(timeout=0.3))
    can0_tx.shutdown(); can0_rx.shutdown(); can1_rx.shutdown()
""")


def test_udp_multicast_round_trip_inside_private_netns() -> None:
    proc = run_in_multicast_netns(_NETNS_SCRIPT, timeout_s=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["0x2e", "000020c000000000", "0x67", "None"]
