"""`agro run --foxglove PORT`: the live view publishes the newest telemetry record, decimated, off
the loop. Checked through a foxglove-sdk MCAP sink on the view's own context (what a Foxglove client
would receive), and the real WebSocket server answering on loopback."""

from __future__ import annotations

import csv
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

foxglove = pytest.importorskip("foxglove")

from mcap.reader import make_reader  # noqa: E402

from firmware_py.errors import ConfigError  # noqa: E402
from firmware_py.live import LiveView, flat_record, start_live_server  # noqa: E402
from firmware_py.state_machine import State  # noqa: E402
from firmware_py.telemetry import TelemetryRing  # noqa: E402
from tests.test_firmware_run import free_udp_port, virtual_config  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def _commit(ring: TelemetryRing, cycle: int, state: State = State.IDLE, torque: float = 0.0) -> None:
    rec = ring.slot()
    assert rec is not None
    rec.cycle, rec.t_ns, rec.state = cycle, cycle * 1_000_000, int(state)
    rec.actuator_nm[0] = torque
    rec.attitude_rad[1] = math.nan
    ring.commit()
    ring.drain(None)


def test_flat_record_matches_the_telemetry_csv_columns(tmp_path: Path) -> None:
    """The live message has exactly the columns of telemetry.csv (one Foxglove layout for both)."""
    from firmware_py import cli

    assert cli.main(["hil", "--scenario", "paper", "--mode", "lockstep", "--record", str(tmp_path)]) == 0
    (flight,) = tmp_path.iterdir()
    with (flight / "telemetry.csv").open() as fh:
        header = next(csv.reader(fh))
    ring = TelemetryRing(4)
    _commit(ring, 1)
    msg = flat_record(ring.latest())  # type: ignore[arg-type]
    assert sorted(msg) == sorted(header)
    assert msg["attitude_rad_1"] is None and msg["state"] == "IDLE" and msg["fault_code"] == "NONE"


def test_only_new_records_are_published_and_state_changes_once(tmp_path: Path) -> None:
    ctx = foxglove.Context()
    out = tmp_path / "live.mcap"
    writer = foxglove.open_mcap(str(out), context=ctx)
    ring = TelemetryRing(8)
    view = LiveView(ring, rate_hz=50, context=ctx)
    assert view.publish_once() is False              # nothing committed yet
    published = []
    for cycle in range(1, 40):
        _commit(ring, cycle, State.AIRBORNE if cycle >= 20 else State.ARMED, torque=cycle * 0.5)
        if cycle % 5 == 0:                           # decimated: the view wakes every 5th cycle
            assert view.publish_once() is True
            assert view.publish_once() is False      # same record again: nothing new
            published.append(cycle)
    writer.close()
    with out.open("rb") as fh:
        msgs = [(ch.topic, m.log_time, m.data) for _s, ch, m in make_reader(fh).iter_messages()]
    import json

    tel = [json.loads(d) for t, _lt, d in msgs if t == "/agro/telemetry"]
    states = [json.loads(d)["state"] for t, _lt, d in msgs if t == "/agro/state"]
    assert [m["cycle"] for m in tel] == published == list(range(5, 40, 5))
    assert [m["actuator_nm_0"] for m in tel] == [c * 0.5 for c in published]
    assert [lt for t, lt, _d in msgs if t == "/agro/telemetry"] == [c * 1_000_000 for c in published]
    assert states == ["ARMED", "AIRBORNE"] and view.published == len(published)


def test_bad_rate_is_refused() -> None:
    with pytest.raises(ConfigError, match="rate"):
        LiveView(TelemetryRing(2), rate_hz=0.0)


def test_server_listens_on_loopback_and_stops() -> None:
    port = free_udp_port()          # a free number; TCP on the same number is free in practice
    ring = TelemetryRing(4)
    view, stop = start_live_server(ring, port, rate_hz=200)
    try:
        _commit(ring, 1)
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
        deadline = time.monotonic() + 5
        while view.published == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert view.published == 1
    finally:
        stop()
    deadline = time.monotonic() + 10
    refused = False
    while not refused and time.monotonic() < deadline:   # the server's stop is asynchronous
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            time.sleep(0.05)
        except OSError:
            refused = True
    assert refused


def test_agro_run_with_foxglove_port(tmp_path: Path) -> None:
    cfg_path = virtual_config(tmp_path, f"fox{os.getpid()}")
    port = free_udp_port()
    p = subprocess.run([sys.executable, "-m", "firmware_py.cli", "run", "--config", str(cfg_path),
                        "--duration", "0.5", "--no-rt", "--no-log", "--foxglove", str(port)],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert p.returncode in (0, 3), p.stderr
    assert f"live view on ws://127.0.0.1:{port}" in p.stdout
    published = int(p.stdout.split("live view published ")[1].split()[0])
    assert 5 <= published <= 0.5 * 50 + 5, p.stdout   # decimated to ~50 Hz, not 1 kHz


@pytest.mark.parametrize("flag", ["0", "65536", "x", "-1"])
def test_bad_port_is_one_line(flag: str, tmp_path: Path) -> None:
    cfg_path = virtual_config(tmp_path, f"foxbad{os.getpid()}")
    p = subprocess.run([sys.executable, "-m", "firmware_py.cli", "run", "--config", str(cfg_path),
                        "--no-rt", "--no-log", "--foxglove", flag],
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--foxglove" in p.stderr
