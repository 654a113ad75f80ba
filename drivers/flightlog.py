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
one ``bytearray``; no container is allocated, nothing blocks, nothing raises). A writer
thread drains the rings every ``flush_interval_s`` in small batches (it yields the GIL
between batches) and does all formatting and file I/O. A full ring drops the record
and counts it. A failure to create or write the flight (full disk, unwritable
directory) logs ONE warning and stops recording; the loop never notices. The flight
stops recording (one warning) when its files reach ``log.max_flight_bytes``; at most
``log.keep_flights`` flight directories are kept (oldest deleted first).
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
import struct
import threading
import time
from array import array
from collections.abc import Callable, Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

from drivers.tap import CAN_ERR_FLAG, CAN_ERR_MASK
from firmware_py.config import Config, LogConfig, parse_config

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
MAX_MAVLINK_BYTES = 280                    # MAVLink2 maximum frame incl. signature
STANDARD_ID_MAX = 0x7FF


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


_KEY_RENAMES = {"lambda_": "lambda", "buses": "bus", "motors": "motor"}


def _to_toml(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        out: dict[str, Any] = {}
        for f in dataclasses.fields(value):
            if f.name == "source":
                continue
            v = _to_toml(getattr(value, f.name))
            if f.name == "gains" and isinstance(v, dict):
                out.update(v)          # e.g. [control.mintime] keeps its gains flat
            else:
                out[_KEY_RENAMES.get(f.name, f.name)] = v
        return out
    if isinstance(value, tuple | list):
        return [_to_toml(v) for v in value]
    return value


def config_snapshot(cfg: Config) -> dict[str, Any] | None:
    """The config as a TOML-shaped dict with ``parse_config(snapshot) == cfg``, or None.

    Built generically from the dataclasses (``lambda_`` -> ``lambda``, ``buses`` -> ``bus``,
    ``motors`` -> ``motor``, nested ``gains`` flattened) and verified by parsing it back;
    None when the round trip does not reproduce ``cfg`` (a config shape this function
    does not know), so a wrong snapshot is never stored.
    """
    snap = _to_toml(cfg)
    try:
        if parse_config(snap, source="<snapshot>") == cfg:
            return dict(snap)
    except ValueError:
        pass
    return None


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
        self.ident = array("L", bytes(array("L").itemsize * n))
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
        self.cols: list[list[Any]] = []
        self.copy: Callable[[Any, list[list[Any]], int], None] | None = None
        self.head = 0
        self.tail = 0
        self.dropped = 0

    def prepare(self, rec: Any) -> None:
        """Derive the columns from a record and compile a copier (once, at the first cycle)."""
        spec = cycle_columns(rec)
        self.columns = [name for name, _, _ in spec]
        self.cols = [[None] * self.n for _ in spec]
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
    names: list[str] = []
    for klass in type(rec).__mro__:
        slots = klass.__dict__.get("__slots__", ())
        names.extend([slots] if isinstance(slots, str) else list(slots))
    if not names:
        names = [k for k in vars(rec) if not k.startswith("_")]
    fields = getattr(type(rec), "FIELDS", None)
    if isinstance(fields, tuple | list) and all(isinstance(f, str) for f in fields):
        return list(fields)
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
    if isinstance(v, float):
        return repr(v)
    if v is None:
        return ""
    s = str(v)
    return '"' + s.replace('"', '""') + '"' if any(ch in s for ch in ',"\n') else s


# --------------------------------------------------------------- recorder ---
class FlightRecorder:
    """Records one flight; implements the firmware's Recorder protocol (see module doc).

    ``directory`` is the flight root (``cfg.log.dir``): a new ``flight-...`` directory is
    created in it and old flights are rotated away, unless ``new_flight=False``, in which
    case ``directory`` itself is the flight directory. ``clock_now_ns`` is the firmware
    clock (default CLOCK_MONOTONIC); it fixes ``clock_offset_ns`` so that file time
    stamps are wall-clock time while the firmware times are recovered exactly.
    """

    def __init__(self, directory: str | Path, log_cfg: LogConfig, *, config: Config | None = None,
                 law: str | None = None, clock_now_ns: Callable[[], int] | None = None,
                 new_flight: bool = True, can_formats: Iterable[str] = (),
                 frame_ring: int = 32768, mavlink_ring: int = 8192, cycle_ring: int | None = None,
                 flush_interval_s: float = 0.02, batch: int = 64, dbc_path: str | Path = DEFAULT_DBC_PATH,
                 config_raw: Mapping[str, Any] | None = None,
                 extra_meta: Mapping[str, Any] | None = None) -> None:
        self.log_cfg = log_cfg
        self.max_bytes = log_cfg.max_flight_bytes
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
        self._batch = max(1, batch)
        self._flush_interval_s = flush_interval_s
        self._enabled = False
        self._closed = False
        self._stop = threading.Event()
        self._lock = threading.Lock()        # serialises drains (writer thread vs close)
        self._can_file: IO[str] | None = None
        self._extra_writers: list[Any] = []
        self._tlog: IO[bytes] | None = None
        self._csv: IO[str] | None = None
        self._csv_header_done = False
        self._first_t_ns: int | None = None
        self._last_t_ns: int | None = None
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
                       else config_snapshot(config) if config is not None else None),
            "files": {"can": [CAN_LOG_NAME], "mavlink": TLOG_NAME, "telemetry": TELEMETRY_NAME},
            "log": dataclasses.asdict(log_cfg),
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
            self._can_file = open(self.path / CAN_LOG_NAME, "w", encoding="ascii", buffering=1 << 16)  # noqa: SIM115
            self._tlog = open(self.path / TLOG_NAME, "wb", buffering=1 << 16)  # noqa: SIM115
            self._csv = open(self.path / TELEMETRY_NAME, "w", encoding="utf-8", buffering=1 << 16)  # noqa: SIM115
            self._open_extra(can_formats)
            self._write_meta()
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
        """Stop the writer, write what is queued, close the files, finish ``meta.json``. Idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._enabled:
            self._stop.set()
            self._thread.join(timeout=10.0)
            self._drain_all()
        self._enabled = False
        self._close_files()
        drops = {"can": self._frames.dropped, "mavlink": self._mav.dropped, "cycles": self._cycles.dropped}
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

    # ----------------------------------------------------- writer thread ---
    _meta_broken = False

    def _run(self) -> None:
        while not self._stop.wait(self._flush_interval_s):
            if not self._drain_all():
                return

    def _drain_all(self) -> bool:
        """Write everything queued; False once recording has stopped."""
        with self._lock:
            if self.stopped is not None:
                self._discard()
                return False
            try:
                while self._drain_frames() | self._drain_mav() | self._drain_cycles():
                    time.sleep(0)  # let the loop thread have the GIL between batches
                for f in (self._can_file, self._tlog, self._csv):
                    if f is not None:
                        f.flush()
            except _CapReachedError:
                return False
            except (OSError, ValueError) as exc:
                self._fail(f"flight log {self.path}: write failed, recording stopped: {exc}")
                return False
            return True

    def _drain_frames(self) -> bool:
        r = self._frames
        t, h = r.tail, r.head
        if t == h:
            return False
        end = min(h, t + self._batch)
        off = self.clock_offset_ns
        f = self._can_file
        assert f is not None
        parts = []
        n_rx = 0
        for k in range(t, end):
            i = k % r.n
            o = i * MAX_CAN_DATA
            data = bytes(r.data[o:o + r.length[i]])
            t_ns = r.t_ns[i]
            wall_us = (t_ns + off) // 1000
            rx = bool(r.rx[i])
            bus = self._bus_names[r.bus[i]]
            parts.append(candump_line(wall_us, bus, r.ident[i], data, rx))
            for w in self._extra_writers:
                w.on_message_received(_message(wall_us, bus, r.ident[i], data, rx))
            n_rx += rx
            self._stamp(t_ns)
        self._emit(f, "".join(parts))
        self.counts["can_rx"] += n_rx
        self.counts["can_tx"] += end - t - n_rx
        r.tail = end
        return True

    def _drain_mav(self) -> bool:
        r = self._mav
        t, h = r.tail, r.head
        if t == h:
            return False
        end = min(h, t + self._batch)
        off = self.clock_offset_ns
        out = bytearray()
        for k in range(t, end):
            i = k % r.n
            o = i * MAX_MAVLINK_BYTES
            out += TLOG_STAMP.pack((r.t_ns[i] + off) // 1000)
            out += r.data[o:o + r.length[i]]
            self._stamp(r.t_ns[i])
        assert self._tlog is not None
        self._emit(self._tlog, out)
        self.counts["mavlink"] += end - t
        r.tail = end
        return True

    def _drain_cycles(self) -> bool:
        r = self._cycles
        t, h = r.tail, r.head
        if t == h:
            return False
        f = self._csv
        assert f is not None
        if not self._csv_header_done:
            self._emit(f, ",".join(r.columns) + "\n")
            self._csv_header_done = True
        end = min(h, t + self._batch)
        lines = []
        for k in range(t, end):
            i = k % r.n
            lines.append(",".join([_csv_value(col[i]) for col in r.cols]) + "\n")
        self._emit(f, "".join(lines))
        self.counts["cycles"] += end - t
        r.tail = end
        return True

    def _stamp(self, t_ns: int) -> None:
        if self._first_t_ns is None or t_ns < self._first_t_ns:
            self._first_t_ns = t_ns
        if self._last_t_ns is None or t_ns > self._last_t_ns:
            self._last_t_ns = t_ns

    def _emit(self, f: IO[Any], chunk: str | bytearray) -> None:
        """Write one batch unless it would take the flight past ``log.max_flight_bytes``."""
        if self.bytes_written + len(chunk) > self.max_bytes:
            self._fail(f"flight log {self.path}: reached log.max_flight_bytes = {self.max_bytes} "
                       f"({self.bytes_written} bytes written); recording stopped")
            raise _CapReachedError
        f.write(chunk)
        self.bytes_written += len(chunk)

    def _discard(self) -> None:
        for r in (self._frames, self._mav, self._cycles):
            r.tail = r.head

    # --------------------------------------------------------- helpers ---
    def _open_extra(self, formats: Iterable[str]) -> None:
        import can

        assert self.path is not None
        for fmt in formats:
            if fmt not in CAN_EXTRA_FORMATS:
                raise ValueError(f"can_formats: expected one of {', '.join(CAN_EXTRA_FORMATS)}, "
                                 f"found {fmt!r}")
            name = f"can.{fmt}"
            self._extra_writers.append(can.Logger(self.path / name))
            self._meta["files"]["can"].append(name)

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

    def _close_files(self) -> None:
        for f in (self._can_file, self._tlog, self._csv):
            if f is not None:
                try:
                    f.close()
                except (OSError, ValueError) as exc:
                    if self.stopped is None:
                        self._fail(f"flight log {self.path}: cannot close: {exc}")
        for w in self._extra_writers:
            try:
                w.stop()
            except (OSError, ValueError) as exc:
                if self.stopped is None:
                    self._fail(f"flight log {self.path}: cannot close: {exc}")
        self._can_file = self._tlog = self._csv = None
        self._extra_writers = []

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


class _CapReachedError(Exception):
    """Internal: the size cap stopped recording (already warned)."""


def _message(wall_us: int, bus: str, ident: int, data: bytes, is_rx: bool) -> Any:
    import can

    if ident & CAN_ERR_FLAG:
        return can.Message(timestamp=wall_us / 1e6, arbitration_id=ident & CAN_ERR_MASK, is_error_frame=True,
                           data=data, channel=bus, is_rx=is_rx)
    return can.Message(timestamp=wall_us / 1e6, arbitration_id=ident, is_extended_id=ident > STANDARD_ID_MAX,
                       data=data, channel=bus, is_rx=is_rx, is_fd=len(data) > 8)


def open_recorder(cfg: Config, root: str | Path | None = None, **kwargs: Any) -> FlightRecorder:
    """A :class:`FlightRecorder` for ``cfg`` under ``root`` (default ``cfg.log.dir``)."""
    return FlightRecorder(root if root is not None else cfg.log.dir, cfg.log, config=cfg, **kwargs)

