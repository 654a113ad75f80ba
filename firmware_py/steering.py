"""Steering reconfiguration in flight: steering angles that maximize control authority.

The paper (Sec. VI) proposes "changing the wheel steering configuration on-the-fly to increase
the control authority about the instantaneous axis of rotation". Roll/pitch torque comes from
the hub motors through the Jacobian (docs/design.md §4), which depends on the steering angles δ1, δ2::

    [τx, τy] = [[2 sin δ1, −2 sin δ2], [−2 cos δ1, 2 cos δ2]] · [τ1, τ2],   |τ1|, |τ2| ≤ τ_hub

and so does J1 (``AxisModel.update``). Yaw (τz = 4 τδ, J1z = J_Bzz) does not depend on δ.

Authority metric
----------------
Along a unit direction e = (ex, ey) of roll/pitch *acceleration*, the authority is the largest
k ≥ 0 (rad/s²) such that the body torque τ = J1(δ) ⊙ (k e) is feasible: hub torques
A(δ) τ (the :class:`~firmware_py.model.Allocator` inverse) within ±τ_hub and, when a per-axis
body-torque box is imposed (the paper's ±32.1521 N·m), |τx|, |τy| ≤ box::

    k(δ, e) = min(τ_hub / ‖A(δ) (J1 ⊙ e)‖∞,  box / ‖J1 ⊙ e‖∞)

(0 at a singular configuration |sin(δ1 − δ2)| < MIN_SIN_DELTA_DIFF). The offline study that
turns both angles freely onto the demand (``hil/studies/steering_choice.py``) uses the same metric.

In the firmware: yaw-neutral spread reconfiguration (:class:`SpreadReconfig`)
----------------------------------------------------------------------------
Module m turns about the body z axis; its joint torque τ_m acts +τ_m on the body and −τ_m on the
module (the paper's τz = 4 τδ), and the encoder reads the module angle relative to the body::

    J_m (Ω̇z + δ̈_m) = −τ_m,        (J_z − 4 J_m) Ω̇z = g_z + Σ τ_m

so without an external yaw torque J_z ψ̇ + J_m Σ δ̇_m is conserved: turning the *mean* angle
δ̄ = Σ δ_m / 4 by Δ costs a yaw error Δψ = −4 J_m Δ / J_z (2.5° for Δ = 45° with J_m = 0.02 kg·m²).
Rotating the authority diamond in flight is therefore not free; only the *spread* σ = δ1 − δ2 is.
The firmware adds a spread torque τσ with opposite signs on the two pairs::

    τ_1 = τ_3 = τδ − τσ,   τ_2 = τ_4 = τδ + τσ
    ⇒  Σ τ_m = 4 τδ (the net yaw reaction of τσ is exactly 0),   J_m σ̈ = 2 τσ,   J_m δ̄̈ = −τδ − J_m Ω̇z

(δ1 = (δ_1 + δ_3)/2, δ2 = (δ_2 + δ_4)/2), so σ is decoupled from yaw and δ̄ stays the yaw law's.
With δ1,2 = δ̄ ± s (s = σ/2) the Jacobian columns give c1 + c2 = 4 sin s (cos δ̄, sin δ̄) and
c1 − c2 = 4 cos s (sin δ̄, −cos δ̄): the hub-feasible set is the rhombus |α|/(4τ_hub sin s) +
|β|/(4τ_hub cos s) ≤ 1 in those axes. Along a torque direction t (t = J1 ⊙ e, e the roll/pitch
error, |t| = 1, a = |t·u|, b = |t·v|) the authority 4τ_hub / (a/sin s + b/cos s) is largest at

    tan³ s* = a / b                                        (:func:`optimal_half_spread_rad`)

clipped to [spread_min, spread_max]/2 and to the joint room: with δ̄_c = clip(δ̄, lo + m, hi − m)
(m = ``limit_margin_deg``), σ ≤ 2 min(hi − m − δ̄_c, δ̄_c − lo − m), so the commanded angles
δ̄_c ± σ_ref/2 are always inside the joint limits. Pure roll wants σ → 180°, pure pitch σ → 0°,
a diagonal error (the paper's initial condition) ≈ the nominal 90°. The target is taken only when
the exact :func:`authority_rad_s2` (with the per-axis box if the firmware applies one) gains more
than ``hysteresis``. The reference σ_ref moves toward it at ≤ 0.85 · 2 · steer_slew_deg_s (each joint
at ≤ steer_slew_deg_s relative to δ̄, with a margin for the tracking overshoot) and
|σ̈_ref| ≤ a_ref = 0.8 · 2 share · τ_steer,max / J_m (80 % of what the spread torque can give),
decelerating to arrive at rest (|σ̇_ref| ≤ sqrt(2 a_ref |σ_goal − σ_ref|)); it is tracked with a PD
on the model J_m σ̈ = 2 τσ::

    τσ = (J_m/2) (σ̈_ref + ωn² (σ_ref − σ̂) + 2ζωn (σ̇_ref − σ̂̇)),   |τσ| ≤ share · τ_steer,max,
    τδ → clip(τδ, ±(τ_steer,max − |τσ|))   (each joint stays within its limit)

where σ̂, σ̂̇ are the encoder values (≈100 Hz) propagated between samples with the same model.
"""

from __future__ import annotations

import math
from collections.abc import MutableSequence, Sequence

from drivers.motor import AxisFeedback
from firmware_py.config import RobotParams, SteeringConfig
from firmware_py.model import MIN_SIN_DELTA_DIFF


def j1_roll_pitch(p: RobotParams, delta1_rad: float, delta2_rad: float) -> tuple[float, float]:
    """(J1x, J1y) at steering angles δ1, δ2 (the same formula as ``AxisModel.update``)."""
    jb, jw, jmw = p.J_B_kgm2, p.J_W_kgm2, p.J_mW_kgm2
    return (jb[0] + jmw[0] + 2.0 * jw[0] * (math.cos(delta1_rad) + math.cos(delta2_rad)),
            jb[1] + jmw[1] + 2.0 * jw[0] * (math.sin(delta1_rad) + math.sin(delta2_rad)))


def authority_rad_s2(p: RobotParams, delta1_rad: float, delta2_rad: float, ex: float, ey: float,
                     box_nm: float = math.inf) -> float:
    """Largest acceleration k along unit (ex, ey) such that J1(δ) ⊙ (k e) is feasible (rad/s²)."""
    j1x, j1y = j1_roll_pitch(p, delta1_rad, delta2_rad)
    return authority_j1_rad_s2(delta1_rad, delta2_rad, j1x, j1y, p.hub_torque_limit_nm, ex, ey, box_nm)


def authority_j1_rad_s2(delta1_rad: float, delta2_rad: float, j1x: float, j1y: float, hub_limit_nm: float,
                        ex: float, ey: float, box_nm: float = math.inf) -> float:
    """:func:`authority_rad_s2` with J1 given (e.g. the firmware's AxisModel at the measured δ)."""
    sd = math.sin(delta1_rad - delta2_rad)
    if abs(sd) < MIN_SIN_DELTA_DIFF:
        return 0.0
    tx, ty = j1x * ex, j1y * ey
    k = 1.0 / (4.0 * sd)
    t1 = (2.0 * math.cos(delta2_rad) * tx + 2.0 * math.sin(delta2_rad) * ty) * k
    t2 = (2.0 * math.cos(delta1_rad) * tx + 2.0 * math.sin(delta1_rad) * ty) * k
    a1, a2 = abs(t1), abs(t2)
    m = a1 if a1 > a2 else a2
    best = hub_limit_nm / m if m > 0.0 else math.inf
    bx, by = abs(tx), abs(ty)
    mb = bx if bx > by else by
    if mb > 0.0 and box_nm / mb < best:
        best = box_nm / mb
    return best


# ------------------------------------------------------- yaw-neutral spread in the firmware ---
_MAX_PREDICT_NS = 50_000_000   # encoder sample older than this: no spread torque (stale feedback)
REF_ACCEL_FRACTION = 0.8       # of the spread torque's acceleration; the rest is the PD's margin
REF_RATE_FRACTION = 0.85       # of 2 × steer_slew_deg_s: the tracked joints overshoot the reference rate


def optimal_half_spread_rad(tx: float, ty: float, mean_rad: float) -> float:
    """Half spread s* ∈ [0, π/2] maximizing hub authority along torque (tx, ty) at mean angle δ̄.

    tan³ s* = a/b with a = |t·(cos δ̄, sin δ̄)|, b = |t·(sin δ̄, −cos δ̄)| (module docstring).
    """
    c, sn = math.cos(mean_rad), math.sin(mean_rad)
    a = abs(tx * c + ty * sn)
    b = abs(tx * sn - ty * c)
    if a == 0.0 and b == 0.0:
        return 0.25 * math.pi
    return math.atan2(math.cbrt(a), math.cbrt(b))


def clip_mean_rad(mean_rad: float, lo_rad: float, hi_rad: float, margin_rad: float) -> float:
    """δ̄_c: the mean angle clipped into [lo + m, hi − m] (NaN → the middle)."""
    a, b = lo_rad + margin_rad, hi_rad - margin_rad
    if not a < b:
        a = b = 0.5 * (lo_rad + hi_rad)
    m = mean_rad if mean_rad == mean_rad else 0.5 * (a + b)
    return a if m < a else (b if m > b else m)


def room_rad(mean_c_rad: float, lo_rad: float, hi_rad: float, margin_rad: float) -> float:
    """Largest spread σ ≥ 0 with δ̄_c ± σ/2 inside [lo + m, hi − m] (δ̄_c from :func:`clip_mean_rad`)."""
    a, b = lo_rad + margin_rad, hi_rad - margin_rad
    u, d = b - mean_c_rad, mean_c_rad - a
    r = 2.0 * (u if u < d else d)
    return r if r > 0.0 else 0.0


def spread_room_rad(mean_rad: float, lo_rad: float, hi_rad: float, margin_rad: float) -> tuple[float, float]:
    """(δ̄_c, σ_room) = (:func:`clip_mean_rad`, :func:`room_rad`) (for tests and tools)."""
    m = clip_mean_rad(mean_rad, lo_rad, hi_rad, margin_rad)
    return m, room_rad(m, lo_rad, hi_rad, margin_rad)


def split_spread_torque(act: MutableSequence[float], tau_spread_nm: float, limit_nm: float) -> None:
    """Add the spread torque to the steering joints in ``act`` [hub1..4, steer1..4] in place:
    τ_1,3 = τδ − τσ, τ_2,4 = τδ + τσ, with each τδ first clipped to ±(limit − |τσ|) so every joint
    stays within ±limit and Σ τ_m = Σ τδ (no net yaw from τσ). |τσ| must be ≤ limit."""
    ts = tau_spread_nm
    head = limit_nm - (ts if ts >= 0.0 else -ts)
    if head < 0.0:
        head = 0.0
    for i in range(4, 8):
        td = act[i]
        td = head if td > head else (-head if td < -head else td)
        act[i] = td - ts if i % 2 == 0 else td + ts


class SpreadReconfig:
    """The firmware's steering reconfiguration: chooses and tracks the spread σ = δ1 − δ2.

    Call :meth:`reset` when a flight starts and :meth:`step` every AIRBORNE cycle after the
    Allocator and Limits (it adds the spread torque to act[4..7]). ``cmd_rad`` holds the
    commanded angles (δ̄_c ± σ_ref/2), always inside the joint limits.
    """

    __slots__ = ("accel_ref", "box_nm", "choose_mode", "cmd_rad", "fresh", "hi", "hub_nm", "hyst", "jm", "kd",
                 "kp", "lo", "margin", "max_rate", "min_err", "p", "period_s", "rate_max", "ref", "ref_rate",
                 "rx_ns", "sig_dot_hat", "sig_hat", "sig_hi", "sig_lo", "sigma0", "target", "tau_max",
                 "tau_nm", "tau_share_nm", "valid")

    def __init__(self, p: RobotParams, sc: SteeringConfig, period_s: float, box_nm: float = math.inf,
                 steer_limit_nm: float | None = None) -> None:
        self.p = p
        self.period_s = period_s
        self.box_nm = box_nm
        self.hub_nm = p.hub_torque_limit_nm
        self.tau_max = p.steer_torque_limit_nm if steer_limit_nm is None else min(steer_limit_nm,
                                                                                   p.steer_torque_limit_nm)
        self.tau_share_nm = sc.torque_share * self.tau_max
        self.jm = sc.module_inertia_kgm2
        self.kp = sc.bandwidth_rad_s * sc.bandwidth_rad_s
        self.kd = 2.0 * sc.damping * sc.bandwidth_rad_s
        self.lo, self.hi = math.radians(p.steer_min_deg), math.radians(p.steer_max_deg)
        self.margin = math.radians(sc.limit_margin_deg)
        self.sig_lo, self.sig_hi = math.radians(sc.spread_min_deg), math.radians(sc.spread_max_deg)
        # σ̇ = 2 × each joint's rate about δ̄; the reference keeps a margin for the tracking overshoot
        self.rate_max = REF_RATE_FRACTION * 2.0 * math.radians(p.steer_slew_deg_s)
        # reference acceleration: REF_ACCEL_FRACTION of what the spread torque share gives (J_m σ̈ = 2 τσ)
        self.accel_ref = REF_ACCEL_FRACTION * 2.0 * self.tau_share_nm / self.jm
        self.sigma0 = math.radians(p.steer_deg[0] - p.steer_deg[1])
        self.choose_mode = sc.choose
        self.max_rate = sc.max_rate_rad_s
        self.min_err = math.radians(sc.min_error_deg)
        self.hyst = sc.hysteresis
        m, room = spread_room_rad(0.5 * math.radians(p.steer_deg[0] + p.steer_deg[1]), self.lo, self.hi,
                                  self.margin)
        self.cmd_rad = [m + 0.5 * min(self.sigma0, room), m - 0.5 * min(self.sigma0, room)]
        self.target = self.ref = self.sigma0
        self.ref_rate = 0.0
        self.sig_hat = self.sig_dot_hat = 0.0
        self.tau_nm = 0.0
        self.rx_ns = -1
        self.fresh = True
        self.valid = False

    def reset(self) -> None:
        """A new flight: the next :meth:`step` starts the reference at the measured spread (and, with
        ``choose = "release"``, chooses the target once)."""
        self.fresh = True
        self.tau_nm = 0.0
        self.ref_rate = 0.0
        self.rx_ns = -1
        self.valid = False

    def choose(self, ex: float, ey: float, mean_rad: float, j1x: float, j1y: float, current: float) -> float:
        """Target spread for roll/pitch error (ex, ey) at mean δ̄: the closed-form optimum, kept only
        when its exact authority beats ``current``'s by more than the hysteresis; else ``current``."""
        tx, ty = j1x * ex, j1y * ey
        n = math.hypot(tx, ty)
        if not 0.0 < n < math.inf or mean_rad != mean_rad or current != current:
            return current
        m = clip_mean_rad(mean_rad, self.lo, self.hi, self.margin)
        room = room_rad(m, self.lo, self.hi, self.margin)
        s = optimal_half_spread_rad(tx / n, ty / n, m)
        hi = 0.5 * (self.sig_hi if self.sig_hi < room else room)
        lo = 0.5 * self.sig_lo
        lo = hi if lo > hi else lo
        s = lo if s < lo else (hi if s > hi else s)
        en = math.hypot(ex, ey)
        ux, uy = ex / en, ey / en
        k_new = authority_rad_s2(self.p, m + s, m - s, ux, uy, self.box_nm)
        c = 0.0 if current < 0.0 else (room if current > room else current)
        k_cur = authority_rad_s2(self.p, m + 0.5 * c, m - 0.5 * c, ux, uy, self.box_nm)
        return 2.0 * s if k_new > k_cur * (1.0 + self.hyst) else current

    def step(self, now_ns: int, ex: float, ey: float, rates_rad_s: Sequence[float],
             steer_fb: Sequence[AxisFeedback], j1x: float, j1y: float, act: MutableSequence[float]) -> None:
        """One AIRBORNE cycle: measure σ (steer_fb = feedback of steer1..4), choose, advance σ_ref,
        compute τσ and add it to act[4..7] (:func:`split_spread_torque`). Stale, missing or non-finite
        encoder feedback → no spread torque this cycle (act untouched)."""
        f1, f2, f3, f4 = steer_fb[0], steer_fb[1], steer_fb[2], steer_fb[3]
        rx = f1.vel_rx_ns           # the oldest of the four samples
        if f2.vel_rx_ns < rx:
            rx = f2.vel_rx_ns
        if f3.vel_rx_ns < rx:
            rx = f3.vel_rx_ns
        if f4.vel_rx_ns < rx:
            rx = f4.vel_rx_ns
        p1, p2, p3, p4 = f1.pos_rad, f2.pos_rad, f3.pos_rad, f4.pos_rad
        sig_m = 0.5 * (p1 + p3 - p2 - p4)
        sigd_m = 0.5 * (f1.vel_rad_s + f3.vel_rad_s - f2.vel_rad_s - f4.vel_rad_s)
        mean = 0.25 * (p1 + p2 + p3 + p4)
        T = self.period_s
        if rx < 0 or now_ns - rx > _MAX_PREDICT_NS or not (-_BIG < sig_m < _BIG and -_BIG < sigd_m < _BIG
                                                            and -_BIG < mean < _BIG):
            self.tau_nm = 0.0
            self.valid = False
            return
        acc = 2.0 * self.tau_nm / self.jm     # σ̈ of the torque applied over the last period
        if rx != self.rx_ns or not self.valid:
            self.rx_ns = rx
            age = (now_ns - rx) * 1e-9 if now_ns > rx else 0.0
            self.sig_hat = sig_m + sigd_m * age + 0.5 * acc * age * age
            self.sig_dot_hat = sigd_m + acc * age
        else:
            self.sig_hat += self.sig_dot_hat * T + 0.5 * acc * T * T
            self.sig_dot_hat += acc * T
        self.valid = True
        m = clip_mean_rad(mean, self.lo, self.hi, self.margin)
        room = room_rad(m, self.lo, self.hi, self.margin)
        if self.fresh:
            self.fresh = False
            r = self.sig_hat
            self.ref = 0.0 if r < 0.0 else (room if r > room else r)
            self.ref_rate = 0.0
            self.target = self.sigma0
            if self.choose_mode == "release":
                w = rates_rad_s
                if abs(w[0]) < self.max_rate and abs(w[1]) < self.max_rate and abs(w[2]) < self.max_rate:
                    self.target = self.choose(ex, ey, mean, j1x, j1y, self.target)
        if self.choose_mode == "continuous" and math.hypot(ex, ey) > self.min_err:
            self.target = self.choose(ex, ey, mean, j1x, j1y, self.target)
        goal = self.target if self.target < room else room
        ref, v = self.ref, self.ref_rate
        a, vmax = self.accel_ref, self.rate_max
        d = goal - ref
        if -a * T * T <= d <= a * T * T and -a * T <= v <= a * T:
            acc_ref = -v / T                # |acc_ref| ≤ a
            new, v = goal, 0.0
        else:
            # decelerate to arrive at rest: |v| ≤ sqrt(2 a |d|), |v| ≤ vmax, |v̇| ≤ a
            vd = math.sqrt(2.0 * a * (d if d >= 0.0 else -d))
            vd = vmax if vd > vmax else vd
            vd = vd if d >= 0.0 else -vd
            dv = vd - v
            dv = a * T if dv > a * T else (-a * T if dv < -a * T else dv)
            acc_ref = dv / T
            v += dv
            new = ref + v * T
        if new > room:          # the mean moved (yaw): the joint limits come before the slew rate
            new, v, acc_ref = room, 0.0, 0.0
        elif new < 0.0:
            new, v, acc_ref = 0.0, 0.0, 0.0
        self.ref_rate = v
        self.ref = new
        self.cmd_rad[0] = m + 0.5 * new
        self.cmd_rad[1] = m - 0.5 * new
        tau = 0.5 * self.jm * (acc_ref + self.kp * (new - self.sig_hat) + self.kd * (v - self.sig_dot_hat))
        lim = self.tau_share_nm
        tau = lim if tau > lim else (-lim if tau < -lim else (tau if tau == tau else 0.0))
        self.tau_nm = tau
        split_spread_torque(act, tau, self.tau_max)


_BIG = 1e6
