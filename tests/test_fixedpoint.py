"""Saturating int32 Q-format primitives against exact rational arithmetic (fractions.Fraction)."""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import fixedpoint as fp
from firmware_py.fixedpoint import INT32_MAX, INT32_MIN

int32 = st.integers(min_value=INT32_MIN, max_value=INT32_MAX)
shifts = st.integers(min_value=0, max_value=62)


def exact_round_sat(v: Fraction) -> int:
    """Round half up, then clamp to int32: the specified result, computed independently."""
    r = math.floor(v + Fraction(1, 2))
    return max(INT32_MIN, min(INT32_MAX, r))


@given(int32, int32)
@settings(max_examples=300)
def test_add_sub_saturate_never_wrap(a: int, b: int) -> None:
    assert fp.add_sat(a, b) == max(INT32_MIN, min(INT32_MAX, a + b))
    assert fp.sub_sat(a, b) == max(INT32_MIN, min(INT32_MAX, a - b))


@given(int32, int32, shifts)
@settings(max_examples=500)
def test_mul_q_is_rounded_exact_product(a: int, b: int, s: int) -> None:
    exact = Fraction(a * b, 2**s)
    got = fp.mul_q(a, b, s)
    assert got == exact_round_sat(exact)
    if INT32_MIN <= exact <= INT32_MAX:
        assert abs(got - exact) <= Fraction(1, 2)  # half an LSB of the result format


@given(st.integers(min_value=-(2**62), max_value=2**62), st.integers(min_value=0, max_value=40))
@settings(max_examples=300)
def test_rshift_round(a: int, s: int) -> None:
    assert fp.rshift_round(a, s) == exact_round_sat(Fraction(a, 2**s))


def test_saturation_is_counted_and_keeps_sign() -> None:
    fp.SATURATION.reset()
    assert fp.add_sat(INT32_MAX, 1) == INT32_MAX
    assert fp.sub_sat(INT32_MIN, 1) == INT32_MIN
    assert fp.mul_q(INT32_MIN, INT32_MIN, 0) == INT32_MAX  # (−2³¹)² would wrap to 0 in int32
    assert fp.mul_q(INT32_MIN, INT32_MAX, 1) == INT32_MIN
    assert fp.SATURATION.count == 4
    assert fp.add_sat(5, -7) == -2
    assert fp.SATURATION.count == 4  # in-range results are not counted
    fp.SATURATION.reset()
    assert fp.SATURATION.count == 0


@given(st.floats(min_value=-1e6, max_value=1e6, allow_nan=False), st.integers(min_value=0, max_value=31))
@settings(max_examples=300)
def test_to_q_rounds_to_nearest_or_saturates(v: float, n: int) -> None:
    q = fp.to_q(v, n)
    assert INT32_MIN <= q <= INT32_MAX
    scaled = abs(Fraction(v)) * 2**n
    if scaled <= INT32_MAX - 1:
        assert abs(Fraction(q, 2**n) - Fraction(v)) <= Fraction(1, 2**(n + 1))
        assert fp.from_q(q, n) == q / 2**n
    elif scaled >= INT32_MAX + 1:
        assert q == (INT32_MAX if v > 0 else INT32_MIN)


def test_to_q_non_finite() -> None:
    fp.SATURATION.reset()
    assert fp.to_q(math.inf, 20) == INT32_MAX
    assert fp.to_q(-math.inf, 20) == INT32_MIN
    assert fp.to_q(math.nan, 20) == 0
    assert fp.SATURATION.count == 2


@given(st.floats(min_value=-2.0e9, max_value=2.0e9, allow_nan=False))
@settings(max_examples=300)
def test_best_frac_bits_keeps_most_bits(v: float) -> None:
    n = fp.best_frac_bits(v)
    q = round(v * 2.0**n)
    assert abs(q) <= INT32_MAX
    assert abs(Fraction(q, 2**n) - Fraction(v)) <= Fraction(1, 2**(n + 1))
    if n < 48:
        assert abs(round(v * 2.0 ** (n + 1))) > INT32_MAX  # one more bit would not fit


def test_best_frac_bits_rejects_unrepresentable() -> None:
    with pytest.raises(ValueError, match="2147483647"):
        fp.best_frac_bits(3.0e9)
    with pytest.raises(ValueError, match="finite"):
        fp.best_frac_bits(math.nan)
