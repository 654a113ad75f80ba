"""The paper's disturbance L (Sec. V.B), as an acceleration per axis.

"a combination of a constant offset, a low-frequency (2 rad/s) sine wave, and Gaussian
noise ... kept under 20 %, 20 % and 5 % of the maximum control effort":

    L_i(t) = (0.20 + 0.20 sin(2 t) + n(t)) · u_max / J1_i

The paper does not give the noise's spread; "kept under 5 %" is read as a bound, so n
is Gaussian with σ = 5 %/3, clipped at ±5 %, redrawn every control period from a seeded
generator (reproducible runs). The same profile acts on all three axes.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

import numpy as np


class PaperDisturbance:
    """L(t) for the paper's disturbance; ``sample`` writes rad/s² per axis into ``out``."""

    offset_frac = 0.20
    sine_frac = 0.20
    sine_rad_s = 2.0
    noise_bound_frac = 0.05

    def __init__(self, u_max_nm: float, j1_kgm2: Sequence[float], seed: int = 0) -> None:
        self.scale = tuple(u_max_nm / j for j in j1_kgm2)
        self.rng = np.random.default_rng(seed)

    def sample(self, t_s: float, out: MutableSequence[float]) -> None:
        base = self.offset_frac + self.sine_frac * math.sin(self.sine_rad_s * t_s)
        noise = np.clip(self.rng.normal(0.0, self.noise_bound_frac / 3.0, 3),
                        -self.noise_bound_frac, self.noise_bound_frac)
        for i in range(3):
            out[i] = (base + float(noise[i])) * self.scale[i]


class NoDisturbance:
    """L ≡ 0."""

    def sample(self, t_s: float, out: MutableSequence[float]) -> None:
        out[0] = out[1] = out[2] = 0.0


def make_disturbance(name: str, u_max_nm: float, j1_kgm2: Sequence[float],
                     seed: int = 0) -> PaperDisturbance | NoDisturbance:
    if name == "none":
        return NoDisturbance()
    if name == "paper":
        return PaperDisturbance(u_max_nm, j1_kgm2, seed)
    raise ValueError(f"disturbance: expected 'none' or 'paper', found {name!r}")
