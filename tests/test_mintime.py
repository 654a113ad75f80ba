"""Minimum-time feedforward + backstepping (firmware_py/control/mintime.py).

Independent checks: the bound against the closed form and an open-loop bang-bang flown on the
RK4 plant; the plan against the textbook time-optimal formula and a numerical integration of its
own acceleration; the closed loop against the paper's backstepping on the same simulator.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.cli import main
from firmware_py.config import parse_config
from firmware_py.control import LAW_FACTORIES, LawState, Reference, make_law
from firmware_py.control.mintime import (
    MintimeLaw,
    MintimeState,
    arc_durations,
    eval_axis,
    first_sign,
    min_time_s,
    peak_rate_rad_s,
    plan_axis,
    rest_to_rest_time_s,
    time_optimal_bound_s,
    wheel_rate_limits_rad_s,
)
from firmware_py.errors import ConfigError
from firmware_py.model import AxisModel
from hil.metrics import overshoot_deg
from hil.robot.plant import RigidBodyPlant
from hil.runners.offline import simulate
from hil.studies.mintime_sync import CoordinatedMintimeLaw

TAU = 32.1521
J1_PAPER = (0.98607, 1.3503, 1.448)


def settle_1(cfg: Any, controller: str, **kw: Any) -> float:
    s = simulate(cfg, controller, **kw).summary(False)["settle_ms"]
    assert isinstance(s, dict)
    v = s["1"]
    assert v is not None, f"{controller} never settled within 1 deg"
    return float(v)


# ------------------------------------------------------------------ bound ---
def test_bound_closed_form_paper_ic(cfg: Any) -> None:
    th = math.radians(22.5)
    b = time_optimal_bound_s((-th, th, 0.0), AxisModel.nominal(cfg.robot).j1, cfg.robot.body_torque_limit_nm)
    # by hand: 2·sqrt(0.392699·0.98607/32.1521) = 0.21949 s, 2·sqrt(0.392699·1.3503/32.1521) = 0.25685 s
    assert b[0] == pytest.approx(2 * math.sqrt(th * J1_PAPER[0] / TAU), rel=1e-5)
    assert b[0] == pytest.approx(0.21949, abs=2e-5)
    assert b[1] == pytest.approx(0.25685, abs=2e-5)
    assert b[2] == 0.0


def test_bound_reached_by_open_loop_bang_bang_on_the_plant(cfg: Any) -> None:
    """Full torque for t/2, reversed for t/2, on the RK4 plant: arrives at rest at zero at t."""
    model = AxisModel.nominal(cfg.robot)
    th = math.radians(30.0)
    t = rest_to_rest_time_s(th, model.j1[0], TAU)
    steps = 200
    plant = RigidBodyPlant(model, t / steps, 10, (th, 0.0, 0.0))
    for k in range(steps):
        plant.advance((-TAU if k < steps // 2 else TAU, 0.0, 0.0))
    assert abs(plant.attitude_rad[0]) < 1e-9
    assert abs(plant.rates_rad_s[0]) < 1e-9
    # ... and 5 % less time is not enough: the same profile compressed leaves it short of zero
    plant = RigidBodyPlant(model, 0.95 * t / steps, 10, (th, 0.0, 0.0))
    for k in range(steps):
        plant.advance((-TAU if k < steps // 2 else TAU, 0.0, 0.0))
    assert plant.attitude_rad[0] > math.radians(2.0)


def test_sim_json_reports_bound_and_ratio(cfg: Any, capsys: Any) -> None:
    assert main(["sim", "--controller", "mintime", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["controller"] == "mintime"
    assert out["time_optimal_bound_ms"] == pytest.approx(256.85, abs=0.02)
    assert out["time_optimal_bound_axes_ms"][:2] == pytest.approx([219.49, 256.85], abs=0.02)
    assert out["settle_bound_ratio"] == pytest.approx(out["settle_ms"]["1"] / out["time_optimal_bound_ms"],
                                                      abs=1e-3)
    assert out["time_optimal_from_rates_ms"] == pytest.approx(out["time_optimal_bound_ms"], abs=1e-3)
    assert out["plan_replans"] == 0


# ------------------------------------------------------------------- plan ---
def textbook_min_time(x0: float, v0: float, a: float) -> float:
    """Bryson & Ho: above the switching curve T = (v0 + 2 sqrt(a x0 + v0²/2))/a, mirrored below."""
    s = x0 + v0 * abs(v0) / (2 * a)
    if s < 0 or (s == 0 and v0 < 0):
        x0, v0 = -x0, -v0
    return (v0 + 2 * math.sqrt(max(a * x0 + 0.5 * v0 * v0, 0.0))) / a


@settings(max_examples=300, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-10.0, 10.0), st.floats(1.0, 60.0))
def test_min_time_matches_textbook(x0: float, v0: float, a: float) -> None:
    assert min_time_s(x0, v0, a) == pytest.approx(textbook_min_time(x0, v0, a), rel=1e-9, abs=1e-12)


@settings(max_examples=150, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-10.0, 10.0), st.floats(1.0, 60.0),
       st.one_of(st.just(math.inf), st.floats(0.5, 8.0)))
def test_plan_is_dynamically_consistent_and_ends_at_rest(x0: float, v0: float, a: float, vmax: float) -> None:
    """Integrate the plan's own ẍ_d numerically (trapezoid on a fine grid): it reproduces x_d, ẋ_d
    and ends at rest at the target; the switching structure is σ then −σ."""
    s = MintimeState()
    s.target[1] = 0.3
    plan_axis(s, 1, x0, v0, a, vmax)
    t_end = s.seg_t[5]
    assert t_end == pytest.approx(sum(arc_durations(x0, v0, a, vmax)), abs=1e-12)
    r = Reference()
    n = 4000
    ts = np.linspace(0.0, t_end * 1.1 + 1e-3, n)
    xs, vs, acc = np.empty(n), np.empty(n), np.empty(n)
    for k, t in enumerate(ts):
        eval_axis(s, 1, float(t), r)
        xs[k], vs[k], acc[k] = r.x[1], r.xdot[1], r.xddot[1]
    assert xs[0] == pytest.approx(0.3 + x0, abs=1e-12) and vs[0] == pytest.approx(v0, abs=1e-12)
    assert xs[-1] == pytest.approx(0.3, abs=1e-9) and vs[-1] == 0.0
    dt = ts[1] - ts[0]
    v_int = v0 + np.concatenate(([0.0], np.cumsum(0.5 * (acc[1:] + acc[:-1]) * dt)))
    x_int = 0.3 + x0 + np.concatenate(([0.0], np.cumsum(0.5 * (vs[1:] + vs[:-1]) * dt)))
    tol = 2 * a * dt + 1e-9  # one grid cell straddles each switch
    assert np.max(np.abs(v_int - vs)) < 3 * tol
    assert np.max(np.abs(x_int - xs)) < 3 * tol * (t_end + dt) + 1e-9
    # continuity at the arrival (the plan meets the target, no jump)
    eval_axis(s, 1, t_end * (1 - 1e-9), r)
    assert r.x[1] == pytest.approx(0.3, abs=1e-6) and abs(r.xdot[1]) < 1e-6
    sig = first_sign(x0, v0, a)
    assert s.seg_u[3] == pytest.approx(sig * a) and s.seg_u[5] == pytest.approx(-sig * a)
    if vmax < math.inf:
        assert np.max(np.abs(vs)) <= max(vmax, abs(v0)) + 1e-9
    else:  # the closed-form peak rate is the sampled one (to one grid cell)
        assert np.max(np.abs(vs)) == pytest.approx(peak_rate_rad_s(x0, v0, a), abs=a * dt + 1e-12)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-math.pi / 4, math.pi / 4), min_size=3, max_size=3),
       st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       st.floats(0.8, 1.2), st.floats(-90.0, 90.0), st.floats(-90.0, 90.0),
       st.floats(0.05, 1.0), st.booleans(), st.booleans())
def test_plan_never_exceeds_torque_limits(cfg: Any, x0: list[float], w0: list[float], j_scale: float,
                                          d1: float, d2: float, frac: float, wheels: bool,
                                          coordinated: bool) -> None:
    """For any throw in the envelope (±45°, ±3 rad/s, inertia ±20 %, any steering angles), every
    planned segment and every feedforward the law hands the feedback stays within accel_fraction·τmax
    (also for the coordinated variant, whose authority includes the per-axis box)."""
    raw = {**cfg.control.mintime.__dict__}
    raw.update(accel_fraction=frac, limit_wheel_speed=wheels)
    mcfg = type(cfg.control.mintime)(**raw)
    law = (CoordinatedMintimeLaw if coordinated else MintimeLaw)(mcfg, cfg.robot, cfg.control.period_s)
    q = replace(cfg.robot, J_B_kgm2=tuple(j_scale * v for v in cfg.robot.J_B_kgm2),
                J_mW_kgm2=tuple(j_scale * v for v in cfg.robot.J_mW_kgm2))
    model = AxisModel.at(q, math.radians(d1), math.radians(d2))
    stt = law.new_state()
    out = [0.0] * 3
    law.step(x0, w0, Reference(), model, stt, out)
    lim = frac * cfg.robot.body_torque_limit_nm
    for i in range(3):
        for j in range(3):
            assert abs(stt.seg_u[3 * i + j]) * model.j1[i] <= lim * (1 + 1e-12)
        assert abs(stt.plan_ref.xddot[i]) * model.j1[i] <= lim * (1 + 1e-9)
    # sampled along the whole plan too
    r = Reference()
    for t in np.linspace(0.0, stt.plan_end_s() + 0.01, 97):
        for i in range(3):
            eval_axis(stt, i, float(t), r)
            assert abs(r.xddot[i]) * model.j1[i] <= lim * (1 + 1e-12)
    if wheels:  # the caps the law planned with: the proportional split for this throw's peaks
        px = peak_rate_rad_s(x0[0], w0[0], stt.accel[0])
        py = peak_rate_rad_s(x0[1], w0[1], stt.accel[1])
        vx, vy, _ = wheel_rate_limits_rad_s(cfg.robot, model, px, py)
        assert stt.vmax[:2] == [vx, vy]
        if not coordinated:
            assert stt.accel[:2] == [law.plan_accel(model, 0), law.plan_accel(model, 1)]
        for t in np.linspace(0.0, stt.plan_end_s(), 97):
            for i, vmax in ((0, vx), (1, vy)):
                eval_axis(stt, i, float(t), r)
                assert abs(r.xdot[i]) <= max(vmax, abs(w0[i])) + 1e-9


def test_wheel_rate_limit_keeps_wheels_below_limit(cfg: Any) -> None:
    """Rest-to-rest at the cap: hub torques from the Allocator inverse, integrated on the wheel
    spin inertia, stay within wheel_speed_limit_rad_s (the cap is derived from the same budget)."""
    from firmware_py.model import Allocator

    model = AxisModel.nominal(cfg.robot)
    vx, vy, vz = wheel_rate_limits_rad_s(cfg.robot, model)
    assert vz == math.inf and 0 < vx < 10 and 0 < vy < 10
    alloc = Allocator(1e9, 1e9, *model.delta_rad)
    act = [0.0] * 8
    for sx in (-1, 1):
        for sy in (-1, 1):
            alloc.allocate((sx * model.j1[0] * vx, sy * model.j1[1] * vy, 0.0), act)  # angular impulse
            wheel = max(abs(act[0]), abs(act[1])) / cfg.robot.J_W_kgm2[1]
            # below the guard's taper band (the last 10 %), and the budget is used, not wasted
            assert wheel <= 0.9 * cfg.robot.wheel_speed_limit_rad_s * (1 + 1e-9)
            assert wheel >= 0.89 * cfg.robot.wheel_speed_limit_rad_s


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 8.0), st.floats(0.0, 8.0), st.floats(10.0, 80.0), st.floats(-80.0, -10.0))
def test_proportional_wheel_caps(cfg: Any, px: float, py: float, d1: float, d2: float) -> None:
    """Caps for given plan peaks: every sign combination of the capped momentum keeps both hub
    pairs within 0.9 ω_max (Allocator inverse, independent of the formula), and the caps keep the
    ratio of the peaks; no cap when the peaks already fit."""
    from firmware_py.model import Allocator

    model = AxisModel.at(cfg.robot, math.radians(d1), math.radians(d2))
    vx, vy, _ = wheel_rate_limits_rad_s(cfg.robot, model, px, py)
    alloc = Allocator(1e9, 1e9, *model.delta_rad)
    act = [0.0] * 8
    lim = 0.9 * cfg.robot.wheel_speed_limit_rad_s

    def worst(hx: float, hy: float) -> float:
        w = 0.0
        for sx in (-1, 1):
            for sy in (-1, 1):
                alloc.allocate((sx * model.j1[0] * hx, sy * model.j1[1] * hy, 0.0), act)
                w = max(w, abs(act[0]) / cfg.robot.J_W_kgm2[1], abs(act[1]) / cfg.robot.J_W_kgm2[1])
        return w

    if vx == math.inf:
        assert vy == math.inf and worst(px, py) <= lim * (1 + 1e-9)
    else:
        assert worst(vx, vy) == pytest.approx(lim, rel=1e-9)  # budget used exactly
        assert worst(px, py) > lim
        assert vx * py == pytest.approx(vy * px, rel=1e-9, abs=1e-12)


# ------------------------------------------------------------- closed loop ---
def test_paper_ic_within_115_percent_of_bound_no_overshoot(cfg: Any) -> None:
    res = simulate(cfg, "mintime")
    s: dict[str, Any] = res.summary(False)
    bound = s["time_optimal_bound_ms"]
    assert isinstance(bound, float)
    t1 = s["settle_ms"]["1"]
    assert t1 <= 1.15 * bound              # measured ≈ 0.93 × bound
    assert overshoot_deg(res.x0_deg, np.degrees(res.x_rad)) < 1.0
    assert np.max(np.abs(np.degrees(res.x_rad[:, 2]))) < 1.0  # yaw is held through the coupling
    assert s["final_error_deg"] < 1e-3
    assert max(s["peak_torque_nm"]) < cfg.robot.body_torque_limit_nm
    # the paper's backstepping on the same simulator needs ≈ 1.42 × (paper: ≈ 1.45 ×)
    assert settle_1(cfg, "bs") / bound > 1.3


def test_paper_disturbance_final_error(cfg: Any) -> None:
    s: dict[str, Any] = simulate(cfg, "mintime", disturbance="paper").summary(False)
    assert s["final_error_deg"] < 0.1
    assert s["settle_ms"]["1"] < settle_1(cfg, "bs", disturbance="paper")


@pytest.mark.parametrize("x0,rates", [((-22.5, 22.5, 0.0), (0.0, 0.0, 0.0)),
                                      ((-22.5, 22.5, 0.0), (3.0, 3.0, 3.0)),
                                      ((30.0, -20.0, 10.0), (-3.0, 3.0, 0.0))])
def test_mintime_settles_faster_than_backstepping(cfg: Any, x0: tuple[float, ...],
                                                  rates: tuple[float, ...]) -> None:
    mt = settle_1(cfg, "mintime", x0_deg=x0, rates0_rad_s=rates)
    bs = settle_1(cfg, "bs", x0_deg=x0, rates0_rad_s=rates)
    assert mt < 0.8 * bs  # measured: 238 vs 364, 456 vs 649, 171 vs 369 ms


def test_tumbling_close_to_its_own_time_optimal_time(cfg: Any) -> None:
    s: dict[str, Any] = simulate(cfg, "mintime", rates0_rad_s=(3.0, 3.0, 3.0)).summary(False)
    topt = s["time_optimal_from_rates_ms"]
    assert isinstance(topt, float) and topt > s["time_optimal_bound_ms"]
    assert s["settle_ms"]["1"] <= 1.15 * topt


def test_inertia_mismatch_still_converges(cfg: Any) -> None:
    """Plant 20 % heavier than the model: the plan is infeasible, replanning + feedback recover."""
    res = simulate(cfg, "mintime", plant_model=AxisModel.scaled(cfg.robot, 1.2))
    s: dict[str, Any] = res.summary(False)
    assert s["final_error_deg"] < 0.01
    assert s["settle_ms"]["1"] < settle_1(cfg, "bs", plant_model=AxisModel.scaled(cfg.robot, 1.2))


def test_knock_triggers_replan_and_recovers(cfg: Any) -> None:
    law = make_law("mintime", cfg)
    model = AxisModel.nominal(cfg.robot)
    stt = law.new_state()
    assert isinstance(stt, MintimeState)
    plant = RigidBodyPlant(model, cfg.control.period_s, 10, [math.radians(v) for v in (-22.5, 22.5, 0.0)])
    u = [0.0] * 3
    ref = Reference()
    for k in range(1000):
        if k == 100:  # a knock: +2 rad/s of roll rate
            s = list(plant.state)
            s[3] += 2.0
            plant.state = tuple(s)
        law.step(plant.attitude_rad, plant.rates_rad_s, ref, model, stt, u)
        plant.advance(u)
    assert stt.replans >= 1
    assert max(abs(v) for v in plant.attitude_rad) < math.radians(0.01)


def test_wrong_state_type_is_a_type_error(cfg: Any) -> None:
    law = MintimeLaw(cfg.control.mintime, cfg.robot, cfg.control.period_s)
    with pytest.raises(TypeError, match=r"law mintime: expected a MintimeState .* found LawState"):
        law.step([0.0] * 3, [0.0] * 3, Reference(), AxisModel.nominal(cfg.robot), LawState(), [0.0] * 3)


def test_state_copy_replays_and_reset_restarts(cfg: Any) -> None:
    law = MintimeLaw(cfg.control.mintime, cfg.robot, cfg.control.period_s)
    model = AxisModel.nominal(cfg.robot)
    ref = Reference()
    plant = RigidBodyPlant(model, cfg.control.period_s, 10, (0.3, -0.2, 0.1), (1.0, 0.0, -1.0))
    stt = law.new_state()
    u = [0.0] * 3
    for _ in range(120):
        law.step(plant.attitude_rad, plant.rates_rad_s, ref, model, stt, u)
        plant.advance(u)
    snap, saved = stt.copy(), plant.state
    seq_a = []
    for _ in range(50):
        law.step(plant.attitude_rad, plant.rates_rad_s, ref, model, stt, u)
        seq_a.append(list(u))
        plant.advance(u)
    plant.state = saved
    seq_b = []
    for _ in range(50):
        law.step(plant.attitude_rad, plant.rates_rad_s, ref, model, snap, u)
        seq_b.append(list(u))
        plant.advance(u)
    assert seq_a == seq_b
    # reset: the next step plans afresh from the state it is given, at t = 0
    stt.reset()
    assert not stt.planned and stt.k == 0
    law.step((0.1, 0.0, 0.0), (0.0, 0.0, 0.0), ref, model, stt, u)
    assert stt.planned and stt.t0_s == 0.0 and stt.seg_x[0] == 0.1 and stt.replans == 0
    assert stt.plan_end_s() == pytest.approx(2 * math.sqrt(0.1 / law.plan_accel(model, 0)))


def test_nonzero_target_is_planned_to(cfg: Any) -> None:
    law = make_law("mintime", cfg)
    model = AxisModel.nominal(cfg.robot)
    plant = RigidBodyPlant(model, cfg.control.period_s, 10)
    ref = Reference(x=(0.2, -0.1, 0.05))
    stt, u = law.new_state(), [0.0] * 3
    for _ in range(600):
        law.step(plant.attitude_rad, plant.rates_rad_s, ref, model, stt, u)
        plant.advance(u)
    assert plant.attitude_rad == pytest.approx((0.2, -0.1, 0.05), abs=1e-5)


# ------------------------------------------------------------------ config ---
def test_registry_and_config(cfg: Any, raw_cfg: dict[str, Any]) -> None:
    assert "mintime" in LAW_FACTORIES
    law = make_law("mintime", cfg)
    assert isinstance(law, MintimeLaw) and law.accel_fraction == cfg.control.mintime.accel_fraction
    raw_cfg["control"]["mintime"]["accel_fraction"] = 1.5
    with pytest.raises(ConfigError, match=r"control\.mintime\.accel_fraction.*<= 1.*1\.5"):
        parse_config(raw_cfg)
    raw_cfg["control"]["mintime"]["accel_fraction"] = 0.9
    raw_cfg["control"]["mintime"]["replan_degs"] = 1.0
    with pytest.raises(ConfigError, match=r"control\.mintime\.replan_degs: unknown key"):
        parse_config(raw_cfg)
    del raw_cfg["control"]["mintime"]
    assert parse_config(raw_cfg).control.mintime.accel_fraction == 0.85  # optional table: defaults


# ------------------------------------------------------------ sbs feedback ---
def _sbs_feedback(cfg: Any) -> Any:
    return replace(cfg, control=replace(cfg.control, mintime=replace(cfg.control.mintime, feedback="sbs")))


def test_sbs_feedback_is_the_smooth_law_on_the_plan(cfg: Any) -> None:
    """feedback = "sbs": the torque is the sbs law (gains of [control.sbs]) stepped on the plan the
    law exposes in ``plan_ref`` — recomputed here by an independent sbs instance."""
    from firmware_py.control.smooth import SmoothBacksteppingLaw

    c = _sbs_feedback(cfg)
    law = make_law("mintime", c)
    assert isinstance(law.feedback, SmoothBacksteppingLaw)
    ref_law = SmoothBacksteppingLaw(c.control.sbs, c.robot, c.control.body_box, c.control.momentum)
    st_, model = law.new_state(), AxisModel.nominal(c.robot)
    x, w = [math.radians(-22.5), math.radians(22.5), 0.0], [0.0, 0.0, 0.0]
    u, v = [0.0] * 3, [0.0] * 3
    for _ in range(30):
        law.step(x, w, Reference(), model, st_, u)
        ref_law.step(x, w, st_.plan_ref, model, ref_law.new_state(), v)
        assert u == v
        x = [x[i] + 1e-3 * w[i] for i in range(3)]
        w = [w[i] + 1e-3 * u[i] / model.j1[i] for i in range(3)]


def test_sbs_feedback_ideal_throw_settles_within_240_ms_smoothly(cfg: Any) -> None:
    """The goal on the ideal plant (deterministic simulation, not a timing): 1° within 240 ms,
    TV ≤ 1 N·m/ms; sbs alone needs 267 ms."""
    from hil.runners.offline import simulate

    s = simulate(_sbs_feedback(cfg), "mintime").summary(False)
    assert s["settle_ms"]["1"] is not None and s["settle_ms"]["1"] <= 240.0          # type: ignore[index]
    assert max(s["torque_tv_nm_per_ms"]) <= 1.0                                      # type: ignore[arg-type]
    assert simulate(cfg, "sbs").summary(False)["settle_ms"]["1"] > 240.0             # type: ignore[index]


def test_sbs_feedback_plans_settled_axes_at_rest(cfg: Any) -> None:
    """An axis inside the replan band gets no bang-bang arc of its own (with sbs feedback): the
    replanned yaw of a roll/pitch throw stays at rest instead of a full-torque pulse per replan."""
    c = _sbs_feedback(cfg)
    law = make_law("mintime", c)
    st_, model = law.new_state(), AxisModel.nominal(c.robot)
    law.replan([0.3, -0.3, 0.01], [0.0, 0.0, 0.2], [0.0, 0.0, 0.0], model, st_, 0.0)
    assert st_.plan_end_s() > 0.1 and st_.seg_t[2 * 3 + 2] == 0.0      # yaw: at rest at once
    bs = make_law("mintime", cfg)
    st_b = bs.new_state()
    bs.replan([0.3, -0.3, 0.01], [0.0, 0.0, 0.2], [0.0, 0.0, 0.0], model, st_b, 0.0)
    assert st_b.seg_t[2 * 3 + 2] > 0.0      # bs feedback: planned as before


def test_sbs_feedback_config(raw_cfg: dict[str, Any]) -> None:
    raw_cfg["control"]["mintime"]["feedback"] = "pid"
    with pytest.raises(ConfigError, match=r"mintime\.feedback: expected one of 'bs', 'sbs', found 'pid'"):
        parse_config(raw_cfg)
    raw_cfg["control"]["mintime"]["feedback"] = "sbs"
    raw_cfg["control"]["mintime"]["adaptive"] = True
    with pytest.raises(ConfigError, match=r"control\.mintime\.adaptive: expected false with feedback"):
        parse_config(raw_cfg)
