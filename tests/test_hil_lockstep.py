"""Lockstep HIL: agreement with agro sim, determinism, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from firmware_py.config import Config
from hil.runners.lockstep import run_lockstep
from hil.runners.offline import simulate
from hil.scenario import load_scenario
from tests.raw_samples import raw_samples

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("law", ["bs", "fl", "abs"])
def test_paper_scenario_agrees_with_agro_sim(cfg: Config, law: str) -> None:
    """Same law, same window: HIL (CAN, MAVLink float32, the firmware's state machine, allocator,
    limits) and the offline sim settle within 1 % of each other (the law sees the IMU samples)."""
    cfg = raw_samples(cfg)
    sc = load_scenario("paper")
    res = run_lockstep(cfg, sc, law)
    s = res.summary()
    assert s["passed"], s["why"]
    window_s = (round(sc.throw.impact_time_s * 1e9) - res.series.t_ns[res.series.state.index(2)]) * 1e-9
    ref = simulate(cfg, law, x0_deg=sc.x0_deg, duration_s=round(window_s, 3)).summary(adaptive=law == "abs")
    for key, v in ref["settle_ms"].items():
        assert v is not None and s["settle_ms"][key] is not None
        assert abs(s["settle_ms"][key] - v) <= 0.01 * v, (key, s["settle_ms"], ref["settle_ms"])
    for a, b in zip(s["peak_torque_nm"], ref["peak_torque_nm"], strict=True):
        assert a == pytest.approx(b, rel=0.01, abs=0.05)


def test_same_seed_gives_byte_identical_can_traffic(cfg: Config) -> None:
    """Two runs with IMU noise, CAN drops and a flood: identical frame logs; another seed differs."""
    sc = load_scenario("can-drop")
    a = run_lockstep(cfg, sc, "bs", seed=7)
    b = run_lockstep(cfg, sc, "bs", seed=7)
    c = run_lockstep(cfg, sc, "bs", seed=8)
    assert len(a.frame_log) > 4000
    assert a.frame_log == b.frame_log
    assert a.frame_log != c.frame_log
    sc2 = load_scenario("paper-realistic")
    x = run_lockstep(cfg, sc2, "abs", seed=3)
    y = run_lockstep(cfg, sc2, "abs", seed=3)
    assert x.frame_log == y.frame_log
    assert x.series.attitude_rad == y.series.attitude_rad


def test_paper_realistic_costs_are_reported(cfg: Config) -> None:
    """The realistic robot flies differently from the ideal one on the same throw."""
    real = run_lockstep(cfg, load_scenario("paper-realistic"), "bs").summary()
    assert real["passed"], real["why"]
    assert real["impact_tilt_deg"] > 0.01          # noise, bias, lag: not the ideal ~0
    assert real["peak_wheel_speed_rad_s"] <= cfg.robot.wheel_speed_limit_rad_s + 1e-6


def _agro(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "firmware_py.cli", "hil", *args], capture_output=True,
                          text=True, cwd=REPO, timeout=120, check=False)


def test_cli_json_has_the_contract_keys(tmp_path: Path) -> None:
    p = _agro("--scenario", "imu-nan", "--controller", "abs", "--json", "--plot", str(tmp_path / "f.png"))
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1
    s = json.loads(lines[0])
    for key in ("controller", "settle_ms", "final_error_deg", "peak_torque_nm", "disturbance_estimate_error",
                "mode", "scenario", "outcome", "frames_sent", "frames_lost", "overruns", "realtime_factor"):
        assert key in s
    assert set(s["settle_ms"]) == {"5", "2", "1", "0.5"}
    assert s["outcome"] == "fault_zero_torque" and s["mode"] == "lockstep"
    assert (tmp_path / "f.png").stat().st_size > 10_000
    assert "\x1b" not in p.stderr and "it/s" not in p.stderr     # no progress bar without a TTY


def test_cli_list_and_errors() -> None:
    p = _agro("--list")
    assert p.returncode == 0
    assert "paper-realistic" in p.stdout and "FAULT within" in p.stdout
    bad = _agro("--scenario", "nope")
    assert bad.returncode == 2
    assert bad.stderr.count("\n") == 1 and "found 'nope'" in bad.stderr


@pytest.mark.slow    # 7 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_cli_arithmetic_flag_flies_the_fixed_point_law(tmp_path: Path) -> None:
    """--arithmetic fixed reaches the firmware: the recorded torque frames differ from the float
    law's (integer rounding), the landing and settle times do not (within 1 ms)."""
    runs = {}
    for a in ("float", "fixed"):
        p = _agro("--scenario", "paper", "--controller", "abs", "--arithmetic", a, "--json",
                  "--record", str(tmp_path / a))
        assert p.returncode == 0, p.stderr
        log = next((tmp_path / a).glob("flight-*")) / "can.log"
        runs[a] = (json.loads(p.stdout), [ln.split(" ", 1)[1] for ln in log.read_text().splitlines()])
    assert runs["float"][1] != runs["fixed"][1]
    for k, v in runs["float"][0]["settle_ms"].items():
        assert abs(runs["fixed"][0]["settle_ms"][k] - v) <= 1.0
    bad = _agro("--arithmetic", "double")
    assert bad.returncode == 2 and "invalid choice: 'double'" in bad.stderr


def test_cli_record_writes_a_flight(tmp_path: Path) -> None:
    p = _agro("--scenario", "driver-error", "--record", str(tmp_path))
    assert p.returncode == 0, p.stderr
    assert "fault_zero_torque" in p.stdout
    flights = list(tmp_path.glob("flight-*"))
    assert len(flights) == 1
    can_log = (flights[0] / "can.log").read_text()
    assert can_log.count("\n") > 1000
    assert (flights[0] / "telemetry.csv").stat().st_size > 0


def test_firmware_jacobian_follows_the_measured_steering_angles(cfg: Config) -> None:
    """steering-free: the modules swing by tens of degrees; the firmware's δ1, δ2 are the plant's
    (mean of modules 1/3 and 2/4) as the steering encoders reported them ≤ 12 ms earlier."""
    import math

    res = run_lockstep(cfg, load_scenario("steering-free"), "bs")
    assert res.summary()["passed"]
    plant = [(0.5 * (d[0] + d[2]), 0.5 * (d[1] + d[3])) for d in res.series.delta_rad]
    fw = res.series.fw_delta_rad
    assert max(abs(f[0] - fw[0][0]) for f in fw) > math.radians(20)
    for k in range(13, len(fw)):
        best = min(max(abs(fw[k][0] - plant[j][0]), abs(fw[k][1] - plant[j][1])) for j in range(k - 13, k))
        assert best < math.radians(0.01), k


def test_gear_ratio_and_sign_are_transparent_end_to_end(cfg: Config) -> None:
    """A geared, sign-flipped steering joint and hub: the firmware commands motor torque
    τ_out/(sign·gear) and reads motor turns back through sign·2π/gear; the simulated robot must
    see the same output torques and the firmware the same δ, so the flight is unchanged."""
    from dataclasses import replace

    geared = replace(cfg, motors=tuple(
        replace(m, gear_ratio=3.0, sign=-1) if m.name in ("steer1", "hub2") else m for m in cfg.motors))
    sc = load_scenario("steering-free")
    a = run_lockstep(cfg, sc, "bs")
    b = run_lockstep(geared, sc, "bs")
    assert b.summary()["passed"]
    fa, fb = a.series.fw_delta_rad, b.series.fw_delta_rad
    assert max(abs(x[0] - y[0]) + abs(x[1] - y[1]) for x, y in zip(fa, fb, strict=True)) < 1e-4
    assert b.summary()["settle_ms"] == pytest.approx(a.summary()["settle_ms"], abs=1.0)


def test_fixed_point_law_flies_the_paper_scenario_like_the_float_law(cfg: Config) -> None:
    """control.arithmetic = "fixed" through HIL: other torques on the wire, settle within 1 ms of float."""
    sc = load_scenario("paper")
    flt = run_lockstep(cfg, sc, "bs")
    fixed_cfg = replace(cfg, control=replace(cfg.control, arithmetic="fixed"))
    fix = run_lockstep(fixed_cfg, sc, "bs")
    assert fix.frame_log != flt.frame_log          # the integer law really flew
    s, ref = fix.summary(), flt.summary()
    assert s["passed"], s["why"]
    for key, v in ref["settle_ms"].items():
        assert v is not None and s["settle_ms"][key] is not None
        assert abs(s["settle_ms"][key] - v) <= 1.0, (key, s["settle_ms"], ref["settle_ms"])


def test_mintime_settles_faster_than_backstepping_in_hil(cfg: Config) -> None:
    """The unchanged firmware with controller mintime, paper throw: 1° settle well under bs's
    (both laws on the IMU samples, as tuned; with the estimator: docs/control.md)."""
    cfg = raw_samples(cfg)
    sc = load_scenario("paper")
    mt = run_lockstep(cfg, sc, "mintime").summary()
    bs = run_lockstep(cfg, sc, "bs").summary()
    assert mt["passed"] and bs["passed"], (mt["why"], bs["why"])
    assert mt["settle_ms"]["1"] < 0.8 * bs["settle_ms"]["1"]       # measured 238 vs 364 ms
