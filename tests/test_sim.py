"""The offline simulator: integrator accuracy and the paper's claims.

"Stabilized" (paper: "both ... stabilized the system within 250 milliseconds") is taken to
mean: roll and pitch inside ±5° of level from then on (the 5° settle band). Tighter bands
cannot be met in 250 ms by any law: the rest-to-rest time-optimal bound for pitch
(22.5° at 32.15 N·m, J1 = 1.3503) is 2·sqrt(θ·J1/τ) = 257 ms.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from firmware_py.control import Reference, make_law
from firmware_py.model import AxisModel, clamp_axes
from hil.metrics import settle_ms
from hil.runners.offline import simulate


def _rhs(model: AxisModel, u: np.ndarray) -> Any:
    c, inv = np.array(model.coriolis), np.array(model.inv_j1)

    def f(_t: float, s: np.ndarray) -> np.ndarray:
        w = s[3:]
        return np.concatenate([w, c * np.array([w[1] * w[2], w[0] * w[2], w[0] * w[1]]) + u * inv])
    return f


@pytest.mark.parametrize(("controller", "rates"), [("bs", (0.0, 0.0, 0.0)), ("fl", (3.0, -2.0, 3.0))])
def test_rk4_agrees_with_an_independent_closed_loop_solve_ivp(cfg: Any, controller: str,
                                                              rates: tuple[float, ...]) -> None:
    """Closed loop re-flown with scipy's DOP853 (rtol 1e-11) per ZOH period: within 0.05° over 1 s."""
    res = simulate(cfg, controller, rates0_rad_s=rates, duration_s=1.0)
    model = AxisModel.nominal(cfg.robot)
    law, ref = make_law(controller, cfg), Reference()
    st_ = law.new_state()
    s = np.concatenate([np.radians([-22.5, 22.5, 0.0]), rates])
    worst = 0.0
    dt = cfg.control.period_s
    for k in range(len(res.u_nm)):
        u = [0.0, 0.0, 0.0]
        law.step(list(s[:3]), list(s[3:]), ref, model, st_, u)
        clamp_axes(u, cfg.robot.body_torque_limit_nm)
        sol = solve_ivp(_rhs(model, np.array(u)), (0.0, dt), s, method="DOP853", rtol=1e-11, atol=1e-13)
        s = sol.y[:, -1]
        worst = max(worst, float(np.max(np.abs(np.degrees(s[:3] - res.x_rad[k + 1])))))
    assert worst < 0.05, worst


def test_constant_torque_single_axis_matches_closed_form(cfg: Any) -> None:
    """No cross rates ⇒ no Coriolis: x(t) = x0 + ½ (u/J1) t² exactly (RK4 is exact for quadratics)."""
    from hil.robot.plant import RigidBodyPlant

    m = AxisModel.nominal(cfg.robot)
    p = RigidBodyPlant(m, 1e-3, 10)
    for _ in range(300):
        p.advance([0.0, 10.0, 0.0])
    assert p.attitude_rad[1] == pytest.approx(0.5 * 10.0 / m.j1[1] * 0.3 ** 2, rel=1e-12)
    assert p.attitude_rad[0] == 0.0 and p.attitude_rad[2] == 0.0


def test_backstepping_stabilizes_within_250_ms(cfg: Any) -> None:
    s = simulate(cfg, "bs").summary(False)
    assert s["settle_ms"]["5"] < 250.0           # measured 165 ms
    assert s["final_error_deg"] < 0.01
    assert s["peak_torque_nm"][0] == pytest.approx(32.1521)  # saturates: the clamp is active


@pytest.mark.parametrize("controller", ["pd", "fl"])
def test_pd_and_fl_stabilize_in_about_250_ms(cfg: Any, controller: str) -> None:
    # "about 250 ms": accept ±10 % (measured 248 ms for both; they saturate the same way)
    t5 = simulate(cfg, controller).summary(False)["settle_ms"]["5"]
    assert 225.0 <= t5 <= 275.0


def test_adaptive_backstepping_rejects_the_papers_disturbance(cfg: Any) -> None:
    res = simulate(cfg, "abs", disturbance="paper", seed=1)
    s = res.summary(True)
    assert s["final_error_deg"] < 0.1
    # estimate converged: mean |L − L̂| after 0.7 s is a small fraction of mean |L|
    assert s["disturbance_estimate_error"] < 0.1 * s["disturbance_mean_abs"]
    assert s["disturbance_mean_abs"] > 5.0  # and the disturbance really was there


def test_fl_under_the_papers_disturbance_does_not_settle_to_1_degree(cfg: Any) -> None:
    s = simulate(cfg, "fl", disturbance="paper", seed=1).summary(False)
    assert s["settle_ms"]["1"] is None
    assert s["final_error_deg"] > 1.0


def test_coriolis_compensation_matters_when_not_saturated(cfg: Any) -> None:
    """Tumbling at 5 rad/s about every axis with the torque limit lifted and 10 kHz control:
    PD+FL follows the closed-form linear response ë + k_d ė + k_p e = 0 (the Coriolis terms are
    cancelled) while plain PD is pushed off it by the unmodelled coupling.

    With the paper's 32 N·m limit the torque saturates for most of a 3 rad/s tumble and FL and
    PD settle within 1 % of each other (measured 567 vs 568 ms); the cancellation only pays
    when there is authority left, e.g. the next test.
    """
    fast = replace(cfg, robot=replace(cfg.robot, body_torque_limit_nm=1e6),
                   control=replace(cfg.control, rate_hz=10000.0))
    x0, w0 = np.radians([10.0, -10.0, 5.0]), np.array([5.0, 5.0, 5.0])
    kp, kd = cfg.control.pd.kp, cfg.control.pd.kd
    l1, l2 = np.roots([1.0, kd, kp])
    dev = {}
    for c in ("pd", "fl"):
        r = simulate(fast, c, x0_deg=np.degrees(x0), rates0_rad_s=w0, duration_s=1.0)
        b = (w0 - l1 * x0) / (l2 - l1)
        a = x0 - b
        xa = np.real(a * np.exp(np.outer(r.t_s, [l1] * 3)) + b * np.exp(np.outer(r.t_s, [l2] * 3)))
        dev[c] = float(np.max(np.abs(np.degrees(r.x_rad - xa))))
    assert dev["fl"] < 0.02          # only ZOH discretization left
    assert dev["pd"] > 10 * dev["fl"]


def test_fl_beats_pd_on_a_fast_tumble_at_the_papers_limit(cfg: Any) -> None:
    """8 rad/s about pitch and yaw: Coriolis is ~40 % of the roll authority; FL settles ≥ 5 % sooner."""
    pd = simulate(cfg, "pd", rates0_rad_s=(0.0, 8.0, 8.0), duration_s=2.0).summary(False)
    fl = simulate(cfg, "fl", rates0_rad_s=(0.0, 8.0, 8.0), duration_s=2.0).summary(False)
    assert fl["settle_ms"]["1"] < 0.95 * pd["settle_ms"]["1"]     # measured 955 vs 1041 ms
    assert fl["settle_ms"]["0.5"] < 0.95 * pd["settle_ms"]["0.5"]


def test_settle_ms_definition() -> None:
    t = np.arange(6) * 1e-3
    err = np.array([[6, 0, 0], [4, 0, 0], [0, 3, 0], [0, 0.9, 0], [0.4, 0, 0], [0.1, 0, 0]], float)
    assert settle_ms(t, err) == {"5": 1.0, "2": 3.0, "1": 3.0, "0.5": 4.0}
    assert settle_ms(t, np.vstack([err[:-1], [[3, 0, 0]]]))["2"] is None


def test_same_seed_same_run_different_seed_different_noise(cfg: Any) -> None:
    a = simulate(cfg, "abs", disturbance="paper", seed=3, duration_s=0.2)
    b = simulate(cfg, "abs", disturbance="paper", seed=3, duration_s=0.2)
    c = simulate(cfg, "abs", disturbance="paper", seed=4, duration_s=0.2)
    assert np.array_equal(a.x_rad, b.x_rad)
    assert not np.array_equal(a.l_rad_s2, c.l_rad_s2)
    assert math.isclose(float(np.mean(a.l_rad_s2)), float(np.mean(c.l_rad_s2)), rel_tol=0.05)
