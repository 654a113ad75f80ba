"""Decode a recorded flight: CAN frames → signals (config/agro.dbc), MAVLink, state changes.

:func:`decode_flight` turns a :class:`~drivers.logreader.FlightLog` into a time-ordered
list of :class:`Event` (one per CAN frame, MAVLink message and state change), plus the
problems found (:class:`~drivers.logreader.LogIssue`): unknown frame ids, frames that do
not decode with the DBC, a DBC whose SHA-256 differs from the one recorded in
``meta.json`` (the log is from another DBC), and every reader issue (truncated file,
corrupt line). :func:`filter_events` applies ``--node/--message/--since/--until``;
:func:`format_events` renders ``table``, ``csv`` or ``json``; :func:`plot_flight` draws
commanded vs wire/measured torques, attitude and state.

CAN ids are ODrive CANSimple (``node_id << 5 | cmd``, the registered protocol whose frames the
DBC describes); the DBC declares each message at node 0, so a frame is looked up by its command
and node (the protocol's ``dbc_frame_id`` / ``frame_node``), then named after the
configured motor on that bus with that node id. Frames of a protocol the DBC does not
describe (CubeMars AK, MIT mode) are decoded by that protocol's registered object
(:meth:`drivers.motor_protocol.MotorProtocol.decode`) instead.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers import protocols
from drivers.canid import STANDARD_ID_MAX, error_class_names
from drivers.flightlog_format import DEFAULT_DBC_PATH, dbc_sha256
from drivers.logreader import CanFrame, FlightLog, LogIssue
from drivers.tap import parse_failed_send
from firmware_py.config import Config, MotorConfig, parse_config
from firmware_py.errors import ConfigError, LogFormatError
from firmware_py.limits import actuator_names
from firmware_py.state_machine import FaultCode, State

FORMATS = ("table", "csv", "json")
# the protocol config/agro.dbc describes (frames no other protocol claims are looked up in it)
_DBC = next(p for p in protocols.PROTOCOLS.values() if p.dbc_decoded)
# More undecodable than this fraction of the frames: the log is probably from another DBC.
FOREIGN_DBC_FRACTION = 0.2


@dataclass
class Event:
    """One line of the timeline. ``t_s`` is relative to the start of the flight."""

    t_s: float
    t_ns: int
    source: str                   # "can" | "mavlink" | "state"
    message: str
    bus: str = ""
    direction: str = ""           # "rx" | "tx" for CAN
    node: int | None = None
    motor: str = ""
    arbitration_id: int | None = None
    data_hex: str = ""
    signals: dict[str, Any] = field(default_factory=dict)
    where: str = ""               # file:line / file:offset

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"t_s": round(self.t_s, 6), "t_ns": self.t_ns, "source": self.source,
                             "message": self.message}
        if self.source == "can":
            d.update(bus=self.bus, direction=self.direction, node=self.node, motor=self.motor,
                     id=f"0x{self.arbitration_id:03X}" if self.arbitration_id is not None else None,
                     data=self.data_hex)
        d["signals"] = {k: _json_value(v) for k, v in self.signals.items()}
        if self.where:
            d["where"] = self.where
        return d


def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, int | float | str | bool) or v is None:
        return v
    return str(v)


@dataclass
class Decoded:
    """A flight decoded to events, with the issues found while decoding."""

    log: FlightLog
    events: list[Event]
    issues: list[LogIssue]
    t0_ns: int
    config: Config | None


# ------------------------------------------------------------- decoding ---
class FrameDecoder:
    """CANSimple frame → (message name, node, motor, signals) with a cantools DBC."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC_PATH, motors: Sequence[MotorConfig] = ()) -> None:
        import cantools

        try:
            db = cantools.database.load_file(str(dbc_path), database_format="dbc")
        except (OSError, ValueError) as exc:
            raise LogFormatError(f"{dbc_path}: cannot load the DBC: {exc}") from exc
        except Exception as exc:  # cantools raises its own ParseError types
            raise LogFormatError(f"{dbc_path}: cannot parse the DBC: {exc}") from exc
        if not isinstance(db, cantools.database.can.Database):
            raise LogFormatError(f"{dbc_path}: not a CAN database")
        self.db = db
        self.by_cmd = {m.frame_id: m for m in db.messages}
        # motors whose frames the DBC describes, by (bus, node); the others per (bus, protocol)
        self.motors = {(m.bus, m.node_id): m for m in motors if protocols.of(m).dbc_decoded}
        self.own_decoders: dict[tuple[str, str], list[MotorConfig]] = {}
        for m in motors:
            if not protocols.of(m).dbc_decoded:
                self.own_decoders.setdefault((m.bus, m.protocol), []).append(m)
        self.all_motors = tuple(motors)
        self.sha256 = dbc_sha256(dbc_path)

    def motor(self, bus: str, arbitration_id: int) -> MotorConfig | None:
        return self.motors.get((bus, _DBC.frame_node(arbitration_id, b"", False) or 0))

    def _decode_own(self, f: CanFrame) -> tuple[str, int | None, str, dict[str, Any], str] | None:
        """A frame of a protocol the DBC does not describe (MIT), decoded by that protocol."""
        for (bus, name), motors in self.own_decoders.items():
            if bus != f.bus:
                continue
            d = protocols.protocol(name).decode(motors, f.arbitration_id, f.data, f.is_rx)
            if d is not None:
                return d.message, d.node, d.motor, d.signals, d.error
        return None

    def decode(self, f: CanFrame) -> tuple[str, int | None, str, dict[str, Any], str]:
        """(message, node, motor name, signals, error); error '' when the frame decoded."""
        if f.is_error:
            return error_frame_event(f, self.all_motors)
        if self.own_decoders and not f.is_remote and f.arbitration_id <= STANDARD_ID_MAX:
            decoded = self._decode_own(f)
            if decoded is not None:
                return decoded
        node, cmd = _DBC.frame_node(f.arbitration_id, b"", False), _DBC.dbc_frame_id(f.arbitration_id)
        motor = self.motor(f.bus, f.arbitration_id)
        mname = motor.name if motor is not None else ""
        msg = self.by_cmd.get(cmd)
        if f.arbitration_id > STANDARD_ID_MAX:
            return "?", node, mname, {}, f"29-bit id 0x{f.arbitration_id:08X} is not a CANSimple frame"
        if msg is None:
            return f"cmd 0x{cmd:02X}", node, mname, {}, (f"id 0x{f.arbitration_id:03X} (node {node}, "
                                                          f"cmd 0x{cmd:02X}): command not in the DBC")
        if f.is_remote:
            return msg.name, node, mname, {"remote_request": 1}, ""
        try:
            sig = msg.decode(f.data, decode_choices=True, allow_truncated=False)
        except Exception as exc:  # cantools.DecodeError and struct errors
            return msg.name, node, mname, {}, (f"id 0x{f.arbitration_id:03X} {msg.name}: payload "
                                               f"{f.data.hex()} does not decode ({exc})")
        if not isinstance(sig, dict):
            return msg.name, node, mname, {}, f"id 0x{f.arbitration_id:03X} {msg.name}: not a plain message"
        out = {k: (v if isinstance(v, int | float) else str(v)) for k, v in sig.items()}
        if motor is None and self.motors:
            return msg.name, node, mname, out, (f"id 0x{f.arbitration_id:03X}: no configured motor with "
                                                f"node_id {node} on bus {f.bus!r}")
        return msg.name, node, mname, out, ""


def error_frame_event(f: CanFrame, motors: Sequence[MotorConfig] = ()
                      ) -> tuple[str, int | None, str, dict[str, Any], str]:
    """A SocketCAN error frame (class bits in the id, linux/can/error.h); a failed send when sent,
    labelled with the motor on that bus whose protocol sends that id (its node / motor id; none
    when no configured motor does: the id alone does not say which protocol it was)."""
    classes = error_class_names(f.arbitration_id)
    sig: dict[str, Any] = {"class": classes}
    if not f.is_rx:
        attempted = parse_failed_send(f.data)
        sig["failed_send_id"] = f"0x{attempted:03X}"
        owners = protocols.frame_nodes([m for m in motors if m.bus == f.bus], attempted, b"", False)
        if len(owners) == 1:
            return "SEND_FAILED", owners[0].node_id, owners[0].name, sig, ""
        return "SEND_FAILED", None, "", sig, ""
    return "ERROR_FRAME", None, "", sig, ""


def flight_config(log: FlightLog, override: Config | None = None) -> tuple[Config | None, list[LogIssue]]:
    """The config recorded with the flight (``meta.json``), or ``override`` when given."""
    if override is not None:
        return override, []
    snap = log.meta.get("config")
    if not isinstance(snap, dict):
        return None, ([LogIssue("meta.json", "", "no config snapshot; using the current config")]
                      if log.meta else [])
    try:
        return parse_config(snap, source=f"{log.path}/meta.json:config"), []
    except ValueError as exc:
        return None, [LogIssue("meta.json", "config", f"config snapshot does not validate: {exc}")]


def decode_flight(log: FlightLog, dbc_path: str | Path = DEFAULT_DBC_PATH,
                  config: Config | None = None, fallback_config: Config | None = None) -> Decoded:
    """Every frame, MAVLink message and state change of ``log`` as events (time-ordered)."""
    cfg, issues = flight_config(log, config)
    if cfg is None:
        cfg = fallback_config
    issues = list(log.issues) + issues
    dec = FrameDecoder(dbc_path, cfg.motors if cfg is not None else ())
    recorded = (log.meta.get("dbc") or {}).get("sha256") if isinstance(log.meta.get("dbc"), dict) else None
    if recorded and dec.sha256 and recorded != dec.sha256:
        issues.append(LogIssue("meta.json", "dbc.sha256",
                               f"log recorded with another DBC (sha256 {recorded[:12]}…, {dbc_path} is "
                               f"{dec.sha256[:12]}…): decoded signals may be wrong"))
    t0 = _start_ns(log)
    events: list[Event] = []
    bad = 0
    for f in log.frames:
        name, node, motor, sig, err = dec.decode(f)
        if err:
            bad += 1
            issues.append(LogIssue(log.can_file, f"line {f.line}", err))
        events.append(Event((f.t_ns - t0) * 1e-9, f.t_ns, "can", name, f.bus, "rx" if f.is_rx else "tx",
                            node, motor, f.arbitration_id, f.data.hex(), sig, f"{log.can_file}:{f.line}"))
    if log.frames and bad > FOREIGN_DBC_FRACTION * len(log.frames):
        issues.append(LogIssue(log.can_file, "", f"{bad} of {len(log.frames)} frames do not decode with "
                               f"{dbc_path}: log probably from another DBC or protocol"))
    for m in log.mavlink:
        if m.msg is None:
            events.append(Event((m.t_ns - t0) * 1e-9, m.t_ns, "mavlink", "BAD_DATA",
                                data_hex=m.raw.hex(), where=f"mavlink.tlog:{m.offset}"))
            continue
        fields = {k: getattr(m.msg, k) for k in getattr(m.msg, "fieldnames", [])}
        events.append(Event((m.t_ns - t0) * 1e-9, m.t_ns, "mavlink", m.msg.get_type(), signals=fields,
                            where=f"mavlink.tlog:{m.offset}"))
    events.extend(state_events(log, t0))
    issues.extend(unknown_states(log))
    events.sort(key=lambda e: e.t_ns)
    return Decoded(log, events, issues, t0, cfg)


def _start_ns(log: FlightLog) -> int:
    firsts = [x for x in (log.frames[0].t_ns if log.frames else None,
                          log.mavlink[0].t_ns if log.mavlink else None,
                          log.telemetry.rows[0].get("t_ns") if log.telemetry.rows else None)
              if isinstance(x, int)]
    first_meta = log.meta.get("first_t_ns")
    if isinstance(first_meta, int):
        firsts.append(first_meta)
    return min(firsts) if firsts else 0


def state_of(v: Any) -> State | None:
    """A telemetry ``state`` cell (the name, as written, or the number) as a :class:`State`."""
    if isinstance(v, State):
        return v
    if isinstance(v, str) and v in State.__members__:
        return State[v]
    try:
        return State(int(v))
    except (ValueError, TypeError):
        return None


def state_name(v: Any) -> str:
    s = state_of(v)
    return s.name if s is not None else str(v)


def fault_name(v: Any) -> str:
    if isinstance(v, str) and v in FaultCode.__members__:
        return v
    try:
        return FaultCode(int(v)).name
    except (ValueError, TypeError):
        return str(v)


def _state_num(v: Any) -> float:
    s = state_of(v)
    return float(s.value) if s is not None else math.nan


def unknown_states(log: FlightLog) -> list[LogIssue]:
    """One issue per telemetry ``state`` value that names no state, with its first line."""
    seen: dict[str, int] = {}
    lines = log.telemetry.lines
    for i, row in enumerate(log.telemetry.rows):
        v = row.get("state")
        if v is not None and state_of(v) is None and str(v) not in seen:
            seen[str(v)] = lines[i] if i < len(lines) else 0
    return [LogIssue("telemetry.csv", f"line {no}", f"unknown state {v!r} (known: "
                     f"{', '.join(State.__members__)})") for v, no in seen.items()]


def state_events(log: FlightLog, t0: int) -> list[Event]:
    """A STATE event at each change of state (or fault code) in the telemetry."""
    out: list[Event] = []
    prev: tuple[Any, Any] | None = None
    for row in log.telemetry.rows:
        cur = (row.get("state"), row.get("fault_code"))
        if cur != prev:
            t = row.get("t_ns", 0)
            sig = {"state": state_name(cur[0]), "fault": fault_name(cur[1]), "cycle": row.get("cycle")}
            if prev is not None:
                sig["from"] = state_name(prev[0])
            out.append(Event((t - t0) * 1e-9, t, "state", "STATE", signals=sig))
            prev = cur
    return out


# ------------------------------------------------------------ filtering ---
def filter_events(events: Iterable[Event], nodes: Sequence[str] = (), messages: Sequence[str] = (),
                  since_s: float | None = None, until_s: float | None = None) -> list[Event]:
    """Keep events matching any ``nodes`` (node id or motor name), any ``messages`` (case-insensitive
    CAN message name, MAVLink type or ``STATE``) and ``since_s <= t_s <= until_s``."""
    node_ids = {int(n) for n in nodes if n.isdigit()}
    node_names = {n.lower() for n in nodes if not n.isdigit()}
    msgs = {m.lower() for m in messages}
    out = []
    for e in events:
        if since_s is not None and e.t_s < since_s:
            continue
        if until_s is not None and e.t_s > until_s:
            continue
        if nodes and not ((e.node is not None and e.node in node_ids) or e.motor.lower() in node_names):
            continue
        if msgs and e.message.lower() not in msgs:
            continue
        out.append(e)
    return out


# ------------------------------------------------------------ formatting ---
def _signals_text(sig: dict[str, Any]) -> str:
    parts = []
    for k, v in sig.items():
        parts.append(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}")
    return " ".join(parts)


def format_events(events: Sequence[Event], fmt: str, issues: Sequence[LogIssue] = (),
                  flight: str = "") -> str:
    """The timeline as ``table`` (aligned text), ``csv`` or ``json`` (one object)."""
    if fmt == "json":
        return json.dumps({"flight": flight, "events": [e.as_dict() for e in events],
                           "issues": [str(i) for i in issues]}, allow_nan=False)
    cols = ("t_s", "source", "bus", "dir", "node", "motor", "id", "message", "signals")
    rows = [(f"{e.t_s:.6f}", e.source, e.bus, e.direction, "" if e.node is None else str(e.node), e.motor,
             f"0x{e.arbitration_id:03X}" if e.arbitration_id is not None else "", e.message,
             _signals_text(e.signals)) for e in events]
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(cols)
        w.writerows(rows)
        return buf.getvalue().rstrip("\n")
    if fmt != "table":
        raise ConfigError(f"--format: expected one of {', '.join(FORMATS)}, found {fmt!r}")
    widths = [max([len(c)] + [len(r[i]) for r in rows]) for i, c in enumerate(cols[:-1])]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols[:-1], widths, strict=True)) + "  signals"]
    for r in rows:
        lines.append("  ".join(v.ljust(w) for v, w in zip(r[:-1], widths, strict=True)) + "  " + r[-1])
    return "\n".join(lines)


# -------------------------------------------------------------- plotting ---
def actuator_torques_from_frames(d: Decoded) -> dict[str, tuple[list[float], list[float]]]:
    """Per motor: (t_s, output torque N·m) carried by its torque command frames (any protocol,
    :class:`drivers.protocols.TorqueFrames`).

    Output torque = sign · gear_ratio · motor torque, the inverse of what the driver puts on
    the wire.
    """
    frames = protocols.TorqueFrames(d.config.motors if d.config is not None else ())
    out: dict[str, tuple[list[float], list[float]]] = {}
    for e in d.events:
        if e.source != "can" or e.direction != "tx" or e.arbitration_id is None:
            continue
        data = bytes.fromhex(e.data_hex)
        m = frames.motor(e.bus, e.arbitration_id, data)
        v = frames.output_torque_nm(m, e.arbitration_id, data) if m is not None else None
        if m is None or v is None:
            continue
        ts, vs = out.setdefault(m.name, ([], []))
        ts.append(e.t_s)
        vs.append(v)
    return out


def plot_flight(d: Decoded, path: str | Path) -> Path:
    """PNG: body torque commanded; actuator torque commanded vs on the wire (vs measured when the
    drivers report it); attitude, of the IMU and (dashed) as the law used it; state. Needs
    matplotlib (the ``sim`` extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise LogFormatError("--plot needs matplotlib (pip install 'agro-firmware[sim]')") from exc
    tel = d.log.telemetry
    t0 = d.t0_ns
    ts = [(r.get("t_ns", 0) - t0) * 1e-9 for r in tel.rows]
    fig, ax = plt.subplots(4, 1, figsize=(11, 12), sharex=True)
    for i, axis in enumerate("xyz"):
        col = f"body_cmd_nm_{i}"
        if tel.has(col):
            ax[0].plot(ts, tel.column(col), label=f"τ{axis} commanded")
    ax[0].set_ylabel("body torque [N·m]")
    wire = actuator_torques_from_frames(d)
    order = list(actuator_names(d.config)) if d.config is not None else sorted(wire)
    for j, name in enumerate(order):
        col = f"actuator_nm_{j}"
        line = None
        if tel.has(col):
            (line,) = ax[1].plot(ts, tel.column(col), label=f"{name} commanded", lw=1.2)
        if name in wire:
            ax[1].plot(wire[name][0], wire[name][1], ls="--", lw=0.8,
                       color=line.get_color() if line is not None else None, label=f"{name} on the wire")
    measured = [e for e in d.events
                if e.source == "can" and e.direction == "rx" and "Torque_Estimate" in e.signals]
    if measured:
        ax[1].plot([e.t_s for e in measured], [e.signals["Torque_Estimate"] for e in measured], ".",
                   ms=2, label="measured (Torque_Estimate)")
    ax[1].set_ylabel("actuator torque [N·m]")
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        col = f"attitude_rad_{i}"
        line = None
        if tel.has(col):
            (line,) = ax[2].plot(ts, [math.degrees(v) for v in tel.column(col)], label=f"{axis} (IMU)")
        if tel.has(f"est_attitude_rad_{i}"):   # what the law used: the estimator's output
            ax[2].plot(ts, [math.degrees(v) for v in tel.column(f"est_attitude_rad_{i}")], ls="--", lw=0.9,
                       color=line.get_color() if line is not None else None, label=f"{axis} (law)")
    att = [e for e in d.events if e.message == "ATTITUDE"]
    if att and not tel.has("attitude_rad_0"):
        for k in ("roll", "pitch", "yaw"):
            ax[2].plot([e.t_s for e in att], [math.degrees(e.signals[k]) for e in att],
                       label=f"{k} (MAVLink)")
    ax[2].set_ylabel("attitude [deg]")
    if tel.has("state"):
        ax[3].step(ts, [_state_num(v) for v in tel.column("state")], where="post")
        ax[3].set_yticks([s.value for s in State], [s.name for s in State])
    ax[3].set_ylabel("state")
    ax[3].set_xlabel("time since start of flight [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7, ncol=4, loc="upper right")
    fig.suptitle(f"flight {d.log.path.name}")
    fig.tight_layout()
    out = Path(path)
    try:
        fig.savefig(out, dpi=100)
    finally:
        plt.close(fig)
    return out
