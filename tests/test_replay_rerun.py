"""Deterministic re-run (`agro replay DIR --rerun`) of lockstep HIL flights recorded with FlightRecorder.

The flights are flown by hil.runners.lockstep.run_lockstep (the firmware as `agro run` wires it,
on the simulated robot) with our recorder. Same software and config → 0 mismatching
torque frames. A changed gain → mismatches, and the first one must be at the cycle an
independent computation predicts: the control law, body clamp, allocator and limits
applied directly to the *recorded* telemetry inputs (attitude, rates, steering angles)
with the new gain, compared in float32 (the frame's resolution) with the recorded
actuator torques.
"""

from __future__ import annotations

import copy
import json
import struct
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import can
import pytest

from drivers import cansimple as cs
from drivers.flightlog import CAN_LOG_NAME, FlightRecorder
from drivers.logreader import FlightLog, load_flight
from firmware_py.config import Config, parse_config
from firmware_py.control import make_law
from firmware_py.control.base import Reference
from firmware_py.limits import Limits, actuator_names
from firmware_py.model import Allocator, AxisModel, clamp_axes
from firmware_py.rerun import rerun_flight
from tests.raw_samples import raw_samples

REPO = Path(__file__).resolve().parent.parent
_F32 = struct.Struct("<f")
WHEEL_SPEED_FLAG = 2


def f32(x: float) -> float:
    return float(_F32.unpack(_F32.pack(x))[0])


def fly(root: Path, cfg: Config, scenario: str, controller: str) -> Path:
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    made: list[FlightRecorder] = []

    def factory(now_ns: Any, fw_cfg: Config, law: str) -> FlightRecorder:
        rec = FlightRecorder(root, fw_cfg.log, config=fw_cfg, law=law, clock_now_ns=now_ns)
        made.append(rec)
        return rec

    run_lockstep(cfg, load_scenario(scenario), controller, recorder_factory=factory)
    assert len(made) == 1
    rec = made[0]
    rec.close()
    assert rec.path is not None and rec.warnings == [] and rec.stopped is None
    return rec.path


@pytest.fixture(scope="module")
def paper_flight(tmp_path_factory: pytest.TempPathFactory, cfg: Config) -> Path:
    # the law on the recorded samples, so predicted_first_divergence can recompute it from telemetry
    return fly(tmp_path_factory.mktemp("flights"), raw_samples(cfg), "paper", "bs")


def changed_gain(log: FlightLog, k2: float) -> Config:
    raw = copy.deepcopy(log.meta["config"])
    raw["control"]["bs"]["k2"] = k2
    raw["control"]["law"] = "bs"     # a re-run with a config flies its control.law; the flight flew bs
    return parse_config(raw, source=f"k2={k2}")


def predicted_first_divergence(log: FlightLog, cfg: Config) -> tuple[int, int, float]:
    """(cycle, actuator index, torque) of the first AIRBORNE cycle whose float32 actuator torque under
    ``cfg`` differs from the recorded one, computed from the recorded law inputs."""
    p = cfg.robot
    law = make_law("bs", cfg)
    st = law.new_state()
    ref = Reference()
    model = AxisModel.nominal(p)
    alloc = Allocator.from_params(p)
    limits = Limits.from_config(cfg)
    body, act = [0.0, 0.0, 0.0], [0.0] * 8
    for row in log.telemetry.rows:
        if row["state"] != "AIRBORNE":
            continue
        assert not row["limit_flags"] & WHEEL_SPEED_FLAG      # the wheel speeds are not recorded here
        d1, d2 = row["steer_rad_0"], row["steer_rad_1"]
        model.update(p, d1, d2)
        alloc.set_steering(d1, d2)
        x = [row[f"attitude_rad_{i}"] for i in range(3)]
        xdot = [row[f"rates_rad_s_{i}"] for i in range(3)]
        law.step(x, xdot, ref, model, st, body)
        clamp_axes(body, p.body_torque_limit_nm)
        alloc.allocate(body, act)
        limits.apply(act, [0.0, 0.0, 0.0, 0.0])
        for i in range(8):
            if f32(act[i]) != f32(row[f"actuator_nm_{i}"]):
                return row["cycle"], i, act[i]
    raise AssertionError("the changed gain never changes a torque")


def torque_frames_in_can_log(path: Path) -> int:
    return sum(1 for m in can.LogReader(str(path / CAN_LOG_NAME))
               if not m.is_rx and m.arbitration_id <= 0x7FF
               and m.arbitration_id & 0x1F == cs.Cmd.SET_INPUT_TORQUE)


def test_same_version_rerun_has_zero_mismatches(paper_flight: Path) -> None:
    log = load_flight(paper_flight)
    assert log.issues == []
    res = rerun_flight(log)
    assert res.mismatches == 0 and res.first is None
    assert res.frames == res.rerun_frames == torque_frames_in_can_log(paper_flight)
    assert res.frames >= 8 * len(log.telemetry.rows)        # every cycle sends all eight torques
    assert res.other_tx["mismatched"] == 0 and res.other_tx["recorded"] > 0
    # the re-run's own cycle records agree with the recorded telemetry, column by column
    for k in (0, 100, 500, len(log.telemetry.rows) - 1):
        row, again = log.telemetry.rows[k], res.rerun_rows[k]
        assert [row[f"body_cmd_nm_{i}"] for i in range(3)] == again["body_cmd_nm"]
        assert [row[f"attitude_rad_{i}"] for i in range(3)] == again["attitude_rad"]


def test_changed_gain_reports_first_divergent_frame_at_the_right_cycle(paper_flight: Path) -> None:
    log = load_flight(paper_flight)
    cfg2 = changed_gain(log, 1700.0)
    res = rerun_flight(log, config=cfg2)
    assert res.mismatches > 0 and res.first is not None
    cycle, act_i, torque_nm = predicted_first_divergence(log, cfg2)
    fm = res.first_mismatch_dict()
    assert fm is not None and fm["cycle"] == cycle
    # the airborne phase starts saturated, so the divergence is not simply the first airborne cycle
    first_airborne = next(r["cycle"] for r in log.telemetry.rows if r["state"] == "AIRBORNE")
    assert cycle > first_airborne
    # it is the torque frame of the first actuator (allocator order = frame order here) that changed
    names = actuator_names(cfg2)
    assert fm["message"] == "Set_Input_Torque" and fm["motor"] == names[act_i]
    assert fm["state"]["state"] == "AIRBORNE" and fm["state"]["cycle"] == cycle
    # payloads: recorded = the frame in can.log; re-run = float32 of the torque with the new gain
    rec_frames = [f for f in log.frames if not f.is_rx and f.bus == fm["bus"]
                  and f.arbitration_id == int(fm["id"], 16) and f.t_ns == fm["t_ns"]]
    assert len(rec_frames) == 1 and rec_frames[0].data.hex() == fm["recorded"]
    motor = next(m for m in cfg2.motors if m.name == fm["motor"])
    on_wire = f32(motor.sign * torque_nm / motor.gear_ratio)        # motor side, as the ODrive gets it
    assert fm["rerun"] == cs.encode_input_torque(on_wire).hex()
    assert fm["rerun_torque_nm"] == motor.sign * motor.gear_ratio * on_wire
    assert fm["recorded"] != fm["rerun"] and fm["t_s"] == pytest.approx(fm["t_ns"] * 1e-9 - res.t0_ns * 1e-9)


@pytest.mark.slow    # 3 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_rerun_of_a_bus_off_flight_replays_error_frames_and_failed_sends(
        tmp_path: Path, cfg: Config) -> None:
    flight = fly(tmp_path, cfg, "bus-off", "abs")
    log = load_flight(flight)
    errors = [f for f in log.frames if f.is_error]
    assert any(f.is_rx for f in errors) and any(not f.is_rx for f in errors)   # bus-off frame + failed sends
    assert "FAULT" in {r["state"] for r in log.telemetry.rows}
    res = rerun_flight(log)
    assert res.mismatches == 0 and res.other_tx["mismatched"] == 0
    last = len(log.telemetry.rows) - 1
    assert res.rerun_rows[last]["state"].name == log.telemetry.rows[-1]["state"] == "FAULT"


def _agro(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "firmware_py.cli", *args], capture_output=True, text=True,
                          timeout=300, cwd=REPO)


@pytest.mark.slow    # 10 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_cli_rerun_json_and_config_file(paper_flight: Path, tmp_path: Path) -> None:
    r = _agro("replay", str(paper_flight), "--rerun", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["mismatches"] == 0 and doc["first_mismatch"] is None and doc["frames"] > 8000
    exported = tmp_path / "flight.toml"
    r = _agro("replay", str(paper_flight), "--export-config", str(exported))
    assert r.returncode == 0, r.stderr
    text = exported.read_text()
    assert "k2 = 1800.0" in text
    exported.write_text(text.replace("k2 = 1800.0", "k2 = 1700.0", 1))
    assert tomllib.loads(exported.read_text())["control"]["bs"]["k2"] == 1700.0
    r = _agro("replay", str(paper_flight), "--rerun", "--json", "--config", str(exported))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    doc = json.loads(r.stdout)
    log = load_flight(paper_flight)
    assert doc["mismatches"] > 0 and doc["first_mismatch"]["cycle"] == predicted_first_divergence(
        log, changed_gain(log, 1700.0))[0]
    assert {"t_s", "id", "recorded", "rerun", "state"} <= set(doc["first_mismatch"])
    r = _agro("replay", str(paper_flight), "--rerun", "--config", str(exported))
    assert r.returncode == 1 and "first divergent frame: cycle" in r.stdout and "recorded state:" in r.stdout


def test_rerun_of_a_cut_short_can_log_compares_what_was_recorded(paper_flight: Path, tmp_path: Path) -> None:
    import shutil

    cut = tmp_path / "cut"
    shutil.copytree(paper_flight, cut)
    lines = (cut / CAN_LOG_NAME).read_text().splitlines(keepends=True)
    keep = len(lines) // 3
    (cut / CAN_LOG_NAME).write_text("".join(lines[:keep]) + lines[keep][:25])    # power lost mid-line
    log = load_flight(cut)
    assert any("truncated" in i.message for i in log.issues)
    res = rerun_flight(log)
    assert res.mismatches == 0
    assert 0 < res.frames < torque_frames_in_can_log(paper_flight)
    assert any("can.log ends in cycle" in n for n in res.notes)
