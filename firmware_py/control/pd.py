"""PD (prior AGRO work) and PD + feedback linearization (paper Sec. III).

PD:     u = J1 ⊙ (k_d ė1 + k_p e1)
PD+FL:  u = J1 ⊙ (−f(ẋ) + ẍ_d + k_d ė1 + k_p e1)      (paper eqs. FL_u, FL_pseudo_u)

with e1 = x_d − x, ė1 = ẋ_d − ẋ. The paper's gains k_d = 19.9977, k_p = 122.6497
come from LQR; its printed Q and R do not reproduce them, so the gains are the data.
"""

from __future__ import annotations

from collections.abc import MutableSequence, Sequence

from firmware_py.config import PDGains
from firmware_py.control.base import AttitudeLaw, LawState, Reference
from firmware_py.model import AxisModel


def pd_accel(e1: float, e1dot: float, kp: float, kd: float) -> float:
    """Pseudo-input v = k_d ė1 + k_p e1 (rad/s²); pure arithmetic, so it also takes numpy arrays."""
    return kd * e1dot + kp * e1


class PDLaw(AttitudeLaw):
    """Plain PD on attitude, scaled by J1 so the gains are the closed-loop ones."""

    name = "pd"
    feedback_linearize = False

    def __init__(self, gains: PDGains) -> None:
        self.kp = gains.kp
        self.kd = gains.kd

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        kp, kd, j1 = self.kp, self.kd, model.j1
        if self.feedback_linearize:
            c = model.coriolis
            wx, wy, wz = xdot[0], xdot[1], xdot[2]
            f0, f1, f2 = c[0] * wy * wz, c[1] * wx * wz, c[2] * wx * wy
            xdd = ref.xddot
            out[0] = j1[0] * (pd_accel(ref.x[0] - x[0], ref.xdot[0] - wx, kp, kd) - f0 + xdd[0])
            out[1] = j1[1] * (pd_accel(ref.x[1] - x[1], ref.xdot[1] - wy, kp, kd) - f1 + xdd[1])
            out[2] = j1[2] * (pd_accel(ref.x[2] - x[2], ref.xdot[2] - wz, kp, kd) - f2 + xdd[2])
        else:
            for i in range(3):
                out[i] = j1[i] * pd_accel(ref.x[i] - x[i], ref.xdot[i] - xdot[i], kp, kd)


class FeedbackLinearizedPDLaw(PDLaw):
    """PD + FL: cancels the Coriolis terms f(ẋ) with the model, adds ẍ_d feedforward."""

    name = "fl"
    feedback_linearize = True
