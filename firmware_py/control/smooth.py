"""Saturation-aware backstepping ("sbs"): the backstepping law with a square-root virtual rate command.

Backstepping (backstepping.py) asks for the rate ẋ_d + K1 e1, which at the paper's 22.5° and
K1 = 20 is 7.9 rad/s — far beyond what the torque limit can stop in time — so it needs a high
K2 (1800) to be fast, and that gain is what chatters. Here the virtual rate is the rate from
which the axis can still stop at a deceleration A below the torque limit: the minimum-time
switching curve √(2 A |e1|), joined C¹ to a line of slope k1 at the origin (the curve of the
proximate time-optimal servo)::

    A_i = accel_fraction · τ_avail,i / J1_i        (rad/s²; τ_avail: :func:`available_torque_nm`)
    e0 = A / (2 k1²)                               (where the slope of √(2 A |e1|) is k1)
    σ(e1)  = k1 e1                                  |e1| ≤ e0
           = sign(e1) (√(2 A |e1|) − A / (2 k1))    |e1| > e0       (continuous, slope continuous)
    σ'(e1) = k1  resp.  A / √(2 A |e1|)                              (≤ k1)

    e1 = x_d − x,  ė1 = ẋ_d − ẋ,  e2 = ė1 + σ(e1)                (virtual control ẋ_d + σ(e1))
    u  = J1 ⊙ (Γ/Λ e1 − f(ẋ) + ẍ_d + σ'(e1) ė1 + K2 e2)

With u, ė1 = e2 − σ(e1) and ė2 = −(Γ/Λ) e1 − K2 e2, so V = ½Γ e1² + ½Λ e2² has
V̇ = −Γ e1 σ(e1) − Λ K2 e2² ≤ 0 (e1 σ(e1) ≥ 0): the backstepping proof, with σ for K1 e1.

Far from the target the torque saturates until the rate meets σ (one bang), then the term
σ'(e1) ė1 is the deceleration along the curve, σ' σ = A (1 − A / (2 k1 √(2 A |e1|))) → A, and K2
only corrects the small e2: a moderate K2 (80, against 1800) keeps the speed. (An earlier
rounding, σ = sign(e1)(√(2 A |e1| + c²) − c) with c = A / k1, braked at only A (r − c) / r — 0.56 A
at 4 rad/s — and was 13 to 33 ms slower; docs/control.md.) Near the target the law is the linear
backstepping law with K1 = k1, i.e. PD with k_p = Γ/Λ + k1 K2 and k_d = k1 + K2 (see
:mod:`firmware_py.control.margin` for the discrete-time margin of these gains).
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from firmware_py.config import MomentumConfig, RobotParams, SmoothGains
from firmware_py.control.base import AttitudeLaw, LawState, Reference
from firmware_py.control.momentum import MomentumBudget
from firmware_py.model import AxisModel

# Below this braking deceleration an axis has no authority (e.g. roll at δ1 = δ2, which the
# allocation-conditioning check refuses anyway): σ = 0, σ' = 0, so the law never divides by √0.
MIN_ACCEL_RAD_S2 = 1e-3


def sqrt_command(e1: float, accel: float, k1: float) -> tuple[float, float]:
    """(σ(e1), σ'(e1)) of the module docstring for deceleration ``accel`` and slope ``k1``."""
    if accel <= MIN_ACCEL_RAD_S2:       # no authority about this axis: no braking curve
        return 0.0, 0.0
    a = e1 if e1 >= 0.0 else -e1
    if 2.0 * a * k1 * k1 <= accel:      # |e1| ≤ e0 = A / (2 k1²): the line
        return k1 * e1, k1
    r = math.sqrt(2.0 * accel * a)
    s = r - 0.5 * accel / k1
    return (s if e1 >= 0.0 else -s), accel / r


def available_torque_nm(robot: RobotParams, body_box: bool, delta1_rad: float | None = None,
                        delta2_rad: float | None = None) -> tuple[float, float, float]:
    """Torque the braking curve may count on per axis: the per-axis box ±body_torque_limit_nm, or
    with ``control.body_box = false`` what the actuators give about one axis at steering δ1, δ2
    (default: the configured steering)::

        2 τ_hub |sin δ1 − sin δ2| roll,   2 τ_hub |cos δ1 + cos δ2| pitch,   4 τ_steer yaw

    Without the box the law evaluates this every step at the measured steering (``model.delta_rad``),
    so a spread widened in flight (``control.steering.mode = "reconfig"``) raises the braking
    deceleration A as the joints get there — never before."""
    if body_box:
        t = robot.body_torque_limit_nm
        return (t, t, t)
    d1 = math.radians(robot.steer_deg[0]) if delta1_rad is None else delta1_rad
    d2 = math.radians(robot.steer_deg[1]) if delta2_rad is None else delta2_rad
    h = robot.hub_torque_limit_nm
    return (2.0 * h * abs(math.sin(d1) - math.sin(d2)), 2.0 * h * abs(math.cos(d1) + math.cos(d2)),
            4.0 * robot.steer_torque_limit_nm)


class SmoothBacksteppingLaw(AttitudeLaw):
    """Backstepping with the saturation-aware virtual rate σ(e1) (module docstring), the rate command
    bounded by the wheel-momentum budget (:mod:`firmware_py.control.momentum`) when one is given."""

    name = "sbs"
    adaptive = False

    def __init__(self, gains: SmoothGains, robot: RobotParams, body_box: bool = True,
                 momentum: MomentumConfig | None = None) -> None:
        self.k1 = gains.k1
        self.k2 = gains.k2
        self.gamma_over_lambda = gains.gamma / gains.lambda_
        self.torque_nm = available_torque_nm(robot, body_box)
        self.accel_torque = [gains.accel_fraction * t for t in self.torque_nm]
        self.body_box = body_box
        self.hub_fraction_nm = 2.0 * gains.accel_fraction * robot.hub_torque_limit_nm
        self.budget = MomentumBudget(momentum, robot) if momentum is not None and momentum.enabled else None
        # scratch of one step (written and read inside step only): σ and σ' ė1 per axis
        self._sig = [0.0, 0.0, 0.0]
        self._dsig = [0.0, 0.0, 0.0]
        self.budget_flags = 0       # the budget's clip bits of the last step (telemetry, tests)

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        c = model.coriolis
        wx, wy, wz = xdot[0], xdot[1], xdot[2]
        a0, a1, a2 = self.accel_torque
        if not self.body_box:   # hub authority at the measured steering (available_torque_nm)
            d1, d2 = model.delta_rad[0], model.delta_rad[1]
            h = self.hub_fraction_nm
            a0 = h * abs(math.sin(d1) - math.sin(d2))
            a1 = h * abs(math.cos(d1) + math.cos(d2))
        sig, dsig = self._sig, self._dsig
        self._command(0, a0, x, xdot, ref, model)
        self._command(1, a1, x, xdot, ref, model)
        self._command(2, a2, x, xdot, ref, model)
        b = self.budget
        self.budget_flags = (b.apply(xdot, ref, model, st.wheel_rest, sig, dsig)
                             if b is not None and b.active(model) else 0)
        self._axis(0, c[0] * wy * wz, x, xdot, ref, model, out)
        self._axis(1, c[1] * wx * wz, x, xdot, ref, model, out)
        self._axis(2, c[2] * wx * wy, x, xdot, ref, model, out)

    def _command(self, i: int, accel_torque_nm: float, x: Sequence[float], xdot: Sequence[float],
                 ref: Reference, model: AxisModel) -> None:
        """σ(e1) and σ'(e1) ė1 of axis i into the scratch lists."""
        e1 = ref.x[i] - x[i]
        s, ds = sqrt_command(e1, accel_torque_nm / model.j1[i], self.k1)
        self._sig[i] = s
        self._dsig[i] = ds * (ref.xdot[i] - xdot[i])

    def _axis(self, i: int, f_i: float, x: Sequence[float], xdot: Sequence[float],
              ref: Reference, model: AxisModel, out: MutableSequence[float]) -> None:
        e1 = ref.x[i] - x[i]
        e1dot = ref.xdot[i] - xdot[i]
        e2 = e1dot + self._sig[i]
        out[i] = model.j1[i] * (self.gamma_over_lambda * e1 - f_i + ref.xddot[i] + self._dsig[i]
                                + self.k2 * e2)
