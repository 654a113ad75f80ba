"""What physics allows for one throw, independent of any control law (``agro campaign``'s oracle).

The robot's roll/pitch actuators are the two hub pairs: pair j (hubs j and j+2, cross-symmetric)
with pair torque t_j = (τ_j − τ_{j+2})/2, |t_j| ≤ τ_hub, and pair momentum m_j = J_s (ω_j − ω_{j+2})/2,
|m_j| ≤ J_s ω_lim (the torque–speed curve gives no motoring torque beyond ω_lim), act on the body
through the roll/pitch block of the allocation Jacobian at the throw's steering angles
(:func:`firmware_py.model.jacobian`)::

    [τx, τy] = A [t1, t2],      Δ[Hx, Hy] = −A [m1, m2],      A = [[2 sin δ1, −2 sin δ2],
                                                                  [−2 cos δ1, 2 cos δ2]]

Two verdicts, both from the throw's true inertia (J1 at the steering angles, inertia scale
applied) and its initial state (θ0, ω0) at t = 0, with the whole time to impact T available:

**Rest to rest** (``feasible_rest``): bring roll and pitch to 0 *at rest* before impact.

- momentum bound: the wheels must take the body's roll/pitch momentum H0 = J1 ω0, so
  ``momentum_ratio = max_j |(A⁻¹ H0)_j| / (J_s ω_lim)`` ≤ 1;
- time bound: per axis the rest-to-rest minimum time of the double integrator θ̈ = u / J1,
  |u| ≤ u_max = Σ_j τ_hub |A_ij| (bang-bang, one switch, see :func:`rest_to_rest_time_s`),
  ``t_min_s = max over roll, pitch`` ≤ T.

**Upright at impact** (``feasible``): the campaign's success criterion only asks |roll|,
|pitch| ≤ 1° at impact; the body may still turn (impact stops it). Per axis the reachable
angles at T of θ̈ = u / J1, |u| ≤ u_max, with the rate confined by the wheel momentum
(J1 ω ∈ H0 ± c, c = J_s ω_lim' Σ_j |A_ij|) form an interval (:func:`reach_interval_rad`);
``feasible`` says the ±1° band meets it on both axes. This is a relaxation (each axis gets all
actuators; the gyroscopic and Euler-kinematic coupling are left out; ω_lim' = 1.05 ω_lim covers
the body's share of the relative wheel speed), so ``feasible = false`` means no law can land the
throw; a throw the firmware landed is never marked infeasible (tests/test_campaign.py checks it
over campaign rows). That holds without yaw–tilt coupling; beyond the realistic draw (4–6 rad/s at
large tilts) the planner of :mod:`hil.campaigns.certificate` lands throws marked infeasible, the
body passing through upright at impact while still turning (docs/campaigns.md). A rest-to-rest
failure does not forbid a lucky landing while still turning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_py.config import RobotParams
from firmware_py.model import j1_kgm2, jacobian

WHEEL_SPEED_MARGIN = 1.05      # ω_lim' / ω_lim: the body's rate share of the relative wheel speed


@dataclass(frozen=True)
class Feasibility:
    """The oracle's verdicts and the figures behind them."""

    feasible: bool              # the ±band is reachable at impact on roll and pitch (a relaxation)
    feasible_rest: bool         # momentum_ratio ≤ 1 and t_min_s ≤ time to impact
    momentum_ratio: float       # momentum the body must lose / what the wheel pairs can take (rest)
    t_min_s: float              # rest-to-rest minimum time under the torque limits (slowest axis)
    time_to_impact_s: float


def rest_to_rest_time_s(x0: float, v0: float, a: float) -> float:
    """Minimum time of ẍ = u, |u| ≤ a, from (x0, v0) to (0, 0): bang-bang with one switch.

    With s = x0 + v0 |v0| / (2a) the first arc pushes with σ = −sign(s) (σ = −sign(v0) when s = 0);
    the switch rate is v_sw = sqrt(v0²/2 − σ a x0) and T = (|v_sw| − σ v0)/a + |v_sw|/a.
    """
    if a <= 0.0:
        raise ValueError(f"acceleration limit: expected > 0, found {a}")
    s = x0 + v0 * abs(v0) / (2.0 * a)
    if s == 0.0:
        return abs(v0) / a
    sigma = -1.0 if s > 0.0 else 1.0
    v_sw = math.sqrt(max(0.0, 0.5 * v0 * v0 - sigma * a * x0))
    return (v_sw - sigma * v0) / a + v_sw / a


def _extreme_angle(x0: float, v0: float, a: float, v_cap: float, t: float) -> float:
    """x(t) of ẍ = a (a > 0) until ẋ reaches v_cap, then ẋ = v_cap (v_cap ≥ v0)."""
    t_sw = (v_cap - v0) / a
    if t <= t_sw:
        return x0 + v0 * t + 0.5 * a * t * t
    return x0 + v0 * t_sw + 0.5 * a * t_sw * t_sw + v_cap * (t - t_sw)


def reach_interval_rad(x0: float, v0: float, a: float, v_lo: float, v_hi: float, t: float
                       ) -> tuple[float, float]:
    """[min, max] of x(t) for ẍ = u, |u| ≤ a, ẋ ∈ [v_lo, v_hi] (v0 clipped into it): full push
    up to the rate bound and coast there, either way; every angle in between is reachable."""
    v0c = min(max(v0, v_lo), v_hi)
    hi = _extreme_angle(x0, v0c, a, v_hi, t)
    lo = -_extreme_angle(-x0, -v0c, a, -v_lo, t)
    return lo, hi


def throw_feasibility(p: RobotParams, x0_rad: tuple[float, float, float],
                      rates0_rad_s: tuple[float, float, float], inertia_scale: float,
                      time_to_impact_s: float, band_rad: float) -> Feasibility:
    """Both verdicts for one throw (see the module docstring); ``p`` is the nominal robot."""
    d1, d2 = math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])
    j = jacobian(d1, d2)
    a11, a12, a21, a22 = j[0][0], j[0][1], j[1][0], j[1][1]
    j1 = j1_kgm2(p, d1, d2)
    jx, jy = j1[0] * inertia_scale, j1[1] * inertia_scale
    j_spin = p.J_W_kgm2[1] * inertia_scale
    m_cap = j_spin * p.wheel_speed_limit_rad_s           # per pair, rest: |m_j| ≤ J_s ω_lim
    hx, hy = jx * rates0_rad_s[0], jy * rates0_rad_s[1]
    det = a11 * a22 - a12 * a21
    if abs(det) < 1e-9:
        ratio = math.inf
    else:
        m1 = (a22 * hx - a12 * hy) / det
        m2 = (-a21 * hx + a11 * hy) / det
        ratio = max(abs(m1), abs(m2)) / m_cap
    tau = p.hub_torque_limit_nm
    ux = tau * (abs(a11) + abs(a12))
    uy = tau * (abs(a21) + abs(a22))
    t_min = max(rest_to_rest_time_s(x0_rad[0], rates0_rad_s[0], ux / jx),
                rest_to_rest_time_s(x0_rad[1], rates0_rad_s[1], uy / jy))
    feasible_rest = ratio <= 1.0 and t_min <= time_to_impact_s
    m_relax = m_cap * WHEEL_SPEED_MARGIN
    upright = True
    for x0, h0, jj, u, col in ((x0_rad[0], hx, jx, ux, abs(a11) + abs(a12)),
                               (x0_rad[1], hy, jy, uy, abs(a21) + abs(a22))):
        c = m_relax * col
        lo, hi = reach_interval_rad(x0, h0 / jj, u / jj, (h0 - c) / jj, (h0 + c) / jj, time_to_impact_s)
        if hi < -band_rad or lo > band_rad:
            upright = False
    return Feasibility(feasible=upright, feasible_rest=feasible_rest, momentum_ratio=ratio, t_min_s=t_min,
                       time_to_impact_s=time_to_impact_s)


__all__ = ["Feasibility", "reach_interval_rad", "rest_to_rest_time_s", "throw_feasibility"]
