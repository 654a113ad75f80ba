"""The vectorized mintime law (hil/campaigns/mintime_batch.py) against the scalar firmware law, and in
Monte Carlo."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.control.mintime import MintimeState, eval_axis, min_time_s, plan_axis
from hil.campaigns.batch import BATCH_LAWS, Throws, sample_throws, simulate_batch, success_summary
from hil.campaigns.mintime_batch import eval_arrays, plan_arrays
from hil.runners.offline import simulate


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(-math.pi, math.pi), st.floats(-8.0, 8.0)), min_size=1, max_size=20),
       st.floats(2.0, 40.0), st.floats(0.0, 1.5))
def test_array_plan_matches_scalar_plan(pairs: list[tuple[float, float]], a: float, frac: float) -> None:
    x0 = np.array([p[0] for p in pairs])
    v0 = np.array([p[1] for p in pairs])
    sigma, t1, t2 = plan_arrays(x0, v0, a)
    for j, (x, v) in enumerate(pairs):
        assert t1[j] + t2[j] == pytest.approx(min_time_s(x, v, a), abs=1e-12)
        s = MintimeState()
        plan_axis(s, 0, x, v, a, math.inf)
        tau = frac * (t1[j] + t2[j])
        xa, va, aa = eval_arrays(np.array([tau]), x0[j:j + 1], v0[j:j + 1], sigma[j:j + 1] * a,
                                 t1[j:j + 1], t2[j:j + 1])
        r = s.plan_ref
        eval_axis(s, 0, float(tau), r)
        assert xa[0] == pytest.approx(r.x[0], abs=1e-9)
        assert va[0] == pytest.approx(r.xdot[0], abs=1e-9)
        if abs(tau - t1[j]) > 1e-9 and abs(tau - t1[j] - t2[j]) > 1e-9:
            assert aa[0] == pytest.approx(r.xddot[0], abs=1e-12)


def test_batch_law_flies_like_the_scalar_law(cfg: Any) -> None:
    """Same throws, nominal inertia: batch law + batch plant vs firmware law + scalar plant."""
    x0 = np.radians([[-22.5, 22.5, 0.0], [30.0, -20.0, 10.0], [5.0, 40.0, -30.0]])
    w0 = np.array([[0.0, 0.0, 0.0], [-3.0, 3.0, 0.0], [2.0, -1.0, 2.5]])
    throws = Throws(x0, w0, np.ones((3, 3)))
    b = simulate_batch(cfg, "mintime", throws, duration_s=0.6, record=True)
    assert b.x_traj_rad is not None and b.u_traj_nm is not None
    for j in range(3):
        r = simulate(cfg, "mintime", x0_deg=np.degrees(x0[j]), rates0_rad_s=w0[j], duration_s=0.6)
        assert np.max(np.abs(b.x_traj_rad[:, j, :] - r.x_rad)) < 1e-7
        assert np.max(np.abs(b.u_traj_nm[:, j, :] - r.u_nm)) < 1e-3


@pytest.mark.slow    # 5 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_monte_carlo_mintime_beats_backstepping(cfg: Any) -> None:
    """The bench's envelope (±45°, ±3 rad/s, inertia ±20 %), 1500 seeded throws: success at landing
    t = 1 s is at least backstepping's, and strictly higher when the robot lands sooner (0.5 s)."""
    assert "mintime" in BATCH_LAWS
    throws = sample_throws(1500, seed=7)
    rates = {}
    for dur in (1.0, 0.5):
        for law in ("bs", "mintime"):
            res = simulate_batch(cfg, law, throws, duration_s=dur)
            rates[(law, dur)] = success_summary(res.x_final_rad)["success"]
            assert np.all(res.peak_torque_nm <= cfg.robot.body_torque_limit_nm)
    assert rates[("mintime", 1.0)] >= rates[("bs", 1.0)]
    assert rates[("mintime", 1.0)] > 0.99
    # measured on 10k throws: bs 0.603, mintime 0.980 at 0.5 s
    assert rates[("mintime", 0.5)] > rates[("bs", 0.5)] + 0.2
