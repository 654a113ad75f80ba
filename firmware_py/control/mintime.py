"""Minimum-time feedforward + backstepping feedback (the paper's "future work", Sec. VI).

Plan
----
Per axis the model is a double integrator ẍ = u / J1 (+ f(ẋ), cancelled by the feedback law)
with |u| ≤ τmax. The time-optimal control from (x0, v0) to rest at the target is bang-bang
with at most one switch (Pontryagin; e.g. Bryson & Ho §3.9). With a = accel_fraction · τmax / J1
and the switching function ``s = x0 + v0 |v0| / (2a)`` (x0 measured from the target):

    σ = −sign(s)       (σ = −sign(v0) when s = 0)   first arc u = σ a, second arc −σ a
    v_sw² = v0²/2 − σ a x0,   v_sw = σ |v_sw|       rate at the switch
    t1 = (|v_sw| − σ v0) / a,   t2 = |v_sw| / a     arc durations

Rest to rest this is t1 = t2 = sqrt(|x0| / a), total ``2 sqrt(|x0| J1 / τmax)`` at the full limit
(:func:`rest_to_rest_time_s`, reported as ``time_optimal_bound_ms`` by ``agro sim``).
With a body-rate cap v_max (wheel-speed limit, ``limit_wheel_speed``) and |v_sw| > v_c =
max(v_max, |v0|) the plan coasts at σ v_c in between (bang-coast-bang, trapezoidal rate):

    t1 = (v_c − σ v0) / a,   t_c = −(σ x0 + (2 v_c² − v0²) / (2a)) / v_c,   t3 = v_c / a

Each axis is planned independently at its own limit (the minimum time of the manoeuvre is
the slowest axis; the others arrive earlier and keep their full margin afterwards).
The plan is three segments per axis — (end time, start x, start v, u) — stored in the
law state; evaluating it is a comparison and a quadratic, replanning is the closed form above.

Tracking
--------
The plan gives x_d(t), ẋ_d(t), ẍ_d(t); with ``feedback = "sbs"`` the feedback is the smooth law
(:class:`firmware_py.control.smooth.SmoothBacksteppingLaw`, gains [control.sbs], the momentum budget
of [control.momentum]) stepped on the plan, u = J1 ⊙ (Γ/Λ e1 − f + ẍ_d + σ'(e1) ė1 + K2 (ė1 + σ(e1))),
which near the plan is backstepping with K1 = k1 = 25, K2 = 80; with ``feedback = "bs"`` (default) it is
the paper's backstepping on it
(:class:`firmware_py.control.backstepping.BacksteppingLaw`, or the adaptive one with
``adaptive = true``, stepped on the plan as its reference), so ẍ_d is the feedforward and
disturbances and model error are still rejected::

    u = J1 ⊙ (Γ/Λ e1 − f(ẋ) − L̂ + ẍ_d + K1 ė1 + K2 e2),   e1 = x_d − x,  e2 = ė1 + K1 e1

Margin: the plan uses ``accel_fraction`` (default 0.85) of the limit. The remaining 15 % of
τmax covers the Coriolis cancellation J1 f(ẋ) (≈ 3 N·m on yaw, < 1 N·m on roll/pitch on the
paper's manoeuvre), the ZOH error at the switch and model error; it costs 1/sqrt(0.85) − 1
≈ 8.5 % in planned time, which the 1° settle band more than recovers (the plan reaches the band
≈ 40 ms before it ends). When the state leaves the plan by more than ``replan_deg`` /
``replan_rad_s`` on any axis (saturation under a large disturbance, a modelling error, a knock),
all axes are replanned from the measured state at the current time. The plan starts at the
first step after :meth:`MintimeLaw.new_state` or :meth:`MintimeState.reset`.

With ``feedback = "sbs"`` and the momentum budget active (wheel speeds measured) the plan is fitted into
the budget (:meth:`MintimeLaw.fit_budget`: the planned roll/pitch rates stay inside the wheels'
parallelogram P, bang-coast-bang when they must; roll and pitch are handed to the sbs law when the
wheels cannot stop the body), yaw is not planned under the budget's priority "tilt", roll and pitch
are not planned when the plan's ẋ = Ω is off (:meth:`MintimeLaw.kinematics_off`), and the replan band
is SBS_REPLAN_SCALE times wider; axes handed to sbs ("held") are planned at rest and skipped by the
trigger. Before this a plan that ignored the budget was clipped by it, left, replanned and clipped
again: a 27 ↔ 3 N·m square wave (docs/control.md, "mintime + sbs: why it chattered").

The target is ``ref.x`` at rest (``ref.xdot``/``ref.xddot`` of the caller's reference are not
used: the plan supplies them).
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from firmware_py.config import MintimeConfig, MomentumConfig, RobotParams, SmoothGains
from firmware_py.control.backstepping import AdaptiveBacksteppingLaw, BacksteppingLaw
from firmware_py.control.base import AttitudeLaw, LawState, Reference
from firmware_py.control.momentum import MomentumBudget, momentum_matrix
from firmware_py.control.smooth import SmoothBacksteppingLaw
from firmware_py.model import AxisModel

SEGMENTS = 3  # per axis: accelerate, coast (zero length for pure bang-bang), decelerate
# Share of the wheel-speed limit the plan may use: the firmware's wheel-speed guard
# (firmware_py/limits.py) tapers hub torque over the last 10 % below the limit.
WHEEL_SPEED_USABLE = 0.9
# Share of the momentum budget's wheel-speed bound the plan's rates may use (feedback = "sbs" with the
# budget): the plan must leave room for the feedback's σ(e1) and for the error of the speeds at rest
# c = ω − M Ω (the encoders report every 10 ms, M carries the inertia error), or the budget clips the
# rate the plan asks for, the body leaves the plan and every replan restarts a full-torque arc.
PLAN_BUDGET_SHARE = 0.9
# Bisection steps on the roll/pitch rate-cap factor λ (resolution 2⁻⁸ of the unconstrained peak)
BUDGET_BISECTIONS = 8
# MintimeLaw.plan_fit: roll/pitch as planned (1), capped (2), held at rest (3); bit 4: yaw held,
FIT_FREE, FIT_CAPPED, FIT_REST, FIT_YAW_REST = 1, 2, 3, 4
FIT_KINEMATICS = 8      # roll/pitch held: the plan's ẋ = Ω is off (MintimeLaw.kinematics_off)
# ... by more than this share of the (scaled) replan rate band: an Euler-rate error e lets the plan and
# the measured angle part by e·t, the replan band's 4° in 140 ms at 0.5 rad/s (a campaign throw at
# 37°/34° with 1.2 rad/s of yaw: 5 reversals at 1.0 of the band)
KINEMATICS_SHARE = 0.5
# sbs feedback replans at this multiple of replan_deg / replan_rad_s: its σ(e1) takes a larger deviation
# smoothly (bs's K2 = 1800 does not), and the plan's Euler-kinematics error (its angles integrate
# the planned rates, the measured Euler angles follow W(φ, θ) Ω) grows by degrees at large tilt, which at
# 1× replanned every ~30 ms, each replan a torque step (8 reversals on a campaign throw; 2×: ≤ 5)
SBS_REPLAN_SCALE = 2.0


def rest_to_rest_time_s(angle_rad: float, j1_kgm2: float, torque_limit_nm: float) -> float:
    """Rest-to-rest time-optimal time about one axis: t = 2 sqrt(|θ| J1 / τmax) (s)."""
    return 2.0 * math.sqrt(abs(angle_rad) * j1_kgm2 / torque_limit_nm)


def time_optimal_bound_s(x0_rad: Sequence[float], j1_kgm2: Sequence[float],
                         torque_limit_nm: float) -> list[float]:
    """Per-axis rest-to-rest bounds [roll, pitch, yaw] (s); the manoeuvre's bound is the max."""
    return [rest_to_rest_time_s(x0_rad[i], j1_kgm2[i], torque_limit_nm) for i in range(3)]


def min_time_s(x0: float, v0: float, accel: float, vmax: float = math.inf) -> float:
    """Time-optimal time from (x0, v0) to rest at 0 with |ẍ| ≤ accel and |ẋ| ≤ max(vmax, |v0|)."""
    t1, tc, t3 = arc_durations(x0, v0, accel, vmax)
    return t1 + tc + t3


def arc_durations(x0: float, v0: float, accel: float, vmax: float = math.inf) -> tuple[float, float, float]:
    """(t1, t_coast, t3) of the time-optimal plan; the first arc has u = :func:`first_sign` · accel."""
    sigma = first_sign(x0, v0, accel)
    vsw2 = 0.5 * v0 * v0 - sigma * accel * x0
    vsw = math.sqrt(vsw2) if vsw2 > 0.0 else 0.0
    vc = vmax if vmax > abs(v0) else abs(v0)
    if vsw <= vc:
        t1 = (vsw - sigma * v0) / accel
        return (t1 if t1 > 0.0 else 0.0), 0.0, vsw / accel
    t1 = (vc - sigma * v0) / accel
    tc = -(sigma * x0 + (2.0 * vc * vc - v0 * v0) / (2.0 * accel)) / vc
    return (t1 if t1 > 0.0 else 0.0), (tc if tc > 0.0 else 0.0), vc / accel


def first_sign(x0: float, v0: float, accel: float) -> float:
    """σ: sign of the first arc, −sign of the switching function s = x0 + v0|v0|/(2a)."""
    s = x0 + v0 * abs(v0) / (2.0 * accel)
    if s > 0.0:
        return -1.0
    if s < 0.0:
        return 1.0
    return -1.0 if v0 > 0.0 else 1.0


def peak_rate_rad_s(x0: float, v0: float, accel: float) -> float:
    """Largest |ẋ| along the unconstrained time-optimal plan: max(|v0|, |v_sw|)."""
    sigma = first_sign(x0, v0, accel)
    vsw2 = 0.5 * v0 * v0 - sigma * accel * x0
    vsw = math.sqrt(vsw2) if vsw2 > 0.0 else 0.0
    return vsw if vsw > abs(v0) else abs(v0)


def wheel_rate_limits_rad_s(p: RobotParams, model: AxisModel, peak_x_rad_s: float = math.inf,
                            peak_y_rad_s: float = math.inf) -> tuple[float, float, float]:
    """Body-rate caps that keep every hub wheel below the usable wheel speed (rest to rest).

    A hub torque τ_k spins its wheel (spin inertia J_W[1]) as J_W ω̇_k = τ_k, and the body
    gets the reaction, so the wheel speed is the allocated share of the body's angular impulse
    h = J1 Δω: ω_1 = (a0 hx + a1 hy) / J_W, ω_2 = (a2 hx + a3 hy) / J_W with the Allocator
    inverse a = [[a0, a1], [a2, a3]] at the model's steering angles. With the budget
    B = J_W ω_max · WHEEL_SPEED_USABLE, every wheel is safe when |a0||hx| + |a1||hy| ≤ B and
    |a2||hx| + |a3||hy| ≤ B. Given the plan's unconstrained peak rates, both are scaled by one
    λ = min(1, B / (|a0| px + |a1| py), B / (|a2| px + |a3| py)), p = J1 ⊙ peak (proportional
    split: the axis that needs more momentum gets more); λ = 1 → no cap (inf). Without peaks the
    budget is split equally (|hx|, |hy| ≤ B / (2 max |a|)). Yaw uses the steering joints: no cap.
    Assumes the wheels are at rest relative to the body when the plan starts.
    """
    d1, d2 = model.delta_rad[0], model.delta_rad[1]
    sd = math.sin(d1 - d2)
    sd = sd if abs(sd) > 1e-3 else math.copysign(1e-3, sd if sd != 0.0 else 1.0)
    k = 1.0 / (4.0 * sd)
    a0, a1 = abs(2.0 * math.cos(d2) * k), abs(2.0 * math.sin(d2) * k)
    a2, a3 = abs(2.0 * math.cos(d1) * k), abs(2.0 * math.sin(d1) * k)
    budget = p.J_W_kgm2[1] * p.wheel_speed_limit_rad_s * WHEEL_SPEED_USABLE
    if peak_x_rad_s < math.inf and peak_y_rad_s < math.inf:
        px, py = model.j1[0] * peak_x_rad_s, model.j1[1] * peak_y_rad_s
        n1, n2 = a0 * px + a1 * py, a2 * px + a3 * py
        lam = 1.0
        if n1 > 0.0 and budget / n1 < lam:
            lam = budget / n1
        if n2 > 0.0 and budget / n2 < lam:
            lam = budget / n2
        if lam >= 1.0:
            return (math.inf, math.inf, math.inf)
        return (lam * peak_x_rad_s, lam * peak_y_rad_s, math.inf)
    ax = a0 if a0 > a2 else a2
    ay = a1 if a1 > a3 else a3
    vx = budget / (2.0 * model.j1[0] * ax) if ax > 0.0 else math.inf
    vy = budget / (2.0 * model.j1[1] * ay) if ay > 0.0 else math.inf
    return (vx, vy, math.inf)


class MintimeState(LawState):
    """L̂ plus the plan: per axis 3 segments (end time from plan start, start x, start v, u).

    Flat preallocated lists indexed ``axis * 3 + segment``; ``target`` is the planned-to
    attitude, ``plan_ref`` the plan evaluated at the current step (the reference the feedback
    tracks; its ``xddot`` is the period-mean feedforward), exposed for logging and plots.
    Everything is plain floats, so :meth:`copy` gives an exact restartable snapshot.
    """

    __slots__ = ("accel", "held", "k", "next_ref", "plan_ref", "planned", "replans", "seg_t", "seg_u",
                 "seg_v", "seg_x", "t0_s", "target", "vmax")

    def __init__(self) -> None:
        super().__init__()
        n = 3 * SEGMENTS
        self.seg_t = [0.0] * n
        self.seg_x = [0.0] * n
        self.seg_v = [0.0] * n
        self.seg_u = [0.0] * n
        self.target = [0.0, 0.0, 0.0]
        self.accel = [0.0, 0.0, 0.0]           # planned |ẍ_d| per axis (rad/s²)
        self.vmax = [math.inf, math.inf, math.inf]  # planned rate caps (rad/s), inf = none
        # axes the budget fit handed to the feedback (planned at rest at the target, FIT_REST /
        # FIT_YAW_REST): the replan trigger skips them, the sbs law and the budget land them
        self.held = [False, False, False]
        self.plan_ref = Reference()
        self.next_ref = Reference()  # scratch: the plan one period ahead
        self.k = 0
        self.t0_s = 0.0
        self.planned = False
        self.replans = 0

    def copy(self) -> MintimeState:
        c = type(self)()
        self._copy_into(c)
        return c

    def _copy_into(self, c: MintimeState) -> None:
        c.l_hat[:] = self.l_hat
        c.wheel_rest[:] = self.wheel_rest
        c.seg_t[:] = self.seg_t
        c.seg_x[:] = self.seg_x
        c.seg_v[:] = self.seg_v
        c.seg_u[:] = self.seg_u
        c.target[:] = self.target
        c.accel[:] = self.accel
        c.vmax[:] = self.vmax
        c.held[:] = self.held
        c.plan_ref.x[:] = self.plan_ref.x
        c.plan_ref.xdot[:] = self.plan_ref.xdot
        c.plan_ref.xddot[:] = self.plan_ref.xddot
        c.k, c.t0_s, c.planned, c.replans = self.k, self.t0_s, self.planned, self.replans

    def reset(self) -> None:
        super().reset()
        self.k = 0
        self.t0_s = 0.0
        self.planned = False
        self.replans = 0
        self.held[0] = self.held[1] = self.held[2] = False
        self.plan_ref.set_level()

    def plan_end_s(self) -> float:
        """Time from plan start at which the slowest axis arrives."""
        return max(self.seg_t[SEGMENTS - 1], self.seg_t[2 * SEGMENTS - 1], self.seg_t[3 * SEGMENTS - 1])


def plan_axis(st: MintimeState, axis: int, x0: float, v0: float, accel: float, vmax: float) -> None:
    """Write the time-optimal segments of one axis (x0 relative to the target) into ``st``."""
    b = axis * SEGMENTS
    sigma = first_sign(x0, v0, accel)
    t1, tc, t3 = arc_durations(x0, v0, accel, vmax)
    u1 = sigma * accel
    x1 = x0 + v0 * t1 + 0.5 * u1 * t1 * t1
    v1 = v0 + u1 * t1
    x2 = x1 + v1 * tc
    st.seg_t[b] = t1
    st.seg_x[b] = x0
    st.seg_v[b] = v0
    st.seg_u[b] = u1
    st.seg_t[b + 1] = t1 + tc
    st.seg_x[b + 1] = x1
    st.seg_v[b + 1] = v1
    st.seg_u[b + 1] = 0.0
    st.seg_t[b + 2] = t1 + tc + t3
    st.seg_x[b + 2] = x2
    st.seg_v[b + 2] = v1
    st.seg_u[b + 2] = -u1


def rate_at(st: MintimeState, axis: int, tau_s: float) -> float:
    """ẋ_d of one axis's plan τ seconds after plan start (rad/s)."""
    b = axis * SEGMENTS
    seg_t = st.seg_t
    if tau_s >= seg_t[b + 2]:
        return 0.0
    j = b if tau_s < seg_t[b] else (b + 1 if tau_s < seg_t[b + 1] else b + 2)
    dt = tau_s - (seg_t[j - 1] if j > b else 0.0)
    return st.seg_v[j] + st.seg_u[j] * (dt if dt > 0.0 else 0.0)


def eval_axis(st: MintimeState, axis: int, tau_s: float, out: Reference) -> None:
    """Plan of one axis at τ seconds after plan start → out.x/xdot/xddot[axis] (absolute attitude)."""
    b = axis * SEGMENTS
    seg_t = st.seg_t
    if tau_s >= seg_t[b + 2]:
        out.x[axis] = st.target[axis]
        out.xdot[axis] = 0.0
        out.xddot[axis] = 0.0
        return
    j = b if tau_s < seg_t[b] else (b + 1 if tau_s < seg_t[b + 1] else b + 2)
    t_start = seg_t[j - 1] if j > b else 0.0
    dt = tau_s - t_start
    if dt < 0.0:
        dt = 0.0
    u = st.seg_u[j]
    v = st.seg_v[j]
    out.x[axis] = st.target[axis] + st.seg_x[j] + v * dt + 0.5 * u * dt * dt
    out.xdot[axis] = v + u * dt
    out.xddot[axis] = u


class MintimeLaw(AttitudeLaw):
    """Time-optimal bang-bang (or bang-coast-bang) feedforward tracked by backstepping."""

    name = "mintime"

    def __init__(self, cfg: MintimeConfig, robot: RobotParams, period_s: float,
                 sbs: SmoothGains | None = None, body_box: bool = True,
                 momentum: MomentumConfig | None = None) -> None:
        self.feedback: AttitudeLaw
        if cfg.feedback == "sbs":
            # the smooth law on the plan: σ(e1) of the small tracking error is its linear part
            # (k1 e1) and K2 is [control.sbs]'s 80, not bs's 1800, so the feedback does not chatter
            self.feedback = SmoothBacksteppingLaw(sbs if sbs is not None else SmoothGains(), robot, body_box,
                                                  momentum)
        else:
            law = AdaptiveBacksteppingLaw if cfg.adaptive else BacksteppingLaw
            self.feedback = law(cfg.gains, period_s)   # holds the gains, K1 … L̂ limit
        self.adaptive = cfg.adaptive
        self.period_s = period_s
        self.inv_period = 1.0 / period_s
        self.torque_limit_nm = robot.body_torque_limit_nm
        self.accel_fraction = cfg.accel_fraction
        # sbs feedback: axes inside the replan band are planned at rest (0: every axis is planned)
        sbs_fb = cfg.feedback == "sbs"
        scale = SBS_REPLAN_SCALE if sbs_fb else 1.0
        self.replan_rad = scale * math.radians(cfg.replan_deg)
        self.replan_rad_s = scale * cfg.replan_rad_s
        self.settled_rad = self.replan_rad if sbs_fb else 0.0
        self.settled_rad_s = self.replan_rad_s if sbs_fb else 0.0
        self.robot = robot
        self.limit_wheel_speed = cfg.limit_wheel_speed
        # sbs feedback with the momentum budget: the plan is fitted into the budget (:meth:`fit_budget`)
        self.budget: MomentumBudget | None = (self.feedback.budget
                                              if isinstance(self.feedback, SmoothBacksteppingLaw) else None)
        self.plan_fit = 0   # how the last plan met the budget (FIT_* bits; telemetry, tests)
        # scratch of one replan (written and read inside replan only)
        self._e = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._m = [0.0, 0.0, 0.0, 0.0]
        self._bounds = [0.0, 0.0, 0.0, 0.0]

    def new_state(self) -> MintimeState:
        return MintimeState()

    def plan_accel(self, model: AxisModel, axis: int) -> float:
        """Planned |ẍ_d| on one axis: accel_fraction · τmax / J1 (rad/s²)."""
        return self.accel_fraction * self.torque_limit_nm * model.inv_j1[axis]

    def plan_accels(self, x: Sequence[float], target: Sequence[float], model: AxisModel,
                    st: MintimeState) -> None:
        """Write the planned |ẍ_d| per axis into ``st.accel`` (per-axis box: :meth:`plan_accel`)."""
        for i in range(3):
            st.accel[i] = self.plan_accel(model, i)

    def replan(self, x: Sequence[float], xdot: Sequence[float], target: Sequence[float], model: AxisModel,
               st: MintimeState, t_s: float) -> None:
        """New plan from the measured state, starting at ``t_s`` (closed form, no allocation)."""
        self.plan_accels(x, target, model, st)
        acc, vmax = st.accel, st.vmax
        vmax[0] = vmax[1] = vmax[2] = math.inf
        if self.limit_wheel_speed:
            px = peak_rate_rad_s(x[0] - target[0], xdot[0], acc[0])
            py = peak_rate_rad_s(x[1] - target[1], xdot[1], acc[1])
            vmax[0], vmax[1], vmax[2] = wheel_rate_limits_rad_s(self.robot, model, px, py)
        small, small_v = self.settled_rad, self.settled_rad_s
        e0, v0 = self._e, self._v
        for i in range(3):
            st.target[i] = target[i]
            e, v = x[i] - target[i], xdot[i]
            if -small < e < small and -small_v < v < small_v:
                # sbs feedback: an axis already inside the replan band needs no bang-bang arc of its
                # own (a full-torque pulse per replan is what made yaw chatter); the feedback lands it
                e = v = 0.0
            e0[i], v0[i] = e, v
        b = self.budget
        self.plan_fit = 0
        st.held[0] = st.held[1] = st.held[2] = False
        if b is not None and b.active(model):
            self.plan_fit = self.fit_budget(b, xdot, model, st)
        if small > 0.0 and not st.held[0] and self.kinematics_off(x, xdot):
            e0[0] = e0[1] = v0[0] = v0[1] = 0.0
            st.held[0] = st.held[1] = True
            self.plan_fit = (self.plan_fit & FIT_YAW_REST) | FIT_REST | FIT_KINEMATICS
        for i in range(3):
            plan_axis(st, i, e0[i], v0[i], acc[i], vmax[i])
        st.t0_s = t_s
        if st.planned:
            st.replans += 1
        st.planned = True

    def fit_budget(self, b: MomentumBudget, xdot: Sequence[float], model: AxisModel, st: MintimeState) -> int:
        """Fit the plan into the momentum budget (sbs feedback); return the FIT_* bits.

        The budget (:mod:`firmware_py.control.momentum`) allows the roll/pitch rates
        P = {v : lo_k ≤ (M v)_k ≤ hi_k}, the bounds from the speeds at rest c (the law state's filtered
        ``wheel_rest``; at the first plan c = ω − M Ω of this sample) at PLAN_BUDGET_SHARE of its wheel
        speed. Each planned rate ẋ_d(t) is piecewise linear with kinks at the segment ends, so z = M ẋ_d
        is too and P (convex) holds the whole plan when it holds the rates at the segment ends after the
        start: the first leg runs from the start (the measured rate; axes inside the band at rest) into P,
        so no wheel is taken beyond the larger of the bound and its speed at the plan's start. The plan
        as is (FIT_FREE); else the roll/pitch caps λ · (unconstrained peak rates), bang-coast-bang, with
        the largest λ ∈ (0, 1) a bisection of BUDGET_BISECTIONS steps finds (FIT_CAPPED); when no λ
        fits or 0 ∉ P (the wheels cannot stop the body) roll and pitch are planned at rest: the sbs law
        and the budget land them (FIT_REST, the least tilt). Yaw with the budget's priority "tilt" (yaw
        gets what is left): held at rest, landed by the sbs law under the budget's yaw cap
        (FIT_YAW_REST); priority "none": planned.
        """
        m, bd, e0, v0 = self._m, self._bounds, self._e, self._v
        momentum_matrix(self.robot, model, m)
        rest = st.wheel_rest
        if rest[0] != rest[0]:      # the budget has not run yet: this sample's speeds at rest
            w = model.wheel_speed_rad_s
            r1 = m[0] * xdot[0] + m[1] * xdot[1]
            r2 = m[2] * xdot[0] + m[3] * xdot[1]
            c1a, c1b, c2a, c2b = w[0] - r1, -w[2] - r1, w[1] - r2, -w[3] - r2
        else:
            c1a, c1b, c2a, c2b = rest[0], rest[1], rest[2], rest[3]
        lim = PLAN_BUDGET_SHARE * b.speed_rad_s
        bd[0], bd[1] = -lim - (c1a if c1a < c1b else c1b), lim - (c1a if c1a > c1b else c1b)
        bd[2], bd[3] = -lim - (c2a if c2a < c2b else c2b), lim - (c2a if c2a > c2b else c2b)
        acc, vmax = st.accel, st.vmax
        fit = FIT_FREE
        if bd[0] > 0.0 or bd[1] < 0.0 or bd[2] > 0.0 or bd[3] < 0.0:
            fit = FIT_REST
        elif not self._plan_inside(st, vmax[0], vmax[1]):
            px = peak_rate_rad_s(e0[0], v0[0], acc[0])
            py = peak_rate_rad_s(e0[1], v0[1], acc[1])
            lo, hi = 0.0, 1.0
            for _ in range(BUDGET_BISECTIONS):
                lam = 0.5 * (lo + hi)
                if self._plan_inside(st, lam * px, lam * py):
                    lo = lam
                else:
                    hi = lam
            if lo > 0.0:
                vmax[0], vmax[1] = lo * px, lo * py
                fit = FIT_CAPPED
            else:
                fit = FIT_REST
        if fit == FIT_REST:
            e0[0] = e0[1] = v0[0] = v0[1] = 0.0
            st.held[0] = st.held[1] = True
        if b.yaw_cap:
            # priority "tilt": yaw gets what is left, so it is not planned. The plan's angles integrate
            # its rates, while the measured Euler yaw moves at (q sin φ + r cos φ) / cos θ: at 30–40° of
            # tilt the two part by degrees within tens of ms, and every replan restarted a yaw arc
            # against the budget's yaw cap (5–14 reversals on 1 throw in 10 of a campaign)
            e0[2] = v0[2] = 0.0
            st.held[2] = True
            fit |= FIT_YAW_REST
        return fit

    def kinematics_off(self, x: Sequence[float], xdot: Sequence[float]) -> bool:
        """True when the plan's model ẋ = Ω is off by more than the replan band for roll or pitch.

        The plan integrates the body rates into the Euler angles the law measures, whose rates are
        φ̇ = p + (q sin φ + r cos φ) tan θ and θ̇ = q cos φ − r sin φ (off: either differs from p, q by
        KINEMATICS_SHARE of the replan rate band or more): at 40–50° of roll a yaw rate of
        3 rad/s turns the Euler pitch at r sin φ ≈ 2.3 rad/s while the plan holds it still, so the plan
        and the measurement part by degrees within tens of ms, the feedback brakes against the plan
        and each replan restarts an arc (5–7 reversals on 6 of 200 campaign throws). Then roll and pitch
        are left to the sbs law (sbs feedback only), which needs no such model.
        """
        sp, cp = math.sin(x[0]), math.cos(x[0])
        ct = math.cos(x[1])
        q, r = xdot[1], xdot[2]
        lim = KINEMATICS_SHARE * self.replan_rad_s
        if ct < 0.1:            # within 6° of gimbal lock the Euler rates have no bound
            return True
        d_roll = (q * sp + r * cp) * math.sin(x[1]) / ct
        d_pitch = q * (cp - 1.0) - r * sp
        return not (-lim < d_roll < lim and -lim < d_pitch < lim)

    def _plan_inside(self, st: MintimeState, vx_max: float, vy_max: float) -> bool:
        """True when the roll/pitch plan with these rate caps keeps M ẋ_d inside the bounds at every
        segment end (fit_budget); writes the two axes' segments into ``st``."""
        e0, v0, acc, m, bd = self._e, self._v, st.accel, self._m, self._bounds
        plan_axis(st, 0, e0[0], v0[0], acc[0], vx_max)
        plan_axis(st, 1, e0[1], v0[1], acc[1], vy_max)
        seg_t = st.seg_t
        for j in range(2 * SEGMENTS):
            t = seg_t[j]
            if t <= 0.0:        # a zero-length first arc ends at the start: the measured rate
                continue
            vx = rate_at(st, 0, t)
            vy = rate_at(st, 1, t)
            z1 = m[0] * vx + m[1] * vy
            z2 = m[2] * vx + m[3] * vy
            if z1 < bd[0] or z1 > bd[1] or z2 < bd[2] or z2 > bd[3]:
                return False
        return True

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        if not isinstance(st, MintimeState):
            raise TypeError(f"law {self.name}: expected a MintimeState (law.new_state()), "
                            f"found {type(st).__name__}")
        t_s = st.k * self.period_s
        st.k += 1
        if not st.planned or st.target[0] != ref.x[0] or st.target[1] != ref.x[1] \
                or st.target[2] != ref.x[2]:
            self.replan(x, xdot, ref.x, model, st, t_s)
        p = st.plan_ref
        tau = t_s - st.t0_s
        for i in range(3):
            eval_axis(st, i, tau, p)
        thr, thr_v = self.replan_rad, self.replan_rad_s
        held = st.held
        for i in range(3):
            if not held[i] and (abs(x[i] - p.x[i]) > thr or abs(xdot[i] - p.xdot[i]) > thr_v):
                self.replan(x, xdot, ref.x, model, st, t_s)
                tau = 0.0
                for j in range(3):
                    eval_axis(st, j, 0.0, p)
                break
        # ZOH-exact feedforward: the torque is held for one period, so use the plan's mean
        # acceleration over [t, t + T] (= ẍ_d except in the period holding a switch).
        nxt = st.next_ref
        for i in range(3):
            eval_axis(st, i, tau + self.period_s, nxt)
            p.xddot[i] = (nxt.xdot[i] - p.xdot[i]) * self.inv_period
        # Feedback: the paper's (adaptive) backstepping law itself, tracking the plan.
        self.feedback.step(x, xdot, p, model, st, out)
