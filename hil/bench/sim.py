"""``agro bench`` sections ``lockstep`` (simulated s per wall s) and ``montecarlo`` (10k throws)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from firmware_py.config import Config
from hil.bench.common import Json


def bench_lockstep(cfg: Config, runs: int, progress: Callable[[str], None]) -> Json:
    """Simulated seconds per wall second of ``run_lockstep`` (paper scenario, bs), median of ``runs``."""
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    motor_names = tuple(m.name for m in cfg.motors)
    factors: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    for name in ("paper", "paper-realistic"):
        sc = load_scenario(name, motor_names=motor_names)
        for i in range(runs):
            progress(f"lockstep HIL {name} run {i + 1}/{runs}")
            res = run_lockstep(cfg, sc, "bs")
            factors.setdefault(name, []).append(res.realtime_factor)
            cpu.setdefault(name, []).append(res.realtime_factor_cpu or 0.0)
    med = {k: round(float(np.median(v)), 3) for k, v in factors.items()}
    med_cpu = {k: round(float(np.median(v)), 3) for k, v in cpu.items()}
    return {
        "lockstep_realtime_factor": med["paper"],
        "lockstep_realtime_factor_by_scenario": med,
        # sim_s / cpu_s (the run's process CPU time, set-up included): one core's speed, load aside
        "lockstep_realtime_factor_cpu_by_scenario": med_cpu,
        "lockstep_runs": runs,
        "lockstep_setup": ("hil.runners.lockstep.run_lockstep, controller bs, simulated s / wall s, "
                           "median of runs"),
    }


# ---------------------------------------------------------- monte carlo ---
def substep_check(cfg: Config, laws: Sequence[str], throws: int, substeps: int, reference: int = 10,
                  seed: int = 0) -> Json:
    """Per law: max |Δ final attitude| (rad) and success flips between ``substeps`` and ``reference``
    RK4 substeps, on the first ``throws`` throws of the same seeded set."""
    from hil.campaigns.batch import sample_throws, simulate_batch, success_mask

    th = sample_throws(throws, seed)
    out: Json = {}
    for law in laws:
        a = simulate_batch(cfg, law, th, substeps=substeps).x_final_rad
        b = simulate_batch(cfg, law, th, substeps=reference).x_final_rad
        out[law] = {"max_abs_diff_rad": float(np.max(np.abs(a - b))),
                    "success_flips": int(np.count_nonzero(success_mask(a) != success_mask(b)))}
    return {"throws": throws, "substeps": substeps, "reference_substeps": reference, "laws": out}


def bench_montecarlo(cfg: Config, throws: int, workers: int, plot_dir: Path | None,
                     progress: Callable[[str], None], seed: int = 0, substeps: int = 2,
                     check_throws: int = 500) -> Json:
    """10k throws x 1 s per law on ``workers`` processes; ``substeps`` RK4 steps per 1 ms period.

    Fewer substeps than the scalar simulator's 10 are used because the error allows it: RK4 at
    h = 0.5 ms on this smooth plant is below double rounding (pd/fl/abs: ≤ 1e-15 rad after 1 s);
    bs and mintime differ by ~1e-5 / 2e-4 rad, which is their sensitivity to rounding itself
    (the same size as 10 vs 20 substeps, or a 1e-15 rad change of the initial attitude).
    ``monte_carlo_substep_check`` re-measures this on ``check_throws`` throws in every run.
    """
    from hil.campaigns.batch import BATCH_LAWS, plot_success_map, run_monte_carlo

    laws = list(BATCH_LAWS)
    progress(f"Monte Carlo: {throws} throws x 1 s, laws {', '.join(laws)}, {workers} worker(s)")
    chunk = min(5000, math.ceil(throws / max(1, workers)))
    t0 = time.perf_counter()
    res = run_monte_carlo(cfg, laws, throws, seed=seed, duration_s=1.0, substeps=substeps, workers=workers,
                          chunk=chunk)
    wall = time.perf_counter() - t0
    png: str | None = None
    if plot_dir is not None:
        plot_dir.mkdir(parents=True, exist_ok=True)
        png = str(plot_dir / "montecarlo_success.png")
        progress(f"Monte Carlo: success map -> {png}")
        plot_success_map(res, png)
    check = None
    if check_throws > 0 and substeps != 10:
        progress(f"Monte Carlo: substep check, {substeps} vs 10 substeps, {min(check_throws, throws)} throws")
        check = substep_check(cfg, laws, min(check_throws, throws), substeps, seed=seed)
    scale = 10_000 / throws
    return {
        "monte_carlo_10k_s": round(wall * scale, 3),
        "monte_carlo_10k_s_method": "measured" if throws == 10_000 else
        f"upper bound: linear extrapolation from {throws} throws (small batches are dominated by the "
        "per-step overhead)",
        "monte_carlo_throws": throws,
        "monte_carlo_wall_s": round(wall, 3),
        "monte_carlo_s_per_law": {k: round(v, 3) for k, v in res.wall_s.items()},
        "monte_carlo_workers": res.workers,
        "monte_carlo_substeps": substeps,
        "monte_carlo_substep_check": check,
        "monte_carlo_seed": seed,
        "monte_carlo_success": {k: v["success"] for k, v in res.summary.items()},
        "monte_carlo_detail": res.summary,
        "monte_carlo_success_definition": "|roll| <= 1 deg and |pitch| <= 1 deg at t = 1 s (landing); yaw "
                                          "reported separately as yaw_within_tol",
        "monte_carlo_map_png": png,
    }


def bench_montecarlo_realistic(cfg: Config, throws: int, laws: Sequence[str], workers: int,
                               progress: Callable[[str], None], seed: int = 0) -> Json:
    """The same random throws flown by the firmware on the realistic robot (hil.campaigns.realistic)."""
    from hil.campaigns.realistic import run_realistic

    t0 = time.perf_counter()
    res = run_realistic(cfg, laws, throws, seed=seed, workers=workers, progress=progress)
    res["wall_s"] = round(time.perf_counter() - t0, 3)
    return {"monte_carlo_realistic": res}
