"""PNG of one HIL run (``agro hil --plot``): true attitude, commanded body torque, wheel speeds, state."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from firmware_py.state_machine import State
from hil.plots.paper import _pyplot, smoothness_title
from hil.runners.lockstep import HilResult


def plot_hil(res: HilResult, path: str | Path) -> None:
    """Four panels over the run: attitude (deg), body torque (N·m), hub wheel speed (rad/s), state."""
    plt = _pyplot()
    ser = res.series
    t_ms = np.asarray(ser.t_ns, dtype=np.float64) * 1e-6
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    att = np.degrees(np.asarray(ser.attitude_rad))
    body = np.asarray(ser.body_cmd_nm)
    wheels = np.asarray(ser.wheel_speed_rad_s)
    for i, name in enumerate(("roll φ", "pitch θ", "yaw ψ")):
        axes[0].plot(t_ms, att[:, i], label=name)
        axes[1].step(t_ms, body[:, i], where="post", label=("τx", "τy", "τz")[i])
    for i in range(4):
        axes[2].plot(t_ms, wheels[:, i], label=f"hub{i + 1}")
    axes[3].step(t_ms, ser.state, where="post")
    axes[3].set_yticks([int(s) for s in State], [s.name for s in State])
    sc = res.scenario
    for ax in axes:
        ax.axvline(sc.throw.release_s * 1e3, color="0.5", ls=":", lw=0.8)
        ax.axvline(sc.throw.impact_time_s * 1e3, color="k", ls="--", lw=0.8)
        ax.grid(True, alpha=0.3)
    for ax in axes[:3]:
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    axes[0].set_ylabel("true attitude (deg)")
    axes[1].set_ylabel("body torque cmd (N·m)")
    s = res.summary()
    axes[1].set_title("in flight: " + smoothness_title(s["torque_tv_nm_per_ms"], s["torque_reversals"]),
                      fontsize=8)
    axes[2].set_ylabel("wheel speed (rad/s)")
    axes[3].set_ylabel("firmware state")
    axes[-1].set_xlabel("time (ms)   (dotted: release, dashed: impact)")
    fig.suptitle(f"agro hil: {sc.name}, {res.controller}, {res.mode}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
