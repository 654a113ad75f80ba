"""Steering angles turned freely onto a demand direction: the offline study's chooser.

Used by ``python -m hil.studies.reconfig`` (and its tests), not by the firmware, which moves only the
yaw-neutral spread σ = δ1 − δ2 (:class:`firmware_py.steering.SpreadReconfig`): turning the mean
angle in flight costs yaw (docs/design.md §4). The authority metric k(δ, e) is
:func:`firmware_py.steering.authority_rad_s2`.

Choice of angles
----------------
The feasible roll/pitch torques form a parallelogram with vertices ±2τ_hub (c1 ± c2), where the
Jacobian columns c1 = 2(sin δ1, −cos δ1) and c2 = 2(−sin δ2, cos δ2) point at δ1 − 90° and δ2 + 90°.
Putting a vertex on the demanded torque direction φ = atan2(J1y ey, J1x ex), with the two
columns ±β either side of it (β = ``spread_deg``), gives authority 4 τ_hub cos β along φ and
4 τ_hub sin β across it; β = 45° is the paper's isotropic diamond turned onto the error axis
(no loss across it), smaller β trades cross-axis authority for more along it. Candidates are
δ1 = φ ∓ β + 90° + 180° i, δ2 = φ ± β − 90° + 180° j inside [steer_min_deg, steer_max_deg];
the one with the largest exact k wins, and the current angles are kept unless the gain exceeds
``hysteresis`` (so noise near a tie does not make the joints hunt), or the direction is too
small to trust (|e| input below ``min_demand``).

The command moves toward the chosen angles by at most ``steer_slew_deg_s`` · period per call and
never leaves the joint limits. Everything is closed form over a fixed candidate set: no allocation.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence

from firmware_py.config import RobotParams
from firmware_py.steering import authority_rad_s2, j1_roll_pitch

_SHIFTS = (-math.pi, 0.0, math.pi)


class SteeringReconfig:
    """Chooses and rate-limits steering commands (rad) that maximize authority along a demand."""

    __slots__ = ("box_nm", "cmd", "hysteresis", "max_rad", "min_demand", "min_rad", "p", "spread_rad",
                 "step_rad", "target")

    def __init__(self, p: RobotParams, period_s: float, spread_deg: float = 45.0, hysteresis: float = 0.02,
                 min_demand: float = 1e-6, box_nm: float = math.inf) -> None:
        if not 0.0 < spread_deg < 90.0:
            raise ValueError(f"steering spread: expected a number in (0, 90) deg, found {spread_deg!r}")
        self.p = p
        self.min_rad = math.radians(p.steer_min_deg)
        self.max_rad = math.radians(p.steer_max_deg)
        self.step_rad = math.radians(p.steer_slew_deg_s) * period_s
        self.spread_rad = math.radians(spread_deg)
        self.hysteresis = hysteresis
        self.min_demand = min_demand
        self.box_nm = box_nm
        self.cmd = [math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])]
        self.target = [self.cmd[0], self.cmd[1]]

    def reset(self, delta1_rad: float, delta2_rad: float) -> None:
        """Start from the measured angles (clipped into the joint limits)."""
        self.cmd[0] = min(max(delta1_rad, self.min_rad), self.max_rad)
        self.cmd[1] = min(max(delta2_rad, self.min_rad), self.max_rad)
        self.target[0], self.target[1] = self.cmd[0], self.cmd[1]

    def choose(self, ex: float, ey: float, delta1_rad: float, delta2_rad: float) -> float:
        """Set ``target`` to the best angles for acceleration demand (ex, ey); return its authority."""
        n = math.hypot(ex, ey)
        p = self.p
        if not (self.min_demand < n < math.inf) or ex != ex or ey != ey or delta1_rad != delta1_rad \
                or delta2_rad != delta2_rad:  # too small to trust, or NaN/inf: hold
            self.target[0], self.target[1] = self.cmd[0], self.cmd[1]
            return 0.0
        cur = authority_rad_s2(p, delta1_rad, delta2_rad, ex / n, ey / n, self.box_nm)
        ux, uy = ex / n, ey / n
        j1x, j1y = j1_roll_pitch(p, delta1_rad, delta2_rad)
        phi = math.atan2(j1y * uy, j1x * ux)
        b = self.spread_rad
        best, b1, b2 = -1.0, delta1_rad, delta2_rad
        lo, hi = self.min_rad, self.max_rad
        for sgn in (1.0, -1.0):
            base1 = phi - sgn * b + 0.5 * math.pi
            base2 = phi + sgn * b - 0.5 * math.pi
            for s1 in _SHIFTS:
                d1 = _wrap(base1 + s1)
                if d1 < lo or d1 > hi:
                    continue
                for s2 in _SHIFTS:
                    d2 = _wrap(base2 + s2)
                    if d2 < lo or d2 > hi:
                        continue
                    k = authority_rad_s2(p, d1, d2, ux, uy, self.box_nm)
                    # tie-break: the candidate the joints reach soonest
                    if k > best * (1.0 + 1e-9) or (k >= best * (1.0 - 1e-9)
                                                   and _dist(d1, d2, delta1_rad, delta2_rad)
                                                   < _dist(b1, b2, delta1_rad, delta2_rad)):
                        best, b1, b2 = k, d1, d2
        if best > cur * (1.0 + self.hysteresis):
            self.target[0], self.target[1] = b1, b2
            return best
        self.target[0], self.target[1] = self.cmd[0], self.cmd[1]
        return cur

    def command(self, ex: float, ey: float, delta1_rad: float, delta2_rad: float,
                out: MutableSequence[float]) -> None:
        """Choose for demand (ex, ey) at measured δ, then step ``cmd`` toward it at the slew rate → out."""
        self.choose(ex, ey, delta1_rad, delta2_rad)
        self.track(out)

    def track(self, out: MutableSequence[float]) -> None:
        """Step ``cmd`` toward the current ``target`` by at most the slew step, within the limits → out."""
        st, lo, hi = self.step_rad, self.min_rad, self.max_rad
        for i in range(2):
            d = self.target[i] - self.cmd[i]
            d = st if d > st else (-st if d < -st else (d if d == d else 0.0))
            v = self.cmd[i] + d
            v = lo if v < lo else (hi if v > hi else v)
            self.cmd[i] = v
            out[i] = v


def _wrap(a: float) -> float:
    """Angle into (−π, π]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def _dist(a1: float, a2: float, b1: float, b2: float) -> float:
    d1, d2 = abs(a1 - b1), abs(a2 - b2)
    return d1 if d1 > d2 else d2
