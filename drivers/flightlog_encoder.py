"""The encoder: decodes the recorder's ring messages and writes the flight files.

It runs as a child process (``python -m drivers.flightlog_encoder encode DIR MAX_BYTES
CLOCK_OFFSET_NS [blf|asc ...]``, SCHED_OTHER, nice 10), reading messages
(:mod:`drivers.flightlog_rings`) on stdin and printing one JSON status line on stdout when it
stops, or in-process as a :class:`Sink` driven by the recorder's shipping thread
(``encoder="thread"``). Formatting here rather than in a thread of the firmware process keeps
~25 µs of GIL time per cycle away from the loop.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

from drivers.canid import CAN_ERR_FLAG, CAN_ERR_MASK, STANDARD_ID_MAX
from drivers.flightlog_format import (
    CAN_LOG_NAME,
    MAX_CAN_DATA,
    TELEMETRY_NAME,
    TLOG_NAME,
    TLOG_STAMP,
    candump_line,
    csv_value,
)
from drivers.flightlog_rings import (
    COL_FLOAT,
    COL_JSON,
    MAX_MAVLINK_BYTES,
    MSG_CLOSE,
    MSG_CYCLES,
    MSG_FRAMES,
    MSG_MAV,
    MSG_SCHEMA,
    read_message,
    unpack_cycles,
    unpack_frames,
    unpack_mav,
)


class CapReachedError(Exception):
    """The size cap (``log.max_flight_bytes``) stopped recording."""


class Sink:
    """Decodes shipped messages and writes the flight files (in the encoder process or thread).

    Raises OSError (disk full, I/O error) or :class:`CapReachedError` (``max_bytes``); the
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
        raise CapReachedError(f"reached log.max_flight_bytes = {self.max_bytes} "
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
        m, ts, bus, ids, lens, rxs, data = unpack_frames(p)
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
                w.on_message_received(can_message(wall_us, name, ident, payload, bool(rx)))
            n_rx += rx
        self._emit(self._can, parts, "")
        self.counts["can_rx"] += n_rx
        self.counts["can_tx"] += m - n_rx
        if m:
            self._stamp(min(ts), max(ts))

    def _mav(self, p: bytes) -> None:
        m, ts, lens, data = unpack_mav(p)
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
        m, raw = unpack_cycles(p, len(self.columns))
        cols: list[list[str]] = []
        for j, (tag, vals) in enumerate(raw):
            if tag == COL_JSON:
                cols.append([csv_value(v) for v in vals])
                continue
            names = self.enums[j] if j < len(self.enums) else None
            if tag == COL_FLOAT:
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


def encoder_main(argv: list[str]) -> int:
    """The encoder process: ``python -m drivers.flightlog_encoder encode DIR MAX_BYTES OFFSET_NS [FMT...]``.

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
    sink: Sink | None = None
    src = sys.stdin.buffer
    try:
        sink = Sink(path, max_bytes, off, argv[3:])
        while (msg := read_message(src)) is not None and msg[0] != MSG_CLOSE:
            kind, payload = msg
            sink.handle(kind, payload)
            if kind != MSG_SCHEMA:
                sink.flush()
    except CapReachedError as exc:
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


def spawn_encoder(path: Path, max_bytes: int, offset_ns: int,
                  formats: Iterable[str]) -> subprocess.Popen[bytes]:
    """Start the encoder process for the flight directory ``path`` (stdin: messages, stdout: status)."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)       # the package, installed or not
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return subprocess.Popen([sys.executable, "-m", "drivers.flightlog_encoder", "encode", str(path),
                             str(max_bytes), str(offset_ns), *formats],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True, env=env)


def can_message(wall_us: int, bus: str, ident: int, data: bytes, is_rx: bool) -> Any:
    """A python-can Message for the extra writers (``can.blf`` / ``can.asc``)."""
    import can

    if ident & CAN_ERR_FLAG:
        return can.Message(timestamp=wall_us / 1e6, arbitration_id=ident & CAN_ERR_MASK, is_error_frame=True,
                           data=data, channel=bus, is_rx=is_rx)
    return can.Message(timestamp=wall_us / 1e6, arbitration_id=ident, is_extended_id=ident > STANDARD_ID_MAX,
                       data=data, channel=bus, is_rx=is_rx, is_fd=len(data) > 8)


if __name__ == "__main__":
    if len(sys.argv) >= 5 and sys.argv[1] == "encode":
        sys.exit(encoder_main(sys.argv[2:]))
    sys.exit("usage: python -m drivers.flightlog_encoder encode DIR MAX_BYTES CLOCK_OFFSET_NS [blf|asc ...]")
