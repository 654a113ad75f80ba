"""The campaign's figure: success and tilt at impact over the initial angles and rates, and against
the feasibility oracle's figures (matplotlib, headless)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hil.campaigns.campaign import ROWS_FILE, read_rows
from hil.campaigns.realistic import SUCCESS_DEG


def plot_campaign(campaign_dir: Path, path: Path) -> bool:
    """Write the 2×2 figure of DIR/throws.csv to ``path``; False when there are no rows."""
    rows = read_rows(campaign_dir / ROWS_FILE)
    if not rows:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    def col(k: str) -> np.ndarray:
        return np.array([math.nan if r[k] is None else float(r[k]) for r in rows])

    ok = np.array([bool(r["success"]) for r in rows])
    feas = np.array([bool(r["feasible_rest"]) for r in rows])
    tilt = np.clip(np.nan_to_num(col("impact_tilt_deg"), nan=180.0), 1e-3, 180.0)
    rate0 = np.sqrt(col("p0_rad_s") ** 2 + col("q0_rad_s") ** 2)
    ang0 = np.sqrt(col("roll0_deg") ** 2 + col("pitch0_deg") ** 2)
    fig, ax = plt.subplots(2, 2, figsize=(11, 9))
    norm = LogNorm(vmin=1e-2, vmax=180.0)
    for a, (x, y, xl, yl) in zip(ax[0], ((col("roll0_deg"), col("pitch0_deg"), "initial roll (deg)",
                                          "initial pitch (deg)"),
                                         (col("p0_rad_s"), col("q0_rad_s"), "initial roll rate p (rad/s)",
                                          "initial pitch rate q (rad/s)")), strict=True):
        sc = a.scatter(x[ok], y[ok], c=tilt[ok], norm=norm, cmap="viridis", marker="o", s=10, label="landed")
        a.scatter(x[~ok], y[~ok], c=tilt[~ok], norm=norm, cmap="viridis", marker="x", s=18, label="failed")
        a.set_xlabel(xl)
        a.set_ylabel(yl)
        a.legend(loc="upper right", fontsize=8)
        fig.colorbar(sc, ax=a, label="tilt at impact (deg)")
    a = ax[1][0]
    a.scatter(rate0[ok], tilt[ok], s=8, marker="o", label="landed")
    a.scatter(rate0[~ok], tilt[~ok], s=14, marker="x", label="failed")
    a.axhline(SUCCESS_DEG, color="k", lw=0.8, ls="--")
    a.set_yscale("log")
    a.set_xlabel("initial |(p, q)| (rad/s)")
    a.set_ylabel("tilt at impact (deg)")
    a.legend(fontsize=8)
    a = ax[1][1]
    mr = col("momentum_ratio")
    a.scatter(mr[ok & feas], tilt[ok & feas], s=8, marker="o", label="landed, restable")
    a.scatter(mr[ok & ~feas], tilt[ok & ~feas], s=8, marker="o", label="landed, not restable")
    a.scatter(mr[~ok], tilt[~ok], s=14, marker="x", label="failed")
    a.axhline(SUCCESS_DEG, color="k", lw=0.8, ls="--")
    a.axvline(1.0, color="r", lw=0.8, ls=":")
    a.set_yscale("log")
    a.set_xlabel("momentum to shed / wheel capacity (rest-to-rest bound)")
    a.set_ylabel("tilt at impact (deg)")
    a.legend(fontsize=8)
    n, k = len(rows), int(ok.sum())
    fig.suptitle(f"{rows[0]['law']} on {rows[0]['scenario']}: {k}/{n} landed ({100 * k / n:.1f} %), "
                 f"angle spread |(roll0, pitch0)| up to {np.nanmax(ang0):.0f} deg")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
