"""Integer (fixed-point) versions of the PD, PD+FL, backstepping and adaptive backstepping laws.

Same :class:`~firmware_py.control.base.AttitudeLaw` interface and the same equations as
pd.py / backstepping.py. Every law is written in one form, per axis i::

    a_i = k_e · e1 + k_ė · ė1 [− c_i · p_i + ẍ_d]  [− L̂_i]        (rad/s²)
    u_i = J1_i · a_i                                             (N·m)
    p   = [Ωy Ωz, Ωx Ωz, Ωx Ωy]

    PD:    k_e = k_p,              k_ė = k_d                (no Coriolis, no ẍ_d, no L̂)
    PD+FL: k_e = k_p,              k_ė = k_d                (no L̂)
    BS:    k_e = Γ/Λ + K1 K2,      k_ė = K1 + K2            (since K2 e2 = K2 ė1 + K1 K2 e1)
    ABS:   as BS, then e2 = ė1 + K1 e1,  L̂ ← clamp(L̂ + g_L e2, ±L̂_max),  g_L = −T Λ/Σ

Boundary: the float inputs are quantized once (round to nearest, saturating) to the formats
below, and the torque is converted back to float N·m; on a microcontroller both would be
integers. The step itself uses only int32 values and the saturating operations of
:mod:`firmware_py.fixedpoint` — no division, no float. Gains and products of gains are
precomputed at construction, each in its own format Q(31−n).n with the most fractional bits
n that fit int32 (:class:`QGain`); every multiply's shift is precomputed too.

Q formats (n fractional bits of an int32; range ±2³¹⁻ⁿ, LSB 2⁻ⁿ)::

    quantity            format     range                LSB
    angle, e1           Q3.28      ±8 rad               3.7e-9 rad
    rate, ė1, e2        Q8.23      ±256 rad/s           1.2e-7 rad/s
    rate product p      Q11.20     ±2048 rad²/s²        9.5e-7
    acceleration a, ẍ_d Q19.12     ±524288 rad/s²       2.4e-4 rad/s²
    J1                  Q2.29      ±4 kg·m²             1.9e-9 kg·m²
    coriolis J2/J1      Q2.29      ±4                   1.9e-9
    torque u            Q20.11     ±1048576 N·m         4.9e-4 N·m
    L̂                   Q9.22      ±512 rad/s²          2.4e-7 rad/s²

L̂ lives in :class:`FixedLawState` as integers (``l_hat_q``); ``l_hat`` holds its exact float
image for telemetry. A caller that seeds ``l_hat`` (floats) is noticed by comparison and
requantized. J1 and J2/J1 of the :class:`~firmware_py.model.AxisModel` are quantized into the
state too, and requantized only when the model's values change (steering); the check is six
float comparisons, the requantization is off the common path.

Flight envelope (:class:`FlightEnvelope`): |x|, |x_d| ≤ π; |Ω_i|, |ẋ_d,i| ≤ W = imu.max_rate_rad_s
(35 rad/s); |ẍ_d| ≤ 1000 rad/s²; |L̂| ≤ l_hat_limit_rad_s2; 0 < J1 ≤ 2.5 kg·m²; |J2/J1| ≤ 2.
With E1 = 2π, Ė1 = 2W, P = W², the magnitudes inside it are bounded by the triangle inequality::

    |a| ≤ A = |k_e| E1 + |k_ė| Ė1 + C P + ẍ_max + L̂_max,   |u| ≤ J1_max A
    |e2| ≤ Ė1 + K1 E1,   |L̂ + g_L e2| ≤ L̂_max + |g_L| (Ė1 + K1 E1)

and every partial sum is bounded by the same sum. Construction (:func:`envelope_magnitudes`)
checks each bound against its format and raises ConfigError if the configured gains or rate
limit would overflow, so inside the envelope no operation saturates (paper gains, bs: A ≈ 3.6e5
of 5.2e5 rad/s², |u| ≤ 8.9e5 of 1.05e6 N·m). Outside it every result saturates to the end of its
int32 range — never wraps — and is counted in ``fixedpoint.SATURATION``.

Error bound against the float law (:func:`torque_error_bound_nm`), per axis, inside the
envelope. With h_n = 2⁻⁽ⁿ⁺¹⁾ the half-LSB of format n, ε_g the quantization error of gain g::

    δe1 ≤ 2 h_28,   δė1 ≤ 2 h_23,   δp ≤ 2 W h_23 + h_23² + h_20
    δa ≤ ε_ke E1 + |k_e| δe1 + h_12                      (k_e e1 term)
       + ε_kė Ė1 + |k_ė| δė1 + h_12                      (k_ė ė1 term)
       + [h_29 P + (C + h_29) δp + h_12 + h_12]          (Coriolis term, ẍ_d; FL/BS/ABS)
       + [h_22 + h_12]                                    (L̂ requantized to Q12; BS/ABS)
    |u_fixed − u_float| ≤ h_29 A + (J1_max + h_29) δa + h_11 + 8·2⁻⁵³ J1_max A   (float rounding)

With the config's gains and J1_max = 2.5 kg·m² this is 3.0e-3 N·m (bs), 1.9e-3 (abs), 1.5e-3 (fl),
0.9e-3 (pd): at least 3× below the 0.01 N·m requirement (the observed worst is ~1.2e-3, bs).
tests/test_fixed_law.py checks the bound, and that hypothesis-generated states and the envelope's
corners never exceed it nor saturate anything.
"""

from __future__ import annotations

import math
from collections.abc import Callable, MutableSequence, Sequence
from dataclasses import dataclass

from firmware_py.config import BacksteppingGains, Config, PDGains
from firmware_py.control.base import AttitudeLaw, LawState, Reference
from firmware_py.errors import ConfigError
from firmware_py.fixedpoint import add_sat, best_frac_bits, mul_q, q_max, rshift_round, sub_sat, to_q
from firmware_py.model import AxisModel

ANGLE_Q = 28
RATE_Q = 23
RATE_PRODUCT_Q = 20
ACCEL_Q = 12
J1_Q = 29
CORIOLIS_Q = 29
TORQUE_Q = 11
LHAT_Q = 22

TORQUE_LSB_NM = 2.0**-TORQUE_Q
LHAT_LSB_RAD_S2 = 2.0**-LHAT_Q
TORQUE_MAX_NM = q_max(TORQUE_Q)

# Fixed shifts between formats.
_SHIFT_RATE_PRODUCT = 2 * RATE_Q - RATE_PRODUCT_Q       # Ω·Ω (Q23·Q23) → Q20
_SHIFT_CORIOLIS = CORIOLIS_Q + RATE_PRODUCT_Q - ACCEL_Q  # c·p (Q29·Q20) → Q12
_SHIFT_TORQUE = J1_Q + ACCEL_Q - TORQUE_Q                # J1·a (Q29·Q12) → Q11
_SHIFT_LHAT = LHAT_Q - ACCEL_Q                           # L̂ Q22 → Q12

FORMATS: dict[str, int] = {
    "angle": ANGLE_Q, "rate": RATE_Q, "rate_product": RATE_PRODUCT_Q, "accel": ACCEL_Q,
    "j1": J1_Q, "coriolis": CORIOLIS_Q, "torque": TORQUE_Q, "l_hat": LHAT_Q,
}


def _half(frac_bits: int) -> float:
    return 2.0 ** -(frac_bits + 1)


@dataclass(frozen=True)
class FlightEnvelope:
    """Bounds on every input of a step inside which no fixed-point operation may saturate."""

    angle_rad: float = math.pi
    rate_rad_s: float = 35.0
    ref_accel_rad_s2: float = 1000.0
    l_hat_rad_s2: float = 50.0
    j1_max_kgm2: float = 2.5
    coriolis_max: float = 2.0

    @classmethod
    def from_config(cls, cfg: Config, l_hat_limit_rad_s2: float) -> FlightEnvelope:
        return cls(rate_rad_s=cfg.imu.max_rate_rad_s, l_hat_rad_s2=l_hat_limit_rad_s2)


@dataclass(frozen=True)
class QGain:
    """A constant in its own format: value ≈ q · 2⁻ⁿ, and the shift that lands its product in ``out``."""

    value: float
    q: int
    frac: int
    shift: int

    @classmethod
    def make(cls, value: float, in_frac: int, out_frac: int, max_frac: int = 48) -> QGain:
        n = best_frac_bits(value, max_frac)
        if n + in_frac < out_frac:  # the product (Q·.n+in) is only ever shifted right into Q·.out
            raise ValueError(f"constant {value!r} needs a left shift into Q.{out_frac}")
        q = round(value * 2.0**n)
        return cls(value, q, n, n + in_frac - out_frac)

    @property
    def error(self) -> float:
        """|dequantized − exact| (≤ half an LSB of the gain's format)."""
        return abs(self.q * 2.0**-self.frac - self.value)

    @property
    def dequantized(self) -> float:
        return self.q * 2.0**-self.frac


class FixedLawState(LawState):
    """L̂ as Q9.22 integers plus the quantized model last seen (J1 in Q2.29, J2/J1 in Q2.29).

    ``l_hat`` (inherited, floats) is always the exact image of ``l_hat_q``; writing floats into it
    (seeding) is detected on the next step and requantized. :meth:`copy` copies everything, so a
    replay can restart from a copied state.
    """

    __slots__ = ("c_q", "c_seen", "j1_q", "j1_seen", "l_hat_q", "l_hat_seen")

    def __init__(self) -> None:
        super().__init__()
        self.l_hat_q = [0, 0, 0]
        self.l_hat_seen = [0.0, 0.0, 0.0]
        self.j1_q = [0, 0, 0]
        self.c_q = [0, 0, 0]
        nan = math.nan  # never equal: forces quantization of the first model seen
        self.j1_seen = [nan, nan, nan]
        self.c_seen = [nan, nan, nan]

    def copy(self) -> FixedLawState:
        c = FixedLawState()
        c.l_hat[:] = self.l_hat
        c.wheel_rest[:] = self.wheel_rest
        c.l_hat_q[:] = self.l_hat_q
        c.l_hat_seen[:] = self.l_hat_seen
        c.j1_q[:] = self.j1_q
        c.c_q[:] = self.c_q
        c.j1_seen[:] = self.j1_seen
        c.c_seen[:] = self.c_seen
        return c

    def reset(self) -> None:
        super().reset()
        for i in range(3):
            self.l_hat_q[i] = 0
            self.l_hat_seen[i] = 0.0

    def requantize_model(self, model: AxisModel) -> None:
        """Quantize J1 and J2/J1 (off the hot path: only when the model's values changed)."""
        for i in range(3):
            self.j1_q[i] = to_q(model.j1[i], J1_Q)
            self.c_q[i] = to_q(model.coriolis[i], CORIOLIS_Q)
            self.j1_seen[i] = model.j1[i]
            self.c_seen[i] = model.coriolis[i]

    def requantize_l_hat(self) -> None:
        """Take floats a caller wrote into ``l_hat`` as the new integer estimate."""
        for i in range(3):
            self.l_hat_q[i] = to_q(self.l_hat[i], LHAT_Q)
            self.l_hat[i] = self.l_hat_q[i] * LHAT_LSB_RAD_S2
            self.l_hat_seen[i] = self.l_hat[i]


def no_integer_image(x: Sequence[float], xdot: Sequence[float], ref: Reference) -> bool:
    """The fixed-point laws' input boundary: True when the state or reference holds a NaN (or both
    +inf and −inf), which has no integer image; the law then answers a NaN torque, which the
    caller's clamp zeroes. One sum s = Σ x + ẋ + x_d + ẋ_d + ẍ_d, and s ≠ s exactly for NaN."""
    rx, rv, ra = ref.x, ref.xdot, ref.xddot
    s = (x[0] + x[1] + x[2] + xdot[0] + xdot[1] + xdot[2] + rx[0] + rx[1] + rx[2]
         + rv[0] + rv[1] + rv[2] + ra[0] + ra[1] + ra[2])
    return s != s


class FixedAttitudeLaw(AttitudeLaw):
    """The common integer law a = k_e e1 + k_ė ė1 [− c p + ẍ_d] [− L̂], u = J1 a (module docstring)."""

    arithmetic = "fixed"
    feedback_linearize = False
    uses_l_hat = False

    def __init__(self, k_e: float, k_edot: float, envelope: FlightEnvelope, *, k1: float = 0.0,
                 adapt_gain: float = 0.0, l_hat_limit_rad_s2: float = 0.0, gain_names: str = "") -> None:
        self.envelope = envelope
        self.gain_names = gain_names
        try:
            self.k_e = QGain.make(k_e, ANGLE_Q, ACCEL_Q)
            self.k_edot = QGain.make(k_edot, RATE_Q, ACCEL_Q)
            self.k1 = QGain.make(k1, ANGLE_Q, RATE_Q)
            self.adapt_gain = QGain.make(adapt_gain, RATE_Q, LHAT_Q)
        except ValueError as e:
            raise ConfigError(f"fixed-point law {self.name} ({gain_names}): {e}") from e
        self.l_hat_limit_q = to_q(l_hat_limit_rad_s2, LHAT_Q)
        self.l_hat_limit = l_hat_limit_rad_s2
        check_envelope(self)

    def new_state(self) -> FixedLawState:
        return FixedLawState()

    def step(self, x: Sequence[float], xdot: Sequence[float], ref: Reference, model: AxisModel,
             st: LawState, out: MutableSequence[float]) -> None:
        if not isinstance(st, FixedLawState):
            raise TypeError(f"fixed-point law {self.name}: expected a FixedLawState (law.new_state()), "
                            f"found {type(st).__name__}")
        if no_integer_image(x, xdot, ref):
            out[0] = out[1] = out[2] = math.nan
            return
        rx, rv, ra = ref.x, ref.xdot, ref.xddot
        j1, c = model.j1, model.coriolis
        js, cs = st.j1_seen, st.c_seen
        if (j1[0] != js[0] or j1[1] != js[1] or j1[2] != js[2]
                or c[0] != cs[0] or c[1] != cs[1] or c[2] != cs[2]):
            st.requantize_model(model)
        lh, ls = st.l_hat, st.l_hat_seen
        if lh[0] != ls[0] or lh[1] != ls[1] or lh[2] != ls[2]:
            st.requantize_l_hat()
        # Boundary: quantize the inputs once.
        wx = to_q(xdot[0], RATE_Q)
        wy = to_q(xdot[1], RATE_Q)
        wz = to_q(xdot[2], RATE_Q)
        # From here on: int32 values and saturating operations only.
        if self.feedback_linearize:
            p0 = mul_q(wy, wz, _SHIFT_RATE_PRODUCT)
            p1 = mul_q(wx, wz, _SHIFT_RATE_PRODUCT)
            p2 = mul_q(wx, wy, _SHIFT_RATE_PRODUCT)
        else:
            p0 = p1 = p2 = 0
        out[0] = self._axis(st, 0, to_q(rx[0], ANGLE_Q), to_q(x[0], ANGLE_Q), to_q(rv[0], RATE_Q), wx, p0,
                            to_q(ra[0], ACCEL_Q)) * TORQUE_LSB_NM
        out[1] = self._axis(st, 1, to_q(rx[1], ANGLE_Q), to_q(x[1], ANGLE_Q), to_q(rv[1], RATE_Q), wy, p1,
                            to_q(ra[1], ACCEL_Q)) * TORQUE_LSB_NM
        out[2] = self._axis(st, 2, to_q(rx[2], ANGLE_Q), to_q(x[2], ANGLE_Q), to_q(rv[2], RATE_Q), wz, p2,
                            to_q(ra[2], ACCEL_Q)) * TORQUE_LSB_NM
        if self.adaptive:  # boundary: the exact float image of L̂ for telemetry
            lq = st.l_hat_q
            lh[0] = ls[0] = lq[0] * LHAT_LSB_RAD_S2
            lh[1] = ls[1] = lq[1] * LHAT_LSB_RAD_S2
            lh[2] = ls[2] = lq[2] * LHAT_LSB_RAD_S2

    def _axis(self, st: FixedLawState, i: int, xd: int, xi: int, xd_dot: int, wi: int, p: int,
              xd_ddot: int) -> int:
        """Torque of axis i in Q20.11 from quantized inputs; advances L̂_i for the adaptive law.

        Integer-only: int32 values, saturating add/sub/mul with precomputed shifts, no division.
        """
        ke, kd = self.k_e, self.k_edot
        e1 = sub_sat(xd, xi)
        e1dot = sub_sat(xd_dot, wi)
        a = add_sat(mul_q(ke.q, e1, ke.shift), mul_q(kd.q, e1dot, kd.shift))
        if self.feedback_linearize:
            a = add_sat(sub_sat(a, mul_q(st.c_q[i], p, _SHIFT_CORIOLIS)), xd_ddot)
        if self.uses_l_hat:
            a = sub_sat(a, rshift_round(st.l_hat_q[i], _SHIFT_LHAT))
        u = mul_q(st.j1_q[i], a, _SHIFT_TORQUE)
        if self.adaptive:
            k1, g = self.k1, self.adapt_gain
            e2 = add_sat(e1dot, mul_q(k1.q, e1, k1.shift))
            v = add_sat(st.l_hat_q[i], mul_q(g.q, e2, g.shift))
            lim = self.l_hat_limit_q
            v = lim if v > lim else (-lim if v < -lim else v)
            st.l_hat_q[i] = v
        return u


class FixedPDLaw(FixedAttitudeLaw):
    """PD in fixed point: u = J1 (k_d ė1 + k_p e1)."""

    name = "pd"

    def __init__(self, gains: PDGains, envelope: FlightEnvelope) -> None:
        super().__init__(gains.kp, gains.kd, envelope, gain_names="control.pd.kp, control.pd.kd")


class FixedFeedbackLinearizedPDLaw(FixedPDLaw):
    """PD + FL in fixed point: u = J1 (−f(ẋ) + ẍ_d + k_d ė1 + k_p e1)."""

    name = "fl"
    feedback_linearize = True


class FixedBacksteppingLaw(FixedAttitudeLaw):
    """Backstepping in fixed point, constant L̂: u = J1 ((Γ/Λ + K1K2) e1 + (K1 + K2) ė1 − f − L̂ + ẍ_d)."""

    name = "bs"
    feedback_linearize = True
    uses_l_hat = True
    section = "bs"

    def __init__(self, gains: BacksteppingGains, period_s: float, envelope: FlightEnvelope) -> None:
        ag = -period_s * gains.lambda_ / gains.sigma if self.adaptive else 0.0
        s = self.section
        super().__init__(gains.gamma / gains.lambda_ + gains.k1 * gains.k2, gains.k1 + gains.k2, envelope,
                         k1=gains.k1, adapt_gain=ag, l_hat_limit_rad_s2=gains.l_hat_limit_rad_s2,
                         gain_names=f"control.{s}.k1, .k2, .gamma, .lambda, .sigma, .l_hat_limit_rad_s2")


class FixedAdaptiveBacksteppingLaw(FixedBacksteppingLaw):
    """Adaptive backstepping in fixed point: as bs, then L̂ ← clamp(L̂ − T Λ/Σ e2, ±L̂_max)."""

    name = "abs"
    adaptive = True
    section = "abs"


def _envelope(cfg: Config, gains: BacksteppingGains | None = None) -> FlightEnvelope:
    return FlightEnvelope.from_config(cfg, gains.l_hat_limit_rad_s2 if gains is not None else 0.0)


FIXED_LAW_FACTORIES: dict[str, Callable[[Config], FixedAttitudeLaw]] = {
    "pd": lambda cfg: FixedPDLaw(cfg.control.pd, _envelope(cfg)),
    "fl": lambda cfg: FixedFeedbackLinearizedPDLaw(cfg.control.pd, _envelope(cfg)),
    "bs": lambda cfg: FixedBacksteppingLaw(cfg.control.bs, cfg.control.period_s,
                                           _envelope(cfg, cfg.control.bs)),
    "abs": lambda cfg: FixedAdaptiveBacksteppingLaw(cfg.control.abs, cfg.control.period_s,
                                                    _envelope(cfg, cfg.control.abs)),
}


def make_fixed_law(name: str, cfg: Config) -> FixedAttitudeLaw:
    """The fixed-point implementation of law ``name`` (control.arithmetic = "fixed")."""
    try:
        factory = FIXED_LAW_FACTORIES[name]
    except KeyError:
        known = ", ".join(FIXED_LAW_FACTORIES)
        raise ConfigError(f"control.arithmetic = \"fixed\": law {name!r} has no fixed-point "
                          f"implementation (available: {known})") from None
    return factory(cfg)


def envelope_magnitudes(law: FixedAttitudeLaw) -> dict[str, tuple[float, int]]:
    """Worst-case |value| of every intermediate inside the law's envelope, with its format.

    Triangle-inequality bounds (module docstring), padded by the quantization of the inputs.
    """
    env = law.envelope
    pad = 1e-6
    e1 = 2.0 * env.angle_rad + pad
    e1dot = 2.0 * env.rate_rad_s + pad
    p = env.rate_rad_s**2 + pad if law.feedback_linearize else 0.0
    ke, kd = abs(law.k_e.dequantized), abs(law.k_edot.dequantized)
    a = ke * e1 + kd * e1dot + 2.0 ** -ACCEL_Q * 8
    if law.feedback_linearize:
        a += env.coriolis_max * p + env.ref_accel_rad_s2
    if law.uses_l_hat:
        a += env.l_hat_rad_s2
    m: dict[str, tuple[float, int]] = {
        "angle": (env.angle_rad, ANGLE_Q), "e1": (e1, ANGLE_Q), "rate": (env.rate_rad_s, RATE_Q),
        "e1dot": (e1dot, RATE_Q), "rate_product": (p, RATE_PRODUCT_Q),
        "ref_accel": (env.ref_accel_rad_s2, ACCEL_Q), "accel": (a, ACCEL_Q),
        "j1": (env.j1_max_kgm2, J1_Q), "coriolis": (env.coriolis_max, CORIOLIS_Q),
        "torque": (env.j1_max_kgm2 * a, TORQUE_Q), "l_hat": (env.l_hat_rad_s2, LHAT_Q),
    }
    if law.adaptive:
        e2 = e1dot + abs(law.k1.dequantized) * e1
        m["k1_e1"] = (abs(law.k1.dequantized) * e1, RATE_Q)
        m["e2"] = (e2, RATE_Q)
        m["l_hat_update"] = (env.l_hat_rad_s2 + abs(law.adapt_gain.dequantized) * e2, LHAT_Q)
    return m


def check_envelope(law: FixedAttitudeLaw) -> None:
    """Raise ConfigError when some intermediate could overflow its format inside the envelope."""
    for key, (mag, frac) in envelope_magnitudes(law).items():
        lim = q_max(frac)
        if not mag < lim:
            env = law.envelope
            raise ConfigError(
                f"fixed-point law {law.name}: inside the flight envelope |{key}| can reach {mag:.6g}, beyond "
                f"its format Q{31 - frac}.{frac} limit {lim:.6g} (gains {law.gain_names}; envelope "
                f"imu.max_rate_rad_s = {env.rate_rad_s:g}, |L_hat| <= {env.l_hat_rad_s2:g})")


def torque_error_bound_nm(law: FixedAttitudeLaw) -> float:
    """Analytic worst-case |u_fixed − u_float| per axis (N·m) inside the envelope (module docstring)."""
    env = law.envelope
    h = _half
    e1, e1dot = 2.0 * env.angle_rad, 2.0 * env.rate_rad_s
    w = env.rate_rad_s
    de1, de1dot = 2 * h(ANGLE_Q), 2 * h(RATE_Q)
    da = (law.k_e.error * e1 + abs(law.k_e.dequantized) * de1 + h(ACCEL_Q)
          + law.k_edot.error * e1dot + abs(law.k_edot.dequantized) * de1dot + h(ACCEL_Q))
    if law.feedback_linearize:
        dp = 2 * w * h(RATE_Q) + h(RATE_Q) ** 2 + h(RATE_PRODUCT_Q)
        da += h(CORIOLIS_Q) * w * w + (env.coriolis_max + h(CORIOLIS_Q)) * dp + 2 * h(ACCEL_Q)
    if law.uses_l_hat:
        da += h(LHAT_Q) + h(ACCEL_Q)
    a = envelope_magnitudes(law)["accel"][0]
    j1 = env.j1_max_kgm2
    return h(J1_Q) * a + (j1 + h(J1_Q)) * da + h(TORQUE_Q) + 8 * 2.0**-53 * j1 * a


def l_hat_update_error_bound(law: FixedAttitudeLaw) -> float:
    """Worst-case |ΔL̂_fixed − ΔL̂_float| of one adaptive update (rad/s²), same L̂ before it."""
    env = law.envelope
    h = _half
    e1, e1dot = 2.0 * env.angle_rad, 2.0 * env.rate_rad_s
    k1 = law.k1
    de2 = 2 * h(RATE_Q) + k1.error * e1 + abs(k1.dequantized) * 2 * h(ANGLE_Q) + h(RATE_Q)
    e2 = e1dot + abs(k1.dequantized) * e1
    g = law.adapt_gain
    # product rounding + quantization of a seeded float L̂
    return g.error * e2 + abs(g.dequantized) * de2 + 2 * h(LHAT_Q)
