"""Steering feedback checked before it is believed: finite, inside the joint limits, and an allocator
that is well conditioned.

The allocator inverts the roll/pitch block of the Jacobian at the *measured* steering angles
δ1 = mean(steer1, steer3), δ2 = mean(steer2, steer4)::

    B = [[2 sin δ1, −2 sin δ2], [−2 cos δ1, 2 cos δ2]]

Both columns have length 2 and the angle between them is δ1 − δ2, so BᵀB = 4·[[1, −c], [−c, 1]]
with c = cos(δ1 − δ2), the singular values are 2·sqrt(1 ± |c|) and the conditioning (inverse
condition number) is::

    κ⁻¹(δ1, δ2) = σ_min / σ_max = sqrt((1 − |cos(δ1 − δ2)|) / (1 + |cos(δ1 − δ2)|)) = |tan(Δ/2)|,

Δ = |δ1 − δ2| folded into [0°, 90°] (remainder modulo 180°) — 1 at the isotropic ±45° stance,
0 when both hub pairs push along one body axis (δ1 = δ2, e.g. an encoder without absolute
position reporting 0 rad on every joint: the inverse then asks for ~1/κ⁻¹ times the torque the law wanted).

The rule (:class:`SteeringCheck`), evaluated every cycle once all four joints have reported:

1. every joint angle is finite;
2. every joint angle lies in [robot.steer_min_deg, robot.steer_max_deg] widened by
   :data:`STEER_LIMIT_TOLERANCE_DEG` on each side (a joint pressed against its end stop reads a
   little beyond it; much further out the encoder is wrong, e.g. wrapped or offset);
3. κ⁻¹(δ1, δ2) ≥ robot.min_allocation_conditioning.

Until all four joints have reported a position the check fails too ("no position feedback").
A failing check refuses to arm (the message names the joint, the value and the limit) and in
ARMED/AIRBORNE is a FEEDBACK_INVALID fault; the allocator never sees the rejected angles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum

_INF = math.inf
STEER_LIMIT_TOLERANCE_DEG = 5.0   # a joint at its end stop reads slightly past the configured limit


class SteerProblem(IntEnum):
    """Why the steering feedback is not believed (0 = it is)."""

    NONE = 0
    NO_FEEDBACK = 1
    NOT_FINITE = 2
    OUT_OF_LIMITS = 3
    ILL_CONDITIONED = 4


def allocation_conditioning(delta1_rad: float, delta2_rad: float) -> float:
    """κ⁻¹ = sqrt((1 − |cos(δ1 − δ2)|) / (1 + |cos(δ1 − δ2)|)) ∈ [0, 1] (see the module docstring)."""
    # the |tan(Δ/2)| form: no cancellation in 1 − |cos| near Δ = 0
    return math.tan(0.5 * abs(math.remainder(delta1_rad - delta2_rad, math.pi)))


def conditioning_of_spread(spread_deg: float) -> float:
    """κ⁻¹ for a spread δ1 − δ2 in degrees (for config validation and docs)."""
    return allocation_conditioning(math.radians(spread_deg), 0.0)


class SteeringCheck:
    """The rule of the module docstring for one robot; :meth:`check` allocates nothing beyond floats.

    ``names``: the four steering joints in order steer1..steer4 (messages name them).
    After a failing :meth:`check`, ``problem``, ``joint`` (0..3, or −1 for the pair rule) and
    ``value`` describe it; :meth:`message` formats the one line (only when it is needed).
    """

    __slots__ = ("conditioning", "joint", "max_rad", "min_conditioning", "min_rad", "names", "problem",
                 "value")

    def __init__(self, names: Sequence[str], steer_min_deg: float, steer_max_deg: float,
                 min_conditioning: float) -> None:
        self.names = tuple(names)
        self.min_rad = math.radians(steer_min_deg - STEER_LIMIT_TOLERANCE_DEG)
        self.max_rad = math.radians(steer_max_deg + STEER_LIMIT_TOLERANCE_DEG)
        self.min_conditioning = min_conditioning
        self.problem = SteerProblem.NO_FEEDBACK
        self.joint = 0
        self.value = 0.0
        self.conditioning = 0.0

    def no_feedback(self, joint: int) -> int:
        self.problem = SteerProblem.NO_FEEDBACK
        self.joint = joint
        return SteerProblem.NO_FEEDBACK

    def check(self, p1: float, p2: float, p3: float, p4: float, d1: float, d2: float) -> int:
        """0 when joint angles p1..p4 (rad) and δ1, δ2 pass, else the :class:`SteerProblem`."""
        r = self._joint(0, p1) or self._joint(1, p2) or self._joint(2, p3) or self._joint(3, p4)
        if r:
            return r
        k = math.tan(0.5 * abs(math.remainder(d1 - d2, math.pi)))
        self.conditioning = k
        if k < self.min_conditioning:
            self.problem, self.joint, self.value = SteerProblem.ILL_CONDITIONED, -1, d1 - d2
            return SteerProblem.ILL_CONDITIONED
        self.problem = SteerProblem.NONE
        return SteerProblem.NONE

    def _joint(self, j: int, p: float) -> int:
        if not (-_INF < p < _INF):
            self.problem, self.joint, self.value = SteerProblem.NOT_FINITE, j, p
            return SteerProblem.NOT_FINITE
        if p < self.min_rad or p > self.max_rad:
            self.problem, self.joint, self.value = SteerProblem.OUT_OF_LIMITS, j, p
            return SteerProblem.OUT_OF_LIMITS
        return 0

    def message(self, d1: float = 0.0, d2: float = 0.0) -> str:
        """One line naming the joint(s), the value and the limit of the last failing check."""
        p = self.problem
        n = self.names
        if p is SteerProblem.NONE:
            return ""
        if p is SteerProblem.NO_FEEDBACK:
            return f"{n[self.joint]}: no position feedback yet (steering angle unknown)"
        if p is SteerProblem.NOT_FINITE:
            return f"{n[self.joint]}: steering angle {self.value} is not finite"
        if p is SteerProblem.OUT_OF_LIMITS:
            return (f"{n[self.joint]}: steering angle {math.degrees(self.value):.2f} deg outside the joint "
                    f"limits [{math.degrees(self.min_rad) + STEER_LIMIT_TOLERANCE_DEG:g}, "
                    f"{math.degrees(self.max_rad) - STEER_LIMIT_TOLERANCE_DEG:g}] deg (robot.steer_min_deg, "
                    f"robot.steer_max_deg) by more than {STEER_LIMIT_TOLERANCE_DEG:g} deg")
        return (f"steering delta1 = {math.degrees(d1):.2f} deg ({n[0]}, {n[2]}), delta2 = "
                f"{math.degrees(d2):.2f} deg ({n[1]}, {n[3]}): allocation conditioning "
                f"{self.conditioning:.4f} below robot.min_allocation_conditioning = "
                f"{self.min_conditioning:g}")
