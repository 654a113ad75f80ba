"""Saturation-aware backstepping ("sbs"): the backstepping law with a square-root virtual rate command.

Backstepping (backstepping.py) asks for the rate ẋ_d + K1 e1, which at the paper's 22.5° and
K1 = 20 is 7.9 rad/s — far beyond what the torque limit can stop in time — so it needs a high
K2 (1800) to be fast, and that gain is what chatters. Here the virtual rate is the rate from
which the axis can still stop at a deceleration A below the torque limit (the minimum-time
switching curve, rounded into a line at the origin)::

    A_i = accel_fraction · body_torque_limit_nm / J1_i          (rad/s², at the current steering)
    c_i = A_i / k1
    σ(e1) = sign(e1) (√(2 A |e1| + c²) − c)                   ≈ k1 e1 near 0, ≈ √(2 A |e1|) far out
    σ'(e1) = A / √(2 A |e1| + c²)                             (≤ k1)

    e1 = x_d − x,  ė1 = ẋ_d − ẋ,  e2 = ė1 + σ(e1)                (virtual control ẋ_d + σ(e1))
    u  = J1 ⊙ (Γ/Λ e1 − f(ẋ) + ẍ_d + σ'(e1) ė1 + K2 e2)

With u, ė1 = e2 − σ(e1) and ė2 = −(Γ/Λ) e1 − K2 e2, so V = ½Γ e1² + ½Λ e2² has
V̇ = −Γ e1 σ(e1) − Λ K2 e2² ≤ 0 (e1 σ(e1) ≥ 0): the backstepping proof, with σ for K1 e1.

Far from the target the torque saturates until the rate meets σ (one bang), then the term
σ'(e1) ė1 is the deceleration A along the curve and K2 only corrects the small e2: a moderate
K2 (100, against 1800) keeps the speed. Near the target the law is the linear backstepping
law with K1 = k1, i.e. PD with k_p = Γ/Λ + k1 K2 and k_d = k1 + K2 (see
:mod:`firmware_py.control.margin` for the discrete-time margin of these gains).
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from firmware_py.config import RobotParams, SmoothGains
from firmware_py.control.base import AttitudeLaw, LawState, Reference
from firmware_py.model import AxisModel


def sqrt_command(e1: float, accel: float, k1: float) -> tuple[float, float]:
    """(σ(e1), σ'(e1)) of the module docstring for deceleration ``accel`` and slope ``k1``."""
    c = accel / k1
    r = math.sqrt(2.0 * accel * abs(e1) + c * c)
    s = r - c
    return (s if e1 >= 0.0 else -s), accel / r


def available_torque_nm(robot: RobotParams, body_box: bool) -> tuple[float, float, float]:
    """Torque the braking curve may count on per axis: the per-axis box ±body_torque_limit_nm, or
    with ``control.body_box = false`` what the actuators give about one axis at the configured
    steering: 2 τ_hub (sin δ1 − sin δ2) roll, 2 τ_hub (cos δ1 + cos δ2) pitch, 4 τ_steer yaw."""
    if body_box:
        t = robot.body_torque_limit_nm
        return (t, t, t)
    d1, d2 = (math.radians(v) for v in robot.steer_deg)
    h = robot.hub_torque_limit_nm
    return (2.0 * h * abs(math.sin(d1) - math.sin(d2)), 2.0 * h * abs(math.cos(d1) + math.cos(d2)),
            4.0 * robot.steer_torque_limit_nm)


class SmoothBacksteppingLaw(AttitudeLaw):
    """Backstepping with the saturation-aware virtual rate σ(e1) (module docstring)."""

    name = "sbs"
    adaptive = False

    def __init__(self, gains: SmoothGains, robot: RobotParams, body_box: bool = True) -> None:
        self.k1 = gains.k1
        self.k2 = gains.k2
        self.gamma_over_lambda = gains.gamma / gains.lambda_
        self.torque_nm = available_torque_nm(robot, body_box)
        self.accel_torque = [gains.accel_fraction * t for t in self.torque_nm]

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        c = model.coriolis
        wx, wy, wz = xdot[0], xdot[1], xdot[2]
        self._axis(0, c[0] * wy * wz, x, xdot, ref, model, out)
        self._axis(1, c[1] * wx * wz, x, xdot, ref, model, out)
        self._axis(2, c[2] * wx * wy, x, xdot, ref, model, out)

    def _axis(self, i: int, f_i: float, x: Sequence[float], xdot: Sequence[float], ref: Reference,
              model: AxisModel, out: MutableSequence[float]) -> None:
        j1 = model.j1[i]
        e1 = ref.x[i] - x[i]
        e1dot = ref.xdot[i] - xdot[i]
        sig, dsig = sqrt_command(e1, self.accel_torque[i] / j1, self.k1)
        e2 = e1dot + sig
        out[i] = j1 * (self.gamma_over_lambda * e1 - f_i + ref.xddot[i] + dsig * e1dot + self.k2 * e2)
