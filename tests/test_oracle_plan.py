"""The campaign oracle's certificate: the LP planner (hil/campaigns/plan_lp.py) and its receding-horizon
flight on the campaign's plant (hil/campaigns/certificate.py), against independent references."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.config import Config
from hil.campaigns.campaign import (
    COLUMNS,
    ROWS_FILE,
    SPEC_FILE,
    CampaignSpec,
    campaign_scenario,
    read_rows,
    run_campaign,
    summarize,
)
from hil.campaigns.certificate import certify_throw
from hil.campaigns.feasibility import rest_to_rest_time_s, throw_feasibility
from hil.campaigns.plan_lp import IX_P, IX_PHI, N_U, N_Z, PlanModel, axles, linearise, solve_plan
from hil.campaigns.realistic import RealThrow

BAND_RAD = math.radians(1.0)


def _one_axis_model(cfg: Config) -> tuple[PlanModel, float, float]:
    """The planner's model at the shipped steering, no wheel-speed limit: roll alone is then the double
    integrator ẍ = u / J1x, |u| ≤ τ_hub (|A11| + |A12|) (pitch torque zero keeps q = r = 0 and h_y = 0)."""
    p = cfg.robot
    d1, d2 = math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])
    from firmware_py.model import j1_kgm2, jacobian

    j1 = j1_kgm2(p, d1, d2)
    m = PlanModel(j1_kgm2=j1, j_spin_kgm2=p.J_W_kgm2[1], axles=axles(d1, d2),
                  hub_torque_nm=p.hub_torque_limit_nm, yaw_torque_nm=0.0, wheel_speed_limit_rad_s=0.0)
    a = jacobian(d1, d2)
    u_max = p.hub_torque_limit_nm * (abs(a[0][0]) + abs(a[0][1]))
    return m, u_max / j1[0], j1[0]


def _rest_reachable(m: PlanModel, x0: float, v0: float, t_s: float, n: int) -> bool:
    z0 = [0.0] * N_Z
    z0[IX_PHI], z0[IX_P] = x0, v0
    lin = linearise(z0, np.zeros((n, N_U)), np.full(n, t_s / n), m)
    plan = solve_plan(lin, m, rest=True, early_weight=0.0)
    return plan.ok and plan.tilt_end_rad <= 1e-6


@settings(max_examples=4, deadline=None)
@given(st.floats(-0.8, 0.8), st.floats(-3.0, 3.0))
def test_one_axis_minimum_time_is_the_bang_bang_time(cfg: Config, x0: float, v0: float) -> None:
    """Bisection on T of "the LP brings roll to rest at T" equals the closed-form one-switch bang-bang time:
    never below it (held inputs are admissible controls), within 1.5 % above it with 40 intervals."""
    m, acc, _ = _one_axis_model(cfg)
    t_star = rest_to_rest_time_s(x0, v0, acc)
    if t_star < 0.05:
        return
    n = 40
    lo, hi = 0.5 * t_star, 1.5 * t_star
    assert not _rest_reachable(m, x0, v0, lo, n) and _rest_reachable(m, x0, v0, hi, n)
    for _ in range(14):
        mid = 0.5 * (lo + hi)
        if _rest_reachable(m, x0, v0, mid, n):
            hi = mid
        else:
            lo = mid
    assert hi >= t_star * (1.0 - 1e-4), (hi, t_star)
    assert hi <= t_star * 1.015, (hi, t_star)


def _throws() -> st.SearchStrategy[RealThrow]:
    ang = st.floats(-45.0, 45.0)
    rate = st.floats(-3.0, 3.0)
    return st.builds(lambda a, w, s: RealThrow(a, w, s, (0.0, 0.0, 0.0), 0),
                     st.tuples(ang, ang, ang), st.tuples(rate, rate, rate), st.floats(0.8, 1.2))


@settings(max_examples=3, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_throws())
def test_planned_torques_and_wheel_speeds_respect_the_limits(cfg: Config, t: RealThrow) -> None:
    """Every plan flown on a realistic throw: |t_j| ≤ τ_hub, |τz| ≤ 4 τ_steer, and on its own predicted hub
    speeds (recomputed here from the predicted states, ω_j = w_j + a_j·Ω) the torque–speed curve holds at
    every interval's end — motoring |t| ≤ τ_hub (1 − |ω|/ω_lim) — and no wheel is driven past ω_lim."""
    spec = CampaignSpec(throws=1)
    sc = campaign_scenario(cfg, spec, t)
    trace: list[tuple[PlanModel, object]] = []
    certify_throw(cfg.robot, sc.robot, sc.throw, [math.radians(a) for a in t.x0_deg], t.rates0_rad_s,
                  BAND_RAD, trace=trace)  # type: ignore[arg-type]
    assert trace
    tau, w_lim = cfg.robot.hub_torque_limit_nm, cfg.robot.wheel_speed_limit_rad_s
    tol = 1e-6 * tau
    for model, plan in trace:
        u, z = plan.u, plan.z  # type: ignore[attr-defined]
        assert np.all(np.abs(u[:, :2]) <= tau + tol)
        assert np.all(np.abs(u[:, 2]) <= 4.0 * cfg.robot.steer_torque_limit_nm + tol)
        a = model.axles
        omega = z[:, 5:7] + z[:, 2:3] * a[:, 0] + z[:, 3:4] * a[:, 1]        # (N+1, 2)
        end = omega[1:]
        motoring = u[:, :2] * end > 0.0
        cap = tau * (1.0 - np.abs(end) / w_lim)
        assert np.all(~motoring | (np.abs(u[:, :2]) <= cap + tol))
        # past ω_lim a wheel is only ever braked (its speed may still grow with the body's rate share)
        assert np.all((np.abs(end) <= w_lim * (1.0 + 1e-9)) | (u[:, :2] * end <= tol))


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_throws())
def test_a_certified_throw_is_never_relaxed_infeasible(cfg: Config, t: RealThrow) -> None:
    """Lower bound ≤ upper bound over the realistic draw: the planner (flown without the campaign's
    shortcut, which skips the relaxed-infeasible throws) never lands a throw the relaxation rules out.
    (Beyond the draw — rates of 4–6 rad/s at large tilts — it does: docs/campaigns.md lists such throws,
    where the body passes through upright at impact while still turning and the per-axis relaxation,
    blind to the yaw and the Euler kinematics, says no.)"""
    spec = CampaignSpec(throws=1)
    sc = campaign_scenario(cfg, spec, t)
    v = certify_throw(cfg.robot, sc.robot, sc.throw, [math.radians(a) for a in t.x0_deg], t.rates0_rad_s,
                      BAND_RAD)
    f = throw_feasibility(cfg.robot, tuple(math.radians(a) for a in t.x0_deg),  # type: ignore[arg-type]
                          t.rates0_rad_s, t.inertia_scale, sc.throw.impact_time_s, BAND_RAD)
    assert v.feasible_plan == (v.plan_tilt_deg <= 1.0)
    if v.feasible_plan:
        assert f.feasible, (t, v)


def test_beyond_the_wheels_momentum_is_not_certified_and_within_it_is(cfg: Config) -> None:
    """9 rad/s of roll is more momentum than the hub pairs can take at 150 rad/s (momentum_ratio > 1,
    computed independently here): the planner lands it nowhere near upright. The same throw at
    1 rad/s is certified (so the verdict is not always false)."""
    spec = CampaignSpec(throws=1)
    p = cfg.robot
    d1, d2 = math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])
    from firmware_py.model import j1_kgm2

    cap_roll = p.J_W_kgm2[1] * p.wheel_speed_limit_rad_s * 2.0 * (abs(math.sin(d1)) + abs(math.sin(d2)))
    for rate, certified in ((9.0, False), (1.0, True)):
        t = RealThrow((20.0, -10.0, 0.0), (rate, 0.5, 0.0), 1.0, (0.0, 0.0, 0.0), 7)
        sc = campaign_scenario(cfg, spec, t)
        v = certify_throw(p, sc.robot, sc.throw, [math.radians(a) for a in t.x0_deg], t.rates0_rad_s,
                          BAND_RAD)
        assert (j1_kgm2(p, d1, d2)[0] * rate > cap_roll) is not certified
        assert v.feasible_plan is certified, v
        if not certified:
            assert v.plan_tilt_deg > 10.0


def test_summary_counts_the_plan_verdicts() -> None:
    """summarize over hand-made rows: the certified throws, success over them, and both disagreements."""
    base = dict.fromkeys(COLUMNS, None)
    base.update(success=False, feasible=True, feasible_rest=True, fault_reason="", wheel_at_limit=False,
                cpu_s=1.0, sim_s=1.0, impact_tilt_deg=1.0)
    combos = [(True, True), (True, True), (True, False), (False, True), (False, False), (None, True)]
    rows = [dict(base, throw=i, feasible_plan=fp, success=ok, plan_cpu_s=0.5)
            for i, (fp, ok) in enumerate(combos)]
    s = summarize(CampaignSpec(throws=6), rows)
    assert s["plan_verdicts"] == 5 and s["feasible_plan"] == 3
    assert s["success_rate_feasible_plan"] == round(2 / 3, 4)
    assert s["landed_not_planned"] == 1 and s["planned_not_landed"] == 1
    assert s["plan_cpu_s"] == 3.0
    assert s["success_rate_feasible"] == round(4 / 6, 4)      # the relaxation's key keeps its meaning


def test_resume_of_a_campaign_written_before_the_planner(cfg: Config, tmp_path: Path) -> None:
    """A directory whose CSV lacks the planner's columns and whose campaign.json lacks ``plan``: --resume
    brings the header up to date, keeps the old row (no verdict) and judges the new one."""
    spec = CampaignSpec(throws=1, seed=5, plan=False)
    run_campaign(cfg, spec, tmp_path)
    path = tmp_path / ROWS_FILE
    old_cols = COLUMNS[:COLUMNS.index("cpu_s") + 1]
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    keep = [head.index(c) for c in old_cols]
    path.write_text("\n".join(",".join(line.split(",")[i] for i in keep) for line in lines) + "\n")
    old_spec = json.loads((tmp_path / SPEC_FILE).read_text())
    old_spec.pop("plan")
    (tmp_path / SPEC_FILE).write_text(json.dumps(old_spec))
    assert read_rows(path)[0]["feasible_plan"] is None
    s = run_campaign(cfg, replace(spec, throws=2, plan=True), tmp_path, resume=True)
    rows = read_rows(path)
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)
    assert [r["throw"] for r in rows] == [0, 1]
    assert rows[0]["feasible_plan"] is None and rows[1]["feasible_plan"] in (True, False)
    assert s["plan_verdicts"] == 1 and s["throws_done"] == 2
