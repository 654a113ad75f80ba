"""Attitude/rate estimator: a steady-state Kalman filter per axis with a latency and actuator-lag model.

The IMU gives, every period T, an attitude y_θ and a body rate y_ω that are ``latency`` old
(d = round(latency / T) periods) and noisy; the rate carries a slowly varying bias b. Per axis::

    state s = [θ, ω, b],   input a = τ_applied / J1 + f(ω̂)   (the law's own model of ẍ)
    s[j+1] = F s[j] + G a[j],     F = [[1, T, 0], [0, 1, 0], [0, 0, 1]],   G = [T²/2, T, 0]
    z[k]   = H s[k − d] + v,      H = [[1, 0, 0], [0, 1, 1]],   v ~ N(0, diag(σ_θ², σ_ω²))
    process noise  w = G·n_a + [0, 0, n_b],   n_a ~ N(0, σ_a²)  (unmodelled acceleration:
                   inertia error, Coriolis error, disturbance),   n_b ~ N(0, σ_b² T)  (bias walk)

The applied torque is the commanded one through the actuators' first-order lag τ_lag,
discretized exactly for a held command: τ_a[j] = β τ_a[j−1] + (1 − β) τ_cmd[j], β = exp(−T/τ_lag)
(β = 0 without lag).

Algorithm per step k (:meth:`AttitudeEstimator.update`):

1. the delayed estimate ŝ(k − d) is predicted one step with a[k − d − 1] and corrected with
   the fresh sample: ŝ ← ŝ⁻ + K (z − H ŝ⁻), with the steady-state gain K of the filter
   (:func:`steady_state_gain`, the discrete algebraic Riccati equation solved by iteration at
   construction, never in the loop);
2. it is propagated open loop over the d inputs a[k − d] … a[k − 1] (known: the firmware's
   own commands) to the present: the latency model. An exact model makes the latency vanish
   from the estimate; a model error ε in a costs at most ε·(dT)²/2 in θ̂ and ε·dT in ω̂.

The filter's frequency response (measurement → estimate, input a = 0) is the LTI map
:func:`frequency_response`; its delay cost, the low-frequency group delay of ω̂ against the true
rate, is :func:`group_delay_s` — both from the same matrices, so docs and tests use one design.

The estimate replaces the raw ATTITUDE angles and rates as the state the law sees
(``control.estimator.kind = "kalman"``); ``"none"`` passes the sample through.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
import numpy as np

from firmware_py.config import EstimatorConfig


def model_matrices(period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F, G, H of the per-axis model (module docstring)."""
    t = period_s
    f = np.array([[1.0, t, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    g = np.array([0.5 * t * t, t, 0.0])
    h = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    return f, g, h


def steady_state_gain(cfg: EstimatorConfig, period_s: float, iterations: int = 200_000,
                      tol: float = 1e-13) -> np.ndarray:
    """Steady-state Kalman gain K (3×2) of the per-axis model: iterate the Riccati recursion
    P⁻ ← F P F' + Q,  K = P⁻H'(H P⁻ H' + R)⁻¹,  P ← (I − K H) P⁻  to a fixed point."""
    f, g, h = model_matrices(period_s)
    q = np.outer(g, g) * cfg.accel_noise_rad_s2 ** 2
    q[2, 2] += cfg.bias_walk_rad_s ** 2 * period_s
    r = np.diag([math.radians(cfg.attitude_noise_deg) ** 2, cfg.rate_noise_rad_s ** 2])
    p = np.eye(3)
    k = np.zeros((3, 2))
    for _ in range(iterations):
        pm = f @ p @ f.T + q
        k_new = pm @ h.T @ np.linalg.inv(h @ pm @ h.T + r)
        p = (np.eye(3) - k_new @ h) @ pm
        if np.max(np.abs(k_new - k)) < tol:
            return k_new
        k = k_new
    return k


def frequency_response(gain: np.ndarray, period_s: float, delay_periods: int, omega_rad_s: float,
                       ) -> np.ndarray:
    """Complex gain (3×2) from the measurements [y_θ, y_ω] (samples of the *delayed* truth) to the
    present estimate [θ̂, ω̂, b̂] at angular frequency ω, input a = 0.

    Delayed filter: ŝ[k] = (I − KH) F ŝ[k−1] + K z[k] → S(z) = (zI − (I − KH)F)⁻¹ z K Z(z);
    the open-loop propagation over d periods multiplies by F^d (no input).
    """
    f, _, h = model_matrices(period_s)
    z = np.exp(1j * omega_rad_s * period_s)
    a = (np.eye(3) - gain @ h) @ f
    s = np.linalg.solve(z * np.eye(3) - a, z * gain)
    return np.asarray(np.linalg.matrix_power(f, delay_periods) @ s)


def rate_transfer(gain: np.ndarray, period_s: float, delay_periods: int, omega_rad_s: float,
                  sensor_delay_periods: int) -> complex:
    """ω̂ / ω_true at frequency ω for a pure rotation θ = ∫ω seen ``sensor_delay_periods`` late."""
    z = np.exp(1j * omega_rad_s * period_s)
    # θ samples of a sinusoidal rate ω e^{jωt}: the exact integral over one sample, θ = ω/(jω)
    theta_per_rate = 1.0 / (1j * omega_rad_s)
    meas = np.array([theta_per_rate, 1.0]) * z ** (-sensor_delay_periods)
    est = frequency_response(gain, period_s, delay_periods, omega_rad_s) @ meas
    # the open-loop propagation F^d also advances θ̂ by dT ω̂; only ω̂ matters here
    return complex(est[1])


def group_delay_s(gain: np.ndarray, period_s: float, delay_periods: int, sensor_delay_periods: int,
                  omega_rad_s: float = 1.0) -> float:
    """Low-frequency delay of ω̂ behind the true rate, −d(phase)/dω at ``omega_rad_s`` (s).

    With the latency modelled (delay_periods = sensor_delay_periods) and a = 0 the estimate is
    still late by the filter's own smoothing; with a known input that part is carried by the model.
    """
    h = 1e-3 * omega_rad_s
    p1 = np.angle(rate_transfer(gain, period_s, delay_periods, omega_rad_s - h, sensor_delay_periods))
    p2 = np.angle(rate_transfer(gain, period_s, delay_periods, omega_rad_s + h, sensor_delay_periods))
    return float(-(p2 - p1) / (2 * h))


class AttitudeEstimator:
    """Three axes of the filter; ``x`` and ``xdot`` are the estimates the law uses (updated in place)."""

    def __init__(self, cfg: EstimatorConfig, period_s: float) -> None:
        self.cfg = cfg
        self.period_s = period_s
        k = steady_state_gain(cfg, period_s)
        self.k = k
        self.k_rows = [float(v) for v in k.ravel()]   # k00 k01 k10 k11 k20 k21
        self.d = max(0, round(cfg.latency_ms * 1e-3 / period_s))
        self.beta = math.exp(-period_s / (cfg.lag_ms * 1e-3)) if cfg.lag_ms > 0.0 else 0.0
        n = self.d + 1
        self.hist = [[0.0] * n for _ in range(3)]    # a[j] per axis, ring buffer of d+1 inputs
        self.head = 0                                 # index of the newest input a[k−1]
        self.th = [0.0, 0.0, 0.0]                     # delayed estimate ŝ(k − d)
        self.om = [0.0, 0.0, 0.0]
        self.bias = [0.0, 0.0, 0.0]
        self.tau_a = [0.0, 0.0, 0.0]                  # modelled applied torque
        self.x = [0.0, 0.0, 0.0]                      # present estimate θ̂(k), ω̂(k)
        self.xdot = [0.0, 0.0, 0.0]
        self.started = False

    def reset(self, attitude_rad: Sequence[float], rates_rad_s: Sequence[float]) -> None:
        """Start from a sample (no history, zero bias and torque)."""
        for i in range(3):
            self.th[i] = self.x[i] = attitude_rad[i]
            self.om[i] = self.xdot[i] = rates_rad_s[i]
            self.bias[i] = 0.0
            self.tau_a[i] = 0.0
            h = self.hist[i]
            for j in range(len(h)):
                h[j] = 0.0
        self.started = True

    def update(self, attitude_rad: Sequence[float], rates_rad_s: Sequence[float], fresh: bool,
               tau_cmd_nm: Sequence[float], j1: Sequence[float], coriolis: Sequence[float]) -> None:
        """One period: ``tau_cmd_nm`` is the body torque commanded over the period that just ended,
        ``fresh`` whether the sample is new since the last call."""
        if not self.started:
            self.reset(attitude_rad, rates_rad_s)
            return
        t = self.period_s
        half_t2 = 0.5 * t * t
        beta = self.beta
        w = self.xdot
        # input a[k−1] of every axis from the previous present estimate (Coriolis f(ω̂))
        n = self.d + 1
        head = self.head + 1
        if head == n:
            head = 0
        self.head = head
        fx = coriolis[0] * w[1] * w[2]
        fy = coriolis[1] * w[0] * w[2]
        fz = coriolis[2] * w[0] * w[1]
        k00, k01, k10, k11, k20, k21 = self.k_rows
        for i in range(3):
            ta = beta * self.tau_a[i] + (1.0 - beta) * tau_cmd_nm[i]
            self.tau_a[i] = ta
            h = self.hist[i]
            h[head] = ta / j1[i] + (fx if i == 0 else (fy if i == 1 else fz))
            # 1. delayed filter: predict with a[k−d−1] (the slot after head, i.e. the oldest), correct
            a_old = h[head + 1 if head + 1 < n else 0] if n > 1 else h[head]
            th = self.th[i] + t * self.om[i] + half_t2 * a_old
            om = self.om[i] + t * a_old
            b = self.bias[i]
            if fresh:
                r0 = attitude_rad[i] - th
                r1 = rates_rad_s[i] - om - b
                th += k00 * r0 + k01 * r1
                om += k10 * r0 + k11 * r1
                b += k20 * r0 + k21 * r1
            self.th[i] = th
            self.om[i] = om
            self.bias[i] = b
            # 2. latency: propagate over a[k−d] … a[k−1]
            j = head + 2 if n > 1 else head
            for _ in range(self.d):
                if j >= n:
                    j -= n
                a = h[j]
                th += t * om + half_t2 * a
                om += t * a
                j += 1
            self.x[i] = th
            self.xdot[i] = om
