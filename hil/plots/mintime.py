"""Planned vs flown trajectory for laws that expose a plan (``agro sim --plot`` with mintime)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hil.plots.paper import _pyplot, save_figure
from hil.runners.offline import SimResult


def plan_plot_path(path: str | Path) -> Path:
    """Where the overlay goes next to the main figure: ``x.png`` → ``x.plan.png``."""
    p = Path(path)
    return p.with_name(p.stem + ".plan" + (p.suffix or ".png"))


def plot_plan(res: SimResult, path: str | Path) -> None:
    """Attitude and rate per axis: planned (dashed) over flown (solid), and the tracking error."""
    if res.plan_x_rad is None or res.plan_xdot_rad_s is None:
        raise ValueError(f"plot: controller {res.controller!r} exposes no plan to overlay")
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    t_ms = res.t_s * 1e3
    k = len(t_ms) - 1  # the plan is recorded at the control steps 0..n-1
    names = ("roll φ", "pitch θ", "yaw ψ")
    for i in range(3):
        line = axes[0].plot(t_ms, np.degrees(res.x_rad[:, i]), label=f"{names[i]} flown")[0]
        axes[0].plot(t_ms[:k], np.degrees(res.plan_x_rad[:k, i]), ls="--", color=line.get_color(),
                     label=f"{names[i]} planned")
        axes[1].plot(t_ms, res.rates_rad_s[:, i], color=line.get_color(), label=f"{names[i]} flown")
        axes[1].plot(t_ms[:k], res.plan_xdot_rad_s[:k, i], ls="--", color=line.get_color(),
                     label=f"{names[i]} planned")
        axes[2].plot(t_ms[:k], np.degrees(res.x_rad[:k, i] - res.plan_x_rad[:k, i]), color=line.get_color(),
                     label=names[i])
    axes[0].set_ylabel("attitude (deg)")
    axes[1].set_ylabel("rate (rad/s)")
    axes[2].set_ylabel("x − x_d (deg)")
    save_figure(plt, fig, axes, f"agro sim: {res.controller} plan vs flight, disturbance {res.disturbance}",
                path)
