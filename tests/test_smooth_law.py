"""Saturation-aware backstepping (sbs): the virtual rate command, the law, and the shipped config flying."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_py.config import SmoothGains, load_config
from firmware_py.control import Reference, make_law
from firmware_py.control.backstepping import BacksteppingLaw
from firmware_py.control.smooth import SmoothBacksteppingLaw, sqrt_command
from firmware_py.model import AxisModel
from hil.runners.lockstep import run_lockstep
from hil.runners.offline import simulate
from hil.scenario import load_scenario

CFG = load_config(None)


def _ptos(e: float, accel: float, k1: float) -> float:
    """The curve written out independently: √(2A|e|) shifted down to meet the line k1 e with equal slope."""
    e0 = accel / (2 * k1 * k1)
    if abs(e) <= e0:
        return k1 * e
    return math.copysign(math.sqrt(2 * accel * abs(e)) - accel / (2 * k1), e)


@given(st.floats(-3.0, 3.0), st.floats(1.0, 100.0), st.floats(1.0, 60.0))
def test_sqrt_command_shape(e: float, accel: float, k1: float) -> None:
    s, ds = sqrt_command(e, accel, k1)
    assert s == pytest.approx(_ptos(e, accel, k1), abs=1e-12)
    assert sqrt_command(-e, accel, k1)[0] == pytest.approx(-s, abs=1e-12)       # odd
    assert 0.0 < ds <= k1 + 1e-12                                              # slope ≤ k1
    assert abs(s) <= k1 * abs(e) + 1e-12 and abs(s) <= math.sqrt(2 * accel * abs(e)) + 1e-12
    h = 1e-7
    if abs(e) > 1e-5:   # derivative matches a central difference
        num = (sqrt_command(e + h, accel, k1)[0] - sqrt_command(e - h, accel, k1)[0]) / (2 * h)
        assert ds == pytest.approx(num, rel=1e-5)


@given(st.floats(1.0, 100.0), st.floats(1.0, 60.0))
def test_sqrt_command_is_c1_at_the_joint(accel: float, k1: float) -> None:
    e0 = accel / (2 * k1 * k1)
    lo, hi = sqrt_command(e0 * (1 - 1e-9), accel, k1), sqrt_command(e0 * (1 + 1e-9), accel, k1)
    assert lo[0] == pytest.approx(k1 * e0, rel=1e-6) and hi[0] == pytest.approx(k1 * e0, rel=1e-6)
    assert lo[1] == pytest.approx(k1, rel=1e-6) and hi[1] == pytest.approx(k1, rel=1e-6)


def test_no_authority_no_braking_curve() -> None:
    assert sqrt_command(0.3, 0.0, 25.0) == (0.0, 0.0)


def test_braking_curve_far_out() -> None:
    """On σ's curve the law's σ' ė1 term is the braking deceleration (ė1 = −σ → σ'σ): here
    A (1 − A / (2 k1 r)), r = √(2A|e|); the earlier rounding √(2A|e| + c²) − c gave A (r − c) / r."""
    accel, k1, e = 74.0, 25.0, 0.3
    s, ds = sqrt_command(e, accel, k1)
    r = math.sqrt(2 * accel * e)
    assert ds * s == pytest.approx(accel * (1 - accel / (2 * k1 * r)), rel=1e-12)
    c = accel / k1
    r_old = math.sqrt(2 * accel * e + c * c)
    assert ds * s > 0.75 * accel > 1.25 * accel * (r_old - c) / r_old    # 0.78 A vs 0.59 A


def test_near_target_it_is_backstepping_with_k1() -> None:
    g = SmoothGains(k1=25.0, k2=80.0)
    law = SmoothBacksteppingLaw(g, CFG.robot)
    bs = BacksteppingLaw(replace(CFG.control.bs, k1=25.0, k2=80.0), CFG.control.period_s)
    model = AxisModel.nominal(CFG.robot)
    x, w = [1e-6, -2e-6, 3e-6], [1e-4, 2e-4, -1e-4]
    u1, u2 = [0.0] * 3, [0.0] * 3
    law.step(x, w, Reference(), model, law.new_state(), u1)
    bs.step(x, w, Reference(), model, bs.new_state(), u2)
    assert u1 == pytest.approx(u2, rel=1e-4)


def test_ideal_throw_settles_within_371_ms_in_sim() -> None:
    s = simulate(CFG, "sbs").summary(False)
    assert s["settle_ms"]["1"] is not None and s["settle_ms"]["1"] <= 371.0  # type: ignore[index,operator]


@pytest.mark.parametrize("scenario", ["paper", "paper-realistic", "tumbling", "inertia-plus20",
                                      "inertia-minus20", "steering-free", "imu-latency",
                                      "steering-reconfig", "steering-reconfig-fixed", "chatter-corner",
                                      "momentum-limited"])
def test_shipped_law_meets_the_expected_outcome(scenario: str) -> None:
    assert CFG.control.law == "sbs" and CFG.control.estimator.kind == "kalman"
    sc = load_scenario(scenario, motor_names=tuple(m.name for m in CFG.motors),
                       bus_names=tuple(b.name for b in CFG.can.buses))
    s = run_lockstep(CFG, sc, CFG.control.law).summary()
    assert s["passed"], s["why"]
    if scenario == "paper":   # the ideal throw: 1° within 371 ms in lockstep HIL too
        assert s["settle_ms"]["1"] is not None and s["settle_ms"]["1"] <= 371.0


def test_fixed_point_law_flies_the_realistic_throw() -> None:
    cfg = replace(CFG, control=replace(CFG.control, arithmetic="fixed"))
    sc = load_scenario("paper-realistic", motor_names=tuple(m.name for m in cfg.motors),
                       bus_names=tuple(b.name for b in cfg.can.buses))
    s = run_lockstep(cfg, sc, "sbs").summary()
    assert s["passed"], s["why"]
    assert type(make_law("sbs", cfg)).__name__ == "FixedSmoothBacksteppingLaw"


def test_available_torque_box_and_actuators() -> None:
    from firmware_py.control.smooth import available_torque_nm

    p = CFG.robot
    assert available_torque_nm(p, True) == (p.body_torque_limit_nm,) * 3
    r, q, y = available_torque_nm(p, False)
    # ±45°: 2 τ_hub (sin 45° + sin 45°) = 2√2 τ_hub for roll and pitch; 4 τ_steer for yaw
    assert r == pytest.approx(2 * math.sqrt(2) * p.hub_torque_limit_nm)
    assert q == pytest.approx(2 * math.sqrt(2) * p.hub_torque_limit_nm)
    assert y == pytest.approx(4 * p.steer_torque_limit_nm)


def test_without_the_box_the_braking_curve_follows_the_measured_steering() -> None:
    """body_box = false: A_roll = accel_fraction · 2 τ_hub |sin δ1 − sin δ2| / J1 at the model's δ (the
    measured steering), so a spread widened to 160° brakes harder than the configured 90° would."""
    from firmware_py.control.smooth import available_torque_nm

    g, p = CFG.control.sbs, CFG.robot
    law = SmoothBacksteppingLaw(g, p, body_box=False)
    model = AxisModel.nominal(p)
    d1, d2 = math.radians(80.0), math.radians(-80.0)
    model.update(p, d1, d2)
    x, w = [0.3, 0.0, 0.0], [-4.0, 0.0, 0.0]
    u = [0.0] * 3
    law.step(x, w, Reference(), model, law.new_state(), u)
    tau = available_torque_nm(p, False, d1, d2)
    assert tau[0] == pytest.approx(2 * p.hub_torque_limit_nm * 2 * math.sin(d1))
    j1 = model.j1[0]
    s, ds = sqrt_command(-0.3, g.accel_fraction * tau[0] / j1, g.k1)
    expect = j1 * (g.gamma / g.lambda_ * -0.3 + ds * 4.0 + g.k2 * (4.0 + s))
    assert u[0] == pytest.approx(expect, rel=1e-12)
    s90, _ = sqrt_command(-0.3, g.accel_fraction * available_torque_nm(p, False)[0] / j1, g.k1)
    assert abs(s) > 1.1 * abs(s90)                           # 89.5 vs 64.3 N·m: a faster rate allowed


def _fly(scenario: str, cfg: object = CFG) -> dict[str, object]:
    sc = load_scenario(scenario, motor_names=tuple(m.name for m in CFG.motors),
                       bus_names=tuple(b.name for b in CFG.can.buses))
    return run_lockstep(cfg, sc, CFG.control.law).summary()   # type: ignore[arg-type]


def test_chatter_corner_is_smooth_with_the_latency_predicted() -> None:
    """−40 % inertia and 10 ms IMU latency: with the estimator predicting over the measured sample
    age the shipped law flies it with TV ≤ 1 N·m/ms and ≤ 4 reversals per axis (the goal;
    predicting over the fixed 2 ms of control.estimator.latency_ms only, it had TV 1.57, 9–11
    reversals)."""
    s = _fly("chatter-corner")
    assert s["passed"], s["why"]
    assert max(s["torque_tv_nm_per_ms"]) <= 1.0 and max(s["torque_reversals"]) <= 4   # type: ignore[arg-type]


def test_momentum_limited_throw_lands_only_with_the_budget() -> None:
    """The momentum-limited throw (hil/scenarios/momentum-limited.toml): the law without the wheel
    budget ([control.momentum] enabled = false, sbs as it was before) runs a wheel into its limit
    and lands tilted; with the budget it lands upright."""
    s = _fly("momentum-limited")
    assert s["passed"], s["why"]
    off = replace(CFG, control=replace(CFG.control, momentum=replace(CFG.control.momentum, enabled=False)))
    old = _fly("momentum-limited", off)
    assert not old["passed"]
