"""Torque smoothness metrics: total variation per ms and ±25 % reversals, against hand-computed series."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from firmware_py.cli import main
from hil.metrics import smoothness_lines, torque_reversals, torque_tv_nm_per_ms


def test_tv_hand_computed() -> None:
    # x: 0 → 2 → 2 → −1 : |2| + 0 + |−3| = 5 over 3 periods of 1 ms → 5/3
    # y: constant → 0;  z: 1, −1, 1, −1: 3 × 2 = 6 → 2
    tau = np.array([[0.0, 4.0, 1.0], [2.0, 4.0, -1.0], [2.0, 4.0, 1.0], [-1.0, 4.0, -1.0]])
    tv = torque_tv_nm_per_ms(tau, 1e-3)
    assert tv == pytest.approx([5.0 / 3.0, 0.0, 2.0])
    # at 2 kHz the same changes happen in half the time: twice the rate
    assert torque_tv_nm_per_ms(tau, 0.5e-3) == pytest.approx([10.0 / 3.0, 0.0, 4.0])


def test_tv_short_series_is_zero() -> None:
    assert torque_tv_nm_per_ms(np.zeros((1, 3)), 1e-3) == [0.0, 0.0, 0.0]
    assert torque_tv_nm_per_ms(np.zeros((0, 3)), 1e-3) == [0.0, 0.0, 0.0]


def test_reversals_hand_computed() -> None:
    lim = 10.0   # band ±2.5 N·m
    x = [3.0, 0.0, -3.0, -2.0, 2.6, 2.4, -2.4, 2.6]      # + → − → + ; −2.4 stays inside: 2 reversals
    y = [2.4, -2.4, 2.4, -2.4, 0.0, 0.0, 0.0, 0.0]      # never outside the band: 0
    z = [10.0, -10.0, 10.0, -10.0, 10.0, -10.0, 10.0, -10.0]   # 7 swings
    tau = np.array([x, y, z]).T
    assert torque_reversals(tau, lim) == [2, 0, 7]
    # exactly at the band edge is not outside it
    assert torque_reversals(np.array([[2.5, 0, 0], [-2.5, 0, 0], [2.6, 0, 0]]), lim) == [0, 0, 0]


def test_reversals_independent_count() -> None:
    rng = np.random.default_rng(3)
    tau = rng.normal(0.0, 8.0, (500, 3))
    lim = 20.0
    got = torque_reversals(tau, lim)
    for i in range(3):   # a plain loop over the samples
        side, n = 0, 0
        for v in tau[:, i]:
            s = 1 if v > 5.0 else (-1 if v < -5.0 else 0)
            if s and side and s != side:
                n += 1
            if s:
                side = s
        assert got[i] == n


def test_smoothness_lines() -> None:
    lines = smoothness_lines({"torque_tv_nm_per_ms": [0.5, 0.25, 1.0], "torque_reversals": [1, 2, 3]})
    assert "x 0.500" in lines[0] and "z 1.000" in lines[0]
    assert "y 2" in lines[1]
    assert smoothness_lines({}) == []


def test_sim_json_has_metrics_matching_series(capsys: pytest.CaptureFixture[str]) -> None:
    from firmware_py.config import load_config
    from hil.runners.offline import simulate

    assert main(["sim", "--controller", "pd", "--duration", "0.3", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    res = simulate(load_config(None), "pd", duration_s=0.3)
    assert d["torque_tv_nm_per_ms"] == pytest.approx(torque_tv_nm_per_ms(res.u_nm, 1e-3), abs=1e-6)
    assert d["torque_reversals"] == torque_reversals(res.u_nm, 32.1521)
    assert len(d["torque_tv_nm_per_ms"]) == 3 and len(d["torque_reversals"]) == 3


def test_sim_text_shows_metrics(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--controller", "pd", "--duration", "0.2"]) == 0
    out = capsys.readouterr().out
    assert "torque TV" in out and "reversals" in out


def _config_with_law(tmp_path: Path, law: str) -> str:
    src = Path(__file__).resolve().parents[1] / "config" / "agro.toml"
    text = re.sub(r'(?m)^law = "[a-z_]+"', f'law = "{law}"', src.read_text())
    p = tmp_path / "agro.toml"
    p.write_text(text)
    return str(p)


def test_sim_flies_config_law_without_controller(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    for law in ("pd", "abs"):
        assert main(["sim", "--duration", "0.05", "--json", "--config", _config_with_law(tmp_path, law)]) == 0
        assert json.loads(capsys.readouterr().out)["controller"] == law


def test_hil_flies_config_law_and_reports_metrics(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    cfg = _config_with_law(tmp_path, "fl")
    main(["hil", "--scenario", "tumbling", "--duration", "0.3", "--json", "--config", cfg])
    d = json.loads(capsys.readouterr().out)
    assert d["controller"] == "fl"
    assert len(d["torque_tv_nm_per_ms"]) == 3 and len(d["torque_reversals"]) == 3
    assert max(d["torque_tv_nm_per_ms"]) > 0.0


def test_lockstep_summary_tv_is_per_millisecond_whatever_the_series_spacing() -> None:
    """The series of a loop locked to the IMU follows the simulated clock's events, finer than one
    control period; TV is the torque change per millisecond of flight either way: the same
    torque history sampled every 1 ms or every 20 µs (each value held) has the same TV."""
    from firmware_py.state_machine import State
    from hil.runners.lockstep import FlightSeries, HilResult
    from hil.scenario import load_scenario

    sc = load_scenario("paper")
    release, impact = round(sc.throw.release_s * 1e9), round(sc.throw.impact_time_s * 1e9)

    def summary(step_ns: int) -> dict[str, object]:
        ser = FlightSeries()
        for t in range(0, impact + 10_000_000, step_ns):
            k_ms = t // 1_000_000
            x = (5.0 if k_ms % 2 else -5.0) if release < t < impact else 0.0
            ser.t_ns.append(t)
            ser.attitude_rad.append((0.0, 0.0, 0.0))
            ser.rates_rad_s.append((0.0, 0.0, 0.0))
            ser.state.append(int(State.AIRBORNE) if release < t < impact else int(State.IDLE))
            ser.body_cmd_nm.append((x, 0.0, 0.0))
            ser.applied_nm.append((0.0,) * 8)
            ser.wheel_speed_rad_s.append((0.0,) * 4)
            ser.delta_rad.append((0.0, 0.0))
            ser.l_hat.append((0.0, 0.0, 0.0))
            ser.fw_delta_rad.append((0.0, 0.0))
        res = HilResult(scenario=sc, controller="sbs", mode="lockstep", adaptive=False, period_s=1e-3,
                        series=ser, frame_log=[], frames_sent=0, frames_received=0, frames_lost=0,
                        overruns=0, wall_s=1.0, sim_s=impact * 1e-9, fault_reason="",
                        torque_limit_nm=10.0)
        return res.summary()

    coarse, fine = summary(1_000_000), summary(20_000)
    tv_c, tv_f = coarse["torque_tv_nm_per_ms"], fine["torque_tv_nm_per_ms"]
    assert isinstance(tv_c, list) and isinstance(tv_f, list)
    assert tv_c[0] == pytest.approx(10.0, rel=0.01)          # a 10 N·m swing every millisecond
    assert tv_f[0] == pytest.approx(tv_c[0], rel=0.01)
    rev_c, rev_f = coarse["torque_reversals"], fine["torque_reversals"]
    assert isinstance(rev_c, list) and isinstance(rev_f, list)
    assert abs(rev_f[0] - rev_c[0]) <= 1 and rev_c[0] > 1000     # the first partial millisecond at most
