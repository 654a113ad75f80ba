"""drivers.can_bus.open_bus: uri parsing, clear errors, virtual bus, udp_multicast only in a private netns."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

from drivers.can_bus import only_loopback_interfaces, open_bus, parse_uri
from firmware_py.errors import BusError

ROOT = Path(__file__).resolve().parent.parent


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


def test_virtual_bus_round_trip() -> None:
    a = open_bus("virtual:test_can_bus_rt")
    b = open_bus("virtual:test_can_bus_rt")
    try:
        a.send(can.Message(arbitration_id=0x02E, is_extended_id=False,
                           data=bytes.fromhex("0000803f00000000")))
        got = b.recv(timeout=1.0)
        assert got is not None
        assert (got.arbitration_id, bytes(got.data)) == (0x02E, bytes.fromhex("0000803f00000000"))
        assert a.recv(timeout=0) is None            # no own messages on the virtual bus
    finally:
        a.shutdown()
        b.shutdown()


def test_missing_socketcan_interface_is_a_bus_error_naming_the_uri() -> None:
    # Here AF_CAN is absent; on a CAN-capable box the interface does not exist: both are BusError.
    with pytest.raises(BusError, match="cannot open CAN bus 'socketcan:agronosuch0'"):
        open_bus("socketcan:agronosuch0")


def _has_af_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return False
    return True


@pytest.mark.skipif(not _has_af_can() or not Path("/sys/class/net/vcan0").exists(),
                    reason="needs SocketCAN with a vcan0 interface (absent here: the kernel has no AF_CAN)")
def test_vcan0_round_trip() -> None:
    a = open_bus("socketcan:vcan0")
    b = open_bus("socketcan:vcan0")
    try:
        a.send(can.Message(arbitration_id=0x067, is_extended_id=False,
                           data=bytes.fromhex("0800000000000000")))
        got = b.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x067
    finally:
        a.shutdown()
        b.shutdown()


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
""")


@pytest.mark.skipif(shutil.which("unshare") is None or shutil.which("ip") is None,
                    reason="needs unshare and ip")
def test_udp_multicast_round_trip_inside_private_netns() -> None:
    setup = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"
    probe = subprocess.run(["unshare", "-n", "sh", "-c", setup], capture_output=True, text=True, check=False)
    if probe.returncode != 0:
        pytest.skip(f"cannot create a private network namespace: {probe.stderr.strip()}")
    cmd = f"{setup} && exec {sys.executable} -c '{_NETNS_SCRIPT}'"
    proc = subprocess.run(["unshare", "-n", "sh", "-c", cmd], capture_output=True, text=True, check=False,
                          cwd=ROOT, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["0x2e", "000020c000000000"]
