"""Corrupted flight directories: bounded, warned, still useful; never a traceback.

A lockstep HIL flight is recorded once (0 mismatches on --rerun), then copies of it are damaged
the ways a real flight directory gets damaged, and ``agro replay`` / ``agro replay --rerun``
run on them through ``firmware_py.cli.main`` with captured output.
"""

from __future__ import annotations

import json
import random
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.logreader import load_flight
from firmware_py.config import load_config
from tests.cli_run import agro
from tests.test_replay_rerun import fly

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # the shipped config and law, in a scenario without [firmware] overrides: a re-run without meta.json
    # (the current config) then flies what flew (paper's "no wheel-speed limit" override would be lost
    # with meta.json, and the wheel-momentum budget makes that a different flight)
    cfg = load_config(REPO / "config" / "agro.toml")
    return fly(tmp_path_factory.mktemp("flights"), cfg, "paper-realistic", cfg.control.law)


@pytest.fixture(scope="module")
def undamaged_lines(recorded: Path) -> int:
    """Lines of the recorded flight's CSV timeline, undamaged: what a damaged copy must still decode."""
    rc, out, _err = agro("replay", str(recorded), "--format", "csv")
    assert rc == 0
    return len(out.splitlines())


@pytest.fixture()
def copy_of(recorded: Path, tmp_path: Path) -> Callable[[], Path]:
    def make() -> Path:
        d = tmp_path / recorded.name
        shutil.copytree(recorded, d)
        return d
    return make


def mismatches(d: Path) -> tuple[int, int, str]:
    rc, out, err = agro("replay", str(d), "--rerun", "--json")
    assert "Traceback" not in err
    return rc, json.loads(out)["mismatches"] if rc in (0, 1) else -1, err


def test_the_recorded_flight_reruns_with_zero_mismatches(recorded: Path) -> None:
    rc, n, _ = mismatches(recorded)
    assert (rc, n) == (0, 0)


def test_one_late_can_line_is_dropped_with_file_and_line(copy_of: Callable[[], Path]) -> None:
    d = copy_of()
    lines = (d / "can.log").read_text().split("\n")
    i = len(lines) // 2
    sec, rest = lines[i][1:].split(")", 1)
    lines[i] = f"({float(sec) + 1000:.6f}){rest}"
    (d / "can.log").write_text("\n".join(lines))
    _rc, n, err = mismatches(d)
    assert f"can.log: line {i + 1}:" in err and "dropped" in err
    assert n <= 1                                  # not thousands: only the lost frame itself
    log = load_flight(d)
    assert max(f.t_ns for f in log.frames) < 10e9  # the grid is bounded by the telemetry's span


@pytest.mark.slow    # 17 s, 8 cases (measured 2026-12-23, load 3-5): make test-slow / CI
@pytest.mark.parametrize("damage", ["missing", "empty", "truncated", "not_json", "latin1", "list",
                                    "wrong_shape", "zero_offset"])
def test_broken_meta_json_is_a_warning_and_the_rest_decodes(copy_of: Callable[[], Path], damage: str,
                                                            undamaged_lines: int) -> None:
    d = copy_of()
    meta = d / "meta.json"
    raw = meta.read_bytes()
    doc = json.loads(raw)
    if damage == "missing":
        meta.unlink()
    elif damage == "empty":
        meta.write_bytes(b"")
    elif damage == "truncated":
        meta.write_bytes(raw[:200])
    elif damage == "not_json":
        meta.write_bytes(b"\x00\x01garbage")
    elif damage == "latin1":
        meta.write_bytes(raw.replace(b"agro-flight", b"agro-fl\xe9ight", 1))
    elif damage == "list":
        meta.write_text("[1, 2, 3]")
    elif damage == "wrong_shape":
        meta.write_text(json.dumps({**doc, "clock_offset_ns": "soon", "config": [1], "dbc": 5,
                                    "first_t_ns": "x"}))
    else:
        meta.write_text(json.dumps({**doc, "clock_offset_ns": 0}))
    rc, out, err = agro("replay", str(d), "--format", "csv")
    assert rc == 0 and "Traceback" not in err
    assert "meta.json" in err or "can.log" in err
    assert len(out.splitlines()) >= undamaged_lines > 5000       # everything still decoded
    rc, n, err = mismatches(d)
    assert rc in (0, 1) and n < 200, err           # bounded, comparable (with the current config)


@pytest.mark.slow    # 4 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_meta_json_from_another_flight(copy_of: Callable[[], Path], tmp_path: Path) -> None:
    other = fly(tmp_path / "other", load_config(REPO / "config" / "agro.toml"), "paper", "abs")
    d = copy_of()
    shutil.copy(other / "meta.json", d / "meta.json")
    rc, _out, err = agro("replay", str(d), "--rerun")
    assert rc in (0, 1) and "Traceback" not in err, err
    assert "from flight" in err                    # named as another flight's metadata


@pytest.mark.slow    # 8 s, 5 cases (measured 2026-12-23, load 3-5): make test-slow / CI
@pytest.mark.parametrize("off_s", [-4.0, -1.5, 0.8, 3.0, 30.0])
def test_a_clock_offset_seconds_off_realigns_instead_of_dropping_everything(copy_of: Callable[[], Path],
                                                                           off_s: float) -> None:
    """meta.json's clock_offset_ns a few seconds off (another flight's, flown that much earlier or
    later) puts every CAN and MAVLink line outside the telemetry's span: the logs are realigned to
    it (named, with the shift) and the re-run still matches, instead of every line being dropped."""
    d = copy_of()
    meta = d / "meta.json"
    doc = json.loads(meta.read_text())
    doc["clock_offset_ns"] += round(off_s * 1e9)
    meta.write_text(json.dumps(doc))
    rc, n, err = mismatches(d)
    assert (rc, n) == (0, 0), err
    assert f"{-off_s:.3f} s away from telemetry.csv" in err and "dropped" not in err


def test_a_can_log_that_ends_before_the_first_cycle_is_refused_in_one_line(recorded: Path) -> None:
    """Frames that all lie before the telemetry's first cycle (as read, past the realignment) leave
    no cycle to compare: one LogFormatError naming can.log, not an IndexError."""
    import dataclasses

    from firmware_py.errors import LogFormatError
    from firmware_py.rerun import rerun_flight

    log = load_flight(recorded)
    first = min(r["t_ns"] for r in log.telemetry.rows)
    end = max(f.t_ns for f in log.frames)
    log.frames = [dataclasses.replace(f, t_ns=f.t_ns - (end - first) - 1000) for f in log.frames]
    with pytest.raises(LogFormatError, match=r"can\.log ends at .* before the telemetry's first cycle"):
        rerun_flight(log)


def test_garbage_before_the_telemetry_header(copy_of: Callable[[], Path]) -> None:
    d = copy_of()
    tel = d / "telemetry.csv"
    tel.write_bytes(b'\x00junk,"unterminated\n\x00\x00\n' + tel.read_bytes())
    rc, n, err = mismatches(d)
    assert (rc, n) == (0, 0)
    assert "telemetry.csv" in err and "garbage before the header" in err


@pytest.mark.parametrize("which", ["missing", "empty"])
def test_missing_or_empty_tlog_cannot_be_compared(copy_of: Callable[[], Path], which: str) -> None:
    d = copy_of()
    if which == "missing":
        (d / "mavlink.tlog").unlink()
    else:
        (d / "mavlink.tlog").write_bytes(b"")
    rc, out, err = agro("replay", str(d), "--rerun")
    assert rc == 2 and "mavlink.tlog" in err and which in err and "IMU" in err
    assert "mismatch" not in out
    rc, out, err = agro("replay", str(d))
    assert rc == 0 and "mavlink.tlog" in err       # decoding still works, with a warning


def test_missing_can_log_has_nothing_to_compare(copy_of: Callable[[], Path]) -> None:
    d = copy_of()
    (d / "can.log").unlink()
    rc, out, err = agro("replay", str(d), "--rerun")
    assert rc == 2 and "nothing recorded to compare" in err and "mismatch" not in out


def test_shuffled_lines_are_flagged(copy_of: Callable[[], Path]) -> None:
    d = copy_of()
    lines = (d / "can.log").read_text().split("\n")[:-1]
    block = lines[3000:3050]
    random.Random(3).shuffle(block)
    lines[3000:3050] = block
    (d / "can.log").write_text("\n".join(lines) + "\n")
    rc, _out, err = agro("replay", str(d))
    assert rc == 0 and "out of order" in err and "can.log: line 30" in err


def test_unknown_state_and_nan_cells_are_flagged(copy_of: Callable[[], Path]) -> None:
    d = copy_of()
    tel = d / "telemetry.csv"
    lines = tel.read_text().split("\n")
    lines[100] = lines[100].replace(",AIRBORNE,", ",FLYING,").replace(",IDLE,", ",FLYING,").replace(
        ",ARMED,", ",FLYING,")
    cells = lines[200].split(",")
    cells[0] = "nan"
    lines[200] = ",".join(cells)
    tel.write_text("\n".join(lines))
    rc, out, err = agro("replay", str(d))
    assert rc == 0
    assert "telemetry.csv: line 101: unknown state 'FLYING'" in err
    assert "telemetry.csv: line 201" in err and "NaN" in err
    rc, out, err = agro("replay", str(d), "--format", "json")
    json.loads(out)                                # still valid JSON


@pytest.mark.slow    # 25 damaged copies x a replay and a re-run: ~80 s; the cases above stay in make test
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(file=st.sampled_from(["can.log", "mavlink.tlog", "telemetry.csv", "meta.json"]),
       at=st.floats(0, 1), cut=st.booleans(), junk=st.binary(max_size=64))
def test_corrupted_flight_directories_never_trace_back(recorded: Path,
                                                        tmp_path_factory: pytest.TempPathFactory, file: str,
                                                        at: float, cut: bool, junk: bytes) -> None:
    d = tmp_path_factory.mktemp("c") / recorded.name
    shutil.copytree(recorded, d)
    p = d / file
    raw = p.read_bytes()
    i = int(at * len(raw))
    p.write_bytes(raw[:i] + junk + (b"" if cut else raw[i:]))
    for argv in (["replay", str(d), "--format", "json"], ["replay", str(d), "--rerun", "--json"]):
        rc, out, err = agro(*argv)
        assert "Traceback" not in err
        assert rc in (0, 1, 2)
        if rc in (0, 1):
            json.loads(out)
