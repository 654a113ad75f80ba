"""The mintime law over a batch of throws (numpy), for :mod:`hil.campaigns.batch`.

An independent, vectorized implementation of :class:`firmware_py.control.mintime.MintimeLaw`
(same closed form, written with array ``where`` instead of branches), so the Monte Carlo can
fly 10k throws at once and the tests can check the two against each other step for step.

Per axis i and throw n the plan is the time-optimal one-switch bang-bang from the measured
(x, ẋ) to rest at level with |ẍ_d| = a_i = accel_fraction · τmax / J1_i (nominal J1)::

    σ = −sign(x + ẋ|ẋ|/(2a)) (−sign(ẋ) on the curve),  v_sw = sqrt(ẋ²/2 − σ a x)
    t1 = (v_sw − σ ẋ)/a,  t2 = v_sw/a

tracked by backstepping (:func:`firmware_py.control.backstepping.bs_accel`) with the
period-mean feedforward, and replanned (per throw, all axes) when |x − x_d| > replan_deg or
|ẋ − ẋ_d| > replan_rad_s on any axis. ``limit_wheel_speed`` is not modelled here (the batch
plant has no wheels): the batch law always plans pure bang-bang.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from firmware_py.config import Config
from firmware_py.control.backstepping import bs_accel
from hil.campaigns.batch_law import Arr, BatchLaw


def plan_arrays(x0: Arr, v0: Arr, accel: float | Arr) -> tuple[Arr, Arr, Arr]:
    """(σ, t1, t2) of the time-optimal rest-to-zero plan, elementwise over arrays."""
    s = x0 + v0 * np.abs(v0) / (2.0 * accel)
    sigma = np.where(s > 0.0, -1.0, np.where(s < 0.0, 1.0, np.where(v0 > 0.0, -1.0, 1.0)))
    vsw = np.sqrt(np.maximum(0.5 * v0 * v0 - sigma * accel * x0, 0.0))
    t1 = np.maximum((vsw - sigma * v0) / accel, 0.0)
    return sigma, t1, vsw / accel


def eval_arrays(tau: Arr | float, x0: Arr, v0: Arr, u1: Arr, t1: Arr, t2: Arr) -> tuple[Arr, Arr, Arr]:
    """Plan (start x0, v0, first-arc accel u1, durations t1, t2) at τ after its start → (x, ẋ, ẍ)."""
    tau = np.maximum(tau, 0.0)
    ta = np.minimum(tau, t1)
    x1 = x0 + v0 * ta + 0.5 * u1 * ta * ta
    v1 = v0 + u1 * ta
    tb = np.clip(tau - t1, 0.0, t2)
    x = x1 + v1 * tb - 0.5 * u1 * tb * tb
    v = v1 - u1 * tb
    done = tau >= t1 + t2
    acc = np.where(tau < t1, u1, np.where(done, 0.0, -u1))
    return np.where(done, 0.0, x), np.where(done, 0.0, v), acc


class BatchMintimeLaw(BatchLaw):
    """Mintime over N throws; plan per throw in arrays (3, N), replanned by mask."""

    name = "mintime"

    def __init__(self, cfg: Config, n: int) -> None:
        super().__init__(cfg, n)
        m = cfg.control.mintime
        g = m.gains
        self.k1, self.k2 = g.k1, g.k2
        self.gamma_over_lambda = g.gamma / g.lambda_
        self.adaptive = m.adaptive
        self.adapt_gain = -self.period_s * g.lambda_ / g.sigma if m.adaptive else 0.0
        self.l_hat_limit = g.l_hat_limit_rad_s2
        tau = cfg.robot.body_torque_limit_nm
        self.accel = np.array([m.accel_fraction * tau * self.model.inv_j1[i] for i in range(3)])[:, None]
        self.replan_rad = math.radians(m.replan_deg)
        self.replan_rad_s = m.replan_rad_s
        self.x0 = np.zeros((3, n))
        self.v0 = np.zeros((3, n))
        self.u1 = np.zeros((3, n))
        self.t1 = np.zeros((3, n))
        self.t2 = np.zeros((3, n))
        self.t0 = np.zeros(n)
        self.replans = np.zeros(n, dtype=np.int64)
        self.l_hat = np.zeros((3, n))

    def _replan(self, mask: np.ndarray[Any, np.dtype[np.bool_]], x: Arr, w: Arr, t_s: float) -> None:
        sigma, t1, t2 = plan_arrays(x, w, self.accel)
        m3 = np.broadcast_to(mask, x.shape)
        np.copyto(self.x0, x, where=m3)
        np.copyto(self.v0, w, where=m3)
        np.copyto(self.u1, sigma * self.accel, where=m3)
        np.copyto(self.t1, t1, where=m3)
        np.copyto(self.t2, t2, where=m3)
        np.copyto(self.t0, t_s, where=mask)

    def step(self, x: Sequence[Arr], xdot: Sequence[Arr], k: int, out: Sequence[Arr]) -> None:
        t_s = k * self.period_s
        X = np.stack(x)
        W = np.stack(xdot)
        if k == 0:
            self._replan(np.ones(self.n, dtype=bool), X, W, t_s)
        xd, vd, _ = eval_arrays(t_s - self.t0, self.x0, self.v0, self.u1, self.t1, self.t2)
        off = (np.abs(X - xd) > self.replan_rad) | (np.abs(W - vd) > self.replan_rad_s)
        mask = np.asarray(off.any(axis=0), dtype=np.bool_)
        if k > 0 and mask.any():
            self._replan(mask, X, W, t_s)
            self.replans += mask
            xd, vd, _ = eval_arrays(t_s - self.t0, self.x0, self.v0, self.u1, self.t1, self.t2)
        _, vn, _ = eval_arrays(t_s + self.period_s - self.t0, self.x0, self.v0, self.u1, self.t1, self.t2)
        ff = (vn - vd) / self.period_s
        j1, c = self.model.j1, self.model.coriolis
        f = (c[0] * W[1] * W[2], c[1] * W[0] * W[2], c[2] * W[0] * W[1])
        for i in range(3):
            e1 = xd[i] - X[i]
            e1dot = vd[i] - W[i]
            e2 = e1dot + self.k1 * e1
            lh = self.l_hat[i]
            np.multiply(j1[i], bs_accel(e1, e1dot, e2, ff[i], f[i], lh, self.k1, self.k2,
                                        self.gamma_over_lambda), out=out[i])
            if self.adaptive:
                np.clip(lh + self.adapt_gain * e2, -self.l_hat_limit, self.l_hat_limit, out=lh)

