"""MavlinkImu against the IMU simulator: over the in-memory link (lockstep) and, for the
round-trip checks, over real UDP on 127.0.0.1 — the same assertions for both links."""

from __future__ import annotations

import dataclasses
import math
import socket
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from scipy.spatial.transform import Rotation

from drivers.imu import ImuSample
from drivers.mavlink_imu import (
    FAULT_BAD_CRC,
    FAULT_INVALID,
    FAULT_SEQ_GAP,
    FAULT_SIGNATURE,
    FAULT_STALE,
    MG_TO_M_S2,
    MSG_ATTITUDE,
    MSG_HIGHRES_IMU,
    MavlinkImu,
    quaternion_to_euler,
)
from drivers.mavlink_link import MavlinkCodec, MemoryLink, PymavlinkTransport
from firmware_py.config import ImuConfig
from hil.robot.imu_sim import ImuFault, ImuFaultKind, ImuSimConfig, ImuSimulator

MS = 1_000_000
KEY = "0123456789abcdef" * 4
ATT = (0.31, -0.42, 2.5)
RATES = (1.5, -2.25, 0.125)
SF = (0.5, -0.25, -9.81)


def f32(x: float) -> float:
    return float(np.float32(x))


class Rig:
    """Firmware driver + simulator on one link, with a lockstep ``step``."""

    def __init__(self, imu_cfg: ImuConfig, sim_cfg: ImuSimConfig, udp: bool = False) -> None:
        self.frames: list[bytes] = []
        self.udp = udp
        if udp:
            port = free_udp_port()
            fw_t: Any = PymavlinkTransport(f"udpin:127.0.0.1:{port}", source_system=imu_cfg.source_system)
            fw_t.open()
            self.sim = ImuSimulator.over_udp(f"udpout:127.0.0.1:{port}", sim_cfg)
        else:
            link = MemoryLink()
            fw_t = link.firmware_end()
            self.sim = ImuSimulator(link.sim_end(), sim_cfg)
        self.fw_t, self.sim_t = fw_t, self.sim.transport
        self.imu = MavlinkImu(imu_cfg, fw_t, tap=lambda t, b: self.frames.append(b))
        self.sample = ImuSample()
        self.t_ns = 0
        self.imu.open()

    def step(self, att: Any = ATT, rates: Any = RATES, sf: Any = SF, dt_ns: int = MS) -> None:
        """One lockstep millisecond: simulator tick, then firmware poll (UDP: until all frames are in)."""
        self.sim.tick(self.t_ns, att, rates, sf)
        self.imu.poll(self.t_ns, self.sample)
        if self.udp:
            deadline = time.monotonic() + 2.0
            while len(self.frames) < self.sim.stats.sent and time.monotonic() < deadline:
                time.sleep(0.0002)
                self.imu.poll(self.t_ns, self.sample)
        self.t_ns += dt_ns

    def run(self, n: int, **kw: Any) -> None:
        for _ in range(n):
            self.step(**kw)

    def close(self) -> None:
        self.imu.close()
        self.sim_t.close()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(params=["memory", "udp"])
def rig_factory(request: pytest.FixtureRequest, cfg: Any) -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(sim_cfg: ImuSimConfig | None = None, **imu_kw: Any) -> Rig:
        r = Rig(dataclasses.replace(cfg.imu, **imu_kw), sim_cfg or ImuSimConfig(),
                udp=request.param == "udp")
        rigs.append(r)
        return r

    yield make
    for r in rigs:
        r.close()


@pytest.fixture()
def mem_rig(cfg: Any) -> Callable[..., Rig]:
    def make(sim_cfg: ImuSimConfig | None = None, **imu_kw: Any) -> Rig:
        return Rig(dataclasses.replace(cfg.imu, **imu_kw), sim_cfg or ImuSimConfig())
    return make


# ---- the same tests over the in-memory link and over real UDP --------------------------------

def test_attitude_rates_and_accel_round_trip_within_float32(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory()
    rig.run(30)
    s = rig.sample
    assert s.attitude_rad == [f32(v) for v in ATT]
    assert s.rates_rad_s == [f32(v) for v in RATES]
    assert s.accel_m_s2 == [f32(v) for v in SF]
    assert s.attitude_rx_ns == rig.t_ns - MS
    assert rig.imu.stats.invalid == rig.imu.stats.bad_crc == rig.imu.stats.seq_lost == 0
    assert rig.imu.fault_reason() == ""
    assert rig.imu.check(rig.t_ns - MS, s) == ""


def test_set_message_interval_changes_the_simulators_rate(rig_factory: Callable[..., Rig]) -> None:
    # the simulator starts at 100 Hz; the firmware asks for imu.attitude_rate_hz / accel_rate_hz
    rig = rig_factory(attitude_rate_hz=500.0, accel_rate_hz=250.0)
    assert rig.sim.rates_hz[MSG_ATTITUDE] == 100.0
    for _ in range(200):
        rig.step()
        if rig.imu.streams_acked:
            break
    assert rig.sim.rates_hz[MSG_ATTITUDE] == pytest.approx(500.0)
    assert rig.sim.rates_hz[MSG_HIGHRES_IMU] == pytest.approx(250.0)
    assert rig.imu.stats.stream_acks == 2
    # udpin cannot send before it has heard the autopilot: open()'s requests are lost and re-sent
    assert rig.imu.stats.requests_sent == (4 if rig.udp else 2)
    before = rig.sim.stats.generated
    rig.run(100)    # 100 ms: 50 ATTITUDE + 25 HIGHRES_IMU
    assert rig.sim.stats.generated - before == 75


def test_nan_attitude_is_counted_and_leaves_the_sample_unchanged(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(ImuSimConfig(faults=(ImuFault(ImuFaultKind.NAN, 0.020, 0.030),)))
    rig.run(20)
    good = list(rig.sample.attitude_rad), rig.sample.attitude_rx_ns
    rig.run(10)
    assert rig.imu.stats.invalid == 10
    assert (rig.sample.attitude_rad, rig.sample.attitude_rx_ns) == good
    assert rig.imu.fault_reason() == FAULT_INVALID
    assert rig.imu.check(rig.t_ns, rig.sample) == FAULT_INVALID
    assert "(not finite)" in rig.imu.fault_detail() and math.isnan(rig.imu.rejected_value)


# ---- lockstep only ---------------------------------------------------------------------------

def test_quaternion_stream_matches_scipy_euler(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(attitude_rate_hz=0.0, quaternion_rate_hz=1000.0), attitude_rate_hz=1e-3)
    att = (0.7, -1.2, -2.9)
    rig.run(5, att=att)
    # decode what was on the wire independently: the float32 quaternion → scipy ZYX Euler
    codec = MavlinkCodec(9, 9)
    msgs = [codec.feed(b) for b in rig.frames]
    q = [m for m in msgs if m is not None and m.get_type() == "ATTITUDE_QUATERNION"]
    w, x, y, z = q[-1].q1, q[-1].q2, q[-1].q3, q[-1].q4
    yaw, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler("ZYX")
    assert rig.sample.attitude_rad == pytest.approx([roll, pitch, yaw], abs=1e-9)
    assert rig.sample.attitude_rad == pytest.approx(list(att), abs=1e-5)


@given(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi))
@settings(max_examples=100, deadline=None)
def test_quaternion_to_euler_against_scipy(r: float, p: float, y: float) -> None:
    x, yq, z, w = Rotation.from_euler("ZYX", [y, p, r]).as_quat()
    got = np.array(quaternion_to_euler(w, x, yq, z))
    expect = Rotation.from_quat([x, yq, z, w]).as_euler("ZYX")[::-1]
    wrapped = (got - expect + math.pi) % (2 * math.pi) - math.pi     # ±π is the same angle
    assert np.abs(wrapped).max() < 1e-9


def test_scaled_imu_milli_g_is_converted(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig()
    ap = MavlinkCodec(1, 1)
    rig.sim_t.write(ap.encode(ap.mav.scaled_imu_encode(5, 120, -250, -1000, 0, 0, 0, 0, 0, 0)))
    rig.imu.poll(7, rig.sample)
    assert rig.sample.accel_m_s2 == pytest.approx([120 * 9.80665e-3, -250 * 9.80665e-3, -1000 * 9.80665e-3])
    assert MG_TO_M_S2 == 9.80665e-3
    assert rig.sample.accel_rx_ns == 7


def test_mavlink1_frames_are_accepted_and_sequenced(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig()
    ap = MavlinkCodec(1, 1)
    for k in (0, 1, 2, 5):                     # 3 and 4 lost
        ap.seq = k
        m = ap.mav.attitude_encode(k, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)
        rig.sim_t.write(bytes(m.pack(ap.mav, force_mavlink1=True)))
    rig.imu.poll(3, rig.sample)
    assert rig.frames[0][0] == 0xFE
    assert rig.imu.stats.received == 4
    assert rig.imu.stats.seq_lost == 2
    assert rig.sample.attitude_boot_ms == 5


def test_out_of_envelope_rate_is_rejected(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig()
    rig.run(3)
    good = list(rig.sample.rates_rad_s)
    rig.run(4, rates=(40.0, 0.0, 0.0))          # imu.max_rate_rad_s = 35
    assert rig.imu.stats.out_of_range == 4
    assert rig.sample.rates_rad_s == good
    assert rig.imu.fault_reason() == FAULT_INVALID
    assert "last rejected: ATTITUDE.rollspeed = 40.0 (limit ±35)" in rig.imu.fault_detail()
    rig.run(4, sf=(0.0, 0.0, 400.0))            # > 30 g
    assert rig.imu.stats.out_of_range == 8
    assert rig.imu.rejected_field == "accel.|a|" and rig.imu.rejected_value == pytest.approx(400.0)
    assert rig.sample.accel_m_s2 == [f32(v) for v in SF]


def test_corrupted_crc_is_counted_and_a_burst_faults(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(faults=(ImuFault(ImuFaultKind.BAD_CRC, 0.010, 0.015),)))
    rig.run(10)
    good = list(rig.sample.attitude_rad)
    rig.run(5, att=(0.0, 0.0, 0.0))
    assert rig.imu.stats.bad_crc == rig.sim.stats.corrupted == 10   # ATTITUDE + HIGHRES_IMU at 1 kHz
    assert rig.sample.attitude_rad == good
    assert rig.imu.fault_reason() == FAULT_BAD_CRC
    rig.run(1)
    # the unparseable frames also left a gap of the same size in the sequence
    assert rig.imu.stats.seq_lost == 10
    rig.run(rig.imu.cfg.seq_gap_window)          # a window of good frames clears the burst
    assert rig.imu.fault_reason() == ""


def test_random_byte_corruption_is_caught_by_the_crc(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig()
    rng = np.random.default_rng(3)
    ap = MavlinkCodec(1, 1)
    for _ in range(200):
        frame = bytearray(ap.encode(ap.mav.attitude_encode(1, 0.5, 0.5, 0.5, 0.1, 0.1, 0.1)))
        i = int(rng.integers(10, len(frame)))       # payload or CRC (header keeps framing)
        frame[i] ^= int(rng.integers(1, 256))
        rig.sim_t.write(bytes(frame))
    rig.imu.poll(1, rig.sample)
    # 8000 bytes: the first poll parses imu.poll_budget_bytes of them (and finishes its last frame)
    assert rig.imu.stats.bad_crc == -(-rig.imu.poll_budget_bytes // 40)
    rig.imu.poll(2, rig.sample)
    assert rig.imu.stats.bad_crc == 200
    assert rig.sample.updates == 0
    assert rig.sample.attitude_rad == [0.0, 0.0, 0.0]


def test_seq_gaps_are_counted_exactly_and_a_burst_faults(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(faults=(ImuFault(ImuFaultKind.SEQ_GAP, 0.100, 0.200, 0.3),)),
                  attitude_rate_hz=1000.0, accel_rate_hz=1000.0)
    rig.run(100)
    assert rig.imu.stats.seq_lost == 0 and rig.imu.fault_reason() == ""
    rig.run(100)
    assert rig.sim.stats.dropped > 20
    rig.run(1)
    assert rig.imu.stats.seq_lost == rig.sim.stats.dropped
    assert rig.imu.fault_reason() == FAULT_SEQ_GAP


def test_sequence_wrap_is_not_a_gap(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(attitude_rate_hz=1000.0, accel_rate_hz=1000.0)
    rig.run(400)                                  # ~800 frames: the 8-bit sequence wraps 3 times
    assert rig.imu.stats.received > 700
    assert rig.imu.stats.seq_lost == 0


def test_dropout_goes_stale_then_shows_a_seq_gap(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(faults=(ImuFault(ImuFaultKind.DROPOUT, 0.050, 0.080),)),
                  attitude_rate_hz=1000.0, accel_rate_hz=1000.0)
    rig.run(50)
    assert rig.imu.check(rig.t_ns - MS, rig.sample) == ""
    rig.run(30)
    assert rig.imu.stale_reason(rig.t_ns - MS, rig.sample) == FAULT_STALE
    assert rig.sample.attitude_age_ns(rig.t_ns - MS) == 30 * MS
    rig.run(1)
    assert rig.imu.stats.seq_lost == rig.sim.stats.dropped == 60
    assert rig.imu.check(rig.t_ns - MS, rig.sample) == FAULT_SEQ_GAP


def test_latency_spike_makes_the_sample_stale_without_loss(mem_rig: Callable[..., Rig]) -> None:
    spike = ImuFault(ImuFaultKind.LATENCY_SPIKE, 0.050, 0.051, 0.010)
    rig = mem_rig(ImuSimConfig(latency_s=0.002, faults=(spike,)), attitude_rate_hz=1000.0)
    ages = []
    for _ in range(100):
        rig.step()
        ages.append(rig.sample.attitude_age_ns(rig.t_ns - MS))
    # steady state: a 2 ms old sample arrives every ms, so the freshest is 0 ms old at rx;
    # the spike holds the in-order link for 10 ms
    assert max(ages[5:50]) == 0
    assert max(ages[5:]) == 10 * MS
    assert any(a > rig.imu.max_age_ns for a in ages)
    assert rig.imu.stats.seq_lost == 0
    # the autopilot time stamp lags the rx time by the configured latency
    assert rig.sample.attitude_boot_ms == (rig.t_ns - MS) // MS - 2


def test_stale_before_anything_arrived(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig()
    assert rig.imu.stale_reason(0, rig.sample) == FAULT_STALE


def test_tap_sees_every_frame_as_raw_bytes(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(faults=(ImuFault(ImuFaultKind.BAD_CRC, 0.0, 0.003),)))
    rig.run(10)
    assert len(rig.frames) == rig.sim.stats.sent
    assert all(f[0] == 0xFD for f in rig.frames)
    assert sum(len(f) for f in rig.frames) == rig.sim.stats.bytes_sent
    assert rig.imu.stats.bad_crc == rig.sim.stats.corrupted > 0     # bad frames are tapped too
    sizes = {len(f) for f in rig.frames}
    assert 40 in sizes                                  # ATTITUDE on the wire


# ---- signing -------------------------------------------------------------------------------

def test_signed_stream_accepted_with_the_right_key(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(signing_key_hex=KEY), signing_key_hex=KEY)
    rig.run(20)
    assert rig.imu.stats.signature_fail == 0
    assert rig.sample.attitude_rad == [f32(v) for v in ATT]
    assert rig.imu.streams_acked            # the firmware's signed requests were accepted too
    assert all(f[2] & mavlink2.MAVLINK_IFLAG_SIGNED for f in rig.frames)


def test_signed_stream_rejected_with_a_wrong_key(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(signing_key_hex=KEY), signing_key_hex="f" * 64)
    rig.run(20)
    assert rig.imu.stats.signature_fail == rig.sim.stats.sent
    assert rig.sample.updates == 0
    assert rig.imu.fault_reason() == FAULT_SIGNATURE


def test_unsigned_stream_rejected_when_signing_is_on(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(), signing_key_hex=KEY)
    rig.run(5)
    assert rig.sample.updates == 0
    assert rig.imu.stats.signature_fail == rig.sim.stats.sent > 0


def test_replayed_signed_frame_is_rejected(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(ImuSimConfig(signing_key_hex=KEY), signing_key_hex=KEY)
    rig.run(5)
    n = rig.sample.updates
    rig.sim_t.write(rig.frames[-1])                   # same timestamp again
    rig.imu.poll(rig.t_ns, rig.sample)
    assert rig.sample.updates == n
    assert rig.imu.stats.signature_fail == 1


# ---- GCS arm/disarm ------------------------------------------------------------------------

def test_arm_disarm_command_is_acked_and_pending(mem_rig: Callable[..., Rig]) -> None:
    rig = mem_rig(command_systems=(250,))
    gcs = MavlinkCodec(250, 190)
    sysid, compid = rig.imu.system_id, rig.imu.component_id
    arm = gcs.mav.command_long_encode(sysid, compid, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                      1.0, 0, 0, 0, 0, 0, 0)
    other = gcs.mav.command_long_encode(42, compid, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                        0.0, 0, 0, 0, 0, 0, 0)
    rig.sim_t.write(gcs.encode(other))
    rig.imu.poll(0, rig.sample)
    assert rig.imu.arm_request == 0                   # addressed to someone else
    while rig.sim_t.read():                           # drop the stream requests from open()
        pass
    rig.sim_t.write(gcs.encode(arm))
    rig.imu.poll(0, rig.sample)
    assert rig.imu.take_arm_request() == 1
    assert rig.imu.take_arm_request() == 0
    acks = [m for m in [gcs.feed(rig.sim_t.read())] if m is not None]
    assert acks[0].get_type() == "COMMAND_ACK"
    assert (acks[0].command, acks[0].result) == (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM,
                                                 mavlink2.MAV_RESULT_ACCEPTED)
    disarm = gcs.mav.command_long_encode(0, 0, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                         0.0, 0, 0, 0, 0, 0, 0)
    rig.sim_t.write(gcs.encode(disarm))
    rig.imu.poll(0, rig.sample)
    assert rig.imu.take_arm_request() == -1


# ---- property: whatever the bytes, poll never raises and the sample stays finite ---------

def _frames() -> st.SearchStrategy[bytes]:
    ap = MavlinkCodec(1, 1)
    vals = st.floats(allow_nan=True, allow_infinity=True, width=32)

    def att(t: tuple[float, ...]) -> bytes:
        return ap.encode(ap.mav.attitude_encode(1, *t))

    def hr(t: tuple[float, ...]) -> bytes:
        return ap.encode(ap.mav.highres_imu_encode(1, *t, 0, 0, 0, 0, 0, 0, 0, 7, 0))

    def quat(t: tuple[float, ...]) -> bytes:
        return ap.encode(ap.mav.attitude_quaternion_encode(1, *t))

    return st.one_of(
        st.binary(max_size=300),
        st.tuples(*[vals] * 6).map(att),
        st.tuples(*[vals] * 6).map(hr),
        st.tuples(*[vals] * 7).map(quat),
        st.tuples(*[vals] * 6).map(att).map(lambda b: b[: len(b) // 2]),
    )


@given(st.lists(_frames(), max_size=12))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                   HealthCheck.too_slow])
def test_arbitrary_bytes_never_raise_nor_reach_the_sample_non_finite(cfg: Any, chunks: list[bytes]) -> None:
    link = MemoryLink()
    imu = MavlinkImu(cfg.imu, link.firmware_end())
    sample = ImuSample()
    for i, c in enumerate(chunks):
        link.sim_end().write(c)
        imu.poll(i, sample)
        vals = sample.attitude_rad + sample.rates_rad_s + sample.accel_m_s2
        assert all(math.isfinite(v) for v in vals)
        assert all(abs(v) <= imu.max_rate_rad_s for v in sample.rates_rad_s)
        assert all(abs(v) <= imu.max_angle_rad for v in sample.attitude_rad)
    assert imu.stats.parser_errors == 0


def test_driver_opens_its_own_link_from_the_config_url(cfg: Any) -> None:
    port = free_udp_port()
    imu = MavlinkImu(dataclasses.replace(cfg.imu, url=f"udpin:127.0.0.1:{port}"))
    imu.open()
    sim = ImuSimulator.over_udp(f"udpout:127.0.0.1:{port}", ImuSimConfig(attitude_rate_hz=1000.0))
    sample = ImuSample()
    try:
        deadline = time.monotonic() + 5.0
        t_ns = 0
        while not imu.streams_acked and time.monotonic() < deadline:
            sim.tick(t_ns, ATT, RATES, SF)
            time.sleep(0.001)
            imu.poll(t_ns, sample)
            t_ns += MS
        assert imu.streams_acked
        assert sample.attitude_rad == [f32(v) for v in ATT]
        assert isinstance(imu.transport, PymavlinkTransport)
    finally:
        imu.close()
        sim.transport.close()
