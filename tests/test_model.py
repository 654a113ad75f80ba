"""Model: J1, J2, Coriolis and the Jacobian against hand computation; allocation properties."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.model import Allocator, AxisModel, body_torque, clamp_axes, coriolis_accel, j2_kgm2, jacobian

R2 = math.sqrt(2.0)


def test_j1_j2_match_hand_computation(cfg: Any) -> None:
    m = AxisModel.nominal(cfg.robot)
    # J1x = 0.662 + 0.3055 + 2·0.006565·(cos45° + cos(−45°)) = 0.9675 + 0.013130·√2
    assert m.j1[0] == pytest.approx(0.9675 + 0.01313 * R2, abs=1e-12)
    assert m.j1[0] == pytest.approx(0.98607, abs=5e-6)            # docs/design.md §3
    assert m.j1[1] == pytest.approx(0.940 + 0.4103, abs=1e-12)    # sin terms cancel at ±45°
    assert m.j1[2] == 1.448
    assert j2_kgm2(cfg.robot) == pytest.approx((-0.8135, 0.3757, -0.278), abs=1e-12)
    assert m.inv_j1[1] == pytest.approx(1 / 1.3503)
    assert m.coriolis[2] == pytest.approx(-0.278 / 1.448)


def test_j1_follows_steering(cfg: Any) -> None:
    m = AxisModel.at(cfg.robot, 0.0, 0.0)  # wheels straight: cos terms = 2
    assert m.j1[0] == pytest.approx(0.9675 + 4 * 0.006565)
    m.update(cfg.robot, math.pi / 2, math.pi / 2)  # in place: sin terms = 2
    assert m.j1[1] == pytest.approx(1.3503 + 4 * 0.006565)
    assert m.j1[0] == pytest.approx(0.9675)


def test_coriolis_accel_formula(cfg: Any) -> None:
    m = AxisModel.nominal(cfg.robot)
    out = [0.0] * 3
    coriolis_accel(m.coriolis, (1.0, 2.0, 3.0), out)
    j2 = j2_kgm2(cfg.robot)
    assert out == pytest.approx([j2[0] * 6 / m.j1[0], j2[1] * 3 / m.j1[1], j2[2] * 2 / m.j1[2]])


def test_jacobian_at_45() -> None:
    j = jacobian(math.radians(45), math.radians(-45))
    flat = [v for row in j for v in row]
    assert flat == pytest.approx([R2, R2, 0, -R2, R2, 0, 0, 0, 4])


def test_paper_box_is_exactly_feasible_at_45(cfg: Any) -> None:
    """hub limit 32.1521/√2 makes the corner |τx| = |τy| = 32.1521 reachable unscaled."""
    alloc = Allocator.from_params(cfg.robot)
    out = [0.0] * 8
    lim = cfg.robot.body_torque_limit_nm
    s = alloc.allocate([lim, lim, lim], out)
    assert s == pytest.approx(1.0, abs=1e-6)
    assert max(abs(v) for v in out[:4]) == pytest.approx(cfg.robot.hub_torque_limit_nm, rel=1e-5)


angle = st.floats(min_value=-math.pi / 2, max_value=math.pi / 2, allow_nan=False)
torque = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(d1=angle, d2=angle, tx=torque, ty=torque, tz=torque)
def test_allocation_never_exceeds_actuator_limits(cfg: Any, d1: float, d2: float, tx: float, ty: float,
                                                  tz: float) -> None:
    alloc = Allocator.from_params(cfg.robot)
    alloc.set_steering(d1, d2)
    out = [0.0] * 8
    s = alloc.allocate([tx, ty, tz], out)
    assert 0.0 <= s <= 1.0
    hub, steer = cfg.robot.hub_torque_limit_nm, cfg.robot.steer_torque_limit_nm
    assert all(abs(v) <= hub * (1 + 1e-12) for v in out[:4])
    assert all(abs(v) <= steer * (1 + 1e-12) for v in out[4:])
    assert out[2] == -out[0] and out[3] == -out[1]  # cross-symmetric application


@settings(max_examples=300, deadline=None)
@given(d1=angle, d2=angle, tx=torque, ty=torque, tz=torque)
def test_allocation_inverts_the_jacobian_and_preserves_direction(cfg: Any, d1: float, d2: float, tx: float,
                                                                 ty: float, tz: float) -> None:
    alloc = Allocator.from_params(cfg.robot)
    alloc.set_steering(d1, d2)
    if alloc.singular:
        return
    out = [0.0] * 8
    s = alloc.allocate([tx, ty, tz], out)
    achieved = body_torque(d1, d2, out)
    scale = max(1.0, abs(tx), abs(ty), abs(tz))
    # J_τ · allocate(τ) = s · τ : identity where feasible (s = 1), same direction otherwise
    for a, want in zip(achieved, (tx, ty, tz), strict=True):
        assert a == pytest.approx(s * want, abs=1e-9 * scale / max(abs(math.sin(d1 - d2)), 1e-3))


@settings(max_examples=200, deadline=None)
@given(d1=angle, d2=angle, tx=torque, ty=torque, tz=torque)
def test_uncoupled_yaw_scales_roll_pitch_only(cfg: Any, d1: float, d2: float, tx: float, ty: float,
                                              tz: float) -> None:
    """coupled_yaw=False (control.body_box = false): s comes from the hubs, scales roll/pitch only;
    yaw is τz/4 per joint, clamped on its own at the joint limit."""
    alloc = Allocator.from_params(cfg.robot, coupled_yaw=False)
    alloc.set_steering(d1, d2)
    if alloc.singular:
        return
    out = [0.0] * 8
    s = alloc.allocate([tx, ty, tz], out)
    steer = cfg.robot.steer_torque_limit_nm
    assert out[4:] == [max(-steer, min(steer, 0.25 * tz))] * 4
    assert all(abs(v) <= cfg.robot.hub_torque_limit_nm * (1 + 1e-12) for v in out[:4])
    achieved = body_torque(d1, d2, out)
    scale = max(1.0, abs(tx), abs(ty))
    for a, want in zip(achieved[:2], (tx, ty), strict=True):
        assert a == pytest.approx(s * want, abs=1e-9 * scale / max(abs(math.sin(d1 - d2)), 1e-3))


def test_singular_steering_is_flagged_and_bounded(cfg: Any) -> None:
    alloc = Allocator.from_params(cfg.robot)
    alloc.set_steering(0.3, 0.3)
    assert alloc.singular
    out = [0.0] * 8
    s = alloc.allocate([10.0, -10.0, 0.0], out)
    assert s < 1.0 and all(abs(v) <= cfg.robot.hub_torque_limit_nm for v in out[:4])


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3))
def test_clamp_axes_bounds_everything(u: list[float]) -> None:
    clamp_axes(u, 32.1521)
    assert all(-32.1521 <= v <= 32.1521 for v in u)
