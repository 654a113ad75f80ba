"""The fast lockstep path changes no byte: its parts against the code they replace.

- :class:`hil.runners.lockstep_bus.LockstepBus` delivers the frames python-can's ``virtual`` bus delivers
  (every field but the timestamp), snapshots a sender's reused message, applies filters;
- whole lockstep runs on the lockstep transport and on python-can's virtual bus give the same
  frame log, series and summary;
- ``SimRobot._rk4_fixed_steps`` is ``n`` × ``_rk4_fixed``, bit for bit, for every feature set;
- the IMU simulator's block-drawn noise is the per-sample ``rng.normal`` stream;
- the firmware's telemetry ring size (clamped in lockstep) changes nothing.
"""

from __future__ import annotations

import itertools
import random
import struct

import can
import numpy as np
import pytest

import hil.runners.lockstep as lockstep
from firmware_py.config import Config
from hil.robot.body import N_STATE, RobotFeatures, SimRobot, Throw
from hil.robot.imu_sim import ImuSimConfig, ImuSimulator
from hil.runners.lockstep import run_lockstep, unique_channel
from hil.runners.lockstep_bus import LockstepBus, LockstepChannel
from hil.scenario import Scenario, load_scenario

SLOTS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "data", "is_fd",
         "is_rx", "bitrate_switch", "error_state_indicator")


def bits(values: list[float]) -> list[bytes]:
    return [struct.pack("<d", v) for v in values]


def _messages() -> list[can.Message]:
    return [can.Message(arbitration_id=0x2E, is_extended_id=False, data=b"\x01\x02\x03\x04"),
            can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\xff" * 8),
            can.Message(arbitration_id=0x23, is_extended_id=False, is_remote_frame=True, dlc=8),
            can.Message(arbitration_id=0x20000001, is_error_frame=True, dlc=8, data=bytes(8)),
            can.Message(arbitration_id=0x123, is_fd=True, bitrate_switch=True, data=bytes(range(12)))]


def test_lockstep_bus_delivers_what_the_virtual_bus_delivers() -> None:
    ch = unique_channel("lsbus-test")
    v_tx, v_rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    lch = LockstepChannel(ch)
    l_tx, l_rx, l_other = lch.bus(), lch.bus(), lch.bus()
    try:
        for m in _messages():
            v_tx.send(m)
            l_tx.send(m)
        got_v = [v_rx.recv(timeout=0) for _ in range(5)]
        got_l = [l_rx.recv(timeout=0) for _ in range(5)]
        assert v_rx.recv(timeout=0) is None and l_rx.recv(timeout=0) is None
        assert l_tx.recv(timeout=0) is None                  # a node does not hear itself
        for a, b in zip(got_v, got_l, strict=True):
            assert a is not None and b is not None
            assert isinstance(b, can.Message)
            for k in SLOTS:
                assert getattr(a, k) == getattr(b, k), k
            assert type(a.data) is type(b.data)
            assert a.channel == b.channel == ch
        assert [bytes(m.data) for m in (l_other.recv(timeout=0) for _ in range(5)) if m] == \
            [bytes(m.data) for m in _messages()]
        assert lch.traffic == [(m.arbitration_id, bytes(m.data)) for m in _messages()]
    finally:
        for node in (v_tx, v_rx, l_tx, l_rx, l_other):
            node.shutdown()
    assert lch.nodes == []


def test_lockstep_bus_snapshots_a_reused_message_and_filters() -> None:
    lch = LockstepChannel("snap")
    tx, rx = lch.bus(clock=lambda: 12.5), lch.bus()
    buf = bytearray(8)
    msg = can.Message(arbitration_id=0x2E, is_extended_id=False, data=buf)
    sent = []
    for k in range(4):                     # the firmware repacks one preallocated frame in place
        struct.pack_into("<f", buf, 0, k * 0.5)
        tx.send(msg)
        sent.append(bytes(buf))
    got = [rx.recv() for _ in range(4)]
    assert [bytes(m.data) for m in got if m] == sent
    assert all(m is not None and m.timestamp == 12.5 for m in got)
    rx.set_filters([{"can_id": 0x20, "can_mask": 0x7E0, "extended": False}])
    tx.send(can.Message(arbitration_id=0x45, is_extended_id=False, data=b"\x00"))
    tx.send(can.Message(arbitration_id=0x21, is_extended_id=False, data=b"\x01"))
    m = rx.recv()
    assert m is not None and m.arbitration_id == 0x21 and rx.recv() is None


def _scenario(cfg: Config, name: str) -> Scenario:
    return load_scenario(name, motor_names=tuple(m.name for m in cfg.motors),
                         bus_names=tuple(b.name for b in cfg.can.buses))


@pytest.mark.parametrize("name", ["paper-realistic", "can-flood", "bus-off", "heartbeat-lost"])
def test_lockstep_transport_flies_the_virtual_bus_run_frame_for_frame(cfg: Config, name: str) -> None:
    sc = _scenario(cfg, name)
    a = run_lockstep(cfg, sc, "sbs", seed=3, transport="virtual")
    b = run_lockstep(cfg, sc, "sbs", seed=3, transport="lockstep")
    assert a.frame_log == b.frame_log and len(a.frame_log) > 1000
    assert a.series == b.series
    sa, sb = a.summary(), b.summary()
    for k in ("realtime_factor", "wall_s", "cpu_s", "realtime_factor_cpu"):   # timings
        sa.pop(k)
        sb.pop(k)
    assert sa == sb


def test_telemetry_ring_size_changes_nothing_in_lockstep(cfg: Config,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    sc = _scenario(cfg, "paper-realistic")
    small = run_lockstep(cfg, sc, "bs", seed=1)
    monkeypatch.setattr(lockstep, "LOCKSTEP_TELEMETRY_RING", 1 << 20)     # keep the configured 8192
    full = run_lockstep(cfg, sc, "bs", seed=1)
    assert small.frame_log == full.frame_log and small.series == full.series


FEATURES = [RobotFeatures(dynamics=dyn, wheel_momentum=wm, speed_limit=sl, lag_s=lag, inertia_scale=k)
            for dyn, wm, sl, lag, k in itertools.product(("paper", "rigid"), (False, True), (False, True),
                                                         (0.0, 0.002), (1.0, 1.2))]


@pytest.mark.parametrize("features", FEATURES, ids=lambda f: f"{f.dynamics}-wm{int(f.wheel_momentum)}"
                         f"-sl{int(f.speed_limit)}-lag{f.lag_s}-k{f.inertia_scale}")
def test_flat_rk4_steps_are_the_list_rk4_bit_for_bit(cfg: Config, features: RobotFeatures) -> None:
    rng = random.Random(f"{features.dynamics}-{features.lag_s}-{features.speed_limit}")
    a = SimRobot(cfg.robot, features, Throw(), [0.1, -0.2, 0.3], [0.5, -1.0, 2.0], fast_path=False)
    for trial in range(40):
        s = list(a.state)
        for i in range(6):
            s[i] = rng.uniform(-3.0, 3.0)
        for i in range(6, 10):          # wheel spin, beyond the 150 rad/s knee sometimes
            s[i] = rng.uniform(-400.0, 400.0)
        for i in range(18, N_STATE):
            s[i] = rng.uniform(-20.0, 20.0)
        if trial == 0:
            s[6] = -0.0                  # signed zeros carried as they are
        a.state = list(s)
        a.tau_cmd_nm[:] = [rng.uniform(-30.0, 30.0) for _ in range(8)]
        if rng.random() < 0.2:
            a.tau_cmd_nm[rng.randrange(8)] = 0.0
        h, n = 2e-4, rng.randrange(1, 7)
        a._rk4_fixed_steps(h, n)
        fast = list(a.state)
        a.state = list(s)
        for _ in range(n):
            a._rk4_fixed(h)
        assert bits(fast) == bits(a.state)


def test_block_drawn_imu_noise_is_the_per_sample_stream() -> None:
    from drivers.mavlink_link import MemoryLink

    cfg = ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, attitude_noise_rad=1e-3,
                       rate_noise_rad_s=5e-3, accel_noise_m_s2=0.05, rate_bias_rad_s=(0.002, -0.002, 0.001),
                       seed=42)
    out = []
    for per_sample in (False, True):
        link = MemoryLink()
        sim = ImuSimulator(link.sim_end(), cfg)
        if per_sample:     # the old code: one rng.normal(0, 1, 3) per noise vector
            def per_call(sigma: float, s: ImuSimulator = sim) -> tuple[float, float, float]:
                z = s.rng.normal(0.0, 1.0, 3) * sigma
                return (z[0], z[1], z[2])
            sim._noise3 = per_call  # type: ignore[method-assign]
        fw = link.firmware_end()
        data = bytearray()
        for k in range(2500):         # > one block of normals (1024 triples) of each kind
            t = k * 1_000_000
            sim.tick(t, [0.1 * np.sin(k / 50), 0.2, -0.3], [1.0, -0.5, 0.25], [0.0, 0.0, -9.8])
            while chunk := fw.read():
                data += chunk
        out.append(bytes(data))
    assert len(out[0]) > 100_000 and out[0] == out[1]


def test_lockstep_bus_backend_is_a_python_can_bus() -> None:
    bus = LockstepBus("by-name")
    assert isinstance(bus, can.BusABC) and bus.channel.name == "by-name"
    bus.shutdown()
