"""Attitude/rate Kalman filter: gain, frequency response and latency model against the design."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov
from scipy.spatial.transform import Rotation

from firmware_py.config import EstimatorConfig
from firmware_py.estimator import (
    AttitudeEstimator,
    euler_rate_matrix,
    frequency_response,
    group_delay_s,
    model_matrices,
    steady_state_gain,
)

T = 1e-3
CFG = EstimatorConfig(kind="kalman", accel_noise_rad_s2=3.0, latency_ms=2.0, lag_ms=0.0, kinematics="paper")
J1 = (1.0, 1.0, 1.0)
NO_CORIOLIS = (0.0, 0.0, 0.0)


def test_gain_solves_riccati() -> None:
    f, g, h = model_matrices(T)
    q = np.outer(g, g) * CFG.accel_noise_rad_s2 ** 2
    q[2, 2] += CFG.bias_walk_rad_s ** 2 * T
    r = np.diag([math.radians(CFG.attitude_noise_deg) ** 2, CFG.rate_noise_rad_s ** 2])
    p = solve_discrete_are(f.T, h.T, q, r)           # a priori covariance
    k_ref = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
    np.testing.assert_allclose(steady_state_gain(CFG, T), k_ref, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("omega", [2.0, 20.0, 150.0])
@pytest.mark.parametrize("channel", [0, 1])
def test_frequency_response_matches_simulation(omega: float, channel: int) -> None:
    """Drive one measurement channel with a sine (zero input torque): the steady-state amplitude and
    phase of θ̂ and ω̂ are those of the closed-form LTI map."""
    est = AttitudeEstimator(CFG, T)
    n = 6000
    t = np.arange(n) * T
    zin = np.cos(omega * t)
    out = np.empty((n, 2))
    for k in range(n):
        att = [zin[k] if channel == 0 else 0.0, 0.0, 0.0]
        rate = [zin[k] if channel == 1 else 0.0, 0.0, 0.0]
        if k == 0:
            est.reset([0.0] * 3, [0.0] * 3)
        else:
            est.update(att, rate, True, (0.0, 0.0, 0.0), J1, NO_CORIOLIS)
        out[k] = est.x[0], est.xdot[0]
    hz = frequency_response(est.k, T, est.d, omega)[:2, channel]
    tail = slice(n // 2, n)
    basis = np.column_stack([np.cos(omega * t[tail]), -np.sin(omega * t[tail])])
    for j in range(2):
        coef, *_ = np.linalg.lstsq(basis, out[tail, j], rcond=None)
        got = complex(coef[0], coef[1])
        assert abs(got - hz[j]) < 1e-6 * max(1.0, abs(hz[j]))


def test_latency_model_removes_delay_with_known_input() -> None:
    """Constant torque, measurements d periods late: with the latency modelled the estimate is the
    present truth; without it, it lags by d periods: θ error = closed form of the delayed parabola."""
    a = 5.0                                    # rad/s² from τ = a J1
    d = 2
    n = 800
    truth = [(0.5 * a * (k * T) ** 2, a * k * T) for k in range(n + d)]
    results = {}
    for latency_ms in (2.0, 0.0):
        # bias_walk 0 has no stabilising gain (refused); a tiny walk keeps the bias out of the way
        est = AttitudeEstimator(replace(CFG, latency_ms=latency_ms, bias_walk_rad_s=1e-6), T)
        est.reset([0.0] * 3, [0.0] * 3)
        for k in range(1, n):
            th, om = truth[max(0, k - d)]      # what the IMU shows at step k
            est.update([th, 0.0, 0.0], [om, 0.0, 0.0], True, (a if k - 1 >= 0 else 0.0, 0.0, 0.0), J1,
                       NO_CORIOLIS)
        results[latency_ms] = (est.x[0], est.xdot[0])
    k = n - 1
    th_now, om_now = truth[k]
    th_late, om_late = truth[k - d]
    assert results[2.0][0] == pytest.approx(th_now, abs=1e-9)
    assert results[2.0][1] == pytest.approx(om_now, abs=1e-7)
    # unmodelled latency: the filter tracks the delayed truth, d·T behind
    assert results[0.0][0] == pytest.approx(th_late, abs=1e-6)
    assert results[0.0][1] == pytest.approx(om_late, abs=1e-5)


def test_group_delay_of_sensor_latency_is_d_periods() -> None:
    k = steady_state_gain(CFG, T)
    base = group_delay_s(k, T, 0, 0)
    assert group_delay_s(k, T, 0, 2) - base == pytest.approx(2 * T, rel=1e-4)
    assert base > 0.0                          # the price of the smoothing (docs/control.md)


def test_euler_rate_matrix_against_rotation_kinematics() -> None:
    rng = np.random.default_rng(1)
    m = [0.0] * 9
    for _ in range(20):
        eul = rng.uniform([-0.8, -0.8, -math.pi], [0.8, 0.8, math.pi])
        w = rng.normal(0.0, 2.0, 3)
        r0 = Rotation.from_euler("ZYX", eul[::-1])
        dt = 1e-7
        r1 = r0 * Rotation.from_rotvec(w * dt)          # body rates: right multiplication
        e1 = r1.as_euler("ZYX")[::-1]
        num = (e1 - eul) / dt
        euler_rate_matrix(eul[0], eul[1], m)
        np.testing.assert_allclose(np.asarray(m).reshape(3, 3) @ w, num, rtol=1e-4, atol=1e-5)


def test_euler_filter_returns_body_rates() -> None:
    """A steady rotation seen with Euler kinematics: the law gets the body rates back, no bias."""
    w = np.array([0.3, -0.2, 0.5])
    r = Rotation.from_euler("ZYX", [0.0, 0.3, -0.4])
    est = AttitudeEstimator(replace(CFG, kinematics="euler", latency_ms=0.0), T)
    for k in range(3000):
        eul = r.as_euler("ZYX")[::-1]
        if k == 0:
            est.reset(list(eul), list(w))
        else:
            est.update(list(eul), list(w), True, (0.0, 0.0, 0.0), J1, NO_CORIOLIS)
        r = r * Rotation.from_rotvec(w * T)
    np.testing.assert_allclose(est.xdot, w, atol=2e-3)
    np.testing.assert_allclose(est.bias, 0.0, atol=2e-3)


def test_noise_reduction_of_rate() -> None:
    """White rate and angle noise at the configured levels: the std of ω̂ is the design's, from the
    stationary covariance X = A X Aᵀ + K R Kᵀ of the filter (A = (I − KH) F), and below the raw rate's."""
    rng = np.random.default_rng(0)
    est = AttitudeEstimator(replace(CFG, latency_ms=0.0), T)
    est.reset([0.0] * 3, [0.0] * 3)
    raw, filt = [], []
    s_th, s_om = math.radians(CFG.attitude_noise_deg), CFG.rate_noise_rad_s
    for _ in range(40000):
        y = rng.normal(0.0, s_om)
        est.update([rng.normal(0.0, s_th), 0.0, 0.0], [y, 0.0, 0.0], True, (0.0, 0.0, 0.0), J1, NO_CORIOLIS)
        raw.append(y)
        filt.append(est.xdot[0])
    f, _, h = model_matrices(T)
    a = (np.eye(3) - est.k @ h) @ f
    x = solve_discrete_lyapunov(a, est.k @ np.diag([s_th ** 2, s_om ** 2]) @ est.k.T)
    design = math.sqrt(x[1, 1])
    assert np.std(filt[1000:]) == pytest.approx(design, rel=0.05)
    assert design < 0.7 * np.std(raw)
