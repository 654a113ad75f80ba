"""The flight-log format: what a flight directory holds and how each file is laid out.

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

The writer (:mod:`drivers.flightlog`) and the reader (:mod:`drivers.logreader`) both take
the names and layouts from here; the reader imports nothing of the writer.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import re
import struct
from array import array
from pathlib import Path
from typing import Any

from drivers.canid import STANDARD_ID_MAX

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


def list_flights(root: str | Path) -> list[Path]:
    """Flight directories under ``root``, oldest first (by name = start time)."""
    try:
        entries = list(Path(root).iterdir())
    except OSError:
        return []
    return sorted((p for p in entries if p.is_dir() and FLIGHT_RE.match(p.name)), key=lambda p: p.name)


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


def csv_value(v: Any) -> str:
    """One ``telemetry.csv`` cell: enums by name, bools as 1/0, numbers by ``repr``, text quoted as CSV."""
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

