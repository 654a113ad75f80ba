"""Steering reconfiguration (firmware_py/steering.py, hil/studies/reconfig.py)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from firmware_py.model import Allocator, AxisModel, jacobian
from firmware_py.steering import authority_rad_s2, j1_roll_pitch
from hil.studies.reconfig import fly
from hil.studies.steering_choice import SteeringReconfig

HUB = 22.7350
BOX = 32.1521


def authority_by_bisection(p: Any, d1: float, d2: float, ex: float, ey: float, box: float) -> float:
    """Independent: solve J_τ[:2,:2] a = J1 ⊙ (k e) with numpy and bisect on k for feasibility."""
    J = np.array(jacobian(d1, d2))[:2, :2]
    j1 = AxisModel.at(p, d1, d2).j1

    def feasible(k: float) -> bool:
        tau = np.array([j1[0] * k * ex, j1[1] * k * ey])
        a = np.linalg.solve(J, tau)
        return bool(np.max(np.abs(a)) <= HUB and np.max(np.abs(tau)) <= box)

    lo, hi = 0.0, 1e4
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if feasible(mid) else (lo, mid)
    return lo


@settings(max_examples=200, deadline=None)
@given(st.floats(-90, 90), st.floats(-90, 90), st.floats(-math.pi, math.pi), st.booleans())
def test_authority_matches_jacobian_numerically(cfg: Any, d1: float, d2: float, ang: float,
                                                boxed: bool) -> None:
    r1, r2 = math.radians(d1), math.radians(d2)
    assume(abs(math.sin(r1 - r2)) > 0.05)
    box = BOX if boxed else math.inf
    k = authority_rad_s2(cfg.robot, r1, r2, math.cos(ang), math.sin(ang), box)
    assert k == pytest.approx(authority_by_bisection(cfg.robot, r1, r2, math.cos(ang), math.sin(ang), box),
                              rel=1e-9)


def test_authority_known_values(cfg: Any) -> None:
    p = cfg.robot
    r45 = math.radians(45.0)
    j1x = AxisModel.nominal(p).j1[0]
    # ±45°, pure roll: both hub pairs add 2·sin45·τ_hub each → 4 τ_hub cos45 = 64.30 N·m
    assert authority_rad_s2(p, r45, -r45, 1.0, 0.0) * j1x == pytest.approx(4 * HUB * math.cos(r45))
    assert authority_rad_s2(p, r45, -r45, 1.0, 0.0, BOX) * j1x == pytest.approx(BOX)  # paper's box binds
    assert authority_rad_s2(p, 0.3, 0.3, 1.0, 0.0) == 0.0  # singular
    assert j1_roll_pitch(p, 0.4, -1.1) == pytest.approx(tuple(AxisModel.at(p, 0.4, -1.1).j1[:2]))


def test_choice_points_a_vertex_along_the_demand(cfg: Any) -> None:
    """Paper IC error axis: the chosen angles turn the diamond's vertex onto J1 ⊙ e, ≈ 40 % more authority."""
    p = cfg.robot
    r45 = math.radians(45.0)
    ex, ey = 1 / math.sqrt(2), -1 / math.sqrt(2)  # error of the paper IC (+22.5 roll, −22.5 pitch needed)
    rc = SteeringReconfig(p, 1e-3)
    k = rc.choose(ex, ey, r45, -r45)
    d1, d2 = rc.target
    assert math.radians(p.steer_min_deg) <= d1 <= math.radians(p.steer_max_deg)
    j1x, j1y = j1_roll_pitch(p, d1, d2)
    # the torque along the demand is ≈ 4 τ_hub cos 45° (J1 moves by < 2 % with δ)
    assert k * math.hypot(j1x * ex, j1y * ey) == pytest.approx(4 * HUB * math.cos(r45), rel=0.02)
    k0 = authority_rad_s2(p, r45, -r45, ex, ey)
    assert 1.3 < k / k0 < 1.5
    # pure roll or pitch: ±45° is already a vertex → hold
    for e in ((1.0, 0.0), (0.0, -1.0)):
        assert rc.choose(*e, r45, -r45) == pytest.approx(authority_rad_s2(p, r45, -r45, *e))
        assert rc.target == pytest.approx([r45, -r45])


@settings(max_examples=60, deadline=None)
@given(st.floats(-170, 0), st.floats(5, 170), st.floats(10, 2000),
       st.lists(st.tuples(st.one_of(st.floats(-1e6, 1e6), st.just(math.nan), st.just(0.0)),
                          st.one_of(st.floats(-1e6, 1e6), st.just(math.nan), st.just(math.inf)),
                          st.floats(-math.pi, math.pi),
                          st.one_of(st.floats(-math.pi, math.pi), st.just(math.nan))),
                min_size=1, max_size=40),
       st.sampled_from([45.0, 30.0, 10.0]))
def test_commands_stay_within_joint_limits_and_slew(cfg: Any, lo: float, span: float, slew: float,
                                                   seq: list[tuple[float, float, float, float]],
                                                   spread: float) -> None:
    hi = min(180.0, lo + span)
    p = replace(cfg.robot, steer_min_deg=lo, steer_max_deg=hi, steer_slew_deg_s=slew,
                steer_deg=(lo, hi))
    period = 1e-3
    rc = SteeringReconfig(p, period, spread_deg=spread)
    out = [0.0, 0.0]
    prev = list(rc.cmd)
    lo_r, hi_r, step = math.radians(lo), math.radians(hi), math.radians(slew) * period
    for ex, ey, m1, m2 in seq:  # arbitrary demands and measured angles, even outside the limits
        rc.command(ex, ey, m1, m2, out)
        for i in range(2):
            assert lo_r - 1e-12 <= out[i] <= hi_r + 1e-12
            assert abs(out[i] - prev[i]) <= step * (1 + 1e-9)
            assert math.isfinite(out[i])
        prev = list(out)


@pytest.mark.parametrize("mode", ["error", "torque"])
def test_reconfig_flight_respects_joints_and_helps_diagonal_errors(cfg: Any, mode: str) -> None:
    p = cfg.robot
    fixed = fly(cfg, "bs", (-22.5, 22.5, 0.0), (0.0, 0.0, 0.0), limits="actuator", steering="fixed")
    rec = fly(cfg, "bs", (-22.5, 22.5, 0.0), (0.0, 0.0, 0.0), limits="actuator", steering=mode)
    assert rec.max_steer_step_deg <= p.steer_slew_deg_s * cfg.control.period_s * (1 + 1e-9)
    lo, hi = rec.steer_range_deg
    assert p.steer_min_deg - 1e-9 <= lo <= hi <= p.steer_max_deg + 1e-9
    assert rec.steer_range_deg != fixed.steer_range_deg  # it did reconfigure
    assert fixed.settle_1_ms is not None and rec.settle_1_ms is not None
    assert rec.settle_1_ms < 0.8 * fixed.settle_1_ms  # measured: 316 → 186 / 183 ms
    assert rec.final_error_deg < 0.01


def test_reconfig_does_not_help_where_it_cannot(cfg: Any) -> None:
    """Yaw-only error (δ does not enter yaw) and the paper's per-axis box (exactly the ±45° set)."""
    for limits, x0 in (("actuator", (0.0, 0.0, 30.0)), ("box", (-22.5, 22.5, 0.0))):
        a = fly(cfg, "bs", x0, (0.0, 0.0, 0.0), limits=limits, steering="fixed")
        b = fly(cfg, "bs", x0, (0.0, 0.0, 0.0), limits=limits, steering="error")
        assert a.settle_1_ms == b.settle_1_ms
        assert b.steer_range_deg == pytest.approx((-45.0, 45.0))  # the metric saw no gain: joints held


def test_fly_rejects_bad_modes(cfg: Any) -> None:
    with pytest.raises(ValueError, match="limits: expected"):
        fly(cfg, "bs", (0, 0, 0), (0, 0, 0), limits="none")
    with pytest.raises(ValueError, match="steering: expected"):
        fly(cfg, "bs", (0, 0, 0), (0, 0, 0), steering="auto")
    with pytest.raises(ValueError, match="spread"):
        SteeringReconfig(cfg.robot, 1e-3, spread_deg=90.0)


def test_coordinated_plan_arrives_on_all_roll_pitch_axes_together(cfg: Any) -> None:
    """From rest both axes end at 2 sqrt(|x0| / (α k)), k = authority along the error axis."""
    from firmware_py.control import Reference
    from hil.studies.mintime_sync import CoordinatedMintimeLaw

    for box in (BOX, math.inf):
        law = CoordinatedMintimeLaw(cfg.control.mintime, cfg.robot, 1e-3, box_nm=box)
        model = AxisModel.nominal(cfg.robot)
        st = law.new_state()
        x0 = (math.radians(-22.5), math.radians(10.0), 0.0)
        law.step(x0, (0.0, 0.0, 0.0), Reference(), model, st, [0.0] * 3)
        n = math.hypot(x0[0], x0[1])
        d1, d2 = model.delta_rad
        k = authority_rad_s2(cfg.robot, d1, d2, x0[0] / n, x0[1] / n, box)
        t = 2 * math.sqrt(n / (cfg.control.mintime.accel_fraction * k))
        assert st.seg_t[2] == pytest.approx(t) and st.seg_t[5] == pytest.approx(t)
        # the first arc accelerates straight back along −e, and its torque is feasible with the
        # margin accel_fraction (Allocator at the real hub limits: no scaling needed)
        assert st.seg_u[0] * x0[1] == pytest.approx(st.seg_u[3] * x0[0])
        assert st.seg_u[0] * x0[0] < 0
        tx, ty = st.seg_u[0] * model.j1[0], st.seg_u[3] * model.j1[1]
        assert max(abs(tx), abs(ty)) <= box
        alloc = Allocator.from_params(cfg.robot)
        act = [0.0] * 8
        assert alloc.allocate((tx / cfg.control.mintime.accel_fraction * (1 - 1e-9),
                               ty / cfg.control.mintime.accel_fraction * (1 - 1e-9), 0.0), act) == 1.0
        assert alloc.allocate((tx / cfg.control.mintime.accel_fraction * 1.01,
                               ty / cfg.control.mintime.accel_fraction * 1.01, 0.0), act) < 1.0 \
            or max(abs(tx), abs(ty)) / cfg.control.mintime.accel_fraction * 1.01 > box  # k is the max


@pytest.mark.parametrize("law", ["bs", "mintime_sync"])
def test_choose_once_helps_at_rest_and_never_hurts_a_tumble(cfg: Any, law: str) -> None:
    rest = [fly(cfg, law, (-22.5, 22.5, 0.0), (0.0, 0.0, 0.0), steering=m) for m in ("fixed", "once")]
    tumble = [fly(cfg, law, (-22.5, 22.5, 0.0), (3.0, 3.0, 3.0), steering=m) for m in ("fixed", "once")]
    assert rest[0].settle_1_ms is not None and rest[1].settle_1_ms is not None
    assert rest[1].settle_1_ms < 0.97 * rest[0].settle_1_ms  # measured: bs −41 %, mintime_sync −6 %
    assert tumble[1].settle_1_ms == tumble[0].settle_1_ms   # tumbling throw: joints stay at ±45°
    assert tumble[1].steer_range_deg == pytest.approx((-45.0, 45.0))
