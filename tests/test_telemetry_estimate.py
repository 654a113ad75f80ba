"""Telemetry records what the law saw: est_attitude_rad_* / est_rates_rad_s_* next to the raw IMU sample,
and wheel_speed_rad_s_* (the momentum budget's input).

A flight recorded with the shipped config (Kalman estimator, sbs with its momentum budget) must let
the law be recomputed from the telemetry alone: the law applied to the recorded *estimate* columns,
the recorded steering and the recorded wheel speeds, then the body clamp, gives the recorded
body-torque command exactly (the CSV keeps every float by repr); applied to the raw sample columns
it does not, nor without the wheel speeds. Without an estimator the two column
groups are the same numbers. A re-run of such a flight still matches frame for frame and its cycle
records carry the same estimate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from drivers.flightlog import FlightRecorder
from drivers.logreader import FlightLog, load_flight
from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.control.base import Reference
from firmware_py.model import AxisModel, clamp_axes
from firmware_py.rerun import rerun_flight
from tests.raw_samples import raw_samples


def _fly(root: Path, cfg: Config, scenario: str) -> Path:
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    made: list[FlightRecorder] = []

    def factory(now_ns: Any, fw_cfg: Config, law: str) -> FlightRecorder:
        rec = FlightRecorder(root, fw_cfg.log, config=fw_cfg, law=law, clock_now_ns=now_ns)
        made.append(rec)
        return rec

    run_lockstep(cfg, load_scenario(scenario), cfg.control.law, recorder_factory=factory)
    rec = made[0]
    rec.close()
    assert rec.path is not None and rec.warnings == []
    return rec.path


@pytest.fixture(scope="module")
def kalman_flight(tmp_path_factory: pytest.TempPathFactory, cfg: Config) -> Path:
    assert cfg.control.estimator.kind == "kalman"
    return _fly(tmp_path_factory.mktemp("est"), cfg, "paper-realistic")


def _airborne(log: FlightLog) -> list[dict[str, Any]]:
    return [r for r in log.telemetry.rows if r["state"] == "AIRBORNE"]


def _mismatches_of_law_on(log: FlightLog, cfg: Config, prefix: str, wheels: bool = True) -> int:
    """AIRBORNE rows whose body command differs from the law applied to columns ``prefix``attitude…,
    the steering and (``wheels``) the wheel speed columns; one law state over the rows, as in flight."""
    p = cfg.robot
    law = make_law(cfg.control.law, cfg)
    st = law.new_state()
    model = AxisModel.nominal(p)
    body = [0.0, 0.0, 0.0]
    bad = 0
    for row in _airborne(log):
        model.update(p, row["steer_rad_0"], row["steer_rad_1"])
        if wheels:
            model.wheel_speed_rad_s[:] = [row[f"wheel_speed_rad_s_{i}"] for i in range(4)]
        x = [row[f"{prefix}attitude_rad_{i}"] for i in range(3)]
        w = [row[f"{prefix}rates_rad_s_{i}"] for i in range(3)]
        law.step(x, w, Reference(), model, st, body)
        clamp_axes(body, p.body_torque_limit_nm)
        if body != [row[f"body_cmd_nm_{i}"] for i in range(3)]:
            bad += 1
    return bad


def test_estimate_columns_are_what_the_law_used(tmp_path: Path, cfg: Config) -> None:
    assert cfg.control.law == "sbs" and cfg.control.momentum.enabled
    log = load_flight(_fly(tmp_path, cfg, "paper-realistic"))
    assert log.issues == []
    rows = _airborne(log)
    assert len(rows) > 300
    assert all(log.telemetry.has(f"est_{g}_{i}") for g in ("attitude_rad", "rates_rad_s") for i in range(3))
    assert all(log.telemetry.has(f"wheel_speed_rad_s_{i}") for i in range(4))
    assert _mismatches_of_law_on(log, cfg, "est_") == 0
    # the raw sample (noise, bias, 2 ms old) is not what the law saw
    assert _mismatches_of_law_on(log, cfg, "") > 0.9 * len(rows)
    # the budget was at work: without the wheel speeds the recomputed law differs
    assert _mismatches_of_law_on(log, cfg, "est_", wheels=False) > 0.1 * len(rows)
    differ = sum(1 for r in rows if r["est_rates_rad_s_0"] != r["rates_rad_s_0"])
    assert differ == len(rows)


@pytest.mark.slow    # 5 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_without_an_estimator_the_columns_are_the_sample(tmp_path: Path, cfg: Config) -> None:
    log = load_flight(_fly(tmp_path, raw_samples(cfg), "paper"))
    rows = _airborne(log)
    assert rows
    for r in rows:
        for g in ("attitude_rad", "rates_rad_s"):
            assert [r[f"est_{g}_{i}"] for i in range(3)] == [r[f"{g}_{i}"] for i in range(3)]


def test_rerun_matches_and_carries_the_estimate(kalman_flight: Path) -> None:
    log = load_flight(kalman_flight)
    res = rerun_flight(log)
    assert res.mismatches == 0 and res.first is None and res.frames > 0
    rows = log.telemetry.rows
    for k in (0, len(rows) // 3, len(rows) // 2, len(rows) - 1):
        again = res.rerun_rows[k]
        assert again["est_attitude_rad"] == [rows[k][f"est_attitude_rad_{i}"] for i in range(3)]
        assert again["est_rates_rad_s"] == [rows[k][f"est_rates_rad_s_{i}"] for i in range(3)]
        assert again["wheel_speed_rad_s"] == [rows[k][f"wheel_speed_rad_s_{i}"] for i in range(4)]
