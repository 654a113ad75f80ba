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
Everything else is saturating int32 arithmetic from :mod:`firmware_py.fixedpoint`.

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
from firmware_py.fixedpoint import add_sat, mul_q, sat32, sub_sat, to_q
from firmware_py.model import AxisModel

_SQRT_SHIFT = 2 * RATE_Q - RATE_PRODUCT_Q        # r² Q20 << 26 → isqrt → Q23


class FixedSmoothState(FixedLawState):
    """FixedLawState plus the steering-dependent constants of σ: 2A (gain), b (Q23), e0 (Q28), A (Q12),
    and the steering angles they were computed at."""

    __slots__ = ("a_q", "b_q", "delta_seen", "dsig_q", "e0_q", "e1_q", "e1dot_q", "mom_q", "ra_q",
                 "rest_q", "rv_q", "sig_q", "two_a", "w_q")

    def __init__(self) -> None:
        super().__init__()
        self.two_a: list[QGain] = [QGain(0.0, 0, 0, 0)] * 3
        self.b_q = [0, 0, 0]
        self.e0_q = [0, 0, 0]
        self.a_q = [0, 0, 0]
        self.delta_seen = [math.nan, math.nan]
        # scratch of one step (the momentum budget works on all axes at once)
        self.e1_q = [0, 0, 0]
        self.e1dot_q = [0, 0, 0]
        self.sig_q = [0, 0, 0]          # σ, Q23
        self.dsig_q = [0, 0, 0]         # σ' ė1, Q12
        self.rv_q = [0, 0, 0]           # ẋ_d, Q23
        self.ra_q = [0, 0, 0]           # ẍ_d, Q12
        self.w_q = [0, 0, 0, 0]         # wheel speeds, Q15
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
                or ((not self.body_box or self.budget is not None) and (dm[0] != ds[0] or dm[1] != ds[1]))):
            self._requantize(st, model)
        wx = to_q(xdot[0], RATE_Q)
        wy = to_q(xdot[1], RATE_Q)
        wz = to_q(xdot[2], RATE_Q)
        p0 = mul_q(wy, wz, _SHIFT_RATE_PRODUCT)
        p1 = mul_q(wx, wz, _SHIFT_RATE_PRODUCT)
        p2 = mul_q(wx, wy, _SHIFT_RATE_PRODUCT)
        qv, qa = st.rv_q, st.ra_q
        qv[0], qv[1], qv[2] = to_q(rv[0], RATE_Q), to_q(rv[1], RATE_Q), to_q(rv[2], RATE_Q)
        qa[0], qa[1], qa[2] = to_q(ra[0], ACCEL_Q), to_q(ra[1], ACCEL_Q), to_q(ra[2], ACCEL_Q)
        self._command(st, 0, to_q(rx[0], ANGLE_Q), to_q(x[0], ANGLE_Q), wx)
        self._command(st, 1, to_q(rx[1], ANGLE_Q), to_q(x[1], ANGLE_Q), wy)
        self._command(st, 2, to_q(rx[2], ANGLE_Q), to_q(x[2], ANGLE_Q), wz)
        b = self.budget
        mw = model.wheel_speed_rad_s
        self.budget_flags = 0
        if b is not None and (mw[0] + mw[1] + mw[2] + mw[3]) * 0.0 == 0.0:   # measured (finite)
            qw = st.w_q
            qw[0], qw[1] = to_q(mw[0], WHEEL_Q), to_q(mw[1], WHEEL_Q)
            qw[2], qw[3] = to_q(mw[2], WHEEL_Q), to_q(mw[3], WHEEL_Q)
            self.budget_flags = b.apply(st.mom_q, st.rest_q, wx, wy, qw, qv, qa, st.sig_q, st.dsig_q)
        out[0] = self._torque(st, 0, p0) * TORQUE_LSB_NM
        out[1] = self._torque(st, 1, p1) * TORQUE_LSB_NM
        out[2] = self._torque(st, 2, p2) * TORQUE_LSB_NM

    def _command(self, st: FixedSmoothState, i: int, xd: int, xi: int, wi: int) -> None:
        """e1, ė1, σ (Q23) and σ' ė1 (Q12) of axis i into the state's scratch (integers only)."""
        e1 = sub_sat(xd, xi)
        e1dot = sub_sat(st.rv_q[i], wi)
        st.e1_q[i] = e1
        st.e1dot_q[i] = e1dot
        ae1 = e1 if e1 >= 0 else -e1
        if ae1 <= st.e0_q[i] or st.a_q[i] == 0:     # the line σ = k1 e1 (a_q = 0: no braking curve)
            if st.a_q[i] == 0:
                sig = dsig_e1dot = 0
            else:
                ka, kr = self.k1_angle, self.k1_rate
                sig = mul_q(ka.q, e1, ka.shift)                                        # Q23
                dsig_e1dot = mul_q(kr.q, e1dot, kr.shift)                              # Q12
        else:
            ta = st.two_a[i]
            r2 = mul_q(ta.q, ae1, ta.shift)                                            # Q20
            r = sat32(math.isqrt(r2 << _SQRT_SHIFT))                                   # Q23, ≥ A/k1 > 0
            s = sub_sat(r, st.b_q[i])
            sig = s if e1 >= 0 else -s
            num = st.a_q[i] * e1dot                                                    # Q35 (64-bit)
            half = r >> 1
            dsig_e1dot = sat32((num + half) // r if num >= 0 else -((-num + half) // r))  # Q12
        st.sig_q[i] = sig
        st.dsig_q[i] = dsig_e1dot

    def _torque(self, st: FixedSmoothState, i: int, p: int) -> int:
        """Torque of axis i in Q20.11 from the scratch (σ possibly clipped by the budget)."""
        e1 = st.e1_q[i]
        e2 = add_sat(st.e1dot_q[i], st.sig_q[i])
        ge, k2 = self.g_e, self.k2
        a = add_sat(mul_q(ge.q, e1, ge.shift), mul_q(k2.q, e2, k2.shift))
        a = sub_sat(a, mul_q(st.c_q[i], p, _SHIFT_CORIOLIS))
        a = add_sat(add_sat(a, st.ra_q[i]), st.dsig_q[i])
        return mul_q(st.j1_q[i], a, _SHIFT_TORQUE)


__all__ = ["FixedSmoothBacksteppingLaw", "FixedSmoothState"]
