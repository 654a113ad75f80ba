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

T in the predictions is, per input, the interval it was applied over (the actual step interval:
equal to the period on the fixed grid, following the samples with ``[loop] imu_trigger``); the gain K
is the one designed for the nominal period.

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


# A step interval longer than this many periods restarts the filter from the sample (after a FAULT
# or a stale IMU the model has nothing to propagate over).
MAX_GAP_PERIODS = 10


class AttitudeEstimator:
    """Three axes of the filter; ``x`` and ``xdot`` are the estimates the law uses (updated in place)."""

    def __init__(self, cfg: EstimatorConfig, period_s: float, max_latency_s: float = 0.0) -> None:
        self.cfg = cfg
        self.period_s = period_s
        k = steady_state_gain(cfg, period_s)
        self.k = k
        self.k_rows = [float(v) for v in k.ravel()]   # k00 k01 k10 k11 k20 k21
        # d: the delay in periods the filter assumes now; control.estimator.latency_ms is its floor, a
        # measured sample age (update's latency_s) raises it, up to d_max (max_latency_s: the ring)
        self.d_min = max(0, round(cfg.latency_ms * 1e-3 / period_s))
        self.d_max = max(self.d_min, math.ceil(max_latency_s / period_s - 1e-9))
        self.d = self.d_min
        self.beta = math.exp(-period_s / (cfg.lag_ms * 1e-3)) if cfg.lag_ms > 0.0 else 0.0
        self.lag_s = cfg.lag_ms * 1e-3
        self.max_gap_s = MAX_GAP_PERIODS * period_s
        n = self.d_max + 1
        self.hist = [[0.0] * n for _ in range(3)]    # a[j] per axis, ring buffer of d_max+1 inputs
        self.hist_dt = [period_s] * n                 # how long each a[j] was applied (s): the step interval
        self.head = 0                                 # index of the newest input a[k−1]
        self.th = [0.0, 0.0, 0.0]                     # delayed estimate ŝ(k − d)
        self.om = [0.0, 0.0, 0.0]
        self.bias = [0.0, 0.0, 0.0]
        self.tau_a = [0.0, 0.0, 0.0]                  # modelled applied torque
        self.x = [0.0, 0.0, 0.0]                      # present estimate θ̂(k), ω̂(k)
        self.xdot = [0.0, 0.0, 0.0]
        self.started = False
        self.euler = cfg.kinematics == "euler"
        self._w = [0.0] * 9                           # W(φ, θ) scratch
        self._y = [0.0, 0.0, 0.0]                     # measured Euler-angle rates
        self._ed = [0.0, 0.0, 0.0]                    # present Euler-angle rate estimate

    def reset(self, attitude_rad: Sequence[float], rates_rad_s: Sequence[float]) -> None:
        """Start from a sample (no history, zero bias and torque)."""
        m = [0.0] * 9
        euler_rate_matrix(attitude_rad[0], attitude_rad[1], m)
        p, q, r = rates_rad_s[0], rates_rad_s[1], rates_rad_s[2]
        e = ([m[0] * p + m[1] * q + m[2] * r, m[4] * q + m[5] * r, m[7] * q + m[8] * r]
             if self.euler else [p, q, r])
        for i in range(3):
            self.th[i] = self.x[i] = attitude_rad[i]
            self.om[i] = e[i]
            self.xdot[i] = rates_rad_s[i]
            self.bias[i] = 0.0
            self.tau_a[i] = 0.0
            h = self.hist[i]
            for j in range(len(h)):
                h[j] = 0.0
        for j in range(len(self.hist_dt)):
            self.hist_dt[j] = self.period_s
        self.d = self.d_min
        self.started = True

    def update(self, attitude_rad: Sequence[float], rates_rad_s: Sequence[float], fresh: bool,
               tau_cmd_nm: Sequence[float], j1: Sequence[float], coriolis: Sequence[float],
               dt_s: float | None = None, latency_s: float | None = None) -> None:
        """One step: ``tau_cmd_nm`` is the body torque commanded over the interval that just ended,
        ``dt_s`` that interval (the actual step interval; None: the nominal period), ``fresh``
        whether the sample is new since the last call, ``latency_s`` the sample's measured age
        (None: the configured latency).

        Measured latency: with a fresh sample the delay becomes d* = round(latency / T), clamped to
        [round(latency_ms / T), d_max], approached by at most one period per step, so the delayed
        estimate ŝ(k − d) advances by m = 1 + d_prev − d ∈ {0, 1, 2} steps (inputs a[k − 1 − d_prev],
        a[k − d_prev]) before the correction; the propagation to the present then runs over the d
        inputs a[k − d] … a[k − 1]. With d constant (m = 1) this is the fixed-latency filter.

        Each input a[j] is kept with its own interval h_j, and every prediction uses it:
        θ ← θ + h ω + h²/2 a,  ω ← ω + h a,  β = exp(−h / τ_lag). On a fixed grid (h = T) this is the
        fixed-period filter of the module docstring, bit for bit. With the IMU-triggered loop the
        steps follow the samples' arrival: the filter's clock is then the firmware's clock, so a
        watchdog step (no sample within 1.5 T) followed by the late sample advances the model by the
        time that really passed, not by two periods (which would leave it one period ahead of the
        measurements from then on)."""
        if not self.started or (dt_s is not None and dt_s > self.max_gap_s):
            self.reset(attitude_rad, rates_rad_s)   # first sample, or a gap (FAULT, stale IMU): start over
            return
        t = self.period_s if dt_s is None else (dt_s if dt_s > 0.0 else 0.0)
        beta = self.beta if t == self.period_s else (
            math.exp(-t / self.lag_s) if self.lag_s > 0.0 else 0.0)
        euler = self.euler
        wb = self.xdot
        n = self.d_max + 1
        d_prev = self.d
        d = d_prev
        if fresh and latency_s is not None:
            target = round(latency_s / self.period_s) if latency_s > 0.0 else 0
            if target < self.d_min:
                target = self.d_min
            elif target > self.d_max:
                target = self.d_max
            if target > d:
                d += 1
            elif target < d:
                d -= 1
            self.d = d
        steps = 1 + d_prev - d
        head = self.head + 1
        if head == n:
            head = 0
        self.head = head
        hdt = self.hist_dt
        hdt[head] = t
        # body acceleration a[k−1] = τ_a / J1 + f(Ω̂), then in Euler-angle rates: a_e = W(x̂) a
        b0 = beta * self.tau_a[0] + (1.0 - beta) * tau_cmd_nm[0]
        b1 = beta * self.tau_a[1] + (1.0 - beta) * tau_cmd_nm[1]
        b2 = beta * self.tau_a[2] + (1.0 - beta) * tau_cmd_nm[2]
        self.tau_a[0] = b0
        self.tau_a[1] = b1
        self.tau_a[2] = b2
        ax = b0 / j1[0] + coriolis[0] * wb[1] * wb[2]
        ay = b1 / j1[1] + coriolis[1] * wb[0] * wb[2]
        az = b2 / j1[2] + coriolis[2] * wb[0] * wb[1]
        xe = self.x
        m = self._w
        if euler:
            euler_rate_matrix(xe[0], xe[1], m)
            self.hist[0][head] = m[0] * ax + m[1] * ay + m[2] * az
            self.hist[1][head] = m[4] * ay + m[5] * az
            self.hist[2][head] = m[7] * ay + m[8] * az
        else:
            self.hist[0][head] = ax
            self.hist[1][head] = ay
            self.hist[2][head] = az
        # measured Euler-angle rates W(φ_m, θ_m) y_Ω
        y = self._y
        if euler:
            euler_rate_matrix(attitude_rad[0], attitude_rad[1], m)
            p, q, r = rates_rad_s[0], rates_rad_s[1], rates_rad_s[2]
            y[0] = m[0] * p + m[1] * q + m[2] * r
            y[1] = m[4] * q + m[5] * r
            y[2] = m[7] * q + m[8] * r
        else:
            y[0] = rates_rad_s[0]
            y[1] = rates_rad_s[1]
            y[2] = rates_rad_s[2]
        k00, k01, k10, k11, k20, k21 = self.k_rows
        ed = self._ed
        # 1. slots of the inputs that advance the delayed estimate: a[k − 1 − d_prev] (and a[k − d_prev])
        j_old = head - d_prev
        if j_old < 0:
            j_old += n
        j_next = j_old + 1 if j_old + 1 < n else 0
        t_old = hdt[j_old]
        half_t2_old = 0.5 * t_old * t_old
        t_next = hdt[j_next]
        half_t2_next = 0.5 * t_next * t_next
        j_first = head - d + 1               # a[k − d]: the first input of the propagation
        if j_first < 0:
            j_first += n
        for i in range(3):
            h = self.hist[i]
            th = self.th[i]
            om = self.om[i]
            if steps > 0:
                a_old = h[j_old]
                th = th + t_old * om + half_t2_old * a_old     # (the fixed filter's association)
                om = om + t_old * a_old
                if steps > 1:
                    a_next = h[j_next]
                    th = th + t_next * om + half_t2_next * a_next
                    om = om + t_next * a_next
            b = self.bias[i]
            if fresh:
                r0 = attitude_rad[i] - th
                r1 = y[i] - om - b
                th += k00 * r0 + k01 * r1
                om += k10 * r0 + k11 * r1
                b += k20 * r0 + k21 * r1
            self.th[i] = th
            self.om[i] = om
            self.bias[i] = b
            # 2. latency: propagate over a[k−d] … a[k−1]
            j = j_first
            for _ in range(d):
                if j >= n:
                    j -= n
                a = h[j]
                tj = hdt[j]
                th += tj * om + 0.5 * tj * tj * a
                om += tj * a
                j += 1
            xe[i] = th
            ed[i] = om
        # the law's rates are body rates: Ω̂ = W(x̂)⁻¹ ẋ̂
        if euler:
            sp, cp = math.sin(xe[0]), math.cos(xe[0])
            st, ct = math.sin(xe[1]), math.cos(xe[1])
            wb[0] = ed[0] - st * ed[2]
            wb[1] = cp * ed[1] + sp * ct * ed[2]
            wb[2] = -sp * ed[1] + cp * ct * ed[2]
        else:
            wb[0] = ed[0]
            wb[1] = ed[1]
            wb[2] = ed[2]


def euler_rate_matrix(roll_rad: float, pitch_rad: float, out: list[float]) -> None:
    """W (row-major 3×3) with [φ̇, θ̇, ψ̇] = W [p, q, r] for ZYX Euler angles (MAVLink ATTITUDE)::

        W = [[1, sin φ tan θ, cos φ tan θ], [0, cos φ, −sin φ], [0, sin φ / cos θ, cos φ / cos θ]]
    """
    sp, cp = math.sin(roll_rad), math.cos(roll_rad)
    ct = math.cos(pitch_rad)
    if -1e-6 < ct < 1e-6:   # gimbal lock: keep W finite (the IMU's max_angle envelope stays away)
        ct = 1e-6 if ct >= 0.0 else -1e-6
    tt = math.sin(pitch_rad) / ct
    out[0] = 1.0
    out[1] = sp * tt
    out[2] = cp * tt
    out[3] = 0.0
    out[4] = cp
    out[5] = -sp
    out[6] = 0.0
    out[7] = sp / ct
    out[8] = cp / ct
