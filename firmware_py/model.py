"""AGRO airborne attitude model (paper eqs. EOMx–EOMz, 13–17).

Per axis i ∈ {roll, pitch, yaw}, with x = [φ, θ, ψ] and ẋ = Ω (the paper's
small-angle identification of Euler rates with body rates)::

    ẍ_i = f_i(ẋ) + u_i / J1_i (+ L_i, unknown disturbance acceleration)

    J1 = [J_Bxx + J_mWxx + 2 J_Wxx (cos δ1 + cos δ2),
          J_Byy + J_mWyy + 2 J_Wxx (sin δ1 + sin δ2),
          J_Bzz]
    J2 = [J_Byy − J_Bzz − J_mWxx,  −J_Bxx + J_Bzz − J_mWyy,  J_Bxx − J_Byy]
    f  = [J2_x Ωy Ωz / J1_x,  J2_y Ωx Ωz / J1_y,  J2_z Ωx Ωy / J1_z]

J_mW is the inertia reflected by the wheel masses,
``J_mWxx = 2 m_W ((b/2 + c cos δ1)² + (b/2 + c cos δ2)²)`` and
``J_mWyy = 2 m_W ((a/2 + c sin δ1)² + (a/2 + c sin δ2)²)`` — the paper prints b/2 in
the second term of J_mWyy where a/2 is meant. The paper gives J_mW only as numbers at
δ = ±45° and not a, b, c, m_W, so J_mW is taken from the config as constants; J1 still
follows δ through its explicit cos/sin terms.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from firmware_py.config import RobotParams

ROLL, PITCH, YAW = 0, 1, 2
AXES = ("roll", "pitch", "yaw")


def j1_kgm2(p: RobotParams, delta1_rad: float, delta2_rad: float) -> tuple[float, float, float]:
    """Effective inertia J1 about each body axis at steering angles δ1, δ2 (kg·m²)."""
    j1 = AxisModel(p, delta1_rad, delta2_rad).j1
    return (j1[0], j1[1], j1[2])


def j2_kgm2(p: RobotParams) -> tuple[float, float, float]:
    """Coriolis coupling inertias J2 (kg·m²); independent of δ given constant J_mW."""
    jb, jmw = p.J_B_kgm2, p.J_mW_kgm2
    return (jb[1] - jb[2] - jmw[0], -jb[0] + jb[2] - jmw[1], jb[0] - jb[1])


class AxisModel:
    """Per-axis constants the control laws need, precomputed so the step never divides.

    ``coriolis[i] = J2_i / J1_i`` so that f = coriolis ⊙ [Ωy Ωz, Ωx Ωz, Ωx Ωy].
    Mutable in place (:meth:`update`) so the loop can follow the measured steering
    angles every cycle without allocating a new object. ``wheel_speed_rad_s`` holds the measured
    hub wheel speeds [hub1..hub4] relative to the body, written by the loop every cycle for the
    momentum budget (firmware_py/control/momentum.py); NaN (the default) = not measured: no budget.
    """

    __slots__ = ("_j2", "coriolis", "delta_rad", "inv_j1", "j1", "wheel_speed_rad_s")

    def __init__(self, p: RobotParams, delta1_rad: float, delta2_rad: float) -> None:
        self._j2 = j2_kgm2(p)
        self.j1 = [0.0, 0.0, 0.0]
        self.inv_j1 = [0.0, 0.0, 0.0]
        self.coriolis = [0.0, 0.0, 0.0]
        self.delta_rad = [0.0, 0.0]
        self.wheel_speed_rad_s = [math.nan, math.nan, math.nan, math.nan]
        self.update(p, delta1_rad, delta2_rad)

    def update(self, p: RobotParams, delta1_rad: float, delta2_rad: float) -> None:
        """Recompute J1, 1/J1 and J2/J1 at steering angles δ1, δ2 (in place)."""
        jb, jw, jmw = p.J_B_kgm2, p.J_W_kgm2, p.J_mW_kgm2
        self.j1[0] = jb[0] + jmw[0] + 2.0 * jw[0] * (math.cos(delta1_rad) + math.cos(delta2_rad))
        self.j1[1] = jb[1] + jmw[1] + 2.0 * jw[0] * (math.sin(delta1_rad) + math.sin(delta2_rad))
        self.j1[2] = jb[2]
        for i in range(3):
            self.inv_j1[i] = 1.0 / self.j1[i]
            self.coriolis[i] = self._j2[i] * self.inv_j1[i]
        self.delta_rad[0] = delta1_rad
        self.delta_rad[1] = delta2_rad

    @classmethod
    def at(cls, p: RobotParams, delta1_rad: float, delta2_rad: float) -> AxisModel:
        return cls(p, delta1_rad, delta2_rad)

    @classmethod
    def nominal(cls, p: RobotParams) -> AxisModel:
        """The model at the configured steering angles."""
        return cls(p, math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1]))

    @classmethod
    def scaled(cls, p: RobotParams, inertia_scale: float) -> AxisModel:
        """The nominal model with every inertia scaled (an inertia-mismatch plant)."""
        from dataclasses import replace

        q = replace(p, J_B_kgm2=tuple(v * inertia_scale for v in p.J_B_kgm2),
                    J_W_kgm2=tuple(v * inertia_scale for v in p.J_W_kgm2),
                    J_mW_kgm2=tuple(v * inertia_scale for v in p.J_mW_kgm2))
        return cls.nominal(q)


def coriolis_accel(c: Sequence[float], rates: Sequence[float], out: MutableSequence[float]) -> None:
    """f(ẋ) = [c_x Ωy Ωz, c_y Ωx Ωz, c_z Ωx Ωy] written into ``out`` (rad/s²)."""
    wx, wy, wz = rates[0], rates[1], rates[2]
    out[0] = c[0] * wy * wz
    out[1] = c[1] * wx * wz
    out[2] = c[2] * wx * wy


def jacobian(delta1_rad: float, delta2_rad: float) -> tuple[tuple[float, float, float], ...]:
    """J_τ with [τx, τy, τz] = J_τ [τ1, τ2, τδ] (paper eq. Jacobian)."""
    s1, c1 = math.sin(delta1_rad), math.cos(delta1_rad)
    s2, c2 = math.sin(delta2_rad), math.cos(delta2_rad)
    return (
        (2.0 * s1, -2.0 * s2, 0.0),
        (-2.0 * c1, 2.0 * c2, 0.0),
        (0.0, 0.0, 4.0),
    )


# Below this |sin(δ1 − δ2)| the roll/pitch block of J_τ is treated as singular: both
# hub pairs then push along (almost) the same body axis and the other one is lost.
MIN_SIN_DELTA_DIFF = 1e-3


class Allocator:
    """Body torque → 4 hub-motor + 4 steering-joint torques, within actuator limits.

    Inverse of the Jacobian at the *current* steering angles::

        [τ1, τ2] = 1/(4 sin(δ1 − δ2)) · [[2 cos δ2, 2 sin δ2], [2 cos δ1, 2 sin δ1]] · [τx, τy]
        τδ = τz / 4

    Cross-symmetric application: hubs 1..4 get [τ1, τ2, −τ1, −τ2], steering joints all get τδ.
    When an actuator limit binds, the whole vector is scaled by one factor s ≤ 1 so the
    body torque keeps its direction. ``allocate`` writes into a preallocated list and
    returns s (s < 1 means saturated). With ``coupled_yaw=False`` (``control.body_box =
    false``: hubs and joints are separate actuators) s comes from the hubs alone and scales
    only roll/pitch; τδ is clamped to ±steer_limit on its own.
    """

    __slots__ = ("_a", "coupled_yaw", "delta_rad", "hub_limit_nm", "singular", "steer_limit_nm")

    def __init__(self, hub_limit_nm: float, steer_limit_nm: float, delta1_rad: float,
                 delta2_rad: float, *, coupled_yaw: bool = True) -> None:
        self.hub_limit_nm = hub_limit_nm
        self.steer_limit_nm = steer_limit_nm
        self.coupled_yaw = coupled_yaw
        self._a = [0.0, 0.0, 0.0, 0.0]
        self.delta_rad = (0.0, 0.0)
        self.singular = False
        self.set_steering(delta1_rad, delta2_rad)

    @classmethod
    def from_params(cls, p: RobotParams, *, coupled_yaw: bool = True) -> Allocator:
        return cls(p.hub_torque_limit_nm, p.steer_torque_limit_nm,
                   math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1]), coupled_yaw=coupled_yaw)

    def set_steering(self, delta1_rad: float, delta2_rad: float) -> None:
        """Recompute the inverse for measured steering angles (called when δ changes)."""
        sd = math.sin(delta1_rad - delta2_rad)
        self.singular = abs(sd) < MIN_SIN_DELTA_DIFF
        if self.singular:
            sd = math.copysign(MIN_SIN_DELTA_DIFF, sd if sd != 0.0 else 1.0)
        k = 1.0 / (4.0 * sd)
        self._a[0] = 2.0 * math.cos(delta2_rad) * k
        self._a[1] = 2.0 * math.sin(delta2_rad) * k
        self._a[2] = 2.0 * math.cos(delta1_rad) * k
        self._a[3] = 2.0 * math.sin(delta1_rad) * k
        self.delta_rad = (delta1_rad, delta2_rad)

    def allocate(self, body_nm: Sequence[float], out: MutableSequence[float]) -> float:
        """Write [hub1..hub4, steer1..steer4] torques (N·m) into ``out``; return the scale s."""
        a = self._a
        t1 = a[0] * body_nm[0] + a[1] * body_nm[1]
        t2 = a[2] * body_nm[0] + a[3] * body_nm[1]
        td = 0.25 * body_nm[2]
        s = 1.0
        m = abs(t1) if abs(t1) > abs(t2) else abs(t2)
        if m > self.hub_limit_nm:
            s = self.hub_limit_nm / m
        sl = self.steer_limit_nm
        coupled = self.coupled_yaw
        if coupled and abs(td) > sl and sl / abs(td) < s:
            s = sl / abs(td)
        if self.singular and s > 0.0:
            # No direction-preserving solution exists; still bounded, report it saturated.
            s = min(s, 1.0 - 1e-12)
        t1 *= s
        t2 *= s
        if coupled:
            td *= s
        elif td > sl:
            td = sl
        elif td < -sl:
            td = -sl
        out[0] = t1
        out[1] = t2
        out[2] = -t1
        out[3] = -t2
        out[4] = td
        out[5] = td
        out[6] = td
        out[7] = td
        return s


def body_torque(delta1_rad: float, delta2_rad: float, actuators_nm: Sequence[float]) -> list[float]:
    """Forward map: body torque produced by [hub1..4, steer1..4] (for tests and the plant).

    Hubs 3, 4 sit cross-symmetric to 1, 2, so a pair (τ1, −τ1) adds 2 τ1 along the
    Jacobian column; the general form uses (τ1 − τ3)/2 and (τ2 − τ4)/2.
    """
    j = jacobian(delta1_rad, delta2_rad)
    t1 = 0.5 * (actuators_nm[0] - actuators_nm[2])
    t2 = 0.5 * (actuators_nm[1] - actuators_nm[3])
    td = 0.25 * (actuators_nm[4] + actuators_nm[5] + actuators_nm[6] + actuators_nm[7])
    return [j[r][0] * t1 + j[r][1] * t2 + j[r][2] * td for r in range(3)]


def clamp_axes(u_nm: MutableSequence[float], limit_nm: float) -> bool:
    """Per-axis clamp to ±limit in place (the paper's input limit); True if any axis clamped."""
    clamped = False
    for i in range(3):
        v = u_nm[i]
        if v > limit_nm:
            u_nm[i] = limit_nm
            clamped = True
        elif v < -limit_nm:
            u_nm[i] = -limit_nm
            clamped = True
        elif v != v:  # NaN never becomes a torque
            u_nm[i] = 0.0
            clamped = True
    return clamped
