"""Deterministic re-run of a recorded flight: the firmware against its own recorded inputs.

The firmware is built exactly as it flew (:func:`firmware_py.assembly.build_firmware`,
config snapshot and law from ``meta.json`` unless overridden) but on a
:class:`~firmware_py.clock.SimClock`, with

* one :class:`ReplayBus` per CAN bus: ``recv`` plays back the *received* frames of that bus,
  ``send`` captures what the firmware would transmit;
* a :class:`~drivers.mavlink_imu.MavlinkImu` on a :class:`ReplayTransport` that plays back
  the recorded MAVLink frames (``mavlink.tlog``), bad frames included.

Timing: cycle k ran at T_k (``t_ns`` of telemetry row k). Every input was recorded with
the firmware-clock time at which the firmware consumed it, floored to the whole µs (can.log's
and mavlink.tlog's resolution; an IMU-locked loop's T_k falls between whole µs). A CAN frame
received with ⌊T_k⌋ ≤ t < ⌊T_{k+1}⌋ was received during step k (its receive runs after its
send). A MAVLink frame is stamped with the poll's time: step k's own poll at T_k, or a poll of
the IMU-locked loop's wait before step k (< T_k); so step k sees the MAVLink frames stamped up
to and including T_k. Before step k the replay sources are opened that far, the clock is set to
T_k and :meth:`Firmware.step` runs. Operator
commands (arm, launch, disarm, clear) are not on the CAN bus or the MAVLink link when
they come from the command line or a test; they are replayed from the recorded state
transitions (IDLE/LANDED→ARMED: arm, ARMED→AIRBORNE: launch, →IDLE: disarm or clear)
and listed in the result.

Comparison: the torque frames (each motor's torque command in its own protocol, asked of
:class:`drivers.protocols.TorqueFrames`: ODrive Set_Input_Torque, MIT command) transmitted in cycle window k
are compared per (bus, id) in order with those recorded in the same window. A recording
made by the same software and config gives 0 mismatches; the first divergent frame is
reported with its time, id, both payloads and the recorded and re-run cycle state.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from drivers.canid import CAN_ERR_FLAG, CAN_ERR_TX_TIMEOUT, STANDARD_ID_MAX
from drivers.flightlog_format import TLOG_NAME
from drivers.logreader import CanFrame, FlightLog, MavRecord
from drivers.mavlink_link import MavlinkTransport
from drivers.protocols import TorqueFrames
from drivers.tap import failed_send_payload, parse_failed_send
from drivers.timebase import NEVER_NS
from firmware_py.clock import SimClock
from firmware_py.config import Config, parse_config
from firmware_py.config_overlay import merge
from firmware_py.errors import LogFormatError
from firmware_py.replay import _start_ns, fault_name, flight_config, state_name, state_of
from firmware_py.state_machine import State
from firmware_py.telemetry import CycleRecord
from firmware_py.validate import checked

_NEVER = NEVER_NS


# ---------------------------------------------------------- replay sources ---
class ReplayBus(can.BusABC):
    """Plays back recorded received frames (up to :attr:`limit_ns`) and captures sends.

    Recorded send failures (transmitted error frames, see :mod:`drivers.tap`) are replayed:
    the send of the same frame id in the same cycle window raises
    :class:`can.CanOperationError`, and is captured as the same error record.
    """

    def __init__(self, name: str, rx: Sequence[CanFrame], now_ns: Any,
                 failures: Sequence[CanFrame] = ()) -> None:
        self.name = name
        self._rx = list(rx)
        self._i = 0
        self._fail = list(failures)
        self._j = 0
        self._now_ns = now_ns
        self.limit_ns = -_NEVER
        self.start_ns = -_NEVER
        self.sent: list[tuple[int, int, bytes]] = []   # (t_ns, id, data)
        self.channel_info = f"replay({name})"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        fails = self._fail
        while self._j < len(fails) and fails[self._j].t_ns < self.start_ns:
            self._j += 1           # a recorded failure this re-run did not reproduce (diverged)
        if self._j < len(fails) and fails[self._j].t_ns < self.limit_ns \
                and parse_failed_send(fails[self._j].data) == msg.arbitration_id:
            self._j += 1
            self.sent.append((self._now_ns(), CAN_ERR_FLAG | CAN_ERR_TX_TIMEOUT,
                              failed_send_payload(msg.arbitration_id, msg.data)))
            raise can.CanOperationError(f"{self.name}: send failed in the recording (replayed)")
        self.sent.append((self._now_ns(), msg.arbitration_id, bytes(msg.data)))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self._i >= len(self._rx) or self._rx[self._i].t_ns >= self.limit_ns:
            return None
        f = self._rx[self._i]
        self._i += 1
        if f.is_error:
            return can.Message(timestamp=f.t_ns * 1e-9, arbitration_id=f.arbitration_id, is_error_frame=True,
                               data=f.data, dlc=len(f.data), channel=self.name, is_rx=True)
        return can.Message(timestamp=f.t_ns * 1e-9, arbitration_id=f.arbitration_id,
                           is_extended_id=f.arbitration_id > STANDARD_ID_MAX, is_remote_frame=f.is_remote,
                           data=f.data, channel=self.name, is_rx=True, dlc=len(f.data))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    @property
    def remaining(self) -> int:
        return len(self._rx) - self._i

    def shutdown(self) -> None:
        self._is_shutdown = True


class ReplayTransport(MavlinkTransport):
    """Plays back recorded MAVLink frames, one per ``read`` (like datagrams), up to :attr:`limit_ns`."""

    def __init__(self, records: Sequence[MavRecord]) -> None:
        self._recs = list(records)
        self._i = 0
        self.limit_ns = -_NEVER
        self.written = 0

    def open(self) -> None:
        return None

    def read(self) -> bytes:
        if self._i >= len(self._recs) or self._recs[self._i].t_ns >= self.limit_ns:
            return b""
        r = self._recs[self._i]
        self._i += 1
        return r.raw

    def write(self, data: bytes) -> None:
        self.written += len(data)

    def close(self) -> None:
        return None


class MemoryRecorder:
    """Keeps the re-run's cycle records (copies) in memory; ignores frames."""

    def __init__(self) -> None:
        self.cycles: list[dict[str, Any]] = []

    def can_frame(self, t_ns: int, bus: str, arbitration_id: int, data: bytes, is_rx: bool) -> None:
        return None

    def mavlink(self, t_ns: int, raw: bytes) -> None:
        return None

    def cycle(self, rec: CycleRecord) -> None:
        self.cycles.append(rec.as_dict())

    def close(self) -> None:
        return None


# -------------------------------------------------------------- result ---
@dataclass
class Mismatch:
    cycle: int
    t_ns: int
    bus: str
    arbitration_id: int
    motor: str
    recorded: bytes | None
    rerun: bytes | None


@dataclass
class RerunResult:
    frames: int                     # recorded torque frames compared
    rerun_frames: int               # torque frames the re-run sent
    mismatches: int
    first: Mismatch | None
    cycles: int
    commands: list[dict[str, Any]] = field(default_factory=list)
    recorded_rows: dict[int, dict[str, Any]] = field(default_factory=dict)
    rerun_rows: dict[int, dict[str, Any]] = field(default_factory=dict)
    other_tx: dict[str, int] = field(default_factory=dict)
    t0_ns: int = 0
    law: str = ""
    config_source: str = ""
    notes: list[str] = field(default_factory=list)
    motors: TorqueFrames = field(default_factory=lambda: TorqueFrames(()))
    # motor name -> {"frames": recorded torque frames compared, "mismatches": of them differing}
    by_motor: dict[str, dict[str, int]] = field(default_factory=dict)

    def first_mismatch_dict(self) -> dict[str, Any] | None:
        m = self.first
        if m is None:
            return None
        motor = self.motors.addressed(m.bus, m.arbitration_id)
        out: dict[str, Any] = {
            "cycle": m.cycle, "t_s": round((m.t_ns - self.t0_ns) * 1e-9, 6), "t_ns": m.t_ns,
            "bus": m.bus, "id": f"0x{m.arbitration_id:03X}", "motor": m.motor,
            "message": TorqueFrames.message_name(motor, m.arbitration_id, m.recorded or m.rerun),
            "recorded": m.recorded.hex() if m.recorded is not None else None,
            "rerun": m.rerun.hex() if m.rerun is not None else None,
            "recorded_torque_nm": TorqueFrames.output_torque_nm(motor, m.arbitration_id, m.recorded),
            "rerun_torque_nm": TorqueFrames.output_torque_nm(motor, m.arbitration_id, m.rerun),
            "state": _row_view(self.recorded_rows.get(m.cycle)),
            "rerun_state": _row_view(self.rerun_rows.get(m.cycle)),
        }
        if m.cycle - 1 in self.recorded_rows:
            out["previous_state"] = _row_view(self.recorded_rows.get(m.cycle - 1))
        return out

    def as_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "rerun_frames": self.rerun_frames, "mismatches": self.mismatches,
                "first_mismatch": self.first_mismatch_dict(), "cycles": self.cycles, "law": self.law,
                "config": self.config_source, "commands": self.commands, "other_tx_frames": self.other_tx,
                "notes": self.notes, "motors": self.by_motor}


_VIEW = (("attitude_rad", 3), ("rates_rad_s", 3), ("est_attitude_rad", 3), ("est_rates_rad_s", 3),
         ("body_cmd_nm", 3), ("actuator_nm", 8), ("steer_rad", 2), ("wheel_speed_rad_s", 4))


def _row_view(row: dict[str, Any] | None) -> dict[str, Any] | None:
    """A readable cycle state from a telemetry row (CSV columns) or a CycleRecord dict."""
    if row is None:
        return None
    out: dict[str, Any] = {}
    for k in ("cycle", "t_ns"):
        if k in row:
            out[k] = row[k]
    if "state" in row:
        out["state"] = state_name(row["state"])
    if "fault_code" in row:
        out["fault"] = fault_name(row["fault_code"])
    for name, n in _VIEW:
        if isinstance(row.get(name), list):
            out[name] = list(row[name])
        elif f"{name}_0" in row:
            out[name] = [row.get(f"{name}_{i}") for i in range(n)]
    for k in ("sat_scale", "limit_flags", "overruns", "imu_age_ns"):
        if k in row:
            out[k] = row[k]
    return out


# ------------------------------------------------------------- re-run ---
def _is_torque_frame(ident: int, data: bytes, motors: TorqueFrames, bus: str) -> bool:
    return motors.is_torque(bus, ident, data)


def floor_us(t_ns: int) -> int:
    """``t_ns`` as can.log and mavlink.tlog store it: floored to the whole µs."""
    return t_ns - t_ns % 1000


# The cycle grid goes past the last recorded cycle by at most this much (the shutdown frames).
MAX_TAIL_NS = 1_000_000_000


def nothing_to_compare(log: FlightLog) -> str | None:
    """Why ``log`` cannot be re-run meaningfully, or None: the re-run needs the recorded IMU input
    (mavlink.tlog) and something recorded to compare with (transmitted frames in the CAN log)."""
    if TLOG_NAME not in log.files or not log.mavlink:
        what = "missing" if TLOG_NAME not in log.files else "empty"
        return (f"{TLOG_NAME} {what}: the IMU input is not recorded, so the firmware cannot be re-run on it "
                "(decode without --rerun to see the CAN frames)")
    if not any(not f.is_rx for f in log.frames):
        what = "missing" if not log.files or log.can_file not in log.files else "has no transmitted frames"
        return f"{log.can_file} {what}: nothing recorded to compare the re-run's torque frames with"
    return None


def cycle_times(log: FlightLog, period_ns: int, motors: TorqueFrames | None = None
                ) -> tuple[list[int], list[dict[str, Any]], list[str]]:
    """T_k per cycle from the telemetry (extended on the period grid to cover the CAN log).

    Without telemetry, the cycle grid is taken from the torque frames of one motor (every
    cycle sends one to each motor); a start-up torque frame then counts as a cycle too.
    """
    notes: list[str] = []
    rows = [r for r in log.telemetry.rows if isinstance(r.get("t_ns"), int)]
    rows.sort(key=lambda r: (r.get("cycle", 0), r["t_ns"]))
    times = [r["t_ns"] for r in rows]
    last_frame = max((f.t_ns for f in log.frames if not f.is_rx), default=None)
    if not times:
        if last_frame is None:
            raise LogFormatError(f"{log.path}: nothing to re-run (no telemetry rows, no transmitted frames)")
        known = motors if motors is not None else TorqueFrames(())
        torque = [f for f in log.frames
                  if not f.is_rx and not f.is_error
                  and _is_torque_frame(f.arbitration_id, f.data, known, f.bus)]
        if torque:
            first = (torque[0].bus, torque[0].arbitration_id)
            times = sorted({f.t_ns for f in torque if (f.bus, f.arbitration_id) == first})
            notes.append("no telemetry: one cycle per recorded torque frame of "
                         f"{first[0]} id 0x{first[1]:03X}; operator commands cannot be replayed")
        else:
            times = [min(f.t_ns for f in log.frames)]
            notes.append("no telemetry and no torque frames: cycle times assumed on the control period grid")
    if last_frame is not None and last_frame >= times[-1] + period_ns:
        n0 = len(times)
        extra = (last_frame - times[-1]) // period_ns
        cap = max(1, MAX_TAIL_NS // period_ns)
        if extra > cap:
            notes.append(f"the last transmitted frame is {(last_frame - times[-1]) * 1e-9:.3f} s after the "
                         f"last cycle: only {cap} more cycles re-run ({MAX_TAIL_NS * 1e-9:g} s)")
            extra = cap
        times.extend(times[-1] + period_ns * (j + 1) for j in range(extra))
        notes.append(f"telemetry ends at cycle {n0 - 1}; {len(times) - n0} more cycles assumed on the "
                     "period grid")
    return times, rows, notes


def _inferred_command(prev: Any, cur: Any) -> str | None:
    a, b = state_of(prev), state_of(cur)
    if a is None or b is None or a == b:
        return None
    if b is State.ARMED and a in (State.IDLE, State.LANDED):
        return "arm"
    if b is State.AIRBORNE and a is State.ARMED:
        return "launch"
    if b is State.IDLE and a is State.FAULT:
        return "clear"
    if b is State.IDLE:
        return "disarm"
    return None


MAX_DIFFERENCES_SHOWN = 4


def _flat(doc: Any, prefix: str = "") -> dict[str, Any]:
    """A TOML-shaped dict as dotted keys (``control.sbs.k1``, ``motor[4].node_id``)."""
    if isinstance(doc, dict):
        out: dict[str, Any] = {}
        for k, v in doc.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(doc, list) and doc and all(isinstance(x, dict) for x in doc):
        out = {}
        for i, v in enumerate(doc):
            out.update(_flat(v, f"{prefix}[{i}]"))
        return out
    return {prefix: doc}


def config_differences(recorded: dict[str, Any], given: dict[str, Any] | None) -> list[str]:
    """The dotted keys whose values differ between two config snapshots (either side missing counts)."""
    if given is None:
        return []
    a, b = _flat(recorded), _flat(given)
    return sorted(k for k in set(a) | set(b) if a.get(k, _MISSING) != b.get(k, _MISSING))


_MISSING = object()
SCENARIO_OVERRIDES_KEY = "scenario_overrides"     # meta.json: {"scenario": name, "config": overlay}


def with_recorded_overrides(log: FlightLog, config: Config) -> tuple[Config, str]:
    """``config`` with the overlay the HIL recorded in ``meta.json`` (what the flight's scenario
    ``[firmware]`` section changed, e.g. the paper scenario's wheel-speed limit) merged on top,
    and a note saying so; ``config`` and '' when there is none."""
    rec = log.meta.get(SCENARIO_OVERRIDES_KEY)
    over = rec.get("config") if isinstance(rec, dict) else None
    if not isinstance(over, dict) or not over:
        return config, ""
    snap = config.snapshot()
    name = rec.get("scenario") if isinstance(rec, dict) else None
    if snap is None:
        return config, (f"the flight's scenario {name!r} changed {', '.join(_flat(over))} "
                        f"(meta.json {SCENARIO_OVERRIDES_KEY}); {config.source} cannot be snapshotted, "
                        "so they are not applied")
    merged = parse_config(merge(snap, over), source=config.source)
    return merged, (f"applied the flight's scenario {name!r} [firmware] overrides on top of {config.source}: "
                    + ", ".join(f"{k} = {v}" for k, v in _flat(over).items()))


def rerun_flight(log: FlightLog, config: Config | None = None, law: str | None = None,
                 fallback_config: Config | None = None) -> RerunResult:
    """Re-run ``log`` on the firmware (see the module docstring) and compare its torque frames."""
    from drivers.mavlink_imu import MavlinkImu
    from firmware_py.assembly import build_firmware

    why = nothing_to_compare(log)
    if why is not None:
        raise LogFormatError(f"{log.path}: cannot re-run: {why}")
    override_note = ""
    if config is not None:
        config, override_note = with_recorded_overrides(log, config)
    cfg, cfg_issues = flight_config(log, config)
    notes = [str(i) for i in cfg_issues] + ([override_note] if override_note else [])
    if cfg is None:
        if fallback_config is None:
            why = f" ({cfg_issues[0].message})" if cfg_issues else ""
            raise LogFormatError(f"{log.path}: no usable config snapshot in meta.json{why}; "
                                 "pass --config FILE")
        cfg = fallback_config
        notes.append(f"using config {cfg.source}")
    checked(cfg, build=False)       # what check-config and run refuse beyond the schema (bus load, limits)
    recorded_law = log.meta.get("law") if isinstance(log.meta.get("law"), str) else None
    law_name = law or (recorded_law if config is None else None) or cfg.control.law
    if law is None and config is not None and recorded_law is not None and recorded_law != law_name:
        notes.append(f"law {law_name!r} from {cfg.source} (control.law); the flight flew {recorded_law!r} "
                     f"(meta.json): --law {recorded_law} re-runs the recorded law")
    recorded_snap = log.meta.get("config")
    if config is not None and isinstance(recorded_snap, dict):
        differ = config_differences(recorded_snap, config.snapshot())
        if differ:
            more = ", ..." if len(differ) > MAX_DIFFERENCES_SHOWN else ""
            shown = ", ".join(differ[:MAX_DIFFERENCES_SHOWN]) + more
            notes.append(f"{cfg.source} differs from the config the flight flew (meta.json) in "
                         f"{len(differ)} key(s): {shown} (--export-config writes the flown one)")
    motors = TorqueFrames(cfg.motors)
    period_ns = round(1e9 / cfg.control.rate_hz)
    times, rows, more_notes = cycle_times(log, period_ns, motors)
    notes += more_notes
    dropped = sum(1 for i in log.issues if i.file == log.can_file and i.message.endswith("dropped"))
    if dropped:
        notes.append(f"{dropped} line(s) of {log.can_file} dropped (out of order / outside the telemetry): "
                     "each recorded frame lost that way counts as one mismatch")
    compare_until = len(times)            # cycle windows k < compare_until are compared
    can_end = max((f.t_ns for f in log.frames), default=None)
    if can_end is not None and len(times) > 1 and can_end < floor_us(times[-1]):
        kend = bisect.bisect_right([floor_us(t) for t in times], can_end) - 1
        if kend < 0:
            raise LogFormatError(f"{log.path}: cannot re-run: {log.can_file} ends at {can_end * 1e-9:.6f} s, "
                                 f"before the telemetry's first cycle at {times[0] * 1e-9:.6f} s: nothing "
                                 "to compare")
        times = times[:kend + 1]
        compare_until = kend
        notes.append(f"can.log ends in cycle {kend} (cut short?) while the telemetry goes on: re-ran cycles "
                     f"0..{kend}, compared 0..{kend - 1}")
    t0 = _start_ns(log)
    us_times = [floor_us(t) for t in times]     # can.log stamps are whole µs (candump's format)

    rx_by_bus: dict[str, list[CanFrame]] = {}
    fail_by_bus: dict[str, list[CanFrame]] = {}
    for f in log.frames:
        if f.is_rx:
            rx_by_bus.setdefault(f.bus, []).append(f)
        elif f.is_error:
            fail_by_bus.setdefault(f.bus, []).append(f)
    tx_frames = [f for f in log.frames if not f.is_rx]
    t_start = min([times[0]] + [f.t_ns for f in tx_frames])
    clock = SimClock(start_ns=t_start)
    bus_names = sorted({m.bus for m in cfg.motors})
    buses = {b: ReplayBus(b, rx_by_bus.get(b, []), clock.now_ns, fail_by_bus.get(b, [])) for b in bus_names}
    transport = ReplayTransport(log.mavlink)
    imu = MavlinkImu(cfg.imu, transport=transport)
    mem = MemoryRecorder()
    # No recorder at build time (the replay buses need no tap); the re-run's cycle records
    # still go to ``mem`` because the step drains its telemetry into ``fw.recorder``.
    try:
        fw = build_firmware(cfg, clock, buses=buses, imu=imu, recorder=None, law=law_name,
                            telemetry_thread=False)
    except BaseException:
        for b in buses.values():
            b.shutdown()
        raise
    fw.recorder = mem
    commands: list[dict[str, Any]] = []
    rec_states = [r.get("state") for r in rows]
    try:
        fw.start()
        prev_state: Any = rec_states[0] if rec_states else None
        if rec_states:
            cmd0 = _inferred_command(State.IDLE, prev_state)
            if cmd0 is not None:
                _apply(fw, cmd0)
                commands.append({"cycle": 0, "command": cmd0})
        for k, t in enumerate(times):
            for b in buses.values():
                b.start_ns = us_times[k]
                b.limit_ns = us_times[k + 1] if k + 1 < len(times) else _NEVER
            # MAVLink stamped up to and including T_k: read by this step or by the wait before it
            transport.limit_ns = t + 1
            if k > 0 and k < len(rec_states):
                cmd = _inferred_command(rec_states[k - 1], rec_states[k])
                if cmd is not None:
                    _apply(fw, cmd)
                    commands.append({"cycle": k, "command": cmd})
            clock.sleep_until(t)
            fw.step()
        # Frames recorded after the last cycle's own torque frames: the shutdown's zero torque.
        last = us_times[-1]
        rec_last = sum(1 for f in tx_frames
                       if f.t_ns >= last and _is_torque_frame(f.arbitration_id, f.data, motors, f.bus))
        run_last = sum(1 for b in buses.values() for (t, i, d) in b.sent
                       if t >= last and _is_torque_frame(i, d, motors, b.name))
        if rec_last > run_last:
            tail = [f.t_ns for f in tx_frames if f.t_ns >= last]
            clock.sleep_until(max(tail) if tail else last)
            fw.shutdown()
        sent = {name: list(b.sent) for name, b in buses.items()}
    finally:
        fw.shutdown()
        for b in buses.values():
            b.shutdown()

    # ---- compare per cycle window, per (bus, id), in order
    def window(t_ns: int) -> int:
        return bisect.bisect_right(us_times, t_ns) - 1   # -1: before the first cycle (start-up)

    recorded: dict[tuple[int, str, int], list[CanFrame]] = {}
    other = {"recorded": 0, "rerun": 0, "mismatched": 0}
    other_rec: dict[tuple[int, str, int], list[bytes]] = {}
    for f in tx_frames:
        key = (window(f.t_ns), f.bus, f.arbitration_id | (CAN_ERR_FLAG if f.is_error else 0))
        if key[0] >= compare_until:
            continue
        if not f.is_error and _is_torque_frame(f.arbitration_id, f.data, motors, f.bus):
            recorded.setdefault(key, []).append(f)
        else:
            other["recorded"] += 1
            other_rec.setdefault(key, []).append(f.data)
    produced: dict[tuple[int, str, int], list[tuple[int, bytes]]] = {}
    other_run: dict[tuple[int, str, int], list[bytes]] = {}
    for bus_name, frames in sent.items():
        for t, ident, data in frames:
            key = (window(t), bus_name, ident)
            if key[0] >= compare_until:
                continue
            if _is_torque_frame(ident, data, motors, bus_name):
                produced.setdefault(key, []).append((t, data))
            else:
                other["rerun"] += 1
                other_run.setdefault(key, []).append(data)
    for key in set(other_rec) | set(other_run):
        a, c = other_rec.get(key, []), other_run.get(key, [])
        other["mismatched"] += sum(1 for x, y in zip(a, c, strict=False) if x != y) + abs(len(a) - len(c))

    mismatches = 0
    first: Mismatch | None = None
    first_key: tuple[int, int, str, int] | None = None
    by_motor = {m.name: {"frames": 0, "mismatches": 0} for m in cfg.motors}
    for key in sorted(set(recorded) | set(produced)):
        k, bus, ident = key
        rec_list = recorded.get(key, [])
        run_list = produced.get(key, [])
        motor = motors.addressed(bus, ident)
        counts = by_motor[motor.name] if motor is not None else {"frames": 0, "mismatches": 0}
        counts["frames"] += len(rec_list)
        for j in range(max(len(rec_list), len(run_list))):
            r = rec_list[j] if j < len(rec_list) else None
            p = run_list[j] if j < len(run_list) else None
            rd = r.data if r is not None else None
            pd = p[1] if p is not None else None
            if rd == pd:
                continue
            mismatches += 1
            counts["mismatches"] += 1
            t = r.t_ns if r is not None else (p[0] if p is not None else 0)
            order = (k, t, bus, ident)
            if first_key is None or order < first_key:
                first_key = order
                first = Mismatch(k, t, bus, ident, motor.name if motor else "", rd, pd)
    recorded_rows = {int(r.get("cycle", i)): r for i, r in enumerate(rows)}
    rerun_rows = {int(c["cycle"]): c for c in mem.cycles}
    return RerunResult(
        frames=sum(len(v) for v in recorded.values()),
        rerun_frames=sum(len(v) for v in produced.values()),
        mismatches=mismatches, first=first, cycles=len(times), commands=commands,
        recorded_rows=recorded_rows, rerun_rows=rerun_rows, other_tx=other, t0_ns=t0, law=law_name,
        config_source=cfg.source, notes=notes, motors=motors, by_motor=by_motor)


def _apply(fw: Any, command: str) -> None:
    if command == "arm":
        fw.arm()
    elif command == "launch":
        fw.launch()
    elif command == "disarm":
        fw.disarm()
    elif command == "clear":
        fw.clear_fault()


def format_result(res: RerunResult) -> str:
    """Human-readable summary of a re-run."""
    lines = [f"re-run: {res.cycles} cycles, law {res.law}, config {res.config_source}",
             f"torque frames: {res.frames} recorded, {res.rerun_frames} re-run, {res.mismatches} mismatches"]
    if res.commands:
        lines.append("operator commands replayed from the recorded states: "
                     + ", ".join(f"{c['command']}@cycle {c['cycle']}" for c in res.commands))
    o = res.other_tx
    if o:
        lines.append(f"other transmitted frames: {o['recorded']} recorded, {o['rerun']} re-run, "
                     f"{o['mismatched']} differ")
    fm = res.first_mismatch_dict()
    if fm is not None:
        lines.append(f"first divergent frame: cycle {fm['cycle']}, t = {fm['t_s']:.6f} s, {fm['bus']} id "
                     f"{fm['id']} ({fm['motor'] or '?'} {fm['message']})")
        lines.append(f"  recorded: {fm['recorded']}  ({_fmt(fm['recorded_torque_nm'])} N·m)")
        lines.append(f"  re-run:   {fm['rerun']}  ({_fmt(fm['rerun_torque_nm'])} N·m)")
        for label, key in (("recorded state", "state"), ("re-run state", "rerun_state"),
                           ("previous cycle", "previous_state")):
            st = fm.get(key)
            if st:
                lines.append(f"  {label}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in st.items()))
    for n in res.notes:
        lines.append(f"note: {n}")
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return "None" if v is None else str(v)
