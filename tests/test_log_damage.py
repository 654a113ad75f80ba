"""Damaged and hostile CAN logs: memory bounded, one bad line costs one frame (counted, reported)."""

from __future__ import annotations

import tracemalloc
import zlib
from pathlib import Path

import can
import pytest
from can.io import blf

from drivers.blf_reader import BoundedBLFReader, expansion_budget
from drivers.logreader import load_flight

N = 3000


def messages(n: int = N) -> list[can.Message]:
    return [can.Message(timestamp=1000 + i * 1e-3, arbitration_id=(i % 8) << 5 | 0x0C,
                        data=bytes([i % 256] * 8), channel=0, is_rx=bool(i % 3)) for i in range(n)]


def candump_lines(n: int = N) -> list[str]:
    return [f"({1000 + i * 0.001:.6f}) can0 {(i % 8) << 5 | 0x0C:03X}#{i % 256:02X}00000000000000 R"
            for i in range(n)]


def write_lines(p: Path, lines: list[str]) -> Path:
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def dropped(p: Path) -> tuple[int, list[str]]:
    log = load_flight(p)
    return N - len(log.frames), [str(i) for i in log.issues]


@pytest.mark.parametrize("bad", [
    {1500: "\x01\x02\x7f garbage \x00 line"},
    {1500: "(nan) can0 00C#00 R"},
    {1500: "(9999999999.000000) can0 00C#00 R"},
    {1500: "(9999999999.000000) can0 00C#00 R", 1501: "(9999999999.000100) can0 00C#00 R"},
    {1500: "(1.000000) can0 00C#00 R", 1501: "(1.000100) can0 00C#00 R"},
    {0: "(9999999999.000000) can0 00C#00 R", 1: "(9999999999.000000) can0 00C#00 R"},
], ids=["binary", "nan", "one-late", "two-late", "two-early", "two-late-first"])
def test_each_bad_candump_line_costs_one_frame(tmp_path: Path, bad: dict[int, str]) -> None:
    lines = candump_lines()
    for i, text in bad.items():
        lines[i] = text
    n_dropped, issues = dropped(write_lines(tmp_path / "x.log", lines))
    assert n_dropped == len(bad)                         # two late stamps dropped 1440 frames before
    for i in bad:
        assert any(f"line {i + 1}:" in t for t in issues), (i, issues)


def test_jitter_within_the_tolerance_is_kept(tmp_path: Path) -> None:
    lines = candump_lines()
    lines[1000], lines[1001] = lines[1001], lines[1000]   # 1 ms apart: within ORDER_TOLERANCE_NS
    assert dropped(write_lines(tmp_path / "x.log", lines))[0] == 0


def _csv(tmp_path: Path) -> Path:
    p = tmp_path / "x.csv"
    w = can.CSVWriter(str(p))
    for m in messages():
        w.on_message_received(m)
    w.stop()
    return p


def test_python_can_csv_reads_as_python_can_does(tmp_path: Path) -> None:
    p = _csv(tmp_path)
    ref = list(can.CSVReader(str(p)))
    got = load_flight(p).frames
    assert len(got) == len(ref) == N
    for r, g in zip(ref, got, strict=True):
        assert (g.t_ns, g.arbitration_id, g.data, g.is_remote) == (
            round(r.timestamp * 1e6) * 1000, r.arbitration_id, bytes(r.data), r.is_remote_frame)


@pytest.mark.parametrize("edit", ["garbage", "nan"])
def test_one_bad_csv_line_costs_one_frame(tmp_path: Path, edit: str) -> None:
    p = _csv(tmp_path)
    lines = p.read_text(encoding="utf-8").split("\n")
    if edit == "garbage":
        lines[1500] = "\x01garbage"
    else:
        lines[1500] = "nan" + lines[1500][lines[1500].index(","):]
    p.write_text("\n".join(lines), encoding="utf-8")
    n_dropped, issues = dropped(p)
    assert n_dropped == 1 and any("line 1501" in t for t in issues)   # half the file before


def _blf(tmp_path: Path, n: int = N, name: str = "x.blf") -> Path:
    p = tmp_path / name
    with can.BLFWriter(str(p), max_container_size=16 * 1024) as w:
        for m in messages(n):
            w.on_message_received(m)
    return p


def test_blf_reads_as_python_can_does(tmp_path: Path) -> None:
    p = _blf(tmp_path)
    ref = list(can.BLFReader(str(p)))
    got = list(BoundedBLFReader(p))
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in got] == \
        [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in ref]


def test_a_damaged_container_header_costs_that_container(tmp_path: Path) -> None:
    p = _blf(tmp_path)
    raw = bytearray(p.read_bytes())
    starts = [i for i in range(len(raw)) if raw[i:i + 4] == b"LOBJ"]
    assert len(starts) > 4                         # containers (their headers are not compressed)
    raw[starts[2]] ^= 0x01                         # one flipped bit in the third container's signature
    p.write_bytes(bytes(raw))
    per_container = N / len(starts)
    log = load_flight(p)
    lost = N - len(log.frames)
    assert 0 < lost <= 2 * per_container           # python-can raised here and lost the rest
    assert any("damaged BLF" in str(i) for i in log.issues)


def _bomb(tmp_path: Path, containers: int) -> Path:
    p = _blf(tmp_path, 10, "head.blf")
    head_size = blf.FILE_HEADER_STRUCT.unpack_from(p.read_bytes())[1]
    head = p.read_bytes()[:head_size]
    body = blf.LOG_CONTAINER_STRUCT.pack(blf.ZLIB_DEFLATE, 64 << 20) + zlib.compress(b"\0" * (64 << 20), 9)
    size = blf.OBJ_HEADER_BASE_STRUCT.size + len(body)
    obj = blf.OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", 16, 1, size, blf.LOG_CONTAINER) + body + b"\0" * (size % 4)
    out = tmp_path / "bomb.blf"
    out.write_bytes(head + obj * containers)
    return out


def test_a_blf_zip_bomb_is_capped(tmp_path: Path) -> None:
    p = _bomb(tmp_path, 16)                        # ~1 MB on disk, 1 GB inflated
    assert p.stat().st_size < 1.2e6
    tracemalloc.start()
    try:
        log = load_flight(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 * expansion_budget(p.stat().st_size)         # 2.2 GB before
    assert any("expands beyond" in str(i) for i in log.issues)
