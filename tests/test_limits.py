"""Safety limits hold for every input: property tests of the limits stage alone and of the whole
firmware step (whatever the IMU and the motor feedback say, every frame is finite and in limits)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.config import Config
from firmware_py.limits import CLAMPED, NONFINITE, WHEEL_SPEED, Limits, guard_body_rates
from firmware_py.state_machine import State
from tests.test_firmware_fakes import make_rig

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
WILD = st.one_of(ANY_FLOAT, st.floats(-1e3, 1e3), st.sampled_from([0.0, -0.0, 1e308, -1e308, 5e-324]))
LIMS = [22.735, 22.735, 22.735, 22.735, 8.0381, 8.0381, 8.0381, 8.0381]
W_MAX = 150.0


@settings(max_examples=400, deadline=None)
@given(tau=st.lists(WILD, min_size=8, max_size=8), w=st.lists(WILD, min_size=4, max_size=4))
def test_outputs_finite_within_limits_and_never_spin_a_wheel_past_its_limit(tau: list[float],
                                                                           w: list[float]) -> None:
    lim = Limits(LIMS, W_MAX)
    out = list(tau)
    lim.apply(out, w)
    for i in range(8):
        assert math.isfinite(out[i]) and abs(out[i]) <= LIMS[i]
    for i in range(4):
        if not math.isfinite(w[i]):
            assert out[i] == 0.0 and out[(i + 2) % 4] == 0.0   # unknown speed: pair off
        elif abs(w[i]) >= W_MAX:
            assert out[i] * w[i] <= 0.0                      # only torque that slows it down
        elif out[i] * w[i] > 0.0:
            # speeding up inside the taper band: at most the linear taper of the request
            k = min(1.0, (W_MAX - abs(w[i])) / (0.1 * W_MAX))
            req = tau[i] if math.isfinite(tau[i]) else 0.0
            assert abs(out[i]) <= k * abs(req) + 1e-12
    # steering joints are never touched by the wheel-speed stage
    for i in range(4, 8):
        want = tau[i] if math.isfinite(tau[i]) else 0.0
        assert out[i] == max(-LIMS[i], min(LIMS[i], want))


def test_taper_is_linear_in_the_band_and_braking_is_never_reduced() -> None:
    lim = Limits(LIMS, W_MAX, band_rad_s=10.0)
    for w, k in ((100.0, 1.0), (140.0, 1.0), (145.0, 0.5), (149.0, 0.1), (150.0, 0.0), (400.0, 0.0)):
        out = [10.0, 0.0, -10.0, 0.0, 0, 0, 0, 0]
        flags = lim.apply(out, [w, 0.0, -w, 0.0])
        assert out[0] == pytest.approx(10.0 * k) and out[2] == pytest.approx(-10.0 * k)
        assert bool(flags & WHEEL_SPEED) == (k < 1.0)
    out = [-10.0, 0.0, 10.0, 0.0, 0, 0, 0, 0]   # braking both wheels of the pair
    assert lim.apply(out, [400.0, 0.0, -400.0, 0.0]) == 0 and out[0] == -10.0 and out[2] == 10.0


def test_pair_shares_the_smaller_factor() -> None:
    lim = Limits(LIMS, W_MAX, band_rad_s=10.0)
    out = [10.0, 4.0, -10.0, -4.0, 0, 0, 0, 0]
    lim.apply(out, [145.0, 149.0, 0.0, 0.0])   # hub1 at 0.5, hub3 free -> pair 1/3 at 0.5
    assert out[:4] == pytest.approx([5.0, 0.4, -5.0, -0.4])


def test_flags_and_clamp() -> None:
    lim = Limits(LIMS, W_MAX)
    out = [math.nan, 30.0, -math.inf, 0.0, 9.0, -9.0, 1.0, 0.0]
    flags = lim.apply(out, [0.0] * 4)
    assert flags & NONFINITE and flags & CLAMPED and not flags & WHEEL_SPEED
    assert out == [0.0, 22.735, 0.0, 0.0, 8.0381, -8.0381, 1.0, 0.0]


def test_limits_reject_bad_parameters() -> None:
    with pytest.raises(ValueError, match=r"torque_limit_nm\[3\].*-1"):
        Limits([1, 1, 1, -1, 1, 1, 1, 1], W_MAX)
    with pytest.raises(ValueError, match="expected 8 limits, found 7"):
        Limits([1] * 7, W_MAX)
    with pytest.raises(ValueError, match=r"wheel_speed_limit_rad_s.*nan"):
        Limits(LIMS, math.nan)


def test_limits_follow_each_motors_config(cfg: Config) -> None:
    lim = Limits.from_config(cfg)
    by = {m.name: m.torque_limit_nm for m in cfg.motors}
    want = [by[f"hub{i}"] for i in range(1, 5)] + [by[f"steer{i}"] for i in range(1, 5)]
    assert lim.torque_limit_nm == want
    assert lim.wheel_speed_limit_rad_s == cfg.robot.wheel_speed_limit_rad_s


@settings(max_examples=200, deadline=None)
@given(u=st.lists(WILD, min_size=3, max_size=3), rates=st.lists(WILD, min_size=3, max_size=3))
def test_rate_guard_never_spins_an_axis_further(u: list[float], rates: list[float]) -> None:
    out = list(u)
    guard_body_rates(out, rates, 10.0)
    for i in range(3):
        if not math.isfinite(rates[i]):
            assert out[i] == 0.0
        elif abs(rates[i]) > 10.0:
            assert not out[i] * rates[i] > 0.0
        else:
            assert out[i] is u[i] or out[i] == u[i] or (math.isnan(u[i]) and math.isnan(out[i]))


# --------------------------------------------------- whole-step property ---
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(att=st.lists(WILD, min_size=3, max_size=3), rates=st.lists(WILD, min_size=3, max_size=3),
       acc=st.lists(WILD, min_size=3, max_size=3), wheel=st.lists(WILD, min_size=4, max_size=4),
       steer=st.lists(WILD, min_size=4, max_size=4), cycles=st.integers(1, 4))
def test_no_frame_exceeds_its_limit_whatever_the_sensors_say(cfg: Config, att: list[float],
                                                           rates: list[float],
                                                           acc: list[float], wheel: list[float],
                                                           steer: list[float], cycles: int) -> None:
    small = replace(cfg, loop=replace(cfg.loop, telemetry_ring=16))
    fw, imu, hubs, steer_drv, clock = make_rig(small)
    fw.arm()
    fw.step()
    fw.launch()
    clock.advance(1_000_000)
    fw.step()
    assert fw.state is State.AIRBORNE
    imu.attitude_rad[:] = att
    imu.rates_rad_s[:] = rates
    imu.accel_m_s2[:] = acc
    for f, v in zip(hubs.feedback, wheel, strict=True):
        f.vel_rad_s = v
    for f, v in zip(steer_drv.feedback, steer, strict=True):
        f.pos_rad = v
    for _ in range(cycles):
        clock.advance(1_000_000)
        fw.step()
    lim = {m.name: m.torque_limit_nm for m in cfg.motors}
    for drv in (hubs, steer_drv):
        for _, frame in drv.sent:
            for name, t in zip(drv.names, frame, strict=True):
                assert math.isfinite(t) and abs(t) <= lim[name]
    for i, w in enumerate(wheel):
        t = hubs.sent[-1][1][i]
        if math.isfinite(w) and abs(w) >= cfg.robot.wheel_speed_limit_rad_s:
            assert t * w <= 0.0
    # non-finite sensor data can only ever mean FAULT (and then zero torque)
    if not all(math.isfinite(v) for v in att + rates + acc + wheel + steer):
        assert fw.state is State.FAULT
        assert all(t == 0.0 for t in hubs.sent[-1][1] + steer_drv.sent[-1][1])
