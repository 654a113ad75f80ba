"""The log writer's modules: the reader needs only the format; the ring wire format round-trips."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import flightlog, flightlog_format
from drivers.flightlog_format import MAX_CAN_DATA
from drivers.flightlog_rings import (
    COL_FLOAT,
    COL_INT,
    COL_JSON,
    MAX_MAVLINK_BYTES,
    MSG_CLOSE,
    MSG_FRAMES,
    CycleRing,
    FrameRing,
    MavRing,
    pack_cycles,
    pack_frames,
    pack_mav,
    read_message,
    segments,
    unpack_cycles,
    unpack_frames,
    unpack_mav,
    write_message,
)

REPO = Path(__file__).resolve().parent.parent
WRITER = ("drivers.flightlog", "drivers.flightlog_dirs", "drivers.flightlog_rings",
          "drivers.flightlog_encoder")


def test_the_reader_imports_the_format_and_none_of_the_writer() -> None:
    code = ("import sys, drivers.logreader; "
            "print(sorted(m for m in sys.modules if m.startswith('drivers.flightlog')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    loaded = eval(out.stdout)          # a printed list of module names
    assert loaded == ["drivers.flightlog_format"]
    assert not set(loaded) & set(WRITER)


def test_the_recorder_re_exports_the_format_names() -> None:
    for name in ("CAN_LOG_NAME", "META_NAME", "TELEMETRY_NAME", "TLOG_NAME", "FLIGHT_PREFIX",
                 "DEFAULT_DBC_PATH", "candump_line", "dbc_sha256", "list_flights"):
        assert getattr(flightlog, name) is getattr(flightlog_format, name)
    assert all(hasattr(flightlog, n) for n in flightlog.__all__)


def test_segments_cover_the_pending_records_in_ring_order() -> None:
    assert segments(6, 11, 8, 100) == [(6, 8), (0, 3)]       # wraps at the end of the ring
    assert segments(6, 11, 8, 3) == [(6, 8), (0, 1)]         # at most `limit` records
    assert segments(4, 4, 8, 100) == []


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**62), st.integers(0, 3), st.integers(0, 0x3FFFFFFF),
                          st.binary(max_size=MAX_CAN_DATA), st.booleans()), min_size=1, max_size=20))
def test_frames_unpack_is_the_inverse_of_pack(frames: list[tuple[int, int, int, bytes, bool]]) -> None:
    r = FrameRing(len(frames))
    for i, (t, bus, ident, data, rx) in enumerate(frames):
        r.t_ns[i], r.bus[i], r.ident[i], r.length[i], r.rx[i] = t, bus, ident, len(data), rx
        r.data[i * MAX_CAN_DATA:i * MAX_CAN_DATA + len(data)] = data
    m, ts, buses, ids, lens, rxs, payload = unpack_frames(pack_frames(r, 0, len(frames)))
    assert m == len(frames)
    got = [(ts[i], buses[i], ids[i], payload[i * MAX_CAN_DATA:i * MAX_CAN_DATA + lens[i]], bool(rxs[i]))
           for i in range(m)]
    assert got == frames


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2**62), st.binary(max_size=MAX_MAVLINK_BYTES)),
                min_size=1, max_size=10))
def test_mavlink_unpack_is_the_inverse_of_pack(msgs: list[tuple[int, bytes]]) -> None:
    r = MavRing(len(msgs))
    for i, (t, raw) in enumerate(msgs):
        r.t_ns[i], r.length[i] = t, len(raw)
        r.data[i * MAX_MAVLINK_BYTES:i * MAX_MAVLINK_BYTES + len(raw)] = raw
    m, ts, lens, data = unpack_mav(pack_mav(r, 0, len(msgs)))
    assert [(ts[i], data[i * MAX_MAVLINK_BYTES:i * MAX_MAVLINK_BYTES + lens[i]]) for i in range(m)] == msgs


def test_cycle_columns_are_typed_each_on_its_own() -> None:
    class Rec:
        FIELDS = ("t_ns", "x", "label")

        def __init__(self, t_ns: int, x: float, label: str) -> None:
            self.t_ns, self.x, self.label = t_ns, x, label

    r = CycleRing(4)
    recs = [Rec(10, 0.1, "a"), Rec(20, -2.5, "b,c"), Rec(30, 1e-300, "")]
    for i, rec in enumerate(recs):
        if r.copy is None:
            r.prepare(rec)
        assert r.copy is not None
        r.copy(rec, r.cols, i)
    m, cols = unpack_cycles(pack_cycles(r, 0, 3), len(r.columns))
    assert m == 3 and r.columns == ["t_ns", "x", "label"]
    assert [(tag, list(vals)) for tag, vals in cols] == [
        (COL_INT, [10, 20, 30]), (COL_FLOAT, [0.1, -2.5, 1e-300]), (COL_JSON, ["a", "b,c", ""])]


def test_messages_round_trip_through_a_pipe() -> None:
    rd, wr = os.pipe()
    write_message(wr, MSG_FRAMES, b"x" * 1000)
    write_message(wr, MSG_CLOSE, b"")
    os.close(wr)
    with os.fdopen(rd, "rb") as f:
        assert read_message(f) == (MSG_FRAMES, b"x" * 1000)
        assert read_message(f) == (MSG_CLOSE, b"")
        assert read_message(f) is None
    cut = io.BytesIO(b"\x05\x00\x00\x00\x02abc")       # the header says 5 bytes, only 3 arrived
    assert read_message(cut) is None


def test_encoder_module_runs_as_a_program() -> None:
    out = subprocess.run([sys.executable, "-m", "drivers.flightlog_encoder"], cwd=REPO, capture_output=True,
                         text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 1 and "usage: python -m drivers.flightlog_encoder encode DIR" in out.stderr
