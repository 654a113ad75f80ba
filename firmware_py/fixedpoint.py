"""Q-format fixed-point arithmetic with saturating int32 semantics, emulated on Python ints.

A value v in format Q(31−n).n is the int32 ``q = round(v · 2ⁿ)``; it covers
[−2³¹·2⁻ⁿ, (2³¹−1)·2⁻ⁿ] with a resolution (LSB) of 2⁻ⁿ. Python ints are unbounded,
so every operation here states the int32 result explicitly, the way a Cortex-M does it:

    add_sat(a, b)        = sat32(a + b)                        (QADD)
    sub_sat(a, b)        = sat32(a − b)                        (QSUB)
    mul_q(a, b, s)       = sat32((a·b + 2^(s−1)) >> s)         (SMULL, round half up, ASR, SSAT)
    rshift_round(a, s)   = sat32((a + 2^(s−1)) >> s)           (requantize to a coarser format)
    sat32(v)             = min(max(v, −2³¹), 2³¹ − 1)

The product a·b of two int32 values always fits an int64 (|a·b| ≤ 2⁶²), so ``mul_q`` is
exactly what a 32×32→64 multiply followed by a rounding arithmetic shift computes; ``>>`` on a
negative Python int is an arithmetic (flooring) shift, like ASR. Rounding is half-up, so one
rounding step errs by at most half an LSB of its result format.

Nothing ever wraps: a result outside int32 saturates to the nearest end of the range and
increments :data:`SATURATION` (a sticky counter, like the Cortex-M Q flag). The count costs
nothing unless a saturation happens, so it is always on; tests reset it and assert it stays 0
inside the flight envelope (firmware_py/control/fixed.py).

The float ↔ fixed conversions (:func:`to_q`, :func:`from_q`) belong at the boundary only:
on a microcontroller the inputs would already arrive as integers.
"""

from __future__ import annotations

import math

INT32_MAX = 2**31 - 1
INT32_MIN = -(2**31)


class SaturationCounter:
    """Sticky count of saturation events (every clamp of an int32 result or input)."""

    __slots__ = ("count",)

    def __init__(self) -> None:
        self.count = 0

    def reset(self) -> None:
        self.count = 0


SATURATION = SaturationCounter()


def sat32(v: int) -> int:
    """Clamp an exact integer result to int32 (never wraps); counts a saturation event."""
    if v > INT32_MAX:
        SATURATION.count += 1
        return INT32_MAX
    if v < INT32_MIN:
        SATURATION.count += 1
        return INT32_MIN
    return v


# add_sat, sub_sat and mul_q repeat sat32's two comparisons inline: they run ~40 times per
# control step, and a nested call costs more than the arithmetic (profiled with cProfile).


def add_sat(a: int, b: int) -> int:
    """a + b, saturated to int32 (both operands in the same Q format)."""
    v = a + b
    if INT32_MIN <= v <= INT32_MAX:
        return v
    return sat32(v)


def sub_sat(a: int, b: int) -> int:
    """a − b, saturated to int32 (both operands in the same Q format)."""
    v = a - b
    if INT32_MIN <= v <= INT32_MAX:
        return v
    return sat32(v)


def mul_q(a: int, b: int, shift: int) -> int:
    """(a·b) >> shift with round-half-up, saturated to int32.

    With a in Q·.na and b in Q·.nb, the result is in Q·.(na + nb − shift). ``shift`` ≥ 0.
    """
    v = (a * b + (1 << (shift - 1))) >> shift if shift else a * b
    if INT32_MIN <= v <= INT32_MAX:
        return v
    return sat32(v)


def rshift_round(a: int, shift: int) -> int:
    """a >> shift with round-half-up (Q·.n → Q·.(n − shift)), saturated to int32; shift ≥ 0."""
    if shift == 0:
        return sat32(a)
    return sat32((a + (1 << (shift - 1))) >> shift)


def to_q(v: float, frac_bits: int) -> int:
    """Quantize a float to Q(31−n).n: round to nearest, saturate (counted); NaN → 0.

    Boundary use only. NaN has no integer image; callers that must propagate a fault test
    for NaN themselves (the fixed laws output NaN torque for a NaN input, like the float laws).
    """
    s = v * (1 << frac_bits) if frac_bits >= 0 else v / (1 << -frac_bits)
    if s >= INT32_MAX:
        SATURATION.count += 1
        return INT32_MAX
    if s <= INT32_MIN:
        SATURATION.count += 1
        return INT32_MIN
    if s != s:
        return 0
    return round(s)


def from_q(q: int, frac_bits: int) -> float:
    """The float value of a Q·.n integer (exact: an int32 times a power of two)."""
    return math.ldexp(q, -frac_bits)


def q_max(frac_bits: int) -> float:
    """Largest value representable in Q(31−n).n."""
    return math.ldexp(INT32_MAX, -frac_bits)


def best_frac_bits(v: float, max_frac_bits: int = 48) -> int:
    """Most fractional bits n (0 ≤ n ≤ max) with round(|v|·2ⁿ) ≤ 2³¹ − 1: a constant's own Q format.

    Used for gains and other precomputed constants, so each keeps as many significant bits
    as int32 allows. Raises ValueError when |v| does not fit int32 even with n = 0.
    """
    if not math.isfinite(v):
        raise ValueError(f"fixed-point constant: expected a finite number, found {v!r}")
    a = abs(v)
    if round(a) > INT32_MAX:
        raise ValueError(f"fixed-point constant: expected |value| <= {INT32_MAX}, found {v!r}")
    n = 0
    while n < max_frac_bits and round(a * (1 << (n + 1))) <= INT32_MAX:
        n += 1
    return n
