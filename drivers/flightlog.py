"""Flight recorder: every CAN frame, the MAVLink stream and the loop telemetry, per flight.

One flight = one directory (``<log.dir>/flight-YYYYmmddTHHMMSS_ffffffZ/``) with ``can.log``
(candump), ``mavlink.tlog``, ``telemetry.csv`` and ``meta.json``; the files and their layouts
are specified in :mod:`drivers.flightlog_format`.

Real-time contract: :meth:`FlightRecorder.can_frame`, :meth:`~FlightRecorder.mavlink`
and :meth:`~FlightRecorder.cycle` copy into preallocated rings (fixed-size arrays and
one ``bytearray``; no container is allocated, nothing blocks, nothing raises; ≈0.3 µs a
frame). A shipping thread, blocked most of the time, copies the pending ring slices every
``flush_interval_s`` into a pipe to an *encoder process* (``python -m
drivers.flightlog_encoder encode``, SCHED_OTHER, nice 10) that formats and writes the
files. Formatting in a thread of the firmware process would cost ~25 µs of GIL time per
cycle, and a thread preempted while it holds the GIL stalls the loop for milliseconds
(measured: p99.9 wake-up error 1–3 ms with a formatting thread vs µs without).
``encoder="thread"`` keeps everything in-process (small batches with sleeps in between)
where a second process is unwanted.

Failure handling: a full ring drops the record and counts it (``meta.json`` ``dropped``). A
failure to create or write the flight (full disk, unwritable directory, the encoder dying)
logs ONE warning and stops recording; the loop never notices. The flight stops recording
(one warning) at ``log.max_flight_bytes`` (whole records only, never past the cap); at
most ``log.keep_flights`` flight directories are kept (oldest deleted first).

The log writer is five modules, one job each: :mod:`drivers.flightlog_format` (file names,
columns, candump lines, DBC hash, which directories are flights), :mod:`drivers.flightlog_dirs`
(a new flight directory, rotation), :mod:`drivers.flightlog_rings` (the real-time rings and
their wire format), :mod:`drivers.flightlog_encoder` (the encoder process / sink that writes
the files) and this module (the recorder and its shipping thread; the public API, with the
format's names re-exported).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import platform
import subprocess
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from drivers.flightlog_dirs import new_flight_dir, rotate_flights
from drivers.flightlog_encoder import CapReachedError, Sink, spawn_encoder
from drivers.flightlog_format import (
    CAN_EXTRA_FORMATS,
    CAN_LOG_NAME,
    DEFAULT_DBC_PATH,
    FLIGHT_PREFIX,
    FLIGHT_RE,
    FORMAT_NAME,
    FORMAT_VERSION,
    MAX_CAN_DATA,
    META_NAME,
    TELEMETRY_NAME,
    TLOG_NAME,
    TLOG_STAMP,
    candump_line,
    cycle_columns,
    dbc_sha256,
    list_flights,
)
from drivers.flightlog_rings import (
    MAX_MAVLINK_BYTES,
    MSG_CLOSE,
    MSG_CYCLES,
    MSG_FRAMES,
    MSG_MAV,
    MSG_SCHEMA,
    CycleRing,
    FrameRing,
    MavRing,
    pack_cycles,
    pack_frames,
    pack_mav,
    segments,
    write_message,
)
from drivers.specs import LogConfig, RecordedConfig

__all__ = [
    "CAN_EXTRA_FORMATS", "CAN_LOG_NAME", "DEFAULT_DBC_PATH", "FLIGHT_PREFIX", "FLIGHT_RE", "FORMAT_NAME",
    "FORMAT_VERSION", "META_NAME", "TELEMETRY_NAME", "TLOG_NAME", "TLOG_STAMP", "FlightRecorder",
    "candump_line", "cycle_columns", "dbc_sha256", "list_flights", "new_flight_dir", "open_recorder",
    "rotate_flights", "software_versions",
]

LOG = logging.getLogger("agro.flightlog")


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


class FlightRecorder:
    """Records one flight; implements the firmware's Recorder protocol (see module doc).

    ``directory`` is the flight root (``cfg.log.dir``): a new ``flight-...`` directory is
    created in it and old flights are rotated away, unless ``new_flight=False``, in which
    case ``directory`` itself is the flight directory. ``clock_now_ns`` is the firmware
    clock (default CLOCK_MONOTONIC); it fixes ``clock_offset_ns`` so that file time
    stamps are wall-clock time while the firmware times are recovered exactly.
    ``law`` is the law that flew; the config snapshot in ``meta.json`` records it as
    ``control.law`` too (a ``--law`` override included), so the snapshot reproduces the flight.

    ``encoder="process"`` (default): formatting and file I/O run in a child process
    (``python -m drivers.flightlog_encoder encode …``); the recorder's own shipping thread only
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
        self._frames = FrameRing(frame_ring)
        self._mav = MavRing(mavlink_ring)
        self._cycles = CycleRing(cycle_ring or (config.loop.telemetry_ring if config else 8192))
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
        self._sink: Sink | None = None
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
                       else _flown_snapshot(config, law) if config is not None else None),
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
                self._sink = Sink(self.path, self.max_bytes, self.clock_offset_ns, formats)
            else:
                self._proc = spawn_encoder(self.path.resolve(), self.max_bytes, self.clock_offset_ns,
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

    def add_meta(self, key: str, value: Any) -> None:
        """Add a JSON-able entry to ``meta.json`` (written at :meth:`close`; before the flight,
        e.g. what the HIL changed in the config it records). Not for the loop thread."""
        if self._closed:
            raise RuntimeError(f"flight log {self.path}: add_meta({key!r}) after close")
        self._meta[key] = value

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
        for a, b in segments(fr.tail, fr_head, fr.n, limit):
            out.append((MSG_FRAMES, pack_frames(fr, a, b)))
            fr.tail += b - a
        for a, b in segments(mv.tail, mv_head, mv.n, limit):
            out.append((MSG_MAV, pack_mav(mv, a, b)))
            mv.tail += b - a
        if ready:
            for a, b in segments(cyc.tail, cyc_head, cyc.n, limit):
                out.append((MSG_CYCLES, pack_cycles(cyc, a, b)))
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
                    write_message(fd, kind, payload)
                return True
            except CapReachedError as exc:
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
                    write_message(proc.stdin.fileno(), MSG_CLOSE, b"")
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


def _flown_snapshot(config: RecordedConfig, law: str | None) -> dict[str, Any] | None:
    """``config``'s snapshot with ``control.law`` = the law that flew (a ``--law`` / ``--controller``
    override), so that the snapshot (``--export-config``, a re-run with it) is the config that flew."""
    snap = config.snapshot()
    if snap is None or law is None or law == config.control.law:
        return snap
    control = snap.get("control")
    if isinstance(control, dict):
        snap = {**snap, "control": {**control, "law": law}}
    return snap


def open_recorder(cfg: RecordedConfig, root: str | Path | None = None, **kwargs: Any) -> FlightRecorder:
    """A :class:`FlightRecorder` for ``cfg`` under ``root`` (default ``cfg.log.dir``)."""
    return FlightRecorder(root if root is not None else cfg.log.dir, cfg.log, config=cfg, **kwargs)
