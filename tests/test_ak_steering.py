"""Steering joints on CubeMars AK motors (MIT): config/examples/ak-steering.toml end to end.

check-config within the bus-load ceiling, lockstep HIL flies it (replies from the simulated
AK motors), a re-run compares the torque frames of all eight motors in their own protocol
(0 mismatches on the same config; a changed gain, or a change that only touches the MIT
frames, gives mismatches on those motors).
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from drivers import busload, mit
from drivers import cansimple as cs
from drivers.flightlog import FlightRecorder
from drivers.logreader import FlightLog, load_flight
from firmware_py.config import Config, load_config, load_raw, parse_config
from firmware_py.rerun import rerun_flight

REPO = Path(__file__).resolve().parent.parent
AK = REPO / "config" / "examples" / "ak-steering.toml"


def _raw() -> dict[str, Any]:
    return load_raw(AK)                 # the overlay merged on config/agro.toml


def _agro(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "firmware_py.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=300, check=False)


def _fly(root: Path, cfg: Config, scenario: str, law: str | None = None) -> Path:
    """Fly ``scenario`` in lockstep, recorded; ``law`` defaults to the config's own (control.law)."""
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    made: list[FlightRecorder] = []

    def factory(now_ns: Any, fw_cfg: Config, law: str) -> FlightRecorder:
        rec = FlightRecorder(root, fw_cfg.log, config=fw_cfg, law=law, clock_now_ns=now_ns)
        made.append(rec)
        return rec

    res = run_lockstep(cfg, load_scenario(scenario), law or cfg.control.law, recorder_factory=factory)
    assert res.summary()["passed"], res.summary()
    rec = made[0]
    rec.close()
    assert rec.path is not None and rec.warnings == []
    return rec.path


def test_example_has_the_steering_joints_on_mit_within_the_ceiling() -> None:
    cfg = load_config(AK)
    assert {m.name for m in cfg.motors if m.protocol == "mit"} == {f"steer{i}" for i in range(1, 5)}
    assert busload.check(cfg) == []
    loads = {b.bus: b.load_pct for b in busload.can_loads(cfg)}
    # independent: a classic 8-byte standard frame is at most 135 bits (Davis et al. 2007)
    ak_pct = 100.0 * 2 * 2 * cfg.control.rate_hz * 135 / 1e6
    od_pct = 100.0 * 4 * (cfg.control.rate_hz + 2 * cfg.can.feedback_rate_hz) * 135 / 1e6
    assert loads == pytest.approx({"can0": od_pct, "can1": ak_pct, "can2": ak_pct})
    assert max(loads.values()) <= cfg.can.load_ceiling_pct
    # the same four joints on one bus would not fit
    raw = _raw()
    for m in raw["motor"]:
        if m["role"] == "steer":
            m["bus"] = "can1"
    errs = busload.check(parse_config(raw))
    assert any("can1" in e and "108.0 %" in e for e in errs), errs
    res = _agro("check-config", "--config", str(AK))
    assert res.returncode == 0, res.stdout + res.stderr


def test_paper_scenario_flies_with_the_expected_outcome() -> None:
    res = _agro("hil", "--scenario", "paper", "--config", str(AK), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["expected"] == "lands_upright" and out["outcome"] == "lands_upright" and out["passed"]
    assert out["fault_reason"] == ""
    assert out["driver_garbage_frames"] == 0 and out["driver_unknown_frames"] == 0


def test_an_ak_motor_error_is_a_fault_with_zero_torque() -> None:
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    cfg = load_config(AK)
    res = run_lockstep(cfg, load_scenario("driver-error"), cfg.control.law)   # injects into steer3
    ev = res.summary()
    assert ev["outcome"] == "fault_zero_torque" and ev["passed"], ev
    assert "MIT id 6" in res.fault_reason and "motor error" in res.fault_reason


def test_shared_bus_views_each_see_every_frame() -> None:
    """The simulator side of a bus that carries both protocols: every view sees every frame."""
    import can

    from hil.runners.lockstep import unique_channel, virtual_bus
    from hil.runners.rig import SharedBus

    ch = unique_channel("shared")
    fw, sim = virtual_bus(ch), virtual_bus(ch)
    try:
        shared = SharedBus(sim)
        a, b = shared.port(), shared.port()
        for i in (5, 0x2E, 7):
            fw.send(can.Message(arbitration_id=i, is_extended_id=False, data=bytes((i,) * 8)))
        got_a = [m.arbitration_id for m in iter(lambda: a.recv(0), None)]
        got_b = [m.arbitration_id for m in iter(lambda: b.recv(0), None)]
        assert got_a == got_b == [5, 0x2E, 7]
        b.send(can.Message(arbitration_id=0, is_extended_id=False, data=bytes(8)))
        reply = fw.recv(1.0)
        assert reply is not None and reply.arbitration_id == 0
    finally:
        fw.shutdown()
        sim.shutdown()


# ------------------------------------------------------------------ re-run ---
@pytest.fixture(scope="module")
def ak_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _fly(tmp_path_factory.mktemp("ak"), load_config(AK), "paper-realistic")


def _torque_frames_by_motor(log: FlightLog, cfg: Config) -> dict[str, int]:
    """Independent count of the transmitted torque commands per motor in the CAN log."""
    out = {}
    for m in cfg.motors:
        if m.protocol == "mit":
            n = sum(1 for f in log.frames if not f.is_rx and not f.is_error and f.bus == m.bus
                    and f.arbitration_id == m.node_id and len(f.data) == 8
                    and bytes(f.data) not in (mit.ENTER_MOTOR_MODE, mit.EXIT_MOTOR_MODE, mit.ZERO_POSITION))
        else:
            n = sum(1 for f in log.frames if not f.is_rx and not f.is_error and f.bus == m.bus
                    and f.arbitration_id == (m.node_id << 5 | 0x0E))
        out[m.name] = n
    return out


def test_rerun_compares_all_eight_motors_with_zero_mismatches(ak_flight: Path) -> None:
    log = load_flight(ak_flight)
    cfg = load_config(AK)
    res = rerun_flight(log)
    assert res.mismatches == 0
    expected = _torque_frames_by_motor(log, cfg)
    assert {n: c["frames"] for n, c in res.by_motor.items()} == expected
    assert all(n > 100 for n in expected.values())
    assert res.frames == sum(expected.values())


def test_rerun_cli_with_the_config_file(ak_flight: Path) -> None:
    res = _agro("replay", str(ak_flight), "--rerun", "--config", str(AK), "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["mismatches"] == 0
    assert sorted(out["motors"]) == sorted(m.name for m in load_config(AK).motors)
    assert all(c["frames"] > 100 and c["mismatches"] == 0 for c in out["motors"].values())


def test_a_changed_gain_gives_mismatches_on_the_mit_joints_too(ak_flight: Path) -> None:
    raw = _raw()
    law = raw["control"]["law"]                 # the law the flight flew (the shipped sbs)
    assert load_flight(ak_flight).meta["law"] == law == "sbs"
    raw["control"][law]["k1"] *= 1.5
    res = rerun_flight(load_flight(ak_flight), config=parse_config(raw))
    assert res.mismatches > 0 and res.first is not None
    assert all(res.by_motor[f"steer{i}"]["mismatches"] > 0 for i in range(1, 5)), res.by_motor


def test_a_change_only_the_mit_frames_see_is_found(ak_flight: Path) -> None:
    """AK motors with a wider torque encoding range (mit_t_max_nm 18 -> 24): the same torques, so
    only the bits of their MIT command frames change. Decoding every id as CANSimple
    (node = id >> 5) compared none of them and reported 0 mismatches."""
    raw = copy.deepcopy(_raw())
    for m in raw["motor"]:
        if m["role"] == "steer":
            m["mit_t_max_nm"] = 24.0
    res = rerun_flight(load_flight(ak_flight), config=parse_config(raw))
    steer = [res.by_motor[f"steer{i}"]["mismatches"] for i in range(1, 5)]
    hubs = [res.by_motor[f"hub{i}"]["mismatches"] for i in range(1, 5)]
    assert all(n > 0 for n in steer) and hubs == [0, 0, 0, 0], res.by_motor
    first = res.first_mismatch_dict()
    assert first is not None and first["message"] == "MIT command" and first["motor"].startswith("steer")
    # the torques shown are decoded from each frame with the re-run's ranges: the recorded bits read
    # with t_max 24 are scaled by 24/18 around zero (x = u·2t/4095 − t), the re-run's are the command
    rec, rerun = first["recorded_torque_nm"], first["rerun_torque_nm"]
    assert rec is not None and rerun is not None
    assert rec == pytest.approx(rerun * 24.0 / 18.0, abs=3 * 48 / 4095)


def test_replay_timeline_decodes_mit_commands_and_replies(ak_flight: Path) -> None:
    from firmware_py.replay import decode_flight

    dec = decode_flight(load_flight(ak_flight))
    cmds = [e for e in dec.events if e.message == "MIT command"]
    replies = [e for e in dec.events if e.message == "MIT reply"]
    assert {e.motor for e in cmds} == {f"steer{i}" for i in range(1, 5)}
    assert {e.motor for e in replies} == {f"steer{i}" for i in range(1, 5)}
    assert all(abs(e.signals["t_nm"]) <= 18.0 and e.signals["kp"] == 0.0 for e in cmds)
    assert not [i for i in dec.issues if "MIT" in i.message or "steer" in i.message]
    assert cs.node_of(0x2E) == 1


@pytest.mark.slow    # 6 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_a_flight_flown_with_another_law_reruns_from_its_exported_config(tmp_path: Path) -> None:
    """A flight flown with a law other than the config's (``agro hil --controller``, ``agro run --law``):
    the config snapshot records the law that flew, so ``--export-config`` + ``--rerun --config`` of the
    unedited export reproduces it. The snapshot used to keep the file's control.law (sbs) beside
    meta.json's law (bs); a re-run with the export (or with the file flown) then re-ran sbs on a bs
    flight: 256 mismatches on every hub motor, exit 1."""
    cfg = load_config(AK)
    assert cfg.control.law == "sbs"
    flight = _fly(tmp_path / "flights", cfg, "paper-realistic", law="bs")   # flies the file unchanged
    log = load_flight(flight)
    assert log.meta["law"] == "bs" and log.meta["config"]["control"]["law"] == "bs"
    exported = tmp_path / "flown.toml"
    res = _agro("replay", str(flight), "--export-config", str(exported))
    assert res.returncode == 0, res.stderr
    flown = load_config(exported)
    assert flown.control == replace(cfg.control, law="bs") and flown.motors == cfg.motors
    res = _agro("replay", str(flight), "--rerun", "--config", str(exported), "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    out = json.loads(res.stdout)
    assert out["law"] == "bs" and out["mismatches"] == 0 and out["notes"] == []
    assert all(c["frames"] > 100 and c["mismatches"] == 0 for c in out["motors"].values())
    # the file itself says sbs: re-running it is another law (mismatches, and the note says why) ...
    res = _agro("replay", str(flight), "--rerun", "--config", str(AK), "--json")
    assert res.returncode == 1, res.stdout + res.stderr
    out = json.loads(res.stdout)
    assert out["law"] == "sbs" and out["mismatches"] > 0
    assert any("the flight flew 'bs'" in n and "--law bs" in n for n in out["notes"]), out["notes"]
    assert any("differs from the config the flight flew (meta.json) in 1 key(s): control.law " in n
               for n in out["notes"]), out["notes"]
    # ... and --law names the law that flew
    res = _agro("replay", str(flight), "--rerun", "--config", str(AK), "--law", "bs", "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    assert json.loads(res.stdout)["mismatches"] == 0
