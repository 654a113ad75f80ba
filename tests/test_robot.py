"""The simulated robot (hil/robot/body.py): paper model, conservation, torque–speed limit, lag, throw."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import Config
from firmware_py.model import AxisModel, body_torque
from hil.robot.body import G_M_S2, RobotFeatures, SimRobot, Throw, hub_torque_available
from hil.robot.imu_sim import specific_force_body
from hil.robot.plant import rk4_period

X0 = [math.radians(-22.5), math.radians(22.5), 0.0]
HIGH = Throw(release_s=0.0, height_m=50.0)   # no impact within the tests' horizon


def _norm(v: list[float]) -> float:
    return math.sqrt(sum(x * x for x in v))


def test_general_model_with_everything_off_is_the_paper_model(cfg: Config) -> None:
    """The 26-state general derivative, all effects off, reproduces agro sim's 6-state RK4."""
    r = SimRobot(cfg.robot, RobotFeatures(), HIGH, X0, [1.0, -0.5, 0.3], fast_path=False)
    tau = [6.0, -4.0, -6.0, 4.0, 1.5, 1.5, 1.5, 1.5]
    r.tau_cmd_nm[:] = tau
    m = AxisModel.nominal(cfg.robot)
    u = body_torque(m.delta_rad[0], m.delta_rad[1], tau)
    ref = (*X0, 1.0, -0.5, 0.3)
    for _ in range(50):
        r.advance(1e-3)
        ref = rk4_period(ref, u, (0.0, 0.0, 0.0), m.coriolis, m.inv_j1, 1e-3, 10)
    assert r.state[0:6] == pytest.approx(list(ref), abs=1e-12)
    # and the fast path is that code
    f = SimRobot(cfg.robot, RobotFeatures(), HIGH, X0, [1.0, -0.5, 0.3])
    f.tau_cmd_nm[:] = tau
    for _ in range(50):
        f.advance(1e-3)
    assert f.state[0:6] == pytest.approx(list(ref), abs=1e-12)


@pytest.mark.parametrize("lag_ms", [0.0, 2.0])
def test_rigid_body_with_wheels_conserves_angular_momentum(cfg: Config, lag_ms: float) -> None:
    """No external torque: |I Ω + h_w| is constant (body axes), whatever the hub motors do.

    (Steering torques stay 0: with fixed δ the paper's 4 τδ yaw torque has no reacting module,
    see test_steering_joints_conserve_yaw_momentum_through_the_stops for the moving-δ model.)"""
    feat = RobotFeatures(dynamics="rigid", wheel_momentum=True, speed_limit=True, lag_s=lag_ms / 1e3)
    r = SimRobot(cfg.robot, feat, HIGH, X0, [2.0, -1.5, 1.0])
    for i, w in enumerate((30.0, -20.0, 10.0, 5.0)):
        r.set_wheel_speed(i, w)
    h0 = _norm(r.angular_momentum())
    for k in range(400):
        hubs = [15.0 * math.sin(0.02 * k), -12.0, -8.0, 20.0 * math.cos(0.03 * k)]
        r.tau_cmd_nm[:] = [*hubs, 0.0, 0.0, 0.0, 0.0]
        r.advance(1e-3)
    h1 = _norm(r.angular_momentum())
    assert abs(h1 - h0) / h0 < 1e-7
    assert max(abs(w) for w in r.wheel_speed_rad_s()) > 50.0   # the wheels really took momentum


def test_paper_coupling_does_not_conserve_momentum(cfg: Config) -> None:
    """Contrast: the paper's J2 terms (J2 ≠ J1 differences) change |J1 Ω| — the check above can fail."""
    r = SimRobot(cfg.robot, RobotFeatures(), HIGH, X0, [2.0, -1.5, 1.0])
    h0 = _norm(r.angular_momentum())
    for _ in range(400):
        r.advance(1e-3)
    assert abs(_norm(r.angular_momentum()) - h0) / h0 > 1e-3


def test_steering_joints_conserve_yaw_momentum_through_the_stops(cfg: Config) -> None:
    """Steering torque spins the modules one way and the body the other, until the joint limits."""
    feat = RobotFeatures(dynamics="rigid", steering_dynamics=True, module_inertia_kgm2=0.02)
    r = SimRobot(cfg.robot, feat, HIGH, [0.0, 0.0, 0.0], [0.0, 0.0, 0.5])
    hz0 = r.angular_momentum()[2]
    r.tau_cmd_nm[4:8] = [2.0, 2.0, 2.0, 2.0]
    for _ in range(300):
        r.advance(1e-3)
    assert r.angular_momentum()[2] == pytest.approx(hz0, rel=1e-6)
    # the modules (pushed with −τδ) ran into the joint limit (−90 deg) and stay near it
    assert max(r.delta_rad) < math.radians(cfg.robot.steer_min_deg) + 0.05
    assert r.rates_rad_s[2] > 0.5    # the body yawed the other way


@settings(max_examples=200, deadline=None)
@given(tau=st.floats(-30, 30), w=st.floats(-400, 400))
def test_torque_speed_curve(tau: float, w: float) -> None:
    """Motoring: |τ| ≤ τ_max (1 − |ω|/ω_lim)⁺, never a sign change; braking: untouched."""
    out = hub_torque_available(tau, w, 22.735, 150.0)
    if tau * w <= 0:
        assert out == tau
    else:
        cap = max(0.0, 22.735 * (1.0 - abs(w) / 150.0))
        assert abs(out) <= cap + 1e-12
        assert out * tau >= 0
        assert abs(out) == pytest.approx(min(abs(tau), cap))


def test_wheel_speed_never_exceeds_the_limit(cfg: Config) -> None:
    feat = RobotFeatures(dynamics="rigid", wheel_momentum=True, speed_limit=True)
    r = SimRobot(cfg.robot, feat, HIGH, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    r.tau_cmd_nm[:] = [22.735, 22.735, -22.735, -22.735, 0.0, 0.0, 0.0, 0.0]
    peak = 0.0
    for _ in range(300):
        r.advance(1e-3)
        peak = max(peak, *(abs(w) for w in r.wheel_speed_rad_s()))
    assert peak <= 150.0 + 1e-6
    assert peak > 140.0            # it does get close: the limit, not the torque, ends the spin-up
    assert abs(r.delivered_torque_nm()[0]) < 0.1 * 22.735


def test_first_order_lag_step_response(cfg: Config) -> None:
    """τ_a(t) = τ_cmd (1 − e^{−t/T}) (RK4 on the lag state vs the closed form)."""
    T = 0.002
    r = SimRobot(cfg.robot, RobotFeatures(lag_s=T), HIGH, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    r.tau_cmd_nm[:] = [10.0, -5.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0]
    for k in range(1, 11):
        r.advance(1e-3)
        t = k * 1e-3
        d = r.delivered_torque_nm()
        assert d[0] == pytest.approx(10.0 * (1 - math.exp(-t / T)), rel=1e-7)
        assert d[1] == pytest.approx(-5.0 * (1 - math.exp(-t / T)), rel=1e-7)
        assert d[4] == pytest.approx(2.0 * (1 - math.exp(-t / T)), rel=1e-7)


def test_throw_free_fall_then_impact(cfg: Config) -> None:
    th = Throw(release_s=0.05, height_m=0.85, vz0_m_s=0.0, impact_s=0.03)
    t_imp = 0.05 + math.sqrt(2 * 0.85 / G_M_S2)
    assert th.impact_time_s == pytest.approx(t_imp)
    assert th.vertical_specific_force(0.01) == G_M_S2
    assert th.vertical_specific_force(0.3) == 0.0
    spike = th.vertical_specific_force(t_imp + 0.01)
    assert spike == pytest.approx(G_M_S2 + math.sqrt(2 * G_M_S2 * 0.85) / 0.03)
    assert th.vertical_specific_force(t_imp + 0.05) == G_M_S2
    r = SimRobot(cfg.robot, RobotFeatures(), th, [0.1, -0.1, 0.0], [0.5, 0.0, 0.0])
    while r.t_s < 0.6:
        r.advance(1e-3)
    assert r.landed and r.attitude_at_impact_rad is not None
    # body stops turning on the ground; the attitude at impact is the free rotation up to t_imp
    assert r.rates_rad_s == [0.0, 0.0, 0.0]
    assert r.attitude_at_impact_rad[0] == pytest.approx(0.1 + 0.5 * t_imp, abs=1e-9)


@settings(max_examples=50, deadline=None)
@given(phi=st.floats(-3.0, 3.0), theta=st.floats(-1.5, 1.5), psi=st.floats(-3.0, 3.0))
def test_specific_force_matches_the_imu_simulators_rotation(cfg: Config, phi: float, theta: float,
                                                            psi: float) -> None:
    """Resting (held) robot: our F(sin θ, −sin φ cos θ, −cos φ cos θ) vs imu_sim's Rᵀ(a − g)."""
    r = SimRobot(cfg.robot, RobotFeatures(), Throw(release_s=1.0), [phi, theta, psi], [0.0, 0.0, 0.0])
    ours = r.specific_force_frd_m_s2(0.0)
    theirs = specific_force_body((phi, theta, psi), (0.0, 0.0, 0.0))
    assert ours == pytest.approx(theirs, abs=1e-9)
