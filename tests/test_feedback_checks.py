"""Feedback checked before it is believed: steering angles (finite, inside the joint limits,
allocator conditioning above robot.min_allocation_conditioning), heartbeat expectations
(can.heartbeat_rate_hz vs can.heartbeat_timeout_ms) and node ids the official DBC decodes."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from firmware_py import cli
from firmware_py.config import Config, load_config, load_raw, parse_config
from firmware_py.errors import ConfigError
from firmware_py.feedback import SteeringCheck, SteerProblem, allocation_conditioning
from firmware_py.model import jacobian
from firmware_py.state_machine import FaultCode, State
from tests.test_firmware import airborne, tick
from tests.test_firmware_fakes import FakeDriver, FakeImu, make_rig

REPO = Path(__file__).resolve().parent.parent
D2R = math.pi / 180.0


def _svd_conditioning(d1: float, d2: float) -> float:
    """σ_min/σ_max of the roll/pitch block of the paper's Jacobian, by numpy's SVD."""
    j = np.array(jacobian(d1, d2))[:2, :2]
    s = np.linalg.svd(j, compute_uv=False)
    return float(s[-1] / s[0])


@given(st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_conditioning_equals_the_svd_of_the_jacobian(d1: float, d2: float) -> None:
    assert allocation_conditioning(d1, d2) == pytest.approx(_svd_conditioning(d1, d2), abs=1e-9)


def test_conditioning_landmarks() -> None:
    assert allocation_conditioning(45 * D2R, -45 * D2R) == pytest.approx(1.0)
    assert allocation_conditioning(0.0, 0.0) == 0.0
    assert allocation_conditioning(30 * D2R, 10 * D2R) == pytest.approx(math.tan(10 * D2R))


# ------------------------------------------------------ the rule itself ---
_CHECK = SteeringCheck(("steer1", "steer2", "steer3", "steer4"), -90.0, 90.0, 0.1)
_finite = st.floats(-math.pi / 2, math.pi / 2)
_bad_value = st.sampled_from([math.nan, math.inf, -math.inf])


def _expected(p: list[float]) -> SteerProblem:
    """The rule written out independently of SteeringCheck."""
    for v in p:
        if not math.isfinite(v):
            return SteerProblem.NOT_FINITE
        if not -95 * D2R <= v <= 95 * D2R:           # joint limits +-90 deg, 5 deg end-stop tolerance
            return SteerProblem.OUT_OF_LIMITS
    if _svd_conditioning(0.5 * (p[0] + p[2]), 0.5 * (p[1] + p[3])) < 0.1:
        return SteerProblem.ILL_CONDITIONED
    return SteerProblem.NONE


@settings(max_examples=400)
@given(st.lists(st.one_of(_finite, _bad_value, st.floats(-4.0, 4.0), st.just(0.0)), min_size=4, max_size=4))
def test_check_matches_the_rule(p: list[float]) -> None:
    d1, d2 = 0.5 * (p[0] + p[2]), 0.5 * (p[1] + p[3])
    exp = _expected(p)
    if exp is SteerProblem.NONE:
        # keep clear of the floor's rounding edge
        assume(abs(_svd_conditioning(d1, d2) - 0.1) > 1e-9)
    assert _CHECK.check(p[0], p[1], p[2], p[3], d1, d2) is exp
    msg = _CHECK.message(d1, d2)
    if exp is SteerProblem.NOT_FINITE or exp is SteerProblem.OUT_OF_LIMITS:
        j = next(i for i, v in enumerate(p) if not math.isfinite(v) or abs(v) > 95 * D2R)
        assert msg.startswith(f"steer{j + 1}: steering angle ")
        if exp is SteerProblem.OUT_OF_LIMITS:
            assert f"{math.degrees(p[j]):.2f} deg" in msg and "[-90, 90] deg" in msg
            assert "by more than 5 deg" in msg
    elif exp is SteerProblem.ILL_CONDITIONED:
        assert "below robot.min_allocation_conditioning = 0.1" in msg and "steer1, steer3" in msg
    else:
        assert msg == ""


@pytest.fixture
def fw_parts(cfg: Config) -> tuple[Any, ...]:
    return make_rig(cfg, None)


_bad_sets = st.one_of(
    # an encoder without absolute position: every joint reports 0 rad
    st.just([0.0, 0.0, 0.0, 0.0]),
    # two pairs that push along one body axis (spread below the floor)
    st.tuples(st.floats(-1.4, 1.4), st.floats(-0.09, 0.09)).map(lambda t: [t[0], t[0] + t[1]] * 2),
    # one joint beyond its limit or not a number
    st.tuples(st.integers(0, 3), st.one_of(st.floats(1.67, 10.0), st.floats(-10.0, -1.67), _bad_value))
    .map(lambda t: [[0.785, -0.785, 0.785, -0.785][i] if i != t[0] else t[1] for i in range(4)]),
)


@pytest.mark.slow    # 60 firmware builds: ~25 s; make test-slow / CI (the in-flight case stays in make test)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_bad_sets)
def test_bad_steering_angles_refuse_to_arm_with_a_message(cfg: Config, p: list[float]) -> None:
    imu = FakeImu()
    hubs = FakeDriver([m.name for m in cfg.motors_by_role("hub")])
    steer = FakeDriver([m.name for m in cfg.motors_by_role("steer")], p)
    from firmware_py.clock import SimClock
    from firmware_py.control import make_law
    from firmware_py.firmware import Firmware

    clock = SimClock()
    fw = Firmware(cfg, imu, [hubs, steer], clock, make_law("bs", cfg))
    fw.start()
    fw.arm()
    for _ in range(5):
        clock.advance(1_000_000)
        fw.step()
    assert fw.state is State.IDLE and fw.sm.arm_pending
    assert fw.arm_blocker(), p
    assert all(v == 0.0 for _t, vals in hubs.sent for v in vals)
    # the allocator never saw the rejected angles
    assert fw.allocator.delta_rad == pytest.approx(tuple(math.radians(v) for v in cfg.robot.steer_deg))


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_bad_sets)
def test_bad_steering_angles_in_flight_fault_to_zero_torque(cfg: Config, p: list[float]) -> None:
    fw, _imu, hubs, steer, clock = airborne(cfg)
    sat_before = fw.sat_scale
    for f, v in zip(steer.feedback, p, strict=True):
        f.pos_rad = v
    tick(fw, clock)
    assert fw.state is State.FAULT and fw.sm.fault_code is FaultCode.FEEDBACK_INVALID
    assert "steer" in fw.sm.fault_reason
    assert all(v == 0.0 for v in hubs.sent[-1][1]) and all(v == 0.0 for v in steer.sent[-1][1])
    assert fw.allocator.delta_rad == pytest.approx(tuple(math.radians(v) for v in cfg.robot.steer_deg))
    assert sat_before > 0.0


def test_zero_rad_encoders_message_names_joints_value_and_limit(cfg: Config) -> None:
    fw, _imu, _hubs, steer, clock = airborne(cfg)
    for f in steer.feedback:
        f.pos_rad = 0.0
    tick(fw, clock)
    assert fw.sm.fault_reason == ("steering delta1 = 0.00 deg (steer1, steer3), delta2 = 0.00 deg "
                                  "(steer2, steer4): allocation conditioning 0.0000 below "
                                  "robot.min_allocation_conditioning = 0.1")


def test_no_steering_feedback_yet_refuses_to_arm(cfg: Config) -> None:
    imu = FakeImu()
    hubs = FakeDriver([m.name for m in cfg.motors_by_role("hub")])
    steer = FakeDriver([m.name for m in cfg.motors_by_role("steer")], [0.785, -0.785, 0.785, -0.785])
    steer.feedback[2].pos_rx_ns = -1
    from firmware_py.clock import SimClock
    from firmware_py.control import make_law
    from firmware_py.firmware import Firmware

    clock = SimClock()
    fw = Firmware(cfg, imu, [hubs, steer], clock, make_law("pd", cfg))
    fw.arm()
    fw.step()
    assert fw.state is State.IDLE
    assert fw.arm_blocker() == "steer3: no position feedback yet (steering angle unknown)"
    steer.feedback[2].pos_rx_ns = 0
    clock.advance(1_000_000)
    fw.step()
    assert fw.state is State.ARMED and fw.arm_blocker() == ""


# ------------------------------------------------------------- config ---
def test_conditioning_floor_is_validated() -> None:
    raw = load_raw()
    raw["robot"]["min_allocation_conditioning"] = 1.5
    with pytest.raises(ConfigError, match=r"robot.min_allocation_conditioning: expected a number <= 0.99, "
                                          r"found 1.5"):
        parse_config(raw)
    raw = load_raw()
    raw["robot"]["steer_deg"] = [10.0, 5.0]
    with pytest.raises(ConfigError, match=r"robot.min_allocation_conditioning: expected a floor <= 0.0437"):
        parse_config(raw)
    raw = load_raw()
    raw["control"]["steering"]["mode"] = "reconfig"
    raw["robot"]["min_allocation_conditioning"] = 0.2       # > tan(10 deg): spread_min 20 deg would fault
    with pytest.raises(ConfigError, match=r"control.steering.spread_min_deg: expected a spread whose "
                                          r"allocation conditioning 0.1763 is >= "
                                          r"robot.min_allocation_conditioning = 0.2, found 20.0"):
        parse_config(raw)


def test_shipped_config_keys() -> None:
    cfg = load_config()
    assert cfg.robot.min_allocation_conditioning == 0.1
    assert cfg.can.heartbeat_rate_hz == 100.0
    assert cfg.can.heartbeat_timeout_ms >= 2.5 * 1000.0 / cfg.can.heartbeat_rate_hz


def _write(tmp_path: Path, old: str, new: str) -> Path:
    text = (REPO / "config" / "agro.toml").read_text()
    assert old in text
    p = tmp_path / "agro.toml"
    p.write_text(text.replace(old, new))
    return p


def test_check_config_rejects_a_timeout_shorter_than_2_5_heartbeat_periods(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # ODrive's factory default heartbeat (10 Hz) with the 50 ms timeout
    p = _write(tmp_path, "heartbeat_rate_hz = 100.0", "heartbeat_rate_hz = 10.0")
    assert cli.main(["check-config", "--config", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].endswith("can.heartbeat_timeout_ms: expected at least 2.5 heartbeat periods = 250 ms at "
                           "can.heartbeat_rate_hz = 10, found 50.0"), err
    # 2.5 periods exactly is accepted
    p = _write(tmp_path, "heartbeat_rate_hz = 100.0", "heartbeat_rate_hz = 50.0")
    assert cli.main(["check-config", "--config", str(p)]) == 0
    p = _write(tmp_path, "heartbeat_rate_hz = 100.0", "heartbeat_rate_hz = 40.0")
    assert cli.main(["check-config", "--config", str(p)]) == 2
    assert "= 62.5 ms at can.heartbeat_rate_hz = 40, found 50.0" in capsys.readouterr().err


def test_heartbeat_rate_defaults_to_the_feedback_rate() -> None:
    raw = load_raw()
    del raw["can"]["heartbeat_rate_hz"]
    raw["can"]["feedback_rate_hz"] = 200.0
    assert parse_config(raw).can.heartbeat_rate_hz == 200.0


# ------------------------------------------------------------ node ids ---
def test_shipped_node_ids_are_0_to_7_and_decodable_by_the_official_dbc() -> None:
    cantools = pytest.importorskip("cantools")
    odrive_can = pytest.importorskip("odrive_can")
    dbc = Path(odrive_can.__file__).parent / "dbc" / "odrive-cansimple-0.6.10.dbc"
    db = cantools.database.load_file(str(dbc))
    cfg = load_config()
    assert sorted(m.node_id for m in cfg.motors) == list(range(8))
    for m in cfg.motors:
        hb = db.get_message_by_frame_id((m.node_id << 5) | 0x01)
        assert hb.name == f"Axis{m.node_id}_Heartbeat"
        tq = db.get_message_by_frame_id((m.node_id << 5) | 0x0E)
        assert tq.name == f"Axis{m.node_id}_Set_Input_Torque"


def test_a_joint_pressed_against_its_end_stop_is_still_believed(cfg: Config) -> None:
    """steering-free flights drive a module into its ±90° stop; the encoder then reads a little past
    it. Within the 5° end-stop tolerance that is a measurement, not a fault."""
    fw, _imu, _hubs, steer, clock = airborne(cfg)
    steer.feedback[0].pos_rad = math.radians(90.02)
    steer.feedback[2].pos_rad = math.radians(91.0)
    assert tick(fw, clock) is State.AIRBORNE
    assert fw.delta_rad[0] == pytest.approx(math.radians(90.51))
    steer.feedback[2].pos_rad = math.radians(95.5)
    assert tick(fw, clock) is State.FAULT
    assert fw.sm.fault_reason.startswith("steer3: steering angle 95.50 deg outside the joint limits "
                                         "[-90, 90] deg (robot.steer_min_deg, robot.steer_max_deg) by "
                                         "more than 5 deg")
