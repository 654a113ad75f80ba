"""The interface every attitude law implements.

A law object holds only immutable, precomputed constants (gains, gain products,
the adaptation step). Everything that changes lives in explicit objects the caller
owns: the measured state, the reference, the :class:`~firmware_py.model.AxisModel`
at the current steering angles, and the law's :class:`LawState` (the adaptive
estimate L̂). ``step`` writes the body torque into a caller-preallocated list, so the
1 kHz step allocates no containers and a replay can restart a law from a copied state.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import MutableSequence, Sequence

from firmware_py.model import AxisModel


class Reference:
    """Desired attitude x_d, rate ẋ_d and acceleration ẍ_d (rad, rad/s, rad/s²)."""

    __slots__ = ("x", "xddot", "xdot")

    def __init__(self, x: Sequence[float] = (0.0, 0.0, 0.0), xdot: Sequence[float] = (0.0, 0.0, 0.0),
                 xddot: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.x = list(x)
        self.xdot = list(xdot)
        self.xddot = list(xddot)

    def set_level(self) -> None:
        """Upright and at rest: the landing target, x_d = ẋ_d = ẍ_d = 0."""
        for i in range(3):
            self.x[i] = 0.0
            self.xdot[i] = 0.0
            self.xddot[i] = 0.0


class LawState:
    """Internal state of a law: the disturbance estimate L̂ (rad/s²), zero for non-adaptive laws, and the
    momentum budget's filtered wheel speeds at rest (rad/s; NaN until the first budgeted step,
    firmware_py/control/momentum.py)."""

    __slots__ = ("l_hat", "wheel_rest")

    def __init__(self) -> None:
        self.l_hat = [0.0, 0.0, 0.0]
        self.wheel_rest = [math.nan, math.nan, math.nan, math.nan]

    def copy(self) -> LawState:
        c = LawState()
        c.l_hat[:] = self.l_hat
        c.wheel_rest[:] = self.wheel_rest
        return c

    def reset(self) -> None:
        for i in range(3):
            self.l_hat[i] = 0.0
        for i in range(4):
            self.wheel_rest[i] = math.nan


class AttitudeLaw(ABC):
    """u = law(x, ẋ, reference, model, state): body torque per axis (N·m), before limits."""

    name: str = ""
    adaptive: bool = False

    def new_state(self) -> LawState:
        return LawState()

    @abstractmethod
    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        """Write the commanded body torque [τx, τy, τz] into ``out`` and advance ``st``."""
