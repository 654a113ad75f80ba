"""The IMU simulator on its own: rates, clock, noise model, geometry, commands, determinism."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2
from scipy.spatial.transform import Rotation

from drivers.mavlink_link import MavlinkCodec, MemoryLink
from hil.robot.imu_sim import (
    G0_M_S2,
    MSG_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_HIGHRES_IMU,
    ImuFault,
    ImuFaultKind,
    ImuSimConfig,
    ImuSimulator,
    euler_to_quaternion,
    specific_force_body,
)

MS = 1_000_000
ZERO3 = (0.0, 0.0, 0.0)


def run(cfg: ImuSimConfig, n_ms: int, att: Any = ZERO3, rates: Any = ZERO3, sf: Any = ZERO3,
        ) -> tuple[ImuSimulator, list[Any], list[bytes]]:
    link = MemoryLink()
    sim = ImuSimulator(link.sim_end(), cfg)
    for k in range(n_ms):
        sim.tick(k * MS, att, rates, sf)
    fw = link.firmware_end()
    chunks = []
    while c := fw.read():
        chunks.append(c)
    codec = MavlinkCodec(255, 191)
    msgs = [m for m in (codec.feed(c) for c in chunks) if m is not None]
    return sim, msgs, chunks


def of_type(msgs: list[Any], name: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == name]


def test_stream_rates_and_boot_time() -> None:
    sim, msgs, _ = run(ImuSimConfig(attitude_rate_hz=250.0, quaternion_rate_hz=100.0, highres_rate_hz=500.0,
                                    boot_ns=-7 * MS), 1000)
    att = of_type(msgs, "ATTITUDE")
    counts = (len(att), len(of_type(msgs, "ATTITUDE_QUATERNION")), len(of_type(msgs, "HIGHRES_IMU")))
    assert counts == (250, 100, 500)
    assert [m.time_boot_ms for m in att[:3]] == [7, 11, 15]            # t_k − boot, every 4 ms
    assert of_type(msgs, "HIGHRES_IMU")[1].time_usec == 9000
    assert sim.stats.generated == sim.stats.sent == 850


def test_non_integer_period_keeps_the_average_rate() -> None:
    _, msgs, _ = run(ImuSimConfig(attitude_rate_hz=300.0, highres_rate_hz=0.0), 1000)
    assert abs(len(of_type(msgs, "ATTITUDE")) - 300) <= 1


def test_a_pause_does_not_cause_a_burst() -> None:
    link = MemoryLink()
    sim = ImuSimulator(link.sim_end(), ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=0.0))
    assert sim.tick(0, ZERO3, ZERO3, ZERO3) == 1
    assert sim.tick(1_000 * MS, ZERO3, ZERO3, ZERO3) == 1


def test_latency_delays_visibility_by_exactly_latency() -> None:
    link = MemoryLink()
    sim = ImuSimulator(link.sim_end(),
                       ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=0.0, latency_s=0.003))
    written = [sim.tick(k * MS, ZERO3, ZERO3, ZERO3) for k in range(10)]
    assert written == [0, 0, 0, 1, 1, 1, 1, 1, 1, 1]
    assert sim.pending() == 3
    m = MavlinkCodec(255, 191).feed(link.firmware_end().read())
    assert m.time_boot_ms == 0


def test_same_seed_same_bytes_other_seed_other_bytes() -> None:
    noisy = {"attitude_noise_rad": 0.01, "rate_noise_rad_s": 0.1, "accel_noise_m_s2": 0.2,
             "quaternion_rate_hz": 50.0,
             "faults": (ImuFault(ImuFaultKind.SEQ_GAP, 0.1, 0.2, 0.5),
                        ImuFault(ImuFaultKind.GARBAGE, 0.3, 0.31, 40))}
    a = run(ImuSimConfig(seed=7, **noisy), 400)[2]
    b = run(ImuSimConfig(seed=7, **noisy), 400)[2]
    c = run(ImuSimConfig(seed=8, **noisy), 400)[2]
    assert a == b
    assert a != c


def test_noise_and_bias_statistics() -> None:
    cfg = ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, seed=1, attitude_noise_rad=0.02,
                       rate_noise_rad_s=0.05, accel_noise_m_s2=0.3, rate_bias_rad_s=(0.1, -0.2, 0.0),
                       accel_bias_m_s2=(0.0, 0.5, 0.0))
    _, msgs, _ = run(cfg, 4000, att=(0.1, 0.2, 0.3), sf=(0.0, 0.0, -G0_M_S2))
    att = np.array([[m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed] for m in of_type(msgs, "ATTITUDE")])
    acc = np.array([[m.xacc, m.yacc, m.zacc] for m in of_type(msgs, "HIGHRES_IMU")])
    n = len(att)
    assert n == 4000
    # means within 4 standard errors, standard deviations within 5 %
    assert att[:, :3].mean(axis=0) == pytest.approx([0.1, 0.2, 0.3], abs=4 * 0.02 / math.sqrt(n))
    assert att[:, 3:].mean(axis=0) == pytest.approx([0.1, -0.2], abs=4 * 0.05 / math.sqrt(n))
    assert att[:, :3].std(axis=0) == pytest.approx([0.02] * 3, rel=0.05)
    assert acc.mean(axis=0) == pytest.approx([0.0, 0.5, -G0_M_S2], abs=4 * 0.3 / math.sqrt(n))
    assert acc.std(axis=0) == pytest.approx([0.3] * 3, rel=0.05)


@given(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi),
       st.tuples(*[st.floats(-50, 50)] * 3))
@settings(max_examples=100, deadline=None)
def test_specific_force_and_quaternion_against_scipy(r: float, p: float, y: float,
                                                     a: tuple[float, float, float]) -> None:
    rot = Rotation.from_euler("ZYX", [y, p, r])        # body → NED world
    expect = rot.inv().apply(np.array(a) - [0.0, 0.0, G0_M_S2])
    assert specific_force_body((r, p, y), a) == pytest.approx(tuple(expect), abs=1e-9)
    x, qy, z, w = rot.as_quat()
    q = euler_to_quaternion(r, p, y)
    sign = 1.0 if q[0] * w >= 0 else -1.0             # q and −q are the same rotation
    assert q == pytest.approx((sign * w, sign * x, sign * qy, sign * z), abs=1e-12)


def test_rest_reads_one_g_and_free_fall_reads_zero() -> None:
    rest = specific_force_body((0.3, -0.2, 1.0), ZERO3)
    assert math.hypot(*rest) == pytest.approx(G0_M_S2)
    assert specific_force_body((0.0, 0.0, 0.0), ZERO3) == pytest.approx((0.0, 0.0, -G0_M_S2))
    assert specific_force_body((0.3, -0.2, 1.0), (0.0, 0.0, G0_M_S2)) == pytest.approx(ZERO3, abs=1e-12)


def _command(link: MemoryLink, sim: ImuSimulator, cmd: int, p1: float, p2: float, target: int = 1) -> Any:
    gcs = MavlinkCodec(255, 191)
    cmd_msg = gcs.mav.command_long_encode(target, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0)
    link.firmware_end().write(gcs.encode(cmd_msg))
    sim.tick(sim.now_ns, ZERO3, ZERO3, ZERO3)
    fw = link.firmware_end()
    acks = []
    while c := fw.read():
        m = gcs.feed(c)
        if m is not None and m.get_type() == "COMMAND_ACK":
            acks.append(m)
    return acks


def test_set_message_interval_variants() -> None:
    link = MemoryLink()
    sim = ImuSimulator(link.sim_end(), ImuSimConfig(attitude_rate_hz=100.0))
    SMI = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    [ack] = _command(link, sim, SMI, MSG_ATTITUDE_QUATERNION, 2000.0)
    assert (ack.command, ack.result) == (SMI, mavlink2.MAV_RESULT_ACCEPTED)
    assert sim.rates_hz[MSG_ATTITUDE_QUATERNION] == 500.0
    _command(link, sim, SMI, MSG_ATTITUDE, -1.0)
    assert sim.rates_hz[MSG_ATTITUDE] == 0.0
    _command(link, sim, SMI, MSG_ATTITUDE, 0.0)
    assert sim.rates_hz[MSG_ATTITUDE] == 100.0                     # 0 = default rate
    [ack] = _command(link, sim, SMI, 33, 1000.0)                    # a message it does not stream
    assert ack.result == mavlink2.MAV_RESULT_DENIED
    [ack] = _command(link, sim, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED
    assert _command(link, sim, SMI, MSG_HIGHRES_IMU, 1.0, target=9) == []   # another system's
    assert sim.rates_hz[MSG_HIGHRES_IMU] == 100.0


def test_fault_hooks_nan_dropout_crc() -> None:
    faults = (ImuFault(ImuFaultKind.NAN, 0.0, 0.005), ImuFault(ImuFaultKind.DROPOUT, 0.010, 0.020),
              ImuFault(ImuFaultKind.BAD_CRC, 0.030, 0.032))
    sim, msgs, _ = run(ImuSimConfig(attitude_rate_hz=1000.0, quaternion_rate_hz=1000.0, highres_rate_hz=0.0,
                                    faults=faults), 40)
    att = of_type(msgs, "ATTITUDE")
    assert all(math.isnan(m.roll) for m in att[:5]) and not math.isnan(att[5].roll)
    assert all(math.isnan(m.q1) for m in of_type(msgs, "ATTITUDE_QUATERNION")[:5])
    assert sim.stats.dropped == 20
    assert sim.stats.corrupted == 4
    assert len(of_type(msgs, "BAD_DATA")) == 4
    assert len(att) == 40 - 10 - 2


def test_rejects_bad_rate() -> None:
    sim = ImuSimulator(MemoryLink().sim_end())
    with pytest.raises(ValueError, match="rate_hz"):
        sim.set_rate(MSG_ATTITUDE, math.nan)
    with pytest.raises(ValueError, match="message id 99"):
        sim.set_rate(99, 10.0)
