"""Momentum budget: the body rates the hub wheels can still absorb bound the rate a law asks for.

The roll/pitch torque comes from the hub wheels: hub pair k (hubs k and k + 2, driven (τ_k, −τ_k))
takes the angular impulse it gives the body. With the Allocator inverse at the current steering
``[τ1, τ2] = A [τx, τy]`` (firmware_py/model.py) and hub k pushing the body along its axle a_k
(a1 = (sin δ1, −cos δ1), a2 = (−sin δ2, cos δ2)), taking the roll/pitch rate from Ω to v changes the
wheel speed the encoder measures (relative to the body) by::

    Δω_k = M_k · (v − Ω),    M_k,i = A_k,i J1_i / J_s + a_k,i          (J_s = robot.J_W_kgm2[1])

(J_s Δω_abs = ∫τ_k dt = (A J1 (v − Ω))_k, and ω_rel = ω_abs + a_k · Ω). So c = ω − M Ω is the speed
each wheel will have when the body is at rest — the body's roll/pitch momentum, in wheel units — and
the rates v the wheels allow are the parallelogram::

    P = {v : −W ≤ c_k + z_k ≤ W},   z = M v,   W = wheel_speed_fraction · robot.wheel_speed_limit_rad_s

for both wheels of each pair (hub k + 2 sees −c_k). :func:`MomentumBudget.apply` pulls the law's
rate command v = ẋ_d + σ back into P along the line to the rest rate, keeping its direction (both
axes slowed by one factor, so roll and pitch still head for level together)::

    z = M v,   b = clip(0, P) (in z),   z ← b + λ (z − b),   λ = the largest value in [0, 1] inside P

A per-wheel clip of z instead (the nearest feasible momentum) was measured first: with both wheels
bound it lands on a corner of P that can turn one axis away from level (roll went from −28° to −27°
while pitch went 42° → 19°, campaign of 200 throws; docs/control.md). The feedforward derivative of
the command (ẍ_d + σ' ė1) goes through the same map, differentiated with the bound wheel's z held
constant: z_b' = 0 and z_o' = λ (g_o − g_b d_o / d_b) for the other wheel (g = M (ẍ_d + σ' ė1),
d = z − b; |d_o / d_b| limited to RATIO_MAX).

When 0 ∉ P (|c_k| > W: the wheels cannot take all the body's momentum, the throw cannot be stopped
in full), b is the feasible rate nearest rest and the command is pulled toward it: the wheels stop
as much of the rotation as they can and spend what is left turning toward level — the least tilt
the budget allows.

Yaw (``priority = "tilt"``): the steering joints do not draw on the hub wheels, but yawing at Ωz
turns the wheels' stored momentum h_w in the body frame, and the body feels −Ω × h_w, a roll/pitch
torque |Ωz| |h_w|. Roll and pitch get the momentum first: the yaw command is capped so that torque
stays below ``yaw_gyro_share`` of the body-torque limit, |Ωz| ≤ share · τmax / |h_w|, |h_w| the
momentum the wheels will hold at rest (J_s |c|). Wheels at rest: no cap. ``priority = "none"``: no
yaw cap.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from firmware_py.config import MOMENTUM_PRIORITIES, MomentumConfig, RobotParams
from firmware_py.control.base import Reference
from firmware_py.model import MIN_SIN_DELTA_DIFF, AxisModel

PRIORITIES = MOMENTUM_PRIORITIES
# |d_o / d_b| in the feedforward of the bound command is limited to this: d_b is small only when the
# wheel is already near its limit at rest, where the exact derivative grows without bound (and would
# overflow the fixed-point version) while the feedback does the work anyway
RATIO_MAX = 16.0
# The speeds at rest c = ω − M Ω are filtered, c_f ← c_f + 2⁻ⁿ (c − c_f) per step (τ ≈ 16 periods): the
# encoder speeds arrive every 10 ms (can.feedback_rate_hz = 100) while Ω is fresh every period, so the
# raw c jumps by M ΔΩ at each encoder update; c itself is the body's roll/pitch momentum, which only
# the gyroscopic and model errors change in flight, so the filter costs little. Unfiltered, that
# jump moved the bound rate command every 10 ms: 13–19 reversals on 5 of 100 campaign throws.
REST_FILTER_SHIFT = 4
REST_FILTER = 2.0 ** -REST_FILTER_SHIFT


def momentum_matrix(p: RobotParams, model: AxisModel, out: MutableSequence[float]) -> None:
    """M (row-major [M10, M11, M20, M21], rad/s of wheel per rad/s of body) at ``model.delta_rad``."""
    d1, d2 = model.delta_rad[0], model.delta_rad[1]
    sd = math.sin(d1 - d2)
    if abs(sd) < MIN_SIN_DELTA_DIFF:    # as the Allocator: bounded, never a division by zero
        sd = math.copysign(MIN_SIN_DELTA_DIFF, sd if sd != 0.0 else 1.0)
    k = 0.5 / sd
    s1, c1, s2, c2 = math.sin(d1), math.cos(d1), math.sin(d2), math.cos(d2)
    js = p.J_W_kgm2[1]
    jx, jy = model.j1[0] / js, model.j1[1] / js
    out[0] = c2 * k * jx + s1
    out[1] = s2 * k * jy - c1
    out[2] = c1 * k * jx - s2
    out[3] = s1 * k * jy + c2


class MomentumBudget:
    """The budget of the module docstring; constants only, scratch lists preallocated."""

    __slots__ = ("_m", "enabled", "gyro_torque_nm", "robot", "speed_rad_s", "spin_kgm2", "yaw_cap")

    def __init__(self, cfg: MomentumConfig, robot: RobotParams) -> None:
        self.enabled = cfg.enabled
        self.robot = robot
        self.speed_rad_s = cfg.wheel_speed_fraction * robot.wheel_speed_limit_rad_s
        self.yaw_cap = cfg.priority == "tilt"
        self.gyro_torque_nm = cfg.yaw_gyro_share * robot.body_torque_limit_nm
        self.spin_kgm2 = robot.J_W_kgm2[1]
        self._m = [0.0, 0.0, 0.0, 0.0]

    def active(self, model: AxisModel) -> bool:
        """True when the budget applies: enabled and the wheel speeds measured (finite)."""
        w = model.wheel_speed_rad_s
        return self.enabled and (w[0] + w[1] + w[2] + w[3]) * 0.0 == 0.0

    def apply(self, xdot: Sequence[float], ref: Reference, model: AxisModel, rest: MutableSequence[float],
              sig: MutableSequence[float], dsig: MutableSequence[float]) -> int:
        """Clip the rate command v = ẋ_d + σ (``sig``: σ, rad/s) and its derivative ẍ_d + σ' ė1 (``dsig``:
        σ' ė1, rad/s²) per axis in place; return the clipped wheel pairs as bits (1: pair 1, 2: pair 2,
        4: yaw). Without a clip nothing is written. ``rest`` (the law state's ``wheel_rest``, NaN at
        first) holds the filtered speeds at rest and is advanced here."""
        m = self._m
        momentum_matrix(self.robot, model, m)
        w = model.wheel_speed_rad_s
        wx, wy = xdot[0], xdot[1]
        lim = self.speed_rad_s
        flags = 0
        det = m[0] * m[3] - m[1] * m[2]
        if det == 0.0:
            return 0
        inv = 1.0 / det
        # speed at rest per wheel of each pair (hub k + 2 turns the other way)
        r1 = m[0] * wx + m[1] * wy
        r2 = m[2] * wx + m[3] * wy
        c1a, c1b = w[0] - r1, -w[2] - r1
        c2a, c2b = w[1] - r2, -w[3] - r2
        if rest[0] != rest[0]:      # first budgeted step: start the filter at the measurement
            rest[0], rest[1], rest[2], rest[3] = c1a, c1b, c2a, c2b
        else:
            f = REST_FILTER
            rest[0] += (c1a - rest[0]) * f
            rest[1] += (c1b - rest[1]) * f
            rest[2] += (c2a - rest[2]) * f
            rest[3] += (c2b - rest[3]) * f
        c1a, c1b, c2a, c2b = rest[0], rest[1], rest[2], rest[3]
        lo1, hi1 = -lim - (c1a if c1a < c1b else c1b), lim - (c1a if c1a > c1b else c1b)
        lo2, hi2 = -lim - (c2a if c2a < c2b else c2b), lim - (c2a if c2a > c2b else c2b)
        if lo1 > hi1:
            lo1 = hi1 = 0.5 * (lo1 + hi1)
        if lo2 > hi2:
            lo2 = hi2 = 0.5 * (lo2 + hi2)
        rv, ra = ref.xdot, ref.xddot
        vx, vy = rv[0] + sig[0], rv[1] + sig[1]
        ax, ay = ra[0] + dsig[0], ra[1] + dsig[1]
        z1 = m[0] * vx + m[1] * vy
        z2 = m[2] * vx + m[3] * vy
        g1 = m[0] * ax + m[1] * ay
        g2 = m[2] * ax + m[3] * ay
        # base point: the feasible rate nearest rest (0 itself when the wheels can take the body's
        # momentum); the command is pulled toward it along a line, keeping its direction
        out1 = z1 > hi1 or z1 < lo1
        out2 = z2 > hi2 or z2 < lo2
        if out1 or out2:
            b1 = lo1 if lo1 > 0.0 else (hi1 if hi1 < 0.0 else 0.0)
            b2 = lo2 if lo2 > 0.0 else (hi2 if hi2 < 0.0 else 0.0)
            d1, d2 = z1 - b1, z2 - b2          # ≠ 0 where out of bounds (b is inside)
            e1 = (hi1 if z1 > hi1 else lo1) - b1
            e2 = (hi2 if z2 > hi2 else lo2) - b2
            # the wheel that binds first along the line: λ = e/d ∈ [0, 1); compare e1/d1 < e2/d2
            # without dividing (d1, d2 have the signs of e1, e2): |e1| |d2| < |e2| |d1|
            first1 = out1 and (not out2 or abs(e1) * abs(d2) <= abs(e2) * abs(d1))
            if first1:
                lam = e1 / d1
                # z1 held at its bound: z2 = b2 + λ d2, z2' = λ (g2 − g1 d2 / d1), z1' = 0
                z1, z2 = b1 + e1, b2 + lam * d2
                r = d2 / d1
                r = RATIO_MAX if r > RATIO_MAX else (-RATIO_MAX if r < -RATIO_MAX else r)
                g1, g2 = 0.0, lam * (g2 - g1 * r)
                flags = 1 | (2 if out2 else 0)
            else:
                lam = e2 / d2
                z1, z2 = b1 + lam * d1, b2 + e2
                r = d1 / d2
                r = RATIO_MAX if r > RATIO_MAX else (-RATIO_MAX if r < -RATIO_MAX else r)
                g1, g2 = lam * (g1 - g2 * r), 0.0
                flags = 2 | (1 if out1 else 0)
            sig[0] = (m[3] * z1 - m[1] * z2) * inv - rv[0]
            sig[1] = (m[0] * z2 - m[2] * z1) * inv - rv[1]
            dsig[0] = (m[3] * g1 - m[1] * g2) * inv - ra[0]
            dsig[1] = (m[0] * g2 - m[2] * g1) * inv - ra[1]
        if self.yaw_cap:
            ca = 0.5 * (c1a + c1b)      # each pair's mean speed at rest (c1a ≈ c1b)
            cb = 0.5 * (c2a + c2b)
            # a pair holds 2 J_s ω_k along its axle; the axles are orthogonal at ±45°
            h = 2.0 * self.spin_kgm2 * math.sqrt(ca * ca + cb * cb)
            if h > 0.0:
                cap = self.gyro_torque_nm / h
                v = rv[2] + sig[2]
                if v > cap:
                    sig[2], dsig[2], flags = cap - rv[2], -ra[2], flags | 4
                elif v < -cap:
                    sig[2], dsig[2], flags = -cap - rv[2], -ra[2], flags | 4
        return flags


__all__ = ["PRIORITIES", "MomentumBudget", "momentum_matrix"]
