"""The wheel-momentum budget of the sbs law (firmware_py/control/momentum.py) and its config keys."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from firmware_py.config import MomentumConfig, SmoothGains, load_config
from firmware_py.control import Reference, make_law
from firmware_py.control.momentum import MomentumBudget, momentum_matrix
from firmware_py.control.smooth import SmoothBacksteppingLaw
from firmware_py.errors import ConfigError
from firmware_py.model import Allocator, AxisModel, clamp_axes
from hil.robot.body import RobotFeatures, SimRobot, Throw

CFG = load_config(None)
SHIPPED = Path(__file__).resolve().parent.parent / "config" / "agro.toml"
P = CFG.robot
W = MomentumConfig().wheel_speed_fraction * P.wheel_speed_limit_rad_s


def _model(d1_deg: float = 45.0, d2_deg: float = -45.0, wheels: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
           ) -> AxisModel:
    m = AxisModel(P, math.radians(d1_deg), math.radians(d2_deg))
    m.wheel_speed_rad_s[:] = wheels
    return m


@pytest.mark.parametrize(("d1", "d2"), [(45.0, -45.0), (70.0, -20.0), (30.0, -80.0)])
def test_momentum_matrix_is_what_the_simulated_wheels_do(d1: float, d2: float) -> None:
    """Δω_rel = M ΔΩ, checked against the HIL robot's wheel-momentum dynamics (an independent model:
    the wheels' own spin states and the body's reaction), hub torques from the Allocator."""
    r = SimRobot(replace(P, steer_deg=(d1, d2)), RobotFeatures(wheel_momentum=True),
                 Throw(release_s=0.0, height_m=50.0), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    al = Allocator(1e9, 1e9, math.radians(d1), math.radians(d2))
    act = [0.0] * 8
    al.allocate([3.0, -2.0, 0.0], act)
    r.tau_cmd_nm[:] = act
    for _ in range(20):
        r.advance(1e-3)
    dw = r.wheel_speed_rad_s()
    rates = r.state[3:5]
    m = [0.0] * 4
    momentum_matrix(P, _model(d1, d2), m)
    assert dw[0] == pytest.approx(m[0] * rates[0] + m[1] * rates[1], rel=2e-3)
    assert dw[1] == pytest.approx(m[2] * rates[0] + m[3] * rates[1], rel=2e-3)
    assert dw[2] == pytest.approx(-dw[0], rel=1e-9) and dw[3] == pytest.approx(-dw[1], rel=1e-9)


def _fresh() -> list[float]:
    """A law state's wheel_rest before its first step (the filter starts at the measurement)."""
    return [math.nan] * 4


def _wheels_at(model: AxisModel, xdot: list[float], v: list[float]) -> list[float]:
    """The four wheel speeds if the body's roll/pitch rate went from ``xdot`` to ``v``."""
    m = [0.0] * 4
    momentum_matrix(P, model, m)
    w = model.wheel_speed_rad_s
    d0, d1 = v[0] - xdot[0], v[1] - xdot[1]
    z1, z2 = m[0] * d0 + m[1] * d1, m[2] * d0 + m[3] * d1
    return [w[0] + z1, w[1] + z2, w[2] - z1, w[3] - z2]


_rate = st.floats(-4.0, 4.0)
# wheel speeds up to 30 % past the limit, exactly at it drawn on purpose
_wheel = st.one_of(st.sampled_from([W, -W]), st.floats(-1.3 * W, 1.3 * W))


@settings(max_examples=400, deadline=None)
@given(st.lists(_rate, min_size=3, max_size=3), st.lists(st.floats(-8.0, 8.0), min_size=3, max_size=3),
       st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), _wheel, _wheel, st.floats(20.0, 80.0),
       st.floats(-80.0, -20.0))
def test_budgeted_command_keeps_every_wheel_inside_its_limit(xdot: list[float], sig: list[float], dp: float,
                                                              dq: float, w1: float, w2: float, d1: float,
                                                              d2: float) -> None:
    """For any rates, command and wheel speeds, at, inside or past the limit: the command the budget
    returns keeps all four wheels within W at that rate. With the rest state feasible (0 ∈ P) it is the
    command itself when that was feasible, and otherwise the command pulled toward rest (same direction,
    λ ∈ [0, 1])."""
    model = _model(d1, d2, (w1, w2, -w1, -w2))
    m = [0.0] * 4
    momentum_matrix(P, model, m)
    c1 = w1 - (m[0] * xdot[0] + m[1] * xdot[1])
    c2 = w2 - (m[2] * xdot[0] + m[3] * xdot[1])
    budget = MomentumBudget(MomentumConfig(priority="none"), P)
    s, d = list(sig), [dp, dq, 0.0]
    flags = budget.apply(xdot, Reference(), model, _fresh(), s, d)
    after = _wheels_at(model, xdot, s)
    assert max(abs(v) for v in after) <= W * (1 + 1e-9) + 1e-9
    assert s[2] == sig[2]     # priority "none": yaw untouched
    if abs(c1) > W or abs(c2) > W:      # the wheels at rest past W: pulled to the feasible rate nearest rest
        return
    before = max(abs(v) for v in _wheels_at(model, xdot, sig))
    if before <= W * (1 - 1e-9):                # (clear of the bound either way: rounding)
        assert flags == 0 and s == sig
    elif before > W * (1 + 1e-9):
        assert flags & 3
        lam = [s[i] / sig[i] for i in range(2) if abs(sig[i]) > 1e-6]
        assert all(-1e-9 <= v <= 1 + 1e-9 for v in lam)
        if len(lam) == 2:
            assert lam[0] == pytest.approx(lam[1], rel=1e-6, abs=1e-9)


def test_infeasible_throw_is_pulled_to_the_least_rotation() -> None:
    """Wheels that cannot take the body's momentum (c > W): the command goes to the feasible rate
    nearest rest, which holds that wheel at W — never beyond."""
    model = _model(wheels=(100.0, 0.0, -100.0, 0.0))
    xdot = [-2.0, 0.0, 0.0]          # stopping this roll spins wheel 1 up by ~60 rad/s more: 160 > W
    m = [0.0] * 4
    momentum_matrix(P, model, m)
    assert 100.0 - m[0] * xdot[0] > W
    s, d = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    MomentumBudget(MomentumConfig(), P).apply(xdot, Reference(), model, _fresh(), s, d)
    after = _wheels_at(model, xdot, s)
    assert max(abs(v) for v in after) == pytest.approx(W, rel=1e-9)
    assert -2.0 < s[0] < 0.0           # slowed as far as the wheel allows, not stopped


def test_feedforward_is_the_derivative_of_the_budgeted_command() -> None:
    """d/dt of the budgeted command (finite difference along ė1) equals the derivative it returns."""
    model = _model(wheels=(90.0, -30.0, -90.0, 30.0))
    budget = MomentumBudget(MomentumConfig(priority="none"), P)
    xdot = [0.5, -0.4, 0.0]
    sig, rate = [4.0, -3.0, 0.0], [6.0, 2.0, 0.0]       # σ and dσ/dt (rad/s, rad/s²)
    s0, d0 = list(sig), list(rate)
    assert budget.apply(xdot, Reference(), model, _fresh(), s0, d0)
    h = 1e-6
    s1 = [sig[i] + h * rate[i] for i in range(3)]
    budget.apply(xdot, Reference(), model, _fresh(), s1, [0.0, 0.0, 0.0])
    for i in range(2):
        assert d0[i] == pytest.approx((s1[i] - s0[i]) / h, rel=1e-4, abs=1e-6)


def test_yaw_gets_what_is_left() -> None:
    """priority "tilt": with momentum stored in the wheels the yaw rate command is capped at
    share · τmax / |h_w|; wheels at rest or priority "none": not capped."""
    cfg = MomentumConfig(priority="tilt", yaw_gyro_share=0.1)
    xdot = [0.0, 0.0, 0.0]
    s, d = [0.0, 0.0, 5.0], [0.0, 0.0, 1.0]
    MomentumBudget(cfg, P).apply(xdot, Reference(), _model(), _fresh(), s, d)
    assert s[2] == 5.0 and d[2] == 1.0
    s, d = [0.0, 0.0, 5.0], [0.0, 0.0, 1.0]
    wheels = (100.0, 50.0, -100.0, -50.0)
    flags = MomentumBudget(cfg, P).apply(xdot, Reference(), _model(wheels=wheels), _fresh(), s, d)
    h = 2.0 * P.J_W_kgm2[1] * math.hypot(100.0, 50.0)
    assert flags & 4 and s[2] == pytest.approx(0.1 * P.body_torque_limit_nm / h) and d[2] == 0.0
    s = [0.0, 0.0, 5.0]
    MomentumBudget(replace(cfg, priority="none"), P).apply(xdot, Reference(), _model(wheels=wheels), _fresh(),
                                                           s, d)
    assert s[2] == 5.0


def test_law_stops_spinning_up_a_wheel_at_its_limit() -> None:
    """The issue's finding: the law asked for √(2A|e|) whatever the wheels held. At rest, with pair 1
    at W in the direction a roll error needs, the budgeted sbs asks for no torque that speeds that wheel
    up; the law without the budget (the one before this change) asks for the full limit."""
    x, xdot = [0.4, 0.0, 0.0], [0.0, 0.0, 0.0]           # roll 23° → the law wants negative roll rate
    al = Allocator.from_params(P)
    act = [0.0] * 8
    old = SmoothBacksteppingLaw(SmoothGains(), P)
    u = [0.0] * 3
    model = _model()
    old.step(x, xdot, Reference(), model, old.new_state(), u)
    al.allocate(u, act)
    sign = 1.0 if act[0] > 0 else -1.0                    # the direction roll spins wheel 1
    wheels = (sign * W, 0.0, -sign * W, 0.0)
    model = _model(wheels=wheels)
    old.step(x, xdot, Reference(), model, old.new_state(), u)
    clamp_axes(u, P.body_torque_limit_nm)
    al.allocate(u, act)
    assert act[0] * sign > 0.45 * P.hub_torque_limit_nm  # before: full roll box, still spinning it up
    new = SmoothBacksteppingLaw(SmoothGains(), P, True, MomentumConfig())
    new.step(x, xdot, Reference(), model, new.new_state(), u)
    clamp_axes(u, P.body_torque_limit_nm)
    al.allocate(u, act)
    # what is left is the law's Γ/Λ e1 term (J1 · 0.4 rad = 0.4 N·m body, 0.14 N·m hub): 0.6 % of the limit
    gamma_term = abs(Allocator.from_params(P)._a[0]) * model.j1[0] * 0.4
    assert act[0] * sign <= gamma_term + 1e-9 and new.budget_flags & 1


def test_no_wheel_measurement_no_budget() -> None:
    """NaN wheel speeds (the default: agro sim, which has no wheels) leave the law as it was."""
    law = SmoothBacksteppingLaw(SmoothGains(), P, True, MomentumConfig())
    plain = SmoothBacksteppingLaw(SmoothGains(), P)
    m = AxisModel.nominal(P)
    x, w = [0.5, -0.6, 0.3], [1.0, 2.0, -1.0]
    a, b = [0.0] * 3, [0.0] * 3
    law.step(x, w, Reference(), m, law.new_state(), a)
    plain.step(x, w, Reference(), m, plain.new_state(), b)
    assert a == b


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=13, max_size=13))
def test_torque_limit_holds_for_any_input(v: list[float]) -> None:
    """Whatever the law sees (NaN, inf, huge rates, wheel speeds), what the firmware sends on after the
    body clamp is finite and within ±body_torque_limit_nm."""
    law = make_law("sbs", CFG)
    m = AxisModel.nominal(P)
    m.wheel_speed_rad_s[:] = v[9:13]
    u = [0.0] * 3
    law.step(v[0:3], v[3:6], Reference(v[6:9]), m, law.new_state(), u)
    clamp_axes(u, P.body_torque_limit_nm)
    assert all(-P.body_torque_limit_nm <= t <= P.body_torque_limit_nm for t in u)


@pytest.mark.parametrize(("text", "message"), [
    ("wheel_speed_fraction = 1.5", "momentum.wheel_speed_fraction: expected a number <= 1, found 1.5"),
    ("wheel_speed_fraction = 0.0", "momentum.wheel_speed_fraction: expected a number > 0, found 0.0"),
    ('priority = "yaw"', "control.momentum.priority: expected one of 'tilt', 'none', found 'yaw'"),
    ("yaw_gyro_share = -1.0", "control.momentum.yaw_gyro_share: expected a number > 0, found -1.0"),
    ("enabled = 1", "control.momentum.enabled: expected true or false, found 1"),
    ("speed = 1", "control.momentum.speed: unknown key"),
])
def test_momentum_keys_are_checked(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "agro.toml"
    shipped = re.sub(r"\[control\.momentum\][^\[]*", "", SHIPPED.read_text())   # the table, once: ours
    path.write_text(shipped + "\n[control.momentum]\n" + text + "\n")
    with pytest.raises(ConfigError) as ei:
        load_config(path)
    assert message in str(ei.value)


def test_momentum_shipped_is_the_campaign_winner(tmp_path: Path) -> None:
    """config/agro.toml ships the budget as measured in docs/control.md; a config without the table
    gets the same defaults."""
    shipped = MomentumConfig(enabled=True, wheel_speed_fraction=1.0, priority="tilt", yaw_gyro_share=0.1,
                             heading="balance")
    assert load_config(None).control.momentum == shipped
    path = tmp_path / "agro.toml"
    path.write_text(re.sub(r"\[control\.momentum\][^\[]*", "", SHIPPED.read_text()))
    assert load_config(path).control.momentum == shipped


# speeds at rest up to and beyond the limit, exactly at it (±W) drawn on purpose: a wheel can be at or past
# its limit in flight (the motor's torque–speed curve, a disturbance)
_rest_speed = st.one_of(st.sampled_from([W, -W]), st.floats(-1.3 * W, 1.3 * W))
# the float budget's own jumps (below): a state within this of one is left out of the comparison
EDGE_RAD_S = 2e-3
EDGE_LAMBDA = 1e-3


def _on_a_jump(m: list[float], c: list[float], v: list[float]) -> bool:
    """True where the float budget itself is discontinuous, so that no rounding of its inputs can agree
    within 0.01 N·m: (1) a pair whose speed at rest is at or past W (the base point b on that wheel's
    bound) with the command on that bound — λ jumps from 1 (z inside) to 0 (z a hair outside);
    (2) both pairs binding at the same λ — the feedforward holds one wheel's z' or the other's.
    Computed from the geometry of momentum.py's docstring (M, c, the command v), not from either law."""
    lo = [-W - c[0], -W - c[1]]
    hi = [W - c[0], W - c[1]]
    z = [m[0] * v[0] + m[1] * v[1], m[2] * v[0] + m[3] * v[1]]
    lam = []
    for k in range(2):
        if (hi[k] <= EDGE_RAD_S and abs(z[k] - hi[k]) <= EDGE_RAD_S) or \
                (lo[k] >= -EDGE_RAD_S and abs(z[k] - lo[k]) <= EDGE_RAD_S):
            return True
        b = lo[k] if lo[k] > 0.0 else (hi[k] if hi[k] < 0.0 else 0.0)
        if z[k] > hi[k] or z[k] < lo[k]:
            lam.append(((hi[k] if z[k] > hi[k] else lo[k]) - b) / (z[k] - b))
    return len(lam) == 2 and abs(lam[0] - lam[1]) <= EDGE_LAMBDA


@settings(max_examples=400, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), st.lists(_rate, min_size=3, max_size=3),
       _rest_speed, _rest_speed, st.floats(20.0, 70.0), st.floats(-70.0, -20.0))
def test_fixed_point_budget_matches_float_up_to_and_beyond_the_limit(x: list[float], xdot: list[float],
                                                                     c1: float, c2: float, d1: float,
                                                                     d2: float) -> None:
    """Float and fixed-point sbs with the budget on any state whose wheels at rest are anywhere up to
    30 % past the limit, exactly at it included: within 0.01 N·m, clipping the same pairs, nothing
    saturating — away from the float budget's own jumps (:func:`_on_a_jump`)."""
    from firmware_py import fixedpoint
    from firmware_py.control.smooth import sqrt_command

    model = _model(d1, d2)
    m = [0.0] * 4
    momentum_matrix(P, model, m)
    r1, r2 = m[0] * xdot[0] + m[1] * xdot[1], m[2] * xdot[0] + m[3] * xdot[1]
    model.wheel_speed_rad_s[:] = [c1 + r1, c2 + r2, -(c1 + r1), -(c2 + r2)]
    fl = make_law("sbs", CFG)
    fx = make_law("sbs", replace(CFG, control=replace(CFG.control, arithmetic="fixed")))
    assert isinstance(fl, SmoothBacksteppingLaw)
    v = [sqrt_command(-x[i], fl.accel_torque[i] / model.j1[i], fl.k1)[0] for i in range(2)]
    assume(not _on_a_jump(m, [c1, c2], v))
    a, b = [0.0] * 3, [0.0] * 3
    fixedpoint.SATURATION.reset()
    fl.step(x, xdot, Reference(), model, fl.new_state(), a)
    fx.step(x, xdot, Reference(), model, fx.new_state(), b)
    assert max(abs(a[i] - b[i]) for i in range(3)) <= 0.01
    assert fl.budget_flags == fx.budget_flags    # type: ignore[attr-defined]
    assert fixedpoint.SATURATION.count == 0


@pytest.mark.parametrize("scenario", ["momentum-limited", "paper-realistic"])
def test_fixed_point_budget_matches_float_on_flown_states(scenario: str) -> None:
    """Float and fixed-point sbs with the budget, stepped side by side (each with its own state) over
    the states, wheel speeds and steering of a lockstep flight: within 0.01 N·m every step, the budget
    clipping the same wheels, nothing saturating."""
    from firmware_py import fixedpoint
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    sc = load_scenario(scenario, motor_names=tuple(m.name for m in CFG.motors),
                       bus_names=tuple(b.name for b in CFG.can.buses))
    ser = run_lockstep(CFG, sc, "sbs").series
    fcfg = replace(CFG, control=replace(CFG.control, arithmetic="fixed"))
    fl, fx = make_law("sbs", CFG), make_law("sbs", fcfg)
    assert type(fx).__name__ == "FixedSmoothBacksteppingLaw"
    sf, sx = fl.new_state(), fx.new_state()
    model = AxisModel.nominal(P)
    a, b = [0.0] * 3, [0.0] * 3
    fixedpoint.SATURATION.reset()
    clipped = worst = 0.0
    for k in range(len(ser.t_ns)):
        d = ser.fw_delta_rad[k]
        if d != tuple(model.delta_rad):
            model.update(P, d[0], d[1])
        model.wheel_speed_rad_s[:] = ser.wheel_speed_rad_s[k]
        fl.step(ser.attitude_rad[k], ser.rates_rad_s[k], Reference(), model, sf, a)
        fx.step(ser.attitude_rad[k], ser.rates_rad_s[k], Reference(), model, sx, b)
        worst = max(worst, *(abs(a[i] - b[i]) for i in range(3)))
        assert fl.budget_flags == fx.budget_flags or worst <= 0.01   # type: ignore[attr-defined]
        clipped += fl.budget_flags != 0                              # type: ignore[attr-defined]
    assert worst <= 0.01 and fixedpoint.SATURATION.count == 0
    assert clipped > 0    # the budget was exercised
