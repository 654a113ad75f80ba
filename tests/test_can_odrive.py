"""OdriveDriver against SimOdrive on a python-can ``virtual`` bus, in lockstep (simulated clock)."""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct
from collections.abc import Iterator, Sequence

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import cansimple as cs
from drivers.odrive import OdriveDriver, float32_floor
from firmware_py.config import CanConfig, MotorConfig, load_config
from firmware_py.errors import ConfigError
from hil.robot.odrive_sim import SimOdrive
from tests.bus_helpers import drain

CFG = load_config()
MS = 1_000_000
_channel = itertools.count()


def _motors(**changes: object) -> list[MotorConfig]:
    return [dataclasses.replace(m, **changes) for m in CFG.motors if m.bus == "can0"]  # type: ignore[arg-type]


class Rig:
    """Driver + simulator + a sniffer on one private virtual channel."""

    def __init__(self, motors: Sequence[MotorConfig], can_cfg: CanConfig = CFG.can,
                 watchdog_ms: float = 100.0) -> None:
        ch = f"test_can_odrive_{next(_channel)}"
        self.buses = [can.Bus(interface="virtual", channel=ch) for _ in range(3)]
        self.driver = OdriveDriver(self.buses[0], motors, can_cfg)
        self.sim = SimOdrive(self.buses[1], [m.node_id for m in motors], watchdog_ms=watchdog_ms,
                             heartbeat_rate_hz=can_cfg.feedback_rate_hz,
                             encoder_rate_hz=can_cfg.feedback_rate_hz)
        self.sniffer = self.buses[2]
        self.now_ns = 0

    def step(self, torques: Sequence[float], n: int = 1) -> None:
        for _ in range(n):
            self.driver.poll(self.now_ns)
            self.driver.send_torques(torques, self.now_ns)
            self.sim.process(self.now_ns)
            self.now_ns += MS

    def start(self, max_ms: int = 100) -> None:
        self.driver.start(self.now_ns)
        zeros = [0.0] * len(self.driver.names)
        for _ in range(max_ms):
            self.step(zeros)
            if self.driver.ready:
                return
        raise AssertionError(f"not ready after {max_ms} ms: {self.driver.fault_reason(self.now_ns)}")

    def sniffed(self) -> list[can.Message]:
        out = []
        while (m := self.sniffer.recv(timeout=0)) is not None:
            out.append(m)
        return out

    def close(self) -> None:
        for b in self.buses:
            b.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig(_motors())
    yield r
    r.close()


def test_startup_reaches_ready_with_torque_passthrough_closed_loop(rig: Rig) -> None:
    assert not rig.driver.ready
    rig.start()
    assert rig.driver.fault_reason(rig.now_ns) == ""
    for ax in rig.sim.axes:
        assert ax.axis_state == cs.AxisState.CLOSED_LOOP_CONTROL
        assert ax.control_mode == cs.ControlMode.TORQUE_CONTROL
        assert ax.input_mode == cs.InputMode.PASSTHROUGH
    assert all(fb.axis_state == 8 for fb in rig.driver.feedback)
    frames = rig.sniffed()
    ids = {m.arbitration_id for m in frames}
    for m in _motors():
        for cmd in (cs.Cmd.CLEAR_ERRORS, cs.Cmd.SET_CONTROLLER_MODE, cs.Cmd.SET_AXIS_STATE, cs.Cmd.HEARTBEAT):
            assert (m.node_id << 5 | cmd) in ids


def test_startup_not_ready_and_faults_when_nodes_silent() -> None:
    r = Rig(_motors())
    try:
        r.sim.stop_heartbeat(2)
        r.driver.start(0)
        r.step([0.0] * 4, 60)
        assert not r.driver.ready
        assert "hub3 (node 2): no heartbeat within 50 ms" in r.driver.fault_reason(r.now_ns)
    finally:
        r.close()


def test_startup_clears_a_standing_error() -> None:
    r = Rig(_motors())
    try:
        r.sim.inject_error(0, int(cs.AxisError.BAD_CONFIG))
        r.driver.start(0)
        r.step([0.0] * 4, 30)      # Clear_Errors precedes Set_Axis_State: closed loop follows
        assert r.driver.ready
        assert r.sim.axes[0].axis_error == 0
    finally:
        r.close()


def test_startup_resends_requests_to_a_node_that_booted_late() -> None:
    r = Rig(_motors())
    try:
        r.driver.start(0)
        for _ in range(150):       # node powered up late: it never saw the first requests
            r.driver.poll(r.now_ns)
            r.driver.send_torques([0.0] * 4, r.now_ns)
            while r.sim.bus.recv(timeout=0) is not None:
                pass
            r.now_ns += MS
        assert not r.driver.ready
        r.step([0.0] * 4, 40)
        assert not r.driver.ready  # nothing resent yet (retry period 200 ms)
        r.step([0.0] * 4, 40)
        assert r.driver.ready
        assert r.driver.fault_reason(r.now_ns) == ""
    finally:
        r.close()


def test_torque_round_trip_with_sign_and_gear() -> None:
    motors = _motors()
    motors[0] = dataclasses.replace(motors[0], sign=-1, gear_ratio=2.0, torque_limit_nm=10.0)
    motors[1] = dataclasses.replace(motors[1], gear_ratio=4.0, torque_limit_nm=40.0)
    r = Rig(motors)
    try:
        r.start()
        r.step([3.0, 8.0, -5.0, 1e9], 2)
        # motor torque = sign * output / gear, clamped to limit / gear
        assert r.sim.torque_cmd_nm == pytest.approx([-1.5, 2.0, -5.0, float32_floor(22.735)], abs=0, rel=1e-7)
        assert r.sim.torque_cmd_nm[3] <= 22.735
        r.step([1e9, -1e9, math.nan, -math.inf], 2)
        assert r.sim.torque_cmd_nm[0] == pytest.approx(-5.0)          # 10 / 2, sign -1
        assert r.sim.torque_cmd_nm[1] == pytest.approx(-10.0)         # 40 / 4
        assert r.sim.torque_cmd_nm[2] == 0.0                          # NaN -> 0
        assert r.sim.torque_cmd_nm[3] == pytest.approx(-22.735, rel=1e-7)
        # feedback: output rad = sign * 2π * turns / gear
        r.sim.set_feedback(0, 1.0, 3.0)
        r.sim.set_feedback(1, 2.0, -4.0)
        r.step([0.0] * 4, 12)
        fb = r.driver.feedback
        assert fb[0].pos_rad == pytest.approx(-math.pi)
        assert fb[0].vel_rad_s == pytest.approx(-3.0 * math.pi)
        assert fb[1].pos_rad == pytest.approx(math.pi)
        assert fb[1].vel_rad_s == pytest.approx(-2.0 * math.pi)
        assert fb[1].vel_rx_ns > 0
    finally:
        r.close()


def test_heartbeat_loss_is_a_fault_naming_the_motor(rig: Rig) -> None:
    rig.start()
    rig.step([1.0] * 4, 20)
    assert rig.driver.fault_reason(rig.now_ns) == ""
    rig.sim.stop_heartbeat(1)
    rig.step([1.0] * 4, 40)
    assert rig.driver.fault_reason(rig.now_ns) == ""     # 10 ms heartbeat period, 50 ms timeout
    rig.step([1.0] * 4, 30)
    reason = rig.driver.fault_reason(rig.now_ns)
    assert reason.startswith("hub2 (node 1): heartbeat lost")
    assert "timeout 50 ms" in reason
    rig.sim.stop_heartbeat(1, stopped=False)
    rig.step([1.0] * 4, 20)
    assert rig.driver.fault_reason(rig.now_ns) == reason     # latched until start()
    assert not rig.driver.ready


def test_axis_error_is_a_fault_with_names_and_disarm_reason(rig: Rig) -> None:
    rig.start()
    rig.sim.inject_error(3, int(cs.AxisError.DRV_FAULT))
    assert rig.sim.torque_cmd_nm[3] == 0.0
    rig.step([1.0] * 4, 30)
    reason = rig.driver.fault_reason(rig.now_ns)
    assert reason.startswith("hub4 (node 3): axis error 0x00000020 (DRV_FAULT)")
    assert "disarm reason DRV_FAULT" in reason     # from the Get_Error reply to the driver's RTR
    assert rig.driver.disarm_reason[3] == 0x20


def test_watchdog_drops_axis_and_driver_sees_it() -> None:
    r = Rig(_motors(), watchdog_ms=20.0)
    try:
        r.start()
        for _ in range(40):                                # driver stops sending setpoints
            r.driver.poll(r.now_ns)
            r.sim.process(r.now_ns)
            r.now_ns += MS
        assert all(ax.axis_state == cs.AxisState.IDLE for ax in r.sim.axes)
        assert all(ax.axis_error & cs.AxisError.WATCHDOG_TIMER_EXPIRED for ax in r.sim.axes)
        assert r.sim.torque_cmd_nm == [0.0] * 4
        assert "WATCHDOG_TIMER_EXPIRED" in r.driver.fault_reason(r.now_ns)
    finally:
        r.close()


def test_left_closed_loop_is_a_fault(rig: Rig) -> None:
    rig.start()
    rig.buses[2].send(can.Message(arbitration_id=(2 << 5) | cs.Cmd.SET_AXIS_STATE, is_extended_id=False,
                                  data=cs.encode_axis_state(cs.AxisState.IDLE)))
    rig.step([0.5] * 4, 15)
    assert rig.driver.fault_reason(rig.now_ns) == "hub3 (node 2): left closed loop, axis state IDLE"


def test_safe_stop_leaves_every_axis_idle_with_zero_torque(rig: Rig) -> None:
    rig.start()
    rig.step([5.0, -5.0, 5.0, -5.0], 5)
    assert rig.sim.torque_cmd_nm == pytest.approx([5.0, -5.0, 5.0, -5.0])
    rig.sniffed()
    rig.driver.safe_stop()
    rig.sim.process(rig.now_ns)
    assert all(ax.axis_state == cs.AxisState.IDLE for ax in rig.sim.axes)
    assert rig.sim.torque_cmd_nm == [0.0] * 4
    frames = rig.sniffed()
    torques = [struct.unpack_from("<f", m.data)[0] for m in frames if m.arbitration_id & 0x1F == 0x0E]
    assert torques == [0.0] * 4
    states = [m for m in frames if m.arbitration_id & 0x1F == cs.Cmd.SET_AXIS_STATE]
    assert [cs.parse_axis_state(m.arbitration_id, m.data) for m in states] == [1] * 4
    rig.step([5.0] * 4, 3)                       # after safe_stop, torque requests are forced to 0
    assert all(struct.unpack_from("<f", m.data)[0] == 0.0 for m in rig.sniffed()
               if m.arbitration_id & 0x1F == 0x0E)


class _FailingBus(can.BusABC):
    """A bus whose send fails like a bus-off SocketCAN interface (ENOBUFS/CanOperationError)."""

    def __init__(self) -> None:
        super().__init__(channel="failing")
        self.fail = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail:
            raise can.CanOperationError("Failed to transmit: No buffer space available [Error Code 105]")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


def test_send_failure_is_a_fault_and_safe_stop_never_raises() -> None:
    bus = _FailingBus()
    d = OdriveDriver(bus, _motors(), CFG.can)
    d.start(0)
    d.send_torques([1.0] * 4, 0)
    assert d.fault_reason(0) == ""
    bus.fail = True
    d.send_torques([1.0] * 4, MS)
    reason = d.fault_reason(MS)
    assert reason.startswith("hub1: CAN send on bus 'can0' failed: CanOperationError")
    assert d.stats.send_failures == 4
    d.safe_stop()                       # must not raise
    assert d.torque_cmd_nm == [0.0] * 4
    bus.shutdown()


def test_bus_off_error_frame_is_a_fault(rig: Rig) -> None:
    rig.start()
    rig.buses[2].send(can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8, data=bytes(8)))
    rig.step([0.0] * 4)
    assert rig.driver.fault_reason(rig.now_ns) == "CAN bus 'can0': bus-off"


def test_unknown_and_garbage_frames_are_counted_not_fatal(rig: Rig) -> None:
    rig.start()
    inj = rig.buses[2]
    inj.send(can.Message(arbitration_id=(40 << 5) | 1, is_extended_id=False, data=bytes(8)))   # foreign node
    inj.send(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=bytes(8)))        # extended id
    inj.send(can.Message(arbitration_id=(1 << 5) | 0x15, is_extended_id=False, data=bytes(8)))  # temperature
    inj.send(can.Message(arbitration_id=(1 << 5) | 1, is_extended_id=False, data=b"\x01"))      # short hb
    inj.send(can.Message(arbitration_id=(2 << 5) | 9, is_extended_id=False,
                         data=struct.pack("<f", 1.0)))                                     # short estimate
    rig.step([0.0] * 4)
    assert rig.driver.stats.unknown_frames == 3
    assert rig.driver.stats.garbage_frames == 2
    assert "Get_Encoder_Estimates" in rig.driver.stats.last_protocol_error
    assert rig.driver.fault_reason(rig.now_ns) == ""
    assert rig.driver.feedback[1].pos_rad == 0.0            # the short frame never reached feedback
    # (a well-formed NaN estimate is a fault, not garbage: tests/test_feedback_freshness.py)


def test_rejects_wrong_protocol_and_duplicate_nodes() -> None:
    bus = _FailingBus()
    with pytest.raises(ConfigError, match="motor 'hub1': protocol 'mit' is not 'odrive'"):
        OdriveDriver(bus, _motors(protocol="mit"), CFG.can)
    with pytest.raises(ConfigError, match="duplicate node ids"):
        OdriveDriver(bus, _motors(node_id=3), CFG.can)
    bus.shutdown()


def test_float32_floor_never_rounds_up() -> None:
    for x in (22.735, 8.0381, 0.1, 1.0, 3.3333333333):
        f = float32_floor(x)
        assert f <= x
        assert struct.unpack("<f", struct.pack("<f", f))[0] == f
        assert x - f < 4e-7 * x


_torque = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -0.0, 22.735, -8.0381]))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(_torque, min_size=4, max_size=4), min_size=1, max_size=6),
       st.sampled_from([1.0, 2.0, 0.3, 7.0]), st.sampled_from([1, -1]))
def test_no_torque_frame_ever_exceeds_the_motor_limit(batches: list[list[float]], gear: float,
                                                      sign: int) -> None:
    motors = _motors(gear_ratio=gear, sign=sign)
    r = Rig(motors)
    try:
        r.driver.start(0)
        for torques in batches:
            r.step(torques)
        frames = [m for m in r.sniffed() if m.arbitration_id & 0x1F == cs.Cmd.SET_INPUT_TORQUE]
        assert len(frames) >= 4 * len(batches)
        by_node = {m.node_id: m for m in motors}
        for f in frames:
            t = struct.unpack_from("<f", f.data)[0]
            limit_motor_nm = by_node[f.arbitration_id >> 5].torque_limit_nm / gear
            assert math.isfinite(t)
            assert abs(t) <= limit_motor_nm
    finally:
        r.close()


# ------------------------------------------------------------- SimOdrive alone ---
def _sim_rig(rate_hz: float = 100.0) -> tuple[SimOdrive, can.BusABC, can.BusABC]:
    ch = f"test_can_odrive_{next(_channel)}"
    host = can.Bus(interface="virtual", channel=ch)
    sim_bus = can.Bus(interface="virtual", channel=ch)
    return SimOdrive(sim_bus, [3, 7], heartbeat_rate_hz=rate_hz, encoder_rate_hz=2 * rate_hz), host, sim_bus



def test_sim_periodic_frames_follow_the_callers_clock() -> None:
    sim, host, sim_bus = _sim_rig(100.0)
    try:
        for k in range(1000):                    # 1 s in 1 ms steps
            sim.process(k * MS)
        frames = drain(host)
        for node in (3, 7):
            assert sum(m.arbitration_id == (node << 5 | 1) for m in frames) == 100
            assert sum(m.arbitration_id == (node << 5 | 9) for m in frames) == 200
        sim.process(5000 * MS)                   # a long gap: one frame each, not a burst
        assert len(drain(host)) == 4
        hb = next(m for m in frames if m.arbitration_id == (3 << 5 | 1))
        assert cs.parse_heartbeat(hb.arbitration_id, hb.data) == cs.Heartbeat(0, 1, 0, True)
    finally:
        host.shutdown()
        sim_bus.shutdown()


def test_sim_refuses_closed_loop_with_error_and_answers_get_error() -> None:
    sim, host, sim_bus = _sim_rig()
    try:
        sim.inject_error(0, int(cs.AxisError.DC_BUS_UNDER_VOLTAGE))
        host.send(can.Message(arbitration_id=3 << 5 | 7, is_extended_id=False, data=cs.encode_axis_state(8)))
        host.send(can.Message(arbitration_id=3 << 5 | 3, is_extended_id=False, is_remote_frame=True, dlc=8))
        sim.process(0)
        assert sim.axes[0].axis_state == cs.AxisState.IDLE
        assert sim.axes[0].procedure_result == cs.ProcedureResult.DISARMED
        reply = next(m for m in drain(host) if m.arbitration_id == (3 << 5 | 3))
        assert cs.parse_get_error(reply.arbitration_id, reply.data) == (0x200, 0)   # was idle: no disarm
        host.send(can.Message(arbitration_id=3 << 5 | 0x18, is_extended_id=False, data=b"\x00"))
        host.send(can.Message(arbitration_id=3 << 5 | 7, is_extended_id=False, data=cs.encode_axis_state(8)))
        host.send(can.Message(arbitration_id=3 << 5 | 0x0E, is_extended_id=False,
                              data=cs.encode_input_torque(2.5)))
        sim.process(MS)
        assert sim.axes[0].axis_state == cs.AxisState.CLOSED_LOOP_CONTROL
        assert sim.torque_cmd_nm == [0.0, 0.0]   # still POSITION_CONTROL (ODrive's default mode)
        host.send(can.Message(arbitration_id=3 << 5 | 0x0B, is_extended_id=False,
                              data=cs.encode_controller_mode(1, 1)))
        host.send(can.Message(arbitration_id=3 << 5 | 0x0E, is_extended_id=False,
                              data=cs.encode_input_torque(2.5)))
        host.send(can.Message(arbitration_id=3 << 5 | 0x0E, is_extended_id=False, data=b"\x01"))  # garbage
        sim.process(2 * MS)
        assert sim.torque_cmd_nm == [2.5, 0.0]
        assert sim.rx_garbage == 1 and "Set_Input_Torque frame 0x06E" in sim.last_error
        host.send(can.Message(arbitration_id=3 << 5 | 0x02, is_extended_id=False, data=b""))       # Estop
        sim.process(3 * MS)
        assert sim.torque_cmd_nm == [0.0, 0.0]
        assert sim.axes[0].axis_error & cs.AxisError.ESTOP_REQUESTED
        assert sim.axes[0].disarm_reason == cs.AxisError.ESTOP_REQUESTED
    finally:
        host.shutdown()
        sim_bus.shutdown()
