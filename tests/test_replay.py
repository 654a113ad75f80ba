"""Decoding recorded flights (drivers/logreader.py, firmware_py/replay.py, `agro replay`), incl. bad logs.

Signals are checked against the CANSimple codec in drivers/cansimple.py (an independent
implementation of the layouts: struct-based, while the replay decodes with cantools and
config/agro.dbc). Every corrupt-log case must name the file and the line/offset and still
decode the rest; the command line must never print a traceback.
"""

from __future__ import annotations

import csv
import io
import json
import struct
import subprocess
import sys
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers import cansimple as cs
from drivers.flightlog import CAN_LOG_NAME, META_NAME, TELEMETRY_NAME, TLOG_NAME, FlightRecorder
from drivers.logreader import load_flight, read_can_log, read_telemetry, read_tlog
from firmware_py.cli import main
from firmware_py.config import Config, config_to_toml, parse_config
from firmware_py.replay import (
    decode_flight,
    filter_events,
    format_events,
    plot_flight,
)
from firmware_py.state_machine import State
from firmware_py.telemetry import CycleRecord

REPO = Path(__file__).resolve().parent.parent
T0 = 7_000_000_000
N_CYCLES = 40


def _torque(k: int, i: int) -> float:
    return 0.25 * k - 0.5 * i


def make_flight(root: Path, cfg: Config) -> Path:
    """A small synthetic flight: per cycle 8 torque frames, every 10th cycle heartbeats and encoders."""
    rec = FlightRecorder(root, cfg.log, config=cfg, law="bs", clock_now_ns=lambda: T0)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    c = CycleRecord()
    motors = cfg.motors
    for k in range(N_CYCLES):
        t = T0 + k * 1_000_000
        raw = mavlink2.MAVLink_attitude_message(k, -0.1, 0.2, 0.0, 0.5, 0.0, 0.0).pack(mav)
        rec.mavlink(t, bytes(raw))
        for i, m in enumerate(motors):
            rec.can_frame(t, m.bus, cs.arbitration_id(m.node_id, cs.Cmd.SET_INPUT_TORQUE),
                          cs.encode_input_torque(_torque(k, i)), False)
        if k % 10 == 0:
            for m in motors:
                rec.can_frame(t, m.bus, cs.arbitration_id(m.node_id, cs.Cmd.HEARTBEAT),
                              cs.encode_heartbeat(0, 8), True)
                rec.can_frame(t, m.bus, cs.arbitration_id(m.node_id, cs.Cmd.GET_ENCODER_ESTIMATES),
                              cs.encode_encoder_estimates(0.5 * k, -2.0), True)
        c.t_ns, c.cycle = t, k
        c.state = State.ARMED if k < 10 else State.AIRBORNE if k < 30 else State.LANDED
        c.body_cmd_nm[0] = 0.1 * k
        for i in range(8):
            c.actuator_nm[i] = _torque(k, i)
        c.attitude_rad[0] = -0.1
        rec.cycle(c)
    rec.close()
    assert rec.path is not None and rec.warnings == []
    return rec.path


@pytest.fixture()
def flight(tmp_path: Path, cfg: Config) -> Path:
    return make_flight(tmp_path / "flights", cfg)


# ---------------------------------------------------------------- decoding ---
def test_decoded_signals_match_the_struct_codec(flight: Path, cfg: Config) -> None:
    log = load_flight(flight)
    dec = decode_flight(log)
    assert dec.issues == []
    can_events = [e for e in dec.events if e.source == "can"]
    assert len(can_events) == len(log.frames) == N_CYCLES * 8 + 4 * 16
    names = {(m.bus, m.node_id): m.name for m in cfg.motors}
    for e in can_events:
        data = bytes.fromhex(e.data_hex)
        assert e.arbitration_id is not None
        node, cmd = cs.split_id(e.arbitration_id)
        assert e.node == node and e.motor == names[(e.bus, node)]
        if cmd == cs.Cmd.SET_INPUT_TORQUE:
            assert e.message == "Set_Input_Torque" and e.direction == "tx"
            assert e.signals["Input_Torque"] == cs.parse_input_torque(e.arbitration_id, data)
        elif cmd == cs.Cmd.HEARTBEAT:
            hb = cs.parse_heartbeat(e.arbitration_id, data)
            assert e.signals["Axis_State"] == cs.AxisState(hb.axis_state).name == "CLOSED_LOOP_CONTROL"
            assert e.signals["Axis_Error"] == hb.axis_error == 0
        else:
            pos, vel = cs.parse_encoder_estimates(e.arbitration_id, data)
            assert (e.signals["Pos_Estimate"], e.signals["Vel_Estimate"]) == (pos, vel)
    att = [e for e in dec.events if e.message == "ATTITUDE"]
    assert [e.signals["time_boot_ms"] for e in att] == list(range(N_CYCLES))
    states = [(e.signals.get("from", None), e.signals["state"], e.signals["cycle"])
              for e in dec.events if e.source == "state"]
    assert states == [(None, "ARMED", 0), ("ARMED", "AIRBORNE", 10), ("AIRBORNE", "LANDED", 30)]
    assert dec.events[0].t_s == 0.0 and dec.events[-1].t_s == pytest.approx((N_CYCLES - 1) * 1e-3)


def test_filters_by_node_message_and_time(flight: Path) -> None:
    dec = decode_flight(load_flight(flight))
    hub1 = filter_events(dec.events, nodes=["hub1"])
    assert hub1 and {e.motor for e in hub1} == {"hub1"}
    by_id = filter_events(dec.events, nodes=["0"])
    assert [id(e) for e in by_id] == [id(e) for e in hub1]         # hub1 has node_id 0
    hb = filter_events(dec.events, messages=["heartbeat"])
    assert len(hb) == 4 * 8 and {e.message for e in hb} == {"Heartbeat"}
    win = filter_events(dec.events, messages=["Set_Input_Torque"], since_s=0.010, until_s=0.0125)
    assert {round(e.t_s, 6) for e in win} == {0.010, 0.011, 0.012} and len(win) == 24
    both = filter_events(dec.events, nodes=["steer4"], messages=["Set_Input_Torque", "STATE"])
    assert len(both) == N_CYCLES      # STATE events have no node, so the node filter excludes them


def test_formats_table_csv_json(flight: Path) -> None:
    dec = decode_flight(load_flight(flight))
    ev = filter_events(dec.events, nodes=["hub2"], until_s=0.0005)
    table = format_events(ev, "table").splitlines()
    assert len(table) == len(ev) + 1 and table[0].split()[0] == "t_s"
    assert "Set_Input_Torque" in table[1] and "Input_Torque=-0.5" in table[1]
    rows = list(csv.DictReader(io.StringIO(format_events(ev, "csv"))))
    assert [r["message"] for r in rows] == [e.message for e in ev] and rows[0]["id"] == "0x02E"
    doc = json.loads(format_events(ev, "json", flight=str(flight)))
    assert doc["flight"] == str(flight) and len(doc["events"]) == len(ev)
    assert doc["events"][0]["signals"]["Input_Torque"] == -0.5 and doc["events"][0]["motor"] == "hub2"


def test_plot_writes_a_png(flight: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out = plot_flight(decode_flight(load_flight(flight)), tmp_path / "f.png")
    head = out.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", head[16:24])
    assert (width, height) == (1100, 1200)


def test_export_config_round_trips(flight: Path, cfg: Config) -> None:
    snap = load_flight(flight).meta["config"]
    text = config_to_toml(snap)
    assert tomllib.loads(text) == snap
    # the config that flew: the recorder's law ("bs") is its control.law
    assert parse_config(tomllib.loads(text)) == replace(cfg, control=replace(cfg.control, law="bs"))


# ---------------------------------------------------------------- bad logs ---
def _lines(p: Path) -> list[str]:
    return p.read_text().splitlines(keepends=True)


def test_truncated_can_log_mid_line(flight: Path) -> None:
    p = flight / CAN_LOG_NAME
    lines = _lines(p)
    p.write_text("".join(lines[:-1]) + lines[-1][:17])        # cut inside the last frame's id/payload
    frames, issues = read_can_log(p)
    assert len(frames) == len(lines) - 1
    assert [str(i) for i in issues] == [i.__str__() for i in issues] and len(issues) == 1
    assert issues[0].where == f"line {len(lines)}" and "truncated" in issues[0].message


def test_truncated_can_log_keeps_a_complete_unterminated_line(flight: Path) -> None:
    p = flight / CAN_LOG_NAME
    text = p.read_text()
    p.write_text(text.rstrip("\n"))
    frames, issues = read_can_log(p)
    assert len(frames) == len(text.splitlines()) and len(issues) == 1 and "no newline" in issues[0].message


def test_garbage_lines_are_reported_with_line_numbers(flight: Path) -> None:
    p = flight / CAN_LOG_NAME
    lines = _lines(p)
    lines.insert(5, "\x00\xffgarbage that is not a frame\n")
    lines.insert(9, "(1.5) can0 02E#ABC T\n")                     # odd number of hex digits
    lines.insert(12, "(1.5) can0 800#00 T\n")                     # 3-digit id above 11 bits
    p.write_text("".join(lines))
    frames, issues = read_can_log(p)
    assert len(frames) == len(lines) - 3
    assert [i.where for i in issues] == ["line 6", "line 10", "line 13"]
    assert "odd number of hex digits" in issues[1].message and "exceeds 11 bits" in issues[2].message


def test_unknown_ids_are_named_and_the_rest_decodes(flight: Path) -> None:
    p = flight / CAN_LOG_NAME
    lines = _lines(p)
    stamp = lines[0].split()[0]
    lines.insert(3, f"{stamp} can0 {cs.arbitration_id(1, 0x1D):03X}#0011223344556677 R\n")  # cmd not in DBC
    lines.insert(4, f"{stamp} can0 {cs.arbitration_id(60, 0x01):03X}#0000000008000000 R\n")  # node 60
    lines.insert(5, f"{stamp} can1 1ABCDEF0#00 R\n")                                         # 29-bit
    p.write_text("".join(lines))
    dec = decode_flight(load_flight(flight))
    msgs = [str(i) for i in dec.issues]
    assert len(msgs) == 3
    assert msgs[0] == "can.log: line 4: id 0x03D (node 1, cmd 0x1D): command not in the DBC"
    assert msgs[1].startswith("can.log: line 5: id 0x781: no configured motor with node_id 60")
    assert msgs[2].startswith("can.log: line 6: 29-bit id 0x1ABCDEF0")
    good = [e for e in dec.events if e.message == "Set_Input_Torque"]
    assert len(good) == N_CYCLES * 8


def test_log_from_another_dbc_is_detected(flight: Path, tmp_path: Path) -> None:
    meta_p = flight / META_NAME
    meta = json.loads(meta_p.read_text())
    meta["dbc"]["sha256"] = "0" * 64
    meta_p.write_text(json.dumps(meta))
    dec = decode_flight(load_flight(flight))
    assert [i.where for i in dec.issues] == ["dbc.sha256"] and "another DBC" in dec.issues[0].message
    # A DBC where the torque command has another id: most frames no longer decode.
    other = tmp_path / "other.dbc"
    other.write_text((REPO / "config" / "agro.dbc").read_text()
                     .replace("BO_ 14 Set_Input_Torque", "BO_ 13 Set_Input_Vel")
                     .replace("SIG_VALTYPE_ 14", "SIG_VALTYPE_ 13").replace("BA_ \"GenMsgCycleTime\" BO_ 14",
                                                                             "BA_ \"GenMsgCycleTime\" BO_ 13")
                     .replace("CM_ BO_ 14", "CM_ BO_ 13"))
    dec2 = decode_flight(load_flight(flight), dbc_path=other)
    text = [str(i) for i in dec2.issues]
    assert any("another DBC" in t and "meta.json: dbc.sha256" in t for t in text)
    assert any(t.startswith("can.log: ") and "do not decode with" in t and "another DBC" in t for t in text)
    assert sum("command not in the DBC" in t for t in text) == N_CYCLES * 8


def test_tlog_truncated_and_garbage_resync(flight: Path) -> None:
    p = flight / TLOG_NAME
    good, issues = read_tlog(p)
    assert issues == [] and len(good) == N_CYCLES
    buf = p.read_bytes()
    rec_len = len(buf) // N_CYCLES
    p.write_bytes(buf[:-5])
    recs, issues = read_tlog(p)
    assert len(recs) == N_CYCLES - 1 and len(issues) == 1
    assert issues[0].where == f"offset {(N_CYCLES - 1) * rec_len}" and "truncated" in issues[0].message
    junk = b"\x13\x37" * 11
    at = 7 * rec_len
    p.write_bytes(buf[:at] + junk + buf[at:])
    recs, issues = read_tlog(p)
    assert [r.msg.time_boot_ms for r in recs] == list(range(N_CYCLES))
    assert len(issues) == 1 and issues[0].where == f"offset {at}" and f"skipped {len(junk)} bytes" in \
        issues[0].message


def test_tlog_bad_crc_record_is_kept_as_bad_data(flight: Path) -> None:
    p = flight / TLOG_NAME
    buf = bytearray(p.read_bytes())
    rec_len = len(buf) // N_CYCLES
    buf[3 * rec_len + 8 + 12] ^= 0xFF                 # a payload byte of the 4th message
    p.write_bytes(bytes(buf))
    recs, issues = read_tlog(p)
    assert len(recs) == N_CYCLES and recs[3].msg is None and recs[4].msg.time_boot_ms == 4
    assert len(issues) == 1 and issues[0].where == f"offset {3 * rec_len}" and "CRC" in issues[0].message


def test_truncated_telemetry_csv(flight: Path) -> None:
    p = flight / TELEMETRY_NAME
    lines = _lines(p)
    bad = [*lines[:5], "1,2,3\n", *lines[5:-1], lines[-1][:30]]
    p.write_text("".join(bad))
    tel, issues = read_telemetry(p)
    assert len(tel.rows) == N_CYCLES - 1
    assert [i.where for i in issues] == ["line 6", f"line {len(bad)}"]
    assert "expected" in issues[0].message and "truncated" in issues[1].message


# --------------------------------------------------------------------- CLI ---
def _agro(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "firmware_py.cli", *args], capture_output=True, text=True,
                          timeout=120, cwd=REPO)


def test_cli_corrupt_flight_warns_and_decodes(flight: Path) -> None:
    p = flight / CAN_LOG_NAME
    lines = _lines(p)
    p.write_text("".join([*lines[:3], "garbage\n", *lines[3:-1]]) + lines[-1][:20])
    (flight / TLOG_NAME).write_bytes((flight / TLOG_NAME).read_bytes()[:-3])
    r = _agro("replay", str(flight), "--message", "Set_Input_Torque", "--format", "json")
    assert r.returncode == 0 and "Traceback" not in r.stderr
    warn = r.stderr.splitlines()
    assert "agro replay: warning: can.log: line 4: not a candump log line" in warn[0]
    assert any("can.log: line" in w and "truncated" in w for w in warn)
    assert any(w.startswith("agro replay: warning: mavlink.tlog: offset ") for w in warn)
    assert len(json.loads(r.stdout)["events"]) == N_CYCLES * 8 - 1


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    junk = tmp_path / "junk.log"
    junk.write_bytes(bytes(range(256)) * 4)
    odd = tmp_path / "x.bin"
    odd.write_text("x")
    cases = (([str(empty)], "neither a flight directory"), ([str(tmp_path / "nope")], "no such file"),
             ([str(junk)], "nothing could be decoded"), ([str(odd)], "unknown log file type"))
    for argv, what in cases:
        assert main(["replay", *argv]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[-1].startswith("agro replay: error: ") and what in err[-1]
        assert "Traceback" not in "".join(err)


def test_cli_directory_of_flights_picks_newest(tmp_path: Path, cfg: Config,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "flights"
    make_flight(root, cfg)
    newest = make_flight(root, cfg)
    assert main(["replay", str(root), "--format", "json", "--message", "STATE"]) == 0
    doc: dict[str, Any] = json.loads(capsys.readouterr().out)
    assert doc["flight"] == str(newest) and len(doc["events"]) == 3


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.lists(st.one_of(st.text(max_size=60),
                               st.binary(max_size=60).map(lambda b: b.decode("latin-1"))), max_size=8),
       cut=st.integers(0, 400))
def test_can_log_reader_never_raises_and_keeps_good_lines(tmp_path: Path, junk: list[str], cut: int) -> None:
    good = ["(1765731300.001000) can0 02E#0000803F00000000 T",
            "(1765731300.002000) can1 0A9#0102030405060708 R"]
    text = "\n".join(good + [j.replace("\n", " ") for j in junk] + good) + "\n"
    p = tmp_path / "fuzz.log"
    p.write_text(text[:len(text) - cut] if cut < len(text) else "", encoding="utf-8", errors="replace")
    frames, issues = read_can_log(p)
    assert all(i.where.startswith("line ") for i in issues)
    if cut == 0:
        assert [f.arbitration_id for f in frames[:2]] == [0x02E, 0x0A9]
        assert [f.arbitration_id for f in frames[-2:]] == [0x02E, 0x0A9]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.binary(max_size=300), at=st.integers(0, 10))
def test_tlog_reader_never_raises_and_recovers(tmp_path: Path, junk: bytes, at: int) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    recs = [struct.pack(">Q", 1_765_731_300_000_000 + k * 1000)
            + bytes(mavlink2.MAVLink_attitude_message(k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav))
            for k in range(10)]
    p = tmp_path / "fuzz.tlog"
    p.write_bytes(b"".join(recs[:at]) + junk + b"".join(recs[at:]))
    got, issues = read_tlog(p)
    assert all(i.where.startswith("offset ") for i in issues)
    decoded = [r.msg.time_boot_ms for r in got if r.msg is not None and r.msg.get_type() == "ATTITUDE"]
    assert decoded[:at] == list(range(at))
    assert set(range(at + 1, 10)) <= set(decoded)      # at most the record right after the junk is lost
