"""Integer (fixed-point) version of the saturation-aware backstepping law (smooth.py).

Same equations as :class:`~firmware_py.control.smooth.SmoothBacksteppingLaw`, per axis i::

    e1 = x_d − x,   ė1 = ẋ_d − ẋ
    |e1| ≤ e0,i:  σ = k1 e1,                                        σ' ė1 = k1 ė1
    |e1| > e0,i:  r = √(2 A_i |e1|),   σ = sign(e1) (r − b_i),      σ' ė1 = A_i ė1 / r
    e2 = ė1 + σ
    a  = Γ/Λ e1 − c_coriolis,i p_i + ẍ_d + σ' ė1 + K2 e2,    u = J1_i a

in the Q formats of :mod:`firmware_py.control.fixed` (angle Q3.28, rate Q8.23, rate product
Q11.20, acceleration Q19.12, J1 and J2/J1 Q2.29, torque Q20.11). r² is formed in Q11.20 and its
square root taken with an integer square root (``math.isqrt``, a bit-serial loop on a
microcontroller) into Q8.23. A_i = accel_fraction · τ_avail,i / J1_i, e0,i = A_i / (2 k1²) and
b_i = A_i / (2 k1) change with the steering angles (J1, and without the body box the hub
authority): they are requantized when the model changes (off the hot path).

Unlike the PD/backstepping family this law needs one integer division per axis on the curve,
A ė1 / r (a Q35 / Q23 → Q12 quotient, rounded to nearest; there |e1| > e0 so r ≥ A / k1 > 0 and it
never divides by zero; A ≤ MIN_ACCEL_RAD_S2 gives σ = 0, σ' = 0 as in the float law).
Everything else is saturating int32 arithmetic with the semantics of :mod:`firmware_py.fixedpoint`
(mul_q, add_sat, sub_sat, to_q), written out in the step rather than called: the same rounding and
the same counted saturation on the same results, so the torques are bit-identical to composing
those helpers, at under half the time in CPython (the calls were most of the step).

Error against the float law: the square root's argument is exact to ½ LSB of Q20 plus the
gain error of 2A, so r is good to ~1e-6 rad/s; the torque error grows with the size of the
state (the J1 · a product of the largest accelerations in the envelope): measured worst
5.4e-3 N·m over 20 000 uniform random states of the whole envelope (|x| ≤ π, |Ω| ≤ 35 rad/s),
~1e-4 N·m in flight. tests/test_fixed_smooth.py checks ≤ 0.01 N·m with hypothesis-generated
states, steering angles and the envelope's corners, and that nothing saturates.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from firmware_py.config import MomentumConfig, RobotParams, SmoothGains
from firmware_py.control.base import AttitudeLaw, LawState, Reference
from firmware_py.control.fixed import (
    _SHIFT_CORIOLIS,
    _SHIFT_RATE_PRODUCT,
    _SHIFT_TORQUE,
    ACCEL_Q,
    ANGLE_Q,
    RATE_PRODUCT_Q,
    RATE_Q,
    TORQUE_LSB_NM,
    FixedLawState,
    QGain,
    no_integer_image,
)
from firmware_py.control.fixed_momentum import REST_UNSET, WHEEL_Q, FixedMomentumBudget
from firmware_py.control.smooth import MIN_ACCEL_RAD_S2, available_torque_nm
from firmware_py.errors import ConfigError
from firmware_py.fixedpoint import INT32_MAX, INT32_MIN, sat32, to_q
from firmware_py.model import AxisModel

_SQRT_SHIFT = 2 * RATE_Q - RATE_PRODUCT_Q        # r² Q20 << 26 → isqrt → Q23
# the step's constants: the rounding half of each fixed shift, 2ⁿ of each input format
_H_RATE_PRODUCT = 1 << (_SHIFT_RATE_PRODUCT - 1)
_H_CORIOLIS = 1 << (_SHIFT_CORIOLIS - 1)
_H_TORQUE = 1 << (_SHIFT_TORQUE - 1)
_ANGLE_SCALE = float(1 << ANGLE_Q)
_RATE_SCALE = float(1 << RATE_Q)
_ACCEL_SCALE = float(1 << ACCEL_Q)
_WHEEL_SCALE = float(1 << WHEEL_Q)
_AXES = (0, 1, 2)


def _q_round(g: QGain) -> tuple[int, int, int]:
    """A gain as (q, rounding half, shift): mul_q(g.q, v, g.shift) = (q·v + half) >> shift, saturated."""
    return g.q, (1 << (g.shift - 1)) if g.shift else 0, g.shift


_NO_CURVE = (0, 0, 0, 0, 0, 0)


class FixedSmoothState(FixedLawState):
    """FixedLawState plus the steering-dependent constants of σ: 2A (gain), b (Q23), e0 (Q28), A (Q12),
    and the steering angles they were computed at. ``axis_k`` holds the same constants per axis as the
    step reads them, (e0, A, 2A's q, its rounding half, its shift, b), set with them."""

    __slots__ = ("a_q", "axis_k", "b_q", "delta_seen", "dsig_q", "e0_q", "e1_q", "e1dot_q", "mom_q",
                 "om_q", "p_q", "ra_q", "rest_q", "rv_q", "sig_q", "two_a", "w_q")

    def __init__(self) -> None:
        super().__init__()
        self.two_a: list[QGain] = [QGain(0.0, 0, 0, 0)] * 3
        self.b_q = [0, 0, 0]
        self.e0_q = [0, 0, 0]
        self.a_q = [0, 0, 0]
        self.delta_seen = [math.nan, math.nan]
        self.axis_k: tuple[tuple[int, ...], ...] = (_NO_CURVE, _NO_CURVE, _NO_CURVE)
        # scratch of one step (the momentum budget works on all axes at once)
        self.e1_q = [0, 0, 0]
        self.e1dot_q = [0, 0, 0]
        self.sig_q = [0, 0, 0]          # σ, Q23
        self.dsig_q = [0, 0, 0]         # σ' ė1, Q12
        self.rv_q = [0, 0, 0]           # ẋ_d, Q23
        self.ra_q = [0, 0, 0]           # ẍ_d, Q12
        self.w_q = [0, 0, 0, 0]         # wheel speeds, Q15
        self.om_q = [0, 0, 0]           # Ω, Q23
        self.p_q = [0, 0, 0]            # the Coriolis rate products [Ωy Ωz, Ωx Ωz, Ωx Ωy], Q20
        self.mom_q = [0] * 8            # the momentum budget's M, M⁻¹ at the model last seen
        self.rest_q = [REST_UNSET] * 4  # the budget's filtered wheel speeds at rest, Q15

    def copy(self) -> FixedSmoothState:
        c = FixedSmoothState()
        c.j1_q[:] = self.j1_q
        c.c_q[:] = self.c_q
        c.j1_seen[:] = self.j1_seen
        c.c_seen[:] = self.c_seen
        c.two_a = list(self.two_a)
        c.b_q[:] = self.b_q
        c.e0_q[:] = self.e0_q
        c.a_q[:] = self.a_q
        c.axis_k = self.axis_k
        c.delta_seen[:] = self.delta_seen
        c.mom_q[:] = self.mom_q
        c.rest_q[:] = self.rest_q
        c.l_hat[:] = self.l_hat
        c.l_hat_q[:] = self.l_hat_q
        c.l_hat_seen[:] = self.l_hat_seen
        c.wheel_rest[:] = self.wheel_rest
        return c

    def reset(self) -> None:
        super().reset()
        for i in range(4):
            self.rest_q[i] = REST_UNSET


class FixedSmoothBacksteppingLaw(AttitudeLaw):
    """sbs in integer arithmetic (module docstring)."""

    name = "sbs"
    adaptive = False
    arithmetic = "fixed"

    def __init__(self, gains: SmoothGains, robot: RobotParams, body_box: bool = True,
                 momentum: MomentumConfig | None = None) -> None:
        try:
            self.g_e = QGain.make(gains.gamma / gains.lambda_, ANGLE_Q, ACCEL_Q)
            self.k2 = QGain.make(gains.k2, RATE_Q, ACCEL_Q)
        except ValueError as e:
            raise ConfigError(f"fixed-point law sbs (control.sbs): {e}") from e
        try:
            self.k1_angle = QGain.make(gains.k1, ANGLE_Q, RATE_Q)     # σ = k1 e1 on the line
            self.k1_rate = QGain.make(gains.k1, RATE_Q, ACCEL_Q)      # σ' ė1 = k1 ė1 on the line
        except ValueError as e:
            raise ConfigError(f"fixed-point law sbs (control.sbs): {e}") from e
        self.k1 = gains.k1
        self.robot = robot
        self.body_box = body_box
        self.fraction = gains.accel_fraction
        # the budget's constants; its M, M⁻¹ are requantized into the state with the model's
        self.budget = (FixedMomentumBudget(momentum, robot) if momentum is not None and momentum.enabled
                       else None)
        self.budget_flags = 0
        # the step's gains as (q, half, shift): σ, σ' ė1 on the line; Γ/Λ e1 and K2 e2 of the torque
        self._k_line = _q_round(self.k1_angle) + _q_round(self.k1_rate)
        self._k_torque = _q_round(self.g_e) + _q_round(self.k2)
        # the braking constants depend on the steering unless the body box fixes the authority; the
        # budget's M, M⁻¹ always do
        self._follow_steering = not body_box or self.budget is not None

    def new_state(self) -> FixedSmoothState:
        return FixedSmoothState()

    def _requantize(self, st: FixedSmoothState, model: AxisModel) -> None:
        st.requantize_model(model)
        d1, d2 = model.delta_rad[0], model.delta_rad[1]
        torque = available_torque_nm(self.robot, self.body_box, d1, d2)
        k1 = self.k1
        for i in range(3):
            a = self.fraction * torque[i] / model.j1[i]
            if a <= MIN_ACCEL_RAD_S2:   # no braking curve (as the float law): a_q = 0 marks it
                st.two_a[i] = QGain(0.0, 0, 0, 0)
                st.b_q[i] = st.e0_q[i] = st.a_q[i] = 0
                continue
            st.two_a[i] = QGain.make(2.0 * a, ANGLE_Q, RATE_PRODUCT_Q)
            st.b_q[i] = to_q(0.5 * a / k1, RATE_Q)
            st.e0_q[i] = to_q(0.5 * a / (k1 * k1), ANGLE_Q)
            st.a_q[i] = to_q(a, ACCEL_Q)
        st.axis_k = tuple(_NO_CURVE if st.a_q[i] == 0 else
                          (st.e0_q[i], st.a_q[i], *_q_round(st.two_a[i]), st.b_q[i])
                          for i in range(3))
        st.delta_seen[0] = d1
        st.delta_seen[1] = d2
        if self.budget is not None:
            self.budget.requantize(model, st.mom_q)

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        if not isinstance(st, FixedSmoothState):
            raise TypeError(f"fixed-point law sbs: expected a FixedSmoothState (law.new_state()), "
                            f"found {type(st).__name__}")
        if no_integer_image(x, xdot, ref):
            out[0] = out[1] = out[2] = math.nan
            return
        rx, rv, ra = ref.x, ref.xdot, ref.xddot
        j1, c = model.j1, model.coriolis
        js, cs, ds, dm = st.j1_seen, st.c_seen, st.delta_seen, model.delta_rad
        if (j1[0] != js[0] or j1[1] != js[1] or j1[2] != js[2]
                or c[0] != cs[0] or c[1] != cs[1] or c[2] != cs[2]
                or (self._follow_steering and (dm[0] != ds[0] or dm[1] != ds[1]))):
            self._requantize(st, model)
        # Straight-line integer code: every mul_q / add_sat / sub_sat / to_q of the reference
        # implementation (the module docstring's equations) written out, with the same rounding and
        # the same saturation (sat32, counted) on the same results, so the torques are bit-identical;
        # calls to those helpers were 3/4 of the step's time in CPython (cProfile). to_q is inlined as
        # round(v·2ⁿ) inside the open int32 range, the helper itself outside it (saturation, NaN).
        lo, hi = INT32_MIN, INT32_MAX
        s = xdot[0] * _RATE_SCALE
        wx = round(s) if lo < s < hi else to_q(xdot[0], RATE_Q)
        s = xdot[1] * _RATE_SCALE
        wy = round(s) if lo < s < hi else to_q(xdot[1], RATE_Q)
        s = xdot[2] * _RATE_SCALE
        wz = round(s) if lo < s < hi else to_q(xdot[2], RATE_Q)
        wq = st.om_q
        wq[0] = wx
        wq[1] = wy
        wq[2] = wz
        pq = st.p_q                                   # the Coriolis rate products, Q20
        v = (wy * wz + _H_RATE_PRODUCT) >> _SHIFT_RATE_PRODUCT
        pq[0] = v if lo <= v <= hi else sat32(v)
        v = (wx * wz + _H_RATE_PRODUCT) >> _SHIFT_RATE_PRODUCT
        pq[1] = v if lo <= v <= hi else sat32(v)
        v = (wx * wy + _H_RATE_PRODUCT) >> _SHIFT_RATE_PRODUCT
        pq[2] = v if lo <= v <= hi else sat32(v)
        qv, qa, e1s, e1ds, sq, dq = st.rv_q, st.ra_q, st.e1_q, st.e1dot_q, st.sig_q, st.dsig_q
        kaq, kah, kash, krq, krh, krsh = self._k_line
        axk = st.axis_k
        for i in _AXES:   # e1, ė1, σ (Q23) and σ' ė1 (Q12) of each axis into the scratch
            f = rv[i]
            s = f * _RATE_SCALE
            vd = round(s) if lo < s < hi else to_q(f, RATE_Q)
            qv[i] = vd
            f = ra[i]
            s = f * _ACCEL_SCALE
            qa[i] = round(s) if lo < s < hi else to_q(f, ACCEL_Q)
            f = rx[i]
            s = f * _ANGLE_SCALE
            e1 = round(s) if lo < s < hi else to_q(f, ANGLE_Q)
            f = x[i]
            s = f * _ANGLE_SCALE
            e1 -= round(s) if lo < s < hi else to_q(f, ANGLE_Q)
            if not lo <= e1 <= hi:
                e1 = sat32(e1)
            e1dot = vd - wq[i]
            if not lo <= e1dot <= hi:
                e1dot = sat32(e1dot)
            e1s[i] = e1
            e1ds[i] = e1dot
            e0, aq, taq, tah, tash, b = axk[i]
            ae1 = e1 if e1 >= 0 else -e1
            if aq == 0:                  # no braking curve: σ = 0, σ' = 0
                sq[i] = dq[i] = 0
            elif ae1 <= e0:              # the line σ = k1 e1, σ' ė1 = k1 ė1
                v = (kaq * e1 + kah) >> kash                                   # Q23
                sq[i] = v if lo <= v <= hi else sat32(v)
                v = (krq * e1dot + krh) >> krsh                                # Q12
                dq[i] = v if lo <= v <= hi else sat32(v)
            else:                        # the curve σ = sign(e1) (√(2A|e1|) − b), σ' ė1 = A ė1 / r
                v = (taq * ae1 + tah) >> tash                                  # r², Q20
                if not lo <= v <= hi:
                    v = sat32(v)
                r = math.isqrt(v << _SQRT_SHIFT)                               # Q23, ≥ A/k1 > 0
                if r > hi:
                    r = sat32(r)
                v = r - b
                if not lo <= v <= hi:
                    v = sat32(v)
                sq[i] = v if e1 >= 0 else -v
                num = aq * e1dot                                               # Q35 (64-bit)
                half = r >> 1
                v = (num + half) // r if num >= 0 else -((-num + half) // r)   # Q12, rounded
                dq[i] = v if lo <= v <= hi else sat32(v)
        bud = self.budget
        self.budget_flags = 0
        if bud is not None:
            mw = model.wheel_speed_rad_s
            w0, w1, w2, w3 = mw[0], mw[1], mw[2], mw[3]
            if (w0 + w1 + w2 + w3) * 0.0 == 0.0:   # measured (finite)
                qw = st.w_q
                s = w0 * _WHEEL_SCALE
                qw[0] = round(s) if lo < s < hi else to_q(w0, WHEEL_Q)
                s = w1 * _WHEEL_SCALE
                qw[1] = round(s) if lo < s < hi else to_q(w1, WHEEL_Q)
                s = w2 * _WHEEL_SCALE
                qw[2] = round(s) if lo < s < hi else to_q(w2, WHEEL_Q)
                s = w3 * _WHEEL_SCALE
                qw[3] = round(s) if lo < s < hi else to_q(w3, WHEEL_Q)
                self.budget_flags = bud.apply(st.mom_q, st.rest_q, wx, wy, qw, qv, qa, sq, dq)
        geq, geh, gesh, k2q, k2h, k2sh = self._k_torque
        j1q, cq = st.j1_q, st.c_q
        for i in _AXES:   # a = Γ/Λ e1 + K2 e2 − c p + ẍ_d + σ' ė1,  u = J1 a (Q20.11)
            e2 = e1ds[i] + sq[i]
            if not lo <= e2 <= hi:
                e2 = sat32(e2)
            a = (geq * e1s[i] + geh) >> gesh
            if not lo <= a <= hi:
                a = sat32(a)
            v = (k2q * e2 + k2h) >> k2sh
            if not lo <= v <= hi:
                v = sat32(v)
            a += v
            if not lo <= a <= hi:
                a = sat32(a)
            v = (cq[i] * pq[i] + _H_CORIOLIS) >> _SHIFT_CORIOLIS
            if not lo <= v <= hi:
                v = sat32(v)
            a -= v
            if not lo <= a <= hi:
                a = sat32(a)
            a += qa[i]
            if not lo <= a <= hi:
                a = sat32(a)
            a += dq[i]
            if not lo <= a <= hi:
                a = sat32(a)
            v = (j1q[i] * a + _H_TORQUE) >> _SHIFT_TORQUE
            if not lo <= v <= hi:
                v = sat32(v)
            out[i] = v * TORQUE_LSB_NM


__all__ = ["FixedSmoothBacksteppingLaw", "FixedSmoothState"]
