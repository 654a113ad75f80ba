"""Backstepping and adaptive backstepping (paper Sec. IV, eq. UB and the update rule).

    e1 = x_d − x,   ė1 = ẋ_d − ẋ
    e2 = ẋ_d − ẋ + K1 e1                  (virtual control U_v = ẋ_d + K1 e1)
    u  = J1 ⊙ (Γ/Λ e1 − f(ẋ) − L̂ + ẍ_d + K1 ė1 + K2 e2)
    dL̂/dt = −Σ⁻¹ Λ e2                     (adaptive law only)

With u, the error dynamics are ė1 = e2 − K1 e1, ė2 = −(Γ/Λ) e1 − K2 e2 − (L − L̂), and
V2 = ½ e1ᵀΓe1 + ½ e2ᵀΛe2 + ½ L̃ᵀΣL̃ has V̇2 = −K1 e1ᵀΓe1 − K2 e2ᵀΛe2 ≤ 0.

The update is integrated with forward Euler at the control period. Choices where the
paper is silent:
- The non-adaptive comparison (K1 = 20, K2 = 1800) lists Σ = I but excludes disturbances;
  we run it with L̂ ≡ 0 (with Σ = I the estimate would move by < 0.1 rad/s² in 250 ms).
- L̂ is clamped to ±``l_hat_limit_rad_s2`` (anti-windup): while the torque saturates, e2
  stays large and an unbounded integrator would wind up; the clamp sits well above any
  disturbance the actuators could reject anyway.
"""

from __future__ import annotations

from collections.abc import MutableSequence, Sequence

from firmware_py.config import BacksteppingGains
from firmware_py.control.base import AttitudeLaw, LawState, Reference
from firmware_py.model import AxisModel


def bs_accel(e1: float, e1dot: float, e2: float, xd_ddot: float, f: float, l_hat: float, k1: float,
             k2: float, gamma_over_lambda: float) -> float:
    """Γ/Λ e1 − f − L̂ + ẍ_d + K1 ė1 + K2 e2 (rad/s²); pure arithmetic, takes numpy arrays too."""
    return gamma_over_lambda * e1 - f - l_hat + xd_ddot + k1 * e1dot + k2 * e2


class BacksteppingLaw(AttitudeLaw):
    """Backstepping with a constant L̂ (zero unless a caller seeds it)."""

    name = "bs"
    adaptive = False

    def __init__(self, gains: BacksteppingGains, period_s: float) -> None:
        self.k1 = gains.k1
        self.k2 = gains.k2
        self.gamma_over_lambda = gains.gamma / gains.lambda_
        # Euler step of dL̂/dt = −Σ⁻¹Λ e2, precomputed: L̂ ← L̂ + adapt_gain · e2.
        self.adapt_gain = -period_s * gains.lambda_ / gains.sigma if self.adaptive else 0.0
        self.l_hat_limit = gains.l_hat_limit_rad_s2

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        c = model.coriolis
        wx, wy, wz = xdot[0], xdot[1], xdot[2]
        # Unrolled over the axes: a loop over (axis, f) pairs would build tuples every cycle.
        self._axis(0, c[0] * wy * wz, x, xdot, ref, model, st, out)
        self._axis(1, c[1] * wx * wz, x, xdot, ref, model, st, out)
        self._axis(2, c[2] * wx * wy, x, xdot, ref, model, st, out)

    def _axis(self, i: int, f_i: float, x: Sequence[float], xdot: Sequence[float], ref: Reference,
              model: AxisModel, st: LawState, out: MutableSequence[float]) -> None:
        k1 = self.k1
        e1 = ref.x[i] - x[i]
        e1dot = ref.xdot[i] - xdot[i]
        e2 = e1dot + k1 * e1
        lh = st.l_hat
        out[i] = model.j1[i] * bs_accel(e1, e1dot, e2, ref.xddot[i], f_i, lh[i], k1, self.k2,
                                        self.gamma_over_lambda)
        if self.adaptive:
            v = lh[i] + self.adapt_gain * e2
            lim = self.l_hat_limit
            lh[i] = lim if v > lim else (-lim if v < -lim else v)


class AdaptiveBacksteppingLaw(BacksteppingLaw):
    """Backstepping with the adaptive disturbance estimate dL̂/dt = −Σ⁻¹Λ e2."""

    name = "abs"
    adaptive = True
