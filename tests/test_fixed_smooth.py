"""Fixed-point saturation-aware backstepping against the float law (≤ 0.01 N·m)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from firmware_py.config import load_config
from firmware_py.control import Reference, make_law
from firmware_py.control.fixed_smooth import FixedSmoothBacksteppingLaw
from firmware_py.control.smooth import SmoothBacksteppingLaw
from firmware_py.feedback import allocation_conditioning
from firmware_py.fixedpoint import SATURATION
from firmware_py.model import AxisModel

CFG = load_config(None)
FLOAT = SmoothBacksteppingLaw(CFG.control.sbs, CFG.robot)
FIXED = FixedSmoothBacksteppingLaw(CFG.control.sbs, CFG.robot)
FLOAT_NB = SmoothBacksteppingLaw(CFG.control.sbs, CFG.robot, body_box=False)
FIXED_NB = FixedSmoothBacksteppingLaw(CFG.control.sbs, CFG.robot, body_box=False)
TOL_NM = 0.01
W = CFG.imu.max_rate_rad_s

angle = st.floats(-math.pi, math.pi)
rate = st.floats(-W, W)
steer = st.floats(-math.radians(80.0), math.radians(80.0))


def _flyable(d1: float, d2: float) -> bool:
    """Steering the firmware flies with: below robot.min_allocation_conditioning it refuses to arm
    and faults in flight (firmware_py/feedback.py), so the law never runs there (near δ1 = δ2 the
    authority constants become tiny and the comparison would be of a state that cannot occur)."""
    return allocation_conditioning(d1, d2) >= CFG.robot.min_allocation_conditioning


def _both(x: list[float], w: list[float], model: AxisModel, ref: Reference | None = None
          ) -> tuple[list[float], list[float]]:
    ref = ref or Reference()
    uf, uq = [0.0] * 3, [0.0] * 3
    FLOAT.step(x, w, ref, model, FLOAT.new_state(), uf)
    FIXED.step(x, w, ref, model, FIXED.new_state(), uq)
    return uf, uq


@settings(max_examples=400, deadline=None)
@given(st.lists(angle, min_size=3, max_size=3), st.lists(rate, min_size=3, max_size=3), steer, steer)
def test_fixed_matches_float(x: list[float], w: list[float], d1: float, d2: float) -> None:
    assume(_flyable(d1, d2))
    model = AxisModel.nominal(CFG.robot)
    model.update(CFG.robot, d1, d2)
    SATURATION.reset()
    uf, uq = _both(x, w, model)
    assert max(abs(a - b) for a, b in zip(uf, uq, strict=True)) <= TOL_NM
    assert SATURATION.count == 0


@settings(max_examples=300, deadline=None)
@given(st.lists(angle, min_size=3, max_size=3), st.lists(rate, min_size=3, max_size=3), steer, steer,
       st.floats(0.05, 1.0))
@example([0.125, 0.0, 0.0], [30.0, 0.0, 0.0], 1.03125, 0.75, 0.0625)
def test_fixed_matches_float_without_the_box(x: list[float], w: list[float], d1: float, d2: float,
                                            scale: float) -> None:
    """body_box = false: the braking deceleration follows the model's steering; the fixed law's state,
    requantized once at the configured steering, must follow when δ moves (J1 alone may not change)."""
    assume(_flyable(d1, d2))
    model = AxisModel.nominal(CFG.robot)
    stq = FIXED_NB.new_state()
    xs = [v * scale for v in x]
    uq0 = [0.0] * 3
    FIXED_NB.step(xs, w, Reference(), model, stq, uq0)   # quantized at ±45°
    model.update(CFG.robot, d1, d2)
    SATURATION.reset()
    uf, uq = [0.0] * 3, [0.0] * 3
    FLOAT_NB.step(xs, w, Reference(), model, FLOAT_NB.new_state(), uf)
    FIXED_NB.step(xs, w, Reference(), model, stq, uq)
    # Without the box the law's raw output can be thousands of N·m (hypothesis: 2 979 N·m at 30 rad/s),
    # which the limits clip to body_torque_limit_nm before anything is commanded: what flies agrees
    # within 0.01 N·m, the raw value within its Q format's relative resolution.
    lim = CFG.robot.body_torque_limit_nm
    assert max(abs(_clip(a, lim) - _clip(b, lim)) for a, b in zip(uf, uq, strict=True)) <= TOL_NM
    assert max(abs(a - b) - 1e-5 * abs(a) for a, b in zip(uf, uq, strict=True)) <= TOL_NM
    assert SATURATION.count == 0


def _clip(u: float, lim: float) -> float:
    return min(max(u, -lim), lim)


def test_fixed_follows_a_steering_swap_that_leaves_j1_alone() -> None:
    """Swapping δ1 and δ2 keeps J1 and J2/J1 (sums of cos and sin): the state must notice the steering
    itself, not only J1, to requantize the authority-dependent constants."""
    model = AxisModel.nominal(CFG.robot)
    model.update(CFG.robot, math.radians(30.0), math.radians(-60.0))
    stq = FIXED_NB.new_state()
    u = [0.0] * 3
    FIXED_NB.step([0.2, 0.2, 0.0], [0.0] * 3, Reference(), model, stq, u)
    seen = list(stq.delta_seen)
    model.update(CFG.robot, math.radians(-60.0), math.radians(30.0))
    FIXED_NB.step([0.2, 0.2, 0.0], [0.0] * 3, Reference(), model, stq, u)
    assert stq.delta_seen != seen and stq.delta_seen == model.delta_rad


def test_envelope_corners_and_zero() -> None:
    model = AxisModel.nominal(CFG.robot)
    worst = 0.0
    for sx in (-1.0, 0.0, 1.0):
        for sw in (-1.0, 0.0, 1.0):
            x = [sx * math.pi, -sx * math.pi, sx * 0.5]
            w = [sw * W, sw * W, -sw * W]
            SATURATION.reset()
            uf, uq = _both(x, w, model)
            worst = max(worst, max(abs(a - b) for a, b in zip(uf, uq, strict=True)))
            assert SATURATION.count == 0
    assert worst <= TOL_NM
    uf, uq = _both([0.0] * 3, [0.0] * 3, model)
    assert uq == [0.0, 0.0, 0.0] == uf


def test_tiny_errors_keep_sign_and_slope() -> None:
    """Near the target σ ≈ k1 e1: the integer square root must not flatten the linear zone."""
    model = AxisModel.nominal(CFG.robot)
    for e in (1e-6, 1e-4, 1e-2):
        uf, uq = _both([e, -e, e], [0.0] * 3, model)
        assert uq == pytest.approx(uf, abs=TOL_NM)
        assert uq[0] < 0.0 < uq[1]


def test_config_arithmetic_fixed_builds_it() -> None:
    cfg = replace(CFG, control=replace(CFG.control, arithmetic="fixed"))
    law = make_law("sbs", cfg)
    assert isinstance(law, FixedSmoothBacksteppingLaw)


def test_fixed_sim_matches_float_sim() -> None:
    from hil.runners.offline import simulate

    cfg = replace(CFG, control=replace(CFG.control, arithmetic="fixed"))
    a = simulate(CFG, "sbs", duration_s=0.5).summary(False)
    b = simulate(cfg, "sbs", law=make_law("sbs", cfg), duration_s=0.5).summary(False)
    assert b["settle_ms"] == a["settle_ms"]
    assert abs(b["final_error_deg"] - a["final_error_deg"]) < 1e-3  # type: ignore[operator]
