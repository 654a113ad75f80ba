"""Balanced heading: the yaw target at which the two hub-wheel pairs share the body's momentum.

The landing needs roll and pitch only; yaw 0 is an arbitrary target. The hub wheels hold the body's
horizontal angular momentum when it comes to rest level, and they hold it along their axles: pair k
(hubs k and k + 2) along a_k, at most cap = 2 J_s ω_lim (both wheels at the speed limit). At the
±45° spread the axles are orthogonal, a1 = (sin δ1, −cos δ1) and a2 = (−sin δ2, cos δ2), so a
momentum H lying along an axle loads one pair with all of |H| while the same momentum along the body
x or y axis loads each pair with |H|/√2 — √2 more momentum fits. Which body direction H ends up in
is set by the heading the body lands at: the yaw target picks it.

Per step (float, like the estimator; the law's arithmetic does not matter here)::

    h   = (J1x p + h_wx, J1y q + h_wy, 0),     h_w = −J_s Σ_i (ω_i − a_i·Ω) a_i      (body frame)
    X   = cos θ h_x + sin θ sin φ h_y,   Y = cos φ h_y       (h in the heading frame: roll, pitch removed)
    μ   = ψ + atan2(Y, X)                 (the inertial direction of the horizontal momentum)

h leaves out the body's yaw momentum J1z r: the steering joints take it out about the body z axis,
so it is not the wheels' to hold (counting it made the target run away with the yaw rate on
strongly rolled throws, docs/control.md). The balanced headings are μ + k π/2 (H along body ±x or
±y). The target ψ_d moves toward the one nearest to itself, filtered
(ψ_d ← ψ_d + 2⁻⁷ wrap(μ − ψ_d), τ ≈ 128 periods: μ moves with every yaw torque applied while tilted,
and unfiltered the target chattered, TV up to 12 N·m/ms), and starts at the one nearest the
heading. The heading is only steered while it matters: while the momentum budget bounds the
roll/pitch command (the wheels limit the landing) and yaw 0 would load a pair with more than
``heading_load_fraction`` of its capacity, L0 = |H| max(|cos(μ − β1)|, |cos(μ − β2)|) / cap
(β_k the axle directions), the target moves toward the balanced heading; otherwise it returns to 0
faster (ψ_d ← ψ_d − 2⁻⁵ ψ_d, τ ≈ 32 periods), so throws with little momentum land at yaw 0 as before
and a saved throw turns back toward yaw 0 once its wheels no longer bind (the scenarios' settle
times count yaw). The target stays within ±``heading_max_deg`` of 0.

The formula assumes a symmetric spread δ2 = −δ1 (the configured one), where the balanced directions
are the body x and y axes whatever δ1 is. Without a wheel-speed measurement (NaN: ``agro sim``) the
target stays 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from firmware_py.config import MomentumConfig, RobotParams
from firmware_py.control.base import Reference
from firmware_py.model import AxisModel

FILTER_SHIFT = 7
FILTER = 2.0 ** -FILTER_SHIFT
RETURN_SHIFT = 5
RETURN = 2.0 ** -RETURN_SHIFT
QUARTER_RAD = 0.5 * math.pi
TWO_PI = 2.0 * math.pi


def wrap_quarter(a: float) -> float:
    """a − k π/2 in [−π/4, π/4] (the nearest multiple of π/2 taken off)."""
    return a - QUARTER_RAD * round(a / QUARTER_RAD)


def wrap_pi(a: float) -> float:
    """a − 2kπ in [−π, π]."""
    return a - TWO_PI * round(a / TWO_PI)


def horizontal_momentum(x: Sequence[float], xdot: Sequence[float], model: AxisModel, spin_kgm2: float
                        ) -> tuple[float, float]:
    """(X, Y) of the module docstring: the body's roll/pitch and the wheels' momentum (N·m·s) in the
    heading frame (x forward, y right, level, at the body's heading)."""
    d1, d2 = model.delta_rad[0], model.delta_rad[1]
    s1, c1, s2, c2 = math.sin(d1), math.cos(d1), math.sin(d2), math.cos(d2)
    p, q = xdot[0], xdot[1]
    w = model.wheel_speed_rad_s
    # hub i pushes the body along a_i: a1 = (s1, −c1), a2 = (−s2, c2), a3 = −a1, a4 = −a2
    u1 = s1 * p - c1 * q
    u2 = -s2 * p + c2 * q
    b1 = (w[0] - u1) - (w[2] + u1)       # ω_abs,1 − ω_abs,3 (a3 = −a1)
    b2 = (w[1] - u2) - (w[3] + u2)
    hx = model.j1[0] * p - spin_kgm2 * (b1 * s1 - b2 * s2)
    hy = model.j1[1] * q - spin_kgm2 * (-b1 * c1 + b2 * c2)
    sf, cf = math.sin(x[0]), math.cos(x[0])
    return math.cos(x[1]) * hx + math.sin(x[1]) * sf * hy, cf * hy


class BalancedHeading:
    """Writes the yaw target ``ref.x[2]`` each AIRBORNE step (module docstring); ``reset`` at the start
    of a flight. Constants only besides the filtered target."""

    __slots__ = ("cap_nms", "load_fraction", "max_rad", "spin_kgm2", "target_rad")

    def __init__(self, cfg: MomentumConfig, robot: RobotParams) -> None:
        self.spin_kgm2 = robot.J_W_kgm2[1]
        self.cap_nms = 2.0 * robot.J_W_kgm2[1] * cfg.wheel_speed_fraction * robot.wheel_speed_limit_rad_s
        self.load_fraction = cfg.heading_load_fraction
        self.max_rad = math.radians(cfg.heading_max_deg)
        self.target_rad = math.nan

    def reset(self) -> None:
        self.target_rad = math.nan

    def update(self, x: Sequence[float], xdot: Sequence[float], model: AxisModel, ref: Reference,
               binding: bool = True) -> None:
        """Advance the target and write it into ``ref.x[2]`` (ẋ_d, ẍ_d of yaw stay 0). ``binding``: the
        momentum budget bounded the roll/pitch command in the last step (the wheels limit the landing)."""
        w = model.wheel_speed_rad_s
        if (w[0] + w[1] + w[2] + w[3]) * 0.0 != 0.0:     # not measured: the budget is off too
            return
        hx, hy = horizontal_momentum(x, xdot, model, self.spin_kgm2)
        mu = x[2] + math.atan2(hy, hx)
        # the worse pair's share if the body landed at yaw 0 (H then at body angle μ): |H·a_k| / |H|
        d1, d2 = model.delta_rad[0], model.delta_rad[1]
        cm, sm = math.cos(mu), math.sin(mu)
        l1 = abs(cm * math.sin(d1) - sm * math.cos(d1))
        l2 = abs(-cm * math.sin(d2) + sm * math.cos(d2))
        load0 = math.hypot(hx, hy) * (l1 if l1 > l2 else l2)
        t = self.target_rad
        if t != t:      # first step of the flight: the balanced heading nearest the body's, or 0
            t = x[2] + wrap_quarter(mu - x[2]) if load0 > self.load_fraction * self.cap_nms else 0.0
        elif binding and load0 > self.load_fraction * self.cap_nms:
            t += FILTER * wrap_quarter(mu - t)
        else:
            t -= RETURN * t
        lim = self.max_rad
        t = lim if t > lim else (-lim if t < -lim else t)
        self.target_rad = t
        ref.x[2] = x[2] + wrap_pi(t - x[2])     # the target on the heading's branch of ±π


__all__ = ["FILTER_SHIFT", "BalancedHeading", "horizontal_momentum", "wrap_pi", "wrap_quarter"]
