"""Integer version of the wheel-momentum budget (momentum.py), for the fixed-point sbs law.

Same equations and the same branch structure as :meth:`firmware_py.control.momentum.MomentumBudget.apply`
(the float version is the reference; the module docstring there derives them), in these formats::

    quantity                           format     range               LSB
    wheel speed ω, c, bounds, z, b, d  Q16.15     ±65536 rad/s        3.1e-5 rad/s
    z' = M (ẍ_d + σ' ė1)               Q22.9      ±4.2e6 rad/s²       2.0e-3 rad/s²
    M entries                          Q10.21     ±1024               4.8e-7
    M⁻¹ entries                        Q1.30      ±2                  9.3e-10
    λ                                  Q1.30      [0, 1]
    d_o / d_b                          Q5.26      ±RATIO_MAX = 16

The rate command σ is Q8.23 and σ' ė1 Q19.12 as in fixed_smooth.py. M and M⁻¹ depend on the steering
angles and J1 only: they are quantized off the hot path (:meth:`FixedMomentumBudget.requantize`,
called with the law's own requantization, into the law state). In the step: int32 values, 32×32→64
products, two 64-by-32 divisions (λ = e / d and d_o / d_b, rounded to nearest; the divisor is ≠ 0 whenever the
division runs) and, for the yaw cap, one integer square root and one division.

Inside the flight envelope nothing saturates: |M| ≤ 1024 needs |sin(δ1 − δ2)| above ~0.05, which
robot.min_allocation_conditioning (≥ 0.1 → |sin| ≥ 0.2) guarantees; |z| ≤ |M| (|ẋ_d| + |σ|) + 2W and
|M Ω| stay below 65536 for |Ω| ≤ 35 rad/s (|M| ≤ 500 at the conditioning limit); |z'| below 4.2e6 for
|ẍ_d + σ' ė1| ≤ 4000 rad/s². tests/test_fixed_smooth.py compares with the float law (≤ 0.01 N·m).
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence

from firmware_py.config import MomentumConfig, RobotParams
from firmware_py.control.momentum import RATIO_MAX, REST_FILTER_SHIFT, momentum_matrix
from firmware_py.fixedpoint import INT32_MAX, INT32_MIN, sat32, to_q
from firmware_py.model import AxisModel

WHEEL_Q = 15
WHEEL_RATE_Q = 9
M_Q = 21
MINV_Q = 30
LAMBDA_Q = 30
_RATE_Q = 23     # fixed.RATE_Q (σ, ẋ_d, Ω)
_ACCEL_Q = 12    # fixed.ACCEL_Q (σ' ė1, ẍ_d)
REST_UNSET = INT32_MIN   # rest[0] before the first budgeted step
RATIO_Q = 26     # d_o / d_b, Q5.26 (±32), limited to ±RATIO_MAX = 16
_RATIO_LIM_INT = int(RATIO_MAX)
_RATIO_LIM_Q = _RATIO_LIM_INT << RATIO_Q
_SH_MZ = M_Q + _RATE_Q - WHEEL_Q            # M · rate → wheel speed
_SH_MG = M_Q + _ACCEL_Q - WHEEL_RATE_Q      # M · accel → wheel acceleration
_SH_IZ = MINV_Q + WHEEL_Q - _RATE_Q         # M⁻¹ · z → rate
_SH_IG = MINV_Q + WHEEL_RATE_Q - _ACCEL_Q   # M⁻¹ · z' → accel
# the rounding half of each shift of the step
_H_MZ = 1 << (_SH_MZ - 1)
_H_MG = 1 << (_SH_MG - 1)
_H_IZ = 1 << (_SH_IZ - 1)
_H_IG = 1 << (_SH_IG - 1)
_H_LAMBDA = 1 << (LAMBDA_Q - 1)
_H_RATIO = 1 << (RATIO_Q - 1)
_H_REST = 1 << (REST_FILTER_SHIFT - 1)
# |W − |c|| below this (Q15 LSBs) is "at the limit": c = ω − M Ω carries up to ~2 LSB of rounding (ω
# to Q15, the two products, Ω's own LSB times |M|), so a speed at rest exactly at W in float can come
# out 1–2 LSB inside it, where the float budget's λ = (W − c) / (z − b) is already 0 but the fixed one
# is 2⁻¹⁵ / (z − b): 1.9 N·m of feedforward at z − b = 0.01 rad/s (tests/test_momentum.py)
_AT_LIMIT = 4


def _ratio(num: int, den: int) -> int:
    """num / den in Q5.26, limited to ±RATIO_MAX (momentum.py), den ≠ 0."""
    if abs(num) >= _RATIO_LIM_INT * abs(den):
        return _RATIO_LIM_Q if (num >= 0) == (den > 0) else -_RATIO_LIM_Q
    return _div_round(num << RATIO_Q, den)


def _div_round(num: int, den: int) -> int:
    """num / den rounded to nearest (den ≠ 0), saturated to int32."""
    if den < 0:
        num, den = -num, -den
    half = den >> 1
    return sat32((num + half) // den if num >= 0 else -((-num + half) // den))


class FixedMomentumBudget:
    """The budget on integers. Constants only: the quantized M and M⁻¹ live in the caller's state
    (``mq``: [M10, M11, M20, M21, M⁻¹00, M⁻¹01, M⁻¹10, M⁻¹11], all 0 = no budget)."""

    __slots__ = ("_m", "cap_k", "lim_q", "robot", "yaw_cap")

    def __init__(self, cfg: MomentumConfig, robot: RobotParams) -> None:
        self.robot = robot
        self.lim_q = to_q(cfg.wheel_speed_fraction * robot.wheel_speed_limit_rad_s, WHEEL_Q)
        self.yaw_cap = cfg.priority == "tilt"
        # |Ωz| ≤ share τmax / (2 J_s |c|): the constant share τmax / (2 J_s) in Q(23 + 15), so that
        # dividing by |c| (Q15) gives the cap in Q23
        k = cfg.yaw_gyro_share * robot.body_torque_limit_nm / (2.0 * robot.J_W_kgm2[1])
        self.cap_k = round(k * 2.0 ** (_RATE_Q + WHEEL_Q))
        self._m = [0.0, 0.0, 0.0, 0.0]      # float scratch of requantize (off the hot path)

    def requantize(self, model: AxisModel, mq: MutableSequence[int]) -> None:
        """M and M⁻¹ at the model's steering and J1 into ``mq`` (off the hot path)."""
        m = self._m
        momentum_matrix(self.robot, model, m)
        det = m[0] * m[3] - m[1] * m[2]
        if det == 0.0:
            for i in range(8):
                mq[i] = 0
            return
        inv = 1.0 / det
        for i in range(4):
            mq[i] = to_q(m[i], M_Q)
        mq[4] = to_q(m[3] * inv, MINV_Q)
        mq[5] = to_q(-m[1] * inv, MINV_Q)
        mq[6] = to_q(-m[2] * inv, MINV_Q)
        mq[7] = to_q(m[0] * inv, MINV_Q)

    def apply(self, mq: MutableSequence[int], rest: MutableSequence[int], wx: int, wy: int,
              w: MutableSequence[int], rv: MutableSequence[int], ra: MutableSequence[int],
              sig: MutableSequence[int], dsig: MutableSequence[int]) -> int:
        """As the float ``apply``: M, M⁻¹ in ``mq``, the filtered speeds at rest ``rest`` (Q15,
        REST_UNSET before the first step; advanced here), Ω (Q23), wheel speeds ``w`` (Q15), ẋ_d (Q23),
        ẍ_d (Q12); σ (Q23) and σ' ė1 (Q12) clipped in place; returns the same flag bits.

        Straight-line integers: each saturating add / sub / mul_q of the equations written out (the
        same rounding, the same sat32 on the same results: bit-identical to composing the helpers of
        firmware_py.fixedpoint, without the ~50 calls a step that cost most of its time in CPython).
        """
        m0, m1, m2, m3, n00, n01, n10, n11 = mq
        if n00 == 0 and n01 == 0:
            return 0
        lo, hi = INT32_MIN, INT32_MAX
        lim = self.lim_q
        # r = M Ω (two mul_q each, their sum unsaturated), c = ±ω − r: the wheel speeds at rest
        v = (m0 * wx + _H_MZ) >> _SH_MZ
        if not lo <= v <= hi:
            v = sat32(v)
        r1 = (m1 * wy + _H_MZ) >> _SH_MZ
        if not lo <= r1 <= hi:
            r1 = sat32(r1)
        r1 += v
        v = (m2 * wx + _H_MZ) >> _SH_MZ
        if not lo <= v <= hi:
            v = sat32(v)
        r2 = (m3 * wy + _H_MZ) >> _SH_MZ
        if not lo <= r2 <= hi:
            r2 = sat32(r2)
        r2 += v
        c1a = w[0] - r1
        if not lo <= c1a <= hi:
            c1a = sat32(c1a)
        c1b = -w[2] - r1
        if not lo <= c1b <= hi:
            c1b = sat32(c1b)
        c2a = w[1] - r2
        if not lo <= c2a <= hi:
            c2a = sat32(c2a)
        c2b = -w[3] - r2
        if not lo <= c2b <= hi:
            c2b = sat32(c2b)
        if rest[0] == REST_UNSET:
            rest[0], rest[1], rest[2], rest[3] = c1a, c1b, c2a, c2b
        else:   # r += (c − r) · 2⁻ⁿ, rounded (the float filter's REST_FILTER = 2⁻ⁿ)
            c1a = rest[0] + ((c1a - rest[0] + _H_REST) >> REST_FILTER_SHIFT)
            c1b = rest[1] + ((c1b - rest[1] + _H_REST) >> REST_FILTER_SHIFT)
            c2a = rest[2] + ((c2a - rest[2] + _H_REST) >> REST_FILTER_SHIFT)
            c2b = rest[3] + ((c2b - rest[3] + _H_REST) >> REST_FILTER_SHIFT)
            rest[0], rest[1], rest[2], rest[3] = c1a, c1b, c2a, c2b
        lo1, hi1 = -lim - (c1a if c1a < c1b else c1b), lim - (c1a if c1a > c1b else c1b)
        lo2, hi2 = -lim - (c2a if c2a < c2b else c2b), lim - (c2a if c2a > c2b else c2b)
        # a wheel at its limit at rest to within the resolution of c: at it (the bound 0, so the base
        # sits on it and λ = 0, as the float budget does for |c| = W; module docstring)
        if -_AT_LIMIT <= lo1 <= _AT_LIMIT:
            lo1 = 0
        if -_AT_LIMIT <= hi1 <= _AT_LIMIT:
            hi1 = 0
        if -_AT_LIMIT <= lo2 <= _AT_LIMIT:
            lo2 = 0
        if -_AT_LIMIT <= hi2 <= _AT_LIMIT:
            hi2 = 0
        if lo1 > hi1:
            lo1 = hi1 = (lo1 + hi1) >> 1
        if lo2 > hi2:
            lo2 = hi2 = (lo2 + hi2) >> 1
        rv0, rv1, ra0, ra1 = rv[0], rv[1], ra[0], ra[1]
        vx = rv0 + sig[0]
        if not lo <= vx <= hi:
            vx = sat32(vx)
        vy = rv1 + sig[1]
        if not lo <= vy <= hi:
            vy = sat32(vy)
        ax = ra0 + dsig[0]
        if not lo <= ax <= hi:
            ax = sat32(ax)
        ay = ra1 + dsig[1]
        if not lo <= ay <= hi:
            ay = sat32(ay)
        z1 = (m0 * vx + m1 * vy + _H_MZ) >> _SH_MZ
        if not lo <= z1 <= hi:
            z1 = sat32(z1)
        z2 = (m2 * vx + m3 * vy + _H_MZ) >> _SH_MZ
        if not lo <= z2 <= hi:
            z2 = sat32(z2)
        g1 = (m0 * ax + m1 * ay + _H_MG) >> _SH_MG
        if not lo <= g1 <= hi:
            g1 = sat32(g1)
        g2 = (m2 * ax + m3 * ay + _H_MG) >> _SH_MG
        if not lo <= g2 <= hi:
            g2 = sat32(g2)
        flags = 0
        out1 = z1 > hi1 or z1 < lo1
        out2 = z2 > hi2 or z2 < lo2
        if out1 or out2:
            b1 = lo1 if lo1 > 0 else (hi1 if hi1 < 0 else 0)
            b2 = lo2 if lo2 > 0 else (hi2 if hi2 < 0 else 0)
            d1, d2 = z1 - b1, z2 - b2
            e1 = (hi1 if z1 > hi1 else lo1) - b1
            e2 = (hi2 if z2 > hi2 else lo2) - b2
            if out1 and (not out2 or abs(e1) * abs(d2) <= abs(e2) * abs(d1)):
                # wheel pair 1 binds first: z1 on its bound, z2 scaled by λ = e1 / d1, z1' = 0
                lam = _div_round(e1 << LAMBDA_Q, d1)
                z1 = b1 + e1
                v = (lam * d2 + _H_LAMBDA) >> LAMBDA_Q
                if not lo <= v <= hi:
                    v = sat32(v)
                z2 = b2 + v
                if not lo <= z2 <= hi:
                    z2 = sat32(z2)
                v = (_ratio(d2, d1) * g1 + _H_RATIO) >> RATIO_Q
                if not lo <= v <= hi:
                    v = sat32(v)
                v = g2 - v
                if not lo <= v <= hi:
                    v = sat32(v)
                g2 = (lam * v + _H_LAMBDA) >> LAMBDA_Q
                if not lo <= g2 <= hi:
                    g2 = sat32(g2)
                g1 = 0
                flags = 3 if out2 else 1
            else:
                # wheel pair 2 binds first
                lam = _div_round(e2 << LAMBDA_Q, d2)
                v = (lam * d1 + _H_LAMBDA) >> LAMBDA_Q
                if not lo <= v <= hi:
                    v = sat32(v)
                z1 = b1 + v
                if not lo <= z1 <= hi:
                    z1 = sat32(z1)
                z2 = b2 + e2
                v = (_ratio(d1, d2) * g2 + _H_RATIO) >> RATIO_Q
                if not lo <= v <= hi:
                    v = sat32(v)
                v = g1 - v
                if not lo <= v <= hi:
                    v = sat32(v)
                g1 = (lam * v + _H_LAMBDA) >> LAMBDA_Q
                if not lo <= g1 <= hi:
                    g1 = sat32(g1)
                g2 = 0
                flags = 3 if out1 else 2
            # back to rates: σ = M⁻¹ z − ẋ_d, σ' ė1 = M⁻¹ z' − ẍ_d
            v = (n00 * z1 + n01 * z2 + _H_IZ) >> _SH_IZ
            if not lo <= v <= hi:
                v = sat32(v)
            v -= rv0
            sig[0] = v if lo <= v <= hi else sat32(v)
            v = (n10 * z1 + n11 * z2 + _H_IZ) >> _SH_IZ
            if not lo <= v <= hi:
                v = sat32(v)
            v -= rv1
            sig[1] = v if lo <= v <= hi else sat32(v)
            v = (n00 * g1 + n01 * g2 + _H_IG) >> _SH_IG
            if not lo <= v <= hi:
                v = sat32(v)
            v -= ra0
            dsig[0] = v if lo <= v <= hi else sat32(v)
            v = (n10 * g1 + n11 * g2 + _H_IG) >> _SH_IG
            if not lo <= v <= hi:
                v = sat32(v)
            v -= ra1
            dsig[1] = v if lo <= v <= hi else sat32(v)
        if self.yaw_cap:
            ca = (c1a + c1b) >> 1
            cb = (c2a + c2b) >> 1
            r = math.isqrt(ca * ca + cb * cb)           # |c| in Q15
            k = self.cap_k
            if k < r * INT32_MAX:                       # else the cap is beyond Q23's 256 rad/s: none
                half = r >> 1                           # cap = k / r rounded (r > 0 here, k ≥ 0)
                cap = (k + half) // r if k >= 0 else -((-k + half) // r)    # Q23
                if not lo <= cap <= hi:
                    cap = sat32(cap)
                rv2 = rv[2]
                v = rv2 + sig[2]
                if not lo <= v <= hi:
                    v = sat32(v)
                if v > cap:
                    v = cap - rv2
                    sig[2] = v if lo <= v <= hi else sat32(v)
                    dsig[2] = -ra[2]
                    flags |= 4
                elif v < -cap:
                    v = -cap - rv2
                    sig[2] = v if lo <= v <= hi else sat32(v)
                    dsig[2] = -ra[2]
                    flags |= 4
        return flags


__all__ = ["FixedMomentumBudget"]
