"""SocketCAN behaviour the drivers rely on, on real sockets on vcan0 (marked ``socketcan``).

Kernel receive filters, own-frame echo, the error-frame mask and receive-buffer overflow.
Every test opens its own sockets; frames sent on vcan are queued to the other sockets of the
interface before ``send`` returns, so nothing here waits on a clock.
"""

from __future__ import annotations

import dataclasses
import socket
import struct
from collections.abc import Iterator

import can
import pytest
from can.interfaces.socketcan.constants import CAN_RAW_ERR_FILTER, SOL_CAN_RAW

from drivers import can_filters
from drivers import cansimple as cs
from drivers.can_driver import CAN_ERR_BUSOFF, CanAxesDriver
from drivers.can_filters import rx_drops
from drivers.cansimple import rx_filters as odrive_filters
from drivers.odrive import OdriveDriver
from firmware_py.assembly import install_receive_filters, make_driver
from firmware_py.config import load_config
from tests.socketcan_env import SENTINEL_ID, Barrier

pytestmark = pytest.mark.socketcan

CFG = load_config()
CAN_ERR_MASK = 0x1FFFFFFF


def _open(opened: list[can.BusABC], **kw: object) -> can.BusABC:
    b = can.Bus(interface="socketcan", channel="vcan0", **kw)
    opened.append(b)
    return b


def _drain(bus: can.BusABC) -> list[can.Message]:
    """What the socket holds (call after Barrier.wait), without the barrier's sentinels."""
    got = []
    while (m := bus.recv(timeout=0)) is not None:
        if m.arbitration_id != SENTINEL_ID:
            got.append(m)
    return got


def _frame(arb_id: int, data: bytes = bytes(8), extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=extended, data=data)


_FRAME = struct.Struct("=IB3x8s")                 # struct can_frame


class RawSender:
    """A bare AF_CAN socket on vcan0 (cheaper per frame than python-can's send: floods fast)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.sock.bind(("vcan0",))
        self.sent = 0

    def send(self, can_id: int, data: bytes = bytes(8)) -> None:
        self.sock.send(_FRAME.pack(can_id, len(data), data))
        self.sent += 1

    def close(self) -> None:
        self.sock.close()


@pytest.fixture()
def raw() -> Iterator[RawSender]:
    s = RawSender()
    yield s
    s.close()


def _flood(tx: RawSender, own_nodes: set[int]) -> list[int]:
    """Foreign frames (every other node id with every cmd, and extended ids), with one heartbeat
    of each own node after each 100 foreign ones; returns the ids of the own frames sent."""
    own_sent = []
    k = 0
    for node in range(cs.MAX_NODE_ID + 1):
        if node in own_nodes:
            continue
        for cmd in range(cs.CMD_MASK + 1):
            tx.send(cs.arbitration_id(node, cmd))
            tx.send(socket.CAN_EFF_FLAG | (node << 5 | cmd) << 18 | 0x155)
            k += 2
            if k % 100 == 0:
                for n in sorted(own_nodes):
                    tx.send(cs.arbitration_id(n, cs.Cmd.HEARTBEAT))
                    own_sent.append(cs.arbitration_id(n, cs.Cmd.HEARTBEAT))
    return own_sent


# ------------------------------------------------------------------ filters ---
def test_kernel_filters_pass_only_configured_nodes(
        buses: list[can.BusABC], raw: RawSender, barrier: Barrier) -> None:
    nodes = {1, 2, 3, 4}
    rx = _open(buses, can_filters=odrive_filters(nodes))
    own = _flood(raw, nodes)
    barrier.wait()
    got = _drain(rx)
    assert len(own) >= 100                       # the flood is thousands of foreign frames
    assert [m.arbitration_id for m in got] == own
    assert all(not m.is_extended_id and m.arbitration_id >> cs.CMD_BITS in nodes for m in got)
    assert rx_drops(rx) == 0


def test_without_filters_the_same_flood_overflows_the_socket(
        buses: list[can.BusABC], raw: RawSender, barrier: Barrier) -> None:
    rx = _open(buses)
    own = _flood(raw, {1, 2, 3, 4})
    barrier.wait()
    drops = rx_drops(rx)
    got = _drain(rx)
    sent = raw.sent
    assert sent == 2 * 60 * 32 + len(own)
    assert drops is not None and drops > 0
    assert len(got) + drops in (sent, sent + 1)  # + 1: the barrier's sentinel, when it was dropped too
                # the kernel's own count: nothing else lost


def test_firmware_installs_filters_on_its_socketcan_buses(
        buses: list[can.BusABC], raw: RawSender, barrier: Barrier) -> None:
    fw_bus = _open(buses)
    motors = [m for m in CFG.motors if m.bus == "can0"]
    driver = make_driver("odrive", fw_bus, motors, CFG)
    install_receive_filters({"can0": fw_bus}, [driver])
    own = _flood(raw, {m.node_id for m in motors})
    barrier.wait()
    assert isinstance(driver, OdriveDriver)
    while driver.poll(0):
        pass
    assert driver.stats.unknown_frames == 0
    assert driver.stats.frames_rx == len(own)


def test_mit_filter_is_the_master_id(buses: list[can.BusABC], barrier: Barrier) -> None:
    motors = [dataclasses.replace(m, protocol="mit", node_id=m.node_id + 1)    # MIT ids 1..4: 0 is the master
              for m in CFG.motors if m.bus == "can0"]
    fw_bus = _open(buses)
    driver = make_driver("mit", fw_bus, motors, CFG)
    install_receive_filters({"can0": fw_bus}, [driver])
    tx = _open(buses)
    for arb in (0x000, 0x001, 0x005, 0x100, 0x7FF):
        tx.send(_frame(arb, bytes([1, 0x80, 0, 0x80, 0x08, 0, 40, 0])))
    tx.send(_frame(0x000, bytes(8), extended=True))
    barrier.wait()
    assert [m.arbitration_id for m in _drain(fw_bus)] == [0x000]


def test_filters_are_not_installed_on_other_backends() -> None:
    a = can.Bus(interface="virtual", channel="test_socketcan_filters")
    try:
        can_filters.install(a, odrive_filters({1}))
        assert a.filters is None
    finally:
        a.shutdown()


# --------------------------------------------------------------------- echo ---
def test_own_frames_are_not_echoed_to_the_sender_but_reach_other_sockets(
        buses: list[can.BusABC], barrier: Barrier) -> None:
    fw = _open(buses)                            # as the firmware opens it (drivers.can_bus.open_bus)
    other = _open(buses)
    fw.send(_frame(0x06C))
    barrier.wait()
    assert _drain(fw) == []                      # CAN_RAW_RECV_OWN_MSGS off
    m = other.recv(timeout=0)
    assert m is not None and m.arbitration_id == 0x06C
    # the kernel marks every locally generated frame (MSG_DONTROUTE), whichever local socket sent
    # it: on vcan all frames are local, so python-can's is_rx is False for the other socket too
    assert not m.is_rx


def test_receive_own_messages_marks_them_tx(buses: list[can.BusABC], barrier: Barrier) -> None:
    me = _open(buses, receive_own_messages=True)
    me.send(_frame(0x06C))
    barrier.wait()
    m = me.recv(timeout=0)
    assert m is not None and m.arbitration_id == 0x06C and not m.is_rx


def test_no_local_loopback_hides_frames_from_other_local_sockets(
        buses: list[can.BusABC], barrier: Barrier) -> None:
    quiet = _open(buses, local_loopback=False)
    other = _open(buses)
    quiet.send(_frame(0x06C))
    barrier.wait()
    assert _drain(other) == []         # on vcan the frame exists only through loopback


def test_driver_counts_no_echo_frames_on_socketcan(buses: list[can.BusABC], barrier: Barrier) -> None:
    fw = _open(buses)
    motors = [m for m in CFG.motors if m.bus == "can0"]
    driver = OdriveDriver(fw, motors, CFG.can)
    driver.start(0)
    driver.send_torques([1.0] * len(motors), 0)
    barrier.wait()
    driver.poll(0)
    assert driver.stats.echo_frames == 0
    assert driver.stats.frames_rx == driver.stats.unknown_frames == 1   # the barrier's sentinel only


# ------------------------------------------------------------- error frames ---
def _err_filter(bus: can.BusABC) -> int:
    raw = bus.socket.getsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER, 4)
    return int(struct.unpack("I", raw)[0])


def test_error_frame_mask_is_every_class(buses: list[can.BusABC]) -> None:
    assert _err_filter(_open(buses)) == CAN_ERR_MASK
    assert _err_filter(_open(buses, ignore_rx_error_frames=True)) == 0


def test_bus_off_error_frame_is_a_driver_fault(buses: list[can.BusABC], barrier: Barrier) -> None:
    fw = _open(buses)
    motors = [m for m in CFG.motors if m.bus == "can0"]
    driver = OdriveDriver(fw, motors, CFG.can)
    install_receive_filters({"can0": fw}, [driver])      # error frames pass the id filters
    driver.start(0)
    deaf = _open(buses, ignore_rx_error_frames=True)
    tx = _open(buses)
    tx.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=False,
                        data=bytes(8)))
    barrier.wait()
    driver.poll(0)
    assert driver.fault_reason(0) == "CAN bus 'can0': bus-off"
    # the deaf socket sees the driver's start-up requests (its first poll sends them), never the error frame
    assert not [m for m in _drain(deaf) if m.is_error_frame]


# ----------------------------------------------------------------- overflow ---
def test_overflow_is_counted_by_the_kernel_and_the_driver_keeps_running(
        buses: list[can.BusABC], raw: RawSender, barrier: Barrier) -> None:
    fw = _open(buses)
    motors = [m for m in CFG.motors if m.bus == "can0"]
    driver: CanAxesDriver = OdriveDriver(fw, motors, CFG.can)
    n = 3000
    for k in range(n):
        raw.send(cs.arbitration_id(1, cs.Cmd.GET_ENCODER_ESTIMATES), struct.pack("<ff", k, 0.0))
    barrier.wait()
    drops = rx_drops(fw)
    assert drops is not None and 0 < drops < n
    assert driver.stats.rx_dropped is None                # read off the loop only, on request
    assert driver.read_rx_dropped() == drops == driver.stats.rx_dropped
    while driver.poll(0):
        pass
    # only what the socket kept (the newest are lost); + 1: the barrier's sentinel, kept or dropped
    assert driver.stats.frames_rx + drops == n + 1
    kept = driver.stats.frames_rx - driver.stats.unknown_frames
    assert driver.stats.garbage_frames == 0
    # the last feedback is the last frame the socket kept, not the last one sent
    axis = [m.node_id for m in motors].index(1)
    assert driver.feedback[axis].pos_rad == pytest.approx((kept - 1) * 2 * 3.141592653589793, rel=1e-6)
    raw.send(cs.arbitration_id(1, cs.Cmd.GET_ENCODER_ESTIMATES), struct.pack("<ff", 7.0, 0.0))
    barrier.wait()
    driver.poll(0)
    assert driver.feedback[axis].pos_rad == pytest.approx(7 * 2 * 3.141592653589793, rel=1e-6)
    assert rx_drops(fw) == drops
    assert driver.read_rx_dropped() == drops              # a count, not reset by reading
