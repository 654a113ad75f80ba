"""Firmware.step against scripted fakes: torque only when AIRBORNE, every fault → zero torque in
the same cycle and a latched FAULT, estimate of δ from the steering encoders, commands."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from drivers.motor import AxisFeedback
from firmware_py.clock import SimClock
from firmware_py.config import Config, parse_config
from firmware_py.control import make_law
from firmware_py.errors import BusError, ConfigError
from firmware_py.firmware import Firmware
from firmware_py.model import body_torque, clamp_axes, j1_kgm2
from firmware_py.state_machine import FaultCode, State
from firmware_py.telemetry import CycleRecord
from tests.raw_samples import raw_samples
from tests.test_firmware_fakes import FakeDriver, FakeImu, G, RaisingLaw, last_torques, make_rig

P_NS = 1_000_000


def airborne(cfg: Config, law_name: str = "bs", **kw: object):  # type: ignore[no-untyped-def]
    cfg = raw_samples(cfg)
    fw, imu, hubs, steer, clock = make_rig(cfg, make_law(law_name, cfg), **kw)
    fw.start()
    fw.arm()
    fw.step()
    assert fw.state is State.ARMED
    fw.launch()
    clock.advance(P_NS)
    fw.step()
    assert fw.state is State.AIRBORNE
    return fw, imu, hubs, steer, clock


def tick(fw: Firmware, clock: SimClock, n: int = 1) -> State:
    for _ in range(n):
        clock.advance(P_NS)
        fw.step()
    return fw.state


def is_zero(t: tuple[float, ...]) -> bool:
    return all(v == 0.0 for v in t)


def sent_at(drv: FakeDriver, t_ns: int) -> list[tuple[float, ...]]:
    return [tq for (t, tq) in drv.sent if t == t_ns]


# ------------------------------------------------------- torque gating ---
def test_zero_torque_in_idle_and_armed_nonzero_only_airborne(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = make_rig(cfg)
    fw.start()
    for _ in range(5):
        fw.step()
        clock.advance(P_NS)
    assert fw.state is State.IDLE and all(is_zero(t) for _, t in hubs.sent + steer.sent)
    fw.arm()
    fw.step()
    assert fw.state is State.ARMED and is_zero(last_torques(hubs))
    fw.launch()
    tick(fw, clock)
    assert fw.state is State.AIRBORNE
    assert not is_zero(last_torques(hubs))
    fw.disarm()
    tick(fw, clock)
    assert fw.state is State.IDLE and is_zero(last_torques(hubs)) and is_zero(last_torques(steer))


def test_airborne_torque_matches_the_pd_law_through_the_allocation(cfg: Config) -> None:
    fw, imu, hubs, steer, clock = airborne(cfg, "pd")
    x = [0.01, -0.02, 0.015]
    w = [0.05, 0.1, -0.2]
    imu.attitude_rad[:] = x
    imu.rates_rad_s[:] = w
    tick(fw, clock)
    # Independent: u = J1 ⊙ (kp e1 + kd ė1), e1 = −x, ė1 = −ẋ, at δ = ±45°.
    d1, d2 = (math.radians(v) for v in cfg.robot.steer_deg)
    j1 = j1_kgm2(cfg.robot, d1, d2)
    u = [j1[i] * (cfg.control.pd.kp * -x[i] + cfg.control.pd.kd * -w[i]) for i in range(3)]
    act = list(last_torques(hubs)) + list(last_torques(steer))
    assert body_torque(d1, d2, act) == pytest.approx(u, rel=1e-9, abs=1e-12)
    assert fw.body_nm == pytest.approx(u, rel=1e-12)


def test_law_sees_the_estimate_with_the_kalman_estimator(cfg: Config) -> None:
    """control.estimator.kind = "kalman": the law gets the filter's state, not the raw sample."""
    assert cfg.control.estimator.kind == "kalman"
    fw, imu, _hubs, _steer, clock = make_rig(cfg, make_law("pd", cfg))
    fw.start()
    fw.arm()
    fw.step()
    fw.launch()
    clock.advance(P_NS)
    fw.step()
    assert fw.state is State.AIRBORNE and fw.estimator is not None
    imu.attitude_rad[:] = [0.01, -0.02, 0.015]      # a step the filter smooths
    tick(fw, clock)
    est = fw.estimator
    d1, d2 = (math.radians(v) for v in cfg.robot.steer_deg)
    j1 = j1_kgm2(cfg.robot, d1, d2)
    u = [j1[i] * (cfg.control.pd.kp * -est.x[i] + cfg.control.pd.kd * -est.xdot[i]) for i in range(3)]
    clamp_axes(u, cfg.robot.body_torque_limit_nm)
    assert fw.body_nm == pytest.approx(u, rel=1e-9)
    assert abs(est.x[1] - imu.attitude_rad[1]) > 1e-4   # not the raw sample


def test_body_torque_is_clamped_to_the_paper_limit(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = airborne(cfg, "bs")   # paper x0 saturates roll and pitch
    tick(fw, clock)
    lim = cfg.robot.body_torque_limit_nm
    assert abs(fw.body_nm[0]) == pytest.approx(lim) and abs(fw.body_nm[1]) == pytest.approx(lim)
    d1, d2 = fw.delta_rad
    act = list(last_torques(hubs)) + list(last_torques(steer))
    got = body_torque(d1, d2, act)
    assert all(abs(v) <= lim * (1 + 1e-9) for v in got)


def test_steering_angles_come_from_the_encoders(cfg: Config) -> None:
    fw, imu, hubs, steer, clock = airborne(cfg, "pd")
    pos = [math.radians(30.0), math.radians(-60.0), math.radians(32.0), math.radians(-58.0)]
    for f, p in zip(steer.feedback, pos, strict=True):
        f.pos_rad = p
    imu.attitude_rad[:] = [0.01, -0.01, 0.0]
    imu.rates_rad_s[:] = [0.0, 0.0, 0.0]
    tick(fw, clock)
    d1, d2 = 0.5 * (pos[0] + pos[2]), 0.5 * (pos[1] + pos[3])
    assert fw.delta_rad == pytest.approx([d1, d2])
    assert tuple(fw.model.j1) == pytest.approx(j1_kgm2(cfg.robot, d1, d2))
    assert fw.allocator.delta_rad == pytest.approx((d1, d2))
    j1 = j1_kgm2(cfg.robot, d1, d2)
    u = [j1[i] * cfg.control.pd.kp * -imu.attitude_rad[i] for i in range(3)]
    act = list(last_torques(hubs)) + list(last_torques(steer))
    assert body_torque(d1, d2, act) == pytest.approx(u, rel=1e-9, abs=1e-12)


def test_tiny_steering_jitter_does_not_resolve_the_model(cfg: Config) -> None:
    fw, _imu, _hubs, steer, clock = airborne(cfg)
    j1_before = list(fw.model.j1)
    steer.feedback[0].pos_rad += 1e-6
    tick(fw, clock)
    assert fw.model.j1 == j1_before


def test_nominal_steering_until_encoders_report(cfg: Config) -> None:
    imu = FakeImu()
    hubs = FakeDriver([m.name for m in cfg.motors_by_role("hub")])
    steer = FakeDriver([m.name for m in cfg.motors_by_role("steer")])
    for f in steer.feedback:
        f.pos_rx_ns = -1       # no encoder estimate yet; pos_rad 0.0 must not be used
    fw = Firmware(cfg, imu, [hubs, steer], SimClock(), make_law("pd", cfg))
    fw.step()
    assert fw.delta_rad == pytest.approx([math.radians(v) for v in cfg.robot.steer_deg])


# -------------------------------------------------------------- faults ---
def _expect_fault_now(fw: Firmware, hubs: FakeDriver, steer: FakeDriver, t_ns: int, code: FaultCode) -> None:
    assert fw.state is State.FAULT
    assert fw.sm.fault_code is code
    # the last frame of this very cycle on every driver is zero torque
    for d in (hubs, steer):
        frames = sent_at(d, t_ns)
        assert frames, "no frame sent in the faulting cycle"
        assert is_zero(frames[-1])


def test_stale_imu_faults_exactly_when_age_exceeds_the_limit(cfg: Config) -> None:
    fw, imu, hubs, steer, clock = airborne(cfg)
    t_last = clock.now_ns()
    imu.deliver = False
    max_age = cfg.imu.max_age_ms * 1e6
    while True:
        tick(fw, clock)
        age = clock.now_ns() - t_last
        if age <= max_age:
            assert fw.state is State.AIRBORNE and not is_zero(last_torques(hubs))
        else:
            break
    _expect_fault_now(fw, hubs, steer, clock.now_ns(), FaultCode.IMU_STALE)
    imu.deliver = True            # the cause goes away: still latched
    assert tick(fw, clock, 5) is State.FAULT and is_zero(last_torques(hubs))
    fw.clear_fault()
    assert tick(fw, clock) is State.IDLE
    assert is_zero(last_torques(hubs))


@pytest.mark.parametrize("what", ["imu_reason", "nan_attitude", "inf_rate", "nan_accel"])
def test_invalid_imu_faults_in_the_same_cycle(cfg: Config, what: str) -> None:
    fw, imu, hubs, steer, clock = airborne(cfg)
    if what == "imu_reason":
        imu.fault = "seq gap burst"
    elif what == "nan_attitude":
        imu.attitude_rad[1] = math.nan
    elif what == "inf_rate":
        imu.rates_rad_s[2] = math.inf
    else:
        imu.accel_m_s2[0] = math.nan
    tick(fw, clock)
    _expect_fault_now(fw, hubs, steer, clock.now_ns(), FaultCode.IMU_INVALID)
    if what == "imu_reason":
        assert fw.sm.fault_reason == "seq gap burst"


def test_accel_stale_while_airborne_faults(cfg: Config) -> None:
    fw, imu, hubs, steer, clock = airborne(cfg)
    imu.deliver_accel = False
    for _ in range(int(cfg.imu.max_age_ms) + 2):
        tick(fw, clock)
    _expect_fault_now(fw, hubs, steer, clock.now_ns(), FaultCode.ACCEL_STALE)


def test_driver_fault_reason_faults_in_the_same_cycle_on_every_driver(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = airborne(cfg)
    steer.fault = "steer2 (node 6): heartbeat lost"
    tick(fw, clock)
    _expect_fault_now(fw, hubs, steer, clock.now_ns(), FaultCode.DRIVER)
    assert sent_at(hubs, clock.now_ns()) == [(0.0,) * 4]   # never a non-zero frame in that cycle
    assert "heartbeat lost" in fw.sm.fault_reason


def test_driver_not_ready_while_airborne_faults(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = airborne(cfg)
    hubs.is_ready = False
    tick(fw, clock)
    _expect_fault_now(fw, hubs, steer, clock.now_ns(), FaultCode.DRIVER_NOT_READY)


def test_send_exception_faults_and_zeroes_the_other_driver_in_the_same_cycle(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = airborne(cfg)
    steer.raise_on_send = BusError("can1: bus-off")
    tick(fw, clock)
    t = clock.now_ns()
    assert fw.state is State.FAULT and fw.sm.fault_code is FaultCode.CAN_SEND
    frames = sent_at(hubs, t)
    assert len(frames) == 2 and not is_zero(frames[0]) and is_zero(frames[1])
    assert "bus-off" in fw.last_send_error and fw.send_failures == 1


def test_failure_reported_after_send_zeroes_in_the_same_cycle(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = airborne(cfg)
    hubs.fault_after_send = "CAN bus 'can0': bus-off"
    tick(fw, clock)
    t = clock.now_ns()
    assert fw.state is State.FAULT and fw.sm.fault_code is FaultCode.CAN_SEND
    assert is_zero(sent_at(steer, t)[-1]) and is_zero(sent_at(hubs, t)[-1])


def test_nonfinite_motor_feedback_faults(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = airborne(cfg)
    hubs.feedback[2].vel_rad_s = math.nan
    tick(fw, clock)
    _expect_fault_now(fw, hubs, steer, clock.now_ns(), FaultCode.FEEDBACK_INVALID)


def test_exception_in_the_law_is_a_fault_not_a_crash(cfg: Config) -> None:
    law = RaisingLaw(make_law("bs", cfg))
    fw, _imu, hubs, steer, clock = make_rig(cfg, law)
    fw.arm()
    fw.step()
    fw.launch()
    tick(fw, clock)
    assert fw.state is State.AIRBORNE and not is_zero(last_torques(hubs))
    law.raise_now = True
    tick(fw, clock)
    _expect_fault_now(fw, hubs, steer, clock.now_ns(), FaultCode.EXCEPTION)
    assert fw.exceptions == 1 and "ZeroDivisionError" in fw.last_exception
    law.raise_now = False
    assert tick(fw, clock, 3) is State.FAULT           # latched, law not called in FAULT
    fw.clear_fault()
    assert tick(fw, clock) is State.IDLE


def test_exception_in_imu_io_is_a_fault_with_zero_frames(cfg: Config) -> None:
    fw, imu, hubs, steer, clock = airborne(cfg)
    imu.raise_on_poll = OSError("socket closed")
    tick(fw, clock)
    _expect_fault_now(fw, hubs, steer, clock.now_ns(), FaultCode.EXCEPTION)


def test_exception_while_a_driver_receives_is_counted_not_a_fault(cfg: Config) -> None:
    fw, _imu, hubs, steer, clock = airborne(cfg)
    steer.raise_on_poll = RuntimeError("undecodable datagram")
    assert tick(fw, clock, 5) is State.AIRBORNE
    assert fw.receive_errors == 5 and fw.exceptions == 0
    assert any(t != 0.0 for t in last_torques(hubs))      # the cycle went on: torque still commanded


def test_clear_is_refused_while_the_cause_remains_and_restarts_faulted_drivers(cfg: Config) -> None:
    fw, _imu, hubs, _steer, clock = airborne(cfg)
    hubs.fault = "hub1: heartbeat lost"
    tick(fw, clock)
    assert fw.state is State.FAULT
    starts = hubs.started
    fw.clear_fault()
    tick(fw, clock)
    assert fw.state is State.FAULT and hubs.started == starts + 1   # restarted, still faulty
    hubs.fault = ""
    assert tick(fw, clock, 3) is State.FAULT                       # no clear request: latched
    fw.clear_fault()
    assert tick(fw, clock) is State.IDLE and fw.sm.fault_code is FaultCode.NONE


def test_arm_is_refused_in_fault_and_waits_for_the_imu(cfg: Config) -> None:
    fw, imu, hubs, _steer, clock = make_rig(cfg)
    imu.deliver = False
    fw.arm()
    assert tick(fw, clock, 10) is State.IDLE     # no IMU sample yet: arm pending, no fault
    imu.deliver = True
    assert tick(fw, clock) is State.ARMED
    hubs.fault = "x"
    assert tick(fw, clock) is State.FAULT
    hubs.fault = ""
    fw.arm()
    assert tick(fw, clock, 3) is State.FAULT


def test_arm_request_from_the_imu_link(cfg: Config) -> None:
    fw, imu, hubs, steer, clock = make_rig(cfg)
    requests = [0, 0, 1, 0, -1, 0]
    imu.take_arm_request = lambda: requests.pop(0) if requests else 0  # type: ignore[attr-defined]
    fw = Firmware(cfg, imu, [hubs, steer], clock, make_law("bs", cfg))
    states = [tick(fw, clock) for _ in range(6)]
    assert states == [State.IDLE, State.IDLE, State.ARMED, State.ARMED, State.IDLE, State.IDLE]


# ------------------------------------------------------ flight phases ---
def test_free_fall_then_impact_end_to_end(cfg: Config) -> None:
    fw, imu, hubs, steer, clock = make_rig(cfg)
    fw.arm()
    assert tick(fw, clock) is State.ARMED
    imu.accel_m_s2[:] = [0.0, 0.0, 0.1 * G]          # below 0.3 g: free fall starts now
    hold = int(cfg.state_machine.freefall_hold_ms)
    states = [tick(fw, clock) for _ in range(hold + 1)]
    assert states[:hold] == [State.ARMED] * hold     # held for 0..hold-1 ms
    assert states[hold] is State.AIRBORNE            # hold ms after the first low sample
    assert not is_zero(last_torques(hubs))
    imu.accel_m_s2[:] = [0.0, 0.0, -5.0 * G]         # impact spike
    assert tick(fw, clock) is State.LANDED
    assert is_zero(last_torques(hubs)) and is_zero(last_torques(steer))


def test_airborne_timeout_lands(raw_cfg: dict) -> None:  # type: ignore[type-arg]
    raw_cfg["state_machine"] = {"airborne_timeout_s": 0.02}
    cfg = parse_config(raw_cfg)
    fw, _imu, _hubs, _steer, clock = airborne(cfg)
    states = [tick(fw, clock) for _ in range(20)]
    assert states[:19] == [State.AIRBORNE] * 19 and states[19] is State.LANDED
    fw.arm()
    assert tick(fw, clock) is State.ARMED             # re-arm after landing


def test_law_state_resets_at_each_takeoff(cfg: Config) -> None:
    fw, _imu, _hubs, _steer, clock = airborne(cfg, "abs")
    tick(fw, clock, 20)
    assert any(v != 0.0 for v in fw.law_state.l_hat)
    fw.disarm()
    tick(fw, clock)
    fw.arm()
    tick(fw, clock)
    fw.launch()
    clock.advance(P_NS)
    fw.law_state.l_hat[0] = 123.0     # poison: must be reset on entering AIRBORNE
    fw.step()
    fresh = airborne(cfg, "abs")[0]     # a first takeoff from the same attitude
    assert fw.state is State.AIRBORNE
    assert fw.law_state.l_hat == pytest.approx(fresh.law_state.l_hat, rel=1e-12)


# --------------------------------------------------------------- wiring ---
def test_actuators_are_routed_to_driver_axes_by_motor_name(cfg: Config) -> None:
    imu = FakeImu()
    # one driver owning hub3, steer1, hub1 in that axis order; another the rest
    a = FakeDriver(["hub3", "steer1", "hub1"])
    b = FakeDriver(["steer4", "hub2", "steer3", "hub4", "steer2"])
    d1, d2 = (math.radians(v) for v in cfg.robot.steer_deg)
    a.feedback[1].pos_rad = d1
    b.feedback[0].pos_rad, b.feedback[2].pos_rad, b.feedback[4].pos_rad = d2, d1, d2
    clock = SimClock()
    fw = Firmware(cfg, imu, [a, b], clock, make_law("pd", cfg))
    fw.arm()
    fw.step()
    fw.launch()
    imu.attitude_rad[:] = [0.01, 0.02, -0.03]
    tick(fw, clock)
    act = fw.actuator_nm
    order = list(fw.names)
    assert last_torques(a) == (act[order.index("hub3")], act[order.index("steer1")], act[order.index("hub1")])
    assert last_torques(b) == tuple(act[order.index(n)] for n in b.names)
    assert act[0] == -act[2] and act[1] == -act[3] and act[4] == act[5] == act[6] == act[7] != 0.0


def test_missing_or_unknown_axes_are_config_errors(cfg: Config) -> None:
    imu = FakeImu()
    hubs = FakeDriver([m.name for m in cfg.motors_by_role("hub")])
    with pytest.raises(ConfigError, match="steer1"):
        Firmware(cfg, imu, [hubs], SimClock(), make_law("pd", cfg))
    with pytest.raises(ConfigError, match="wheel9"):
        Firmware(cfg, imu, [hubs, FakeDriver(["steer1", "steer2", "steer3", "steer4", "wheel9"])],
                 SimClock(), make_law("pd", cfg))
    with pytest.raises(ConfigError, match=r"hub1.*more than one"):
        Firmware(cfg, imu, [hubs, FakeDriver(["hub1", "steer1", "steer2", "steer3", "steer4"])],
                 SimClock(), make_law("pd", cfg))


def test_shutdown_stops_every_driver_even_if_one_raises(cfg: Config) -> None:
    fw, imu, hubs, steer, _clock = airborne(cfg)
    hubs.safe_stop_raises = True
    closed: list[int] = []
    fw.on_shutdown.append(lambda: closed.append(1))
    fw.shutdown()
    fw.shutdown()             # idempotent
    assert hubs.stopped == 1 and steer.stopped == 1 and imu.closed == 1 and closed == [1]
    # the last command before idling was zero torque on both
    assert is_zero(hubs.sent[-2][1]) and is_zero(steer.sent[-2][1])


class ListRecorder:
    def __init__(self) -> None:
        self.records: list[dict[str, object]] = []
        self.closed = False

    def can_frame(self, t_ns: int, bus: str, arbitration_id: int, data: bytes, is_rx: bool) -> None:
        pass

    def mavlink(self, t_ns: int, raw: bytes) -> None:
        pass

    def cycle(self, rec: CycleRecord) -> None:
        self.records.append(rec.as_dict())

    def close(self) -> None:
        self.closed = True


def test_telemetry_records_every_cycle_in_lockstep(cfg: Config) -> None:
    rec = ListRecorder()
    fw, _imu, hubs, _steer, clock = make_rig(cfg, recorder=rec)
    fw.arm()
    fw.step()
    fw.launch()
    tick(fw, clock, 4)
    hubs.fault = "boom"
    tick(fw, clock)
    assert [r["cycle"] for r in rec.records] == list(range(6))
    assert [r["state"] for r in rec.records] == [State.ARMED] + [State.AIRBORNE] * 4 + [State.FAULT]
    assert rec.records[-1]["fault_code"] == FaultCode.DRIVER
    assert rec.records[-1]["actuator_nm"] == [0.0] * 8
    assert rec.records[3]["actuator_nm"][:4] == list(sent_at(hubs, rec.records[3]["t_ns"])[-1])
    assert [r["t_ns"] for r in rec.records] == [0, P_NS, 2 * P_NS, 3 * P_NS, 4 * P_NS, 5 * P_NS]
    fw.shutdown()
    assert rec.closed


def test_telemetry_ring_drops_instead_of_blocking(cfg: Config) -> None:
    small = replace(cfg, loop=replace(cfg.loop, telemetry_ring=16))
    rec = ListRecorder()
    fw, _imu, _hubs, _steer, clock = make_rig(small, recorder=rec, telemetry_thread=True)
    for _ in range(40):       # writer thread never started: ring fills, loop carries on
        tick(fw, clock)
    assert fw.ring.dropped == 40 - 16 and fw.cycle == 40
    fw.shutdown()             # drains what is in the ring
    assert [r["cycle"] for r in rec.records] == list(range(16))


def test_axis_feedback_objects_are_shared_not_copied(cfg: Config) -> None:
    fw, _imu, hubs, steer, _clock = make_rig(cfg)
    assert all(isinstance(f, AxisFeedback) for f in fw._fb)
    assert fw._fb[0] is hubs.feedback[0] and fw._fb[7] is steer.feedback[3]


def test_telemetry_writer_thread_delivers_every_record_in_order(cfg: Config) -> None:
    rec = ListRecorder()
    fw, _imu, _hubs, _steer, clock = make_rig(cfg, recorder=rec, telemetry_thread=True)
    fw.start()                 # starts the writer thread
    for _ in range(500):
        tick(fw, clock)
    fw.shutdown()              # stops it after a final drain
    assert [r["cycle"] for r in rec.records] == list(range(500))
    assert fw.ring.dropped == 0 and rec.closed
