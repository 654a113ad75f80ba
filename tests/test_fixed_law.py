"""Fixed-point laws against the float laws: error bound, no overflow in the envelope, graceful outside."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import math
import textwrap
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import fixedpoint as fp
from firmware_py.config import Config
from firmware_py.control import AttitudeLaw, LawState, Reference, make_law
from firmware_py.control.backstepping import AdaptiveBacksteppingLaw
from firmware_py.control.fixed import (
    TORQUE_MAX_NM,
    FixedAttitudeLaw,
    FixedLawState,
    envelope_magnitudes,
    l_hat_update_error_bound,
    no_integer_image,
    torque_error_bound_nm,
)
from firmware_py.errors import ConfigError
from firmware_py.model import AxisModel, clamp_axes

LAWS = ("pd", "fl", "bs", "abs")
TOL_NM = 0.01


def fixed_cfg(cfg: Config, **control: Any) -> Config:
    return dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, arithmetic="fixed", **control))


@pytest.fixture(scope="module")
def laws(cfg: Config) -> dict[str, tuple[AttitudeLaw, FixedAttitudeLaw]]:
    fc = fixed_cfg(cfg)
    out = {}
    for n in LAWS:
        fx = make_law(n, fc)
        assert isinstance(fx, FixedAttitudeLaw)
        out[n] = (make_law(n, cfg), fx)
    return out


def model_at(cfg: Config, d1_deg: float, d2_deg: float, scale: float) -> AxisModel:
    p = cfg.robot
    q = dataclasses.replace(p, J_B_kgm2=tuple(v * scale for v in p.J_B_kgm2),
                            J_W_kgm2=tuple(v * scale for v in p.J_W_kgm2),
                            J_mW_kgm2=tuple(v * scale for v in p.J_mW_kgm2))
    return AxisModel(q, math.radians(d1_deg), math.radians(d2_deg))


def run_pair(flt: AttitudeLaw, fx: FixedAttitudeLaw, x: list[float], w: list[float], ref: Reference,
             model: AxisModel, l_hat: list[float]) -> tuple[list[float], list[float], LawState, LawState]:
    s_float, s_fixed = flt.new_state(), fx.new_state()
    s_float.l_hat[:] = l_hat
    s_fixed.l_hat[:] = l_hat
    u_float, u_fixed = [0.0] * 3, [0.0] * 3
    flt.step(x, w, ref, model, s_float, u_float)
    fx.step(x, w, ref, model, s_fixed, u_fixed)
    return u_float, u_fixed, s_float, s_fixed


def check_pair(cfg: Config, name: str, flt: AttitudeLaw, fx: FixedAttitudeLaw, x: list[float],
               w: list[float], ref: Reference, model: AxisModel, l_hat: list[float]) -> float:
    """Assert the envelope guarantees for one state; return the largest torque difference."""
    fp.SATURATION.reset()
    u_float, u_fixed, s_float, s_fixed = run_pair(flt, fx, x, w, ref, model, l_hat)
    assert fp.SATURATION.count == 0, f"{name}: saturation inside the envelope"
    bound = torque_error_bound_nm(fx)
    worst = 0.0
    for i in range(3):
        assert abs(u_float[i]) < TORQUE_MAX_NM  # inside the torque format's int32 range
        d = abs(u_fixed[i] - u_float[i])
        assert d <= bound <= TOL_NM, (name, i, d, bound)
        worst = max(worst, d)
    lim = cfg.robot.body_torque_limit_nm
    clamp_axes(u_float, lim)
    clamp_axes(u_fixed, lim)
    for i in range(3):
        assert abs(u_fixed[i] - u_float[i]) <= TOL_NM
    if fx.adaptive:
        eb = l_hat_update_error_bound(fx)
        for i in range(3):
            assert abs(s_fixed.l_hat[i] - s_float.l_hat[i]) <= eb
    return worst


angle = st.floats(min_value=-math.pi, max_value=math.pi)
rate = st.floats(min_value=-35.0, max_value=35.0)
accel = st.floats(min_value=-1000.0, max_value=1000.0)
lhat = st.floats(min_value=-50.0, max_value=50.0)
vec = st.lists


@pytest.mark.parametrize("name", LAWS)
@given(x=vec(angle, min_size=3, max_size=3), w=vec(rate, min_size=3, max_size=3),
       xd=vec(angle, min_size=3, max_size=3), xd_dot=vec(rate, min_size=3, max_size=3),
       xd_ddot=vec(accel, min_size=3, max_size=3), l_hat=vec(lhat, min_size=3, max_size=3),
       d1=st.floats(-90.0, 90.0), d2=st.floats(-90.0, 90.0), scale=st.floats(0.8, 1.2))
@settings(max_examples=150, deadline=None)
def test_fixed_matches_float_inside_envelope(cfg: Config, laws: dict[str, Any], name: str, x: list[float],
                                             w: list[float], xd: list[float], xd_dot: list[float],
                                             xd_ddot: list[float], l_hat: list[float], d1: float, d2: float,
                                             scale: float) -> None:
    flt, fx = laws[name]
    check_pair(cfg, name, flt, fx, x, w, Reference(xd, xd_dot, xd_ddot), model_at(cfg, d1, d2, scale), l_hat)


@pytest.mark.parametrize("name", LAWS)
def test_envelope_corners(cfg: Config, laws: dict[str, Any], name: str) -> None:
    """Every sign pattern at the envelope's edges (where |a| and |u| are largest): no saturation."""
    flt, fx = laws[name]
    pi, W = math.pi, 35.0
    models = [model_at(cfg, 45.0, -45.0, 1.2), model_at(cfg, 90.0, 90.0, 1.2), model_at(cfg, -90.0, 0.0, 0.8)]
    largest = 0.0
    for m, s, ws, sa, sl in itertools.product(models, (1.0, -1.0), itertools.product((1.0, -1.0), repeat=3),
                                              (1.0, -1.0), (1.0, -1.0)):
        ref = Reference([s * pi] * 3, [s * W] * 3, [sa * 1000.0] * 3)
        w = [-s * W * ws[0], -s * W * ws[1], -s * W * ws[2]]
        u_float = [0.0] * 3
        check_pair(cfg, name, flt, fx, [-s * pi] * 3, w, ref, m, [sl * 50.0] * 3)
        flt.step([-s * pi] * 3, w, ref, m, flt.new_state(), u_float)
        largest = max(largest, *map(abs, u_float))
    # The corners really do reach deep into the formats (bs: |u| ~ 6e5 N·m of 1.05e6).
    assert largest > 0.3 * envelope_magnitudes(fx)["torque"][0]


@pytest.mark.parametrize("name", LAWS)
def test_analytic_bound_below_requirement(laws: dict[str, Any], name: str) -> None:
    _, fx = laws[name]
    b = torque_error_bound_nm(fx)
    assert 0.0 < b < TOL_NM / 3
    # no magnitude inside the envelope exceeds its format's range
    for key, (mag, frac) in envelope_magnitudes(fx).items():
        assert mag < fp.q_max(frac), key


huge = st.floats(min_value=-1e12, max_value=1e12)


@pytest.mark.parametrize("name", LAWS)
@given(x=vec(huge, min_size=3, max_size=3), w=vec(huge, min_size=3, max_size=3),
       l_hat=vec(st.floats(-1e6, 1e6), min_size=3, max_size=3))
@settings(max_examples=100, deadline=None)
def test_outside_envelope_saturates_gracefully(cfg: Config, laws: dict[str, Any], name: str, x: list[float],
                                               w: list[float], l_hat: list[float]) -> None:
    flt, fx = laws[name]
    _, u_fixed, _, s_fixed = run_pair(flt, fx, x, w, Reference(), AxisModel.nominal(cfg.robot), l_hat)
    for i in range(3):
        assert math.isfinite(u_fixed[i]) and abs(u_fixed[i]) <= TORQUE_MAX_NM
        if fx.adaptive:
            assert abs(s_fixed.l_hat[i]) <= cfg.control.abs.l_hat_limit_rad_s2


@pytest.mark.parametrize("name", LAWS)
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("v", [40.0, 1e3, 1e6, 1e12, -40.0, -1e3, -1e6, -1e12])
def test_no_wraparound_single_axis(cfg: Config, laws: dict[str, Any], name: str, axis: int, v: float) -> None:
    """One huge error on one axis (no Coriolis coupling): saturated, same sign as the float law, never
    wrapped; after the clamp both command the same limit torque."""
    flt, fx = laws[name]
    lim = cfg.robot.body_torque_limit_nm
    m = AxisModel.nominal(cfg.robot)
    x = [0.0] * 3
    x[axis] = v
    fp.SATURATION.reset()
    u_float, u_fixed, _, _ = run_pair(flt, fx, x, [0.0] * 3, Reference(), m, [0.0] * 3)
    assert math.copysign(1.0, u_fixed[axis]) == math.copysign(1.0, u_float[axis]) == -math.copysign(1.0, v)
    if abs(v) > 8.0:  # beyond the angle format Q3.28: saturation was counted
        assert fp.SATURATION.count > 0
    clamp_axes(u_float, lim)
    clamp_axes(u_fixed, lim)
    assert u_fixed == u_float and abs(u_fixed[axis]) == lim
    w = [0.0] * 3
    w[axis] = v
    u_float, u_fixed, _, _ = run_pair(flt, fx, [0.0] * 3, w, Reference(), m, [0.0] * 3)
    clamp_axes(u_float, lim)
    clamp_axes(u_fixed, lim)
    assert u_fixed == u_float and abs(u_fixed[axis]) == lim


@pytest.mark.parametrize("name", LAWS)
def test_non_finite_inputs(cfg: Config, laws: dict[str, Any], name: str) -> None:
    _, fx = laws[name]
    m = AxisModel.nominal(cfg.robot)
    st_ = fx.new_state()
    u = [1.0, 1.0, 1.0]
    fx.step([0.1, math.nan, 0.0], [0.0] * 3, Reference(), m, st_, u)
    assert all(math.isnan(v) for v in u)
    assert clamp_axes(u, cfg.robot.body_torque_limit_nm) and u == [0.0, 0.0, 0.0]  # fault -> zero torque
    assert st_.l_hat == [0.0, 0.0, 0.0]
    fx.step([math.inf, 0.0, 0.0], [0.0] * 3, Reference(), m, st_, u)
    assert math.isfinite(u[0]) and u[0] < 0.0


def test_steering_change_requantizes(cfg: Config, laws: dict[str, Any]) -> None:
    flt, fx = laws["bs"]
    m = AxisModel.nominal(cfg.robot)
    s_fixed = fx.new_state()
    assert isinstance(s_fixed, FixedLawState)
    x, w, ref = [0.3, -0.2, 0.1], [2.0, -3.0, 1.0], Reference()
    u0, u1, u_float = [0.0] * 3, [0.0] * 3, [0.0] * 3
    fx.step(x, w, ref, m, s_fixed, u0)
    j1_before = list(s_fixed.j1_q)
    m.update(cfg.robot, math.radians(80.0), math.radians(-10.0))  # in place, as the loop does
    fx.step(x, w, ref, m, s_fixed, u1)
    flt.step(x, w, ref, m, flt.new_state(), u_float)
    assert s_fixed.j1_q != j1_before
    assert s_fixed.j1_q[0] == fp.to_q(m.j1[0], 29)
    for i in range(3):
        assert abs(u1[i] - u_float[i]) <= torque_error_bound_nm(fx)
    assert abs(u1[1] - u0[1]) > 0.01  # J1_y changed with δ: the new model is really used


def test_seeded_l_hat_and_copy(cfg: Config, laws: dict[str, Any]) -> None:
    _, fx = laws["abs"]
    flt = AdaptiveBacksteppingLaw(cfg.control.abs, cfg.control.period_s)
    m = AxisModel.nominal(cfg.robot)
    s_float, s_fixed = flt.new_state(), fx.new_state()
    assert isinstance(s_fixed, FixedLawState)
    s_float.l_hat[:] = [3.0, -4.0, 1.5]
    s_fixed.l_hat[:] = [3.0, -4.0, 1.5]  # seeding through the float view is noticed
    u_float, u_fixed = [0.0] * 3, [0.0] * 3
    x, w = [0.2, -0.3, 0.05], [1.0, 2.0, -0.5]
    for _ in range(200):
        flt.step(x, w, Reference(), m, s_float, u_float)
        fx.step(x, w, Reference(), m, s_fixed, u_fixed)
    for i in range(3):
        assert abs(u_fixed[i] - u_float[i]) <= TOL_NM
        assert abs(s_fixed.l_hat[i] - s_float.l_hat[i]) < 1e-4  # 200 updates, each within its bound
        assert s_fixed.l_hat[i] == s_fixed.l_hat_q[i] * 2.0**-22  # exact float image of the integer
    c = s_fixed.copy()
    ua, ub = [0.0] * 3, [0.0] * 3
    fx.step(x, w, Reference(), m, s_fixed, ua)
    fx.step(x, w, Reference(), m, c, ub)
    assert ua == ub and c.l_hat_q == s_fixed.l_hat_q
    s_fixed.reset()
    assert s_fixed.l_hat_q == [0, 0, 0] and s_fixed.l_hat == [0.0, 0.0, 0.0]


def test_integer_core_has_no_float_or_division() -> None:
    """The per-axis core (everything between quantization and the torque's float image) is integer-only."""
    src = textwrap.dedent(inspect.getsource(FixedAttitudeLaw._axis))
    tree = ast.parse(src)
    for node in ast.walk(tree):
        assert not isinstance(node, ast.Div | ast.FloorDiv | ast.Mod | ast.Pow), ast.dump(node)
        if isinstance(node, ast.Constant):
            assert not isinstance(node.value, float), node.value
        if isinstance(node, ast.Name):
            assert node.id not in ("math", "float", "to_q", "from_q"), node.id


def test_wrong_state_type_is_rejected(cfg: Config, laws: dict[str, Any]) -> None:
    _, fx = laws["bs"]
    with pytest.raises(TypeError, match="FixedLawState"):
        fx.step([0.0] * 3, [0.0] * 3, Reference(), AxisModel.nominal(cfg.robot), LawState(), [0.0] * 3)


def test_make_law_selects_by_arithmetic(cfg: Config) -> None:
    for n in LAWS:
        assert not isinstance(make_law(n, cfg), FixedAttitudeLaw)
        law = make_law(n, fixed_cfg(cfg))
        assert isinstance(law, FixedAttitudeLaw) and law.name == n
        assert law.adaptive == (n == "abs")
    with pytest.raises(ConfigError, match="fixed"):
        make_law("mintime", fixed_cfg(cfg))


def test_gains_that_overflow_the_envelope_are_refused(cfg: Config) -> None:
    bs = dataclasses.replace(cfg.control.bs, k2=5000.0)
    with pytest.raises(ConfigError, match=r"accel.*control\.bs"):
        make_law("bs", fixed_cfg(cfg, bs=bs))
    fast = dataclasses.replace(cfg, imu=dataclasses.replace(cfg.imu, max_rate_rad_s=60.0))
    with pytest.raises(ConfigError, match=r"rate_product.*max_rate_rad_s = 60"):
        make_law("fl", fixed_cfg(fast))
    make_law("pd", fixed_cfg(fast))  # PD has no rate products: 60 rad/s still fits


_FINITE = st.floats(-1e300, 1e300)      # fifteen of them cannot overflow the sum to ±inf


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(_FINITE, st.sampled_from([math.nan, math.inf, -math.inf])), min_size=15,
                max_size=15), st.sampled_from(("bs", "sbs")))
def test_the_nan_boundary_of_the_fixed_laws(cfg: Config, vals: list[float], name: str) -> None:
    """no_integer_image is true exactly for a NaN or both infinities among the 15 inputs (checked
    element by element here), and then a fixed-point law answers NaN on every axis."""
    x, w, rx, rv, ra = (vals[i:i + 3] for i in range(0, 15, 3))
    ref = Reference(rx, rv, ra)
    expected = any(math.isnan(v) for v in vals) or (math.inf in vals and -math.inf in vals)
    assert no_integer_image(x, w, ref) is expected
    if expected:
        law = make_law(name, dataclasses.replace(cfg, control=dataclasses.replace(cfg.control,
                                                                                 arithmetic="fixed")))
        assert isinstance(law, FixedAttitudeLaw) or type(law).__name__.startswith("Fixed"), law
        u = [1.0, 1.0, 1.0]
        law.step(x, w, ref, AxisModel.nominal(cfg.robot), law.new_state(), u)
        assert all(math.isnan(v) for v in u)
