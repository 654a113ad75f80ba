"""Monte Carlo on the realistic robot: throw sampling, scenario building and the per-law summary."""

from __future__ import annotations

import pytest

from firmware_py.config import load_config
from hil.campaigns.realistic import fly_one, run_realistic, sample_real_throws, throw_scenario
from hil.runners.lockstep import run_lockstep

CFG = load_config(None)


def test_throws_reproducible_and_inside_envelope() -> None:
    a, b = sample_real_throws(20, seed=3), sample_real_throws(20, seed=3)
    assert a == b and a != sample_real_throws(20, seed=4)
    for t in a:
        assert all(abs(v) <= 45.0 for v in t.x0_deg) and all(abs(v) <= 3.0 for v in t.rates0_rad_s)
        assert 0.8 <= t.inertia_scale <= 1.2 and all(abs(v) <= 0.003 for v in t.bias_rad_s)


def test_scenario_is_the_realistic_robot_with_the_throw() -> None:
    t = sample_real_throws(1, seed=1)[0]
    sc = throw_scenario(CFG, t)
    assert sc.x0_deg == t.x0_deg and sc.rates0_rad_s == t.rates0_rad_s
    assert sc.robot.inertia_scale == t.inertia_scale and sc.robot.dynamics == "rigid"
    assert sc.robot.speed_limit and sc.robot.wheel_momentum and sc.robot.lag_s == pytest.approx(2e-3)
    assert sc.imu.bias_rate_rad_s == t.bias_rad_s and sc.imu.latency_ms == 2.0 and sc.imu.noise_rate_rad_s > 0
    assert sc.throw.flight_s > 1.0


def test_success_is_the_impact_attitude() -> None:
    t = sample_real_throws(1, seed=0)[0]
    row = fly_one(CFG, "sbs", t)
    s = run_lockstep(CFG, throw_scenario(CFG, t), "sbs", seed=t.seed).summary()
    at = s["impact_attitude_deg"]
    assert row["success"] == (abs(at[0]) <= 1.0 and abs(at[1]) <= 1.0)
    assert row["tv"] == max(s["torque_tv_nm_per_ms"]) and row["reversals"] == max(s["torque_reversals"])


def test_run_realistic_summary() -> None:
    r = run_realistic(CFG, ["pd"], 2, seed=5)
    v = r["laws"]["pd"]
    assert r["throws"] == 2 and v["success_rate"] in (0.0, 0.5, 1.0)
    assert v["tv_nm_per_ms"]["p50"] <= v["tv_nm_per_ms"]["max"]
