"""Integer (fixed-point) version of mintime with sbs feedback (mintime.py, ``feedback = "sbs"``).

What runs on integers every step: the plan's evaluation (x_d, ẋ_d and the ZOH-mean ẍ_d), the replan
trigger, and the feedback — the fixed-point sbs law with the momentum budget
(:class:`~firmware_py.control.fixed_smooth.FixedSmoothBacksteppingLaw`, unchanged, through its step).
What stays in float: the replan itself (:meth:`~firmware_py.control.mintime.MintimeLaw.replan`, the
closed-form arcs with their square roots and divisions and the budget fit's bisection), run on the
steps that replan only (once per flight on most throws) and quantized into the state right after;
its Q-format port would need a square root and three divisions per axis and per bisection step for a
computation off the per-step path, and float and fixed then share one plan exactly, so their
difference is the arithmetic of the step alone.

Plan evaluation, per axis and segment j (start time s_j, rate v_j, acceleration u_j, start angle x_j)::

    n       steps since the plan started (integer),  τ = n T
    dt      = τ − s_j                                 time in periods, Q15.16 (LSB 15 ns at 1 kHz)
    ẋ_d     = v_j + (u_j T) dt                        u_j T Q0.32 (|u T| < 0.5 rad/s), ẋ_d Q8.23
    x_d     = x_t + x_j + ½ (v_j + ẋ_d) dt T           exact for constant u; ½T Q32; x_d Q3.28
    ẍ_d     = (ẋ_d(τ + T) − ẋ_d(τ)) / T               ZOH mean over the held period, Q19.12

Products are 32×32 → 64 bit; (v_j + ẋ_d) dt is taken to Q23 before the multiplication by ½T.
Segment end times are quantized to Q16 periods (rounded: ±7.6 ns), the plan's constants to the
formats above; the float plan's ẍ_d at a switch changes by 2a / T per second of switch time, so
±7.6 ns moves the torque by ≤ 2 · 40 rad/s² · 7.6e-9 s / 1e-3 s · J1 ≈ 4e-4 N·m. The trigger compares
|x − x_d| (Q28) and |ẋ − ẋ_d| (Q23) with the thresholds in the same formats. The feedback gets the plan
as floats that are its Q values exactly (k · 2⁻ᵠ), so its own quantization reproduces them bit for bit.
tests/test_fixed_mintime.py: float and fixed within 0.01 N·m on hypothesis states and on every step
of flown lockstep series, nothing saturating.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from firmware_py.config import MintimeConfig, MomentumConfig, RobotParams, SmoothGains
from firmware_py.control.base import LawState, Reference
from firmware_py.control.fixed import ACCEL_Q, ANGLE_Q, RATE_Q
from firmware_py.control.fixed_momentum import REST_UNSET, WHEEL_Q
from firmware_py.control.fixed_smooth import FixedSmoothBacksteppingLaw, FixedSmoothState
from firmware_py.control.mintime import SEGMENTS, MintimeLaw, MintimeState
from firmware_py.control.momentum import MomentumBudget
from firmware_py.errors import ConfigError
from firmware_py.fixedpoint import INT32_MAX, INT32_MIN, sat32, to_q
from firmware_py.model import AxisModel

TIME_Q = 16            # plan time in periods, Q15.16
UT_Q = 32              # u T (rad/s per period), Q0.32
HALF_T_Q = 32          # ½ T (s), Q32
_SH_RATE = UT_Q + TIME_Q - RATE_Q                   # (u T) dt → Q23
_SH_SUM = TIME_Q                                    # (v_j + ẋ_d) dt: Q39 → Q23 (rad/s · periods)
_SH_ANGLE = RATE_Q + HALF_T_Q - ANGLE_Q             # · ½T → Q28
_SH_ACCEL = RATE_Q - ACCEL_Q                      # (Δẋ_d / T) Q23 → Q12
# the rounding half of each shift of the step
_H_RATE = 1 << (_SH_RATE - 1)
_H_SUM = 1 << (_SH_SUM - 1)
_H_ANGLE = 1 << (_SH_ANGLE - 1)
_H_ACCEL = 1 << (_SH_ACCEL - 1)
_ANGLE_SCALE = float(1 << ANGLE_Q)
_RATE_SCALE = float(1 << RATE_Q)
_AXES = (0, 1, 2)
_ANGLE_LSB = 2.0 ** -ANGLE_Q
_RATE_LSB = 2.0 ** -RATE_Q
_ACCEL_LSB = 2.0 ** -ACCEL_Q
_WHEEL_LSB = 2.0 ** -WHEEL_Q


class FixedMintimeState(MintimeState):
    """The float plan (MintimeState) plus its quantized image and the fixed feedback's state ``fb``."""

    __slots__ = ("end_q", "fb", "k0", "sq_t", "sq_u", "sq_v", "sq_x", "target_q", "vd_q", "xd_q")

    def __init__(self) -> None:
        super().__init__()
        n = 3 * SEGMENTS
        self.fb = FixedSmoothState()
        self.k0 = 0                    # step index of the plan start
        self.end_q = 0                 # the plan's end, the last axis's last segment end (Q16 periods)
        self.sq_t = [0] * n            # segment end times from plan start, Q16 periods
        self.sq_x = [0] * n            # segment start angle relative to the target, Q28
        self.sq_v = [0] * n            # segment start rate, Q23
        self.sq_u = [0] * n            # u T, Q32
        self.target_q = [0, 0, 0]      # Q28
        self.xd_q = [0, 0, 0]          # scratch: x_d (Q28) and ẋ_d (Q23) of this step
        self.vd_q = [0, 0, 0]

    def copy(self) -> FixedMintimeState:
        c = FixedMintimeState()
        self._copy_into(c)
        c.fb = self.fb.copy()
        c.k0 = self.k0
        c.end_q = self.end_q
        c.sq_t[:] = self.sq_t
        c.sq_x[:] = self.sq_x
        c.sq_v[:] = self.sq_v
        c.sq_u[:] = self.sq_u
        c.target_q[:] = self.target_q
        return c

    def reset(self) -> None:
        super().reset()
        self.fb.reset()
        self.k0 = 0
        self.end_q = 0


class FixedMintimeLaw(MintimeLaw):
    """mintime + sbs feedback with the step in integers (module docstring)."""

    name = "mintime"
    arithmetic = "fixed"

    def __init__(self, cfg: MintimeConfig, robot: RobotParams, period_s: float,
                 sbs: SmoothGains | None = None, body_box: bool = True,
                 momentum: MomentumConfig | None = None) -> None:
        if cfg.feedback != "sbs":
            raise ConfigError(f"control.arithmetic = \"fixed\" with law \"mintime\": expected "
                              f"control.mintime.feedback = \"sbs\", found {cfg.feedback!r}")
        super().__init__(cfg, robot, period_s, sbs, body_box, momentum)
        gains = sbs if sbs is not None else SmoothGains()
        self.fixed_feedback = FixedSmoothBacksteppingLaw(gains, robot, body_box, momentum)
        self.feedback = self.fixed_feedback
        self.half_t_q = round(0.5 * period_s * 2.0 ** HALF_T_Q)
        self.inv_t = 1.0 / period_s
        self.inv_t_int = round(self.inv_t)
        if abs(self.inv_t - self.inv_t_int) > 1e-9 or self.inv_t_int <= 0:
            raise ConfigError(f"control.rate_hz: the fixed-point mintime needs a whole number of Hz, "
                              f"found {self.inv_t}")
        self.thr_q = to_q(self.replan_rad, ANGLE_Q)
        self.thr_v_q = to_q(self.replan_rad_s, RATE_Q)
        self._ref = Reference()        # the plan handed to the feedback (exact dyadic floats)

    def new_state(self) -> FixedMintimeState:
        return FixedMintimeState()

    def fit_budget(self, b: MomentumBudget, xdot: Sequence[float], model: AxisModel, st: MintimeState) -> int:
        """The float fit on the fixed budget's filtered speeds at rest (Q15, exactly as floats)."""
        if isinstance(st, FixedMintimeState):
            rq = st.fb.rest_q
            if rq[0] == REST_UNSET:
                st.wheel_rest[0] = math.nan
            else:
                for i in range(4):
                    st.wheel_rest[i] = rq[i] * _WHEEL_LSB
        return super().fit_budget(b, xdot, model, st)

    def _quantize_plan(self, st: FixedMintimeState, k: int) -> None:
        """The float plan just made into Q formats (off the per-step path: replan steps only)."""
        per = self.inv_t * 2.0 ** TIME_Q
        ut = self.period_s * 2.0 ** UT_Q
        for j in range(3 * SEGMENTS):
            st.sq_t[j] = round(st.seg_t[j] * per)
            st.sq_x[j] = to_q(st.seg_x[j], ANGLE_Q)
            st.sq_v[j] = to_q(st.seg_v[j], RATE_Q)
            st.sq_u[j] = round(st.seg_u[j] * ut)
        for i in range(3):
            st.target_q[i] = to_q(st.target[i], ANGLE_Q)
        t = st.sq_t
        st.end_q = max(t[SEGMENTS - 1], t[2 * SEGMENTS - 1], t[3 * SEGMENTS - 1])
        st.k0 = k

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        if not isinstance(st, FixedMintimeState):
            raise TypeError(f"fixed-point law mintime: expected a FixedMintimeState (law.new_state()), "
                            f"found {type(st).__name__}")
        chk = x[0] + x[1] + x[2] + xdot[0] + xdot[1] + xdot[2] + ref.x[0] + ref.x[1] + ref.x[2]
        if chk != chk:
            out[0] = out[1] = out[2] = math.nan
            return
        k = st.k
        st.k += 1
        tg = st.target
        if not st.planned or tg[0] != ref.x[0] or tg[1] != ref.x[1] or tg[2] != ref.x[2]:
            self.replan(x, xdot, ref.x, model, st, k * self.period_s)
            self._quantize_plan(st, k)
        # The plan at τ (x_d, ẋ_d: _plan_at) and ẋ_d at τ + T (below) with the arithmetic written out,
        # to_q inlined in the trigger as in fixed_smooth.py: a method call per axis and time (six a
        # step) and the trigger's to_q calls were half of this step's own time in CPython (cProfile);
        # x_d at τ + T, which the ZOH mean does not use, is not computed.
        tau_q = (k - st.k0) << TIME_Q
        vd, xd = st.vd_q, st.xd_q
        if tau_q >= st.end_q:     # every axis past its plan (most of a flight): the target at rest
            tq = st.target_q
            xd[0], xd[1], xd[2] = tq[0], tq[1], tq[2]
            vd[0] = vd[1] = vd[2] = 0
        else:
            self._plan_at(st, tau_q)
        thr, thr_v, held = self.thr_q, self.thr_v_q, st.held
        lo, hi = INT32_MIN, INT32_MAX
        for i in _AXES:
            if held[i]:
                continue
            f = x[i]
            s = f * _ANGLE_SCALE
            dx = (round(s) if lo < s < hi else to_q(f, ANGLE_Q)) - xd[i]
            f = xdot[i]
            s = f * _RATE_SCALE
            dv = (round(s) if lo < s < hi else to_q(f, RATE_Q)) - vd[i]
            if dx > thr or -dx > thr or dv > thr_v or -dv > thr_v:
                self.replan(x, xdot, ref.x, model, st, k * self.period_s)
                self._quantize_plan(st, k)
                tau_q = 0
                self._plan_at(st, 0)
                break
        r = self._ref
        p = st.plan_ref
        rx, rv, ra, px, pv, pa = r.x, r.xdot, r.xddot, p.x, p.xdot, p.xddot
        if tau_q >= st.end_q:     # x_d the target, ẋ_d 0 at τ and τ + T: ẍ_d 0
            for i in _AXES:
                rx[i] = px[i] = xd[i] * _ANGLE_LSB
                rv[i] = pv[i] = 0.0
                ra[i] = pa[i] = 0.0
            self.fixed_feedback.step(x, xdot, r, model, st.fb, out)
            return
        nxt = tau_q + (1 << TIME_Q)
        t, sv, su = st.sq_t, st.sq_v, st.sq_u
        inv_t = self.inv_t_int
        for i in _AXES:
            b = i * SEGMENTS
            v0 = vd[i]
            if nxt >= t[b + 2]:
                v = 0
            else:       # ẋ_d at τ + T, as in _plan_at
                j = _segment(t, b, nxt)
                dt = nxt - t[j - 1] if j > b else nxt
                if dt < 0:
                    dt = 0
                v = sv[j] + ((su[j] * dt + _H_RATE) >> _SH_RATE)
                if not lo <= v <= hi:
                    v = sat32(v)
            a = ((v - v0) * inv_t + _H_ACCEL) >> _SH_ACCEL
            if not lo <= a <= hi:
                a = sat32(a)
            rx[i] = px[i] = xd[i] * _ANGLE_LSB
            rv[i] = pv[i] = v0 * _RATE_LSB
            ra[i] = pa[i] = a * _ACCEL_LSB
        self.fixed_feedback.step(x, xdot, r, model, st.fb, out)

    def _plan_at(self, st: FixedMintimeState, tau_q: int) -> None:
        """x_d (Q28) into st.xd_q and ẋ_d (Q23) into st.vd_q of all axes at τ (Q16 periods from the
        plan start), the module docstring's plan evaluation: segment j holding τ, dt = τ − s_j ≥ 0,
        ẋ_d = v_j + (u_j T) dt, x_d = x_t + x_j + ½ (v_j + ẋ_d) dt T; past the last segment the target
        at rest."""
        t, sv, su, sx, tq = st.sq_t, st.sq_v, st.sq_u, st.sq_x, st.target_q
        vd, xd = st.vd_q, st.xd_q
        ht = self.half_t_q
        lo, hi = INT32_MIN, INT32_MAX
        for i in _AXES:
            b = i * SEGMENTS
            if tau_q >= t[b + 2]:
                xd[i] = tq[i]
                vd[i] = 0
                continue
            j = _segment(t, b, tau_q)
            dt = tau_q - t[j - 1] if j > b else tau_q
            if dt < 0:
                dt = 0
            vj = sv[j]
            v = vj + ((su[j] * dt + _H_RATE) >> _SH_RATE)
            if not lo <= v <= hi:
                v = sat32(v)
            vd[i] = v
            s = ((vj + v) * dt + _H_SUM) >> _SH_SUM
            v = tq[i] + sx[j] + ((s * ht + _H_ANGLE) >> _SH_ANGLE)
            xd[i] = v if lo <= v <= hi else sat32(v)


def _segment(t: list[int], b: int, tau_q: int) -> int:
    """Index of the plan segment of the axis whose three end times start at ``t[b]`` that holds τ
    (the caller has checked τ < t[b + 2]); an int, so the step allocates nothing."""
    if tau_q < t[b]:
        return b
    return b + 1 if tau_q < t[b + 1] else b + 2


__all__ = ["FixedMintimeLaw", "FixedMintimeState"]
