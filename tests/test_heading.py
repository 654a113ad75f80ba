"""The balanced-heading yaw target (firmware_py/control/heading.py) and its config keys."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import MomentumConfig, load_config
from firmware_py.control import Reference, make_law
from firmware_py.control.heading import BalancedHeading, horizontal_momentum, wrap_pi, wrap_quarter
from firmware_py.errors import ConfigError
from firmware_py.model import AxisModel
from firmware_py.state_machine import State
from hil.robot.body import RobotFeatures, SimRobot, Throw

CFG = load_config(None)
P = CFG.robot
SHIPPED = Path(__file__).resolve().parent.parent / "config" / "agro.toml"
BALANCE = replace(MomentumConfig(), heading="balance", heading_load_fraction=0.0)
CAP = 2.0 * P.J_W_kgm2[1] * P.wheel_speed_limit_rad_s


def _rot(phi: float, theta: float, psi: float) -> np.ndarray:
    """Body → world rotation of MAVLink's ZYX Euler angles, R = Rz(ψ) Ry(θ) Rx(φ)."""
    cf, sf, ct, s_t, cp, sp = (math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta),
                               math.cos(psi), math.sin(psi))
    rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[ct, 0.0, s_t], [0.0, 1.0, 0.0], [-s_t, 0.0, ct]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cf, -sf], [0.0, sf, cf]])
    return rz @ ry @ rx


def _model(wheels: tuple[float, ...]) -> AxisModel:
    m = AxisModel.nominal(P)
    m.wheel_speed_rad_s[:] = wheels
    return m


_ang = st.floats(-1.2, 1.2)
_rate = st.floats(-4.0, 4.0)
_wheel = st.floats(-150.0, 150.0)


@settings(max_examples=200, deadline=None)
@given(st.lists(_ang, min_size=2, max_size=2), st.lists(_rate, min_size=3, max_size=3),
       st.lists(_wheel, min_size=4, max_size=4))
def test_horizontal_momentum_is_the_simulated_robots(att: list[float], rates: list[float],
                                                     wheels: list[float]) -> None:
    """(X, Y) against the HIL robot's own angular momentum (body inertia + the wheels' spin states, an
    independent model), the body's yaw momentum J1z r taken out, rotated to the heading frame."""
    r = SimRobot(P, RobotFeatures(dynamics="rigid", wheel_momentum=True), Throw(release_s=0.0, height_m=50.0),
                 [att[0], att[1], 0.0], rates)
    for i in range(4):
        r.set_wheel_speed(i, wheels[i])
    h = np.array(r.angular_momentum())
    h[2] -= r._j1(r.state)[2] * rates[2]
    want = _rot(att[0], att[1], 0.0) @ h
    m = _model(tuple(r.wheel_speed_rad_s()))
    x, y = horizontal_momentum([att[0], att[1], 0.3], rates, m, P.J_W_kgm2[1])
    assert x == pytest.approx(want[0], abs=1e-9) and y == pytest.approx(want[1], abs=1e-9)


def _pair_loads(hx: float, hy: float, heading_rad: float) -> tuple[float, float]:
    """|H·a_k| of each pair when the body is level at ``heading_rad`` (H given at heading 0)."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    bx, by = c * hx + s * hy, -s * hx + c * hy            # world → body (yaw only)
    d = math.radians(45.0)
    return abs(bx * math.sin(d) - by * math.cos(d)), abs(-bx * math.sin(-d) + by * math.cos(-d))


def test_target_is_the_heading_where_both_pairs_share_the_momentum() -> None:
    """Level body at rest, all momentum in pair 1's wheels (along its axle): the target settles at a
    heading where both pairs hold |H|/√2, 45° away, and moves there smoothly (≤ 2⁻⁷ of the gap per step)."""
    m = _model((100.0, 0.0, -100.0, 0.0))
    hx, hy = horizontal_momentum([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], m, P.J_W_kgm2[1])
    assert _pair_loads(hx, hy, 0.0)[1] == pytest.approx(0.0, abs=1e-12)      # at yaw 0: one pair only
    hd = BalancedHeading(BALANCE, P)
    ref = Reference()
    prev = None
    for _ in range(3000):
        hd.update([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], m, ref)
        if prev is not None:
            assert abs(ref.x[2] - prev) <= math.pi / 4 * 2.0 ** -7 + 1e-12
        prev = ref.x[2]
    # the body has not turned, so the momentum's direction is still the one at the start
    l1, l2 = _pair_loads(hx, hy, ref.x[2])
    assert l1 == pytest.approx(l2, rel=1e-6)
    assert l1 == pytest.approx(math.hypot(hx, hy) / math.sqrt(2.0), rel=1e-6)
    assert abs(abs(ref.x[2]) - math.pi / 4) < 1e-3


def test_little_momentum_keeps_yaw_zero() -> None:
    """Below heading_load_fraction of a pair's capacity the target is 0, as without the planner."""
    hd = BalancedHeading(replace(BALANCE, heading_load_fraction=0.5), P)
    m = _model((0.3 * 150.0, 0.0, -0.3 * 150.0, 0.0))     # 30 % of pair 1's capacity
    ref = Reference()
    for _ in range(200):
        hd.update([0.1, -0.2, 0.5], [0.0, 0.0, 0.0], m, ref)
        assert ref.x[2] == 0.0
    # 80 %: the target leaves 0
    m.wheel_speed_rad_s[:] = [0.8 * 150.0, 0.0, -0.8 * 150.0, 0.0]
    hd.update([0.1, -0.2, 0.5], [0.0, 0.0, 0.0], m, ref)
    assert ref.x[2] != 0.0


def test_no_wheel_measurement_no_target() -> None:
    hd = BalancedHeading(BALANCE, P)
    ref = Reference()
    hd.update([0.2, 0.1, 0.4], [1.0, 2.0, 0.5], _model((math.nan,) * 4), ref)
    assert ref.x[2] == 0.0 and math.isnan(hd.target_rad)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-math.pi, math.pi), min_size=3, max_size=3),
       st.lists(_rate, min_size=3, max_size=3), st.lists(_wheel, min_size=4, max_size=4), st.integers(1, 40))
def test_target_is_finite_and_on_the_headings_branch(att: list[float], rates: list[float],
                                                     wheels: list[float], n: int) -> None:
    """For any state the target is finite and within π of the heading (the yaw error the law sees
    never takes the long way round ±π)."""
    hd = BalancedHeading(BALANCE, P)
    ref = Reference()
    m = _model(tuple(wheels))
    for k in range(n):
        x = [att[0], att[1], wrap_pi(att[2] + 0.3 * k)]
        hd.update(x, rates, m, ref)
        assert math.isfinite(ref.x[2]) and abs(ref.x[2] - x[2]) <= math.pi + 1e-12


def test_wraps() -> None:
    for a in np.linspace(-10.0, 10.0, 201):
        q, p = wrap_quarter(float(a)), wrap_pi(float(a))
        assert abs(q) <= math.pi / 4 + 1e-12 and abs(p) <= math.pi + 1e-12
        assert round((a - q) / (math.pi / 2), 9) % 1 == 0 and round((a - p) / (2 * math.pi), 9) % 1 == 0


@pytest.mark.parametrize(("text", "message"), [
    ('heading = "north"', "control.momentum.heading: expected one of 'zero', 'balance', found 'north'"),
    ("heading_load_fraction = 1.5",
     "control.momentum.heading_load_fraction: expected a number <= 1, found 1.5"),
])
def test_heading_keys_are_checked(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "agro.toml"
    shipped = re.sub(r"\[control\.momentum\][^\[]*", "", SHIPPED.read_text())
    path.write_text(shipped + "\n[control.momentum]\n" + text + "\n")
    with pytest.raises(ConfigError) as ei:
        load_config(path)
    assert message in str(ei.value)


def test_fixed_point_law_matches_float_with_the_heading_target() -> None:
    """A campaign throw that steers the heading (throw 24 of seed 0), flown with it: float and fixed-point
    sbs stepped side by side on the flown states with the heading target recomputed alongside stay
    within 0.01 N·m every step, nothing saturating, and the target did leave 0."""
    from firmware_py import fixedpoint
    from hil.campaigns.campaign import CampaignSpec, campaign_scenario
    from hil.runners.lockstep import run_lockstep

    mom = replace(CFG.control.momentum, heading="balance")
    cfg = replace(CFG, control=replace(CFG.control, momentum=mom))
    spec = CampaignSpec(throws=25)
    t = spec.throw_list()[24]
    ser = run_lockstep(cfg, campaign_scenario(cfg, spec, t), "sbs", seed=t.seed).series
    fcfg = replace(cfg, control=replace(cfg.control, arithmetic="fixed"))
    fl, fx = make_law("sbs", cfg), make_law("sbs", fcfg)
    sf, sx = fl.new_state(), fx.new_state()
    hd = BalancedHeading(cfg.control.momentum, P)
    model = AxisModel.nominal(P)
    ref = Reference()
    a, b = [0.0] * 3, [0.0] * 3
    fixedpoint.SATURATION.reset()
    worst = top = 0.0
    for k in range(len(ser.t_ns)):
        if ser.state[k] != int(State.AIRBORNE):       # the firmware steps the law only then
            continue
        model.wheel_speed_rad_s[:] = ser.wheel_speed_rad_s[k]
        hd.update(ser.attitude_rad[k], ser.rates_rad_s[k], model, ref)
        top = max(top, abs(ref.x[2]))
        fl.step(ser.attitude_rad[k], ser.rates_rad_s[k], ref, model, sf, a)
        fx.step(ser.attitude_rad[k], ser.rates_rad_s[k], ref, model, sx, b)
        worst = max(worst, *(abs(a[i] - b[i]) for i in range(3)))
    assert worst <= 0.01 and fixedpoint.SATURATION.count == 0
    assert top > math.radians(5.0)


def test_target_returns_to_zero_when_the_budget_does_not_bind_and_stays_within_its_limit() -> None:
    """Not binding: the target decays to 0 (2⁻⁵ per step); heading_max_deg bounds it while binding."""
    m = _model((100.0, 0.0, -100.0, 0.0))
    hd = BalancedHeading(replace(BALANCE, heading_max_deg=10.0), P)
    ref = Reference()
    for _ in range(2000):
        hd.update([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], m, ref, True)
        assert abs(ref.x[2]) <= math.radians(10.0) + 1e-12
    assert abs(ref.x[2]) == pytest.approx(math.radians(10.0))
    t0 = ref.x[2]
    hd.update([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], m, ref, False)
    assert ref.x[2] == pytest.approx(t0 * (1.0 - 2.0 ** -5))
    for _ in range(1000):
        hd.update([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], m, ref, False)
    assert abs(ref.x[2]) < 1e-9
