"""HIL scenarios: files load and validate; every scenario, flown in lockstep, meets its expectation."""

from __future__ import annotations

import copy
import tomllib
from typing import Any

import pytest

from drivers import cansimple as cs
from firmware_py.config import Config
from firmware_py.errors import ConfigError
from firmware_py.state_machine import State
from hil.runners.lockstep import HilResult, run_lockstep
from hil.scenario import SCENARIO_DIR, list_scenarios, load_scenario, parse_scenario
from tests.raw_samples import raw_samples

REQUIRED = ("paper", "paper-realistic", "tumbling", "inertia-plus20", "inertia-minus20", "imu-dropout",
            "imu-nan", "imu-latency", "heartbeat-lost", "driver-error", "can-drop", "can-flood", "bus-off",
            "encoder-stop-steer", "encoder-stop-hub", "nan-position", "nan-velocity")


def _names(cfg: Config) -> dict[str, tuple[str, ...]]:
    return {"motor_names": tuple(m.name for m in cfg.motors),
            "bus_names": tuple(b.name for b in cfg.can.buses)}


def test_required_scenarios_exist() -> None:
    assert set(REQUIRED) <= set(list_scenarios())


@pytest.mark.parametrize("name", list_scenarios())
def test_scenario_files_validate(cfg: Config, name: str) -> None:
    sc = load_scenario(name, **_names(cfg))
    assert sc.description and sc.expect.describe()
    if sc.expect.outcome == "fault_zero_torque":
        assert sc.faults


def _doc(name: str) -> dict[str, Any]:
    return copy.deepcopy(tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text()))


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d["expect"].update(outcome="land"), "expect.outcome: expected one of 'lands_upright'"),
    (lambda d: d["throw"].update(height_m=-1.0), "throw.height_m: expected a number > 0, found -1.0"),
    (lambda d: d["robot"].update(lag_ms=500.0), "robot.lag_ms: expected a number <= 100, found 500.0"),
    (lambda d: d["robot"].update(lagms=1.0), "robot.lagms: unknown key"),
    (lambda d: d.update(fault=[{"kind": "heartbeat_loss", "at_ms": 10.0, "motor": "hub9"}]),
     "fault[0].motor: expected one of 'hub1'"),
    (lambda d: d.update(fault=[{"kind": "can_drop", "at_ms": 10.0, "bus": "can0"}]),
     "fault[0].probability: expected a number in (0, 1], found 0.0"),
    (lambda d: d.update(fault=[{"kind": "meteor", "at_ms": 10.0}]), "fault[0].kind: expected one of"),
    (lambda d: d["expect"].update(outcome="fault_zero_torque"),
     "expect.outcome: expected a [[fault]] to detect"),
    (lambda d: d["expect"].update(settle_axes="yaw"), "expect.settle_axes: expected one of 'all', 'tilt'"),
])
def test_scenario_errors_name_key_limit_value(cfg: Config, edit: Any, message: str) -> None:
    d = _doc("paper-realistic")
    edit(d)
    with pytest.raises(ConfigError) as ei:
        parse_scenario(d, "x", "x.toml", **_names(cfg))
    assert message in str(ei.value)
    assert str(ei.value).startswith("x.toml: ")


def test_settle_axes_tilt_judges_roll_and_pitch_only(cfg: Config) -> None:
    """momentum-limited judges settle on roll and pitch: the balanced heading parks its yaw and brings
    it back after the tilt has settled, so the three-axis settle comes later than the tilt settle;
    the verdict uses the tilt one (within_ms) and passes."""
    sc = load_scenario("momentum-limited", **_names(cfg))
    assert sc.expect.settle_axes == "tilt"
    s = run_lockstep(cfg, sc, cfg.control.law).summary()
    for key, v in s["settle_tilt_ms"].items():
        if v is not None and s["settle_ms"][key] is not None:
            assert v <= s["settle_ms"][key]
    tilt, every = s["settle_tilt_ms"][sc.expect.settle_deg], s["settle_ms"][sc.expect.settle_deg]
    assert tilt is not None and (every is None or every > tilt)
    assert s["passed"], s["why"]


def test_unknown_scenario_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"expected one of .*paper.*found 'nope'"):
        load_scenario("nope")


# ------------------------------------------------------------ every scenario, lockstep ---
_RESULTS: dict[str, HilResult] = {}


# Scenarios whose physics only a momentum-aware law can fly (the paper's bs ignores the wheel
# speeds): flown with the shipped config and law; tests/test_smooth_law.py checks the bs-era law fails.
SHIPPED_LAW_ONLY = frozenset({"momentum-limited"})


def _flown(cfg: Config, name: str) -> HilResult:
    if name not in _RESULTS:
        sc = load_scenario(name, **_names(cfg))
        if name in SHIPPED_LAW_ONLY:
            _RESULTS[name] = run_lockstep(cfg, sc, cfg.control.law, seed=1)
        else:
            # the paper's bs on the IMU samples, as the scenarios' limits were set; the shipped law
            # with its estimator: tests/test_smooth_law.py
            _RESULTS[name] = run_lockstep(raw_samples(cfg), sc, "bs", seed=1)
    return _RESULTS[name]


@pytest.mark.parametrize("name", list_scenarios())
def test_scenario_meets_its_expected_outcome(cfg: Config, name: str) -> None:
    res = _flown(cfg, name)
    s = res.summary()
    assert s["passed"], f"{name}: {s['why']}"
    assert s["outcome"] == res.scenario.expect.outcome


@pytest.mark.parametrize("name", [n for n in list_scenarios()
                                  if load_scenario(n).expect.outcome == "fault_zero_torque"])
def test_fault_scenarios_zero_torque_on_the_wire(cfg: Config, name: str) -> None:
    """Independent of HilResult.evaluate: decode every Set_Input_Torque frame on the buses."""
    res = _flown(cfg, name)
    k = res.series.state.index(State.FAULT)
    t_fault = res.series.t_ns[k]
    period = round(res.period_s * 1e9)
    late = [(t, arb) for t, _b, arb, data in res.frame_log
            if arb & cs.CMD_MASK == cs.Cmd.SET_INPUT_TORQUE and t > t_fault + period
            and cs.parse_input_torque(arb, data) != 0.0]
    assert late == []
    # the firmware commands zero body torque from the FAULT cycle on, and was flying before
    assert all(b == (0.0, 0.0, 0.0) for b in res.series.body_cmd_nm[k + 1:])
    assert State.AIRBORNE in res.series.state[:k]
    # and every simulated ODrive stops applying torque (its watchdog at the latest: 100 ms)
    assert res.applied_zero_ns(k) is not None
    assert res.applied_zero_ns(k) - t_fault <= 101_000_000  # type: ignore[operator]


def test_rides_through_scenarios_really_had_the_fault(cfg: Config) -> None:
    drop = _flown(cfg, "can-drop").summary()
    assert drop["frames_lost"] > 50
    flood = _flown(cfg, "can-flood").summary()
    assert flood["flood_frames"] > 500
    assert flood["driver_garbage_frames"] > 100 and flood["driver_unknown_frames"] > 100


def test_mavlink_scenarios_really_had_the_peer_behaviour(cfg: Config) -> None:
    second = _flown(cfg, "imu-second-system").extra["imu"]
    assert second["foreign"] == second["sim_foreign_sent"] > 500
    only = _flown(cfg, "imu-foreign-only")
    assert only.extra["imu"]["accepted"] == 0 and only.extra["imu"]["foreign"] > 500
    assert State.ARMED not in only.series.state
    dup = _flown(cfg, "imu-udp-duplicates").extra["imu"]
    assert dup["duplicates"] == dup["sim_duplicated"] > 20
    assert dup["late"] == dup["sim_reordered"] > 10
    assert dup["seq_lost"] == 0
    ignored = _flown(cfg, "imu-ignores-interval")
    assert ignored.extra["imu"]["accepted"] < 100              # 50 Hz for the whole run
    assert State.ARMED not in ignored.series.state
    honoured = _flown(cfg, "imu-default-50hz").extra["imu"]
    assert honoured["accepted"] > 900                          # 1 kHz after the request


@pytest.mark.parametrize(("name", "motor", "says"), [
    ("encoder-stop-steer", "steer1", "position feedback stale"),
    ("encoder-stop-hub", "hub2", "velocity feedback stale"),
    ("nan-position", "steer1", "Get_Encoder_Estimates not finite (position nan rad"),
    ("nan-velocity", "hub3", "velocity nan rad/s"),
])
def test_feedback_fault_scenarios_name_the_motor_and_the_cause(cfg: Config, name: str, motor: str,
                                                                says: str) -> None:
    res = _flown(cfg, name)
    assert res.fault_reason.startswith(motor) and says in res.fault_reason, res.fault_reason
    # the heartbeats went on: it is the feedback, not the liveness check, that faulted
    assert "heartbeat" not in res.fault_reason


@pytest.mark.parametrize("name", ["encoder-stop-steer", "encoder-stop-hub"])
def test_encoder_stop_faults_within_one_period_of_the_deadline(cfg: Config, name: str) -> None:
    """The deadline is the last encoder frame the sim sent before the stop + can.feedback_timeout_ms;
    the FAULT step (simulated clock) comes at most one poll + one control period after it."""
    res = _flown(cfg, name)
    sc = res.scenario
    motor = sc.faults[0].motor
    node = next(m.node_id for m in cfg.motors if m.name == motor)
    t_inj = round((sc.throw.release_s + sc.faults[0].at_ms / 1e3) * 1e9)
    enc_id = cs.arbitration_id(node, cs.Cmd.GET_ENCODER_ESTIMATES)
    last = max(t for t, _b, arb, _d in res.frame_log if arb == enc_id and t <= t_inj)
    deadline = last + round(cfg.can.feedback_timeout_ms * 1e6)
    k = res.series.state.index(State.FAULT)
    t_fault = res.series.t_ns[k]
    period = round(res.period_s * 1e9)
    assert deadline < t_fault <= deadline + 2 * period     # frame polled ≤ 1 period late, then 1 step
    assert not [t for t, _b, arb, _d in res.frame_log if arb == enc_id and t > t_inj]


def test_age_and_start_up_scenarios_really_had_the_peer_behaviour(cfg: Config) -> None:
    stray = _flown(cfg, "imu-stray-datagrams").extra["imu"]
    assert stray["garbage"] >= 2 and stray["foreign"] == 0            # both datagrams seen, no phantom
    backlog = _flown(cfg, "imu-serial-backlog").extra["imu"]
    assert backlog["sim_backlog_frames"] > 500 and backlog["backlog_discarded_samples"] > 200
    drop = _flown(cfg, "imu-late-interval-drop")
    assert drop.extra["imu"]["sim_ignored_commands"] >= 2             # the first requests went unanswered
    for name in ("imu-late-interval-drop", "imu-late-interval-apply"):
        res = _flown(cfg, name)
        armed = res.series.state.index(State.ARMED)
        assert res.series.t_ns[armed] > 900_000_000                    # armed only once 1 kHz came
        assert State.FAULT not in res.series.state[:armed]             # waited, never latched
    const = _flown(cfg, "imu-latency-constant").extra["imu"]
    assert const["clock"] == "timesync" and 29.0 <= const["sample_age_ms_max_airborne"] <= 31.5
