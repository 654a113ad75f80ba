"""Offline closed-loop simulation of one throw (``agro sim``), docs/design.md §13.

Loop per control period k (default 1 kHz): sample the exact plant state, run the law,
clamp each axis to ±body_torque_limit_nm, hold the torque (ZOH) while the plant
integrates ``substeps`` RK4 steps with the disturbance acceleration L held too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from firmware_py.config import Config
from firmware_py.control import AttitudeLaw, Reference, make_law
from firmware_py.control.mintime import min_time_s, time_optimal_bound_s
from firmware_py.model import AxisModel, clamp_axes
from hil.metrics import settle_ms, smoothness
from hil.robot.disturbance import make_disturbance
from hil.robot.plant import RigidBodyPlant

PAPER_X0_DEG = (-22.5, 22.5, 0.0)


@dataclass
class SimResult:
    """Time series at the control rate (row k = state at t_k, torque held over [t_k, t_k+1))."""

    controller: str
    disturbance: str
    period_s: float
    t_s: np.ndarray
    x_rad: np.ndarray
    rates_rad_s: np.ndarray
    u_nm: np.ndarray
    l_rad_s2: np.ndarray
    l_hat_rad_s2: np.ndarray
    x0_deg: tuple[float, float, float]
    rates0_rad_s: tuple[float, float, float]
    extra: dict[str, object] = field(default_factory=dict)
    # The law's planned trajectory x_d, ẋ_d per step when the law state exposes ``plan_ref``
    # (firmware_py.control.mintime); None otherwise.
    plan_x_rad: np.ndarray | None = None
    plan_xdot_rad_s: np.ndarray | None = None

    @property
    def err_deg(self) -> np.ndarray:
        return -np.degrees(self.x_rad)  # target is level: e1 = 0 − x

    def summary(self, adaptive: bool) -> dict[str, object]:
        """The JSON object of docs/design.md §13."""
        err = self.err_deg
        out: dict[str, object] = {
            "controller": self.controller,
            "disturbance": self.disturbance,
            "duration_s": round(float(self.t_s[-1]), 6),
            "x0_deg": list(self.x0_deg),
            "rates0_rad_s": list(self.rates0_rad_s),
            "settle_ms": settle_ms(self.t_s, err),
            "final_error_deg": float(np.max(np.abs(err[-1]))),
            "final_attitude_deg": [float(v) for v in np.degrees(self.x_rad[-1])],
            "peak_torque_nm": [float(v) for v in np.max(np.abs(self.u_nm), axis=0)],
        }
        if adaptive:
            after = self.t_s[:-1] >= 0.7
            diff = np.abs(self.l_rad_s2 - self.l_hat_rad_s2)[after[: len(self.l_rad_s2)]]
            out["disturbance_estimate_error"] = float(np.mean(diff)) if diff.size else None
            out["disturbance_estimate_error_axes"] = [float(v) for v in np.mean(diff, axis=0)] \
                if diff.size else None
            lmag = np.abs(self.l_rad_s2)[after[: len(self.l_rad_s2)]]
            out["disturbance_mean_abs"] = float(np.mean(lmag)) if lmag.size else None
        out.update(self.extra)
        return out


def simulate(cfg: Config, controller: str, *, law: AttitudeLaw | None = None,
             x0_deg: Sequence[float] = PAPER_X0_DEG, rates0_rad_s: Sequence[float] = (0.0, 0.0, 0.0),
             duration_s: float = 1.0, disturbance: str = "none", seed: int = 0, substeps: int = 10,
             plant_model: AxisModel | None = None) -> SimResult:
    """Fly one throw. ``plant_model`` lets the true inertia differ from the firmware's model."""
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration: expected a number > 0 s, found {duration_s!r}")
    period_s = cfg.control.period_s
    model = AxisModel.nominal(cfg.robot)
    law = law if law is not None else make_law(controller, cfg)
    st = law.new_state()
    ref = Reference()
    plant = RigidBodyPlant(plant_model or model, period_s, substeps,
                           [math.radians(v) for v in x0_deg], rates0_rad_s)
    dist = make_disturbance(disturbance, cfg.robot.body_torque_limit_nm, (plant_model or model).j1, seed)
    n = round(duration_s / period_s)
    t = np.arange(n + 1) * period_s
    xs = np.empty((n + 1, 3))
    ws = np.empty((n + 1, 3))
    us = np.empty((n, 3))
    ls = np.empty((n, 3))
    lhs = np.empty((n, 3))
    u = [0.0, 0.0, 0.0]
    acc = [0.0, 0.0, 0.0]
    limit = cfg.robot.body_torque_limit_nm
    plan_ref = getattr(st, "plan_ref", None)
    pxs = np.full((n + 1, 3), np.nan) if plan_ref is not None else None
    pws = np.full((n + 1, 3), np.nan) if plan_ref is not None else None
    for k in range(n):
        x, w = plant.attitude_rad, plant.rates_rad_s
        xs[k], ws[k] = x, w
        law.step(x, w, ref, model, st, u)
        if plan_ref is not None and pxs is not None and pws is not None:
            pxs[k], pws[k] = plan_ref.x, plan_ref.xdot
        clamp_axes(u, limit)
        dist.sample(k * period_s, acc)
        us[k], ls[k], lhs[k] = u, acc, st.l_hat
        plant.advance(u, acc)
    xs[n], ws[n] = plant.attitude_rad, plant.rates_rad_s
    res = SimResult(controller, disturbance, period_s, t, xs, ws, us, ls, lhs,
                    tuple(float(v) for v in x0_deg),  # type: ignore[arg-type]
                    tuple(float(v) for v in rates0_rad_s),  # type: ignore[arg-type]
                    plan_x_rad=pxs, plan_xdot_rad_s=pws)
    res.extra.update(bound_summary(res, (plant_model or model).j1, limit))
    res.extra.update(smoothness(us, period_s, limit))
    replans = getattr(st, "replans", None)
    if isinstance(replans, int):
        res.extra["plan_replans"] = replans
    return res


def bound_summary(res: SimResult, j1_kgm2: Sequence[float], torque_limit_nm: float) -> dict[str, object]:
    """``time_optimal_bound_ms`` (max over axes of 2 sqrt(|θ0| J1 / τmax), the plant's true J1),
    its per-axis values, and ``settle_bound_ratio`` = 1° settle / bound (null if either is missing).
    ``time_optimal_from_rates_ms``: the per-axis time-optimal time from the initial attitude *and
    rates* (one-switch bang-bang, Coriolis ignored); equals the bound when the throw starts at rest."""
    axes_ms = [b * 1e3 for b in time_optimal_bound_s([math.radians(v) for v in res.x0_deg], j1_kgm2,
                                                     torque_limit_nm)]
    bound_ms = max(axes_ms)
    settle_1 = settle_ms(res.t_s, res.err_deg)["1"]
    ratio = None if settle_1 is None or bound_ms <= 0.0 else round(settle_1 / bound_ms, 4)
    from_rates_ms = max(min_time_s(math.radians(res.x0_deg[i]), res.rates0_rad_s[i],
                                   torque_limit_nm / j1_kgm2[i]) for i in range(3)) * 1e3
    return {"time_optimal_bound_ms": round(bound_ms, 3),
            "time_optimal_bound_axes_ms": [round(v, 3) for v in axes_ms],
            "time_optimal_from_rates_ms": round(from_rates_ms, 3),
            "settle_bound_ratio": ratio}
