"""CAN logs from other tools: python-can's ASC / BLF / TRC writers and ``candump -l any`` logs
decode to the same signal rows as the flight's own can.log, motor names included."""

from __future__ import annotations

import re
from pathlib import Path

import can
import pytest

from drivers.logreader import load_flight, map_channels, parse_bus_map
from firmware_py.config import load_config
from firmware_py.replay import decode_flight
from tests.cli_run import agro
from tests.test_replay_rerun import fly

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fly(tmp_path_factory.mktemp("flights"), load_config(REPO / "config" / "agro.toml"), "paper", "bs")


def signal_rows(csv_text: str) -> list[tuple[str, ...]]:
    """(bus, dir, node, motor, id, message, signals) of every CAN row, times left out (formats differ)."""
    rows = []
    for line in csv_text.splitlines()[1:]:
        cells = line.split(",", 8)
        if cells[1] == "can":
            rows.append(tuple(cells[2:9]))
    return rows


@pytest.mark.slow    # 21 s, 3 formats (measured 2026-12-23, load 3-5): make test-slow / CI
@pytest.mark.parametrize("ext", ["asc", "blf", "trc"])
def test_python_can_conversions_decode_like_the_original(recorded: Path, tmp_path: Path, ext: str) -> None:
    conv = tmp_path / f"conv.{ext}"
    with can.Logger(str(conv)) as writer:
        for msg in can.LogReader(str(recorded / "can.log")):
            writer.on_message_received(msg)
    rc, want, _ = agro("replay", str(recorded / "can.log"), "--format", "csv")
    assert rc == 0
    rc, got, err = agro("replay", str(conv), "--format", "csv")
    assert rc == 0 and "Traceback" not in err
    original = signal_rows(want)
    assert len(original) > 10000 and all(r[3] for r in original)      # every row has its motor
    assert signal_rows(got) == original
    assert "no configured motor" not in err
    assert f"conv.{ext}" in err and "can.log" not in err               # warnings name the real file
    assert "--rerun needs the IMU log" in err
    rc, _, err = agro("replay", str(conv), "--rerun")
    assert rc == 2 and "mavlink.tlog" in err and "IMU" in err


def to_candump_any(src: Path, dst: Path, names: dict[str, str]) -> None:
    """What ``candump -l any`` writes on the machine that recorded: its interface names, no R/T."""
    out = []
    for line in src.read_text().splitlines():
        m = re.match(r"^(\(\S+\)) (\S+) (\S+)(?: [RT])?$", line)
        assert m is not None
        out.append(f"{m[1]} {names[m[2]]} {m[3]}")
    dst.write_text("\n".join(out) + "\n")


@pytest.mark.slow    # 5 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_candump_any_log_with_other_interface_names_decodes_with_bus_map(recorded: Path,
                                                                         tmp_path: Path) -> None:
    log = tmp_path / "candump-2026-12-15_183548.log"
    to_candump_any(recorded / "can.log", log, {"can0": "vcan0", "can1": "vcan1"})
    rc, want, _ = agro("replay", str(recorded / "can.log"), "--format", "csv")
    original = [r[:1] + r[2:] for r in signal_rows(want)]             # candump -l has no direction
    rc, got, err = agro("replay", str(log), "--format", "csv")
    assert rc == 0 and "'vcan0' is not a configured bus" in err and "--bus-map vcan0=BUS" in err
    rc, got, err = agro("replay", str(log), "--format", "csv", "--bus-map", "vcan0=can0,vcan1=can1")
    assert rc == 0, err
    assert [r[:1] + r[2:] for r in signal_rows(got)] == original
    assert "no configured motor" not in err and "vcan0->can0 (--bus-map)" in err


def test_explicit_bus_map_overrides_the_order(recorded: Path, tmp_path: Path) -> None:
    conv = tmp_path / "conv.asc"
    with can.Logger(str(conv)) as writer:
        for msg in can.LogReader(str(recorded / "can.log")):
            writer.on_message_received(msg)
    cfg = load_config(REPO / "config" / "agro.toml")
    log = load_flight(conv)
    map_channels(log, [(b.name, b.uri) for b in cfg.can.buses], cfg.motors,
                 parse_bus_map("0=can1,1=can0"))
    dec = decode_flight(log, config=cfg)
    assert any("no configured motor" in i.message for i in dec.issues)   # swapped: nodes not on those buses
    assert all(i.file == "conv.asc" for i in dec.issues if "no configured motor" in i.message)


@pytest.mark.parametrize("bad", ["0:can0", "=can0", "0=", "0=nosuchbus"])
def test_bad_bus_map_is_one_line(recorded: Path, bad: str) -> None:
    rc, _, err = agro("replay", str(recorded / "can.log"), "--bus-map", bad)
    assert rc == 2 and "--bus-map" in err and "Traceback" not in err


def test_candump_any_interleaving_across_buses_is_not_out_of_order(tmp_path: Path) -> None:
    """``candump -l`` on two interfaces writes each socket's frames in order but interleaves the
    sockets as it reads them: a vcan1 frame stamped 3 ms before the vcan0 frame above it is fine.
    Only a step back on the same bus is out of order."""
    lines = ["(1700000000.000000) vcan0 001#00", "(1700000000.010000) vcan0 001#01",
             "(1700000000.007000) vcan1 081#02",            # read late from its socket: fine
             "(1700000000.011000) vcan1 081#03", "(1700000000.020000) vcan0 001#04",
             "(1700000000.015000) vcan0 001#05"]            # the line before it is late on its own bus
    log = tmp_path / "candump-any.log"
    log.write_text("\n".join(lines) + "\n", encoding="utf-8")
    flight = load_flight(log)
    assert [f.data[0] for f in flight.frames] == [0, 1, 2, 3, 5]
    dropped = [i for i in flight.issues if "out of order" in i.message]
    assert len(dropped) == 1 and dropped[0].where == "line 5" and dropped[0].file == log.name
