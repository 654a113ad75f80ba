"""Flight recorder (drivers/flightlog.py) and the tap (drivers/tap.py): formats, failure modes, rotation.

Formats are checked against the standard tools, not against our own reader only:
python-can's CanutilsLogWriter (byte-identical lines) and can.LogReader, pymavlink's
mavlogdump.py and mavutil tlog reader.
"""

from __future__ import annotations

import copy
import dataclasses
import gc
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers.flightlog import (
    CAN_LOG_NAME,
    FLIGHT_PREFIX,
    META_NAME,
    TELEMETRY_NAME,
    TLOG_NAME,
    FlightRecorder,
    candump_line,
    dbc_sha256,
    list_flights,
    new_flight_dir,
    rotate_flights,
)
from drivers.logreader import read_can_log, read_meta, read_telemetry, read_tlog
from drivers.tap import RecordingBus
from firmware_py.config import Config, LogConfig, config_snapshot, parse_config
from firmware_py.telemetry import CycleRecord

REPO = Path(__file__).resolve().parent.parent


def _log_cfg(max_bytes: int = 200_000_000, keep: int = 20) -> LogConfig:
    return LogConfig(dir="flights", max_flight_bytes=max_bytes, keep_flights=keep)


def _attitude(mav: Any, k: int) -> bytes:
    return bytes(mavlink2.MAVLink_attitude_message(k, 0.1 * k, -0.2, 0.3, 0.01, 0.02, 0.03).pack(mav))


def _frames(n: int) -> list[tuple[int, str, int, bytes, bool]]:
    out = []
    for k in range(n):
        t = 5_000_000_000 + k * 1_000_000
        out.append((t, "can0", (1 << 5) | 0x0E, bytes([k & 0xFF, 1, 2, 3, 0, 0, 0, 0]), False))
        out.append((t + 7_000, "can1", (5 << 5) | 0x09, bytes(range(8)), True))
    return out


# ------------------------------------------------------------ candump format ---
@settings(max_examples=200, deadline=None)
@given(ident=st.one_of(st.integers(0, 0x7FF), st.integers(0x800, 0x1FFFFFFF)),
       data=st.binary(min_size=0, max_size=8), is_rx=st.booleans(),
       wall_us=st.integers(0, 4_000_000_000_000_000), chan=st.sampled_from(["can0", "can1", "vcan7"]))
def test_candump_line_is_byte_identical_to_python_can(ident: int, data: bytes, is_rx: bool, wall_us: int,
                                                       chan: str) -> None:
    buf = io.StringIO()
    w = can.io.CanutilsLogWriter(buf)
    w.on_message_received(can.Message(timestamp=wall_us / 1e6, arbitration_id=ident,
                                      is_extended_id=ident > 0x7FF, data=data, channel=chan, is_rx=is_rx))
    assert candump_line(wall_us, chan, ident, data, is_rx) == buf.getvalue()


# ------------------------------------------------------------- recording ---
ENCODERS = ("process", "thread")


def _record(tmp: Path, cfg: Config, n: int = 300, **kw: Any) -> FlightRecorder:
    rec = FlightRecorder(tmp, cfg.log, config=cfg, law="bs", clock_now_ns=lambda: 5_000_000_000, **kw)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    c = CycleRecord()
    for k, f in enumerate(_frames(n)):
        rec.can_frame(*f)
        if k % 2 == 0:
            rec.mavlink(f[0], _attitude(mav, k // 2))
            c.t_ns, c.cycle, c.state = f[0], k // 2, 2
            c.body_cmd_nm[0] = 0.1 * k + 1e-17 * k      # not exactly representable in short decimal
            c.actuator_nm[5] = -k / 3.0
            rec.cycle(c)
    rec.close()
    return rec


@pytest.mark.parametrize("encoder", ENCODERS)
def test_recorded_can_log_reads_back_with_python_can(tmp_path: Path, cfg: Config, encoder: str) -> None:
    rec = _record(tmp_path, cfg, encoder=encoder)
    assert rec.path is not None and rec.stopped is None and rec.warnings == []
    msgs = list(can.LogReader(str(rec.path / CAN_LOG_NAME)))
    want = _frames(300)
    assert len(msgs) == len(want)
    for m, (t, bus, ident, data, rx) in zip(msgs, want, strict=True):
        assert (m.channel, m.arbitration_id, bytes(m.data), m.is_rx) == (bus, ident, data, rx)
        assert round(m.timestamp * 1e6) * 1000 == t + rec.clock_offset_ns
    frames, issues = read_can_log(rec.path / CAN_LOG_NAME, rec.clock_offset_ns)
    assert issues == []
    assert [(f.t_ns, f.bus, f.arbitration_id, f.data, f.is_rx) for f in frames] == want


@pytest.mark.parametrize("encoder", ENCODERS)
def test_extra_can_formats_blf_asc_read_back(tmp_path: Path, cfg: Config, encoder: str) -> None:
    rec = _record(tmp_path, cfg, n=50, can_formats=("blf", "asc"), encoder=encoder)
    assert rec.path is not None and rec.warnings == []
    for name in ("can.blf", "can.asc"):
        msgs = list(can.LogReader(str(rec.path / name)))
        assert [(m.arbitration_id, bytes(m.data)) for m in msgs] == [(f[2], f[3]) for f in _frames(50)]
        frames, issues = read_can_log(rec.path / name, rec.clock_offset_ns)
        assert issues == [] and len(frames) == 100


@pytest.mark.parametrize("encoder", ENCODERS)
def test_tlog_reads_with_mavlogdump_and_mavutil(tmp_path: Path, cfg: Config, encoder: str) -> None:
    rec = _record(tmp_path, cfg, encoder=encoder)
    assert rec.path is not None
    tlog = rec.path / TLOG_NAME
    out = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--format", "json", str(tlog)],
                         capture_output=True, text=True, timeout=60, check=True)
    dumped = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert len(dumped) == 300
    assert [d["meta"]["type"] for d in dumped] == ["ATTITUDE"] * 300
    assert [d["data"]["time_boot_ms"] for d in dumped] == list(range(300))
    # the stamps mavlogdump reports are our µs stamps (firmware clock + offset)
    want_s = [(f[0] + rec.clock_offset_ns) / 1e9 for f in _frames(300)[::2]]
    assert [d["meta"]["timestamp"] for d in dumped] == pytest.approx(want_s, abs=2e-6)

    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(str(tlog))
    n = 0
    while (m := conn.recv_match()) is not None:
        assert m.get_type() == "ATTITUDE" and m.time_boot_ms == n
        n += 1
    assert n == 300
    recs, issues = read_tlog(tlog, rec.clock_offset_ns)
    assert issues == [] and [r.t_ns for r in recs] == [f[0] for f in _frames(300)[::2]]


@pytest.mark.parametrize("encoder", ENCODERS)
def test_telemetry_csv_round_trips_bit_exactly(tmp_path: Path, cfg: Config, encoder: str) -> None:
    rec = _record(tmp_path, cfg, encoder=encoder)
    assert rec.path is not None
    tel, issues = read_telemetry(rec.path / TELEMETRY_NAME)
    assert issues == []
    expected_cols = []
    c = CycleRecord()
    for name in CycleRecord.__slots__:
        v = getattr(c, name)
        expected_cols += [f"{name}_{i}" for i in range(len(v))] if isinstance(v, list) else [name]
    assert tel.columns == expected_cols
    assert len(tel.rows) == 300
    for j, row in enumerate(tel.rows):
        k = 2 * j
        assert row["body_cmd_nm_0"] == 0.1 * k + 1e-17 * k      # exact float equality
        assert row["actuator_nm_5"] == -k / 3.0
        assert row["cycle"] == j and row["state"] == 2


def test_meta_has_config_snapshot_versions_dbc_hash(tmp_path: Path, cfg: Config) -> None:
    rec = _record(tmp_path, cfg, n=10)
    assert rec.path is not None
    meta, issues = read_meta(rec.path / META_NAME)
    assert issues == []
    # the config that flew: recorded with law "bs", so its control.law is "bs" whatever the file says
    assert parse_config(meta["config"]) == dataclasses.replace(cfg, control=dataclasses.replace(cfg.control,
                                                                                               law="bs"))
    assert meta["dbc"]["sha256"] == dbc_sha256(REPO / "config" / "agro.dbc")
    assert meta["law"] == "bs"
    assert meta["counts"] == {"can_rx": 10, "can_tx": 10, "mavlink": 10, "cycles": 10}
    assert meta["dropped"] == {"can": 0, "mavlink": 0, "cycles": 0}
    assert meta["versions"]["python-can"] == can.__version__
    files = (CAN_LOG_NAME, TLOG_NAME, TELEMETRY_NAME)
    assert meta["bytes"] == sum((rec.path / n).stat().st_size for n in files)


def test_config_snapshot_round_trips_a_changed_config(cfg: Config, raw_cfg: dict[str, Any]) -> None:
    raw = copy.deepcopy(raw_cfg)
    raw["control"]["bs"]["k2"] = 1234.5
    raw["motor"][3]["sign"] = -1
    raw["can"]["bus"][1]["bitrate"] = 500000
    changed = parse_config(raw)
    snap = config_snapshot(changed)
    assert snap is not None and parse_config(snap) == changed != cfg


# ---------------------------------------------------------- failure modes ---
def test_unwritable_directory_is_one_warning_and_never_raises(tmp_path: Path, cfg: Config) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    rec = FlightRecorder(blocker / "flights", cfg.log, config=cfg)
    assert rec.stopped is not None and "cannot create flight log" in rec.stopped
    assert len(rec.warnings) == 1
    for f in _frames(10):
        rec.can_frame(*f)
    rec.mavlink(0, b"\xfd" * 20)
    rec.cycle(CycleRecord())
    rec.close()
    assert len(rec.warnings) == 1


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full to simulate a full disk")
@pytest.mark.parametrize("encoder", ENCODERS)
def test_full_disk_stops_recording_with_one_warning(tmp_path: Path, cfg: Config, encoder: str) -> None:
    flight = tmp_path / "flight"
    flight.mkdir()
    (flight / CAN_LOG_NAME).symlink_to("/dev/full")     # every write to can.log: ENOSPC
    rec = FlightRecorder(flight, cfg.log, config=cfg, new_flight=False, flush_interval_s=0.001,
                         encoder=encoder)
    assert rec.stopped is None
    deadline = time.monotonic() + 20.0
    k = 0
    while rec.stopped is None and time.monotonic() < deadline:
        rec.can_frame(k, "can0", 0x2E, bytes(8), False)    # the producer never raises or blocks
        k += 1
        if k % 1000 == 0:
            time.sleep(0.002)
    assert rec.stopped is not None and "write failed" in rec.stopped and "No space" in rec.stopped
    for f in _frames(100):
        rec.can_frame(*f)
    rec.close()
    assert len(rec.warnings) == 1


@pytest.mark.parametrize("encoder", ENCODERS)
def test_size_cap_stops_recording(tmp_path: Path, cfg: Config, encoder: str) -> None:
    cap = 20_000
    rec = FlightRecorder(tmp_path, _log_cfg(max_bytes=cap), config=cfg, batch=16, encoder=encoder)
    for f in _frames(2000):
        rec.can_frame(*f)
    rec.close()
    assert rec.path is not None
    assert rec.stopped is not None and "log.max_flight_bytes = 20000" in rec.stopped
    assert len(rec.warnings) == 1
    size = (rec.path / CAN_LOG_NAME).stat().st_size
    line = len((rec.path / CAN_LOG_NAME).read_text().splitlines()[0]) + 1
    assert cap - 16 * line <= size <= cap         # never past the cap, stopped at the last whole batch
    assert size % line == 0                       # whole lines only
    meta, _ = read_meta(rec.path / META_NAME)
    assert meta["stopped"] == rec.stopped


def test_full_ring_drops_and_counts_without_blocking(tmp_path: Path, cfg: Config) -> None:
    rec = FlightRecorder(tmp_path, cfg.log, config=cfg, frame_ring=64, mavlink_ring=8, cycle_ring=16,
                         flush_interval_s=3600.0)
    for f in _frames(100):          # 200 frames into a ring of 64; the writer sleeps meanwhile
        rec.can_frame(*f)
    for k in range(20):
        rec.mavlink(k, b"\xfe\x00" + bytes(6))
        rec.cycle(CycleRecord())
    assert rec.dropped == {"can": 136, "mavlink": 12, "cycles": 4}
    rec.close()
    assert rec.counts["can_tx"] + rec.counts["can_rx"] == 64
    assert any("dropped" in w for w in rec.warnings)


def test_producers_allocate_no_tracked_objects(tmp_path: Path, cfg: Config) -> None:
    rec = FlightRecorder(tmp_path, cfg.log, config=cfg, flush_interval_s=3600.0)
    c = CycleRecord()
    data, raw = bytearray(8), bytes(40)
    rec.cycle(c)                      # first call compiles the copier (start-up, not the loop)
    rec.can_frame(0, "can0", 1, data, True)
    gc.disable()
    try:
        before = gc.get_count()[0]
        for k in range(500):
            rec.can_frame(10**12 + k, "can0", 0x2E, data, False)
            rec.mavlink(10**12 + k, raw)
            c.t_ns = 10**12 + k
            rec.cycle(c)
        after = gc.get_count()[0]
    finally:
        gc.enable()
        rec.close()
    assert after - before == 0


# -------------------------------------------------------------- rotation ---
def test_rotation_keeps_newest_and_ignores_other_dirs(tmp_path: Path, cfg: Config) -> None:
    from datetime import UTC, datetime, timedelta

    t = datetime(2026, 1, 1, tzinfo=UTC)
    made = [new_flight_dir(tmp_path, t + timedelta(seconds=i)) for i in range(5)]
    (tmp_path / "notes").mkdir()
    (tmp_path / "flight-mine").mkdir()
    rec = FlightRecorder(tmp_path, _log_cfg(keep=3), config=cfg)
    rec.close()
    assert rec.path is not None
    left = list_flights(tmp_path)
    assert left == [made[3], made[4], rec.path]
    assert (tmp_path / "notes").is_dir() and (tmp_path / "flight-mine").is_dir()
    assert rotate_flights(tmp_path, 1) == [made[3], made[4]]
    assert all(p.name.startswith(FLIGHT_PREFIX) for p in list_flights(tmp_path))


def test_flight_dirs_never_collide(tmp_path: Path) -> None:
    from datetime import UTC, datetime

    t = datetime(2026, 1, 1, tzinfo=UTC)
    a, b = new_flight_dir(tmp_path, t), new_flight_dir(tmp_path, t)
    assert a != b and a.is_dir() and b.is_dir() and list_flights(tmp_path) == [a, b]


# ------------------------------------------------------------------- tap ---
def test_recording_bus_records_send_and_recv_with_clock_time(tmp_path: Path, cfg: Config) -> None:
    chan = f"tap-{os.getpid()}-{time.monotonic_ns()}"
    inner = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel=chan, receive_own_messages=False)
    now = [1_000_000]
    rec = FlightRecorder(tmp_path, cfg.log, config=cfg, clock_now_ns=lambda: 0)
    bus = RecordingBus(inner, "can0", lambda: now[0], rec)
    try:
        bus.send(can.Message(arbitration_id=0x2E, data=b"\x01\x02\x03\x04", is_extended_id=False))
        assert peer.recv(1.0) is not None
        now[0] = 2_000_000
        peer.send(can.Message(arbitration_id=0x29, data=bytes(8), is_extended_id=False))
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 0x29
        assert bus.recv(0.0) is None
    finally:
        bus.shutdown()
        peer.shutdown()
        rec.close()
    assert rec.path is not None
    frames, issues = read_can_log(rec.path / CAN_LOG_NAME, rec.clock_offset_ns)
    assert issues == []
    assert [(f.t_ns, f.bus, f.arbitration_id, f.data, f.is_rx) for f in frames] == [
        (1_000_000, "can0", 0x2E, b"\x01\x02\x03\x04", False), (2_000_000, "can0", 0x29, bytes(8), True)]


class _BrokenBus(can.BusABC):
    """Sends fail (bus-off); recv delivers one SocketCAN bus-off error frame."""

    def __init__(self) -> None:
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False
        self.channel_info = "broken"
        self._err = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("bus-off")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._err:
            self._err = False
            return can.Message(arbitration_id=0x40, is_error_frame=True, dlc=8, data=bytes(8)), True
        return None, True


def test_tap_records_error_frames_and_failed_sends(tmp_path: Path, cfg: Config) -> None:
    from drivers.tap import CAN_ERR_TX_TIMEOUT, parse_failed_send

    rec = FlightRecorder(tmp_path, cfg.log, config=cfg, clock_now_ns=lambda: 0)
    bus = RecordingBus(_BrokenBus(), "can1", lambda: 3_000_000, rec)
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=0x0AE, data=bytes.fromhex("1122334455667788"),
                             is_extended_id=False))
    got = bus.recv(0.0)
    assert got is not None and got.is_error_frame
    bus.shutdown()
    rec.close()
    assert rec.path is not None
    text = (rec.path / CAN_LOG_NAME).read_text().splitlines()
    assert [line.split()[2:] for line in text] == [["20000001#AE00000011223344", "T"],
                                                   ["20000040#0000000000000000", "R"]]
    frames, issues = read_can_log(rec.path / CAN_LOG_NAME, rec.clock_offset_ns)
    assert issues == []
    failed, err = frames
    assert failed.is_error and not failed.is_rx and failed.arbitration_id == CAN_ERR_TX_TIMEOUT
    assert parse_failed_send(failed.data) == 0x0AE
    assert err.is_error and err.is_rx and err.arbitration_id == 0x40 and err.t_ns == 3_000_000
    assert len(list(can.LogReader(str(rec.path / CAN_LOG_NAME)))) == 2       # python-can still reads the file
