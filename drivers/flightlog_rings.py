"""The recorder's real-time rings and the wire format that ships their contents to the encoder.

The loop's producers (:meth:`drivers.flightlog.FlightRecorder.can_frame`, ``mavlink``,
``cycle``) copy into fixed-size arrays and one ``bytearray`` per ring: single producer, single
consumer, ``head`` written by the producer only, ``tail`` by the consumer only, nothing
allocated. The shipping thread packs the pending slots into messages: a header
``<payload bytes u32, kind u8>`` (:data:`MSG_HEADER`), then the payload:

- ``MSG_SCHEMA``: JSON ``{"buses": [...], "columns": [...] | null, "enums": [...]}``;
- ``MSG_FRAMES``: count u32, then per ring column the slice as raw arrays (``t_ns`` q, bus
  index H, id I, length B, rx B) and ``MAX_CAN_DATA`` bytes of payload per frame;
- ``MSG_MAV``: count u32, ``t_ns`` q, length H, ``MAX_MAVLINK_BYTES`` per message;
- ``MSG_CYCLES``: count u32, then per column a tag and its values: ``d`` float64 or ``q``
  int64 arrays, or ``j`` a u32 length and a JSON list (text, mixed types);
- ``MSG_CLOSE``: empty, the flight ends.

:func:`unpack_frames`, :func:`unpack_mav` and :func:`unpack_cycles` are the exact inverses
of the packers.
"""

from __future__ import annotations

import enum
import json
import os
import struct
from array import array
from collections.abc import Callable
from typing import Any

from drivers.flightlog_format import MAX_CAN_DATA, cycle_columns
from drivers.mavframe import MAVLINK_MAX_FRAME_BYTES

MAX_MAVLINK_BYTES = MAVLINK_MAX_FRAME_BYTES   # MAVLink2 maximum frame incl. signature

MSG_HEADER = struct.Struct("<IB")
MSG_SCHEMA, MSG_FRAMES, MSG_MAV, MSG_CYCLES, MSG_CLOSE = 1, 2, 3, 4, 9
COUNT = struct.Struct("<I")
COL_FLOAT, COL_INT, COL_JSON = b"d", b"q", b"j"


class FrameRing:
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


class MavRing:
    """Single-producer single-consumer ring of raw MAVLink messages, one maximum-size slot each."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.t_ns = array("q", bytes(8 * n))
        self.length = array("H", bytes(2 * n))
        self.data = bytearray(MAX_MAVLINK_BYTES * n)
        self.head = 0
        self.tail = 0
        self.dropped = 0


class CycleRing:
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


def segments(tail: int, head: int, n: int, limit: int) -> list[tuple[int, int]]:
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


def pack_frames(r: FrameRing, a: int, b: int) -> bytes:
    """Slots [a, b) of the frame ring as a ``MSG_FRAMES`` payload."""
    m = b - a
    return b"".join((COUNT.pack(m), r.t_ns[a:b].tobytes(), r.bus[a:b].tobytes(), r.ident[a:b].tobytes(),
                     r.length[a:b].tobytes(), r.rx[a:b].tobytes(),
                     bytes(r.data[a * MAX_CAN_DATA:b * MAX_CAN_DATA])))


def pack_mav(r: MavRing, a: int, b: int) -> bytes:
    """Slots [a, b) of the MAVLink ring as a ``MSG_MAV`` payload."""
    m = b - a
    return b"".join((COUNT.pack(m), r.t_ns[a:b].tobytes(), r.length[a:b].tobytes(),
                     bytes(r.data[a * MAX_MAVLINK_BYTES:b * MAX_MAVLINK_BYTES])))


def pack_cycles(r: CycleRing, a: int, b: int) -> bytes:
    """Slots [a, b) of the cycle ring as a ``MSG_CYCLES`` payload (each column typed on its own)."""
    parts = [COUNT.pack(b - a)]
    for col in r.cols:
        vals = col[a:b]
        for tag, code in ((COL_FLOAT, "d"), (COL_INT, "q")):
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
            parts += [COL_JSON, COUNT.pack(len(text)), text]
    return b"".join(parts)


def _count_and_arrays(p: bytes, codes: str) -> tuple[int, list[array[int]], int]:
    """The count m at the start of a ``pack_*`` payload, then one array of m items per type code in
    ``codes`` (each ``m · itemsize`` bytes, as ``tobytes`` wrote it), and the offset after them."""
    (m,) = COUNT.unpack_from(p)
    o = COUNT.size
    out: list[array[int]] = []
    for code in codes:
        a = array(code)
        n = a.itemsize * m
        a.frombytes(p[o:o + n])
        out.append(a)
        o += n
    return m, out, o


def unpack_frames(p: bytes) -> tuple[int, array[int], array[int], array[int], bytes, bytes, bytes]:
    """A ``MSG_FRAMES`` payload as (count, t_ns, bus index, id, length, rx, payload bytes), the payload
    of frame i at ``[i * MAX_CAN_DATA, i * MAX_CAN_DATA + length[i])``."""
    m, (ts, bus, ids), o = _count_and_arrays(p, "qHI")
    lens = p[o:o + m]
    o += m
    rxs = p[o:o + m]
    o += m
    return m, ts, bus, ids, lens, rxs, p[o:]


def unpack_mav(p: bytes) -> tuple[int, array[int], array[int], bytes]:
    """A ``MSG_MAV`` payload as (count, t_ns, length, message bytes), message i at
    ``[i * MAX_MAVLINK_BYTES, i * MAX_MAVLINK_BYTES + length[i])``."""
    m, (ts, lens), o = _count_and_arrays(p, "qH")
    return m, ts, lens, p[o:]


def unpack_cycles(p: bytes, n_columns: int) -> tuple[int, list[tuple[bytes, list[Any] | array[Any]]]]:
    """A ``MSG_CYCLES`` payload of ``n_columns`` columns as (rows, [(tag, values) per column])."""
    (m,) = COUNT.unpack_from(p)
    o = COUNT.size
    cols: list[tuple[bytes, list[Any] | array[Any]]] = []
    for _ in range(n_columns):
        tag = p[o:o + 1]
        o += 1
        if tag == COL_JSON:
            (ln,) = COUNT.unpack_from(p, o)
            o += COUNT.size
            cols.append((tag, json.loads(p[o:o + ln])))
            o += ln
            continue
        cols.append((tag, array(tag.decode(), p[o:o + 8 * m])))
        o += 8 * m
    return m, cols


def write_message(fd: int, kind: int, payload: bytes) -> None:
    """One message (header + payload) onto a pipe, however many writes it takes."""
    view = memoryview(MSG_HEADER.pack(len(payload), kind) + payload)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def read_message(f: Any) -> tuple[int, bytes] | None:
    """The next (kind, payload) from a binary stream; None at the end of input."""
    head = _read_exact(f, MSG_HEADER.size)
    if head is None:
        return None
    ln, kind = MSG_HEADER.unpack(head)
    payload = _read_exact(f, ln) if ln else b""
    return None if payload is None else (kind, payload)


def _read_exact(f: Any, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = f.read(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf
