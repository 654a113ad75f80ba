"""Receive errors are garbage, not faults: an exception from a bus's ``recv`` (a udp_multicast
datagram that is not a python-can frame) or from the decode is counted and the drain goes on;
only send failures and health checks fault."""

from __future__ import annotations

import dataclasses
import itertools
import textwrap

import can
import msgpack
import pytest

from drivers import cansimple as cs
from drivers.bus_wrapper import ForwardingBus
from drivers.can_driver import MAX_RECV_ERRORS_PER_POLL
from drivers.odrive import OdriveDriver
from firmware_py.config import MotorConfig, load_config
from hil.robot.odrive_sim import SimOdrive
from tests.netns_env import run_in_multicast_netns

CFG = load_config()
MS = 1_000_000
_channel = itertools.count()


def _motors() -> list[MotorConfig]:
    return [dataclasses.replace(m) for m in CFG.motors if m.bus == "can0"]


class RaisingBus(ForwardingBus):
    """A virtual bus whose ``recv`` raises ``raise_next`` times first (like python-can's
    udp_multicast backend unpacking a datagram that is not one of its frames)."""

    def __init__(self, channel: str) -> None:
        super().__init__(can.Bus(interface="virtual", channel=channel), "raising")
        self.raise_next = 0
        self.error: Exception = ValueError("unpack(b) received extra data.")

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.raise_next > 0:
            self.raise_next -= 1
            raise self.error
        return super().recv(timeout)

    def shutdown(self) -> None:
        self.wrapped.shutdown()             # this double owns the virtual bus it wraps
        super().shutdown()


def _ready_rig() -> tuple[OdriveDriver, SimOdrive, RaisingBus, can.BusABC, list[int]]:
    ch = f"recv_err_{next(_channel)}"
    bus = RaisingBus(ch)
    sim_bus = can.Bus(interface="virtual", channel=ch)
    motors = _motors()
    drv = OdriveDriver(bus, motors, CFG.can)
    sim = SimOdrive(sim_bus, [m.node_id for m in motors])
    now = [0]
    drv.start(0)
    for _ in range(100):
        drv.poll(now[0])
        drv.send_torques([0.0] * 4, now[0])
        sim.process(now[0])
        now[0] += MS
        if drv.ready:
            break
    assert drv.ready, drv.fault_reason(now[0])
    return drv, sim, bus, sim_bus, now


def test_recv_exception_is_garbage_and_the_drain_goes_on() -> None:
    drv, sim, bus, sim_bus, now = _ready_rig()
    try:
        sim.process(now[0] + 20 * MS)          # heartbeats and estimates queued behind the bad datagrams
        rx_before = drv.stats.frames_rx
        hb_before = [fb.heartbeat_rx_ns for fb in drv.feedback]
        bus.raise_next = 3
        now[0] += 20 * MS
        drv.poll(now[0])
        assert drv.stats.receive_errors == 3 and drv.stats.garbage_frames == 3
        assert "ValueError" in drv.stats.last_protocol_error and "can0" in drv.stats.last_protocol_error
        assert drv.stats.frames_rx > rx_before                      # frames after them were read
        assert all(fb.heartbeat_rx_ns > h for fb, h in zip(drv.feedback, hb_before, strict=True))
        assert drv.fault_reason(now[0]) == "" and drv.ready
    finally:
        bus.shutdown()
        sim_bus.shutdown()


def test_recv_that_always_fails_is_bounded_per_poll_and_found_by_the_heartbeat_timeout() -> None:
    drv, _sim, bus, sim_bus, now = _ready_rig()
    try:
        bus.raise_next = 10**9
        drv.poll(now[0])
        assert drv.stats.receive_errors == MAX_RECV_ERRORS_PER_POLL    # no spinning on a dead socket
        assert drv.fault_reason(now[0]) == ""
        now[0] += 60 * MS
        drv.poll(now[0])
        assert "heartbeat lost" in drv.fault_reason(now[0])           # the health check, not the exception
    finally:
        bus.shutdown()
        sim_bus.shutdown()


def test_decode_exception_is_garbage(monkeypatch: pytest.MonkeyPatch) -> None:
    drv, sim, bus, sim_bus, now = _ready_rig()
    try:
        def boom(arb_id: int, data: bytes) -> tuple[float, float]:
            raise struct_error

        struct_error = IndexError("decoder bug")
        monkeypatch.setattr(cs, "unpack_encoder_estimates", boom)
        now[0] += 10 * MS
        sim.process(now[0])
        drv.poll(now[0])
        assert drv.stats.receive_errors >= 4 and "IndexError: decoder bug" in drv.stats.last_protocol_error
        assert drv.fault_reason(now[0]) == "" and drv.ready
    finally:
        bus.shutdown()
        sim_bus.shutdown()


_NETNS_SCRIPT = textwrap.dedent("""
    import socket, sys
    import can
    from drivers.can_bus import open_bus
    from drivers.odrive import OdriveDriver
    from firmware_py.config import load_config
    from hil.robot.odrive_sim import SimOdrive
    cfg = load_config()
    motors = [m for m in cfg.motors if m.bus == "can0"]
    uri = "udp_multicast:239.74.163.9:43120"
    fw_bus, sim_bus = open_bus(uri), open_bus(uri)
    drv = OdriveDriver(fw_bus, motors, cfg.can)
    sim = SimOdrive(sim_bus, [m.node_id for m in motors], heartbeat_rate_hz=1000.0, encoder_rate_hz=1000.0)
    import time
    t0 = time.monotonic_ns()
    drv.start(0)
    def cycle():
        now = time.monotonic_ns() - t0
        drv.poll(now)
        drv.send_torques([0.0] * 4, now)
        sim.process(now)
        time.sleep(0.001)
        return now
    for _ in range(3000):
        now = cycle()
        if drv.ready:
            break
    assert drv.ready, drv.fault_reason(now)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
    for payload in (b"not a python-can frame", SYS_PAYLOAD):
        raw.sendto(payload, ("239.74.163.9", 43120))
    for _ in range(50):
        now = cycle()
    print(drv.stats.receive_errors, repr(drv.fault_reason(now)), drv.ready, drv.stats.last_protocol_error)
    fw_bus.shutdown(); sim_bus.shutdown()
""")


def test_non_can_datagram_on_a_udp_multicast_bus_is_garbage_inside_private_netns() -> None:
    # a well-formed msgpack map that is not a python-can message, and plain bytes
    script = _NETNS_SCRIPT.replace("SYS_PAYLOAD", repr(msgpack.packb({"hello": 1})))
    proc = run_in_multicast_netns(script, timeout_s=120)
    assert proc.returncode == 0, proc.stderr
    errors, reason, ready, last = proc.stdout.split(" ", 3)
    assert int(errors) == 2, proc.stdout
    assert reason == "''" and ready == "True", proc.stdout
    assert "can0" in last
