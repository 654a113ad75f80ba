"""The simulated AGRO: the paper's rigid-body model plus what a real robot adds.

Every addition is a switch in :class:`RobotFeatures`; with all of them off
(``dynamics="paper"``) the body obeys exactly the paper's model used by ``agro sim``
(docs/design.md §3, :mod:`hil.robot.plant`)::

    ẋ = Ω,   J1_i Ω̇_i = J2_i (product of the other two rates) + u_i,   u = J_τ(δ) [τ1, τ2, τδ]

Actuators (index 0..3 hub motors 1..4, 4..7 steering joints 1..4). ``tau_cmd_nm`` is the
torque each driver is commanded (output side). Conventions: hub *i* pushes the body with
τ_i a_i and its wheel with τ_i s_i, s_i = −a_i, where the a_i are the Jacobian columns of
docs/design.md §4 per wheel: a1 = (sin δ1, −cos δ1, 0), a2 = (−sin δ2, cos δ2, 0), a3 = −a1, a4 = −a2
(modules 3, 4 sit cross-symmetric to 1, 2 with δ3 = δ1, δ4 = δ2). Each steering joint pushes
the body with +τδ_m ẑ and its wheel module with −τδ_m ẑ.

Additions (all internal torques come in action/reaction pairs, so the total angular
momentum H = I(δ) Ω + h_w + J_m Σ δ̇_m ẑ is conserved without external torque):

- ``wheel_momentum``: wheel spin states ω_abs,i (inertial spin rate about s_i, spin inertia
  J_s = J_W[1]); J_s ω̇_abs,i = τ_i; h_w = Σ J_s ω_abs,i s_i. The body feels −Ω × h_w and, when
  the modules steer, −Σ J_s ω_abs,i ṡ_i. The motor sees the relative speed ω_i = ω_abs,i − s_i·Ω.
- ``dynamics = "rigid"``: Euler's equations for the body, −Ω × (I Ω) with I = diag(J1(δ)),
  and Euler-angle kinematics (φ̇ = p + (q sin φ + r cos φ) tan θ, …) instead of the paper's
  J2 coupling and ẋ = Ω.
- ``speed_limit``: hub torque–speed curve, linear to zero at ``wheel_speed_limit_rad_s``
  while motoring (τ_i ω_i > 0): |τ| ≤ τ_max (1 − |ω_i|/ω_lim)⁺; braking keeps τ_max.
- ``lag_s`` > 0: first-order current/torque lag per actuator, τ̇_a = (τ_cmd − τ_a)/T, in the
  integrated state (step response τ_a = τ_cmd (1 − e^{−t/T})).
- ``steering_dynamics``: module angles δ_m are states; J_m (Ω̇z + δ̈_m) = −τδ_m + τ_stop,m,
  the body yaw equation loses the 4 J_m the modules carry, joint limits are stiff
  spring–dampers at [steer_min_deg, steer_max_deg]. J1 and the a_i follow δ (ẋ of J1 → the
  İΩ term). The firmware sees δ through the steering encoders. With steering dynamics off
  (δ fixed, the paper's assumption) the 4 τδ yaw torque acts on the body with no reacting
  module, exactly as in the paper, so only then is H not conserved.
- Throw: held (1 g) until ``release_s``, free fall from ``height_m`` with upward speed
  ``vz0_m_s`` (specific force 0), ground impact when the height reaches 0: a constant
  deceleration pulse of ``impact_s`` (specific force g + v_impact/impact_s), then at rest.
  On impact the body rotation stops (inelastic contact); "upright" is judged at impact.

Specific force (what an accelerometer reads) is given in the body FRD frame (x forward,
y right, z down) like MAVLink's HIGHRES_IMU: at rest level it is (0, 0, −g).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from firmware_py.config import RobotParams
from firmware_py.model import AxisModel, body_torque, j2_kgm2

G_M_S2 = 9.80665
N_ACT = 8
_NO_ACC = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RobotFeatures:
    """Which real-robot effects the simulated robot has (all off = the paper's model)."""

    dynamics: str = "paper"            # "paper" (J2 coupling, ẋ = Ω) | "rigid" (Euler equations)
    wheel_momentum: bool = False
    speed_limit: bool = False
    wheel_speed_limit_rad_s: float = 0.0   # 0: take robot.wheel_speed_limit_rad_s
    lag_s: float = 0.0
    steering_dynamics: bool = False
    module_inertia_kgm2: float = 0.02      # one wheel module about its steering axis
    stop_stiffness_nm_rad: float = 2000.0
    stop_damping_nm_s_rad: float = 10.0
    inertia_scale: float = 1.0             # true inertia / the firmware's configured inertia
    substeps: int = 10

    @property
    def is_paper(self) -> bool:
        return (self.dynamics == "paper" and not self.wheel_momentum and not self.speed_limit
                and self.lag_s == 0.0 and not self.steering_dynamics)


@dataclass(frozen=True)
class Throw:
    """Vertical motion of the throw (independent of the attitude)."""

    release_s: float = 0.05
    height_m: float = 0.85
    vz0_m_s: float = 0.0
    impact_s: float = 0.03

    @property
    def flight_s(self) -> float:
        """Time from release to ground contact: h + v t − g t²/2 = 0."""
        v, h = self.vz0_m_s, self.height_m
        return (v + math.sqrt(v * v + 2.0 * G_M_S2 * h)) / G_M_S2

    @property
    def impact_time_s(self) -> float:
        return self.release_s + self.flight_s

    @property
    def impact_speed_m_s(self) -> float:
        return math.sqrt(self.vz0_m_s ** 2 + 2.0 * G_M_S2 * self.height_m)

    def vertical_specific_force(self, t_s: float) -> float:
        """Upward specific force (m/s²) at time t: g held, 0 in flight, the impact pulse, g at rest."""
        if t_s < self.release_s:
            return G_M_S2
        t_imp = self.impact_time_s
        if t_s < t_imp:
            return 0.0
        if t_s < t_imp + self.impact_s:
            return G_M_S2 + self.impact_speed_m_s / self.impact_s
        return G_M_S2


def hub_torque_available(tau_nm: float, speed_rad_s: float, tau_max_nm: float, limit_rad_s: float) -> float:
    """Torque–speed limit: while motoring (τ ω > 0) |τ| ≤ τ_max · max(0, 1 − |ω|/ω_lim)."""
    if tau_nm * speed_rad_s <= 0.0:
        return tau_nm
    cap = tau_max_nm * (1.0 - abs(speed_rad_s) / limit_rad_s)
    if cap <= 0.0:
        return 0.0
    if tau_nm > cap:
        return cap
    if tau_nm < -cap:
        return -cap
    return tau_nm


# State layout of the general model.
IX_ATT, IX_RATE, IX_WHEEL, IX_DELTA, IX_DDELTA, IX_TAU = 0, 3, 6, 10, 14, 18
N_STATE = 26


class SimRobot:
    """One simulated robot: integrate with :meth:`advance`, read sensor truth from properties."""

    def __init__(self, p: RobotParams, features: RobotFeatures, throw: Throw,
                 x0_rad: Sequence[float], rates0_rad_s: Sequence[float], *, fast_path: bool = True) -> None:
        """``fast_path``: with every effect off, integrate with :func:`rk4_period_scalar` (bit-identical
        to :func:`hil.robot.plant.rk4_period`, the code of ``agro sim``); False forces the general model
        (tests compare the two)."""
        f = features
        if f.dynamics not in ("paper", "rigid"):
            raise ValueError(f"dynamics: expected 'paper' or 'rigid', found {f.dynamics!r}")
        if f.substeps < 1:
            raise ValueError(f"substeps: expected an integer >= 1, found {f.substeps}")
        self.p = p
        self.f = features
        self.fast = fast_path and features.is_paper
        self.throw = throw
        scale = f.inertia_scale
        true_p = p
        if scale != 1.0:
            from dataclasses import replace

            true_p = replace(p, J_B_kgm2=tuple(v * scale for v in p.J_B_kgm2),
                             J_W_kgm2=tuple(v * scale for v in p.J_W_kgm2),
                             J_mW_kgm2=tuple(v * scale for v in p.J_mW_kgm2))
        self.true_p = true_p
        self.model = AxisModel.nominal(true_p)        # used by the paper fast path
        self._j2 = j2_kgm2(true_p)
        self.j_spin = true_p.J_W_kgm2[1]
        self.j_module = f.module_inertia_kgm2 * scale
        if f.steering_dynamics and true_p.J_B_kgm2[2] - 4.0 * self.j_module <= 0.0:
            raise ValueError(f"module_inertia_kgm2: expected < J_Bzz/4 = {true_p.J_B_kgm2[2] / 4:g}, "
                             f"found {f.module_inertia_kgm2}")
        self.tau_max_hub = p.hub_torque_limit_nm
        self.omega_lim = f.wheel_speed_limit_rad_s or p.wheel_speed_limit_rad_s
        self.steer_lo = math.radians(p.steer_min_deg)
        self.steer_hi = math.radians(p.steer_max_deg)
        d1, d2 = math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])
        s = [0.0] * N_STATE
        s[0:3] = [float(v) for v in x0_rad]
        s[3:6] = [float(v) for v in rates0_rad_s]
        s[IX_DELTA:IX_DELTA + 4] = [d1, d2, d1, d2]
        self.state = s
        self.tau_cmd_nm = [0.0] * N_ACT
        self.wheel_angle_rad = [0.0] * 4      # relative wheel angle (encoder position of the hubs)
        self.t_s = 0.0
        self.steps = 0
        self.landed = False
        self.attitude_at_impact_rad: tuple[float, float, float] | None = None
        self._geo_delta: list[float] | None = None    # _geometry cache key
        # _rk4_fixed: entries with a non-zero derivative (attitude, rates, wheels, lagged torques)
        dyn = list(range(IX_DELTA)) + (list(range(IX_TAU, N_STATE)) if f.lag_s > 0.0 else [])
        self._dyn_idx = tuple(dyn)
        self._const_idx = tuple(i for i in range(N_STATE) if i not in dyn)
        self._geo: tuple[list[tuple[float, float]], tuple[float, float, float]] = ([], (0.0, 0.0, 0.0))

    # ------------------------------------------------------------ sensor truth ---
    @property
    def attitude_rad(self) -> list[float]:
        return self.state[0:3]

    @property
    def rates_rad_s(self) -> list[float]:
        return self.state[3:6]

    @property
    def delta_rad(self) -> list[float]:
        """Steering angles of modules 1..4."""
        return self.state[IX_DELTA:IX_DELTA + 4]

    @property
    def steer_rate_rad_s(self) -> list[float]:
        return self.state[IX_DDELTA:IX_DDELTA + 4]

    def wheel_speed_rad_s(self) -> list[float]:
        """Wheel speed relative to the body (what the hub encoder measures), ω_abs,i − s_i·Ω."""
        s = self.state
        wx, wy = s[3], s[4]
        axles = self._geometry(s[IX_DELTA:IX_DELTA + 4])[0]
        out = []
        for i in range(4):
            ax, ay = axles[i]
            # s_i = −a_i
            out.append(s[IX_WHEEL + i] + (ax * wx + ay * wy))
        return out

    def delivered_torque_nm(self) -> list[float]:
        """Torque the actuators deliver now (after lag and the torque–speed limit)."""
        s = self.state
        tau = list(s[IX_TAU:IX_TAU + N_ACT]) if self.f.lag_s > 0.0 else list(self.tau_cmd_nm)
        if self.f.speed_limit:
            ws = self.wheel_speed_rad_s()
            for i in range(4):
                tau[i] = hub_torque_available(tau[i], ws[i], self.tau_max_hub, self.omega_lim)
        return tau

    def body_torque_nm(self) -> list[float]:
        """Body torque the actuators produce now (forward Jacobian at the current δ)."""
        tau = self.delivered_torque_nm()
        d = self.delta_rad
        return body_torque(0.5 * (d[0] + d[2]), 0.5 * (d[1] + d[3]), tau)

    def specific_force_frd_m_s2(self, t_s: float) -> tuple[float, float, float]:
        """Accelerometer truth in body FRD: F (sin θ, −sin φ cos θ, −cos φ cos θ), F upward."""
        big_f = self.throw.vertical_specific_force(t_s)
        phi, theta = self.state[0], self.state[1]
        ct = math.cos(theta)
        return (big_f * math.sin(theta), -big_f * math.sin(phi) * ct, -big_f * math.cos(phi) * ct)

    def angular_momentum(self) -> list[float]:
        """Total angular momentum in body axes: I(δ) Ω + h_w + J_m Σ δ̇_m ẑ."""
        s = self.state
        j1 = self._j1(s)
        h = [j1[0] * s[3], j1[1] * s[4], j1[2] * s[5]]
        if self.f.wheel_momentum:
            for i in range(4):
                ax, ay = _axle(i, s[IX_DELTA + i])
                h[0] -= self.j_spin * s[IX_WHEEL + i] * ax
                h[1] -= self.j_spin * s[IX_WHEEL + i] * ay
        if self.f.steering_dynamics:
            h[2] += self.j_module * (s[14] + s[15] + s[16] + s[17])
        return h

    # -------------------------------------------------------------- integration ---
    def set_wheel_speed(self, i: int, rel_rad_s: float) -> None:
        """Set hub i's relative wheel speed (test set-up)."""
        s = self.state
        ax, ay = _axle(i, s[IX_DELTA + i])
        s[IX_WHEEL + i] = rel_rad_s - (ax * s[3] + ay * s[4])

    def advance(self, dt_s: float) -> None:
        """Integrate over dt with the commanded torques held (RK4, ``substeps`` per 1 ms)."""
        t_imp = self.throw.impact_time_s
        if not self.landed and self.t_s + dt_s >= t_imp - 1e-12:
            # Integrate up to the impact, then stop the body (inelastic ground contact).
            head = max(0.0, t_imp - self.t_s)
            if head > 0.0:
                self._integrate(head)
            self.landed = True
            self.attitude_at_impact_rad = (self.state[0], self.state[1], self.state[2])
            self._integrate(dt_s - head)
        else:
            self._integrate(dt_s)
        self.steps += 1
        self.t_s += dt_s

    def _integrate(self, dt_s: float) -> None:
        if dt_s <= 0.0:
            return
        n = max(1, round(self.f.substeps * dt_s / 1e-3))
        if self.landed:
            # On the ground: the body does not turn (inelastic contact); wheels and lags go on.
            for i in range(3, 6):
                self.state[i] = 0.0
            att = self.state[0:3]
        if self.fast and not self.landed:
            u = self.body_torque_nm()
            m = self.model
            s = self.state
            s[0:6] = rk4_period_scalar(s, u, _NO_ACC, m.coriolis, m.inv_j1, dt_s, n)
            # The paper has no wheel dynamics; track the spin the torques would give (J_s ω̇ = τ).
            tau = self.tau_cmd_nm
            for i in range(4):
                s[IX_WHEEL + i] += tau[i] / self.j_spin * dt_s
            ws = self.wheel_speed_rad_s()
            for i in range(4):
                self.wheel_angle_rad[i] += ws[i] * dt_s
            return
        h = dt_s / n
        if not self.f.steering_dynamics and self._constants_unsigned():
            self._rk4_fixed_steps(h, n)
        else:
            for _ in range(n):
                self._rk4(h)
        if self.landed:
            self.state[0:3] = att
            for i in range(3, 6):
                self.state[i] = 0.0
        ws = self.wheel_speed_rad_s()
        for i in range(4):
            self.wheel_angle_rad[i] += ws[i] * dt_s

    def _rk4(self, h: float) -> None:
        y = self.state
        d = self._deriv if self.f.steering_dynamics else self._deriv_fixed
        half = 0.5 * h              # (0.5 · h) · k: the same product as 0.5 * h * k
        k1 = d(y)
        k2 = d([a + half * b for a, b in zip(y, k1, strict=True)])
        k3 = d([a + half * b for a, b in zip(y, k2, strict=True)])
        k4 = d([a + h * b for a, b in zip(y, k3, strict=True)])
        sixth = h / 6.0
        self.state = [a + sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                      for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True)]

    def _constants_unsigned(self) -> bool:
        """No state entry :meth:`_rk4_fixed` holds constant is −0.0 (where the full update y + h·0
        would turn it into +0.0, so skipping it would not be bit-identical)."""
        s = self.state
        for i in self._const_idx:
            v = s[i]
            if v == 0.0 and math.copysign(1.0, v) < 0.0:
                return False
        return True

    def _rk4_fixed(self, h: float) -> None:
        """:meth:`_rk4` with steering dynamics off: the entries whose derivative is identically 0
        (δ, δ̇, and the actuator states without lag) are carried over instead of being updated by
        y + h·0; every other entry gets the same arithmetic as in :meth:`_rk4`."""
        y = self.state
        d = self._deriv_fixed
        dyn = self._dyn_idx
        half = 0.5 * h
        k1 = d(y)
        y2 = y.copy()
        for i in dyn:
            y2[i] = y[i] + half * k1[i]
        k2 = d(y2)
        y3 = y.copy()
        for i in dyn:
            y3[i] = y[i] + half * k2[i]
        k3 = d(y3)
        y4 = y.copy()
        for i in dyn:
            y4[i] = y[i] + h * k3[i]
        k4 = d(y4)
        sixth = h / 6.0
        out = y.copy()
        for i in dyn:
            out[i] = y[i] + sixth * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        self.state = out

    def _rk4_fixed_steps(self, h: float, n: int) -> None:
        """``n`` × :meth:`_rk4_fixed` (step ``h``) with the state in local floats: the derivative of
        :meth:`_deriv_fixed` unrolled into :func:`_deriv_fixed_flat`, the same operations in the same
        order (tests/test_hil_perf.py checks the two bit for bit), without the per-stage lists."""
        y = self.state
        axles, j1 = self._geometry(y[IX_DELTA:IX_DELTA + 4])
        f = self.f
        lag = f.lag_s > 0.0
        par = (axles[0][0], axles[0][1], axles[1][0], axles[1][1], axles[2][0], axles[2][1],
               axles[3][0], axles[3][1], j1[0], j1[1], j1[2], self.j_spin, f.lag_s, lag,
               f.speed_limit, self.tau_max_hub, self.omega_lim, f.wheel_momentum, f.dynamics == "paper",
               self._j2)
        cmd = tuple(self.tau_cmd_nm)
        d = _deriv_fixed_flat
        half = 0.5 * h
        sixth = h / 6.0
        # state: 0..9 attitude, rates, wheels; taus (lagged state, or carried unchanged)
        a0, a1, a2, w0, w1, w2, v0, v1, v2, v3 = y[0:10]
        t0, t1, t2, t3, t4, t5, t6, t7 = y[IX_TAU:IX_TAU + N_ACT]
        for _ in range(n):
            k = d(a0, a1, w0, w1, w2, v0, v1, v2, v3, t0, t1, t2, t3, t4, t5, t6, t7, cmd, par)
            (ka0, ka1, ka2, kw0, kw1, kw2, kv0, kv1, kv2, kv3, kt0, kt1, kt2, kt3, kt4, kt5, kt6, kt7) = k
            # The lagged torques' stage values t + c·k need no branch: without lag their derivative
            # is 0.0 and _deriv_fixed_flat ignores them (it takes the commands), so the result is the
            # same bit for bit as carrying them over.
            m = d(a0 + half * ka0, a1 + half * ka1, w0 + half * kw0, w1 + half * kw1, w2 + half * kw2,
                  v0 + half * kv0, v1 + half * kv1, v2 + half * kv2, v3 + half * kv3,
                  t0 + half * kt0, t1 + half * kt1, t2 + half * kt2, t3 + half * kt3,
                  t4 + half * kt4, t5 + half * kt5, t6 + half * kt6, t7 + half * kt7, cmd, par)
            (ma0, ma1, ma2, mw0, mw1, mw2, mv0, mv1, mv2, mv3, mt0, mt1, mt2, mt3, mt4, mt5, mt6, mt7) = m
            q = d(a0 + half * ma0, a1 + half * ma1, w0 + half * mw0, w1 + half * mw1, w2 + half * mw2,
                  v0 + half * mv0, v1 + half * mv1, v2 + half * mv2, v3 + half * mv3,
                  t0 + half * mt0, t1 + half * mt1, t2 + half * mt2, t3 + half * mt3,
                  t4 + half * mt4, t5 + half * mt5, t6 + half * mt6, t7 + half * mt7, cmd, par)
            (qa0, qa1, qa2, qw0, qw1, qw2, qv0, qv1, qv2, qv3, qt0, qt1, qt2, qt3, qt4, qt5, qt6, qt7) = q
            r = d(a0 + h * qa0, a1 + h * qa1, w0 + h * qw0, w1 + h * qw1, w2 + h * qw2,
                  v0 + h * qv0, v1 + h * qv1, v2 + h * qv2, v3 + h * qv3,
                  t0 + h * qt0, t1 + h * qt1, t2 + h * qt2, t3 + h * qt3,
                  t4 + h * qt4, t5 + h * qt5, t6 + h * qt6, t7 + h * qt7, cmd, par)
            (ra0, ra1, ra2, rw0, rw1, rw2, rv0, rv1, rv2, rv3, rt0, rt1, rt2, rt3, rt4, rt5, rt6, rt7) = r
            a0 = a0 + sixth * (ka0 + 2.0 * ma0 + 2.0 * qa0 + ra0)
            a1 = a1 + sixth * (ka1 + 2.0 * ma1 + 2.0 * qa1 + ra1)
            a2 = a2 + sixth * (ka2 + 2.0 * ma2 + 2.0 * qa2 + ra2)
            w0 = w0 + sixth * (kw0 + 2.0 * mw0 + 2.0 * qw0 + rw0)
            w1 = w1 + sixth * (kw1 + 2.0 * mw1 + 2.0 * qw1 + rw1)
            w2 = w2 + sixth * (kw2 + 2.0 * mw2 + 2.0 * qw2 + rw2)
            v0 = v0 + sixth * (kv0 + 2.0 * mv0 + 2.0 * qv0 + rv0)
            v1 = v1 + sixth * (kv1 + 2.0 * mv1 + 2.0 * qv1 + rv1)
            v2 = v2 + sixth * (kv2 + 2.0 * mv2 + 2.0 * qv2 + rv2)
            v3 = v3 + sixth * (kv3 + 2.0 * mv3 + 2.0 * qv3 + rv3)
            if lag:
                t0 = t0 + sixth * (kt0 + 2.0 * mt0 + 2.0 * qt0 + rt0)
                t1 = t1 + sixth * (kt1 + 2.0 * mt1 + 2.0 * qt1 + rt1)
                t2 = t2 + sixth * (kt2 + 2.0 * mt2 + 2.0 * qt2 + rt2)
                t3 = t3 + sixth * (kt3 + 2.0 * mt3 + 2.0 * qt3 + rt3)
                t4 = t4 + sixth * (kt4 + 2.0 * mt4 + 2.0 * qt4 + rt4)
                t5 = t5 + sixth * (kt5 + 2.0 * mt5 + 2.0 * qt5 + rt5)
                t6 = t6 + sixth * (kt6 + 2.0 * mt6 + 2.0 * qt6 + rt6)
                t7 = t7 + sixth * (kt7 + 2.0 * mt7 + 2.0 * qt7 + rt7)
        out = y.copy()
        out[0:10] = [a0, a1, a2, w0, w1, w2, v0, v1, v2, v3]
        if lag:
            out[IX_TAU:IX_TAU + N_ACT] = [t0, t1, t2, t3, t4, t5, t6, t7]
        self.state = out

    def _geometry(self, delta: list[float]) -> tuple[list[tuple[float, float]], tuple[float, float, float]]:
        """(hub axles a_i, J1) at the steering angles δ — cached while δ is unchanged (always, with
        steering dynamics off: then δ is a constant of the run and each RK4 stage reuses it)."""
        if delta != self._geo_delta:
            self._geo_delta = delta
            self._geo = ([_axle(i, delta[i]) for i in range(4)], self._j1_of(delta))
        return self._geo

    def _j1(self, s: Sequence[float]) -> tuple[float, float, float]:
        return self._j1_of(s[IX_DELTA:IX_DELTA + 4])

    def _j1_of(self, d: Sequence[float]) -> tuple[float, float, float]:
        # Paper J1 with δ1 → modules 1 and 3, δ2 → 2 and 4: 2 J_Wxx (cos δ1 + cos δ2) = J_Wxx Σ cos δ_m.
        jb, jw, jmw = self.true_p.J_B_kgm2, self.true_p.J_W_kgm2, self.true_p.J_mW_kgm2
        return (jb[0] + jmw[0] + jw[0] * (math.cos(d[0]) + math.cos(d[1]) + math.cos(d[2]) + math.cos(d[3])),
                jb[1] + jmw[1] + jw[0] * (math.sin(d[0]) + math.sin(d[1]) + math.sin(d[2]) + math.sin(d[3])),
                jb[2])

    def _deriv_fixed(self, s: list[float]) -> list[float]:
        """:meth:`_deriv` with steering dynamics off (δ a constant of the run): the same operations in
        the same order (sums accumulate from 0.0 left to right, as the loops there do), unrolled over
        the four wheels, with the geometry from :meth:`_geometry`. The tests check it bit for bit."""
        f = self.f
        out = [0.0] * N_STATE
        wx, wy, wz = s[3], s[4], s[5]
        axles, j1 = self._geometry(s[IX_DELTA:IX_DELTA + 4])
        (ax0, ay0), (ax1, ay1), (ax2, ay2), (ax3, ay3) = axles
        cmd = self.tau_cmd_nm
        if f.lag_s > 0.0:
            inv_t = 1.0 / f.lag_s
            t0, t1, t2, t3, t4, t5, t6, t7 = s[IX_TAU:IX_TAU + N_ACT]
            out[IX_TAU] = (cmd[0] - t0) * inv_t
            out[IX_TAU + 1] = (cmd[1] - t1) * inv_t
            out[IX_TAU + 2] = (cmd[2] - t2) * inv_t
            out[IX_TAU + 3] = (cmd[3] - t3) * inv_t
            out[IX_TAU + 4] = (cmd[4] - t4) * inv_t
            out[IX_TAU + 5] = (cmd[5] - t5) * inv_t
            out[IX_TAU + 6] = (cmd[6] - t6) * inv_t
            out[IX_TAU + 7] = (cmd[7] - t7) * inv_t
        else:
            t0, t1, t2, t3, t4, t5, t6, t7 = cmd
        w0, w1, w2, w3 = s[IX_WHEEL], s[IX_WHEEL + 1], s[IX_WHEEL + 2], s[IX_WHEEL + 3]
        if f.speed_limit:
            tm, wl = self.tau_max_hub, self.omega_lim
            t0 = hub_torque_available(t0, w0 + ax0 * wx + ay0 * wy, tm, wl)
            t1 = hub_torque_available(t1, w1 + ax1 * wx + ay1 * wy, tm, wl)
            t2 = hub_torque_available(t2, w2 + ax2 * wx + ay2 * wy, tm, wl)
            t3 = hub_torque_available(t3, w3 + ax3 * wx + ay3 * wy, tm, wl)
        tx = 0.0 + t0 * ax0 + t1 * ax1 + t2 * ax2 + t3 * ax3
        ty = 0.0 + t0 * ay0 + t1 * ay1 + t2 * ay2 + t3 * ay3
        tz_steer = t4 + t5 + t6 + t7
        js = self.j_spin
        out[IX_WHEEL] = t0 / js
        out[IX_WHEEL + 1] = t1 / js
        out[IX_WHEEL + 2] = t2 / js
        out[IX_WHEEL + 3] = t3 / js
        if f.wheel_momentum:
            hx = 0.0 - js * w0 * ax0 - js * w1 * ax1 - js * w2 * ax2 - js * w3 * ax3
            hy = 0.0 - js * w0 * ay0 - js * w1 * ay1 - js * w2 * ay2 - js * w3 * ay3
        else:
            hx = hy = 0.0
        hz = 0.0
        if f.dynamics == "paper":
            j2 = self._j2
            gx, gy, gz = j2[0] * wy * wz, j2[1] * wx * wz, j2[2] * wx * wy
            gx -= wy * hz - wz * hy
            gy -= wz * hx - wx * hz
            gz -= wx * hy - wy * hx
            out[0], out[1], out[2] = wx, wy, wz
        else:
            big_hx, big_hy, big_hz = j1[0] * wx + hx, j1[1] * wy + hy, j1[2] * wz + hz
            gx = -(wy * big_hz - wz * big_hy)
            gy = -(wz * big_hx - wx * big_hz)
            gz = -(wx * big_hy - wy * big_hx)
            phi, theta = s[0], s[1]
            sp, cp = math.sin(phi), math.cos(phi)
            ct = math.cos(theta)
            ct = ct if abs(ct) > 1e-6 else math.copysign(1e-6, ct)
            a = wy * sp + wz * cp
            out[0] = wx + a * math.sin(theta) / ct
            out[1] = wy * cp - wz * sp
            out[2] = a / ct
        out[3] = (gx + tx) / j1[0]
        out[4] = (gy + ty) / j1[1]
        out[5] = (gz + tz_steer) / j1[2]
        return out

    def _deriv(self, s: list[float]) -> list[float]:
        f = self.f
        out = [0.0] * N_STATE
        phi, theta = s[0], s[1]
        wx, wy, wz = s[3], s[4], s[5]
        delta = s[IX_DELTA:IX_DELTA + 4]
        ddelta = s[IX_DDELTA:IX_DDELTA + 4]
        # Actuator torques: lagged state or the command; then the torque–speed limit.
        if f.lag_s > 0.0:
            inv_t = 1.0 / f.lag_s
            tau = s[IX_TAU:IX_TAU + N_ACT]
            cmd = self.tau_cmd_nm
            for i in range(N_ACT):
                out[IX_TAU + i] = (cmd[i] - tau[i]) * inv_t
        else:
            tau = list(self.tau_cmd_nm)
        if f.steering_dynamics:
            axles = [_axle(i, delta[i]) for i in range(4)]
            j1 = self._j1_of(delta)
        else:
            axles, j1 = self._geometry(delta)
        if f.speed_limit:
            for i in range(4):
                ax, ay = axles[i]
                rel = s[IX_WHEEL + i] + ax * wx + ay * wy
                tau[i] = hub_torque_available(tau[i], rel, self.tau_max_hub, self.omega_lim)
        # Body torque from the hubs: τ_i a_i (x, y); steering joints on the body: Σ τδ_m ẑ.
        tx = ty = 0.0
        for i in range(4):
            ax, ay = axles[i]
            tx += tau[i] * ax
            ty += tau[i] * ay
        tz_steer = tau[4] + tau[5] + tau[6] + tau[7]
        # Total momentum (for Ω × H): I Ω + h_w + J_m Σ δ̇ ẑ.
        hx = hy = hz = 0.0
        js = self.j_spin
        for i in range(4):
            out[IX_WHEEL + i] = tau[i] / js   # wheel speeds always evolve (speed limit, encoders)
        if f.wheel_momentum:
            for i in range(4):
                ax, ay = axles[i]
                w = s[IX_WHEEL + i]
                hx -= js * w * ax
                hy -= js * w * ay
                if f.steering_dynamics:
                    # −J_s ω ṡ_i = +J_s ω ȧ_i (s_i = −a_i), ȧ_i = δ̇_i ∂a_i/∂δ
                    cx, cy = _axle_rate(i, delta[i])
                    tx += js * w * ddelta[i] * cx
                    ty += js * w * ddelta[i] * cy
        if f.steering_dynamics:
            hz += self.j_module * (ddelta[0] + ddelta[1] + ddelta[2] + ddelta[3])
            # İ Ω for the x, y inertias that follow δ.
            jw = self.true_p.J_W_kgm2[0]
            dj1x = -jw * sum(math.sin(delta[m]) * ddelta[m] for m in range(4))
            dj1y = jw * sum(math.cos(delta[m]) * ddelta[m] for m in range(4))
            tx -= dj1x * wx
            ty -= dj1y * wy
        if f.dynamics == "paper":
            j2 = self._j2
            gx, gy, gz = j2[0] * wy * wz, j2[1] * wx * wz, j2[2] * wx * wy
            # plus −Ω × (h_w + h_m ẑ)
            gx -= wy * hz - wz * hy
            gy -= wz * hx - wx * hz
            gz -= wx * hy - wy * hx
        else:
            Hx, Hy, Hz = j1[0] * wx + hx, j1[1] * wy + hy, j1[2] * wz + hz
            gx = -(wy * Hz - wz * Hy)
            gy = -(wz * Hx - wx * Hz)
            gz = -(wx * Hy - wy * Hx)
        out[3] = (gx + tx) / j1[0]
        out[4] = (gy + ty) / j1[1]
        if f.steering_dynamics:
            jm = self.j_module
            stop = [0.0, 0.0, 0.0, 0.0]
            k, c = f.stop_stiffness_nm_rad, f.stop_damping_nm_s_rad
            for m in range(4):
                dm = delta[m]
                if dm > self.steer_hi:
                    stop[m] = -k * (dm - self.steer_hi) - c * ddelta[m]
                elif dm < self.steer_lo:
                    stop[m] = -k * (dm - self.steer_lo) - c * ddelta[m]
            # Body (without modules): (I_z − 4 J_m) Ω̇z = g_z + Σ (τδ_m − τstop_m)
            wz_dot = (gz + tz_steer - (stop[0] + stop[1] + stop[2] + stop[3])) / (j1[2] - 4.0 * jm)
            out[5] = wz_dot
            for m in range(4):
                out[IX_DELTA + m] = ddelta[m]
                out[IX_DDELTA + m] = (-tau[4 + m] + stop[m]) / jm - wz_dot
        else:
            out[5] = (gz + tz_steer) / j1[2]
        # Kinematics.
        if f.dynamics == "paper":
            out[0], out[1], out[2] = wx, wy, wz
        else:
            sp, cp = math.sin(phi), math.cos(phi)
            ct = math.cos(theta)
            ct = ct if abs(ct) > 1e-6 else math.copysign(1e-6, ct)
            a = wy * sp + wz * cp
            out[0] = wx + a * math.sin(theta) / ct
            out[1] = wy * cp - wz * sp
            out[2] = a / ct
        return out


def _deriv_fixed_flat(phi: float, theta: float, wx: float, wy: float, wz: float,
                     w0: float, w1: float, w2: float, w3: float,
                     s0: float, s1: float, s2: float, s3: float, s4: float, s5: float, s6: float, s7: float,
                     cmd: tuple[float, ...], par: tuple[Any, ...]) -> tuple[float, ...]:
    """:meth:`SimRobot._deriv_fixed` on scalars: (attitude, rates, wheel spins, lagged torques) →
    their derivatives, in the order of the state (0..9, then the 8 torque entries, 0.0 without lag).
    ``par`` is the constant tuple :meth:`SimRobot._rk4_fixed_steps` builds. Same operations, same
    order as :meth:`SimRobot._deriv_fixed` (bit-identical; the yaw angle does not enter)."""
    (ax0, ay0, ax1, ay1, ax2, ay2, ax3, ay3, j1x, j1y, j1z, js, lag_s, lag, speed_limit, tm, wl,
     wheel_momentum, paper, j2) = par
    if lag:
        inv_t = 1.0 / lag_s
        d0 = (cmd[0] - s0) * inv_t
        d1 = (cmd[1] - s1) * inv_t
        d2 = (cmd[2] - s2) * inv_t
        d3 = (cmd[3] - s3) * inv_t
        d4 = (cmd[4] - s4) * inv_t
        d5 = (cmd[5] - s5) * inv_t
        d6 = (cmd[6] - s6) * inv_t
        d7 = (cmd[7] - s7) * inv_t
        t0, t1, t2, t3, t4, t5, t6, t7 = s0, s1, s2, s3, s4, s5, s6, s7
    else:
        d0 = d1 = d2 = d3 = d4 = d5 = d6 = d7 = 0.0
        t0, t1, t2, t3, t4, t5, t6, t7 = cmd
    if speed_limit:
        # hub_torque_available, inlined per hub
        sp = w0 + ax0 * wx + ay0 * wy
        if not t0 * sp <= 0.0:       # as hub_torque_available (NaN included)
            cap = tm * (1.0 - abs(sp) / wl)
            t0 = 0.0 if cap <= 0.0 else cap if t0 > cap else -cap if t0 < -cap else t0
        sp = w1 + ax1 * wx + ay1 * wy
        if not t1 * sp <= 0.0:       # as hub_torque_available (NaN included)
            cap = tm * (1.0 - abs(sp) / wl)
            t1 = 0.0 if cap <= 0.0 else cap if t1 > cap else -cap if t1 < -cap else t1
        sp = w2 + ax2 * wx + ay2 * wy
        if not t2 * sp <= 0.0:       # as hub_torque_available (NaN included)
            cap = tm * (1.0 - abs(sp) / wl)
            t2 = 0.0 if cap <= 0.0 else cap if t2 > cap else -cap if t2 < -cap else t2
        sp = w3 + ax3 * wx + ay3 * wy
        if not t3 * sp <= 0.0:       # as hub_torque_available (NaN included)
            cap = tm * (1.0 - abs(sp) / wl)
            t3 = 0.0 if cap <= 0.0 else cap if t3 > cap else -cap if t3 < -cap else t3
    tx = 0.0 + t0 * ax0 + t1 * ax1 + t2 * ax2 + t3 * ax3
    ty = 0.0 + t0 * ay0 + t1 * ay1 + t2 * ay2 + t3 * ay3
    tz_steer = t4 + t5 + t6 + t7
    if wheel_momentum:
        hx = 0.0 - js * w0 * ax0 - js * w1 * ax1 - js * w2 * ax2 - js * w3 * ax3
        hy = 0.0 - js * w0 * ay0 - js * w1 * ay1 - js * w2 * ay2 - js * w3 * ay3
    else:
        hx = hy = 0.0
    hz = 0.0
    if paper:
        gx, gy, gz = j2[0] * wy * wz, j2[1] * wx * wz, j2[2] * wx * wy
        gx -= wy * hz - wz * hy
        gy -= wz * hx - wx * hz
        gz -= wx * hy - wy * hx
        k0, k1, k2 = wx, wy, wz
    else:
        big_hx, big_hy, big_hz = j1x * wx + hx, j1y * wy + hy, j1z * wz + hz
        gx = -(wy * big_hz - wz * big_hy)
        gy = -(wz * big_hx - wx * big_hz)
        gz = -(wx * big_hy - wy * big_hx)
        sphi, cphi = math.sin(phi), math.cos(phi)
        ct = math.cos(theta)
        ct = ct if abs(ct) > 1e-6 else math.copysign(1e-6, ct)
        a = wy * sphi + wz * cphi
        k0 = wx + a * math.sin(theta) / ct
        k1 = wy * cphi - wz * sphi
        k2 = a / ct
    return (k0, k1, k2, (gx + tx) / j1x, (gy + ty) / j1y, (gz + tz_steer) / j1z,
            t0 / js, t1 / js, t2 / js, t3 / js, d0, d1, d2, d3, d4, d5, d6, d7)


def rk4_period_scalar(s: Sequence[float], u: Sequence[float], acc: Sequence[float], c: Sequence[float],
                      inv_j1: Sequence[float], period_s: float, substeps: int) -> tuple[float, ...]:
    """:func:`hil.robot.plant.rk4_period` for one body (plain floats), unrolled: the same operations in the
    same order (so bit-identical results, checked by the tests) without the per-stage tuples,
    generators and calls — the lockstep HIL's paper fast path runs it 10 times a millisecond.

    Per stage the paper model is Ω̇_i = c_i · (product of the other two rates) + u_i / J1_i + L_i
    (u_i · (1/J1_i) is the same product in every stage, so it is taken once).
    """
    h = period_s / substeps
    half = 0.5 * h
    sixth = h / 6.0
    c0, c1, c2 = c[0], c[1], c[2]
    b0, b1, b2 = u[0] * inv_j1[0], u[1] * inv_j1[1], u[2] * inv_j1[2]
    a0, a1, a2 = acc[0], acc[1], acc[2]
    x0, x1, x2, w0, w1, w2 = s[0], s[1], s[2], s[3], s[4], s[5]
    for _ in range(substeps):
        # k1 = f(y): (w0, w1, w2, d0, d1, d2)
        d0 = c0 * w1 * w2 + b0 + a0
        d1 = c1 * w0 * w2 + b1 + a1
        d2 = c2 * w0 * w1 + b2 + a2
        # y2 = y + h/2 k1 (only the rates feed f)
        p0, p1, p2 = w0 + half * d0, w1 + half * d1, w2 + half * d2
        e0 = c0 * p1 * p2 + b0 + a0
        e1 = c1 * p0 * p2 + b1 + a1
        e2 = c2 * p0 * p1 + b2 + a2
        q0, q1, q2 = w0 + half * e0, w1 + half * e1, w2 + half * e2
        f0 = c0 * q1 * q2 + b0 + a0
        f1 = c1 * q0 * q2 + b1 + a1
        f2 = c2 * q0 * q1 + b2 + a2
        r0, r1, r2 = w0 + h * f0, w1 + h * f1, w2 + h * f2
        g0 = c0 * r1 * r2 + b0 + a0
        g1 = c1 * r0 * r2 + b1 + a1
        g2 = c2 * r0 * r1 + b2 + a2
        # attitude: k_i[0..2] are the stage rates (w, p, q, r)
        x0 = x0 + sixth * (w0 + 2.0 * p0 + 2.0 * q0 + r0)
        x1 = x1 + sixth * (w1 + 2.0 * p1 + 2.0 * q1 + r1)
        x2 = x2 + sixth * (w2 + 2.0 * p2 + 2.0 * q2 + r2)
        w0 = w0 + sixth * (d0 + 2.0 * e0 + 2.0 * f0 + g0)
        w1 = w1 + sixth * (d1 + 2.0 * e1 + 2.0 * f1 + g1)
        w2 = w2 + sixth * (d2 + 2.0 * e2 + 2.0 * f2 + g2)
    return (x0, x1, x2, w0, w1, w2)


def _axle(i: int, delta_rad: float) -> tuple[float, float]:
    """x, y of the Jacobian column a_i of hub i (0-based): body torque per N·m of hub torque."""
    sd, cd = math.sin(delta_rad), math.cos(delta_rad)
    if i == 0:
        return (sd, -cd)
    if i == 1:
        return (-sd, cd)
    if i == 2:
        return (-sd, cd)
    return (sd, -cd)


def _axle_rate(i: int, delta_rad: float) -> tuple[float, float]:
    """∂a_i/∂δ (multiply by δ̇ for ȧ_i)."""
    sd, cd = math.sin(delta_rad), math.cos(delta_rad)
    if i in (0, 3):
        return (cd, sd)
    return (-cd, -sd)
