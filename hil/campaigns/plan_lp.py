"""The oracle's planner: a linear program over the hub (and steering) torques of one throw.

Model (the planner's own, not the plant's code): the rigid body's roll/pitch/yaw rates Ω, its
roll and pitch Euler angles φ, θ and the hub pairs' wheel spins, at fixed steering angles, true
inertia J1 and wheel spin inertia J_s. Pair j (hubs j and j+2, cross-symmetric: a_{j+2} = −a_j)
turns with the pair torque t_j (τ_j = t_j, τ_{j+2} = −t_j) and spins w_j = −w_{j+2}::

    J1 Ω̇ = −Ω × (J1 Ω + h_w) + 2 Σ_j t_j a_j + τ_z ẑ,   h_w = −2 J_s Σ_j w_j a_j,   J_s ẇ_j = t_j
    φ̇ = p + (q sin φ + r cos φ) tan θ,   θ̇ = q cos φ − r sin φ

(a_j the hub's Jacobian column, :func:`axles`, so [τx, τy] = A [t1, t2] with A = 2 [a1 a2]; τ_z the
steering joints' yaw torque). State z = (φ, θ, p, q, r, w_1, w_2), input u = (t_1, t_2, τ_z),
zero-order hold over N intervals h_k.

Linearised along a nominal trajectory (z̄_k, ū_k) — the model flown from the current state with
a guess of the inputs — the states are affine in the inputs, z_k = z̄_k + S_k (u − ū), with
S_k from the finite-difference Jacobians of one RK4 step per interval (:func:`linearise`). The
linear program (:func:`solve_plan`) then asks for inputs with

- |t_j| ≤ τ_hub, |τ_z| ≤ τ_z,max;
- the torque–speed curve at the end of every interval (a wheel's |ω| grows while it motors, so
  the end is where the curve binds), on the hub's speed relative to the body ω_j = w_j + a_j·Ω
  (hub j+2 mirrors it; the curve is convex, so it is exact as two linear constraints):
  t_j ≤ τ_hub (1 − ω_j/ω_lim) and −t_j ≤ τ_hub (1 + ω_j/ω_lim) — beyond ω_lim no motoring torque,
  which is also the wheels' momentum bound |J_s ω_j| ≤ J_s ω_lim;

minimising the worst |φ_N|, |θ_N| at impact plus ε Σ_k (h_k/T) max(|φ_k|, |θ_k|), which prefers
the plans that reach the band early and stay there. With ``rest`` the terminal rates count in
the worst value too, scaled by ``rate_weight_s`` (a rest-to-rest target: the tests' one-axis
minimum time), and with ``hold_from`` = k_r < N at every node k_r..N (level and at rest from t_{k_r}
on, held to impact: the certificate's T-agnostic ``rest`` mode)::

    s ≥ max_{k ≥ k_r} max(|φ_k|, |θ_k|, w |p_k|, w |q_k|),   w = rate_weight_s

so s ≤ band means the angles within the band and the rates within band / w over [t_{k_r}, T].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

N_Z = 7                     # φ, θ, p, q, r, w1, w2 (pair spins)
N_U = 3                     # t1, t2 (pair torques), τz
IX_PHI, IX_THETA, IX_P, IX_Q, IX_R, IX_W = 0, 1, 2, 3, 4, 5
EARLY_WEIGHT = 0.05         # ε: weight of the whole flight's tilt against the tilt at impact
_FD_Z = 1e-6                # finite-difference steps: state (rad, rad/s), input (N·m)
_FD_U = 1e-4


def axles(delta1_rad: float, delta2_rad: float) -> np.ndarray:
    """(2, 2) x, y of the Jacobian columns of hubs 1 and 2: a1 = (sin δ1, −cos δ1),
    a2 = (−sin δ2, cos δ2) (hubs 3, 4: a3 = −a1, a4 = −a2)."""
    s1, c1, s2, c2 = math.sin(delta1_rad), math.cos(delta1_rad), math.sin(delta2_rad), math.cos(delta2_rad)
    return np.array([[s1, -c1], [-s2, c2]])


@dataclass(frozen=True)
class PlanModel:
    """The constants of the planner's model and limits (true inertia)."""

    j1_kgm2: tuple[float, float, float]
    j_spin_kgm2: float
    axles: np.ndarray                  # (2, 2): a1, a2
    hub_torque_nm: float
    yaw_torque_nm: float               # |τz| bound (0: no steering torque)
    wheel_speed_limit_rad_s: float

    def speed_rows(self) -> np.ndarray:
        """(2, N_Z) rows c_j with ω_j = c_j · z (hub j's speed relative to the body; hub j+2: −ω_j)."""
        c = np.zeros((2, N_Z))
        for i in range(2):
            c[i, IX_W + i] = 1.0
            c[i, IX_P] = self.axles[i, 0]
            c[i, IX_Q] = self.axles[i, 1]
        return c


def deriv(z: np.ndarray, u: np.ndarray, m: PlanModel) -> np.ndarray:
    """ż of the module docstring's model, for a batch: z (B, N_Z), u (B, N_U) → (B, N_Z)."""
    jx, jy, jz = m.j1_kgm2
    js = m.j_spin_kgm2
    ax, ay = m.axles[:, 0], m.axles[:, 1]
    phi, theta, p, q, r = z[:, 0], z[:, 1], z[:, 2], z[:, 3], z[:, 4]
    w = z[:, IX_W:IX_W + 2]
    tau = u[:, 0:2]
    hx = -2.0 * js * (w @ ax)
    hy = -2.0 * js * (w @ ay)
    big_hx, big_hy, big_hz = jx * p + hx, jy * q + hy, jz * r
    out = np.empty_like(z)
    sp, cp = np.sin(phi), np.cos(phi)
    ct = np.cos(theta)
    ct = np.where(np.abs(ct) > 1e-6, ct, np.copysign(1e-6, ct))
    a = q * sp + r * cp
    out[:, 0] = p + a * np.sin(theta) / ct
    out[:, 1] = q * cp - r * sp
    out[:, 2] = (-(q * big_hz - r * big_hy) + 2.0 * (tau @ ax)) / jx
    out[:, 3] = (-(r * big_hx - p * big_hz) + 2.0 * (tau @ ay)) / jy
    out[:, 4] = (-(p * big_hy - q * big_hx) + u[:, 2]) / jz
    out[:, IX_W:IX_W + 2] = tau / js
    return out


def rk4(z: np.ndarray, u: np.ndarray, h: float, m: PlanModel, substeps: int) -> np.ndarray:
    """The model over h with u held: ``substeps`` classical RK4 steps (batched)."""
    dt = h / substeps
    for _ in range(substeps):
        k1 = deriv(z, u, m)
        k2 = deriv(z + 0.5 * dt * k1, u, m)
        k3 = deriv(z + 0.5 * dt * k2, u, m)
        k4 = deriv(z + dt * k3, u, m)
        z = z + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return z


@dataclass(frozen=True)
class Linearised:
    """z_k ≈ zbar[k] + S[k] (u − ubar) for k = 0..N (S[0] = 0: the start is the measured state)."""

    zbar: np.ndarray       # (N+1, N_Z)
    ubar: np.ndarray       # (N, N_U)
    sens: np.ndarray       # (N+1, N_Z, N·N_U)
    h_s: np.ndarray        # (N,)


def linearise(z0: Sequence[float], ubar: np.ndarray, h_s: np.ndarray, m: PlanModel,
              step_s: float = 0.04) -> Linearised:
    """Fly the model from z0 with ``ubar`` and take A_k = ∂z_{k+1}/∂z_k, B_k = ∂z_{k+1}/∂u_k by
    forward differences (one batch of 1 + N_Z + N_U states per interval; RK4 steps of at most
    ``step_s``); S_{k+1} = A_k S_k + B_k E_k."""
    n = len(h_s)
    nu = n * N_U
    zbar = np.empty((n + 1, N_Z))
    zbar[0] = z0
    sens = np.zeros((n + 1, N_Z, nu))
    eye_z = np.eye(N_Z) * _FD_Z
    eye_u = np.eye(N_U) * _FD_U
    for k in range(n):
        zb = np.vstack([zbar[k], zbar[k] + eye_z, np.repeat(zbar[k][None, :], N_U, axis=0)])
        ub = np.vstack([np.repeat(ubar[k][None, :], 1 + N_Z, axis=0), ubar[k] + eye_u])
        out = rk4(zb, ub, float(h_s[k]), m, max(1, math.ceil(float(h_s[k]) / step_s - 1e-9)))
        zbar[k + 1] = out[0]
        a_k = ((out[1:1 + N_Z] - out[0]) / _FD_Z).T          # (N_Z, N_Z): column j = ∂z'/∂z_j
        b_k = ((out[1 + N_Z:] - out[0]) / _FD_U).T           # (N_Z, N_U)
        sens[k + 1] = a_k @ sens[k]
        sens[k + 1][:, k * N_U:(k + 1) * N_U] += b_k
    return Linearised(zbar, ubar.copy(), sens, np.asarray(h_s, dtype=float))


@dataclass(frozen=True)
class Plan:
    """One solution: inputs per interval, predicted states (linear prediction), worst tilt at the end."""

    ok: bool
    u: np.ndarray          # (N, N_U)
    z: np.ndarray          # (N+1, N_Z) linear prediction
    tilt_end_rad: float    # the LP's worst |φ_N|, |θ_N| (with ``rest``: also the terminal rates)
    status: str


def solve_plan(lin: Linearised, m: PlanModel, *, rest: bool = False,
               early_weight: float = EARLY_WEIGHT, angle_idx: Sequence[int] = (IX_PHI, IX_THETA),
               rate_idx: Sequence[int] = (IX_P, IX_Q), rate_weight_s: float = 1.0,
               hold_from: int | None = None) -> Plan:
    """The linear program of the module docstring (scipy.optimize.linprog, HiGHS).

    Variables x = [u (N·N_U), s, e_1..e_{N−1}]; minimise s + ε Σ_k (h_{k−1}/T) e_k with
    s ≥ ±(angle at N), e_k ≥ ±(angle at k), the input box and the torque–speed curve; with
    ``rest`` also s ≥ ±w (rate at k) and s ≥ ±(angle at k) for k ≥ ``hold_from`` (default N)."""
    from scipy.optimize import linprog  # type: ignore[import-untyped, unused-ignore]

    n = len(lin.h_s)
    nu = n * N_U
    nv = nu + n              # u, s, e_1..e_{N-1}
    ub_flat = lin.ubar.reshape(-1)
    rows: list[np.ndarray] = []
    rhs: list[np.ndarray] = []

    def affine(k: int, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """c · z_k = const + coeff · u, for rows c (R, N_Z)."""
        coeff = c @ lin.sens[k]
        const = c @ lin.zbar[k] - coeff @ ub_flat
        return const, coeff

    # tilt at the nodes: ±angle_k − e_k ≤ 0 (k < N), ±angle_N − s ≤ 0
    sel = np.zeros((len(angle_idx) + (len(rate_idx) if rest else 0), N_Z))
    for j, ix in enumerate(angle_idx):
        sel[j, ix] = 1.0
    if rest:
        for j, ix in enumerate(rate_idx):
            sel[len(angle_idx) + j, ix] = rate_weight_s
    k_hold = n if hold_from is None or not rest else max(1, min(n, hold_from))

    def bound_rows(k: int, c: np.ndarray, col: int) -> None:
        const, coeff = affine(k, c)
        for sign in (1.0, -1.0):
            block = np.zeros((coeff.shape[0], nv))
            block[:, :nu] = sign * coeff
            block[:, col] = -1.0
            rows.append(block)
            rhs.append(-sign * const)

    for k in range(1, n + 1):
        if k < n:
            bound_rows(k, sel[:len(angle_idx)], nu + k)
        if k >= k_hold:
            bound_rows(k, sel, nu)
    # torque–speed curve at the end of each interval, per pair: ±(t_j + g ω_j) ≤ τ_hub
    if m.wheel_speed_limit_rad_s > 0.0:
        g = m.hub_torque_nm / m.wheel_speed_limit_rad_s
        c = m.speed_rows()
        coeff = np.einsum("ri,kij->krj", c, lin.sens[1:])            # (N, 2, nu)
        const = lin.zbar[1:] @ c.T - coeff @ ub_flat                 # (N, 2)
        for sign in (1.0, -1.0):
            block = np.zeros((n, 2, nv))
            block[:, :, :nu] = sign * g * coeff
            for k in range(n):
                block[k, 0, k * N_U] += sign
                block[k, 1, k * N_U + 1] += sign
            rows.append(block.reshape(2 * n, nv))
            rhs.append((m.hub_torque_nm - sign * g * const).reshape(-1))
    a_ub = np.vstack(rows)
    b_ub = np.concatenate(rhs)
    cost = np.zeros(nv)
    cost[nu] = 1.0
    total = float(np.sum(lin.h_s))
    if early_weight > 0.0 and total > 0.0:
        cost[nu + 1:] = early_weight * lin.h_s[:n - 1] / total
    box: list[tuple[float, float | None]] = [(-m.hub_torque_nm, m.hub_torque_nm)] * 2
    box.append((-m.yaw_torque_nm, m.yaw_torque_nm))
    bounds = box * n + [(0.0, None)] * n
    # presolve off: on these small dense programs it costs more than it saves (~4 ms vs ~7 ms)
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs", options={"presolve": False})
    if res.status != 0 or res.x is None:
        return Plan(False, lin.ubar.copy(), lin.zbar.copy(), math.inf, str(res.message))
    u = np.asarray(res.x[:nu]).reshape(n, N_U)
    du = u.reshape(-1) - ub_flat
    z = lin.zbar + np.einsum("kij,j->ki", lin.sens, du)
    return Plan(True, u, z, float(res.x[nu]), "optimal")


def rollout(z0: Sequence[float], u: np.ndarray, h_s: np.ndarray, m: PlanModel, step_s: float = 0.04
            ) -> np.ndarray:
    """(N+1, N_Z) states of the (nonlinear) model flown from z0 with the held inputs u."""
    z = np.empty((len(h_s) + 1, N_Z))
    z[0] = z0
    for k, h in enumerate(h_s):
        n = max(1, math.ceil(float(h) / step_s - 1e-9))
        z[k + 1] = rk4(z[k][None, :], u[k][None, :], float(h), m, n)[0]
    return z


def feedback_nominal(z0: Sequence[float], h_s: np.ndarray, m: PlanModel, *, step_s: float = 0.005,
                     k1: float = 8.0, k2: float = 25.0, accel_fraction: float = 0.7) -> np.ndarray:
    """Inputs per interval (N, N_U) of a saturated feedback flown on the model, a nominal to linearise
    along that already heads for upright (a coasting one tumbles away at large tilt and yaw rate).

    Per roll/pitch Euler angle e: rate command ė* = −sign(e) min(k1 |e|, sqrt(2 f a_max |e|)),
    acceleration k2 (ė* − ė), body torque J1 ⊙ that, pair torques A⁻¹ τ scaled into |t_j| ≤ τ_hub;
    each interval's input is the mean of the feedback's over it."""
    a_mat = 2.0 * m.axles.T                              # [τx, τy] = A [t1, t2]
    a_inv = np.linalg.inv(a_mat)
    j_xy = np.array(m.j1_kgm2[:2])
    a_max = m.hub_torque_nm * np.abs(a_mat).sum(axis=1) / j_xy
    z = np.asarray(z0, dtype=float)[None, :].copy()
    out = np.zeros((len(h_s), N_U))
    for k, h in enumerate(h_s):
        n = max(1, round(float(h) / step_s))
        dt = float(h) / n
        acc = np.zeros(N_U)
        for _ in range(n):
            e = z[0, 0:2]
            e_dot = deriv(z, np.zeros((1, N_U)), m)[0, 0:2]
            mag = np.abs(e)
            rate_cmd = -np.sign(e) * np.minimum(k1 * mag, np.sqrt(2.0 * accel_fraction * a_max * mag))
            tau = j_xy * k2 * (rate_cmd - e_dot)
            t = a_inv @ tau
            peak = float(np.max(np.abs(t)))
            if peak > m.hub_torque_nm:
                t *= m.hub_torque_nm / peak
            u = np.array([t[0], t[1], 0.0])
            acc += u
            z = rk4(z, u[None, :], dt, m, 1)
        out[k] = acc / n
    return out


__all__ = ["EARLY_WEIGHT", "IX_P", "IX_PHI", "IX_Q", "IX_R", "IX_THETA", "IX_W", "N_U", "N_Z", "Linearised",
           "Plan", "PlanModel", "axles", "deriv", "feedback_nominal", "linearise", "rk4", "rollout",
           "solve_plan"]
