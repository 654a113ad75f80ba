"""The fast SocketCAN drain and torque send on vcan0 (marked ``socketcan``: ``make vcan-test``).

The same frames reach a python-can bus and the fast reader (two sockets on vcan0); the reader must
return exactly what python-can's ``recv`` returns — ids, data, dlc, extended / remote / error / FD
flags, order — also with the drivers' kernel filters installed; the prebuilt torque frames must
arrive as python-can's ``send`` would put them; ``build_firmware`` must pick the fast paths on
SocketCAN (drivers/can_rx.py, drivers/can_tx.py).
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Iterator
from dataclasses import replace

import can
import pytest

from drivers import can_filters
from drivers import cansimple as cs
from drivers.can_rx import DrainStats, RxFrame, SocketcanReader, fast_reader, message_tuple
from drivers.can_tx import torque_sender
from firmware_py.assembly import build_firmware
from firmware_py.clock import SimClock
from firmware_py.config import BusConfig, load_config
from tests.socketcan_env import SENTINEL_ID, Barrier

pytestmark = pytest.mark.socketcan

CFG = load_config()
CAN_RAW_FD_FRAMES = 5
Frame = tuple[int, bool, bool, bool, bool, bool, bool, int, bytes]
_CANFD = struct.Struct("=IBBBB64s")


def _open(opened: list[can.BusABC]) -> can.BusABC:
    b = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    opened.append(b)
    return b


def _python_can(bus: can.BusABC) -> list[Frame]:
    out = []
    while (m := bus.recv(timeout=0)) is not None:
        if not (m.arbitration_id == SENTINEL_ID and not m.is_extended_id):
            out.append(message_tuple(m))
    return out


def _fast(bus: can.BusABC) -> tuple[list[Frame], DrainStats]:
    reader = fast_reader(bus)
    assert isinstance(reader, SocketcanReader), reader
    frames = [RxFrame() for _ in range(256)]
    stats = DrainStats()
    n = reader.read(frames, 256, stats, lambda what, exc: None)
    got = [frames[k].as_tuple() for k in range(n)]
    return [t for t in got if not (t[0] == SENTINEL_ID and not t[1])], stats


def _send_all(tx: can.BusABC, raw: socket.socket) -> None:
    tx.send(can.Message(arbitration_id=0x021, is_extended_id=False, data=bytes(range(8))))
    tx.send(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01\x02\x03"))
    tx.send(can.Message(arbitration_id=0x029, is_extended_id=False, is_remote_frame=True, dlc=8))
    tx.send(can.Message(arbitration_id=0x040, is_extended_id=False, is_error_frame=True, data=bytes(8)))
    tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True,
                        data=bytes(range(12))))
    tx.send(can.Message(arbitration_id=0x22E, is_extended_id=False, data=b""))
    # a classic frame with a 5-byte payload written by a bare socket (no python-can on the way in)
    raw.send(struct.pack("=IB3x8s", 0x061, 5, b"\xaa\xbb\xcc\xdd\xee\x00\x00\x00"))


@pytest.fixture()
def raw() -> Iterator[socket.socket]:
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.setsockopt(socket.SOL_CAN_RAW, CAN_RAW_FD_FRAMES, 1)
    s.bind(("vcan0",))
    yield s
    s.close()


def test_fast_reader_returns_exactly_python_cans_frames(buses: list[can.BusABC], barrier: Barrier,
                                                       raw: socket.socket) -> None:
    ref, fast, tx = _open(buses), _open(buses), _open(buses)
    _send_all(tx, raw)
    barrier.wait()
    want = _python_can(ref)
    got, stats = _fast(fast)
    assert len(want) == 7
    assert got == want
    assert stats.errors == 0
    assert any(t[3] for t in got) and any(t[1] for t in got) and any(t[2] for t in got) \
        and any(t[4] for t in got)                          # error, extended, remote and FD frames


def test_fast_reader_with_the_drivers_kernel_filters(buses: list[can.BusABC], barrier: Barrier,
                                                     raw: socket.socket) -> None:
    """The kernel filters keep foreign ids out of both sockets alike; error frames still pass."""
    ref, fast, tx = _open(buses), _open(buses), _open(buses)
    filters = cs.rx_filters([1, 3])          # nodes 1 and 3: ids 0x020..0x03F and 0x060..0x07F
    for b in (ref, fast):
        can_filters.install(b, filters)
    _send_all(tx, raw)
    barrier.wait()
    want = _python_can(ref)
    got, _stats = _fast(fast)
    assert got == want
    assert sorted(t[0] for t in got) == [0x021, 0x029, 0x040, 0x061]


def test_prebuilt_torque_frames_arrive_as_python_cans_send(buses: list[can.BusABC], barrier: Barrier) -> None:
    fw, peer = _open(buses), _open(buses)
    msgs = [can.Message(arbitration_id=cs.torque_command_id(n), is_extended_id=False, dlc=8,
                        data=bytearray(8)) for n in (0, 1, 2)]
    tx = torque_sender(fw, msgs)
    assert tx is not None and tx.kind == "socketcan"
    sent = []
    for k, m in enumerate(msgs):
        cs.F32_PAD.pack_into(m.data, 0, 0.25 * (k + 1))
        tx.send(k, m.data)
        fw.send(m)                                    # the same message through python-can
        sent.append(message_tuple(m))
    barrier.wait()
    got = _python_can(peer)
    assert got == [t for t in sent for _ in range(2)]


def test_build_firmware_drains_socketcan_buses_directly(buses: list[can.BusABC]) -> None:
    """The config's two buses on vcan0 / vcan1: one socket drain each, prebuilt torque frames."""
    from hil.robot.sim_io import SimImu

    chans = {b.name: f"vcan{i}" for i, b in enumerate(CFG.can.buses)}
    cfg = replace(CFG, can=replace(CFG.can, buses=tuple(BusConfig(b.name, f"socketcan:{chans[b.name]}",
                                                                  b.bitrate) for b in CFG.can.buses)))
    opened = {name: can.Bus(interface="socketcan", channel=ch) for name, ch in chans.items()}
    buses.extend(opened.values())
    fw = build_firmware(cfg, SimClock(0), buses=opened, imu=SimImu(), law="pd")
    assert sorted(d.name for d in fw.rx_drains) == sorted(chans)
    assert [d.reader.kind for d in fw.rx_drains] == ["socketcan"] * len(chans)
    assert all(getattr(d, "fast_tx", None) is not None for d in fw.drivers)
