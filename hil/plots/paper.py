"""PNG figures in the style of the paper's Figs. 5–8 (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from hil.runners.offline import SimResult


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_sim(res: SimResult, path: str | Path, adaptive: bool) -> None:
    """Attitude, body rates and torque per axis; L vs L̂ for an adaptive law."""
    plt = _pyplot()
    rows = 4 if adaptive else 3
    fig, axes = plt.subplots(rows, 1, figsize=(8, 2.6 * rows), sharex=True)
    t_ms = res.t_s * 1e3
    names = ("roll φ", "pitch θ", "yaw ψ")
    for i in range(3):
        axes[0].plot(t_ms, np.degrees(res.x_rad[:, i]), label=names[i])
        axes[1].plot(t_ms, res.rates_rad_s[:, i], label=names[i])
        axes[2].step(t_ms[:-1], res.u_nm[:, i], where="post", label=("τx", "τy", "τz")[i])
    axes[0].set_ylabel("attitude (deg)")
    axes[1].set_ylabel("rate (rad/s)")
    axes[2].set_ylabel("body torque (N·m)")
    tv, rev = res.extra.get("torque_tv_nm_per_ms"), res.extra.get("torque_reversals")
    if isinstance(tv, list) and isinstance(rev, list):
        axes[2].set_title(smoothness_title(tv, rev), fontsize=8)
    if adaptive:
        for i in range(3):
            line = axes[3].plot(t_ms[:-1], res.l_rad_s2[:, i], lw=0.6, label=f"L {names[i]}")[0]
            axes[3].plot(t_ms[:-1], res.l_hat_rad_s2[:, i], color=line.get_color(), ls="--",
                         label=f"L̂ {names[i]}")
        axes[3].set_ylabel("disturbance (rad/s²)")
    save_figure(plt, fig, axes, f"agro sim: {res.controller}, disturbance {res.disturbance}", path)


def smoothness_title(tv: list[float], rev: list[int]) -> str:
    """'TV x/y/z … N·m per ms, reversals x/y/z …' for a torque panel."""
    return ("TV " + " / ".join(f"{v:.2f}" for v in tv) + " N·m per ms   reversals "
            + " / ".join(str(v) for v in rev))


def save_figure(plt: Any, fig: Any, axes: Any, title: str, path: str | Path) -> None:
    """Grid and legend on every panel, time axis label, title; write the PNG and free the figure."""
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel("time (ms)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
