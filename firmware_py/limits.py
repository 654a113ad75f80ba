"""The safety stage after allocation: what reaches the drivers is always finite and in limits.

Actuator order everywhere in the loop: [hub1, hub2, hub3, hub4, steer1, steer2, steer3, steer4].

:meth:`Limits.apply`, in place on the 8 actuator torques τ (N·m, output side):

1. NaN/±inf → 0.
2. Wheel-speed limit on each hub motor (ω = measured wheel speed, ω_max =
   ``robot.wheel_speed_limit_rad_s``, taper band b): a torque that would *increase* |ω|
   (sign τ = sign ω) is scaled by ``k = clip((ω_max − |ω|)/b, 0, 1)`` — 1 below
   ω_max − b, falling linearly to 0 at ω_max; torque that slows the wheel is never
   reduced. Hubs 1/3 and 2/4 are driven as cross-symmetric pairs (τ, −τ), so each pair
   gets the smaller of its two factors: the pair's body torque stays pure instead of
   leaking a wheel-momentum imbalance. A non-finite wheel speed gives k = 0 (unknown
   speed: no torque on that pair).
3. Per-actuator clamp |τ_i| ≤ τmax_i (``motor.torque_limit_nm`` of that actuator).

:func:`guard_body_rates` is the optional body-rate guard (before allocation): on an
axis whose |Ω| exceeds the guard, a torque component that would spin it up further is
zeroed.
"""

from __future__ import annotations

from collections.abc import MutableSequence, Sequence

from firmware_py.config import Config

# The actuator vector (allocator output, Limits, telemetry, routing to drivers), in this order:
# [hub1, hub2, hub3, hub4, steer1, steer2, steer3, steer4].
N_HUBS = 4                                  # hub motors (wheel spin): indices 0..3
N_STEER = 4                                 # steering joints: indices 4..7
N_ACTUATORS = N_HUBS + N_STEER
HUBS = slice(0, N_HUBS)                     # actuator_nm[HUBS]: the hub torques
STEERS = slice(N_HUBS, N_ACTUATORS)         # actuator_nm[STEERS]: the steering-joint torques
_INF = float("inf")

# Bits returned by Limits.apply (which stage changed something).
NONFINITE = 1
WHEEL_SPEED = 2
CLAMPED = 4


def actuator_names(cfg: Config) -> tuple[str, ...]:
    """Motor names in allocator order [hub1..hub4, steer1..steer4]."""
    hubs = tuple(m.name for m in cfg.motors_by_role("hub"))
    return hubs + tuple(m.name for m in cfg.motors_by_role("steer"))


class Limits:
    """Per-actuator torque limits and the wheel-speed taper (see module docstring)."""

    __slots__ = ("_k", "band_rad_s", "torque_limit_nm", "wheel_speed_limit_rad_s")

    def __init__(self, torque_limit_nm: Sequence[float], wheel_speed_limit_rad_s: float,
                 band_rad_s: float | None = None) -> None:
        if len(torque_limit_nm) != N_ACTUATORS:
            raise ValueError(f"torque_limit_nm: expected {N_ACTUATORS} limits, found {len(torque_limit_nm)}")
        for i, lim in enumerate(torque_limit_nm):
            if not 0.0 < lim < _INF:
                raise ValueError(f"torque_limit_nm[{i}]: expected a finite number > 0, found {lim!r}")
        if not 0.0 < wheel_speed_limit_rad_s < _INF:
            raise ValueError(f"wheel_speed_limit_rad_s: expected a finite number > 0, "
                             f"found {wheel_speed_limit_rad_s!r}")
        band = 0.1 * wheel_speed_limit_rad_s if band_rad_s is None else band_rad_s
        if not 0.0 < band <= wheel_speed_limit_rad_s:
            raise ValueError(f"band_rad_s: expected a number in (0, {wheel_speed_limit_rad_s:g}], "
                             f"found {band!r}")
        self.torque_limit_nm = [float(v) for v in torque_limit_nm]
        self.wheel_speed_limit_rad_s = float(wheel_speed_limit_rad_s)
        self.band_rad_s = float(band)
        self._k = [1.0, 1.0, 1.0, 1.0]

    @classmethod
    def from_config(cls, cfg: Config, band_rad_s: float | None = None) -> Limits:
        """Limits from each motor's ``torque_limit_nm`` (allocator order) and the robot's wheel limit."""
        by_name = {m.name: m for m in cfg.motors}
        lims = [by_name[n].torque_limit_nm for n in actuator_names(cfg)]
        return cls(lims, cfg.robot.wheel_speed_limit_rad_s, band_rad_s)

    def _speed_factor(self, tau: float, w: float) -> float:
        """Scale for one hub's torque given its wheel speed (1 = untouched)."""
        if not -_INF < w < _INF:  # NaN or inf: unknown speed
            return 0.0
        if tau == 0.0 or (tau > 0.0) != (w > 0.0) or w == 0.0:
            return 1.0  # slowing the wheel down (or at rest): always allowed
        headroom = self.wheel_speed_limit_rad_s - abs(w)
        if headroom >= self.band_rad_s:
            return 1.0
        if headroom <= 0.0:
            return 0.0
        return headroom / self.band_rad_s

    def apply(self, tau_nm: MutableSequence[float], wheel_speed_rad_s: Sequence[float]) -> int:
        """Limit ``tau_nm`` (8 values) in place; return the bits of the stages that acted."""
        flags = 0
        for i in range(N_ACTUATORS):
            v = tau_nm[i]
            if not -_INF < v < _INF:
                tau_nm[i] = 0.0
                flags |= NONFINITE
        k = self._k
        for i in range(N_HUBS):
            k[i] = self._speed_factor(tau_nm[i], wheel_speed_rad_s[i])
        for a in (0, 1):
            b = a + 2
            kp = k[a] if k[a] < k[b] else k[b]
            if kp < 1.0:
                flags |= WHEEL_SPEED
                tau_nm[a] *= kp
                tau_nm[b] *= kp
        lims = self.torque_limit_nm
        for i in range(N_ACTUATORS):
            v, lim = tau_nm[i], lims[i]
            if v > lim:
                tau_nm[i] = lim
                flags |= CLAMPED
            elif v < -lim:
                tau_nm[i] = -lim
                flags |= CLAMPED
        return flags


def guard_body_rates(u_nm: MutableSequence[float], rates_rad_s: Sequence[float], limit_rad_s: float) -> bool:
    """Zero each body-torque component that would raise an |Ω_i| already above ``limit_rad_s``.

    A non-finite rate zeroes that axis. Returns True when any component was zeroed.
    """
    hit = False
    for i in range(3):
        w = rates_rad_s[i]
        u = u_nm[i]
        if not -_INF < w < _INF or (w > limit_rad_s and u > 0.0) or (w < -limit_rad_s and u < 0.0):
            u_nm[i] = 0.0
            hit = True
    return hit
