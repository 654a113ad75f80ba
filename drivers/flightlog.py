"""Flight recorder: every CAN frame, the MAVLink stream and the loop telemetry, per flight.

One flight = one directory (``<log.dir>/flight-YYYYmmddTHHMMSS_ffffffZ/``) holding

``can.log``
    every CAN frame sent and received, in the SocketCAN candump log format that
    ``candump -l`` writes and python-can reads/writes (:class:`can.io.CanutilsLogReader`)::

        (1765731300.001000) can0 02E#0000803F R

    time stamp = firmware clock + ``clock_offset_ns`` (seconds, 6 decimals), the bus
    name as channel, 3/8 hex digit id, payload in hex, ``R`` received / ``T`` sent.
    Optionally also ``can.blf`` / ``can.asc`` (python-can's writers) via ``can_formats``.
``mavlink.tlog``
    the raw MAVLink stream as received, in the standard telemetry-log layout that
    pymavlink's ``mavlogdump.py`` and QGroundControl read: per message an 8-byte
    big-endian time stamp in µs (firmware clock + ``clock_offset_ns``) followed by the
    message bytes exactly as they came off the link.
``telemetry.csv``
    one row per control cycle, one column per field of the loop's ``CycleRecord``
    (list fields flattened to ``name_0``, ``name_1``...), floats written with
    ``repr`` so that they read back bit-exactly.
``meta.json``
    format version, flight id, config snapshot (a TOML-shaped dict that
    :func:`firmware_py.config.parse_config` accepts), software versions, the SHA-256
    of ``config/agro.dbc``, the control law, ``clock_offset_ns``, and at close the
    counts, drops, size and why recording stopped (if it did).

Real-time contract: :meth:`FlightRecorder.can_frame`, :meth:`~FlightRecorder.mavlink`
and :meth:`~FlightRecorder.cycle` copy into preallocated rings (fixed-size arrays and
one ``bytearray``; no container is allocated, nothing blocks, nothing raises; ≈0.3 µs a
frame). A shipping thread, blocked most of the time, copies the pending ring slices every
``flush_interval_s`` into a pipe to an *encoder process* (``python -m drivers.flightlog
encode``, SCHED_OTHER, nice 10) that formats and writes the files. Formatting in a thread
of the firmware process would cost ~25 µs of GIL time per cycle, and a thread preempted
while it holds the GIL stalls the loop for milliseconds (measured: p99.9 wake-up error 1–3 ms
with a formatting thread vs µs without). ``encoder="thread"`` keeps everything in-process
(small batches with sleeps in between) where a second process is unwanted.

Failure handling: a full ring drops the record and counts it (``meta.json`` ``dropped``). A
failure to create or write the flight (full disk, unwritable directory, the encoder dying)
logs ONE warning and stops recording; the loop never notices. The flight stops recording
(one warning) at ``log.max_flight_bytes`` (whole records only, never past the cap); at
most ``log.keep_flights`` flight directories are kept (oldest deleted first).
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import hashlib
import json
import logging
import os
import platform
import re
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from array import array
from collections.abc import Callable, Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from drivers.canid import CAN_ERR_FLAG, CAN_ERR_MASK, STANDARD_ID_MAX
from drivers.mavframe import MAVLINK_MAX_FRAME_BYTES
from drivers.specs import LogConfig, RecordedConfig

LOG = logging.getLogger("agro.flightlog")

FORMAT_NAME = "agro-flight"
FORMAT_VERSION = 1
CAN_LOG_NAME = "can.log"
TLOG_NAME = "mavlink.tlog"
TELEMETRY_NAME = "telemetry.csv"
META_NAME = "meta.json"
CAN_EXTRA_FORMATS = ("blf", "asc")
FLIGHT_PREFIX = "flight-"
FLIGHT_RE = re.compile(r"^flight-\d{8}T\d{6}_\d{6}Z(-\d+)?$")
DEFAULT_DBC_PATH = Path(__file__).resolve().parent.parent / "config" / "agro.dbc"

TLOG_STAMP = struct.Struct(">Q")          # µs since the epoch, big-endian (pymavlink tlog layout)
MAX_CAN_DATA = 64                          # CAN FD payload; classic frames use 8
MAX_MAVLINK_BYTES = MAVLINK_MAX_FRAME_BYTES   # MAVLink2 maximum frame incl. signature


# ------------------------------------------------------------- pure helpers ---
def dbc_sha256(path: str | Path = DEFAULT_DBC_PATH) -> str | None:
    """SHA-256 (hex) of a DBC file, or None when it cannot be read."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def candump_line(wall_us: int, channel: str, arbitration_id: int, data: bytes | bytearray,
                 is_rx: bool) -> str:
    """One line of a candump ``.log`` file, byte-identical to python-can's CanutilsLogWriter.

    ``(SSSSSSSSSS.UUUUUU) CHANNEL III#DDDD.. R|T`` with a 3-digit id for 11-bit frames and
    8 digits for 29-bit ones (the same rule python-can applies via ``is_extended_id``;
    here an id above 0x7FF is extended). Frames longer than 8 bytes are written as CAN FD
    (``III##0DD..``), as python-can does with flags 0. An error frame is an id with
    ``CAN_ERR_FLAG`` (0x20000000) and is written like candump does, ``2000xxxx#DD..``.
    """
    ident = f"{arbitration_id:03X}" if arbitration_id <= STANDARD_ID_MAX else f"{arbitration_id:08X}"
    sep = "##0" if len(data) > 8 else "#"
    return (f"({wall_us // 1_000_000}.{wall_us % 1_000_000:06d}) {channel} {ident}{sep}"
            f"{data.hex().upper()} {'R' if is_rx else 'T'}\n")


def software_versions() -> dict[str, str]:
    """Versions of everything that shapes the numerics or the file formats."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("agro-firmware", "python-can", "cantools", "pymavlink", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "absent"
    return out


def new_flight_dir(root: str | Path, now_utc: datetime | None = None) -> Path:
    """Create and return a fresh flight directory under ``root`` (names sort chronologically)."""
    stamp = (now_utc or datetime.now(UTC)).strftime("%Y%m%dT%H%M%S_%fZ")
    base = Path(root) / f"{FLIGHT_PREFIX}{stamp}"
    Path(root).mkdir(parents=True, exist_ok=True)
    path, n = base, 0
    while True:
        try:
            path.mkdir()
            return path
        except FileExistsError:
            n += 1
            path = base.with_name(f"{base.name}-{n}")


def list_flights(root: str | Path) -> list[Path]:
    """Flight directories under ``root``, oldest first (by name = start time)."""
    try:
        entries = list(Path(root).iterdir())
    except OSError:
        return []
    return sorted((p for p in entries if p.is_dir() and FLIGHT_RE.match(p.name)), key=lambda p: p.name)


def rotate_flights(root: str | Path, keep: int, protect: Path | None = None) -> list[Path]:
    """Delete the oldest flight directories so at most ``keep`` remain; return what was deleted.

    Only directories named like a flight (``flight-YYYYmmddTHHMMSS_ffffffZ``) are touched;
    ``protect`` (the flight being recorded) is never deleted.
    """
    flights = [p for p in list_flights(root) if protect is None or p.resolve() != protect.resolve()]
    excess = len(flights) + (1 if protect is not None else 0) - keep
    deleted: list[Path] = []
    for p in flights[:max(excess, 0)]:
        shutil.rmtree(p, ignore_errors=True)
        deleted.append(p)
    return deleted


# ------------------------------------------------------------------ rings ---
class _FrameRing:
    """Single-producer single-consumer ring of CAN frames in preallocated arrays."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.t_ns = array("q", bytes(8 * n))
        self.bus = array("H", bytes(2 * n))
        self.ident = array("I", bytes(4 * n))
        self.length = array("B", bytes(n))
        self.rx = array("B", bytes(n))
        self.data = bytearray(MAX_CAN_DATA * n)
        self.head = 0      # written so far (producer only)
        self.tail = 0      # consumed so far (consumer only)
        self.dropped = 0


class _MavRing:
    def __init__(self, n: int) -> None:
        self.n = n
        self.t_ns = array("q", bytes(8 * n))
        self.length = array("H", bytes(2 * n))
        self.data = bytearray(MAX_MAVLINK_BYTES * n)
        self.head = 0
        self.tail = 0
        self.dropped = 0


class _CycleRing:
    """Ring of cycle records: one preallocated list per flattened column."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.columns: list[str] = []
        self.enums: list[dict[str, str] | None] = []
        self.cols: list[list[Any]] = []
        self.copy: Callable[[Any, list[list[Any]], int], None] | None = None
        self.head = 0
        self.tail = 0
        self.dropped = 0

    def prepare(self, rec: Any) -> None:
        """Derive the columns from a record and compile a copier (once, at the first cycle)."""
        spec = cycle_columns(rec)
        self.columns = [name for name, _, _ in spec]
        self.enums = []
        for _, attr, idx in spec:
            v = getattr(rec, attr) if idx is None else getattr(rec, attr)[idx]
            self.enums.append({str(int(m.value)): m.name for m in type(v)}
                              if isinstance(v, enum.IntEnum) else None)
        self.cols = [[0] * self.n for _ in spec]
        lines = ["def _copy(rec, cols, i):"]
        for j, (_, attr, idx) in enumerate(spec):
            lines.append(f"    cols[{j}][i] = rec.{attr}" + (f"[{idx}]" if idx is not None else ""))
        if not spec:
            lines.append("    pass")
        ns: dict[str, Any] = {}
        exec("\n".join(lines), ns)  # a straight-line copier: no loop, no getattr by name
        self.copy = ns["_copy"]


def _record_fields(rec: Any) -> list[str]:
    if dataclasses.is_dataclass(rec):
        return [f.name for f in dataclasses.fields(rec)]
    fields = getattr(type(rec), "FIELDS", None)
    if isinstance(fields, tuple | list) and all(isinstance(f, str) for f in fields):
        return list(fields)
    names: list[str] = []
    for klass in type(rec).__mro__:
        slots = klass.__dict__.get("__slots__", ())
        names.extend([slots] if isinstance(slots, str) else list(slots))
    if not names:
        names = [k for k in vars(rec) if not k.startswith("_")]
    return [n for n in names if not n.startswith("_") and n != "__weakref__"]


def cycle_columns(rec: Any) -> list[tuple[str, str, int | None]]:
    """(column name, attribute, index or None) for every scalar in a cycle record.

    Scalars (int, float, bool, str, enum) are one column; fixed-length lists/tuples of
    scalars become ``name_0``, ``name_1``, ...; anything else is skipped.
    """
    spec: list[tuple[str, str, int | None]] = []
    for name in _record_fields(rec):
        try:
            value = getattr(rec, name)
        except AttributeError:
            continue
        if isinstance(value, bool | int | float | str | enum.Enum):
            spec.append((name, name, None))
        elif isinstance(value, list | tuple | array) and all(
                isinstance(v, bool | int | float | str | enum.Enum) for v in value):
            spec.extend((f"{name}_{i}", name, i) for i in range(len(value)))
    return spec


def _csv_value(v: Any) -> str:
    if isinstance(v, enum.Enum):
        return str(v.name)
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, int | float):
        return repr(v)
    if v is None:
        return ""
    s = str(v)
    return '"' + s.replace('"', '""') + '"' if any(ch in s for ch in ',"\n') else s


# --------------------------------------------------------- wire messages ---
# The recorder ships ring contents as binary messages to the encoder (a child process by
# default, or a thread): header <payload bytes u32, kind u8>, then the payload.
MSG_HEADER = struct.Struct("<IB")
MSG_SCHEMA, MSG_FRAMES, MSG_MAV, MSG_CYCLES, MSG_CLOSE = 1, 2, 3, 4, 9
_COUNT = struct.Struct("<I")
_COL_FLOAT, _COL_INT, _COL_JSON = b"d", b"q", b"j"


def _segments(tail: int, head: int, n: int, limit: int) -> list[tuple[int, int]]:
    """Slot ranges [a, b) covering records tail..min(head, tail+limit) of a ring of n slots."""
    end = min(head, tail + limit)
    out = []
    k = tail
    while k < end:
        a = k % n
        b = min(n, a + (end - k))
        out.append((a, b))
        k += b - a
    return out


def _pack_frames(r: _FrameRing, a: int, b: int) -> bytes:
    m = b - a
    return b"".join((_COUNT.pack(m), r.t_ns[a:b].tobytes(), r.bus[a:b].tobytes(), r.ident[a:b].tobytes(),
                     r.length[a:b].tobytes(), r.rx[a:b].tobytes(),
                     bytes(r.data[a * MAX_CAN_DATA:b * MAX_CAN_DATA])))


def _pack_mav(r: _MavRing, a: int, b: int) -> bytes:
    m = b - a
    return b"".join((_COUNT.pack(m), r.t_ns[a:b].tobytes(), r.length[a:b].tobytes(),
                     bytes(r.data[a * MAX_MAVLINK_BYTES:b * MAX_MAVLINK_BYTES])))


def _pack_cycles(r: _CycleRing, a: int, b: int) -> bytes:
    parts = [_COUNT.pack(b - a)]
    for col in r.cols:
        vals = col[a:b]
        for tag, code in ((_COL_FLOAT, "d"), (_COL_INT, "q")):
            try:
                if code == "d" and not all(type(v) is float for v in vals):
                    continue
                raw = array(code, vals).tobytes()
            except (TypeError, OverflowError):
                continue
            parts += [tag, raw]
            break
        else:
            plain = [v if isinstance(v, int | float | str | None) else str(v) for v in vals]
            text = json.dumps(plain).encode()
            parts += [_COL_JSON, _COUNT.pack(len(text)), text]
    return b"".join(parts)


# ------------------------------------------------------------- file sink ---
class _CapReachedError(Exception):
    """Internal: the size cap stopped recording."""


class _Sink:
    """Decodes shipped messages and writes the flight files (in the encoder process or thread).

    Raises OSError (disk full, I/O error) or :class:`_CapReachedError` (``max_bytes``); the
    caller turns either into one warning and stops.
    """

    def __init__(self, path: Path, max_bytes: int, clock_offset_ns: int, formats: Iterable[str] = ()) -> None:
        self.path = path
        self.max_bytes = max_bytes
        self.off = clock_offset_ns
        self.bytes_written = 0
        self.counts = {"can_rx": 0, "can_tx": 0, "mavlink": 0, "cycles": 0}
        self.first_t_ns: int | None = None
        self.last_t_ns: int | None = None
        self.buses: list[str] = []
        self.columns: list[str] = []
        self.enums: list[dict[str, str] | None] = []
        self._header_done = False
        self._can = open(path / CAN_LOG_NAME, "w", encoding="ascii", buffering=1 << 16)  # noqa: SIM115
        self._tlog = open(path / TLOG_NAME, "wb", buffering=1 << 16)  # noqa: SIM115
        self._csv = open(path / TELEMETRY_NAME, "w", encoding="utf-8", buffering=1 << 16)  # noqa: SIM115
        self._extra: list[Any] = []
        if formats:
            import can

            for fmt in formats:
                self._extra.append(can.Logger(path / f"can.{fmt}"))

    def _emit(self, f: IO[Any], records: list[Any], joiner: str | bytes) -> None:
        """Write whole records, but none that would take the flight past ``max_bytes``."""
        size = sum(len(r) for r in records)
        if self.bytes_written + size <= self.max_bytes:
            f.write(joiner.join(records))
            self.bytes_written += size
            return
        room = self.max_bytes - self.bytes_written
        k = 0
        while k < len(records) and len(records[k]) <= room:
            room -= len(records[k])
            k += 1
        chunk = joiner.join(records[:k])
        f.write(chunk)
        self.bytes_written += len(chunk)
        raise _CapReachedError(f"reached log.max_flight_bytes = {self.max_bytes} "
                               f"({self.bytes_written} bytes written); recording stopped")

    def _stamp(self, lo: int, hi: int) -> None:
        if self.first_t_ns is None or lo < self.first_t_ns:
            self.first_t_ns = lo
        if self.last_t_ns is None or hi > self.last_t_ns:
            self.last_t_ns = hi

    def handle(self, kind: int, p: bytes) -> None:
        if kind == MSG_SCHEMA:
            s = json.loads(p)
            self.buses = list(s["buses"])
            if s.get("columns") is not None:
                self.columns = list(s["columns"])
                self.enums = list(s["enums"])
        elif kind == MSG_FRAMES:
            self._frames(p)
        elif kind == MSG_MAV:
            self._mav(p)
        elif kind == MSG_CYCLES:
            self._cycles(p)

    def _frames(self, p: bytes) -> None:
        (m,) = _COUNT.unpack_from(p)
        o = _COUNT.size
        ts = array("q", p[o:o + 8 * m])
        o += 8 * m
        bus = array("H", p[o:o + 2 * m])
        o += 2 * m
        ids = array("I", p[o:o + 4 * m])
        o += 4 * m
        lens = p[o:o + m]
        o += m
        rxs = p[o:o + m]
        o += m
        data = p[o:]
        off = self.off
        names = self.buses
        parts = []
        n_rx = 0
        for i in range(m):
            payload = data[i * MAX_CAN_DATA:i * MAX_CAN_DATA + lens[i]]
            wall_us = (ts[i] + off) // 1000
            rx = rxs[i]
            ident = ids[i]
            name = names[bus[i]]
            if ident <= STANDARD_ID_MAX and len(payload) <= 8:   # the common case, inlined
                parts.append(f"({wall_us // 1_000_000}.{wall_us % 1_000_000:06d}) {name} "
                             f"{ident:03X}#{payload.hex().upper()} {'R' if rx else 'T'}\n")
            else:
                parts.append(candump_line(wall_us, name, ident, payload, bool(rx)))
            for w in self._extra:
                w.on_message_received(_message(wall_us, name, ident, payload, bool(rx)))
            n_rx += rx
        self._emit(self._can, parts, "")
        self.counts["can_rx"] += n_rx
        self.counts["can_tx"] += m - n_rx
        if m:
            self._stamp(min(ts), max(ts))

    def _mav(self, p: bytes) -> None:
        (m,) = _COUNT.unpack_from(p)
        o = _COUNT.size
        ts = array("q", p[o:o + 8 * m])
        o += 8 * m
        lens = array("H", p[o:o + 2 * m])
        o += 2 * m
        data = p[o:]
        off = self.off
        pack = TLOG_STAMP.pack
        recs = [pack((ts[i] + off) // 1000) + data[i * MAX_MAVLINK_BYTES:i * MAX_MAVLINK_BYTES + lens[i]]
                for i in range(m)]
        self._emit(self._tlog, recs, b"")
        self.counts["mavlink"] += m
        if m:
            self._stamp(min(ts), max(ts))

    def _cycles(self, p: bytes) -> None:
        if not self.columns:
            raise ValueError("cycle records arrived before their column schema")
        (m,) = _COUNT.unpack_from(p)
        o = _COUNT.size
        cols: list[list[str]] = []
        for j in range(len(self.columns)):
            tag = p[o:o + 1]
            o += 1
            if tag == _COL_JSON:
                (ln,) = _COUNT.unpack_from(p, o)
                o += _COUNT.size
                cols.append([_csv_value(v) for v in json.loads(p[o:o + ln])])
                o += ln
                continue
            vals = array(tag.decode(), p[o:o + 8 * m])
            o += 8 * m
            names = self.enums[j] if j < len(self.enums) else None
            if tag == _COL_FLOAT:
                cols.append([repr(v) for v in vals])       # shortest repr: reads back bit-exactly
            elif names:
                cols.append([names.get(str(v), str(v)) for v in vals])
            else:
                cols.append([str(v) for v in vals])
        if not self._header_done:
            self._emit(self._csv, [",".join(self.columns) + "\n"], "")
            self._header_done = True
        self._emit(self._csv, [",".join(row) + "\n" for row in zip(*cols, strict=True)], "")
        self.counts["cycles"] += m

    def flush(self) -> None:
        for f in (self._can, self._tlog, self._csv):
            f.flush()

    def close(self) -> None:
        """Close everything; the first error is raised after all files were tried."""
        first: BaseException | None = None
        for f in (self._can, self._tlog, self._csv):
            try:
                f.close()
            except OSError as exc:
                first = first or exc
        for w in self._extra:
            try:
                w.stop()
            except (OSError, ValueError) as exc:
                first = first or exc
        self._extra = []
        if first is not None:
            raise first

    def status(self, stopped: str | None = None) -> dict[str, Any]:
        return {"counts": dict(self.counts), "bytes": self.bytes_written, "first_t_ns": self.first_t_ns,
                "last_t_ns": self.last_t_ns, "stopped": stopped}


def _read_exact(f: Any, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def encoder_main(argv: list[str]) -> int:
    """The encoder process: ``python -m drivers.flightlog encode DIR MAX_BYTES OFFSET_NS [FORMAT...]``.

    Reads messages on stdin, writes the flight files, and prints one JSON status line on
    stdout when it stops (CLOSE, end of input, a write error or the size cap).
    """
    # The parent decides when the flight ends (CLOSE, or end of input when it dies): a Ctrl-C
    # or a service stop sent to the whole process group must not cut the log short.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with contextlib.suppress(OSError, AttributeError, ValueError):     # never real time, lowest priority
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(10)
    path, max_bytes, off = Path(argv[0]), int(argv[1]), int(argv[2])
    stopped: str | None = None
    sink: _Sink | None = None
    src = sys.stdin.buffer
    try:
        sink = _Sink(path, max_bytes, off, argv[3:])
        while True:
            head = _read_exact(src, MSG_HEADER.size)
            if head is None:
                break
            ln, kind = MSG_HEADER.unpack(head)
            payload = _read_exact(src, ln) if ln else b""
            if payload is None or kind == MSG_CLOSE:
                break
            sink.handle(kind, payload)
            if kind != MSG_SCHEMA:
                sink.flush()
    except _CapReachedError as exc:
        stopped = f"flight log {path}: {exc}"
    except (OSError, ValueError, struct.error) as exc:
        stopped = f"flight log {path}: write failed, recording stopped: {exc}"
    except Exception as exc:  # a bug here must still end in a status line, not a silent death
        stopped = f"flight log {path}: encoder error, recording stopped: {type(exc).__name__}: {exc}"
    if sink is not None:
        try:
            sink.close()
        except OSError as exc:
            stopped = stopped or f"flight log {path}: write failed, recording stopped: {exc}"
        status = sink.status(stopped)
    else:
        status = {"counts": None, "bytes": 0, "first_t_ns": None, "last_t_ns": None, "stopped": stopped}
    sys.stdout.write(json.dumps(status) + "\n")
    sys.stdout.flush()
    return 0 if stopped is None else 1


# --------------------------------------------------------------- recorder ---
class FlightRecorder:
    """Records one flight; implements the firmware's Recorder protocol (see module doc).

    ``directory`` is the flight root (``cfg.log.dir``): a new ``flight-...`` directory is
    created in it and old flights are rotated away, unless ``new_flight=False``, in which
    case ``directory`` itself is the flight directory. ``clock_now_ns`` is the firmware
    clock (default CLOCK_MONOTONIC); it fixes ``clock_offset_ns`` so that file time
    stamps are wall-clock time while the firmware times are recovered exactly.

    ``encoder="process"`` (default): formatting and file I/O run in a child process
    (``python -m drivers.flightlog encode …``); the recorder's own shipping thread only
    copies ring slices into a pipe every ``flush_interval_s``, so it holds the GIL for a
    few µs per flush instead of ~25 µs of formatting per cycle — a thread that formats can
    be preempted by other processes *while holding the GIL* and stall the loop thread for
    milliseconds. ``encoder="thread"`` formats in the shipping thread itself (no extra
    process), ``batch`` records per ring at a time, sleeping ``yield_s`` between batches.
    """

    def __init__(self, directory: str | Path, log_cfg: LogConfig, *, config: RecordedConfig | None = None,
                 law: str | None = None, clock_now_ns: Callable[[], int] | None = None,
                 new_flight: bool = True, can_formats: Iterable[str] = (),
                 frame_ring: int = 32768, mavlink_ring: int = 8192, cycle_ring: int | None = None,
                 flush_interval_s: float = 0.02, encoder: str = "process", batch: int = 16,
                 yield_s: float = 50e-6, dbc_path: str | Path = DEFAULT_DBC_PATH,
                 config_raw: Mapping[str, Any] | None = None,
                 extra_meta: Mapping[str, Any] | None = None) -> None:
        if encoder not in ("process", "thread"):
            raise ValueError(f"encoder: expected 'process' or 'thread', found {encoder!r}")
        formats = tuple(can_formats)
        for fmt in formats:
            if fmt not in CAN_EXTRA_FORMATS:
                raise ValueError(f"can_formats: expected one of {', '.join(CAN_EXTRA_FORMATS)}, "
                                 f"found {fmt!r}")
        self.log_cfg = log_cfg
        self.max_bytes = log_cfg.max_flight_bytes
        self.encoder = encoder
        self.path: Path | None = None
        self.warnings: list[str] = []
        self.stopped: str | None = None      # why recording stopped early (None = still recording / ok)
        self.bytes_written = 0
        self.counts = {"can_rx": 0, "can_tx": 0, "mavlink": 0, "cycles": 0}
        self._frames = _FrameRing(frame_ring)
        self._mav = _MavRing(mavlink_ring)
        self._cycles = _CycleRing(cycle_ring or (config.loop.telemetry_ring if config else 8192))
        self._bus_index: dict[str, int] = {}
        self._bus_names: list[str] = []
        self._schema_sent: tuple[int, int] = (-1, -2)
        self._batch = max(1, batch)
        self._yield_s = yield_s
        self._flush_interval_s = flush_interval_s
        self._enabled = False
        self._closed = False
        self._stop = threading.Event()
        self._lock = threading.Lock()        # serialises shipping (thread vs close)
        self._proc: subprocess.Popen[bytes] | None = None
        self._sink: _Sink | None = None
        self._first_t_ns: int | None = None
        self._last_t_ns: int | None = None
        self._meta_broken = False
        now = clock_now_ns or time.monotonic_ns
        # Multiple of 1 µs so that µs file stamps map back to the firmware clock exactly.
        self.clock_offset_ns = (time.time_ns() - now()) // 1000 * 1000
        self._meta: dict[str, Any] = {
            "format": FORMAT_NAME, "format_version": FORMAT_VERSION,
            "created_utc": datetime.now(UTC).isoformat(timespec="microseconds"),
            "clock_offset_ns": self.clock_offset_ns,
            "versions": software_versions(),
            "dbc": {"path": str(dbc_path), "sha256": dbc_sha256(dbc_path)},
            "law": law if law is not None else (config.control.law if config else None),
            "config_source": config.source if config else None,
            "config": (dict(config_raw) if config_raw is not None
                       else config.snapshot() if config is not None else None),
            "files": {"can": [CAN_LOG_NAME] + [f"can.{f}" for f in formats], "mavlink": TLOG_NAME,
                      "telemetry": TELEMETRY_NAME},
            "log": dataclasses.asdict(log_cfg),
            "encoder": encoder,
            **dict(extra_meta or {}),
        }
        try:
            if new_flight:
                self.path = new_flight_dir(directory)
                for old in rotate_flights(directory, log_cfg.keep_flights, protect=self.path):
                    LOG.info("flight log rotation: deleted %s", old)
            else:
                self.path = Path(directory)
                self.path.mkdir(parents=True, exist_ok=True)
            self._meta["flight_id"] = self.path.name
            self._write_meta()
            if encoder == "thread":
                self._sink = _Sink(self.path, self.max_bytes, self.clock_offset_ns, formats)
            else:
                self._proc = _spawn_encoder(self.path.resolve(), self.max_bytes, self.clock_offset_ns,
                                            formats)
        except (OSError, ValueError) as exc:
            self._fail(f"cannot create flight log in {directory}: {exc}")
            return
        self._enabled = True
        self._thread = threading.Thread(target=self._run, name="agro-flightlog", daemon=True)
        self._thread.start()

    # ------------------------------------------------- real-time producers ---
    def can_frame(self, t_ns: int, bus: str, arbitration_id: int, data: bytes, is_rx: bool) -> None:
        """Enqueue one CAN frame (copies ``data``); drops and counts when the ring is full."""
        if not self._enabled:
            return
        r = self._frames
        h = r.head
        if h - r.tail >= r.n:
            r.dropped += 1
            return
        i = h % r.n
        b = self._bus_index.get(bus)
        if b is None:
            b = self._bus_index[bus] = len(self._bus_names)
            self._bus_names.append(bus)
        n = len(data)
        if n > MAX_CAN_DATA:
            n = MAX_CAN_DATA
        r.t_ns[i] = t_ns
        r.bus[i] = b
        r.ident[i] = arbitration_id
        r.length[i] = n
        r.rx[i] = is_rx
        o = i * MAX_CAN_DATA
        r.data[o:o + n] = data[:n] if n < len(data) else data
        r.head = h + 1

    def mavlink(self, t_ns: int, raw: bytes) -> None:
        """Enqueue one raw MAVLink message as received (copied)."""
        if not self._enabled:
            return
        r = self._mav
        h = r.head
        n = len(raw)
        if h - r.tail >= r.n or n > MAX_MAVLINK_BYTES:
            r.dropped += 1
            return
        i = h % r.n
        r.t_ns[i] = t_ns
        r.length[i] = n
        o = i * MAX_MAVLINK_BYTES
        r.data[o:o + n] = raw
        r.head = h + 1

    def cycle(self, rec: Any) -> None:
        """Enqueue one cycle record (its fields are copied; ``rec`` may be reused by the loop)."""
        if not self._enabled:
            return
        r = self._cycles
        if r.copy is None:
            r.prepare(rec)
        h = r.head
        if h - r.tail >= r.n:
            r.dropped += 1
            return
        r.copy(rec, r.cols, h % r.n)  # type: ignore[misc]
        r.head = h + 1

    # --------------------------------------------------------- lifecycle ---
    def close(self) -> None:
        """Stop the shipper, write what is queued, stop the encoder, finish ``meta.json``. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._enabled:
            self._stop.set()
            self._thread.join(timeout=10.0)
            self._ship_all(final=True)
        self._enabled = False
        self._finish_encoder()
        drops = self.dropped
        if any(drops.values()) and self.stopped is None:
            self._warn(f"flight log {self.path}: ring full, dropped {drops}")
        if self.path is not None and not self._meta_broken:
            self._meta.update({
                "closed_utc": datetime.now(UTC).isoformat(timespec="microseconds"),
                "counts": dict(self.counts), "dropped": drops, "bytes": self.bytes_written,
                "stopped": self.stopped, "buses": list(self._bus_names),
                "first_t_ns": self._first_t_ns, "last_t_ns": self._last_t_ns,
                "telemetry_columns": list(self._cycles.columns),
            })
            with contextlib.suppress(OSError, ValueError):
                self._write_meta()

    def __enter__(self) -> FlightRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def dropped(self) -> dict[str, int]:
        return {"can": self._frames.dropped, "mavlink": self._mav.dropped, "cycles": self._cycles.dropped}

    # ------------------------------------------------------ shipping thread ---
    def _run(self) -> None:
        while not self._stop.wait(self._flush_interval_s):
            if not self._ship_all():
                return

    def _messages(self, limit: int) -> list[tuple[int, bytes]]:
        """Pending ring contents (at most ``limit`` records per ring) as wire messages; advances tails."""
        out: list[tuple[int, bytes]] = []
        fr, mv, cyc = self._frames, self._mav, self._cycles
        # Heads first: a producer registers a new bus name / the columns *before* it publishes
        # the record that uses them, so the schema read below covers every record up to here.
        fr_head, mv_head, cyc_head = fr.head, mv.head, cyc.head
        ready = cyc.copy is not None          # set last by prepare(): columns and enums are complete
        schema = (len(self._bus_names), len(cyc.columns) if ready else -1)
        if schema != self._schema_sent:
            body = {"buses": list(self._bus_names),
                    "columns": list(cyc.columns) if ready else None,
                    "enums": list(cyc.enums) if ready else []}
            out.append((MSG_SCHEMA, json.dumps(body).encode()))
            self._schema_sent = schema
        for a, b in _segments(fr.tail, fr_head, fr.n, limit):
            out.append((MSG_FRAMES, _pack_frames(fr, a, b)))
            fr.tail += b - a
        for a, b in _segments(mv.tail, mv_head, mv.n, limit):
            out.append((MSG_MAV, _pack_mav(mv, a, b)))
            mv.tail += b - a
        if ready:
            for a, b in _segments(cyc.tail, cyc_head, cyc.n, limit):
                out.append((MSG_CYCLES, _pack_cycles(cyc, a, b)))
                cyc.tail += b - a
        return out

    def _ship_all(self, final: bool = False) -> bool:
        """Hand everything queued to the encoder; False once recording has stopped."""
        with self._lock:
            if self.stopped is not None:
                self._discard()
                return False
            try:
                if self._sink is not None:           # thread encoder: small batches, then yield
                    while msgs := self._messages(self._batch):
                        for kind, payload in msgs:
                            self._sink.handle(kind, payload)
                        if self._yield_s > 0.0 and not final:
                            time.sleep(self._yield_s)
                    self._sink.flush()
                    return True
                proc = self._proc
                assert proc is not None and proc.stdin is not None
                fd = proc.stdin.fileno()
                for kind, payload in self._messages(1 << 30):
                    _write_all(fd, MSG_HEADER.pack(len(payload), kind) + payload)
                return True
            except _CapReachedError as exc:
                self._fail(f"flight log {self.path}: {exc}")
                return False
            except OSError as exc:
                if self._proc is not None:           # the encoder stopped (disk full, cap): ask it why
                    self._finish_encoder()
                    if self.stopped is not None:
                        return False
                self._fail(f"flight log {self.path}: write failed, recording stopped: {exc}")
                return False
            except ValueError as exc:
                self._fail(f"flight log {self.path}: write failed, recording stopped: {exc}")
                return False

    def _finish_encoder(self) -> None:
        """Close the encoder (process or sink) and take over its counts and stop reason."""
        if self._sink is not None:
            sink, self._sink = self._sink, None
            try:
                sink.close()
            except OSError as exc:
                self._fail(f"flight log {self.path}: write failed, recording stopped: {exc}")
            self._absorb(sink.status())
            return
        proc, self._proc = self._proc, None
        if proc is None:
            return
        status: dict[str, Any] = {}
        try:
            if proc.stdin is not None:
                with contextlib.suppress(OSError):
                    _write_all(proc.stdin.fileno(), MSG_HEADER.pack(0, MSG_CLOSE))
            out, _ = proc.communicate(timeout=30.0)        # closes stdin, waits for the status line
            lines = out.decode("utf-8", "replace").strip().splitlines()
            status = json.loads(lines[-1]) if lines else {}
        except (subprocess.TimeoutExpired, json.JSONDecodeError, OSError, ValueError) as exc:
            proc.kill()
            with contextlib.suppress(Exception):
                proc.wait(timeout=5.0)
            self._fail(f"flight log {self.path}: encoder process failed: {exc}")
        if not status and self.stopped is None:
            self._fail(f"flight log {self.path}: encoder process exited ({proc.returncode}) without status")
        self._absorb(status)

    def _absorb(self, status: dict[str, Any]) -> None:
        if isinstance(status.get("counts"), dict):
            self.counts.update(status["counts"])
        if isinstance(status.get("bytes"), int):
            self.bytes_written = status["bytes"]
        self._first_t_ns = status.get("first_t_ns", self._first_t_ns)
        self._last_t_ns = status.get("last_t_ns", self._last_t_ns)
        if status.get("stopped"):
            self._fail(str(status["stopped"]))

    def _discard(self) -> None:
        for r in (self._frames, self._mav, self._cycles):
            r.tail = r.head

    # --------------------------------------------------------- helpers ---
    def _write_meta(self) -> None:
        assert self.path is not None
        tmp = self.path / (META_NAME + ".tmp")
        try:
            tmp.write_text(json.dumps(self._meta, indent=2, sort_keys=True, allow_nan=False) + "\n",
                           encoding="utf-8")
            os.replace(tmp, self.path / META_NAME)
        except (OSError, ValueError):
            self._meta_broken = True
            raise

    def _fail(self, reason: str) -> None:
        """Stop recording with one warning; never raises."""
        self._enabled = False
        if self.stopped is None:
            self.stopped = reason
            self._warn(reason)
        self._discard()

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        LOG.warning("%s", text)


def _spawn_encoder(path: Path, max_bytes: int, offset_ns: int,
                   formats: Iterable[str]) -> subprocess.Popen[bytes]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)       # the package, installed or not
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.Popen([sys.executable, "-m", "drivers.flightlog", "encode", str(path), str(max_bytes),
                             str(offset_ns), *formats],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True, env=env)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _message(wall_us: int, bus: str, ident: int, data: bytes, is_rx: bool) -> Any:
    import can

    if ident & CAN_ERR_FLAG:
        return can.Message(timestamp=wall_us / 1e6, arbitration_id=ident & CAN_ERR_MASK, is_error_frame=True,
                           data=data, channel=bus, is_rx=is_rx)
    return can.Message(timestamp=wall_us / 1e6, arbitration_id=ident, is_extended_id=ident > STANDARD_ID_MAX,
                       data=data, channel=bus, is_rx=is_rx, is_fd=len(data) > 8)


def open_recorder(cfg: RecordedConfig, root: str | Path | None = None, **kwargs: Any) -> FlightRecorder:
    """A :class:`FlightRecorder` for ``cfg`` under ``root`` (default ``cfg.log.dir``)."""
    return FlightRecorder(root if root is not None else cfg.log.dir, cfg.log, config=cfg, **kwargs)


if __name__ == "__main__":
    if len(sys.argv) >= 5 and sys.argv[1] == "encode":
        sys.exit(encoder_main(sys.argv[2:]))
    sys.exit("usage: python -m drivers.flightlog encode DIR MAX_BYTES CLOCK_OFFSET_NS [blf|asc ...]")
