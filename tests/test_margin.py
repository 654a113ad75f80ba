"""Discrete-time margin of the linearized loop against closed forms (Jury conditions, eigenvalues)."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_py.control.margin import (
    loop_matrix,
    margin_report,
    max_stable_rho,
    pd_equivalent,
    spectral_radius,
)

T = 1e-3


@pytest.mark.parametrize(("kp", "kd"), [(36001.0, 1820.0), (2001.0, 120.0), (500.0, 40.0)])
def test_rho_max_closed_form_without_lag_or_delay(kp: float, kd: float) -> None:
    # ZOH double integrator under PD: stable iff rho kd T < 2 (and kp T / 2 < kd): rho_max = 2/(kd T)
    assert max_stable_rho(kp, kd, T) == pytest.approx(2.0 / (kd * T), rel=1e-5)


def test_matrix_matches_hand_discretization() -> None:
    kp, kd, rho = 2001.0, 120.0, 1.25
    m = loop_matrix(kp, kd, T, rho)
    hand = np.array([[1 - rho * kp * T * T / 2, T - rho * kd * T * T / 2], [-rho * kp * T, 1 - rho * kd * T]])
    np.testing.assert_allclose(m[:2, :2], hand, rtol=1e-12, atol=1e-15)
    # eigenvalues = roots of z^2 - tr z + det
    tr, det = np.trace(hand), np.linalg.det(hand)
    assert spectral_radius(m) == pytest.approx(max(abs(np.roots([1.0, -tr, det]))), rel=1e-9)


def test_one_period_delay_closed_form() -> None:
    # Rate loop with one period of delay: w[k+1] = w[k] - g w[k-1] (g = rho kd T) → z^2 - z + g:
    # stable iff g < 1. With kp → 0 the attitude adds a root at z = 1 only, so the rate part shows in
    # the other roots; check them against the closed-form polynomial.
    kd, rho = 600.0, 1.2
    g = rho * kd * T
    m = loop_matrix(0.0, kd, T, rho, delay_periods=1)
    ev = sorted(np.linalg.eigvals(m), key=lambda z: abs(z - 1.0))
    rest = sorted(ev[1:], key=lambda z: (z.real, z.imag))
    expected = sorted(np.roots([1.0, -1.0, g]), key=lambda z: (z.real, z.imag))
    # ω part of the delayed loop; the θ slot of the delay line contributes a root at 0
    nonzero = sorted([z for z in rest if abs(z) > 1e-9], key=lambda z: (z.real, z.imag))
    np.testing.assert_allclose(nonzero, expected, atol=1e-9)


def test_paper_backstepping_unstable_on_lighter_robot_and_sbs_margin() -> None:
    kp, kd = pd_equivalent(20.0, 1800.0)
    assert (kp, kd) == (36001.0, 1820.0)
    bs = margin_report(20.0, 1800.0, T, 0.0, 0)
    assert bs["radius_rho_1"] < 1.0 < bs["radius_rho_1.25"]       # the inertia-minus20 limit cycle
    sbs = margin_report(25.0, 80.0, T, 2e-3, 2)
    assert sbs["rho_max"] > 1.25 * 2                                 # > 2x gain margin at −20 % inertia
    assert max(sbs["radius_rho_0.833"], sbs["radius_rho_1"], sbs["radius_rho_1.25"]) < 1.0


def test_lag_and_delay_reduce_margin() -> None:
    kp, kd = pd_equivalent(25.0, 80.0)
    r0 = max_stable_rho(kp, kd, T)
    r1 = max_stable_rho(kp, kd, T, lag_s=2e-3)
    r2 = max_stable_rho(kp, kd, T, lag_s=2e-3, delay_periods=2)
    assert min(r0, r1) > r2 > 1.25   # latency costs margin (a lag alone can add some at Nyquist)
