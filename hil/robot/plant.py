"""Rigid-body attitude plant of the paper (docs/design.md §3), integrated with classical RK4.

State s = [φ, θ, ψ, Ωx, Ωy, Ωz] with ẋ = Ω and

    Ω̇_i = c_i · (product of the other two rates) + u_i / J1_i + L_i,   c_i = J2_i / J1_i.

The body torque u is held constant over a control period (zero-order hold) and the
period is split into ``substeps`` RK4 steps (default 10 → 10 kHz internal rate).
``rk4_period`` is written elementwise so the same code integrates one throw (floats)
or a batch of throws (numpy arrays, one entry per throw).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from firmware_py.model import AxisModel

Vec = Any  # float or numpy array per component


def derivative(s: Sequence[Vec], u: Sequence[Vec], acc: Sequence[Vec], c: Sequence[Vec],
               inv_j1: Sequence[Vec]) -> tuple[Vec, ...]:
    """ṡ for state s under body torque u (N·m) and extra acceleration acc (rad/s²)."""
    wx, wy, wz = s[3], s[4], s[5]
    return (
        wx, wy, wz,
        c[0] * wy * wz + u[0] * inv_j1[0] + acc[0],
        c[1] * wx * wz + u[1] * inv_j1[1] + acc[1],
        c[2] * wx * wy + u[2] * inv_j1[2] + acc[2],
    )


def rk4_period(s: Sequence[Vec], u: Sequence[Vec], acc: Sequence[Vec], c: Sequence[Vec],
               inv_j1: Sequence[Vec], period_s: float, substeps: int) -> tuple[Vec, ...]:
    """Integrate one ZOH period with ``substeps`` RK4 steps; returns the new state."""
    h = period_s / substeps
    half = 0.5 * h
    sixth = h / 6.0
    y = tuple(s)
    for _ in range(substeps):
        k1 = derivative(y, u, acc, c, inv_j1)
        k2 = derivative(tuple(y[i] + half * k1[i] for i in range(6)), u, acc, c, inv_j1)
        k3 = derivative(tuple(y[i] + half * k2[i] for i in range(6)), u, acc, c, inv_j1)
        k4 = derivative(tuple(y[i] + h * k3[i] for i in range(6)), u, acc, c, inv_j1)
        y = tuple(y[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(6))
    return y


class RigidBodyPlant:
    """One simulated body with its *true* inertia model (which the firmware may not know)."""

    def __init__(self, model: AxisModel, period_s: float, substeps: int = 10,
                 x0_rad: Sequence[float] = (0.0, 0.0, 0.0),
                 rates0_rad_s: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        if substeps < 1:
            raise ValueError(f"substeps: expected an integer >= 1, found {substeps}")
        self.model = model
        self.period_s = period_s
        self.substeps = substeps
        self.state: tuple[float, ...] = (*map(float, x0_rad), *map(float, rates0_rad_s))
        self.t_s = 0.0
        self._steps = 0

    @property
    def attitude_rad(self) -> tuple[float, ...]:
        return self.state[:3]

    @property
    def rates_rad_s(self) -> tuple[float, ...]:
        return self.state[3:]

    def advance(self, u_nm: Sequence[float], acc_rad_s2: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Hold body torque u and disturbance acceleration for one period."""
        m = self.model
        self.state = rk4_period(self.state, u_nm, acc_rad_s2, m.coriolis, m.inv_j1, self.period_s,
                                self.substeps)
        self._steps += 1
        # t from the step count, not by accumulation, so long runs do not drift.
        self.t_s = self._steps * self.period_s
