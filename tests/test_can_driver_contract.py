"""The MotorDriver contract, run against both protocols with their simulated peers:
OdriveDriver + SimOdrive (CANSimple) and MitDriver + SimMit (CubeMars MIT mode), each on
python-can's in-process ``virtual`` bus and (marked ``socketcan``) on real SocketCAN sockets
on vcan0, driver and simulator each with its own socket."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterator

import can
import pytest

from drivers.mit import MitDriver
from drivers.motor import MotorDriver
from drivers.odrive import OdriveDriver
from firmware_py.config import load_config
from hil.robot.mit_sim import SimMit
from hil.robot.odrive_sim import SimOdrive
from tests.socketcan_env import Barrier

CFG = load_config()
MS = 1_000_000
_ch = itertools.count()


class Harness:
    def __init__(self, protocol: str, backend: str = "virtual") -> None:
        self.barrier: Barrier | None = None
        if backend == "socketcan":
            self.buses = [can.Bus(interface="socketcan", channel="vcan0") for _ in range(2)]
            self.barrier = Barrier("vcan0")       # delivery is not synchronous with send on SocketCAN
        else:
            ch = f"test_can_contract_{next(_ch)}"
            self.buses = [can.Bus(interface="virtual", channel=ch) for _ in range(2)]
        motors = [m for m in CFG.motors if m.bus == "can0"]
        motors[0] = dataclasses.replace(motors[0], sign=-1, gear_ratio=2.0, torque_limit_nm=12.0)
        self.protocol = protocol
        self.driver: MotorDriver
        if protocol == "odrive":
            self.driver = OdriveDriver(self.buses[0], motors, CFG.can)
            self.sim_o = SimOdrive(self.buses[1], [m.node_id for m in motors])
        else:
            # AK motor ids 1..4: id 0 is the MIT master (reply) id
            motors = [dataclasses.replace(m, protocol="mit", node_id=m.node_id + 1) for m in motors]
            self.driver = MitDriver(self.buses[0], motors, CFG.can)
            self.sim_m = SimMit(self.buses[1], [m.node_id for m in motors])
        self.now_ns = 0

    # simulator-side views, same meaning for both protocols
    def process(self) -> None:
        if self.barrier is not None:
            self.barrier.wait()                   # the simulator sees all the driver sent ...
        (self.sim_o if self.protocol == "odrive" else self.sim_m).process(self.now_ns)
        if self.barrier is not None:
            self.barrier.wait()                   # ... and the driver all the simulator replied

    def torque(self) -> list[float]:
        return list((self.sim_o if self.protocol == "odrive" else self.sim_m).torque_cmd_nm)

    def silence(self, i: int) -> None:
        if self.protocol == "odrive":
            self.sim_o.stop_heartbeat(i)
        else:
            self.sim_m.stop_replies(i)

    def stop_feedback(self, i: int) -> None:
        """Axis i's position/velocity stop arriving (ODrive: encoder estimates stop, heartbeats go on;
        MIT: the reply is the only feedback frame, so the replies stop)."""
        if self.protocol == "odrive":
            self.sim_o.stop_encoder(i)
        else:
            self.sim_m.stop_replies(i)

    def inject_error(self, i: int) -> None:
        (self.sim_o if self.protocol == "odrive" else self.sim_m).inject_error(i)

    def all_idle(self) -> bool:
        if self.protocol == "odrive":
            return all(ax.axis_state == 1 for ax in self.sim_o.axes)
        return not any(self.sim_m.motor_mode)

    def set_feedback_turns(self, i: int, turns: float) -> None:
        if self.protocol == "odrive":
            self.sim_o.set_feedback(i, turns, 0.0)
        else:
            self.sim_m.set_feedback(i, turns * 2 * math.pi, 0.0)

    def step(self, torques: list[float], n: int = 1) -> None:
        for _ in range(n):
            self.driver.poll(self.now_ns)
            self.driver.send_torques(torques, self.now_ns)
            self.process()
            self.now_ns += MS

    def start(self) -> None:
        self.driver.start(self.now_ns)
        for _ in range(100):
            self.step([0.0] * 4)
            if self.driver.ready:
                return
        raise AssertionError(self.driver.fault_reason(self.now_ns))


@pytest.fixture(params=[
    "odrive", "mit",
    pytest.param("odrive-socketcan", marks=pytest.mark.socketcan),
    pytest.param("mit-socketcan", marks=pytest.mark.socketcan),
])
def h(request: pytest.FixtureRequest) -> Iterator[Harness]:
    protocol, _sep, backend = str(request.param).partition("-")
    harness = Harness(protocol, backend or "virtual")
    yield harness
    for b in harness.buses:
        b.shutdown()
    if harness.barrier is not None:
        harness.barrier.close()


def _tol(h: Harness) -> float:
    return 1e-5 if h.protocol == "odrive" else 36 / 4095     # f32 rounding; MIT: one 12-bit LSB


def test_ready_after_start(h: Harness) -> None:
    assert not h.driver.ready
    h.start()
    assert h.driver.ready
    assert h.driver.fault_reason(h.now_ns) == ""


def test_torque_reaches_motor_with_sign_gear_and_clamp(h: Harness) -> None:
    h.start()
    h.step([3.0, 2.0, -50.0, math.nan], 3)
    # motor 0: sign -1, gear 2 → -1.5; limit 12/2 = 6 ; others clamp at their limit (capped at t_max for MIT)
    lim = 22.735 if h.protocol == "odrive" else 18.0
    want = [-1.5, 2.0, -lim, 0.0]
    for got, w in zip(h.torque(), want, strict=True):
        assert abs(got - w) <= _tol(h)
        assert abs(got) <= lim
    h.step([1e6, 0.0, 0.0, 0.0], 2)
    assert abs(h.torque()[0] + 6.0) <= _tol(h)


def test_feedback_position_at_output(h: Harness) -> None:
    h.start()
    h.set_feedback_turns(0, 1.0)
    h.step([0.0] * 4, 15)
    assert h.driver.feedback[0].pos_rad == pytest.approx(-math.pi, abs=1e-3)   # sign -1, gear 2


def test_silent_axis_is_a_fault(h: Harness) -> None:
    h.start()
    h.silence(2)
    h.step([0.0] * 4, 70)
    assert h.driver.fault_reason(h.now_ns).startswith("hub3 ")
    assert not h.driver.ready


def test_axis_error_is_a_fault(h: Harness) -> None:
    h.start()
    h.inject_error(1)
    h.step([1.0] * 4, 20)
    assert h.driver.fault_reason(h.now_ns).startswith("hub2 ")
    assert h.torque()[1] == 0.0


def test_safe_stop(h: Harness) -> None:
    h.start()
    h.step([4.0] * 4, 3)
    h.driver.safe_stop()
    h.process()
    assert h.all_idle()
    assert all(abs(t) <= _tol(h) / 2 for t in h.torque())
    h.step([4.0] * 4, 3)
    assert all(abs(t) <= _tol(h) / 2 for t in h.torque())


def test_feedback_carries_its_receive_time(h: Harness) -> None:
    """pos_rx_ns / vel_rx_ns are the poll time of the frame that carried the value, and stop
    advancing when the feedback stops (the firmware judges their age: can.feedback_timeout_ms)."""
    h.start()
    h.step([0.0] * 4, 20)
    fb = h.driver.feedback
    # the newest frame was polled at most one feedback period (ODrive 10 ms; MIT every cycle) ago
    period = MS if h.protocol == "mit" else round(1e9 / CFG.can.feedback_rate_hz)
    last_poll = h.now_ns - MS
    for f in fb:
        assert last_poll - period <= f.pos_rx_ns <= last_poll and f.vel_rx_ns == f.pos_rx_ns
    h.stop_feedback(1)
    h.step([0.0] * 4, 2)              # frames already queued are still received
    frozen = fb[1].pos_rx_ns
    h.step([0.0] * 4, 40)
    assert fb[1].pos_rx_ns == frozen and fb[1].vel_rx_ns == frozen
    assert h.now_ns - frozen > 40 * MS
    assert fb[0].pos_rx_ns >= h.now_ns - MS - period     # the other axes stay fresh
