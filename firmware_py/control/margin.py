"""Discrete-time stability margin of a linear attitude loop against an inertia error.

Near the target every law here is PD on one axis: a_cmd = u / J1 = −k_p θ_m − k_d ω_m
(backstepping: k_p = Γ/Λ + K1 K2, k_d = K1 + K2; sbs: the same with K1 = k1). The true axis has
inertia J1 / ρ (ρ = J1_model / J1_true: ρ = 1.25 is a robot 20 % *lighter* than the model,
ρ = 1/1.2 one 20 % heavier), so the loop per period T is::

    θ̈ = ρ v,   v̇ = (a_cmd − v) / τ_lag          (actuator lag; v = a_cmd when τ_lag = 0)
    a_cmd held over [kT, (k+1)T)   (zero-order hold)
    θ_m[k] = θ[k − d],  ω_m[k] = ω[k − d]      (d periods of sensor latency)

discretized exactly (matrix exponential of the ZOH system) into x[k+1] = M(ρ) x[k] with
x = [θ, ω, v, θ[k−1], ω[k−1], …, θ[k−d], ω[k−d]]. The loop is stable iff the spectral radius
r(M) < 1. :func:`max_stable_rho` bisects for the largest ρ with r < 1 (the gain margin: the
loop tolerates a true inertia down to J1 / ρ_max).

Closed form (no lag, d = 0): M = [[1 − ρk_pT²/2, T − ρk_dT²/2], [−ρk_pT, 1 − ρk_dT]] and the
Jury conditions give stability iff 0 < ρ k_p and ρ k_d T < 2 (and k_p T/2 < k_d), so
ρ_max = 2 / (k_d T): the paper's backstepping (k_d = 1820 at 1 kHz) has ρ_max = 1.099 — it is
unstable on a robot 20 % lighter than its model (ρ = 1.25), which is the limit cycle seen in HIL.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm


def loop_matrix(kp: float, kd: float, period_s: float, rho: float = 1.0, lag_s: float = 0.0,
                delay_periods: int = 0) -> np.ndarray:
    """M(ρ) of the module docstring."""
    t = period_s
    d = delay_periods
    if lag_s > 0.0:
        # continuous [θ, ω, v] with input a_cmd: θ' = ω, ω' = ρ v, v' = (a − v)/τ
        a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, rho], [0.0, 0.0, -1.0 / lag_s]])
        b = np.array([0.0, 0.0, 1.0 / lag_s])
    else:
        # v ≡ a_cmd: keep a dummy v state that the law overwrites each period
        a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        b = np.array([0.0, rho, 0.0])
    aug = np.zeros((4, 4))
    aug[:3, :3] = a
    aug[:3, 3] = b
    e = expm(aug * t)
    ad, bd = e[:3, :3].copy(), e[:3, 3].copy()
    if lag_s <= 0.0:
        ad[2, :] = 0.0   # the dummy v is not a state (its eigenvalue would be a spurious 1)
        bd[2] = 0.0
    n = 3 + 2 * d
    m = np.zeros((n, n))
    # the law reads the oldest measurement: θ, ω of d periods ago
    meas = np.zeros(n)
    if d == 0:
        meas_th, meas_om = 0, 1
    else:
        meas_th, meas_om = 3 + 2 * (d - 1), 4 + 2 * (d - 1)
    meas[meas_th] = -kp
    meas[meas_om] = -kd
    m[:3, :3] = ad
    m[:3, :] += np.outer(bd, meas)
    if d > 0:
        m[3, 0] = 1.0   # θ[k] → slot 1 (θ one period old at k+1)
        m[4, 1] = 1.0
        for j in range(1, d):
            m[3 + 2 * j, 3 + 2 * (j - 1)] = 1.0
            m[4 + 2 * j, 4 + 2 * (j - 1)] = 1.0
    return m


def spectral_radius(m: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(m))))


def max_stable_rho(kp: float, kd: float, period_s: float, lag_s: float = 0.0, delay_periods: int = 0,
                   hi: float = 100.0, tol: float = 1e-6) -> float:
    """Largest ρ (bisection on (0, hi]) for which the loop is stable; 0 if it is unstable already
    at tiny ρ, ``hi`` if stable up to it. Assumes the stable set is an interval (0, ρ_max)."""
    def stable(rho: float) -> bool:
        return spectral_radius(loop_matrix(kp, kd, period_s, rho, lag_s, delay_periods)) < 1.0

    lo = 1e-3
    if not stable(lo):
        return 0.0
    if stable(hi):
        return hi
    h = hi
    while h - lo > tol * max(1.0, lo):
        mid = 0.5 * (lo + h)
        if stable(mid):
            lo = mid
        else:
            h = mid
    return lo


def pd_equivalent(k1: float, k2: float, gamma_over_lambda: float = 1.0) -> tuple[float, float]:
    """(k_p, k_d) of backstepping linearized at the target: Γ/Λ + K1 K2 and K1 + K2."""
    return gamma_over_lambda + k1 * k2, k1 + k2


def margin_report(k1: float, k2: float, period_s: float, lag_s: float, delay_periods: int,
                  gamma_over_lambda: float = 1.0) -> dict[str, float]:
    """Spectral radius at ρ = 1/1.2, 1, 1.25 (inertia +20 %, nominal, −20 %) and ρ_max,
    for the gains at the target with the given lag and latency."""
    kp, kd = pd_equivalent(k1, k2, gamma_over_lambda)
    out = {f"radius_rho_{name}": round(spectral_radius(loop_matrix(kp, kd, period_s, rho, lag_s,
                                                                     delay_periods)), 6)
           for name, rho in (("0.833", 1.0 / 1.2), ("1", 1.0), ("1.25", 1.25))}
    rmax = max_stable_rho(kp, kd, period_s, lag_s, delay_periods)
    out["rho_max"] = round(rmax, 4)
    out["lightest_stable_inertia_fraction"] = round(1.0 / rmax, 4) if rmax > 0 else math.inf
    return out
