"""The batch-law interface of the Monte Carlo (:mod:`hil.campaigns.batch`): one law over N throws.

Its own module so that the laws (``hil.campaigns.batch``'s built-ins, :mod:`hil.campaigns.mintime_batch`) and
the simulator that registers them import it without importing each other. The contract of
``step`` is in the :mod:`hil.campaigns.batch` docstring.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from firmware_py.config import Config
from firmware_py.model import AxisModel

Arr = np.ndarray[Any, np.dtype[np.float64]]


class BatchLaw(ABC):
    """A control law over N throws at once (see :mod:`hil.campaigns.batch` for the contract)."""

    name: str = ""

    def __init__(self, cfg: Config, n: int) -> None:
        if n < 1:
            raise ValueError(f"batch size: expected an integer >= 1, found {n}")
        self.n = n
        self.period_s = cfg.control.period_s
        self.model = AxisModel.nominal(cfg.robot)

    @abstractmethod
    def step(self, x: Sequence[Arr], xdot: Sequence[Arr], k: int, out: Sequence[Arr]) -> None:
        """Write the body torque [τx, τy, τz] (N·m, arrays of shape (N,)) into ``out`` in place."""


BatchLawFactory = Callable[[Config, int], BatchLaw]
