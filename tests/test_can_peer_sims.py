"""The CAN simulators learn what outside peers showed: an ODrive at its factory 10 Hz heartbeat, an
encoder without absolute position (0 rad at power-up), a datagram that is not a CAN frame; and the
scenarios built on them are listed with their expected outcomes and flown."""

from __future__ import annotations

import itertools
import math

import can
import pytest

from drivers import cansimple as cs
from drivers.bus_wrapper import ForwardingBus
from firmware_py import cli
from firmware_py.config import Config
from hil.robot.mit_sim import SimMit
from hil.robot.odrive_sim import ODRIVE_DEFAULT_HEARTBEAT_HZ, SimOdrive
from hil.runners.lockstep import run_lockstep
from hil.scenario import load_scenario
from tests.bus_helpers import drain

MS = 1_000_000
_ch = itertools.count()


def _pair() -> tuple[can.BusABC, can.BusABC]:
    ch = f"peer_sims_{next(_ch)}"
    return can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)



def test_factory_heartbeat_is_10_hz() -> None:
    a, b = _pair()
    try:
        sim = SimOdrive(a, [0], heartbeat_rate_hz=ODRIVE_DEFAULT_HEARTBEAT_HZ)
        for t in range(1000):                                  # one second
            sim.process(t * MS)
        hb = [m for m in drain(b) if m.arbitration_id & cs.CMD_MASK == cs.Cmd.HEARTBEAT]
        assert ODRIVE_DEFAULT_HEARTBEAT_HZ == 10.0 and len(hb) == 10
    finally:
        a.shutdown()
        b.shutdown()


def test_encoder_without_absolute_position_reports_0_at_power_up_then_relative() -> None:
    a, b = _pair()
    try:
        sim = SimOdrive(a, [4, 5], absolute_encoder=[False, True])
        sim.set_feedback(0, 0.125, 0.0)                        # the joints really stand at 45 deg
        sim.set_feedback(1, 0.125, 0.0)
        sim.process(0)
        est = {m.arbitration_id >> 5: cs.parse_encoder_estimates(m.arbitration_id, m.data)[0]
               for m in drain(b) if m.arbitration_id & cs.CMD_MASK == cs.Cmd.GET_ENCODER_ESTIMATES}
        assert est == {4: 0.0, 5: 0.125}
        sim.set_feedback(0, 0.150, 0.0)
        sim.set_feedback(1, 0.150, 0.0)
        sim.process(20 * MS)
        est = {m.arbitration_id >> 5: cs.parse_encoder_estimates(m.arbitration_id, m.data)[0]
               for m in drain(b) if m.arbitration_id & cs.CMD_MASK == cs.Cmd.GET_ENCODER_ESTIMATES}
        assert est[4] == pytest.approx(0.025) and est[5] == pytest.approx(0.150)
    finally:
        a.shutdown()
        b.shutdown()


class _Undecodable(ForwardingBus):
    """recv raises n times (a datagram the backend cannot unpack), then forwards."""

    def __init__(self, inner: can.BusABC, n: int) -> None:
        super().__init__(inner, "undecodable")
        self.n = n

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.n > 0:
            self.n -= 1
            raise can.CanOperationError("could not unpack received message")
        return super().recv(timeout)


@pytest.mark.parametrize("kind", ["odrive", "mit"])
def test_simulators_count_a_non_can_datagram_and_go_on(kind: str) -> None:
    a, b = _pair()
    try:
        bus = _Undecodable(a, 3)
        b.send(can.Message(arbitration_id=cs.arbitration_id(0, cs.Cmd.SET_AXIS_STATE), is_extended_id=False,
                           data=cs.encode_axis_state(cs.AxisState.CLOSED_LOOP_CONTROL)))
        if kind == "odrive":
            osim = SimOdrive(bus, [0])
            osim.process(0)
            assert osim.rx_garbage == 3 and osim.axis_state(0) == cs.AxisState.CLOSED_LOOP_CONTROL
        else:
            msim = SimMit(bus, [1])
            enter = bytes.fromhex("fffffffffffffffc")        # enter motor mode
            b.send(can.Message(arbitration_id=1, is_extended_id=False, data=enter))
            msim.process(0)
            assert msim.rx_garbage == 3 and msim.motor_mode == [True]
    finally:
        a.shutdown()
        b.shutdown()


NEW = {"odrive-10hz-heartbeat": "never airborne, no torque frame, reason names 'heartbeat lost'",
       "odrive-10hz-configured": "lands upright",
       "encoder-no-absolute": "never airborne, no torque frame, reason names 'allocation conditioning'",
       "can-datagram": "rides through, lands upright"}


def test_new_scenarios_are_listed_with_their_expected_outcomes(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["hil", "--list"]) == 0
    out = capsys.readouterr().out.splitlines()
    for name, expected in NEW.items():
        line = next(ln for ln in out if ln.split() and ln.split()[0] == name)
        assert expected in line, line


def test_factory_heartbeat_never_flies_and_configured_one_lands(cfg: Config) -> None:
    bad = run_lockstep(cfg, load_scenario("odrive-10hz-heartbeat"), "bs", seed=1).summary()
    assert bad["passed"] and bad["outcome"] == "never_flies", bad["why"]
    assert "heartbeat lost" in bad["fault_reason"] and "timeout 50 ms" in bad["fault_reason"]
    good = run_lockstep(cfg, load_scenario("odrive-10hz-configured"), "bs", seed=1).summary()
    assert good["passed"] and good["outcome"] == "lands_upright", good["why"]


def test_encoder_without_absolute_position_is_refused_by_name(cfg: Config) -> None:
    s = run_lockstep(cfg, load_scenario("encoder-no-absolute"), "bs", seed=1).summary()
    assert s["passed"] and s["fault_reason"] == "", s["why"]
    assert s["arm_refused"].startswith("steering delta1 = 0.00 deg (steer1, steer3), delta2 = 0.00 deg")
    assert s["peak_torque_nm"] == [0.0, 0.0, 0.0]


def test_non_can_datagrams_mid_air_really_arrive_and_are_ridden_through(cfg: Config) -> None:
    s = run_lockstep(cfg, load_scenario("can-datagram"), "bs", seed=1).summary()
    assert s["passed"], s["why"]
    assert s["non_can_datagrams"] == 2 * 200 * 2                  # 2 buses x 200 ms x 2 per ms
    assert s["driver_receive_errors"] == s["non_can_datagrams"]
    assert math.isfinite(s["final_error_deg"]) and s["final_error_deg"] < 1.0
