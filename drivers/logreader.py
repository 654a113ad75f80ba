"""Readers for the flight-log files written by :mod:`drivers.flightlog`.

Every reader is tolerant: a truncated file, a corrupt line, a garbage MAVLink record
is reported as a :class:`LogIssue` naming the file and the line (text files) or byte
offset (``.tlog``), and everything else in the file is still returned. Only a file
that cannot be opened at all raises :class:`~drivers.errors.LogFormatError`.

Times: the files carry wall-clock stamps (firmware clock + ``clock_offset_ns`` from
``meta.json``); readers return ``t_ns`` on the *firmware* clock, exact to the µs.
"""

from __future__ import annotations

import bisect
import csv
import dataclasses
import json
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.canid import CAN_ERR_FLAG, CAN_ERR_MASK, STANDARD_ID_MAX
from drivers.errors import LogFormatError
from drivers.flightlog_format import (
    CAN_LOG_NAME,
    FLIGHT_PREFIX,
    FORMAT_NAME,
    META_NAME,
    TELEMETRY_NAME,
    TLOG_NAME,
    TLOG_STAMP,
    list_flights,
)
from drivers.mavframe import (
    MAVLINK1_OVERHEAD_BYTES,
    MAVLINK1_STX,
    MAVLINK2_OVERHEAD_BYTES,
    MAVLINK2_SIGNATURE_BYTES,
    MAVLINK2_STX,
    MAVLINK_IFLAG_SIGNED,
)
from drivers.protocols import frame_nodes
from drivers.specs import MotorConfig

_CANDUMP = re.compile(
    r"^\((?P<sec>\d+)\.(?P<frac>\d{1,9})\)\s+(?P<chan>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})"
    r"#(?P<fd>#[0-9A-Fa-f])?(?P<data>[0-9A-Fa-f]*|R\d?)(?:\s+(?P<dir>[RT]))?\s*$")


@dataclass(frozen=True)
class LogIssue:
    """One problem found in a log: file, where (``line N`` / ``offset N``) and what."""

    file: str
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.where}: {self.message}" if self.where else f"{self.file}: {self.message}"


@dataclass(frozen=True, slots=True)       # slots: ~100 B less per frame, a log holds millions
class CanFrame:
    """A recorded CAN frame; ``t_ns`` on the firmware clock, ``line`` in its file (1-based)."""

    t_ns: int
    bus: str
    arbitration_id: int
    data: bytes
    is_rx: bool
    line: int = 0
    is_remote: bool = False
    is_error: bool = False      # SocketCAN error frame: arbitration_id holds the error class bits
    # False when the format does not say (classic ``candump -l`` without R/T, python-can CSV):
    # :func:`infer_direction` then decides from the configured receive ids
    direction_known: bool = True


@dataclass(frozen=True, slots=True)
class MavRecord:
    """A recorded MAVLink message: its raw bytes, the decoded message (None if undecodable)."""

    t_ns: int
    raw: bytes
    msg: Any
    offset: int


@dataclass
class Telemetry:
    """The loop telemetry: column names and rows of values (int, float or str per cell)."""

    columns: list[str]
    rows: list[dict[str, Any]]
    lines: list[int] = field(default_factory=list)   # each row's line in the file (1-based)

    def column(self, name: str) -> list[Any]:
        return [r.get(name) for r in self.rows]

    def has(self, name: str) -> bool:
        return name in self.columns


def _open_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8", errors="replace")
    except OSError as exc:
        raise LogFormatError(f"{path}: cannot read: {exc.strerror or exc}") from exc


# ------------------------------------------------------------------ CAN ---
def parse_candump_line(line: str) -> tuple[int, str, int, bytes, bool, bool] | str:
    """Parse one candump log line → (wall_ns, channel, id, data, is_rx, is_remote) or an error text.

    An error frame keeps ``CAN_ERR_FLAG`` in the returned id (as SocketCAN's can_id does).
    """
    m = _CANDUMP.match(line)
    if m is None:
        return "not a candump log line '(SECONDS.FRACTION) CHANNEL ID#DATA R|T'"
    wall_ns = int(m["sec"]) * 1_000_000_000 + int(m["frac"].ljust(9, "0"))
    ident = int(m["id"], 16)
    if len(m["id"]) > 3 and ident > CAN_ERR_MASK and ident & ~(CAN_ERR_FLAG | CAN_ERR_MASK):
        return f"frame id 0x{ident:X} exceeds 29 bits"
    if len(m["id"]) <= 3 and ident > STANDARD_ID_MAX:
        return f"frame id 0x{ident:X} exceeds 11 bits"
    text = m["data"]
    remote = text.startswith("R")
    if remote:
        data = b""
    else:
        if len(text) % 2:
            return f"odd number of hex digits in payload {text!r}"
        data = bytes.fromhex(text)
        if m["fd"] is None and len(data) > 8:
            return f"payload of {len(data)} bytes in a classic CAN frame (max 8)"
        if len(data) > 64:
            return f"payload of {len(data)} bytes (max 64)"
    return wall_ns, m["chan"], ident, data, m["dir"] != "T", remote


def _direction_given(line: str) -> bool:
    """Whether a candump line (already parsed) ends in R or T."""
    tail = line.rstrip()
    return len(tail) > 2 and tail[-1] in "RT" and tail[-2] in " \t"


def read_can_log(path: str | Path, clock_offset_ns: int = 0) -> tuple[list[CanFrame], list[LogIssue]]:
    """All frames of a candump ``.log`` (or python-can ``.blf``/``.asc``) file, plus its issues."""
    p = Path(path)
    if p.suffix.lower() in CAN_OTHER_SUFFIXES:
        return _read_can_other(p, clock_offset_ns)
    text = _open_text(p)
    frames: list[CanFrame] = []
    issues: list[LogIssue] = []
    lines = text.split("\n")
    channels: dict[str, str] = {}
    unterminated = bool(lines) and lines[-1] != ""
    if not unterminated:
        lines.pop()
    for no, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        parsed = parse_candump_line(line)
        last = no == len(lines)
        if isinstance(parsed, str):
            what = "truncated last line (file cut short?)" if last and unterminated else parsed
            issues.append(LogIssue(p.name, f"line {no}", f"{what}: {line[:80]!r}"))
            continue
        if last and unterminated:
            issues.append(LogIssue(p.name, f"line {no}", "last line has no newline (file cut short?); "
                                   "kept because it parses"))
        wall_ns, chan, ident, data, is_rx, remote = parsed
        chan = channels.setdefault(chan, chan)     # one str per channel, not per frame
        err = bool(ident & CAN_ERR_FLAG)
        frames.append(CanFrame(wall_ns - clock_offset_ns, chan, ident & CAN_ERR_MASK if err else ident, data,
                               is_rx, no, remote, err, _direction_given(line)))
    return frames, issues


# CAN log formats python-can reads (besides candump .log, read here): Vector ASC/BLF, PEAK TRC,
# python-can CSV, ASAM MF4 (when python-can's optional asammdf is installed).
CAN_OTHER_SUFFIXES = (".asc", ".blf", ".trc", ".csv", ".mf4")
# Where numeric channels start in each format as python-can returns them (TRC counts from 1).
CHANNEL_BASE = {".trc": 1}
PYTHON_CAN_CSV_HEADER = "timestamp,arbitration_id"


def is_can_csv(path: Path) -> bool:
    """A python-can CSV log (not telemetry.csv): its header starts with ``timestamp,arbitration_id``."""
    try:
        with path.open("rb") as f:
            return f.read(len(PYTHON_CAN_CSV_HEADER)).decode("ascii", "replace") == PYTHON_CAN_CSV_HEADER
    except OSError:
        return False


def parse_bus_map(text: str) -> dict[str, str]:
    """``--bus-map 0=can0,1=can1`` (or ``vcan0=can0``) → {log channel: config bus}; ValueError text
    naming the bad item."""
    out: dict[str, str] = {}
    for item in (x.strip() for x in text.split(",")):
        chan, sep, bus = item.partition("=")
        if not sep or not chan.strip() or not bus.strip():
            raise ValueError("expected LOGCHANNEL=BUS[,LOGCHANNEL=BUS...] (e.g. 0=can0,1=can1), "
                             f"found {item!r}")
        out[chan.strip()] = bus.strip()
    return out


ANY_CHANNEL = "any"          # ``candump -l any``: every interface under one name
SPLIT_BY_NODE = "*"          # ``--bus-map CH=*``: split channel CH across the buses by node id


def infer_direction(log: FlightLog, sent_by_host: Callable[[CanFrame], bool]) -> int:
    """Set ``is_rx`` of the frames whose format does not record a direction, in place, from
    ``sent_by_host(frame)`` (the configured protocols' ids: :func:`drivers.protocols.host_sent`).
    Returns how many frames were decided."""
    n = 0
    out: list[CanFrame] = []
    for f in log.frames:
        if f.direction_known or f.is_error:
            out.append(f)
            continue
        out.append(dataclasses.replace(f, is_rx=not sent_by_host(f), direction_known=True))
        n += 1
    log.frames = out
    if n:
        log.issues.append(LogIssue(log.can_file, "", f"{n} frames carry no direction (the format does not "
                                   "record it): inferred from the configured protocols' frame ids"))
    return n


def map_channels(log: FlightLog, buses: list[tuple[str, str]], motors: Sequence[MotorConfig],
                 explicit: dict[str, str] | None = None) -> None:
    """Rename the CAN log's channels to the config's bus names, in place.

    ``buses``: (name, uri) in ``[[can.bus]]`` order; ``motors``: every configured motor.
    A channel named in ``explicit`` (``--bus-map``) goes where it says; otherwise a channel that is
    a bus name stays, one equal to a bus uri's channel (``socketcan:can0`` → ``can0``) maps to that
    bus, a number maps to the bus at that position (formats counting from 1, TRC, are shifted), and
    frames whose format has no channel (python-can CSV) go to the bus of the motors the frame
    belongs to, asked of each motor's protocol (:func:`drivers.protocols.frame_nodes`: ODrive
    ``id >> 5``, MIT the motor id of a command or byte 0 of a reply), when they are all on one
    bus. Whatever stays unmapped is one issue naming the channel and the fix.
    """
    names = [b for b, _ in buses]
    by_uri = {uri.split(":", 1)[-1]: b for b, uri in buses}
    base = CHANNEL_BASE.get(Path(log.can_file).suffix.lower(), 0)
    chans = sorted({f.bus for f in log.frames if f.bus})
    mapping: dict[str, str] = {}
    how: dict[str, str] = {}
    split = {c for c in chans if (explicit or {}).get(c) == SPLIT_BY_NODE
             or (c == ANY_CHANNEL and c not in (explicit or {}) and c not in names)}
    for c in chans:
        if c in split:
            continue
        if explicit and c in explicit:
            mapping[c], how[c] = explicit[c], "--bus-map"
        elif c in names:
            mapping[c] = c
        elif c in by_uri:
            mapping[c], how[c] = by_uri[c], "bus uri"
        elif c.isdigit() and 0 <= int(c) - base < len(names):
            mapping[c], how[c] = names[int(c) - base], "[[can.bus]] order"
    if explicit:
        unused = sorted(set(explicit) - set(chans))
        if unused:
            log.issues.append(LogIssue(log.can_file, "", "--bus-map: no channel "
                                       f"{', '.join(map(repr, unused))} in this log (channels: "
                                       f"{', '.join(map(repr, chans)) or 'none'})"))
    if split:
        log.issues.append(LogIssue(log.can_file, "", f"channel(s) {', '.join(map(repr, sorted(split)))} "
                                   "split across the buses by node id (the bus with a motor of that id)"))
    for c in chans:
        if c not in mapping and c not in split:
            log.issues.append(LogIssue(log.can_file, "", f"channel {c!r} is not a configured bus (buses: "
                                       f"{', '.join(names)}): pass --bus-map {c}=BUS"))
    moved = {c: b for c, b in mapping.items() if b != c}
    if moved:
        log.issues.append(LogIssue(log.can_file, "", "channels mapped to buses: " + ", ".join(
            f"{c}->{b} ({how[c]})" for c, b in moved.items())))
    unnamed = 0
    out: list[CanFrame] = []
    for f in log.frames:
        if f.bus and f.bus not in split:
            b = mapping.get(f.bus, f.bus)
        else:
            cands = {m.bus for m in frame_nodes(motors, f.arbitration_id, f.data, f.is_rx)}
            b = next(iter(cands)) if len(cands) == 1 else ""
            unnamed += not f.bus
        out.append(f if b == f.bus else dataclasses.replace(f, bus=b))
    log.frames = out
    if unnamed:
        log.issues.append(LogIssue(log.can_file, "", f"{unnamed} frames carry no channel (the format does "
                                   "not record it): bus taken from the motor each frame belongs to; "
                                   "rx/tx as the format records it"))



MAX_TIMESTAMP_S = 1e11          # ~3000 years of epoch seconds: anything beyond is a damaged stamp


def _read_can_csv(p: Path, clock_offset_ns: int) -> tuple[list[CanFrame], list[LogIssue]]:
    """python-can's CSV format (``timestamp,arbitration_id,extended,remote,error,dlc,data``, data
    base64), one line at a time: a bad line is one issue, not the rest of the file."""
    import base64
    import binascii

    frames: list[CanFrame] = []
    issues: list[LogIssue] = []
    lines = _open_text(p).splitlines()
    for no, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        try:
            ts, ident, _ext, remote, error, dlc, data = line.split(",")
            t = float(ts)
            if not math.isfinite(t) or abs(t) > MAX_TIMESTAMP_S:
                raise ValueError(f"time stamp {ts!r}")
            payload = base64.b64decode(data, validate=True)
            arb = int(ident, 16)
            if not 0 <= arb <= CAN_ERR_MASK or not 0 <= int(dlc) <= 64 or len(payload) > 64:
                raise ValueError("id, dlc or payload out of range")
        except (ValueError, binascii.Error) as exc:
            issues.append(LogIssue(p.name, f"line {no}", f"not a python-can CSV row ({exc}): {line[:80]!r}"))
            continue
        frames.append(CanFrame(round(t * 1e6) * 1000 - clock_offset_ns, "", arb, payload, True, no,
                               remote == "1", error == "1", direction_known=False))
    return frames, issues


def _read_can_other(p: Path, clock_offset_ns: int) -> tuple[list[CanFrame], list[LogIssue]]:
    import can

    if p.suffix.lower() == ".csv":
        return _read_can_csv(p, clock_offset_ns)

    frames: list[CanFrame] = []
    issues: list[LogIssue] = []
    reader: Any = None
    try:
        if p.suffix.lower() == ".blf":
            from drivers.blf_reader import BoundedBLFReader

            reader = BoundedBLFReader(p)      # python-can's own would expand containers without limit
        else:
            reader = can.LogReader(str(p))
        for n, msg in enumerate(reader, start=1):
            if not math.isfinite(msg.timestamp) or abs(msg.timestamp) > MAX_TIMESTAMP_S:
                issues.append(LogIssue(p.name, f"message {n}", f"time stamp {msg.timestamp!r}: skipped"))
                continue
            wall_ns = round(msg.timestamp * 1e6) * 1000
            chan = "" if msg.channel is None else str(msg.channel)
            frames.append(CanFrame(wall_ns - clock_offset_ns, chan, msg.arbitration_id,
                                   bytes(msg.data), bool(msg.is_rx), n, bool(msg.is_remote_frame),
                                   bool(msg.is_error_frame)))
    except Exception as exc:  # python-can raises assorted errors on corrupt binary files
        issues.append(LogIssue(p.name, f"message {len(frames) + 1}",
                               f"unreadable from here on ({type(exc).__name__}: {exc})"))
    skipped = getattr(reader, "skipped", 0)
    if skipped:
        issues.append(LogIssue(p.name, "", f"{skipped} damaged BLF object(s) or container(s) skipped"))
    if getattr(reader, "capped", False):
        issues.append(LogIssue(p.name, f"message {len(frames) + 1}", f"expands beyond "
                               f"{reader.budget_bytes} bytes ({p.stat().st_size} bytes on disk): "
                               "stopped there (a decompression bomb, or a BLF this reader will not hold)"))
    return frames, issues


# -------------------------------------------------------------- MAVLink ---
def _mav_parser() -> Any:
    from pymavlink.dialects.v20 import common as mavlink2

    return mavlink2.MAVLink(None)


def _frame_len(buf: bytes | bytearray, o: int) -> int | None:
    """Length of the MAVLink frame starting at ``buf[o]``, or None if there is no start byte."""
    stx = buf[o]
    if stx == MAVLINK2_STX:
        if o + 2 >= len(buf):
            return MAVLINK2_OVERHEAD_BYTES
        n = MAVLINK2_OVERHEAD_BYTES + buf[o + 1]
        return n + MAVLINK2_SIGNATURE_BYTES if buf[o + 2] & MAVLINK_IFLAG_SIGNED else n
    if stx == MAVLINK1_STX:
        return MAVLINK1_OVERHEAD_BYTES + (buf[o + 1] if o + 1 < len(buf) else 0)
    return None


def _decode(parser: Any, raw: bytes) -> tuple[Any, str]:
    try:
        return parser.decode(bytearray(raw)), ""
    except Exception as exc:  # pymavlink raises MAVError (and others) on bad CRC / unknown id
        return None, str(exc) or type(exc).__name__


def read_tlog(path: str | Path, clock_offset_ns: int = 0) -> tuple[list[MavRecord], list[LogIssue]]:
    """Records of a ``.tlog`` (8-byte BE µs stamp + MAVLink frame); corrupt spans are skipped.

    Records are read back to back. A whole frame that fails to decode (bad CRC) but is
    followed by a sound record is kept with ``msg=None`` (it was received like that).
    Otherwise the reader resynchronises: from just after the last *verified* record (a
    known message whose CRC checked; frames of unknown ids cannot be verified, so a run of
    them right before the failure is discarded as probable garbage) it looks for the next
    offset holding a frame of a known message with a good CRC that is followed by another
    sound record or the end of the file. Each skipped span is one :class:`LogIssue` with
    its byte offset; a record cut off at the end of the file is reported as truncated.
    """
    p = Path(path)
    try:
        buf = p.read_bytes()
    except OSError as exc:
        raise LogFormatError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    parser = _mav_parser()
    out: list[MavRecord] = []
    issues: list[LogIssue] = []
    unverified: list[int] = []       # indices in ``out`` of the current run of unknown-id frames
    o = 0
    while o < len(buf):
        rec, why = _record_at(buf, o, parser)
        if rec is not None:
            us, raw, msg = rec
            if _verified(msg):
                unverified.clear()
            else:
                unverified.append(len(out))
            out.append(MavRecord(us * 1000 - clock_offset_ns, raw, msg, o))
            o += TLOG_STAMP.size + len(raw)
            continue
        bad = _bad_frame_at(buf, o)
        if bad is not None and _boundary_ok(buf, o + TLOG_STAMP.size + len(bad[1]), parser):
            # A whole frame that does not decode (bad CRC) where the next record is sound: it
            # was received like this, so keep it (the re-run feeds it to the IMU too).
            us, raw = bad
            out.append(MavRecord(us * 1000 - clock_offset_ns, raw, None, o))
            issues.append(LogIssue(p.name, f"offset {o}", f"{why} (kept: recorded as received)"))
            unverified.clear()
            o += TLOG_STAMP.size + len(raw)
            continue
        if unverified:                   # the unknown-id frames before this were probably junk too
            o = out[unverified[0]].offset
            del out[unverified[0]:]
            unverified.clear()
            why = "unverifiable frames followed by a corrupt record"
        nxt = _resync(buf, o + 1, parser)
        if why == "truncated" and nxt is None:
            issues.append(LogIssue(p.name, f"offset {o}", f"truncated record ({len(buf) - o} bytes left; "
                                   "file cut short?)"))
            break
        if why == "truncated":
            why = "record runs past the end of the file"
        skipped = (nxt if nxt is not None else len(buf)) - o
        issues.append(LogIssue(p.name, f"offset {o}", f"{why}; skipped {skipped} bytes"))
        if nxt is None:
            break
        o = nxt
    return out, issues


def _verified(msg: Any) -> bool:
    """A message of a known id (its CRC, with CRC_EXTRA, was checked by the parser)."""
    return not type(msg).__name__.endswith("_unknown")


def _record_at(buf: bytes, o: int, parser: Any) -> tuple[tuple[int, bytes, Any] | None, str]:
    if o + TLOG_STAMP.size >= len(buf):
        return None, "truncated"
    (us,) = TLOG_STAMP.unpack_from(buf, o)
    start = o + TLOG_STAMP.size
    n = _frame_len(buf, start)
    if n is None:
        return None, f"no MAVLink start byte (0x{buf[start]:02X})"
    if start + n > len(buf):
        return None, "truncated"
    raw = bytes(buf[start:start + n])
    msg, err = _decode(parser, raw)
    if msg is None:
        return None, f"undecodable MAVLink frame ({err})"
    return (us, raw, msg), ""


def _bad_frame_at(buf: bytes, o: int) -> tuple[int, bytes] | None:
    """(stamp, frame) when a complete MAVLink frame (by its header length) starts after the stamp."""
    if o + TLOG_STAMP.size + 3 > len(buf):
        return None
    start = o + TLOG_STAMP.size
    n = _frame_len(buf, start)
    if n is None or start + n > len(buf):
        return None
    return TLOG_STAMP.unpack_from(buf, o)[0], bytes(buf[start:start + n])


def _boundary_ok(buf: bytes, o: int, parser: Any) -> bool:
    return o == len(buf) or _record_at(buf, o, parser)[0] is not None


def _resync(buf: bytes, o: int, parser: Any) -> int | None:
    """The next offset holding a verified record followed by a sound record (or the end of the file)."""
    end = len(buf) - TLOG_STAMP.size
    while o < end:
        if buf[o + TLOG_STAMP.size] in (MAVLINK1_STX, MAVLINK2_STX):
            rec, _ = _record_at(buf, o, parser)
            if rec is not None and _verified(rec[2]) and \
                    _boundary_ok(buf, o + TLOG_STAMP.size + len(rec[1]), parser):
                return o
        o += 1
    return None


# ------------------------------------------------------------ telemetry ---
def _cell(text: str) -> Any:
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def read_telemetry(path: str | Path) -> tuple[Telemetry, list[LogIssue]]:
    """The telemetry CSV; rows with the wrong number of cells (or a cut-off last row) are issues."""
    p = Path(path)
    text = _open_text(p)
    issues: list[LogIssue] = []
    terminated = text.endswith("\n")
    lines = text.split("\n")
    if terminated:
        lines.pop()
    if not lines or not lines[0]:
        return Telemetry([], []), ([LogIssue(p.name, "line 1", "empty telemetry file (no header)")]
                                   if text else [])
    head = _find_header(lines)
    if head is None:
        return Telemetry([], []), [LogIssue(p.name, "line 1", "no header row with a 't_ns' column found: "
                                            f"not a telemetry file? {lines[0][:60]!r}")]
    first, columns = head
    if first > 0:
        issues.append(LogIssue(p.name, f"line 1..{first}", f"{first} line(s) of garbage before the header "
                               "skipped"))
    rows: list[dict[str, Any]] = []
    line_nos: list[int] = []
    for no, line in enumerate(lines[first + 1:], start=first + 2):
        if not line:
            continue
        try:
            cells = next(csv.reader([line]))
        except csv.Error as exc:
            issues.append(LogIssue(p.name, f"line {no}", f"unparsable CSV row: {exc}"))
            continue
        last = no == len(lines)
        if len(cells) != len(columns):
            what = "truncated last row (file cut short?)" if last and not terminated else \
                f"expected {len(columns)} cells, found {len(cells)}"
            issues.append(LogIssue(p.name, f"line {no}", f"{what}: {line[:80]!r}"))
            continue
        row = {c: _cell(v) for c, v in zip(columns, cells, strict=True)}
        bad = [c for c in ("t_ns", "cycle") if c in row and not isinstance(row[c], int)]
        if bad:
            issues.append(LogIssue(p.name, f"line {no}", f"column {bad[0]!r}: expected an integer, "
                                   f"found {row[bad[0]]!r}"))
            continue
        if last and not terminated:
            issues.append(LogIssue(p.name, f"line {no}", "last row has no newline (file cut short?); "
                                   "kept because it is complete"))
        rows.append(row)
        line_nos.append(no)
    rows, line_nos = _flag_cells(rows, line_nos, p.name, issues)
    return Telemetry(columns, rows, line_nos), issues


MAX_HEADER_SEARCH = 50    # garbage lines tolerated before the header


def _find_header(lines: list[str]) -> tuple[int, list[str]] | None:
    """(index, columns) of the header: the first line that parses as CSV with a ``t_ns`` column."""
    for i, line in enumerate(lines[:MAX_HEADER_SEARCH]):
        try:
            cols = next(csv.reader([line]))
        except (csv.Error, StopIteration):
            continue
        if "t_ns" in cols:
            return i, cols
    return None


def _flag_cells(rows: list[dict[str, Any]], line_nos: list[int], name: str,
                issues: list[LogIssue]) -> tuple[list[dict[str, Any]], list[int]]:
    """Flag NaN / inf cells; drop (with an issue each) rows out of cycle or time order."""
    nan_first: dict[str, int] = {}
    nan_count = 0
    for r, no in zip(rows, line_nos, strict=True):
        for c, v in r.items():
            if isinstance(v, float) and not math.isfinite(v):
                nan_count += 1
                nan_first.setdefault(c, no)
    if nan_count:
        where = ", ".join(f"{c} (line {n})" for c, n in list(nan_first.items())[:4])
        issues.append(LogIssue(name, f"line {min(nan_first.values())}", f"{nan_count} non-finite cell(s) "
                               f"(NaN/inf), first in {where}"))
    keep: list[dict[str, Any]] = []
    keep_nos: list[int] = []
    for r, no in zip(rows, line_nos, strict=True):
        prev = keep[-1] if keep else None
        if prev is not None and _before(r, prev):
            issues.append(LogIssue(name, f"line {no}", f"out of order (cycle {r.get('cycle')}, t_ns "
                                   f"{r.get('t_ns')} after cycle {prev.get('cycle')}, t_ns "
                                   f"{prev.get('t_ns')}): dropped"))
            continue
        keep.append(r)
        keep_nos.append(no)
    return keep, keep_nos


def _before(r: dict[str, Any], prev: dict[str, Any]) -> bool:
    """Row ``r`` does not come after ``prev`` (by t_ns, or by cycle number)."""
    t, tp = r.get("t_ns"), prev.get("t_ns")
    c, cp = r.get("cycle"), prev.get("cycle")
    return (isinstance(t, int) and isinstance(tp, int) and t < tp) or \
        (isinstance(c, int) and isinstance(cp, int) and c <= cp)


# ---------------------------------------------------------------- meta ---
def read_meta(path: str | Path) -> tuple[dict[str, Any], list[LogIssue]]:
    """``meta.json`` as a dict ({} with an issue when missing or corrupt)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        return {}, [LogIssue(p.name, "", f"cannot read: {exc.strerror or exc}")]
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        return {}, [LogIssue(p.name, f"line {line}", f"byte 0x{raw[exc.start]:02x} at offset {exc.start} is "
                             "not UTF-8: metadata ignored (times as recorded, no config/DBC check)")]
    if not text.strip():
        return {}, [LogIssue(p.name, "", "empty: metadata ignored (times as recorded, no config/DBC check)")]
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        return {}, [LogIssue(p.name, f"line {exc.lineno}", f"not valid JSON: {exc.msg}; metadata ignored")]
    except RecursionError:
        return {}, [LogIssue(p.name, "", "not valid JSON: nested too deeply; metadata ignored")]
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        return (_checked_meta(meta, p.name, [])[0] if isinstance(meta, dict) else {}), [
            LogIssue(p.name, "", f"not an {FORMAT_NAME} metadata file (format = "
                     f"{meta.get('format') if isinstance(meta, dict) else None!r})")]
    return _checked_meta(meta, p.name, [])


# Keys of meta.json the readers rely on, and the type each must have.
META_TYPES: dict[str, type | tuple[type, ...]] = {
    "clock_offset_ns": int, "first_t_ns": int, "last_t_ns": int, "config": dict, "dbc": dict,
    "law": str, "flight_id": str, "telemetry_columns": list, "buses": list}


def _checked_meta(meta: dict[str, Any], name: str, issues: list[LogIssue]) -> tuple[dict[str, Any],
                                                                                    list[LogIssue]]:
    """``meta`` without the keys whose value has the wrong type (one issue each)."""
    out = dict(meta)
    for key, typ in META_TYPES.items():
        v = out.get(key)
        if key in out and v is not None and (not isinstance(v, typ) or isinstance(v, bool)):
            issues.append(LogIssue(name, key, f"expected {getattr(typ, '__name__', typ)}, found {v!r:.60}; "
                                   "ignored"))
            del out[key]
    return out, issues


# ---------------------------------------------------------------- flight ---
@dataclass
class FlightLog:
    """Everything in one flight directory (or one file of it)."""

    path: Path
    meta: dict[str, Any] = field(default_factory=dict)
    frames: list[CanFrame] = field(default_factory=list)
    mavlink: list[MavRecord] = field(default_factory=list)
    telemetry: Telemetry = field(default_factory=lambda: Telemetry([], []))
    issues: list[LogIssue] = field(default_factory=list)
    files: list[str] = field(default_factory=list)
    can_file: str = CAN_LOG_NAME          # the CAN log's file name, for messages

    @property
    def clock_offset_ns(self) -> int:
        v = self.meta.get("clock_offset_ns", 0)
        return v if isinstance(v, int) else 0

    def tx_frames(self) -> list[CanFrame]:
        return [f for f in self.frames if not f.is_rx]

    def rx_frames(self) -> list[CanFrame]:
        return [f for f in self.frames if f.is_rx]


def resolve_flight(path: str | Path) -> Path:
    """A flight directory, a flight root (→ its newest flight) or a single log file."""
    p = Path(path)
    if not p.exists():
        raise LogFormatError(f"{p}: no such file or directory")
    if not (p.is_file() or p.is_dir()):      # a FIFO or a device: reading it would block or never end
        raise LogFormatError(f"{p}: expected a flight directory or a log file, found a FIFO or device")
    if p.is_dir() and not (p / META_NAME).exists() and not (p / CAN_LOG_NAME).exists():
        flights = list_flights(p)
        if not flights:
            raise LogFormatError(f"{p}: neither a flight directory (no {META_NAME}, no {CAN_LOG_NAME}) "
                                 "nor a directory of flights")
        return flights[-1]
    return p


def load_flight(path: str | Path) -> FlightLog:
    """Read a flight directory or one of its files; problems are collected in ``issues``.

    A CAN log in any format inside a flight directory (next to meta.json and mavlink.tlog, e.g. the
    flight's can.log converted to .blf) is read with that directory's meta.json, mavlink.tlog and
    telemetry.csv in place of its can.log, so it can be re-run."""
    p = resolve_flight(path)
    if p.is_file():
        if _is_can_file(p) and (p.parent / META_NAME).is_file() and (p.parent / TLOG_NAME).is_file():
            return _load_dir(p.parent, p)
        return _load_file(p)
    return _load_dir(p, p / CAN_LOG_NAME)


def _is_can_file(p: Path) -> bool:
    suffix = p.suffix.lower()
    return suffix == ".log" or (suffix in CAN_OTHER_SUFFIXES and (suffix != ".csv" or is_can_csv(p)))


def _load_dir(p: Path, can_path: Path) -> FlightLog:
    log = FlightLog(p)
    if (p / META_NAME).exists():
        log.meta, iss = read_meta(p / META_NAME)
        log.issues += iss
    else:
        log.issues.append(LogIssue(META_NAME, "", "missing: times are taken as recorded, no config/DBC "
                                   "check"))
    off = log.clock_offset_ns
    if can_path.exists():
        log.frames, iss = read_can_log(can_path, off)
        log.issues += iss
        log.can_file = can_path.name
        log.files.append(can_path.name)
    else:
        log.issues.append(LogIssue(CAN_LOG_NAME, "", "missing: no CAN frames recorded"))
    if (p / TLOG_NAME).exists():
        log.mavlink, iss = read_tlog(p / TLOG_NAME, off)
        log.issues += iss
        log.files.append(TLOG_NAME)
        if not log.mavlink and not iss:
            log.issues.append(LogIssue(TLOG_NAME, "", "empty: no IMU messages recorded"))
    else:
        log.issues.append(LogIssue(TLOG_NAME, "", "missing: no IMU messages recorded"))
    if (p / TELEMETRY_NAME).exists():
        log.telemetry, iss = read_telemetry(p / TELEMETRY_NAME)
        log.issues += iss
        log.files.append(TELEMETRY_NAME)
    fid = log.meta.get("flight_id")
    if isinstance(fid, str) and fid.startswith(FLIGHT_PREFIX) and p.name.startswith(FLIGHT_PREFIX) \
            and fid != p.name:
        log.issues.append(LogIssue(META_NAME, "flight_id", f"from flight {fid!r}, not {p.name!r}: its "
                                   "clock offset and config may not belong to these logs"))
    clean_timeline(log)
    return log


ORDER_TOLERANCE_NS = 1_000_000          # a line this much out of order is still taken as in order
TIMELINE_MARGIN_NS = 1_000_000_000      # frames this far outside the telemetry's time span are dropped
CLOCK_MISMATCH_NS = 10_000_000_000      # a log this far from the telemetry: its clock offset is wrong


def _longest_in_order(ts: list[int]) -> list[int]:
    """Indices of a longest non-decreasing subsequence of ``ts`` (patience sorting, O(n log n)):
    the most lines that can be in time order, so k bad time stamps cost at most k lines."""
    tails: list[int] = []          # tails[k]: smallest last time of an ordered run of length k + 1
    tail_at: list[int] = []        # ... and the index holding it
    prev = [-1] * len(ts)
    for i, t in enumerate(ts):
        k = bisect.bisect_right(tails, t)
        prev[i] = tail_at[k - 1] if k else -1
        if k == len(tails):
            tails.append(t)
            tail_at.append(i)
        else:
            tails[k], tail_at[k] = t, i
    out: list[int] = []
    i = tail_at[-1] if tail_at else -1
    while i >= 0:
        out.append(i)
        i = prev[i]
    return out[::-1]


def _in_order(items: list[Any], t_of: Any, where_of: Any, fname: str, issues: list[LogIssue]) -> list[Any]:
    """``items`` without the lines out of time order, each dropped with an issue naming the line.

    The lines kept are a longest run in time order (:func:`_longest_in_order`), plus any line
    within ``ORDER_TOLERANCE_NS`` of the kept lines around it (jitter, not disorder): one bad time
    stamp, or two in a row, costs those lines and no other."""
    ts = [t_of(x) for x in items]
    spine = _longest_in_order(ts)
    if len(spine) == len(items):
        return items
    keep_idx = set(spine)
    kept: list[Any] = []
    j = 0                              # spine[j] is the next kept line at or after i
    for i, x in enumerate(items):
        while j < len(spine) and spine[j] < i:
            j += 1
        if i in keep_idx:
            kept.append(x)
            continue
        t = ts[i]
        before = ts[spine[j - 1]] if j > 0 else None
        after = ts[spine[j]] if j < len(spine) else None
        if before is not None and t < before - ORDER_TOLERANCE_NS:
            issues.append(LogIssue(fname, where_of(x), f"time {t * 1e-9:.6f} s is before the previous line's "
                                   f"{before * 1e-9:.6f} s (out of order): dropped"))
        elif after is not None and t > after + ORDER_TOLERANCE_NS:
            issues.append(LogIssue(fname, where_of(x), f"time {t * 1e-9:.6f} s is after the next line's "
                                   f"{after * 1e-9:.6f} s (out of order): dropped"))
        else:
            kept.append(x)
    return kept


def _in_order_per_bus(frames: list[CanFrame], fname: str, issues: list[LogIssue]) -> list[CanFrame]:
    """:func:`_in_order` judged on each bus's own frames: ``candump -l`` on several interfaces writes
    each socket's frames in time order but interleaves the sockets as it reads them, so frames of
    different buses may step back in time without anything being wrong."""
    by_bus: dict[str, list[CanFrame]] = {}
    for f in frames:
        by_bus.setdefault(f.bus, []).append(f)
    if len(by_bus) <= 1:
        return _in_order(frames, lambda f: f.t_ns, lambda f: f"line {f.line}", fname, issues)
    kept: set[int] = set()
    for group in by_bus.values():
        ordered = _in_order(group, lambda f: f.t_ns, lambda f: f"line {f.line}", fname, issues)
        kept.update(id(f) for f in ordered)
    return [f for f in frames if id(f) in kept]


def _shift_frames(frames: list[CanFrame], d_ns: int) -> list[CanFrame]:
    return [dataclasses.replace(f, t_ns=f.t_ns - d_ns) for f in frames]


def _offset_wrong(times_ns: list[int], lo_ns: int, hi_ns: int) -> bool:
    """A log (in time order) whose clock offset cannot be the telemetry's: its first line is more
    than :data:`CLOCK_MISMATCH_NS` away, or most of its lines lie outside the telemetry's time span
    (a meta.json from a flight flown a second or more apart: dropping the lines outside the span
    would leave a fraction of the flight, or nothing). A log recorded with the telemetry has nearly
    every line inside the span, and a few wild lines cannot shift it: they are a minority."""
    if not lo_ns - CLOCK_MISMATCH_NS <= times_ns[0] <= hi_ns + CLOCK_MISMATCH_NS:
        return True
    outside = sum(1 for t in times_ns if not lo_ns <= t <= hi_ns)
    return 2 * outside > len(times_ns)


def clean_timeline(log: FlightLog) -> None:
    """Drop CAN / MAVLink lines out of time order; when the telemetry gives the flight's time span,
    realign a log whose clock offset is obviously wrong (meta.json missing or from another flight)
    and drop the lines outside the span (± :data:`TIMELINE_MARGIN_NS`). Each drop is an issue with
    file and line / offset, so one bad line cannot stretch or shift the whole flight."""
    iss = log.issues
    log.frames = _in_order_per_bus(log.frames, log.can_file, iss)
    log.mavlink = _in_order(log.mavlink, lambda m: m.t_ns, lambda m: f"offset {m.offset}", TLOG_NAME, iss)
    ts = [r["t_ns"] for r in log.telemetry.rows if isinstance(r.get("t_ns"), int)]
    if not ts:
        return
    lo, hi = min(ts), max(ts)
    a, b = lo - TIMELINE_MARGIN_NS, hi + TIMELINE_MARGIN_NS
    shift: int | None = None
    if log.frames and _offset_wrong([f.t_ns for f in log.frames], lo, hi):
        shift = (log.frames[0].t_ns - lo) // 1000 * 1000
        log.frames = _shift_frames(log.frames, shift)
        iss.append(LogIssue(log.can_file, "", f"its times are {shift * 1e-9:.3f} s away from "
                            f"{TELEMETRY_NAME}'s (clock_offset_ns in {META_NAME} missing or from another "
                            "flight): aligned its first frame to the first telemetry row"))
    if log.mavlink and _offset_wrong([m.t_ns for m in log.mavlink], lo, hi):
        d = shift if shift is not None else (log.mavlink[0].t_ns - lo) // 1000 * 1000
        log.mavlink = [dataclasses.replace(m, t_ns=m.t_ns - d) for m in log.mavlink]
        iss.append(LogIssue(TLOG_NAME, "", f"its times are {d * 1e-9:.3f} s away from {TELEMETRY_NAME}'s: "
                            "shifted by that much"))
    out = [f for f in log.frames if not a <= f.t_ns <= b]
    for f in out:
        iss.append(LogIssue(log.can_file, f"line {f.line}", f"time {f.t_ns * 1e-9:.6f} s is outside the "
                            f"telemetry's {lo * 1e-9:.3f}..{hi * 1e-9:.3f} s (more than "
                            f"{TIMELINE_MARGIN_NS * 1e-9:g} s): dropped"))
    if out:
        log.frames = [f for f in log.frames if a <= f.t_ns <= b]
    mout = [m for m in log.mavlink if not a <= m.t_ns <= b]
    for m in mout:
        iss.append(LogIssue(TLOG_NAME, f"offset {m.offset}", f"time {m.t_ns * 1e-9:.6f} s is outside the "
                            f"telemetry's {lo * 1e-9:.3f}..{hi * 1e-9:.3f} s: dropped"))
    if mout:
        log.mavlink = [m for m in log.mavlink if a <= m.t_ns <= b]


def _load_file(p: Path) -> FlightLog:
    log = FlightLog(p.parent)
    meta_path = p.parent / META_NAME
    if meta_path.exists():
        meta, _ = read_meta(meta_path)
        log.meta = meta
    off = log.clock_offset_ns
    suffix = p.suffix.lower()
    if _is_can_file(p):
        log.frames, log.issues = read_can_log(p, off)
        log.can_file = p.name
        if not meta_path.exists() or not (p.parent / TLOG_NAME).exists():
            log.issues.append(LogIssue(p.name, "", "a CAN log on its own: no meta.json (times as recorded, "
                                       "no config/DBC check), no mavlink.tlog (--rerun needs the IMU log)"))
    elif suffix == ".tlog":
        log.mavlink, log.issues = read_tlog(p, off)
    elif suffix == ".csv":
        log.telemetry, log.issues = read_telemetry(p)
    elif suffix == ".json":
        log.meta, log.issues = read_meta(p)
    else:
        raise LogFormatError(f"{p}: unknown log file type {p.suffix!r} (expected a CAN log .log .asc .blf "
                             ".trc .csv .mf4, .tlog, telemetry .csv or meta.json)")
    log.files.append(p.name)
    clean_timeline(log)
    return log
