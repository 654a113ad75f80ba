"""Vectorized Monte Carlo of thrown-robot attitude recovery (numpy, batch over throws).

Each throw is one column of a batch: N throws are flown at once with the same loop as
:func:`hil.runners.offline.simulate` (docs/design.md §13), written over numpy arrays of length N:

- control at ``cfg.control.rate_hz`` (1 kHz) with zero-order hold, per-axis clamp to
  ±``body_torque_limit_nm`` (NaN → 0, as :func:`firmware_py.model.clamp_axes`);
- plant: ẍ_i = c_i · (product of the other two rates) + u_i / J1_i with the throw's *true*
  inertia (c_i = J2_i/J1_i), integrated by :class:`BatchPlant` (classical RK4, ``substeps``
  steps per period; checked against the scalar :func:`hil.robot.plant.rk4_period`); no disturbance;
- the law only knows the *nominal* model (``AxisModel.nominal(cfg.robot)``), as on the robot.

Random throws (:func:`sample_throws`, seeded ``numpy.random.default_rng``), each uniform:
initial roll, pitch, yaw in ±45°; body rates in ±3 rad/s; true inertia: every inertia of
body axis i (J_B_i, J_W_i, J_mW_i) scaled by s_i ∈ [0.8, 1.2], one independent s_i per axis.
The steering angles stay at the configured δ (the batch plant has no steering motion).

Success (:func:`success_mask`): the robot lands on its wheels when *roll and pitch* are
both within ±1° of level at landing time t = duration (1 s). Yaw does not decide which
side the robot lands on, so it is not part of success; its rate of |yaw| ≤ 1° is reported
separately (``yaw_within_tol``), as is the rate with all three axes inside (``all_axes``).

Batch-law interface (e.g. the mintime law of hil/campaigns/mintime_batch.py)
------------------------------------------------------------------
A batch law is an object with::

    step(x: list[np.ndarray], xdot: list[np.ndarray], k: int, out: list[np.ndarray]) -> None

- ``x`` = [roll, pitch, yaw] (rad) and ``xdot`` = [Ωx, Ωy, Ωz] (rad/s), three float64
  arrays of shape (N,), one entry per throw — read only, do not keep references;
- ``k`` = control step index, t = k · cfg.control.period_s; the target is level and at rest;
- ``out`` = three preallocated float64 arrays of shape (N,): write the body torque (N·m)
  *in place* (``out[i][:] = ...`` or ``np.multiply(..., out=out[i])``). The simulator
  clamps it afterwards; the law keeps any per-throw state (e.g. L̂) in its own arrays.

Subclass :class:`BatchLaw` (whose ``__init__(cfg, n)`` sets ``self.n``, ``self.period_s``,
``self.model`` = nominal :class:`~firmware_py.model.AxisModel`) and provide a factory
``(cfg: Config, n: int) -> BatchLaw`` (both in :mod:`hil.campaigns.batch_law`), and register it by name
in :data:`BATCH_LAWS` (pd, fl, bs, abs, sbs here; mintime from :mod:`hil.campaigns.mintime_batch`).
Every built-in batch law reuses the per-axis arithmetic of the firmware law
(:func:`~firmware_py.control.pd.pd_accel`, :func:`~firmware_py.control.backstepping.bs_accel`),
so the batch and the scalar laws cannot drift apart.

Parallelism: :func:`run_monte_carlo` splits the throws into chunks and may fly them in
``workers`` forked processes; throws are drawn once in the parent, so the result does not
depend on the number of workers or chunks.
"""

from __future__ import annotations

import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np

from firmware_py.config import Config
from firmware_py.control import backstepping, pd
from firmware_py.control.smooth import available_torque_nm
from firmware_py.model import AxisModel
from hil.campaigns.batch_law import Arr, BatchLaw, BatchLawFactory
from hil.campaigns.mintime_batch import BatchMintimeLaw

# The firmware's per-axis arithmetic, annotated for floats but pure arithmetic: it takes arrays.
pd_accel = cast(Callable[..., Any], pd.pd_accel)
bs_accel = cast(Callable[..., Any], backstepping.bs_accel)

MAX_ANGLE_DEG = 45.0
MAX_RATE_RAD_S = 3.0
INERTIA_FRAC = 0.20
SUCCESS_TOL_DEG = 1.0


class BatchPDLaw(BatchLaw):
    """u_i = J1_i · pd_accel(−x_i, −ẋ_i) (+ FL: −f_i(ẋ)); the level target has ẍ_d = 0."""

    name = "pd"
    feedback_linearize = False

    def __init__(self, cfg: Config, n: int) -> None:
        super().__init__(cfg, n)
        self.kp = cfg.control.pd.kp
        self.kd = cfg.control.pd.kd

    def step(self, x: Sequence[Arr], xdot: Sequence[Arr], k: int, out: Sequence[Arr]) -> None:
        j1, c = self.model.j1, self.model.coriolis
        for i in range(3):
            v = pd_accel(0.0 - x[i], 0.0 - xdot[i], self.kp, self.kd)
            if self.feedback_linearize:
                a, b = _others(i)
                # Same operation order as PDLaw: (pd − f) + ẍ_d, f_i = c_i · w_a · w_b.
                v = (v - c[i] * xdot[a] * xdot[b]) + 0.0
            np.multiply(j1[i], v, out=out[i])


class BatchFLLaw(BatchPDLaw):
    name = "fl"
    feedback_linearize = True


class BatchBacksteppingLaw(BatchLaw):
    """u_i = J1_i · bs_accel(e1, ė1, e2, 0, f_i, L̂_i); adaptive: L̂ ← clip(L̂ − TΛ/Σ e2)."""

    name = "bs"
    adaptive = False

    def __init__(self, cfg: Config, n: int) -> None:
        super().__init__(cfg, n)
        g = cfg.control.abs if self.adaptive else cfg.control.bs
        self.k1, self.k2 = g.k1, g.k2
        self.gamma_over_lambda = g.gamma / g.lambda_
        self.adapt_gain = -self.period_s * g.lambda_ / g.sigma if self.adaptive else 0.0
        self.l_hat_limit = g.l_hat_limit_rad_s2
        self.l_hat = [np.zeros(n) for _ in range(3)]

    def step(self, x: Sequence[Arr], xdot: Sequence[Arr], k: int, out: Sequence[Arr]) -> None:
        j1, c = self.model.j1, self.model.coriolis
        for i in range(3):
            a, b = _others(i)
            e1 = 0.0 - x[i]
            e1dot = 0.0 - xdot[i]
            e2 = e1dot + self.k1 * e1
            f = c[i] * xdot[a] * xdot[b]
            lh = self.l_hat[i]
            np.multiply(j1[i], bs_accel(e1, e1dot, e2, 0.0, f, lh, self.k1, self.k2,
                                        self.gamma_over_lambda), out=out[i])
            if self.adaptive:
                np.clip(lh + self.adapt_gain * e2, -self.l_hat_limit, self.l_hat_limit, out=lh)


class BatchAdaptiveBacksteppingLaw(BatchBacksteppingLaw):
    name = "abs"
    adaptive = True


class BatchSmoothBacksteppingLaw(BatchLaw):
    """Saturation-aware backstepping (firmware_py/control/smooth.py) over arrays:
    u_i = J1_i (Γ/Λ e1 − f_i + σ'(e1) ė1 + K2 (ė1 + σ(e1))), σ = k1 e1 for |e1| ≤ A / (2 k1²),
    else sign(e1)(√(2A|e1|) − A / (2 k1))."""

    name = "sbs"

    def __init__(self, cfg: Config, n: int) -> None:
        super().__init__(cfg, n)
        g = cfg.control.sbs
        self.k1, self.k2 = g.k1, g.k2
        self.gamma_over_lambda = g.gamma / g.lambda_
        torque_nm = available_torque_nm(cfg.robot, cfg.control.body_box)
        self.accel_torque = [g.accel_fraction * t for t in torque_nm]

    def step(self, x: Sequence[Arr], xdot: Sequence[Arr], k: int, out: Sequence[Arr]) -> None:
        j1, c = self.model.j1, self.model.coriolis
        for i in range(3):
            a, b = _others(i)
            acc = self.accel_torque[i] / j1[i]
            cc = acc / self.k1
            e1 = 0.0 - x[i]
            e1dot = 0.0 - xdot[i]
            ae = np.abs(e1)
            line = ae <= 0.5 * cc / self.k1
            r = np.sqrt(2.0 * acc * np.maximum(ae, 0.5 * cc / self.k1))
            sig = np.where(line, self.k1 * e1, np.sign(e1) * (r - 0.5 * cc))
            dsig = np.where(line, self.k1, acc / r)
            f = c[i] * xdot[a] * xdot[b]
            np.multiply(j1[i], self.gamma_over_lambda * e1 - f + dsig * e1dot + self.k2 * (e1dot + sig),
                        out=out[i])


def _others(i: int) -> tuple[int, int]:
    """The two rate indices whose product drives axis i: x ← (y, z), y ← (x, z), z ← (x, y)."""
    return ((1, 2), (0, 2), (0, 1))[i]


BATCH_LAWS: dict[str, BatchLawFactory] = {
    "pd": BatchPDLaw,
    "fl": BatchFLLaw,
    "bs": BatchBacksteppingLaw,
    "abs": BatchAdaptiveBacksteppingLaw,
    "sbs": BatchSmoothBacksteppingLaw,
    "mintime": BatchMintimeLaw,
}

# ---------------------------------------------------------------- throws ---
@dataclass(frozen=True)
class Throws:
    """Initial conditions and true-inertia scales of N throws, each array (N, 3)."""

    x0_rad: Arr
    rates0_rad_s: Arr
    inertia_scale: Arr

    @property
    def n(self) -> int:
        return int(self.x0_rad.shape[0])

    def subset(self, sl: slice) -> Throws:
        return Throws(self.x0_rad[sl], self.rates0_rad_s[sl], self.inertia_scale[sl])


def sample_throws(n: int, seed: int = 0, max_angle_deg: float = MAX_ANGLE_DEG,
                  max_rate_rad_s: float = MAX_RATE_RAD_S, inertia_frac: float = INERTIA_FRAC) -> Throws:
    """N seeded throws: attitude U(±max_angle), rates U(±max_rate), inertia scale U(1 ± frac)."""
    if n < 1:
        raise ValueError(f"throws: expected an integer >= 1, found {n}")
    if not 0.0 <= inertia_frac < 1.0:
        raise ValueError(f"inertia spread: expected a fraction in [0, 1), found {inertia_frac}")
    rng = np.random.default_rng(seed)
    a = math.radians(max_angle_deg)
    x0 = rng.uniform(-a, a, (n, 3))
    w0 = rng.uniform(-max_rate_rad_s, max_rate_rad_s, (n, 3))
    s = rng.uniform(1.0 - inertia_frac, 1.0 + inertia_frac, (n, 3))
    return Throws(x0, w0, s)


def true_model(cfg: Config, scale: Sequence[float]) -> AxisModel:
    """The plant's AxisModel with every inertia of body axis i scaled by ``scale[i]``."""
    p = cfg.robot
    q = replace(p, J_B_kgm2=tuple(v * s for v, s in zip(p.J_B_kgm2, scale, strict=True)),
                J_W_kgm2=tuple(v * s for v, s in zip(p.J_W_kgm2, scale, strict=True)),
                J_mW_kgm2=tuple(v * s for v, s in zip(p.J_mW_kgm2, scale, strict=True)))
    return AxisModel.nominal(q)


def plant_coefficients(cfg: Config, throws: Throws) -> tuple[list[Arr], list[Arr]]:
    """Per-throw true c = J2/J1 and 1/J1 as three arrays each (computed by AxisModel itself)."""
    c = np.empty((3, throws.n))
    inv = np.empty((3, throws.n))
    for j in range(throws.n):
        m = true_model(cfg, throws.inertia_scale[j])
        c[:, j] = m.coriolis
        inv[:, j] = m.inv_j1
    return [c[i].copy() for i in range(3)], [inv[i].copy() for i in range(3)]


# ------------------------------------------------------------- simulator ---
@dataclass
class BatchResult:
    """Final state of every throw (arrays (N, 3)); trajectories only when recorded."""

    law: str
    duration_s: float
    x_final_rad: Arr
    rates_final_rad_s: Arr
    peak_torque_nm: Arr
    x_traj_rad: Arr | None = None     # (steps + 1, N, 3) when record=True
    u_traj_nm: Arr | None = None      # (steps, N, 3) when record=True
    w_traj_rad_s: Arr | None = None   # (steps + 1, N, 3) when record=True


class BatchPlant:
    """N rigid bodies, ẍ_i = c_i · w_a w_b + u_i / J1_i, RK4 with ZOH torque, in place.

    State X (attitude) and W (rates) are (3, N) arrays. Because ẋ = Ω does not depend on x,
    one RK4 step of h needs only the rate stages::

        a(W) = C ⊙ [W1 W2, W0 W2, W0 W1] + B,       B = U ⊙ (1/J1)  (held over the period)
        K1 = a(W), W2 = W + h/2 K1, K2 = a(W2), W3 = W + h/2 K2, K3 = a(W3), W4 = W + h K3, K4 = a(W4)
        X ← X + h/6 (W + 2 W2 + 2 W3 + W4),         W ← W + h/6 (K1 + 2 K2 + 2 K3 + K4)

    (sums evaluated left to right, as in :func:`hil.robot.plant.rk4_period`)

    which is classical RK4 on [x, Ω] (the x-stages are the Ω-stage values). This is written
    independently of :func:`hil.robot.plant.rk4_period`; the tests check the two agree. All buffers
    are preallocated: ``advance`` allocates no arrays.
    """

    def __init__(self, c: Arr, inv_j1: Arr, x0_rad: Arr, rates0_rad_s: Arr, period_s: float,
                 substeps: int) -> None:
        self.c = np.ascontiguousarray(c, dtype=np.float64)
        self.inv_j1 = np.ascontiguousarray(inv_j1, dtype=np.float64)
        self.x = np.array(x0_rad, dtype=np.float64, order="C")
        self.w = np.array(rates0_rad_s, dtype=np.float64, order="C")
        shape = self.x.shape
        if not (shape == self.w.shape == self.c.shape == self.inv_j1.shape and shape[0] == 3):
            raise ValueError(f"batch plant: expected (3, N) arrays, found {shape}, {self.w.shape}, "
                             f"{self.c.shape}, {self.inv_j1.shape}")
        self.h = period_s / substeps
        self.substeps = substeps
        self._b = np.empty(shape)
        self._k = np.empty(shape)      # current stage derivative
        self._ksum = np.empty(shape)   # K1 + 2 K2 + 2 K3 + K4
        self._wst = np.empty(shape)    # stage rates
        self._wsum = np.empty(shape)   # W + 2 W2 + 2 W3 + W4
        self._tmp = np.empty(shape)

    def _accel(self, w: Arr, out: Arr) -> None:
        # (c_i · w_a) · w_b + b_i: the operation order of hil.robot.plant.derivative, so a batch
        # column rounds exactly like the scalar simulator (tests compare them).
        c = self.c
        np.multiply(c[0], w[1], out=out[0])
        np.multiply(c[1], w[0], out=out[1])
        np.multiply(c[2], w[0], out=out[2])
        out[0] *= w[2]
        out[1] *= w[2]
        out[2] *= w[1]
        out += self._b

    def advance(self, u_nm: Arr) -> None:
        """Hold body torque ``u_nm`` (3, N) for one control period."""
        np.multiply(u_nm, self.inv_j1, out=self._b)
        h, half, sixth = self.h, 0.5 * self.h, self.h / 6.0
        w, k, ks, wst, ws, tmp = self.w, self._k, self._ksum, self._wst, self._wsum, self._tmp
        for _ in range(self.substeps):
            self._accel(w, k)                       # K1
            np.copyto(ks, k)
            np.copyto(ws, w)
            for _stage in range(2):                 # W2, K2 then W3, K3 (both weighted 2)
                np.multiply(k, half, out=wst)
                wst += w
                self._accel(wst, k)
                np.multiply(k, 2.0, out=tmp)
                ks += tmp
                np.multiply(wst, 2.0, out=tmp)
                ws += tmp
            np.multiply(k, h, out=wst)              # W4
            wst += w
            self._accel(wst, k)                     # K4
            ks += k
            ws += wst
            ws *= sixth
            self.x += ws
            ks *= sixth
            w += ks


def simulate_batch(cfg: Config, law: str | BatchLawFactory, throws: Throws, *, duration_s: float = 1.0,
                   substeps: int = 10, record: bool = False) -> BatchResult:
    """Fly every throw for ``duration_s`` under one law; the batch twin of
    :func:`hil.runners.offline.simulate`."""
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration: expected a number > 0 s, found {duration_s!r}")
    if substeps < 1:
        raise ValueError(f"substeps: expected an integer >= 1, found {substeps}")
    if isinstance(law, str):
        if law not in BATCH_LAWS:
            raise ValueError(f"batch law: expected one of {', '.join(BATCH_LAWS)}, found {law!r}")
        factory = BATCH_LAWS[law]
    else:
        factory = law
    n = throws.n
    blaw = factory(cfg, n)
    period_s = cfg.control.period_s
    limit = cfg.robot.body_torque_limit_nm
    c, inv_j1 = plant_coefficients(cfg, throws)
    steps = round(duration_s / period_s)
    plant = BatchPlant(np.stack(c), np.stack(inv_j1), throws.x0_rad.T, throws.rates0_rad_s.T, period_s,
                       substeps)
    u = np.zeros((3, n))
    u_rows = [u[0], u[1], u[2]]
    x_rows = [plant.x[0], plant.x[1], plant.x[2]]
    w_rows = [plant.w[0], plant.w[1], plant.w[2]]
    peak = np.zeros((3, n))
    mag = np.empty((3, n))
    xs = np.empty((steps + 1, n, 3)) if record else None
    ws = np.empty((steps + 1, n, 3)) if record else None
    us = np.empty((steps, n, 3)) if record else None
    for k in range(steps):
        if xs is not None and ws is not None:
            xs[k] = plant.x.T
            ws[k] = plant.w.T
        blaw.step(x_rows, w_rows, k, u_rows)
        np.copyto(u, 0.0, where=np.isnan(u))
        np.clip(u, -limit, limit, out=u)
        np.abs(u, out=mag)
        np.maximum(peak, mag, out=peak)
        if us is not None:
            us[k] = u.T
        plant.advance(u)
    if xs is not None and ws is not None:
        xs[steps] = plant.x.T
        ws[steps] = plant.w.T
    s = (*plant.x, *plant.w)
    name = law if isinstance(law, str) else (blaw.name or "custom")
    return BatchResult(name, steps * period_s, np.stack(s[:3], axis=1), np.stack(s[3:], axis=1),
                       peak.T.copy(), xs, us, ws)


# --------------------------------------------------------------- success ---
def success_mask(x_final_rad: Arr, tol_deg: float = SUCCESS_TOL_DEG) -> np.ndarray[Any, np.dtype[np.bool_]]:
    """True where |roll| ≤ tol and |pitch| ≤ tol at landing (yaw is not part of success)."""
    tol = math.radians(tol_deg)
    return np.asarray((np.abs(x_final_rad[:, 0]) <= tol) & (np.abs(x_final_rad[:, 1]) <= tol))


def success_summary(x_final_rad: Arr, tol_deg: float = SUCCESS_TOL_DEG) -> dict[str, float]:
    """Fractions in [0, 1]: roll+pitch inside (success), yaw inside, all three inside."""
    tol = math.radians(tol_deg)
    inside = np.abs(x_final_rad) <= tol
    n = max(1, x_final_rad.shape[0])
    return {
        "success": float(np.count_nonzero(inside[:, 0] & inside[:, 1])) / n,
        "yaw_within_tol": float(np.count_nonzero(inside[:, 2])) / n,
        "all_axes": float(np.count_nonzero(inside.all(axis=1))) / n,
    }


# ------------------------------------------------------------ monte carlo ---
@dataclass
class MonteCarloResult:
    """Per law: final attitudes (N, 3), wall time, success fractions."""

    throws: Throws
    duration_s: float
    substeps: int
    workers: int
    x_final_rad: dict[str, Arr]
    wall_s: dict[str, float]
    summary: dict[str, dict[str, float]]


def _fly_chunk(args: tuple[Config, str, Throws, float, int]) -> Arr:
    cfg, law, throws, duration_s, substeps = args
    return simulate_batch(cfg, law, throws, duration_s=duration_s, substeps=substeps).x_final_rad


def run_monte_carlo(cfg: Config, laws: Sequence[str], n: int = 10_000, *, seed: int = 0,
                    duration_s: float = 1.0, substeps: int = 10, workers: int = 2,
                    chunk: int = 2500) -> MonteCarloResult:
    """Fly the same N seeded throws under each law; time each law (wall clock, all workers)."""
    if workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, found {workers}")
    if chunk < 1:
        raise ValueError(f"chunk: expected an integer >= 1, found {chunk}")
    throws = sample_throws(n, seed)
    parts = [throws.subset(slice(i, min(n, i + chunk))) for i in range(0, n, chunk)]
    finals: dict[str, Arr] = {}
    wall: dict[str, float] = {}
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) \
        if workers > 1 and len(parts) > 1 else None
    try:
        for law in laws:
            t0 = time.perf_counter()
            jobs = [(cfg, law, p, duration_s, substeps) for p in parts]
            outs = list(pool.map(_fly_chunk, jobs)) if pool is not None else [_fly_chunk(j) for j in jobs]
            wall[law] = time.perf_counter() - t0
            finals[law] = np.concatenate(outs, axis=0)
    finally:
        if pool is not None:
            pool.shutdown()
    summ = {law: success_summary(x) for law, x in finals.items()}
    return MonteCarloResult(throws, duration_s, substeps, workers if pool is not None else 1, finals, wall,
                            summ)


def plot_success_map(res: MonteCarloResult, path: str, bins: int = 18) -> None:
    """PNG: per law, success fraction binned over initial roll (x) and pitch (y), in degrees,
    with every failed throw marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    laws = list(res.x_final_rad)
    cols = min(3, max(1, len(laws)))
    rows = math.ceil(len(laws) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols + 1.0, 4.0 * rows), squeeze=False,
                             layout="constrained")
    r0 = np.degrees(res.throws.x0_rad[:, 0])
    p0 = np.degrees(res.throws.x0_rad[:, 1])
    edges = np.linspace(-MAX_ANGLE_DEG, MAX_ANGLE_DEG, bins + 1)
    total, _, _ = np.histogram2d(r0, p0, bins=(edges, edges))
    im = None
    for ax, law in zip(axes.flat, laws, strict=False):
        ok = success_mask(res.x_final_rad[law])
        good, _, _ = np.histogram2d(r0[ok], p0[ok], bins=(edges, edges))
        frac = np.divide(good, total, out=np.full_like(good, np.nan), where=total > 0)
        im = ax.imshow(frac.T, origin="lower", extent=(edges[0], edges[-1], edges[0], edges[-1]),
                       vmin=0.0, vmax=1.0, cmap="viridis", aspect="equal")
        fail = ~ok
        if np.any(fail):  # every failed throw as a dot: the map alone hides a 0.5 % failure rate
            ax.scatter(r0[fail], p0[fail], s=6, c="red", marker="x", linewidths=0.8, label="failed throw")
            ax.legend(loc="upper right", fontsize=7, framealpha=0.7)
        n_fail = int(np.count_nonzero(fail))
        ax.set_title(f"{law}: success {res.summary[law]['success']:.2%} ({n_fail} failed)")
        ax.set_xlabel("initial roll (deg)")
        ax.set_ylabel("initial pitch (deg)")
    for ax in list(axes.flat)[len(laws):]:
        ax.axis("off")
    if im is not None:
        fig.colorbar(im, ax=axes.ravel().tolist(), label=f"P(|roll|,|pitch| <= {SUCCESS_TOL_DEG:g} deg at "
                                                          f"t = {res.duration_s:g} s)")
    fig.suptitle(f"Monte Carlo, {res.throws.n} throws: rates ±{MAX_RATE_RAD_S:g} rad/s, yaw ±"
                 f"{MAX_ANGLE_DEG:g}°, inertia ±{INERTIA_FRAC:.0%}")
    fig.savefig(path, dpi=110)
    plt.close(fig)
