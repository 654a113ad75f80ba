"""CubeMars AK MIT-mode frames: bit-exact packing against hand computations, clamping, replies."""

from __future__ import annotations

import dataclasses
import itertools
import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import mit
from drivers.mit import MitDriver, MitRanges
from firmware_py.config import load_config
from firmware_py.errors import ConfigError, ProtocolError
from hil.robot.mit_sim import SimMit

AK80 = MitRanges(12.5, 50.0, 18.0)
CFG = load_config()
_ch = itertools.count()


def test_zero_command_is_the_well_known_frame() -> None:
    # p: int(12.5·65535/25) = 32767 = 0x7FFF; v, τ: int(50·4095/100) = 2047 = 0x7FF; kp = kd = 0
    assert mit.encode_command(AK80, 0.0, 0.0, 0.0, 0.0, 0.0) == bytes.fromhex("7fff7ff0000007ff")


def test_command_bit_fields_by_hand() -> None:
    # p = 1.0  → int(13.5·65535/25)  = 35388 = 0x8A3C
    # v = -2.0 → int(48·4095/100)    = 1965  = 0x7AD
    # kp = 10  → int(10·4095/500)    = 81    = 0x051
    # kd = 0.5 → int(0.5·4095/5)     = 409   = 0x199
    # τ = 3.0  → int(21·4095/36)     = 2388  = 0x954
    # bytes: 8A 3C | 7A | D·0 | 51 | 19 | 9·9 | 54
    assert mit.encode_command(AK80, 1.0, -2.0, 10.0, 0.5, 3.0) == bytes.fromhex("8a3c7ad051199954")
    cmd = mit.parse_command(1, bytes.fromhex("8a3c7ad051199954"), AK80)
    assert cmd.p_rad == pytest.approx(35388 * 25 / 65535 - 12.5)
    assert cmd.v_rad_s == pytest.approx(1965 * 100 / 4095 - 50)
    assert cmd.kp == pytest.approx(81 * 500 / 4095)
    assert cmd.kd == pytest.approx(409 * 5 / 4095)
    assert cmd.t_nm == pytest.approx(2388 * 36 / 4095 - 18)


def test_out_of_range_values_clamp_to_the_field_limits() -> None:
    assert mit.encode_command(AK80, 100.0, 1e9, 1e9, 99.0, 1e9) == bytes.fromhex("ffffffffffffffff")
    assert mit.encode_command(AK80, -100.0, -1e9, -5.0, -1.0, -1e9) == bytes(8)
    assert mit.encode_command(AK80, math.nan, math.nan, math.nan, math.nan, math.nan) == bytes(8)
    assert mit.float_to_uint(math.inf, -18.0, 18.0, 12) == 4095


def test_special_frames() -> None:
    assert mit.ENTER_MOTOR_MODE.hex() == "fffffffffffffffc"
    assert mit.EXIT_MOTOR_MODE.hex() == "fffffffffffffffd"
    assert mit.ZERO_POSITION.hex() == "fffffffffffffffe"


def test_reply_parse_by_hand() -> None:
    data = bytes.fromhex("038a3c7ad954" "41" "00")     # motor 3, p 0x8A3C, v 0x7AD, τ 0x954, 25 °C, no error
    r = mit.parse_reply(0, data, AK80)
    assert r.motor_id == 3
    assert r.p_rad == pytest.approx(35388 * 25 / 65535 - 12.5)
    assert r.v_rad_s == pytest.approx(1965 * 100 / 4095 - 50)
    assert r.t_nm == pytest.approx(2388 * 36 / 4095 - 18)
    assert (r.temperature_c, r.error) == (25, 0)
    assert mit.parse_reply(0, data[:6], AK80).temperature_c == -40
    assert mit.encode_reply(3, AK80, r.p_rad, r.v_rad_s, r.t_nm, 25, 0) == data


@pytest.mark.parametrize(("data", "match"), [
    (b"\x01\x02\x03", "MIT reply frame 0x000: expected 6..8 data bytes, found 3"),
    (bytes.fromhex("018a3c7ad9544163"), "motor 1\\): unknown error code 99"),
])
def test_garbage_reply_is_a_protocol_error(data: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        mit.parse_reply(0, data, AK80)


@settings(max_examples=200, deadline=None)
@given(st.floats(-30, 30), st.floats(-80, 80), st.floats(-20, 20))
def test_round_trip_within_one_lsb(p: float, v: float, t: float) -> None:
    # truncation: the decoded value is at most one LSB below the clamped input (1e-9: float noise)
    cmd = mit.parse_command(1, mit.encode_command(AK80, p, v, 0.0, 0.0, t), AK80)
    assert -1e-9 <= min(max(p, -12.5), 12.5) - cmd.p_rad < 25 / 65535 + 1e-9
    assert -1e-9 <= min(max(v, -50), 50) - cmd.v_rad_s < 100 / 4095 + 1e-9
    assert -1e-9 <= min(max(t, -18), 18) - cmd.t_nm < 36 / 4095 + 1e-9


def _mit_motors(limit_nm: float = 10.0, gear: float = 1.0, sign: int = 1) -> list:  # type: ignore[type-arg]
    # AK motor ids 1..4: id 0 is the MIT master (reply) id
    return [dataclasses.replace(m, protocol="mit", torque_limit_nm=limit_nm, gear_ratio=gear, sign=sign,
                                node_id=m.node_id + 1)
            for m in CFG.motors if m.bus == "can0"]


def test_rejects_odrive_motor_and_master_id_collision() -> None:
    bus = can.Bus(interface="virtual", channel=f"test_can_mit_{next(_ch)}")
    try:
        with pytest.raises(ConfigError, match="protocol 'odrive' is not 'mit'"):
            MitDriver(bus, [m for m in CFG.motors if m.bus == "can0"], CFG.can)
        with pytest.raises(ConfigError, match="equals the master id 1"):
            MitDriver(bus, _mit_motors(), CFG.can, master_id=1)
    finally:
        bus.shutdown()


@settings(max_examples=40, deadline=None)
@given(st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4, max_size=4),
                min_size=1, max_size=5),
       st.sampled_from([(10.0, 1.0), (40.0, 2.0), (100.0, 1.0), (0.5, 1.0)]), st.sampled_from([1, -1]))
def test_no_mit_torque_frame_ever_exceeds_the_limit(batches: list[list[float]], lim_gear: tuple[float, float],
                                                    sign: int) -> None:
    limit, gear = lim_gear
    ch = f"test_can_mit_{next(_ch)}"
    buses = [can.Bus(interface="virtual", channel=ch) for _ in range(2)]
    try:
        d = MitDriver(buses[0], _mit_motors(limit, gear, sign), CFG.can)
        d.start(0)
        for torques in batches:
            d.send_torques(torques, 0)
        bound = min(limit / gear, 18.0)
        frames = []
        while (m := buses[1].recv(timeout=0)) is not None:
            frames.append(m)
        cmds = [mit.parse_command(m.arbitration_id, m.data, AK80) for m in frames
                if bytes(m.data) != mit.ENTER_MOTOR_MODE]
        assert len(cmds) == 4 * len(batches)
        for c in cmds:
            assert abs(c.t_nm) <= bound + 1e-9      # float rounding of the decode, not a whole LSB
            assert c.kp == 0.0 and c.kd == 0.0
    finally:
        for b in buses:
            b.shutdown()


def test_sim_applies_mit_law() -> None:
    ch = f"test_can_mit_{next(_ch)}"
    a, b = (can.Bus(interface="virtual", channel=ch) for _ in range(2))
    try:
        sim = SimMit(b, [5], AK80)
        a.send(can.Message(arbitration_id=5, is_extended_id=False, data=mit.ENTER_MOTOR_MODE))
        sim.set_feedback(0, 0.5, 1.0)
        a.send(can.Message(arbitration_id=5, is_extended_id=False,
                           data=mit.encode_command(AK80, 1.0, -2.0, 10.0, 0.5, 3.0)))
        sim.process(0)
        c = mit.parse_command(5, mit.encode_command(AK80, 1.0, -2.0, 10.0, 0.5, 3.0), AK80)
        want = c.kp * (c.p_rad - 0.5) + c.kd * (c.v_rad_s - 1.0) + c.t_nm
        assert sim.torque_cmd_nm[0] == pytest.approx(want)
        replies = [a.recv(timeout=0), a.recv(timeout=0)]
        assert all(r is not None and r.arbitration_id == 0 and r.data[0] == 5 for r in replies)
    finally:
        a.shutdown()
        b.shutdown()


def test_bus_off_error_frame_is_a_fault_and_start_clears_it() -> None:
    ch = f"test_can_mit_{next(_ch)}"
    a, b = (can.Bus(interface="virtual", channel=ch) for _ in range(2))
    try:
        d = MitDriver(a, _mit_motors(), CFG.can)
        d.start(0)
        assert d.fault_reason(0) == ""
        b.send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8, data=bytes(8)))   # CAN_ERR_BUSOFF
        d.poll(1)
        assert d.stats.unknown_frames == 0
        assert d.fault_reason(1) == "CAN bus 'can0': bus-off"
        d.start(2)                          # a restart clears the latched fault and the bus-off flag
        assert d.fault_reason(2) == ""
    finally:
        a.shutdown()
        b.shutdown()
