"""The estimator gain is the stabilising solution of the filter's DARE (not the last value of a loop),
checked against scipy's independent solver; configs without one are refused in one line."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import solve_discrete_are

from firmware_py.config import EstimatorConfig
from firmware_py.errors import ConfigError
from firmware_py.estimator import (
    model_matrices,
    noise_matrices,
    riccati_residual,
    solve_filter_dare,
    steady_state_gain,
)
from tests.cli_run import agro

ROOT = Path(__file__).resolve().parents[1]
CFG = EstimatorConfig(kind="kalman")


def scipy_gain(cfg: EstimatorConfig, period_s: float) -> np.ndarray:
    f, _, h = model_matrices(period_s)
    q, r = noise_matrices(cfg, period_s)
    p = solve_discrete_are(f.T, h.T, q, r)              # the dual (control) form: A = F', B = H'
    return np.asarray(p @ h.T @ np.linalg.inv(h @ p @ h.T + r))


@settings(max_examples=60, deadline=None)
@given(period_s=st.sampled_from([5e-4, 1e-3, 2e-3, 1e-2]),
       att_deg=st.floats(1e-3, 5.0), rate=st.floats(1e-4, 0.5),
       accel=st.floats(1e-2, 1e3), walk=st.floats(1e-5, 1.0))
def test_gain_matches_scipy_solve_discrete_are(period_s: float, att_deg: float, rate: float,
                                               accel: float, walk: float) -> None:
    cfg = replace(CFG, attitude_noise_deg=att_deg, rate_noise_rad_s=rate, accel_noise_rad_s2=accel,
                  bias_walk_rad_s=walk)
    k_ref = scipy_gain(cfg, period_s)
    k = steady_state_gain(cfg, period_s)
    np.testing.assert_allclose(k, k_ref, rtol=1e-6, atol=1e-9 * float(np.max(np.abs(k_ref))))
    # the filter it gives is stable: error dynamics (I − K H) F inside the unit circle
    f, _, h = model_matrices(period_s)
    assert max(abs(np.linalg.eigvals((np.eye(3) - k @ h) @ f))) < 1.0


def test_solution_has_small_residual_and_a_perturbed_one_does_not() -> None:
    f, _, h = model_matrices(1e-3)
    q, r = noise_matrices(CFG, 1e-3)
    p = solve_filter_dare(f, h, q, r)
    assert p is not None
    assert riccati_residual(p, f, h, q, r) < 1e-9
    assert riccati_residual(p * 1.01, f, h, q, r) > 1e-6    # the residual check can fail


def test_bias_walk_zero_is_refused_quickly_naming_the_key() -> None:
    """Old code: 200 000 iterations (~57 s in check-config), then the unconverged last gain was flown."""
    with pytest.raises(ConfigError, match=r"control\.estimator.*bias_walk_rad_s = 0.*"
                                          r"expected bias_walk_rad_s > 0"):
        steady_state_gain(replace(CFG, bias_walk_rad_s=0.0), 1e-3)


def test_check_config_refuses_bias_walk_zero_in_one_line(tmp_path: Path) -> None:
    text = (ROOT / "config" / "agro.toml").read_text(encoding="utf-8")
    assert "bias_walk_rad_s" in text
    bad = tmp_path / "walk0.toml"
    bad.write_text("\n".join("bias_walk_rad_s = 0.0" if ln.split("=")[0].strip() == "bias_walk_rad_s" else ln
                             for ln in text.splitlines()) + "\n", encoding="utf-8")
    rc, _out, err = agro("check-config", "--config", str(bad))
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "bias_walk_rad_s" in lines[0] and "Traceback" not in err


def test_gain_is_the_fixed_point_of_the_recursion() -> None:
    """Independent of scipy: one more Riccati step from the solution's P changes K by nothing."""
    f, _, h = model_matrices(1e-3)
    q, r = noise_matrices(CFG, 1e-3)
    k = steady_state_gain(CFG, 1e-3)
    p = solve_filter_dare(f, h, q, r)
    assert p is not None
    post = (np.eye(3) - k @ h) @ p
    pm = f @ post @ f.T + q
    k_next = pm @ h.T @ np.linalg.inv(h @ pm @ h.T + r)
    np.testing.assert_allclose(k_next, k, rtol=1e-8, atol=1e-12)
    assert math.isfinite(float(np.sum(k)))
