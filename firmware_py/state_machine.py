"""The flight state machine: IDLE → ARMED → AIRBORNE → LANDED, plus a latched FAULT.

Transitions are one table, :data:`TRANSITIONS` ((state, event) → next state); an event
that is not in the table for the current state is ignored. Only AIRBORNE commands
torque (:func:`torque_enabled`)::

    IDLE     --ARM-->      ARMED      (only when the IMU is fresh and every driver ready; until
                                       then the arm request stays pending, nothing latches)
    ARMED    --FREEFALL--> AIRBORNE   (|a| < freefall_accel_g·g held for freefall_hold_ms)
    ARMED    --LAUNCH-->   AIRBORNE   (explicit command)
    AIRBORNE --IMPACT-->   LANDED     (|a| > impact_accel_g·g)
    AIRBORNE --TIMEOUT-->  LANDED     (airborne_timeout_s without impact)
    LANDED   --ARM-->      ARMED      (next throw)
    ARMED/AIRBORNE/LANDED --DISARM--> IDLE
    any      --FAULT-->    FAULT      (latched: first cause kept)
    FAULT    --CLEAR-->    IDLE       (only in a cycle whose fault evaluation is clean)

Per cycle :meth:`StateMachine.update` takes the cycle's fault evaluation first (a fault
wins over every command), then pending operator commands (disarm > arm > launch), then
the accelerometer detections; at most one transition per cycle (an arm and a launch
asked for together take two cycles, so ARMED is always visible). Commands are requests
(``request_*``) that any thread may set; they are consumed by the next ``update``. An
arm request waits (stays pending) until arming is possible, so ``agro run --arm`` arms
as soon as the IMU and drivers are up.
``update`` allocates nothing: the table is a tuple of tuples indexed by int.
"""

from __future__ import annotations

from enum import IntEnum

from firmware_py.config import StateMachineConfig

STANDARD_GRAVITY_M_S2 = 9.80665


class State(IntEnum):
    IDLE = 0
    ARMED = 1
    AIRBORNE = 2
    LANDED = 3
    FAULT = 4


class Event(IntEnum):
    ARM = 0
    DISARM = 1
    LAUNCH = 2
    FREEFALL = 3
    IMPACT = 4
    TIMEOUT = 5
    FAULT = 6
    CLEAR = 7


class FaultCode(IntEnum):
    """Why the firmware is in FAULT (0 = no fault). Recorded in telemetry."""

    NONE = 0
    IMU_STALE = 1          # attitude received > imu.max_age_ms or sampled > imu.max_sample_age_ms ago
    IMU_INVALID = 2        # the IMU source reports a fault, or a non-finite sample
    ACCEL_STALE = 3        # accelerometer older than imu.max_age_ms while ARMED/AIRBORNE
    DRIVER = 4             # a driver reports a fault (heartbeat lost, axis error, bus-off)
    DRIVER_NOT_READY = 5   # a driver dropped out of torque control while ARMED/AIRBORNE
    CAN_SEND = 6           # sending torque frames failed
    OVERRUN = 7            # loop.overrun_fault_count consecutive missed deadlines
    EXCEPTION = 8          # an exception inside the step
    FEEDBACK_INVALID = 9   # non-finite motor feedback (steering angle, wheel speed)


S, E = State, Event
TRANSITIONS: dict[tuple[State, Event], State] = {
    (S.IDLE, E.ARM): S.ARMED,
    (S.ARMED, E.FREEFALL): S.AIRBORNE,
    (S.ARMED, E.LAUNCH): S.AIRBORNE,
    (S.ARMED, E.DISARM): S.IDLE,
    (S.AIRBORNE, E.IMPACT): S.LANDED,
    (S.AIRBORNE, E.TIMEOUT): S.LANDED,
    (S.AIRBORNE, E.DISARM): S.IDLE,
    (S.LANDED, E.ARM): S.ARMED,
    (S.LANDED, E.DISARM): S.IDLE,
    (S.FAULT, E.CLEAR): S.IDLE,
    **{(s, E.FAULT): S.FAULT for s in State},
}
del S, E

# The same table as _TABLE[state][event] -> next state or -1 (no tuple key per lookup).
_TABLE: tuple[tuple[int, ...], ...] = tuple(
    tuple(int(TRANSITIONS.get((s, e), -1)) for e in Event) for s in State
)
_STATES: tuple[State, ...] = tuple(State)


def transition(state: State, event: Event) -> State:
    """The next state for ``event`` in ``state`` (unchanged when the table has no entry)."""
    nxt = _TABLE[state][event]
    return state if nxt < 0 else _STATES[nxt]


def torque_enabled(state: State) -> bool:
    """Only AIRBORNE commands non-zero torque."""
    return state is State.AIRBORNE


class StateMachine:
    """The table above plus the timers of free-fall hold and airborne timeout."""

    __slots__ = (
        "_req_arm",
        "_req_clear",
        "_req_disarm",
        "_req_launch",
        "armed_faults",
        "arms",
        "entered_ns",
        "fault_code",
        "fault_reason",
        "first_armed_fault",
        "freefall_hold_ns",
        "freefall_m_s2",
        "freefall_since_ns",
        "impact_m_s2",
        "last_event",
        "rejected",
        "state",
        "timeout_ns",
        "transitions",
    )

    def __init__(self, cfg: StateMachineConfig) -> None:
        self.freefall_m_s2 = cfg.freefall_accel_g * STANDARD_GRAVITY_M_S2
        self.freefall_hold_ns = round(cfg.freefall_hold_ms * 1e6)
        self.impact_m_s2 = cfg.impact_accel_g * STANDARD_GRAVITY_M_S2
        self.timeout_ns = round(cfg.airborne_timeout_s * 1e9)
        self.state = State.IDLE
        self.fault_code = FaultCode.NONE     # latched cause while in FAULT
        self.fault_reason = ""
        self.entered_ns = 0                  # when the current state was entered
        self.freefall_since_ns = -1          # start of the current |a| < threshold run, -1 none
        self.transitions = 0
        self.last_event: Event | None = None
        self.rejected = 0                    # commands dropped (e.g. arm while FAULT, launch not ARMED)
        self.armed_faults = 0                # faults latched while ARMED or AIRBORNE (agro run's exit status)
        self.arms = 0                        # times ARMED was entered (agro run --arm: never armed?)
        self.first_armed_fault = ""          # "CODE: reason" of the first of them
        self._req_arm = cfg.arm_on_start
        self._req_disarm = False
        self._req_launch = False
        self._req_clear = False

    # ------------------------------------------------------------ commands ---
    def request_arm(self) -> None:
        self._req_arm = True
        self._req_disarm = False

    def request_disarm(self) -> None:
        self._req_disarm = True
        self._req_arm = False
        self._req_launch = False

    def request_launch(self) -> None:
        """Explicit 'we are airborne' (from ARMED only)."""
        self._req_launch = True

    def request_clear(self) -> None:
        """Clear a latched fault; honoured only in a cycle without any fault cause."""
        self._req_clear = True

    @property
    def arm_pending(self) -> bool:
        return self._req_arm

    @property
    def torque_enabled(self) -> bool:
        return self.state is State.AIRBORNE

    def force_fault(self, now_ns: int, fault_code: int, fault_reason: str) -> None:
        """Enter FAULT now (exception or send failure found mid-cycle); keeps the first cause."""
        self._enter_fault(now_ns, fault_code, fault_reason)
        self._req_arm = self._req_launch = self._req_clear = False

    def _enter_fault(self, now_ns: int, fault_code: int, fault_reason: str) -> None:
        """FAULT with this cause, unless already in FAULT (the first cause is kept)."""
        if self.state is not State.FAULT:
            if self.state is State.ARMED or self.state is State.AIRBORNE:
                self.armed_faults += 1
                if not self.first_armed_fault:
                    self.first_armed_fault = f"{FaultCode(fault_code).name}: {fault_reason}"
            self._fire(Event.FAULT, now_ns)
            self.fault_code = FaultCode(fault_code)
            self.fault_reason = fault_reason

    # --------------------------------------------------------------- cycle ---
    def _fire(self, event: Event, now_ns: int) -> bool:
        nxt = _TABLE[self.state][event]
        if nxt < 0:
            return False
        self.state = _STATES[nxt]
        self.entered_ns = now_ns
        self.freefall_since_ns = -1
        self.transitions += 1
        self.last_event = event
        return True

    def update(self, now_ns: int, fault_code: int, fault_reason: str, accel_norm_m_s2: float,
               accel_fresh: bool, can_arm: bool) -> State:
        """Advance one cycle; return the state that governs this cycle's torque.

        ``fault_code``/``fault_reason``: this cycle's fault evaluation (0/'' when clean).
        ``accel_norm_m_s2``: |specific force|, used only when ``accel_fresh``.
        ``can_arm``: the IMU is fresh and every driver is ready.
        """
        if fault_code != FaultCode.NONE:
            self._enter_fault(now_ns, fault_code, fault_reason)
            if self._req_arm or self._req_launch or self._req_clear:
                self.rejected += 1
            self._req_arm = self._req_launch = self._req_clear = False
            self._req_disarm = False
            return self.state
        if self.state is State.FAULT:
            if self._req_clear:
                self._req_clear = False
                self._fire(Event.CLEAR, now_ns)
                self.fault_code = FaultCode.NONE
                self.fault_reason = ""
            if self._req_arm or self._req_launch:
                self.rejected += 1
            self._req_arm = self._req_launch = self._req_disarm = False
            return self.state
        self._req_clear = False
        if self._req_disarm:
            self._req_disarm = False
            if self._fire(Event.DISARM, now_ns):
                return self.state
        if self._req_arm:
            if self.state is State.IDLE or self.state is State.LANDED:
                if can_arm:
                    self._req_arm = False
                    self._fire(Event.ARM, now_ns)
                    self.arms += 1
                    return self.state       # at most one transition per cycle (launch waits)
            else:
                self._req_arm = False       # already ARMED/AIRBORNE: nothing to do
        if self._req_launch:
            self._req_launch = False
            if not self._fire(Event.LAUNCH, now_ns):
                self.rejected += 1
            return self.state               # the explicit command decides this cycle
        state = self.state
        if state is State.ARMED:
            if accel_fresh and accel_norm_m_s2 < self.freefall_m_s2:
                if self.freefall_since_ns < 0:
                    self.freefall_since_ns = now_ns
                if now_ns - self.freefall_since_ns >= self.freefall_hold_ns:
                    self._fire(Event.FREEFALL, now_ns)
            else:
                self.freefall_since_ns = -1
        elif state is State.AIRBORNE:
            if accel_fresh and accel_norm_m_s2 > self.impact_m_s2:
                self._fire(Event.IMPACT, now_ns)
            elif now_ns - self.entered_ns >= self.timeout_ns:
                self._fire(Event.TIMEOUT, now_ns)
        return self.state
