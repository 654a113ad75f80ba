"""Steering reconfiguration in the firmware: firmware_py/steering.SpreadReconfig,
control.steering / control.body_box, scenarios steering-reconfig(-fixed), hil/studies/reconfig_hil.py."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.motor import AxisFeedback
from firmware_py.config import Config, SteeringConfig, load_raw, parse_config
from firmware_py.errors import ConfigError
from firmware_py.steering import (
    SpreadReconfig,
    authority_j1_rad_s2,
    optimal_half_spread_rad,
    split_spread_torque,
    spread_room_rad,
)
from hil.robot.body import RobotFeatures, SimRobot, Throw
from hil.runners.lockstep import HilResult, run_lockstep
from hil.scenario import load_scenario
from hil.studies.reconfig_hil import case_scenario

T = 1e-3


# ------------------------------------------------------------------ config ---
def test_steering_config_defaults_and_errors(cfg: Config) -> None:
    assert cfg.control.steering == SteeringConfig() and cfg.control.steering.mode == "fixed"
    assert cfg.control.body_box is True
    raw = load_raw()
    raw["control"]["steering"]["mode"] = "wiggle"
    with pytest.raises(ConfigError, match=r"control\.steering\.mode: expected one of 'fixed', 'reconfig', "
                                          r"found 'wiggle'"):
        parse_config(raw, "x.toml")
    raw = load_raw()
    raw["control"]["steering"]["spread_min_deg"] = 170.0
    with pytest.raises(ConfigError, match=r"control\.steering\.spread_min_deg: expected a number < "
                                          r"spread_max_deg = 160, found 170"):
        parse_config(raw, "x.toml")


# ------------------------------------------------------------- closed form ---
@settings(max_examples=200, deadline=None)
@given(st.floats(-60.0, 60.0), st.floats(-math.pi, math.pi))
def test_closed_form_spread_maximizes_hub_authority(mean_deg: float, ang: float) -> None:
    """tan³ s* = a/b against a brute-force grid of the exact authority (J1 = 1, hub limit only)."""
    m = math.radians(mean_deg)
    tx, ty = math.cos(ang), math.sin(ang)
    # clipped to the grid's range, as the firmware clips it to [spread_min, spread_max]/2: the cost
    # a/sin s + b/cos s is convex, so the clipped optimum is the constrained one
    s = min(max(optimal_half_spread_rad(tx, ty, m), 0.002), 0.5 * math.pi - 0.002)
    k_star = authority_j1_rad_s2(m + s, m - s, 1.0, 1.0, 22.735, tx, ty)
    grid = np.linspace(0.002, 0.5 * math.pi - 0.002, 2000)
    k_grid = max(authority_j1_rad_s2(m + g, m - g, 1.0, 1.0, 22.735, tx, ty) for g in grid)
    assert k_star >= k_grid * (1.0 - 1e-6)


def test_closed_form_known_directions() -> None:
    assert optimal_half_spread_rad(1.0, 0.0, 0.0) == pytest.approx(0.5 * math.pi)   # roll: σ → 180°
    assert optimal_half_spread_rad(0.0, 1.0, 0.0) == pytest.approx(0.0)             # pitch: σ → 0°
    r = math.sqrt(0.5)
    assert optimal_half_spread_rad(r, r, 0.0) == pytest.approx(0.25 * math.pi)      # diagonal: ±45°


# ----------------------------------------------------- commanding function ---
def _fb(pos: list[float], vel: list[float], rx_ns: int) -> list[AxisFeedback]:
    out = []
    for p, v in zip(pos, vel, strict=True):
        f = AxisFeedback()
        f.pos_rad, f.vel_rad_s, f.vel_rx_ns = p, v, rx_ns
        out.append(f)
    return out


angle = st.one_of(st.floats(-2.0, 2.0), st.just(math.nan), st.just(math.inf))
cycle = st.tuples(st.lists(angle, min_size=4, max_size=4),
                  st.lists(st.floats(-20.0, 20.0), min_size=4, max_size=4), st.floats(-1.0, 1.0),
                  st.floats(-1.0, 1.0), st.floats(-8.0381, 8.0381),
                  st.integers(0, 30), st.booleans())


@settings(max_examples=150, deadline=None)
@given(st.lists(cycle, min_size=1, max_size=40), st.sampled_from(["release", "continuous"]), st.booleans())
def test_spread_command_never_leaves_joint_limits(cfg: Config, cycles: list[Any], choose: str,
                                                  box: bool) -> None:
    """Any measured angles (also outside the limits, NaN, inf), errors and yaw torques: the commanded
    angles stay inside [steer_min + margin, steer_max − margin], σ_ref moves at most 2·slew·T per cycle
    (unless the joint room shrank under it), every joint torque stays within its limit and the spread
    part adds no net yaw (Σ of the four joint torques = 4 × the clipped τδ)."""
    p = cfg.robot
    sc = replace(cfg.control.steering, mode="reconfig", choose=choose)
    sp = SpreadReconfig(p, sc, T, p.body_torque_limit_nm if box else math.inf)
    lo, hi = math.radians(p.steer_min_deg), math.radians(p.steer_max_deg)
    mg = math.radians(sc.limit_margin_deg)
    lim = p.steer_torque_limit_nm
    sp.reset()
    now = 1_000_000_000
    rx = now
    for pos, vel, ex, ey, td, dt_ms, new_sample in cycles:
        now += round(T * 1e9)
        if new_sample:
            rx = now - dt_ms * 1_000_000
        act = [0.0, 0.0, 0.0, 0.0, td, td, td, td]
        ref0, starting = sp.ref, sp.fresh      # the first valid cycle starts σ_ref at the measurement
        sp.step(now, ex, ey, (0.0, 0.0, 0.0), _fb(pos, vel, rx), 0.98, 1.35, act)
        assert lo + mg - 1e-12 <= sp.cmd_rad[0] <= hi - mg + 1e-12
        assert lo + mg - 1e-12 <= sp.cmd_rad[1] <= hi - mg + 1e-12
        assert sp.cmd_rad[0] >= sp.cmd_rad[1] - 1e-12
        if sp.valid:
            mean = 0.25 * sum(pos)
            _m, room = spread_room_rad(mean, lo, hi, mg)
            assert sp.ref <= room + 1e-12
            assert starting or abs(sp.ref - ref0) <= sp.rate_max * T * (1 + 1e-9) or sp.ref == room
        for i in range(4, 8):
            assert abs(act[i]) <= lim + 1e-9
        head = lim - abs(sp.tau_nm)
        assert sum(act[4:8]) == pytest.approx(4.0 * max(-head, min(head, td)), abs=1e-9)
        assert act[4] == act[6] and act[5] == act[7]


def test_stale_or_missing_feedback_gives_no_spread_torque(cfg: Config) -> None:
    p = cfg.robot
    sp = SpreadReconfig(p, replace(cfg.control.steering, mode="reconfig"), T)
    sp.reset()
    act = [0.0] * 4 + [1.0] * 4
    sp.step(10**9, 0.5, 0.0, (0.0, 0.0, 0.0), _fb([0.8, -0.8, 0.8, -0.8], [0.0] * 4, -1), 1.0, 1.0, act)
    assert act[4:] == [1.0] * 4 and sp.tau_nm == 0.0
    sp.step(10**9, 0.5, 0.0, (0.0, 0.0, 0.0), _fb([0.8, -0.8, 0.8, -0.8], [0.0] * 4, 10**9 - 60_000_000),
            1.0, 1.0, act)
    assert act[4:] == [1.0] * 4 and sp.tau_nm == 0.0


# --------------------------------------------------- yaw reaction, the plant ---
def _plant(cfg: Config) -> SimRobot:
    f = RobotFeatures(dynamics="rigid", steering_dynamics=True, module_inertia_kgm2=0.02, substeps=10)
    return SimRobot(cfg.robot, f, Throw(release_s=0.0, height_m=100.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def _fly(r: SimRobot, act: list[float], n: int) -> None:
    r.tau_cmd_nm[:] = act
    for _ in range(n):
        r.advance(T)


def test_spread_torque_has_no_net_yaw_reaction_in_the_plant(cfg: Config) -> None:
    """The plant (hil/robot/body.py, free modules): τσ on the two pairs with opposite signs changes the
    spread as J_m σ̈ = 2 τσ and leaves the body's yaw rate exactly as τδ alone leaves it."""
    ts, td, n = 0.5, 0.3, 20
    jm = 0.02
    with_spread = _plant(cfg)
    act = [0.0, 0.0, 0.0, 0.0, td, td, td, td]
    split_spread_torque(act, ts, cfg.robot.steer_torque_limit_nm)
    assert act[4:] == [td - ts, td + ts, td - ts, td + ts]
    _fly(with_spread, act, n)
    yaw_only = _plant(cfg)
    _fly(yaw_only, [0.0, 0.0, 0.0, 0.0, td, td, td, td], n)
    assert with_spread.rates_rad_s[2] == pytest.approx(yaw_only.rates_rad_s[2], rel=1e-9, abs=1e-12)
    assert abs(yaw_only.rates_rad_s[2]) > 1e-3                     # τδ does turn the body
    d = with_spread.delta_rad
    sigma = 0.5 * (d[0] + d[2] - d[1] - d[3])
    t = n * T
    assert sigma - math.pi / 2 == pytest.approx(0.5 * (2.0 * ts / jm) * t * t, rel=1e-6)
    # the same torque on one pair only (not yaw-neutral) does turn the body
    one_pair = _plant(cfg)
    _fly(one_pair, [0.0, 0.0, 0.0, 0.0, -ts, 0.0, -ts, 0.0], n)
    assert abs(one_pair.rates_rad_s[2]) > 1e-3


# ------------------------------------------------------------ lockstep HIL ---
@contextmanager
def _recording() -> Iterator[list[tuple[float, ...]]]:
    """Record (cmd δ1, cmd δ2, τσ, the four steering-joint torques the firmware then sends) of every
    SpreadReconfig.step (delegates unchanged)."""
    log: list[tuple[float, ...]] = []
    orig = SpreadReconfig.step

    def step(self: SpreadReconfig, *a: Any) -> None:
        orig(self, *a)
        act = a[-1]
        log.append((self.cmd_rad[0], self.cmd_rad[1], self.tau_nm, act[4], act[5], act[6], act[7]))

    SpreadReconfig.step = step  # type: ignore[method-assign]
    try:
        yield log
    finally:
        SpreadReconfig.step = orig  # type: ignore[method-assign]


_FLOWN: dict[tuple[Any, ...], HilResult] = {}


def _flight(cfg: Config, x0: tuple[float, float, float], mode: str, box: bool) -> HilResult:
    key = (x0, mode, box)
    if key not in _FLOWN:
        base = load_scenario("steering-reconfig")
        _FLOWN[key] = run_lockstep(cfg, case_scenario(base, x0, (0.0, 0.0, 0.0), mode, "release", box), "bs")
    return _FLOWN[key]


def test_reconfig_flight_stays_in_joint_limits_slew_and_torque(cfg: Config) -> None:
    p = cfg.robot
    with _recording() as log:
        res = run_lockstep(cfg, load_scenario("steering-reconfig"), "bs")
    assert res.summary()["passed"], res.summary()["why"]
    cmd = np.asarray(log)
    lo, hi = p.steer_min_deg, p.steer_max_deg
    assert len(cmd) > 300 and np.all(np.degrees(cmd[:, :2]) >= lo) and np.all(np.degrees(cmd[:, :2]) <= hi)
    assert np.max(np.abs(cmd[:, 2])) <= cfg.control.steering.torque_share * p.steer_torque_limit_nm + 1e-9
    d = np.asarray(res.series.delta_rad)
    sigma = 0.5 * (d[:, 0] + d[:, 2] - d[:, 1] - d[:, 3])
    assert math.degrees(sigma.max()) > 150.0                       # it did widen the spread for roll
    assert np.all(np.degrees(np.abs(d)) <= hi + 0.5)               # true modules: no stop hit
    rate = np.diff(sigma) / res.period_s
    assert np.max(np.abs(rate)) <= 2.0 * math.radians(p.steer_slew_deg_s) * 1.15
    # the firmware's own steering-joint commands (before the drivers clamp anything): within the
    # limit, and the spread part is yaw-neutral: τ_1,3 = τδ − τσ, τ_2,4 = τδ + τσ
    joints = cmd[:, 3:7]
    assert np.max(np.abs(joints)) <= p.steer_torque_limit_nm + 1e-9
    assert np.max(np.abs(cmd[:, 2])) > 1.0                         # the spread torque was used
    np.testing.assert_allclose(joints[:, 0], joints[:, 2], atol=1e-12)
    np.testing.assert_allclose(joints[:, 1], joints[:, 3], atol=1e-12)
    np.testing.assert_allclose(0.5 * (joints[:, 1] - joints[:, 0]), cmd[:, 2], atol=1e-9)


@pytest.mark.slow    # 8 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_reconfig_helps_pure_roll_without_the_box(cfg: Config) -> None:
    """Measured (docs/results.md §3.1): 238 → 215 ms at 1° (−9.7 %); asserted with margin: ≥ 5 % faster."""
    fixed = _flight(cfg, (30.0, 0.0, 0.0), "fixed", False).summary()["settle_ms"]["1"]
    recon = _flight(cfg, (30.0, 0.0, 0.0), "reconfig", False).summary()["settle_ms"]["1"]
    assert fixed is not None and recon is not None
    assert recon <= 0.95 * fixed


@pytest.mark.slow    # four full HIL flights: ~20 s; make test-slow / CI
def test_reconfig_does_not_help_with_the_box_or_on_a_combined_error(cfg: Config) -> None:
    """With the paper's per-axis box the spread is never moved (gain < hysteresis: same flight within
    1 %); without it, on the combined error (30°, 10°) it is slower (measured 246 → 257 ms, +4.5 %,
    seeds 0–3 246–247 vs 256–258; asserted: not faster)."""
    boxed = _flight(cfg, (30.0, 0.0, 0.0), "reconfig", True)
    d = np.degrees(np.asarray(boxed.series.delta_rad))
    assert np.ptp(0.5 * (d[:, 0] + d[:, 2] - d[:, 1] - d[:, 3])) < 1.0
    s_box_f = _flight(cfg, (30.0, 0.0, 0.0), "fixed", True).summary()["settle_ms"]["1"]
    s_box_r = boxed.summary()["settle_ms"]["1"]
    assert s_box_f is not None and s_box_r is not None and abs(s_box_r - s_box_f) <= 0.01 * s_box_f
    comb_f = _flight(cfg, (30.0, 10.0, 0.0), "fixed", False).summary()["settle_ms"]["1"]
    comb_r = _flight(cfg, (30.0, 10.0, 0.0), "reconfig", False).summary()["settle_ms"]["1"]
    assert comb_f is not None and comb_r is not None and comb_r >= comb_f


# ------------------------------------------------------ firmware wiring (fakes) ---
def _airborne(cfg: Config, x_rad: list[float]) -> tuple[Any, Any, Any, Any, Any]:
    from firmware_py.state_machine import State
    from tests.test_firmware_fakes import make_rig

    fw, imu, hubs, steer, clock = make_rig(cfg)
    imu.attitude_rad[:] = x_rad
    fw.start()
    fw.arm()
    fw.step()
    fw.launch()
    clock.advance(1_000_000)
    fw.step()
    assert fw.state is State.AIRBORNE
    return fw, imu, hubs, steer, clock


def _with(cfg: Config, mode: str, box: bool) -> Config:
    c = cfg.control
    return replace(cfg, control=replace(c, steering=replace(c.steering, mode=mode), body_box=box))


def test_box_off_keeps_roll_pitch_direction_and_clamps_yaw_at_the_joints(cfg: Config) -> None:
    from firmware_py.model import body_torque
    from tests.test_firmware_fakes import last_torques

    p = cfg.robot
    fw, _imu, hubs, steer, _clock = _airborne(_with(cfg, "fixed", False), [math.radians(-22.5),
                                                                            math.radians(22.5), 0.3])
    assert fw.spread is None
    act = list(last_torques(hubs)) + list(last_torques(steer))
    d1, d2 = (math.radians(v) for v in p.steer_deg)
    got = body_torque(d1, d2, act)
    assert max(abs(v) for v in act[:4]) == pytest.approx(p.hub_torque_limit_nm)   # hubs saturated
    # the hub rhombus |τx| + |τy| ≤ 4 τ_hub sin 45° along this direction: pitch beyond the box
    assert abs(got[0]) + abs(got[1]) == pytest.approx(4.0 * p.hub_torque_limit_nm * math.sqrt(0.5))
    assert abs(got[1]) > p.body_torque_limit_nm * 1.1
    assert got[0] / got[1] == pytest.approx(fw.body_nm[0] / fw.body_nm[1], rel=1e-9)  # direction kept
    assert got[2] == pytest.approx(-4.0 * p.steer_torque_limit_nm)                  # yaw at the joints


def test_reconfig_mode_sends_a_yaw_neutral_spread_torque_with_the_right_sign(cfg: Config) -> None:
    """Pure roll error without the box: the spread must widen (σ = δ1 − δ2 up, J_m σ̈ = 2 τσ > 0),
    i.e. joints 2/4 get τδ + τσ > joints 1/3 τδ − τσ; in fixed mode all four get the same τδ."""
    from tests.test_firmware_fakes import last_torques

    x = [math.radians(30.0), 0.0, 0.0]
    fw, _imu, _hubs, steer, clock = _airborne(_with(cfg, "reconfig", False), x)
    for _ in range(3):
        clock.advance(1_000_000)
        fw.step()
    t = last_torques(steer)
    assert fw.spread is not None and fw.spread.target > math.radians(150.0)
    assert t[0] == t[2] and t[1] == t[3]
    assert 0.5 * (t[1] - t[0]) == pytest.approx(fw.spread.tau_nm) and fw.spread.tau_nm > 0.1
    _fw, _i, _h, steer_f, _c = _airborne(_with(cfg, "fixed", False), x)
    tf = last_torques(steer_f)
    assert tf[0] == tf[1] == tf[2] == tf[3]


def test_scenario_firmware_overrides(cfg: Config) -> None:
    import tomllib

    from hil.scenario import SCENARIO_DIR, parse_scenario

    sc = load_scenario("steering-reconfig")
    fc = sc.firmware_config(cfg)
    assert fc.control.steering.mode == "reconfig" and fc.control.body_box is False
    base = load_scenario("steering-reconfig-fixed").firmware_config(cfg).control
    assert base.steering == cfg.control.steering and base.body_box is False   # same physics and box
    assert load_scenario("steering-free").firmware_config(cfg) == cfg          # no overrides: unchanged
    doc = tomllib.loads((SCENARIO_DIR / "steering-reconfig.toml").read_text())
    doc["firmware"]["steering"] = "wiggle"
    with pytest.raises(ConfigError, match=r"x\.toml: firmware\.steering: expected one of '', 'fixed', "
                                          r"'reconfig', found 'wiggle'"):
        parse_scenario(doc, "x", "x.toml")
