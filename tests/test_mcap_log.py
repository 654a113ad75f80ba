"""`agro replay --mcap` and `agro run --log-format mcap`: one MCAP file per flight, read back with
the mcap library's own reader and checked against the flight's files read independently (csv,
pymavlink, struct), every message against its channel's JSON schema (jsonschema)."""

from __future__ import annotations

import csv
import json
import os
import struct
import subprocess
import sys
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import can
import jsonschema
import pytest
from mcap.reader import make_reader

from firmware_py import cli
from firmware_py.config import parse_config
from tests.test_firmware_run import virtual_config

REPO = Path(__file__).resolve().parent.parent
SET_INPUT_TORQUE = 0x0E


def _record(tmp: Path, *extra: str) -> Path:
    rc = cli.main(["hil", "--scenario", "paper", "--mode", "lockstep", "--record", str(tmp), *extra])
    assert rc == 0
    (flight,) = [p for p in tmp.iterdir() if p.is_dir()]
    return flight


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _record(tmp_path_factory.mktemp("mcap"))


@pytest.fixture(scope="module")
def mcap_file(flight: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("out") / "flight.mcap"
    assert cli.main(["replay", str(flight), "--mcap", str(out)]) == 0
    return out


def _messages(path: Path) -> list[tuple[str, dict[str, Any], int, int, dict[str, Any]]]:
    """(topic, schema, log_time, publish_time, message) with the mcap library's reader."""
    out = []
    with path.open("rb") as fh:
        for schema, ch, msg in make_reader(fh).iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema" and ch.message_encoding == "json"
            out.append((ch.topic, json.loads(schema.data), msg.log_time, msg.publish_time,
                        json.loads(msg.data)))
    return out


def _tlog_count(path: Path) -> int:
    """MAVLink messages in a tlog, counted by pymavlink itself."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(path), dialect="common")
    n = 0
    while conn.recv_match(blocking=False) is not None:
        n += 1
    return n


def test_channel_counts_equal_the_flight_files(flight: Path, mcap_file: Path) -> None:
    msgs = _messages(mcap_file)
    topics = Counter(t for t, *_ in msgs)
    can_lines = [ln for ln in (flight / "can.log").read_text().splitlines() if ln.strip()]
    with (flight / "telemetry.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert sum(n for t, n in topics.items() if t.startswith("/can/") and t.endswith("/raw")) == len(can_lines)
    for bus in ("can0", "can1"):
        assert topics[f"/can/{bus}/raw"] == sum(1 for ln in can_lines if f" {bus} " in ln)
    assert topics["/agro/telemetry"] == len(rows) > 1000
    mav = sum(n for t, n in topics.items() if t.startswith("/mavlink/"))
    assert mav == _tlog_count(flight / "mavlink.tlog")
    assert topics["/mavlink/ATTITUDE"] > 1000 and topics["/mavlink/HIGHRES_IMU"] > 1000


def test_decoded_torque_equals_the_frames_torque(flight: Path, mcap_file: Path) -> None:
    """Input_Torque of every decoded Set_Input_Torque (the DBC's name) = the float32 in the frame."""
    msgs = _messages(mcap_file)
    meta = json.loads((flight / "meta.json").read_text())
    motors = {m["name"]: m for m in meta["config"]["motor"]}
    checked = 0
    for name, m in motors.items():
        ident = m["node_id"] << 5 | SET_INPUT_TORQUE
        raw = [bytes.fromhex(msg["data"]) for t, _s, _l, _p, msg in msgs
               if t == f"/can/{m['bus']}/raw" and msg["id"] == ident and msg["direction"] == "tx"]
        decoded = [msg["Input_Torque"] for t, _s, _l, _p, msg in msgs
                   if t == f"/can/{m['bus']}/{name}/Set_Input_Torque"]
        assert len(decoded) == len(raw) > 1000
        assert decoded == [struct.unpack_from("<f", d)[0] for d in raw], name
        checked += len(decoded)
        assert max(abs(x) for x in decoded) > 1.0      # the throw was actually flown
    assert checked > 8000


def test_every_message_validates_against_its_schema(mcap_file: Path) -> None:
    validators: dict[str, Any] = {}
    for topic, schema, _l, _p, msg in _messages(mcap_file):
        if topic not in validators:
            jsonschema.Draft202012Validator.check_schema(schema)
            validators[topic] = jsonschema.Draft202012Validator(schema)
        validators[topic].validate(msg)
    assert {"/agro/telemetry", "/agro/state", "/can/can0/hub1/Get_Encoder_Estimates"} <= set(validators)
    tel = validators["/agro/telemetry"].schema["properties"]
    # numbers stay numbers (plottable), names stay strings
    assert tel["actuator_nm_0"]["type"] in ("number", ["null", "number"]) and tel["state"]["type"] == "string"


def test_times_are_the_flights_monotonic_time(flight: Path, mcap_file: Path) -> None:
    msgs = _messages(mcap_file)
    with (flight / "telemetry.csv").open() as fh:
        t_rows = [int(r["t_ns"]) for r in csv.DictReader(fh)]
    tel = [(lt, pt, m) for t, _s, lt, pt, m in msgs if t == "/agro/telemetry"]
    assert [lt for lt, _, _ in tel] == t_rows == [m["t_ns"] for _, _, m in tel]
    assert all(lt == pt for _t, _s, lt, pt, _m in msgs)
    last: dict[str, int] = {}
    for t, _s, lt, _p, _m in msgs:
        assert lt >= last.get(t, 0), t
        last[t] = lt


def test_metadata_holds_the_config_that_flew(flight: Path, mcap_file: Path) -> None:
    with mcap_file.open("rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    recorded = json.loads((flight / "meta.json").read_text())
    cfg = parse_config(tomllib.loads(meta["config"]["toml"]))
    assert cfg == parse_config(recorded["config"])
    assert int(meta["flight"]["clock_offset_ns"]) == recorded["clock_offset_ns"]


def test_state_channel_follows_the_telemetry(mcap_file: Path) -> None:
    msgs = _messages(mcap_file)
    states = [m["state"] for t, _s, _l, _p, m in msgs if t == "/agro/state"]
    tel_states = [m["state"] for t, _s, _l, _p, m in msgs if t == "/agro/telemetry"]
    changes = [s for i, s in enumerate(tel_states) if i == 0 or s != tel_states[i - 1]]
    assert states == changes and "AIRBORNE" in states


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
def test_mit_frames_are_decoded(tmp_path: Path) -> None:
    """CubeMars AK frames: each MIT command's torque = its 12-bit field scaled to ±t_max (the
    reference packing, computed here from the raw bytes), and the replies have their own channel."""
    cfg = REPO / "config" / "examples" / "ak-steering.toml"
    flight = _record(tmp_path / "rec", "--config", str(cfg))
    out = tmp_path / "ak.mcap"
    assert cli.main(["replay", str(flight), "--mcap", str(out)]) == 0
    msgs = _messages(out)
    flown = parse_config(json.loads((flight / "meta.json").read_text())["config"])
    mit = [m for m in flown.motors if m.protocol == "mit"]
    assert len(mit) == 4
    for m in mit:
        raw = [bytes.fromhex(msg["data"]) for t, _s, _l, _p, msg in msgs
               if t == f"/can/{m.bus}/raw" and msg["id"] == m.node_id and msg["direction"] == "tx"
               and msg["message"] == "MIT command"]
        cmds = [msg for t, _s, _l, _p, msg in msgs if t == f"/can/{m.bus}/{m.name}/MIT_command"]
        replies = [msg for t, _s, _l, _p, msg in msgs if t == f"/can/{m.bus}/{m.name}/MIT_reply"]
        assert len(cmds) == len(raw) > 100 and len(replies) > 100
        t_max = m.mit_t_max_nm
        expected = [(((d[6] & 0xF) << 8) | d[7]) * 2 * t_max / 4095 - t_max for d in raw]
        assert [c["t_nm"] for c in cmds] == pytest.approx(expected, abs=1e-9), m.name
        assert max(abs(x) for x in expected) > 0.5


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
def test_a_foreign_asc_log_converts(flight: Path, tmp_path: Path) -> None:
    """A CAN log another tool wrote (Vector ASC, numeric channels) with --bus-map."""
    asc = tmp_path / "foreign.asc"
    frames = list(can.LogReader(str(flight / "can.log")))
    with can.Logger(str(asc)) as w:
        for f in frames:
            w.on_message_received(can.Message(timestamp=f.timestamp, arbitration_id=f.arbitration_id,
                                              data=f.data, is_extended_id=f.is_extended_id, is_rx=f.is_rx,
                                              channel=0 if f.channel == "can0" else 1))
    out = tmp_path / "foreign.mcap"
    cfg = REPO / "config" / "agro.toml"
    assert cli.main(["replay", str(asc), "--config", str(cfg), "--bus-map", "1=can0,2=can1",
                     "--mcap", str(out)]) == 0
    topics = Counter(t for t, *_ in _messages(out))
    assert topics["/can/can0/raw"] + topics["/can/can1/raw"] == len(frames)
    assert topics["/can/can0/hub1/Set_Input_Torque"] > 1000


def test_unwritable_output_is_one_line(flight: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["replay", str(flight), "--mcap", str(tmp_path / "no" / "such" / "dir" / "x.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--mcap" in err[0] and "x.mcap" in err[0], err


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
def test_agro_run_log_format_mcap_writes_flight_mcap(tmp_path: Path) -> None:
    cfg_path = virtual_config(tmp_path, f"mcap{os.getpid()}")
    p = subprocess.run([sys.executable, "-m", "firmware_py.cli", "run", "--config", str(cfg_path),
                        "--duration", "0.3", "--no-rt", "--log-dir", str(tmp_path / "logs"),
                        "--log-format", "mcap"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert p.returncode in (0, 3), p.stderr
    (flight,) = (tmp_path / "logs").iterdir()
    assert (flight / "can.log").exists() and (flight / "telemetry.csv").exists()
    with (flight / "telemetry.csv").open() as fh:
        rows = sum(1 for _ in csv.DictReader(fh))
    topics = Counter(t for t, *_ in _messages(flight / "flight.mcap"))
    assert topics["/agro/telemetry"] == rows > 100
    assert f"written to {flight / 'flight.mcap'}" in p.stdout


def test_a_served_record_converts(flight: Path, tmp_path: Path) -> None:
    """`agro hil serve --record DIR` writes can-<bus>.log (the simulated robot's side, serve clock):
    those convert too. The frames of a lockstep flight are written through serve's own writer."""
    from types import SimpleNamespace

    from hil.runners.serve import Server

    logs: dict[str, list[tuple[int, bool, int, bool, bytes]]] = {"can0": [], "can1": []}
    for f in can.LogReader(str(flight / "can.log")):
        # serve logs what *either side* sent; from the robot's side the firmware's frames are rx
        logs[str(f.channel)].append((int(f.timestamp * 1e9), not f.is_rx, f.arbitration_id,
                                     f.is_extended_id, bytes(f.data)))
    fake = SimpleNamespace(buses={k: SimpleNamespace(log=v) for k, v in logs.items()}, t_ns=0)
    (path0, _path1) = Server.write_record(fake, tmp_path / "served")  # type: ignore[arg-type]
    out = tmp_path / "served.mcap"
    assert cli.main(["replay", str(path0), "--config", str(REPO / "config" / "agro.toml"),
                     "--mcap", str(out)]) == 0
    topics = Counter(t for t, *_ in _messages(out))
    assert topics["/can/can0/raw"] == len(logs["can0"])
    assert topics["/can/can0/hub1/Set_Input_Torque"] > 1000
