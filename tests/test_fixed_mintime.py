"""mintime + sbs feedback: the plan fitted into the momentum budget, and the fixed-point version against
the float law (≤ 0.01 N·m on random states and on every step of flown lockstep series)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import Config, load_config
from firmware_py.control import Reference, make_law
from firmware_py.control.fixed_mintime import FixedMintimeLaw
from firmware_py.control.mintime import (
    FIT_CAPPED,
    FIT_FREE,
    FIT_REST,
    FIT_YAW_REST,
    PLAN_BUDGET_SHARE,
    MintimeLaw,
    MintimeState,
    eval_axis,
)
from firmware_py.control.momentum import momentum_matrix
from firmware_py.errors import ConfigError
from firmware_py.fixedpoint import SATURATION
from firmware_py.model import AxisModel

BASE = load_config(None)
CFG: Config = replace(BASE, control=replace(BASE.control, law="mintime",
                                            mintime=replace(BASE.control.mintime, feedback="sbs")))
FCFG: Config = replace(CFG, control=replace(CFG.control, arithmetic="fixed"))
P = CFG.robot
TOL_NM = 0.01
LIM = CFG.control.momentum.wheel_speed_fraction * P.wheel_speed_limit_rad_s

angle = st.floats(-math.radians(60.0), math.radians(60.0))
rate = st.floats(-4.0, 4.0)
# speeds at rest up to 20 % past the limit (a wheel can be at or past its limit in flight: the torque–speed
# curve, a disturbance), except within 1e-5 W (1.5e-3 rad/s) of |c| = W itself: there the float budget
# jumps (momentum.py: at c = W + 1e-14 a command that leaves the wheel where it is already "clips" with
# λ = 0 and loses its feedforward, 50 N·m here; at W − 1e-14 it does not), and a plan from rest at W
# sits on that jump. tests/test_momentum.py compares the budgets at and past the limit, off the jumps.
wheel = st.floats(-1.2 * LIM, 1.2 * LIM).filter(lambda c: abs(abs(c) - LIM) > 1e-5 * LIM)


def _model(d1_deg: float = 45.0, d2_deg: float = -45.0) -> AxisModel:
    m = AxisModel.nominal(P)
    m.update(P, math.radians(d1_deg), math.radians(d2_deg))
    return m


def _wheels_for(model: AxisModel, xdot: list[float], c: list[float]) -> list[float]:
    """Encoder speeds [ω1, ω2, ω3, ω4] of wheels whose speeds at rest are c = [c1, c2] (hub k + 2
    turns the other way): ω_k = c_k + (M Ω)_k (momentum.py)."""
    m = [0.0] * 4
    momentum_matrix(P, model, m)
    z1 = m[0] * xdot[0] + m[1] * xdot[1]
    z2 = m[2] * xdot[0] + m[3] * xdot[1]
    return [c[0] + z1, c[1] + z2, -(c[0] + z1), -(c[1] + z2)]


@settings(max_examples=200, deadline=None)
@given(st.lists(angle, min_size=3, max_size=3), st.lists(rate, min_size=3, max_size=3),
       st.floats(-0.8 * LIM, 0.8 * LIM), st.floats(-0.8 * LIM, 0.8 * LIM))
def test_fitted_plan_keeps_every_wheel_inside_the_budget(x: list[float], w: list[float], c1: float,
                                                         c2: float) -> None:
    """Whatever the throw and the wheels' stored momentum, the plan the law makes keeps every wheel at
    c + M ẋ_d inside PLAN_BUDGET_SHARE of the budget's speed, or no further out than at the plan's
    start, at every millisecond of the plan (sampled independently of the segment-end check the law
    uses), or hands roll and pitch to the feedback."""
    law = make_law("mintime", CFG)
    assert isinstance(law, MintimeLaw)
    model = _model()
    model.wheel_speed_rad_s[:] = _wheels_for(model, w, [c1, c2])
    s = law.new_state()
    law.replan(x, w, [0.0, 0.0, 0.0], model, s, 0.0)
    fit = law.plan_fit & 3
    assert fit in (FIT_FREE, FIT_CAPPED, FIT_REST)
    assert law.plan_fit & FIT_YAW_REST and s.held[2]          # priority "tilt": yaw is the feedback's
    m = [0.0] * 4
    momentum_matrix(P, model, m)
    ref = Reference()
    bound = PLAN_BUDGET_SHARE * LIM * (1.0 + 1e-9) + 1e-9
    if fit == FIT_REST:
        assert s.held[0] and s.held[1] and s.plan_end_s() == 0.0
        return
    assert not s.held[0] and not s.held[1]
    v0 = [s.seg_v[0], s.seg_v[3]]           # where the plan starts (axes inside the band: at rest)
    b1 = max(bound, abs(c1 + m[0] * v0[0] + m[1] * v0[1]))
    b2 = max(bound, abs(c2 + m[2] * v0[0] + m[3] * v0[1]))
    n = int(s.plan_end_s() / 1e-3) + 2
    for k in range(1, n):
        for i in range(2):
            eval_axis(s, i, k * 1e-3, ref)
        z1 = m[0] * ref.xdot[0] + m[1] * ref.xdot[1]
        z2 = m[2] * ref.xdot[0] + m[3] * ref.xdot[1]
        assert abs(c1 + z1) <= b1 and abs(c2 + z2) <= b2
    if fit == FIT_CAPPED:
        assert s.vmax[0] < math.inf and s.vmax[1] < math.inf


def test_free_plan_when_the_wheels_have_room_and_rest_when_they_cannot_stop_the_body() -> None:
    """Wheels at rest and a small throw: the plan is the unconstrained time-optimal one. Wheels that
    already hold more than the plan's share of the budget at rest: roll and pitch go to the sbs law."""
    law = make_law("mintime", CFG)
    assert isinstance(law, MintimeLaw)
    model = _model()
    x, w = [0.12, -0.12, 0.3], [0.0, 0.0, 0.0]
    model.wheel_speed_rad_s[:] = _wheels_for(model, w, [0.0, 0.0])
    s = law.new_state()
    law.replan(x, w, [0.0, 0.0, 0.0], model, s, 0.0)
    assert law.plan_fit == FIT_FREE | FIT_YAW_REST and s.vmax[0] == math.inf
    law.replan([0.4, -0.4, 0.3], w, [0.0, 0.0, 0.0], model, s, 0.0)     # 23°: the wheels cap it
    assert law.plan_fit == FIT_CAPPED | FIT_YAW_REST and s.vmax[0] < math.inf
    model.wheel_speed_rad_s[:] = _wheels_for(model, w, [0.95 * LIM, 0.0])
    law.replan(x, w, [0.0, 0.0, 0.0], model, s, 0.0)
    assert law.plan_fit & 3 == FIT_REST and s.held[:2] == [True, True]


def test_held_axes_do_not_trigger_replans() -> None:
    """A held axis is landed by the feedback: however far it is from the target, the trigger skips it
    (else every step would replan)."""
    law = make_law("mintime", CFG)
    model = _model()
    x, w = [0.6, -0.6, 0.5], [2.0, -2.0, 1.0]
    model.wheel_speed_rad_s[:] = _wheels_for(model, w, [0.95 * LIM, 0.0])
    s = law.new_state()
    assert isinstance(s, MintimeState)
    u = [0.0] * 3
    for _ in range(20):
        law.step(x, w, Reference(), model, s, u)
    assert s.replans == 0 and s.held == [True, True, True]


def test_budget_off_without_wheel_speeds_plans_as_before() -> None:
    """No wheel measurement (NaN, as in `agro sim`): no fit, roll/pitch/yaw planned unconstrained."""
    law = make_law("mintime", CFG)
    assert isinstance(law, MintimeLaw)
    s = law.new_state()
    law.replan([0.3, -0.3, 0.3], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], _model(), s, 0.0)
    assert law.plan_fit == 0 and s.held == [False, False, False] and s.seg_t[8] > 0.0


# ------------------------------------------------------------------ fixed point ---
def test_config_arithmetic_fixed_builds_it_and_needs_sbs_feedback() -> None:
    assert isinstance(make_law("mintime", FCFG), FixedMintimeLaw)
    bs = replace(FCFG, control=replace(FCFG.control, mintime=replace(FCFG.control.mintime, feedback="bs")))
    with pytest.raises(ConfigError, match=r'control\.mintime\.feedback = "sbs", found \'bs\''):
        make_law("mintime", bs)


def _side_by_side(states: list[tuple[list[float], list[float], list[float]]], model: AxisModel,
                  d: list[tuple[float, float]] | None = None) -> float:
    fl, fx = make_law("mintime", CFG), make_law("mintime", FCFG)
    sf, sx = fl.new_state(), fx.new_state()
    a, b = [0.0] * 3, [0.0] * 3
    worst = 0.0
    for k, (x, w, wheels) in enumerate(states):
        if d is not None and d[k] != tuple(model.delta_rad):
            model.update(P, d[k][0], d[k][1])
        model.wheel_speed_rad_s[:] = wheels
        fl.step(x, w, Reference(), model, sf, a)
        fx.step(x, w, Reference(), model, sx, b)
        worst = max(worst, *(abs(a[i] - b[i]) for i in range(3)))
    assert isinstance(sf, MintimeState) and isinstance(sx, MintimeState)
    assert sf.replans == sx.replans
    return worst


@settings(max_examples=60, deadline=None)
@given(st.lists(angle, min_size=3, max_size=3), st.lists(rate, min_size=3, max_size=3),
       st.lists(wheel, min_size=2, max_size=2), st.floats(20.0, 70.0), st.floats(-70.0, -20.0),
       st.integers(1, 400), st.floats(-0.02, 0.02))
def test_fixed_matches_float_along_a_plan(x: list[float], w: list[float], c: list[float], d1: float,
                                          d2: float, n: int, drift: float) -> None:
    """A random throw, wheels and steering; then n steps along the float plan with a drifting
    disturbance (so the trigger and the segments' switches are exercised): float and fixed within
    0.01 N·m on every step, nothing saturating."""
    model = _model(d1, d2)
    wheels = _wheels_for(model, w, c)
    fl = make_law("mintime", CFG)
    sf = fl.new_state()
    assert isinstance(sf, MintimeState)
    u = [0.0] * 3
    model.wheel_speed_rad_s[:] = wheels
    fl.step(x, w, Reference(), model, sf, u)
    states = [(list(x), list(w), list(wheels))]
    for k in range(1, n):
        p = sf.plan_ref
        xs = [p.x[i] + drift * k * 1e-3 for i in range(3)]
        ws = [p.xdot[i] + drift for i in range(3)]
        states.append((xs, ws, list(wheels)))
        fl.step(xs, ws, Reference(), model, sf, u)
    SATURATION.reset()
    assert _side_by_side(states, _model(d1, d2)) <= TOL_NM
    assert SATURATION.count == 0


@pytest.mark.parametrize("scenario", ["paper-realistic", "momentum-limited", "tumbling"])
def test_fixed_matches_float_on_flown_states(scenario: str) -> None:
    """Float and fixed mintime + sbs side by side (each with its own state) over the states, wheel speeds
    and steering of a lockstep flight of the float law: within 0.01 N·m every step, the same replans,
    nothing saturating."""
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    sc = load_scenario(scenario, motor_names=tuple(m.name for m in CFG.motors),
                       bus_names=tuple(b.name for b in CFG.can.buses))
    ser = run_lockstep(CFG, sc, "mintime").series
    states = [(list(ser.attitude_rad[k]), list(ser.rates_rad_s[k]), list(ser.wheel_speed_rad_s[k]))
              for k in range(len(ser.t_ns))]
    SATURATION.reset()
    assert _side_by_side(states, AxisModel.nominal(P), list(ser.fw_delta_rad)) <= TOL_NM
    assert SATURATION.count == 0


def test_fixed_state_copy_replays() -> None:
    """A copied fixed state continues exactly as the original (plan, quantized plan, feedback state)."""
    law = make_law("mintime", FCFG)
    model = _model()
    x, w = [0.3, -0.2, 0.1], [1.0, 0.5, 0.0]
    model.wheel_speed_rad_s[:] = _wheels_for(model, w, [10.0, -5.0])
    s = law.new_state()
    u, v = [0.0] * 3, [0.0] * 3
    for _ in range(30):
        law.step(x, w, Reference(), model, s, u)
    c = s.copy()
    for k in range(50):
        xs = [x[i] - 1e-3 * k for i in range(3)]
        law.step(xs, w, Reference(), model, s, u)
        law.step(xs, w, Reference(), model, c, v)
        assert u == v


def test_fixed_nan_input_gives_nan_torque() -> None:
    law = make_law("mintime", FCFG)
    u = [0.0] * 3
    law.step([math.nan, 0.0, 0.0], [0.0] * 3, Reference(), _model(), law.new_state(), u)
    assert all(math.isnan(v) for v in u)


@pytest.mark.parametrize("throw", [38, 46])
def test_campaign_throws_that_chattered_fly_smoothly(throw: int) -> None:
    """Campaign throws (seed 0) where the plan fought the budget (38: 54 replans, 53 reversals, TV 4.2)
    and the Euler kinematics (46: yaw 12 reversals, TV 1.02) before the fit: lockstep, TV ≤ 1 N·m/ms and
    ≤ 4 reversals per axis, and they land (|roll|, |pitch| ≤ 1° at impact, as sbs lands them)."""
    from hil.campaigns.campaign import CampaignSpec, campaign_scenario
    from hil.runners.lockstep import run_lockstep

    spec = CampaignSpec(throws=throw + 1, law="mintime")
    t = spec.throw_list()[throw]
    s = run_lockstep(CFG, campaign_scenario(CFG, spec, t), "mintime", seed=t.seed).summary()
    assert max(s["torque_tv_nm_per_ms"]) <= 1.0 and max(s["torque_reversals"]) <= 4
    at = s["impact_attitude_deg"]
    assert not s.get("fault_reason") and abs(at[0]) <= 1.0 and abs(at[1]) <= 1.0
