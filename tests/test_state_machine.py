"""State machine: the transition table cell by cell, the detectors' timing in cycles, and a
hypothesis rule-based model check (torque only in AIRBORNE, FAULT latches until a clean clear)."""

from __future__ import annotations

from dataclasses import replace

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from firmware_py.config import Config, StateMachineConfig
from firmware_py.state_machine import (
    STANDARD_GRAVITY_M_S2,
    TRANSITIONS,
    Event,
    FaultCode,
    State,
    StateMachine,
    torque_enabled,
    transition,
)

G = STANDARD_GRAVITY_M_S2
MS = 1_000_000
SM_CFG = StateMachineConfig(freefall_accel_g=0.3, freefall_hold_ms=30.0, impact_accel_g=3.0,
                            airborne_timeout_s=3.0, arm_on_start=False)

# The specification, written out independently of the module's table.
EXPECTED = {
    State.IDLE: {Event.ARM: State.ARMED, Event.FAULT: State.FAULT},
    State.ARMED: {Event.FREEFALL: State.AIRBORNE, Event.LAUNCH: State.AIRBORNE, Event.DISARM: State.IDLE,
                  Event.FAULT: State.FAULT},
    State.AIRBORNE: {Event.IMPACT: State.LANDED, Event.TIMEOUT: State.LANDED, Event.DISARM: State.IDLE,
                     Event.FAULT: State.FAULT},
    State.LANDED: {Event.ARM: State.ARMED, Event.DISARM: State.IDLE, Event.FAULT: State.FAULT},
    State.FAULT: {Event.CLEAR: State.IDLE, Event.FAULT: State.FAULT},
}


@pytest.mark.parametrize("state", list(State))
@pytest.mark.parametrize("event", list(Event))
def test_every_table_cell(state: State, event: Event) -> None:
    want = EXPECTED[state].get(event, state)
    assert transition(state, event) is want
    assert TRANSITIONS.get((state, event), state) is want


def test_only_airborne_enables_torque() -> None:
    assert [s for s in State if torque_enabled(s)] == [State.AIRBORNE]


def run(sm: StateMachine, n: int, t0: int, accel_g: float, fault: int = 0, can_arm: bool = True,
        fresh: bool = True) -> list[State]:
    reason = "x" if fault else ""
    return [sm.update(t0 + k * MS, fault, reason, accel_g * G, fresh, can_arm) for k in range(n)]


def test_freefall_needs_the_hold_time_without_interruption() -> None:
    sm = StateMachine(SM_CFG)
    sm.request_arm()
    assert run(sm, 1, 0, 1.0) == [State.ARMED]
    # 20 ms of free fall, then a 1 g sample resets the hold, then 31 ms: AIRBORNE at +30 ms
    assert run(sm, 20, 1 * MS, 0.1) == [State.ARMED] * 20
    assert run(sm, 1, 21 * MS, 1.0) == [State.ARMED]
    states = run(sm, 31, 22 * MS, 0.1)
    assert states[:30] == [State.ARMED] * 30 and states[30] is State.AIRBORNE
    assert sm.entered_ns == 52 * MS and sm.last_event is Event.FREEFALL


def test_stale_accel_does_not_count_as_free_fall() -> None:
    sm = StateMachine(SM_CFG)
    sm.request_arm()
    run(sm, 1, 0, 1.0)
    assert run(sm, 100, MS, 0.0, fresh=False) == [State.ARMED] * 100


def test_impact_and_timeout_land() -> None:
    sm = StateMachine(SM_CFG)
    sm.request_arm()
    run(sm, 1, 0, 1.0)
    sm.request_launch()
    assert run(sm, 1, MS, 1.0) == [State.AIRBORNE]
    assert run(sm, 1, 2 * MS, 2.9) == [State.AIRBORNE]        # not above 3 g
    assert run(sm, 1, 3 * MS, 3.1) == [State.LANDED]
    sm2 = StateMachine(replace(SM_CFG, airborne_timeout_s=0.01))
    sm2.request_arm()
    run(sm2, 1, 0, 1.0)
    sm2.request_launch()
    states = run(sm2, 12, MS, 0.0)                             # launched at t = 1 ms
    assert states[:10] == [State.AIRBORNE] * 10 and states[10] is State.LANDED
    assert sm2.last_event is Event.TIMEOUT


def test_launch_outside_armed_is_rejected() -> None:
    sm = StateMachine(SM_CFG)
    sm.request_launch()
    assert run(sm, 1, 0, 1.0) == [State.IDLE] and sm.rejected == 1


def test_arm_waits_until_possible_and_disarm_cancels() -> None:
    sm = StateMachine(SM_CFG)
    sm.request_arm()
    assert run(sm, 5, 0, 1.0, can_arm=False) == [State.IDLE] * 5 and sm.arm_pending
    assert run(sm, 1, 5 * MS, 1.0) == [State.ARMED]
    sm.request_disarm()
    assert run(sm, 1, 6 * MS, 1.0) == [State.IDLE]
    sm.request_arm()
    sm.request_disarm()
    assert run(sm, 3, 7 * MS, 1.0) == [State.IDLE] * 3 and not sm.arm_pending


def test_arm_on_start(cfg: Config) -> None:
    sm = StateMachine(replace(cfg.state_machine, arm_on_start=True))
    assert run(sm, 1, 0, 1.0) == [State.ARMED]


def test_fault_latches_first_cause_and_clear_needs_a_clean_cycle() -> None:
    sm = StateMachine(SM_CFG)
    sm.request_arm()
    run(sm, 1, 0, 1.0)
    assert sm.update(MS, FaultCode.IMU_STALE, "imu attitude stale", G, True, True) is State.FAULT
    assert sm.update(2 * MS, FaultCode.DRIVER, "hb", G, True, True) is State.FAULT
    assert sm.fault_code is FaultCode.IMU_STALE and sm.fault_reason == "imu attitude stale"
    sm.request_clear()
    assert sm.update(3 * MS, FaultCode.DRIVER, "hb", G, True, True) is State.FAULT   # cause present
    assert run(sm, 2, 4 * MS, 1.0) == [State.FAULT] * 2                             # request consumed
    sm.request_arm()
    assert run(sm, 1, 6 * MS, 1.0) == [State.FAULT]
    sm.request_clear()
    assert run(sm, 1, 7 * MS, 1.0) == [State.IDLE] and sm.fault_code is FaultCode.NONE
    assert not sm.arm_pending      # an arm asked for during FAULT is not replayed later


def test_force_fault_from_any_state() -> None:
    for s in State:
        sm = StateMachine(SM_CFG)
        sm.state = s
        sm.force_fault(5, FaultCode.EXCEPTION, "boom")
        assert sm.state is State.FAULT
        assert sm.fault_code is (FaultCode.EXCEPTION if s is not State.FAULT else FaultCode.NONE)


# ------------------------------------------------------ model checking ---
class FlightModel(RuleBasedStateMachine):
    """Drive the machine with arbitrary commands, accelerations and faults; check invariants."""

    def __init__(self) -> None:
        super().__init__()
        self.sm = StateMachine(SM_CFG)
        self.t = 0
        self.latched = False        # model: a fault happened and no clean clear since
        self.prev = State.IDLE

    def _tick(self, accel_g: float, fault: int, fresh: bool, can_arm: bool) -> None:
        self.t += MS
        before = self.sm.state
        clear_requested = self.sm._req_clear
        after = self.sm.update(self.t, fault, "f" if fault else "", accel_g * G, fresh, can_arm)
        if fault:
            self.latched = True
        elif self.latched and clear_requested:
            self.latched = False
        # model of the allowed moves: the table (possibly no move)
        assert after is before or any(TRANSITIONS.get((before, e)) is after for e in Event)
        self.prev = before

    @rule()
    def arm(self) -> None:
        self.sm.request_arm()

    @rule()
    def disarm(self) -> None:
        self.sm.request_disarm()

    @rule()
    def launch(self) -> None:
        self.sm.request_launch()

    @rule()
    def clear(self) -> None:
        self.sm.request_clear()

    @rule(accel_g=st.sampled_from([0.0, 0.1, 0.29, 0.31, 1.0, 2.9, 3.1, 8.0]), fresh=st.booleans(),
          can_arm=st.booleans(), n=st.integers(1, 40))
    def cycles(self, accel_g: float, fresh: bool, can_arm: bool, n: int) -> None:
        for _ in range(n):
            self._tick(accel_g, 0, fresh, can_arm)

    @rule(code=st.sampled_from([c for c in FaultCode if c]))
    def fault(self, code: FaultCode) -> None:
        self._tick(1.0, int(code), True, True)
        assert self.sm.state is State.FAULT and self.sm.fault_code is not FaultCode.NONE

    @precondition(lambda self: self.sm.state is State.AIRBORNE)
    @rule()
    def long_flight(self) -> None:
        for _ in range(3100):
            self._tick(0.0, 0, True, True)
        assert self.sm.state is not State.AIRBORNE     # timeout after 3 s

    @invariant()
    def torque_only_when_airborne(self) -> None:
        assert self.sm.torque_enabled == (self.sm.state is State.AIRBORNE)

    @invariant()
    def fault_latches(self) -> None:
        assert (self.sm.state is State.FAULT) == self.latched
        assert (self.sm.fault_code is not FaultCode.NONE) == self.latched


TestFlightModel = FlightModel.TestCase
TestFlightModel.settings = settings(max_examples=150, stateful_step_count=40, deadline=None,
                                    suppress_health_check=[HealthCheck.too_slow])
