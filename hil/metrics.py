"""Flight metrics shared by ``agro sim``, ``agro hil`` and the bench (docs/design.md §13)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

SETTLE_THRESHOLDS_DEG = ("5", "2", "1", "0.5")


def settle_ms(t_s: np.ndarray, err_deg: np.ndarray, thresholds: Sequence[str] = SETTLE_THRESHOLDS_DEG
              ) -> dict[str, float | None]:
    """First time (ms) after which max_axis |error| stays below each threshold to the end.

    ``err_deg`` is (n, 3). None when the last sample is not below the threshold.
    A run that starts inside the band settles at its first sample.
    """
    worst = np.max(np.abs(err_deg), axis=1)
    out: dict[str, float | None] = {}
    for key in thresholds:
        above = np.nonzero(worst >= float(key))[0]
        if above.size == 0:
            out[key] = round(float(t_s[0]) * 1e3, 3)
        elif above[-1] == len(worst) - 1:
            out[key] = None
        else:
            out[key] = round(float(t_s[above[-1] + 1]) * 1e3, 3)
    return out


def overshoot_deg(x0_deg: Sequence[float], att_deg: np.ndarray) -> float:
    """Largest excursion past the target (0) on the side opposite to the start, over axes."""
    worst = 0.0
    for i in range(3):
        s = np.sign(x0_deg[i])
        if s == 0:
            continue
        past = -s * att_deg[:, i]
        worst = max(worst, float(np.max(past)))
    return worst
