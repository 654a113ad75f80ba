"""One recorded flight as one MCAP file, for Foxglove Studio and PlotJuggler.

:func:`write_mcap` takes a decoded flight (:func:`firmware_py.replay.decode_flight`) and writes
every record of it, JSON-encoded with a JSON schema per channel, in time order:

==============================  ====================================================================
topic                           one message per
==============================  ====================================================================
``/agro/telemetry``             control cycle: the ``telemetry.csv`` row (state, fault, attitude,
                                estimate, body command, actuator torques, steering, saturation
                                scale, limit flags, overruns, IMU age, hub wheel speeds);
                                non-finite numbers are ``null``
``/agro/state``                 state change (``from``, ``to``, ``fault``)
``/can/{bus}/raw``              CAN frame on that bus: id, dlc, data (hex), direction, flags
``/can/{bus}/{motor}/{msg}``    CAN frame that decoded: its signals by the project's DBC (ODrive's
                                official CANSimple names, e.g. ``Input_Torque``) or by
                                :mod:`drivers.mit` for CubeMars AK frames; ``/can/{bus}/node{N}/…``
                                when no configured motor has that node
``/can/{bus}/errors``           error frame or failed send
``/mavlink/{TYPE}``             MAVLink message as received (``ATTITUDE``, ``HIGHRES_IMU``, …)
==============================  ====================================================================

Time: every record carries the flight's monotonic time (the firmware clock, ``t_ns`` of the
logs) as ``log_time``; ``publish_time`` is the receive time, which the recorder stamped
when the firmware took the input (so it equals ``log_time``; a MAVLink sample's own time is in
its ``time_boot_ms`` / ``time_usec`` field). ``meta.json:clock_offset_ns`` maps both to wall-clock
time and is in the metadata record ``flight``; the config snapshot is the metadata record
``config`` (TOML text), so the file alone says what flew.

Schemas are inferred from the values each channel carries (numbers, strings, arrays), so a
foreign CAN log or a future telemetry column needs no table here; every message validates
against its channel's schema (``tests/test_mcap_log.py``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_py.config import config_to_toml
from firmware_py.errors import LogFormatError
from firmware_py.replay import Decoded, Event

TELEMETRY_TOPIC = "/agro/telemetry"
STATE_TOPIC = "/agro/state"
MCAP_PROFILE = ""          # no ROS profile: plain JSON channels
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"


@dataclass
class McapSummary:
    """What :func:`write_mcap` wrote: messages per topic, and the file."""

    path: Path
    messages: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.messages.values())


def _clean(v: Any) -> Any:
    """A JSON value: non-finite floats → None (JSON has no NaN), tuples → lists, bytes → hex."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, bytes | bytearray):
        return bytes(v).hex()
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    return str(v)


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "boolean"
    if isinstance(v, int):
        return "integer"
    if isinstance(v, float):
        return "number"
    if isinstance(v, list):
        return "array"
    return "string"


class _SchemaBuilder:
    """The JSON schema of one channel, widened by every message it carries."""

    def __init__(self, title: str) -> None:
        self.title = title
        self.types: dict[str, set[str]] = {}
        self.seen: dict[str, int] = {}
        self.messages = 0

    def add(self, msg: dict[str, Any]) -> None:
        self.messages += 1
        for k, v in msg.items():
            self.types.setdefault(k, set()).add(_json_type(v))
            self.seen[k] = self.seen.get(k, 0) + 1

    def schema(self) -> dict[str, Any]:
        props: dict[str, Any] = {}
        for k, ts in self.types.items():
            if "number" in ts:
                ts = (ts - {"integer"}) | {"number"}
            kinds = sorted(ts)
            props[k] = {"type": kinds[0] if len(kinds) == 1 else kinds}
        return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": self.title,
                "type": "object", "properties": props,
                "required": sorted(k for k, n in self.seen.items() if n == self.messages)}


@dataclass
class _Record:
    topic: str
    t_ns: int
    msg: dict[str, Any]


def _topic_part(text: str) -> str:
    """A name safe inside a topic path (no '/' or spaces)."""
    out = "".join(c if (c.isalnum() or c in "_-.") else "_" for c in text)
    return out or "_"


def can_topic(e: Event) -> str:
    """The decoded-signal topic of a CAN event."""
    who = e.motor or (f"node{e.node}" if e.node is not None else "unknown")
    return f"/can/{_topic_part(e.bus)}/{_topic_part(who)}/{_topic_part(e.message)}"


def _can_records(e: Event) -> Iterator[_Record]:
    bus = _topic_part(e.bus)
    ident = e.arbitration_id if e.arbitration_id is not None else -1
    data = bytes.fromhex(e.data_hex) if e.data_hex else b""
    raw = {"id": ident, "dlc": len(data), "data": e.data_hex, "direction": e.direction,
           "is_error": e.message in ("ERROR_FRAME", "SEND_FAILED"),
           "is_remote": bool(e.signals.get("remote_request")) if e.message != "ERROR_FRAME" else False,
           "message": e.message, "motor": e.motor}
    yield _Record(f"/can/{bus}/raw", e.t_ns, raw)
    if e.message in ("ERROR_FRAME", "SEND_FAILED"):
        yield _Record(f"/can/{bus}/errors", e.t_ns, {"message": e.message, "direction": e.direction,
                                                      **{k: _clean(v) for k, v in e.signals.items()}})
    elif e.signals and not e.signals.get("remote_request"):
        yield _Record(can_topic(e), e.t_ns, {k: _clean(v) for k, v in e.signals.items()})


def _records(dec: Decoded) -> Iterator[_Record]:
    for e in dec.events:
        if e.source == "can":
            yield from _can_records(e)
        elif e.source == "mavlink":
            msg = {k: _clean(v) for k, v in e.signals.items()}
            if e.message == "BAD_DATA":
                msg = {"data": e.data_hex}
            yield _Record(f"/mavlink/{_topic_part(e.message)}", e.t_ns, msg)
        elif e.source == "state":
            yield _Record(STATE_TOPIC, e.t_ns, {k: _clean(v) for k, v in e.signals.items()})
    for row in dec.log.telemetry.rows:
        t = row.get("t_ns")
        if isinstance(t, int):
            yield _Record(TELEMETRY_TOPIC, t, {k: _clean(v) for k, v in row.items()})


def _metadata(dec: Decoded) -> dict[str, dict[str, str]]:
    meta = dec.log.meta
    out: dict[str, dict[str, str]] = {}
    snap = meta.get("config")
    if isinstance(snap, dict):
        try:
            out["config"] = {"toml": config_to_toml(snap)}
        except ValueError:
            out["config"] = {"json": json.dumps(snap, default=str)}
    rest = {k: v for k, v in meta.items() if k != "config"}
    out["flight"] = {k: (v if isinstance(v, str) else json.dumps(v, default=str)) for k, v in rest.items()}
    out["flight"]["source"] = str(dec.log.path)
    return out


def write_mcap(dec: Decoded, out: str | Path) -> McapSummary:
    """Write ``dec`` to ``out`` (one MCAP file, chunked, zstd/lz4 as the mcap library chooses).

    Records are sorted by time (stable: a cycle's frames keep their logged order), which is
    what an MCAP reader's time-ordered iteration and Foxglove's timeline expect.
    """
    from mcap.writer import Writer

    records = sorted(_records(dec), key=lambda r: r.t_ns)
    schemas: dict[str, _SchemaBuilder] = {}
    for r in records:
        schemas.setdefault(r.topic, _SchemaBuilder(r.topic)).add(r.msg)
    path = Path(out)
    summary = McapSummary(path)
    try:
        fh = path.open("wb")
    except OSError as exc:
        raise LogFormatError(f"--mcap {out}: cannot write: {exc.strerror or exc}") from exc
    with fh:
        w = Writer(fh)
        w.start(profile=MCAP_PROFILE, library="agro-firmware")
        channel: dict[str, int] = {}
        for topic, sb in schemas.items():
            sid = w.register_schema(name=topic, encoding=SCHEMA_ENCODING,
                                    data=json.dumps(sb.schema()).encode())
            channel[topic] = w.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=sid)
        seq: dict[str, int] = {}
        for r in records:
            n = seq.get(r.topic, 0)
            t = max(0, r.t_ns)
            w.add_message(channel[r.topic], log_time=t, publish_time=t, sequence=n,
                          data=json.dumps(r.msg, separators=(",", ":"), allow_nan=False).encode())
            seq[r.topic] = n + 1
        for name, data in _metadata(dec).items():
            w.add_metadata(name, data)
        w.finish()
    summary.messages = seq
    return summary


def read_mcap(path: str | Path) -> Iterable[tuple[str, int, int, dict[str, Any]]]:
    """(topic, log_time, publish_time, message) of every message, in file order (for checks)."""
    from mcap.reader import make_reader

    with Path(path).open("rb") as fh:
        for _schema, ch, msg in make_reader(fh).iter_messages():
            yield ch.topic, msg.log_time, msg.publish_time, json.loads(msg.data)


MCAP_FILE_NAME = "flight.mcap"
LOG_FORMATS = ("standard", "mcap")   # agro run --log-format: the standard files, or those plus flight.mcap


def export_flight(flight_dir: str | Path, out: str | Path | None = None) -> McapSummary:
    """The flight directory ``flight_dir`` (as :func:`drivers.logreader.load_flight` reads it) as
    ``flight_dir/flight.mcap`` (or ``out``), decoded with the recorded config. Runs after the
    flight, off the loop: ``agro run --log-format mcap`` calls it once the recorder is closed."""
    from drivers.logreader import load_flight
    from firmware_py.replay import decode_flight

    log = load_flight(flight_dir)
    dec = decode_flight(log)
    return write_mcap(dec, out if out is not None else Path(flight_dir) / MCAP_FILE_NAME)
