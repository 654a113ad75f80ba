"""Flight metrics shared by ``agro sim``, ``agro hil`` and the bench (docs/design.md §13)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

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


REVERSAL_FRACTION = 0.25   # a reversal swings from above +25 % of the axis limit to below −25 % (or back)


def torque_tv_nm_per_ms(torque_nm: np.ndarray, period_s: float) -> list[float]:
    """Total variation per millisecond of each axis of a torque series (n, 3) sampled every period:

        TV_i = Σ_k |τ_i[k+1] − τ_i[k]|  /  ((n − 1) · period_ms)

    i.e. the mean torque change per millisecond. Zero for fewer than two samples.
    """
    tau = np.asarray(torque_nm, dtype=np.float64).reshape(-1, 3)
    if tau.shape[0] < 2:
        return [0.0, 0.0, 0.0]
    span_ms = (tau.shape[0] - 1) * period_s * 1e3
    return [float(v) for v in np.sum(np.abs(np.diff(tau, axis=0)), axis=0) / span_ms]


def torque_reversals(torque_nm: np.ndarray, limit_nm: float,
                     fraction: float = REVERSAL_FRACTION) -> list[int]:
    """Swings per axis from above +fraction·limit to below −fraction·limit, or back.

    Each axis remembers the side of the last sample outside the band ±fraction·limit; a sample
    outside the band on the other side is one reversal. Samples inside the band do not count.
    """
    tau = np.asarray(torque_nm, dtype=np.float64).reshape(-1, 3)
    band = fraction * limit_nm
    out: list[int] = []
    for i in range(3):
        side = np.where(tau[:, i] > band, 1, np.where(tau[:, i] < -band, -1, 0))
        s = side[side != 0]
        out.append(int(np.count_nonzero(s[1:] != s[:-1])) if s.size > 1 else 0)
    return out


def smoothness(torque_nm: np.ndarray, period_s: float, limit_nm: float) -> dict[str, list[float] | list[int]]:
    """The two smoothness keys of ``agro sim --json`` / ``agro hil --json``."""
    return {"torque_tv_nm_per_ms": [round(v, 6) for v in torque_tv_nm_per_ms(torque_nm, period_s)],
            "torque_reversals": torque_reversals(torque_nm, limit_nm)}


def smoothness_lines(s: Mapping[str, object]) -> list[str]:
    """The torque total variation and reversal counts of a summary, as two text lines."""
    tv, rev = s.get("torque_tv_nm_per_ms"), s.get("torque_reversals")
    if not isinstance(tv, list) or not isinstance(rev, list):
        return []
    return ["  torque TV    " + "  ".join(f"{a} {v:.3f}" for a, v in zip("xyz", tv, strict=True))
            + " N·m per ms",
            "  reversals    " + "  ".join(f"{a} {v}" for a, v in zip("xyz", rev, strict=True))
            + "  (swings between +-25 % of the torque limit)"]
