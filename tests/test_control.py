"""Control laws: each step against an independent numpy transcription of the paper's equations."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.control import LAW_FACTORIES, Reference, make_law
from firmware_py.errors import ConfigError
from firmware_py.model import AxisModel

vec = st.lists(st.floats(min_value=-3.0, max_value=3.0, allow_nan=False), min_size=3, max_size=3)


def paper_torque(name: str, cfg: Any, x: np.ndarray, w: np.ndarray, ref: Reference, l_hat: np.ndarray
                 ) -> np.ndarray:
    """The paper's laws written out directly from docs/design.md §5 (vector form, numpy)."""
    m = AxisModel.nominal(cfg.robot)
    j1 = np.array(m.j1)
    j2 = np.array([cfg.robot.J_B_kgm2[1] - cfg.robot.J_B_kgm2[2] - cfg.robot.J_mW_kgm2[0],
                   -cfg.robot.J_B_kgm2[0] + cfg.robot.J_B_kgm2[2] - cfg.robot.J_mW_kgm2[1],
                   cfg.robot.J_B_kgm2[0] - cfg.robot.J_B_kgm2[1]])
    f = j2 * np.array([w[1] * w[2], w[0] * w[2], w[0] * w[1]]) / j1
    e1 = np.array(ref.x) - x
    e1d = np.array(ref.xdot) - w
    xdd = np.array(ref.xddot)
    if name in ("pd", "fl"):
        g = cfg.control.pd
        v = g.kd * e1d + g.kp * e1
        return j1 * (v - f + xdd) if name == "fl" else j1 * v
    g = cfg.control.bs if name == "bs" else cfg.control.abs
    e2 = e1d + g.k1 * e1
    return j1 * (g.gamma / g.lambda_ * e1 - f - l_hat + xdd + g.k1 * e1d + g.k2 * e2)


@pytest.mark.parametrize("name", ["pd", "fl", "bs", "abs"])
@settings(max_examples=60, deadline=None)
@given(x=vec, w=vec, xd=vec, xdd=vec, lh=vec)
def test_step_matches_the_papers_equations(cfg: Any, name: str, x: list[float], w: list[float],
                                           xd: list[float], xdd: list[float], lh: list[float]) -> None:
    law = make_law(name, cfg)
    st_ = law.new_state()
    st_.l_hat[:] = lh
    ref = Reference(xd, [0.1, -0.2, 0.3], xdd)
    out = [0.0] * 3
    law.step(x, w, ref, AxisModel.nominal(cfg.robot), st_, out)
    want = paper_torque(name, cfg, np.array(x), np.array(w), ref, np.array(lh))
    assert out == pytest.approx(want, rel=1e-12, abs=1e-9)


def test_adaptive_update_integrates_minus_sigma_inv_lambda_e2(cfg: Any) -> None:
    law = make_law("abs", cfg)
    st_ = law.new_state()
    x, w = [0.1, -0.2, 0.0], [0.5, 0.0, -1.0]
    law.step(x, w, Reference(), AxisModel.nominal(cfg.robot), st_, [0.0] * 3)
    g, dt = cfg.control.abs, cfg.control.period_s
    e2 = -np.array(w) + g.k1 * -np.array(x)
    assert st_.l_hat == pytest.approx(list(-dt * g.lambda_ / g.sigma * e2))


def test_adaptive_estimate_is_clamped(cfg: Any) -> None:
    law = make_law("abs", cfg)
    st_ = law.new_state()
    for _ in range(1000):
        law.step([1.0, 1.0, 1.0], [0.0] * 3, Reference(), AxisModel.nominal(cfg.robot), st_, [0.0] * 3)
    assert max(abs(v) for v in st_.l_hat) == cfg.control.abs.l_hat_limit_rad_s2


def test_non_adaptive_law_keeps_estimate(cfg: Any) -> None:
    law = make_law("bs", cfg)
    st_ = law.new_state()
    law.step([1.0, 1.0, 1.0], [0.0] * 3, Reference(), AxisModel.nominal(cfg.robot), st_, [0.0] * 3)
    assert st_.l_hat == [0.0, 0.0, 0.0]


def test_unknown_law_is_a_config_error(cfg: Any) -> None:
    with pytest.raises(ConfigError, match="found 'nope'"):
        make_law("nope", cfg)
    assert {"pd", "fl", "bs", "abs"} <= set(LAW_FACTORIES)
