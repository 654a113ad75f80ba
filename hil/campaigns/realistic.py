"""Monte Carlo on the realistic robot: random throws flown by the unchanged firmware in lockstep HIL.

The vectorized Monte Carlo (:mod:`hil.campaigns.batch`) flies the paper's plant with perfect sensors.
This one flies every throw through :func:`hil.runners.lockstep.run_lockstep` — CAN motor drivers, MAVLink
IMU, the firmware's estimator and law — on the ``paper-realistic`` robot: rigid-body dynamics,
wheel momentum with the wheel-speed limit, 2 ms actuator lag, IMU noise (0.05°, 0.005 rad/s)
and 2 ms latency. Per throw, drawn once from a seeded ``numpy.random.default_rng`` (uniform):

- initial roll, pitch, yaw in ±``angle_deg`` (45°) and body rates in ±``rate_rad_s`` (3 rad/s),
  as the ideal Monte Carlo;
- true inertia scale in [0.8, 1.2] (all axes; the firmware keeps its nominal model);
- rate bias per axis in ±0.003 rad/s; the noise sequence seed;
- the paper's tossed throw (1.0 m, 4.1 m/s up: 1.03 s of flight, as the ideal run's 1 s).

Success: |roll| and |pitch| ≤ 1° at ground impact (the ideal Monte Carlo's criterion at 1 s),
no FAULT. Per law the result has the success rate and the distribution of the in-flight torque
total variation (max over axes, N·m per ms) and of the reversals (max over axes).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from firmware_py.config import Config
from hil.robot.body import Throw
from hil.runners.lockstep import run_lockstep
from hil.scenario import Scenario, load_scenario

SUCCESS_DEG = 1.0


@dataclass(frozen=True)
class RealThrow:
    x0_deg: tuple[float, float, float]
    rates0_rad_s: tuple[float, float, float]
    inertia_scale: float
    bias_rad_s: tuple[float, float, float]
    seed: int


def sample_real_throws(n: int, seed: int = 0, angle_deg: float = 45.0, rate_rad_s: float = 3.0,
                       inertia_scale: tuple[float, float] = (0.8, 1.2), bias_rad_s: float = 0.003
                       ) -> list[RealThrow]:
    """n throws drawn in order from one generator: the first n of a larger draw are the same throws
    (``agro campaign --resume`` and a longer campaign with the same seed rely on it)."""
    rng = np.random.default_rng(seed)
    out = []
    for j in range(n):
        x0 = rng.uniform(-angle_deg, angle_deg, 3)
        w0 = rng.uniform(-rate_rad_s, rate_rad_s, 3)
        s = rng.uniform(inertia_scale[0], inertia_scale[1])
        b = rng.uniform(-bias_rad_s, bias_rad_s, 3)
        out.append(RealThrow(tuple(float(v) for v in x0), tuple(float(v) for v in w0),  # type: ignore[arg-type]
                             float(s), tuple(float(v) for v in b), seed * 100_003 + j))  # type: ignore[arg-type]
    return out


REAL_THROW = Throw(release_s=0.05, height_m=1.0, vz0_m_s=4.1)


def throw_scenario(cfg: Config, t: RealThrow, base_name: str = "paper-realistic",
                   throw: Throw = REAL_THROW) -> Scenario:
    """The scenario ``base_name`` (its robot and IMU effects) flying throw ``t``, no faults."""
    base = load_scenario(base_name, motor_names=tuple(m.name for m in cfg.motors),
                         bus_names=tuple(b.name for b in cfg.can.buses))
    return replace(base, name="montecarlo-realistic", x0_deg=t.x0_deg, rates0_rad_s=t.rates0_rad_s,
                   throw=throw,
                   robot=replace(base.robot, inertia_scale=t.inertia_scale),
                   imu=replace(base.imu, bias_rate_rad_s=t.bias_rad_s), faults=(), duration_s=0.0)


def fly_one(cfg: Config, law: str, t: RealThrow) -> dict[str, Any]:
    res = run_lockstep(cfg, throw_scenario(cfg, t), law, seed=t.seed)
    s = res.summary()
    at = s.get("impact_attitude_deg")
    ok = (at is not None and not s.get("fault_reason") and abs(at[0]) <= SUCCESS_DEG
          and abs(at[1]) <= SUCCESS_DEG)
    return {"success": bool(ok), "tv": max(s["torque_tv_nm_per_ms"]), "reversals": max(s["torque_reversals"])}


def _fly_chunk(args: tuple[Config, str, Sequence[RealThrow]]) -> list[dict[str, Any]]:
    cfg, law, throws = args
    return [fly_one(cfg, law, t) for t in throws]


def run_realistic(cfg: Config, laws: Sequence[str], n: int, seed: int = 0, workers: int = 1,
                  progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Fly the same n throws with each law; per law the success rate and TV / reversal percentiles."""
    throws = sample_real_throws(n, seed)
    out: dict[str, Any] = {"throws": n, "seed": seed, "success_within_deg": SUCCESS_DEG, "laws": {}}
    for law in laws:
        if progress is not None:
            progress(f"montecarlo realistic: {law}, {n} throws in lockstep HIL")
        if workers > 1:
            chunks = [throws[i::workers] for i in range(workers)]
            import multiprocessing

            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as ex:
                rows = [r for part in ex.map(_fly_chunk, [(cfg, law, c) for c in chunks]) for r in part]
        else:
            rows = _fly_chunk((cfg, law, throws))
        tv = np.array([r["tv"] for r in rows])
        rev = np.array([r["reversals"] for r in rows])
        out["laws"][law] = {
            "success_rate": round(sum(r["success"] for r in rows) / max(1, n), 4),
            "tv_nm_per_ms": {"p50": round(float(np.percentile(tv, 50)), 3),
                             "p90": round(float(np.percentile(tv, 90)), 3),
                             "max": round(float(np.max(tv)), 3)},
            "reversals": {"p50": float(np.percentile(rev, 50)), "p90": float(np.percentile(rev, 90)),
                          "max": int(np.max(rev))},
        }
    return out


def format_realistic(r: dict[str, Any]) -> list[str]:
    lines = [f"  realistic robot (lockstep HIL, {r['throws']} throws, success |roll|,|pitch| <= "
             f"{r['success_within_deg']:g} deg at impact):"]
    for law, v in r["laws"].items():
        tv, rev = v["tv_nm_per_ms"], v["reversals"]
        lines.append(f"    {law:<8} success {100 * v['success_rate']:5.1f} %   TV p50 {tv['p50']:.2f} p90 "
                     f"{tv['p90']:.2f} max {tv['max']:.2f} N·m/ms   reversals p50 {rev['p50']:g} p90 "
                     f"{rev['p90']:g} max {rev['max']}")
    return lines


__all__ = ["REAL_THROW", "RealThrow", "format_realistic", "run_realistic", "sample_real_throws",
           "throw_scenario"]
