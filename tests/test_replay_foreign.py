"""Foreign CAN logs inside a flight directory re-run with the directory's mavlink.tlog and meta.json;
direction is inferred from the configured ids where the format has none; channel 'any' is split
across the buses by node id."""

from __future__ import annotations

import json
import re
from pathlib import Path

import can
import pytest

from drivers.logreader import load_flight
from firmware_py.config import Config
from tests.cli_run import agro
from tests.raw_samples import raw_samples
from tests.test_replay_rerun import fly

WRITERS = {".blf": can.BLFWriter, ".asc": can.ASCWriter, ".trc": can.TRCWriter, ".csv": can.CSVWriter}


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory, cfg: Config) -> Path:
    return fly(tmp_path_factory.mktemp("foreign"), raw_samples(cfg), "paper", "bs")


def rerun_json(path: Path, *extra: str) -> tuple[int, dict[str, object], str]:
    rc, out, err = agro("replay", str(path), "--rerun", "--json", *extra)
    return rc, (json.loads(out) if out.strip() else {}), err


def convert(flight: Path, ext: str) -> Path:
    log = load_flight(flight)
    p = flight / f"converted{ext}"
    w = WRITERS[ext](str(p))
    for f in log.frames:
        w.on_message_received(can.Message(
            timestamp=(f.t_ns + log.clock_offset_ns) / 1e9, arbitration_id=f.arbitration_id, data=f.data,
            dlc=len(f.data), is_rx=f.is_rx, channel=int(f.bus[-1]), is_remote_frame=f.is_remote,
            is_error_frame=f.is_error))
    w.stop()
    return p


def test_the_flight_itself_reruns(flight: Path) -> None:
    rc, res, err = rerun_json(flight)
    assert rc == 0 and res["mismatches"] == 0 and res["frames"], err


@pytest.mark.parametrize("ext", sorted(WRITERS))
def test_a_foreign_log_in_the_flight_directory_reruns(flight: Path, ext: str) -> None:
    _, ref, _ = rerun_json(flight)
    rc, res, err = rerun_json(convert(flight, ext))       # exit 2 "mavlink.tlog missing" before
    assert rc == 0, err
    assert res["mismatches"] == 0 and res["frames"] == ref["frames"] and res["cycles"] == ref["cycles"]


def test_candump_without_direction_is_inferred_from_the_config(flight: Path) -> None:
    lines = (flight / "can.log").read_text(encoding="ascii").splitlines()
    p = flight / "no-direction.log"
    p.write_text("\n".join(line.rsplit(" ", 1)[0] for line in lines) + "\n", encoding="ascii")
    rc, _, err = agro("replay", str(p), "--rerun")
    assert rc == 0, err
    assert "carry no direction" in err
    # independent check: every inferred direction is the one candump recorded
    recorded = [f.is_rx for f in load_flight(flight).frames]
    from firmware_py.commands.replay import _map_buses
    from firmware_py.replay import flight_config

    log = load_flight(p)
    _map_buses(log, flight_config(log)[0], None)
    assert [f.is_rx for f in log.frames] == recorded


@pytest.mark.parametrize("extra", [(), ("--bus-map", "any=*")])
def test_channel_any_is_split_by_node_id(flight: Path, extra: tuple[str, ...]) -> None:
    text = (flight / "can.log").read_text(encoding="ascii")
    p = flight / "any.log"
    p.write_text(re.sub(r"\) can\d ", ") any ", text), encoding="ascii")
    rc, res, err = rerun_json(p, *extra)                   # 8 584 mismatches before
    assert rc == 0 and res["mismatches"] == 0, err
