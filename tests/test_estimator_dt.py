"""The estimator on the actual step interval (IMU-triggered loop) instead of a fixed period.

The autopilot samples every T; with ``[loop] imu_trigger`` the firmware steps when a sample arrives,
and when one is late by more than T/2 the watchdog steps first (1.5 T after the last step) and the
late sample gets a step of its own. A filter that advances one fixed period per step is then one
period ahead of the measurements after each late sample, for good; with the real interval its clock
is the firmware's. The trajectory is a constant known acceleration, so an exact filter is exact.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from firmware_py.config import load_config
from firmware_py.estimator import MAX_GAP_PERIODS, AttitudeEstimator

CFG = load_config(None)
T = CFG.control.period_s
J1 = (1.0, 1.0, 1.0)
NO_CORIOLIS = (0.0, 0.0, 0.0)


def _triggered_steps(n: int, latency_s: float, late_every: int, late_periods: float
                     ) -> list[tuple[float, int | None]]:
    """(step time, index of the sample that triggered it or None for a watchdog step), as
    Firmware._run_imu_triggered schedules them: a step at each arrival, a watchdog step 1.5 T after
    the previous step when no sample came."""
    steps: list[tuple[float, int | None]] = []
    prev: float | None = None
    for k in range(n):
        arrive = k * T + latency_s + (late_periods * T if k % late_every == late_every - 1 else 0.0)
        while prev is not None and arrive > prev + 1.5 * T + 1e-12:
            prev += 1.5 * T
            steps.append((prev, None))
        steps.append((arrive, k))
        prev = arrive
    return steps


def _rate_errors(use_dt: bool, late_periods: float, a0: float = 20.0) -> np.ndarray:
    """ω̂ − ω_true at every step after 0.1 s, for θ = a0 t²/2 with the torque known."""
    cfg = replace(CFG.control.estimator, lag_ms=0.0, kinematics="paper")
    est = AttitudeEstimator(cfg, T)
    latency = est.d * T
    err = []
    last, t_prev = 0, None
    for t, k in _triggered_steps(300, latency, 20, late_periods):
        if k is not None:
            last = k
        s = last * T
        dt = (t - t_prev) if (use_dt and t_prev is not None) else None
        est.update([0.5 * a0 * s * s, 0.0, 0.0], [a0 * s, 0.0, 0.0], k is not None, (a0, 0.0, 0.0), J1,
                   NO_CORIOLIS, dt)
        t_prev = t
        if t > 0.1:
            err.append(est.xdot[0] - a0 * t)
    return np.asarray(err)


def test_on_time_samples_fixed_period_and_actual_interval_agree() -> None:
    """Every sample on time: the steps are T apart and both filters are exact (the trigger changes
    nothing then)."""
    a, b = _rate_errors(True, 0.0), _rate_errors(False, 0.0)
    assert np.max(np.abs(a)) < 1e-3 and np.max(np.abs(b)) < 1e-3
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_late_samples_leave_no_lasting_offset_with_the_actual_interval() -> None:
    """One sample in 20 arrives 0.7 T late (a watchdog step first). Measured: fixed period
    |ω̂ − ω| up to 0.22 rad/s with a mean of −0.12 rad/s (the model runs ahead); actual interval
    up to 0.022 rad/s, mean −0.004 rad/s."""
    fixed, real = _rate_errors(False, 0.7), _rate_errors(True, 0.7)
    assert np.max(np.abs(real)) < 0.05 and abs(float(np.mean(real))) < 0.01
    assert abs(float(np.mean(fixed))) > 0.05
    assert np.max(np.abs(fixed)) > 4 * np.max(np.abs(real))


def test_interval_equal_to_the_period_is_bit_identical() -> None:
    """On the fixed grid the firmware passes dt = (now − prev) / 1e9 = T: same numbers as before."""
    rng = np.random.default_rng(3)
    a = AttitudeEstimator(CFG.control.estimator, T)
    b = AttitudeEstimator(CFG.control.estimator, T)
    dt = 1_000_000 / 1e9
    assert dt == T
    for k in range(400):
        att = list(rng.normal(0.0, 0.3, 3))
        w = list(rng.normal(0.0, 2.0, 3))
        tau = list(rng.normal(0.0, 20.0, 3))
        fresh = k % 7 != 3
        a.update(att, w, fresh, tau, J1, NO_CORIOLIS)
        b.update(att, w, fresh, tau, J1, NO_CORIOLIS, dt)
        assert a.x == b.x and a.xdot == b.xdot


def test_a_gap_restarts_the_filter_from_the_sample() -> None:
    est = AttitudeEstimator(CFG.control.estimator, T)
    for _ in range(50):
        est.update([0.1, 0.0, 0.0], [1.0, 0.0, 0.0], True, (30.0, 0.0, 0.0), J1, NO_CORIOLIS, T)
    est.update([0.5, -0.2, 0.1], [0.3, 0.2, -0.1], True, (30.0, 0.0, 0.0), J1, NO_CORIOLIS,
               (MAX_GAP_PERIODS + 1) * T)
    assert est.x == [0.5, -0.2, 0.1]
    assert est.bias == [0.0, 0.0, 0.0] and est.tau_a == [0.0, 0.0, 0.0]
    assert est.xdot == pytest.approx([0.3, 0.2, -0.1], abs=1e-12)


def test_lag_uses_the_interval() -> None:
    """β = exp(−h/τ_lag): after one long interval the modelled applied torque moves further."""
    cfg = replace(CFG.control.estimator, lag_ms=2.0)
    a, b = AttitudeEstimator(cfg, T), AttitudeEstimator(cfg, T)
    for e in (a, b):
        e.update([0.0] * 3, [0.0] * 3, True, (0.0, 0.0, 0.0), J1, NO_CORIOLIS)
    a.update([0.0] * 3, [0.0] * 3, True, (10.0, 0.0, 0.0), J1, NO_CORIOLIS, T)
    b.update([0.0] * 3, [0.0] * 3, True, (10.0, 0.0, 0.0), J1, NO_CORIOLIS, 3 * T)
    assert a.tau_a[0] == pytest.approx(10.0 * (1 - math.exp(-0.5)), rel=1e-12)
    assert b.tau_a[0] == pytest.approx(10.0 * (1 - math.exp(-1.5)), rel=1e-12)


def test_shipped_law_with_the_imu_triggered_loop_flies_paper_realistic() -> None:
    """[loop] imu_trigger = true in lockstep: the steps follow the samples (1 kHz) and the shipped
    law with its estimator meets the scenario's expected outcome (measured: 1° at 311 ms, as on
    the grid)."""
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    cfg = replace(CFG, loop=replace(CFG.loop, imu_trigger=True))
    sc = load_scenario("paper-realistic", motor_names=tuple(m.name for m in cfg.motors),
                       bus_names=tuple(b.name for b in cfg.can.buses))
    s = run_lockstep(cfg, sc, cfg.control.law).summary()
    assert s["passed"], s["why"]
    assert max(s["torque_reversals"]) <= 4
